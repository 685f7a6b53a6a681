#!/usr/bin/env python
"""Generate ``assets/humanoid.urdf`` and its point/shape table ``assets/humanoid.rig.json`` from pybullet's
DeepMimic humanoid (``pybullet_data/humanoid/humanoid.urdf``), scaled by 0.25 as DeepMimic loads it.

What changes with respect to the source (the bone lengths and the tree do not):
- metres (× 0.25), z-up: the root is 3 prismatic joints along world x, y, z, then 3 revolute joints z (yaw),
  y (pitch), x (roll), then a fixed joint Rx(+90°) so DeepMimic's y-up link frames become z-up
  ((x, y, z) -> (x, -z, y): x forward, the body's right side at -y);
- every ``spherical`` joint becomes three revolute joints ``<joint>_z``, ``<joint>_x``, ``<joint>_y`` (in that
  order, intrinsic R = Rz·Rx·Ry) through massless intermediate links ``<joint>_z_link``, ``<joint>_x_link``;
  the final link keeps pybullet's name (``right_hip``...);
- knees and elbows stay one revolute joint about local z (limits -π..0 and 0..π);
- pybullet-only capsules become cylinders + spheres in the visual geometry; no collision geometry.

The sidecar JSON holds what URDF cannot: the named points (docs/retrieval.md §1 + the 15 HumanEva markers), the
per-link surface shapes the Python mesh is built from, their appearance groups, and the sole grids.

Run: ``.venv/bin/python scripts/make_rig_urdf.py`` (rewrites both files; deterministic).
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import pybullet_data

SCALE = 0.25
ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "torchtrack" / "assets"  # the package data in the source tree (the top-level assets/ links here)
OUT_URDF = ASSETS / "humanoid.urdf"
OUT_JSON = ASSETS / "humanoid.rig.json"

# Anatomical ranges (radians) of the spherical components, in each joint's DeepMimic frame (limbs: y along the
# bone towards the parent, z lateral, x forward; the side's +z is the body's left). z = flexion (+ forward),
# x = ab/adduction (right side: negative = abduction; left side mirrored), y = twist about the bone. Wide
# enough that every frame of the clips the project uses (humanoid3d_walk, humanoid3d_run, walker/*) lies
# inside with >= 15 degrees to spare (tests/test_rig.py checks it); the acrobatic clips may leave them.
D = math.radians
SPHERICAL_LIMITS = {
    "chest": {"z": (-D(60), D(60)), "x": (-D(45), D(45)), "y": (-D(60), D(60))},
    "neck": {"z": (-D(70), D(70)), "x": (-D(50), D(50)), "y": (-D(80), D(80))},
    "right_hip": {"z": (-D(45), D(130)), "x": (-D(60), D(40)), "y": (-D(60), D(60))},
    "left_hip": {"z": (-D(45), D(130)), "x": (-D(40), D(60)), "y": (-D(60), D(60))},
    "right_ankle": {"z": (-D(70), D(70)), "x": (-D(45), D(45)), "y": (-D(45), D(45))},
    "left_ankle": {"z": (-D(70), D(70)), "x": (-D(45), D(45)), "y": (-D(45), D(45))},
    "right_shoulder": {"z": (-D(120), D(180)), "x": (-D(180), D(45)), "y": (-D(120), D(120))},
    "left_shoulder": {"z": (-D(120), D(180)), "x": (-D(45), D(180)), "y": (-D(120), D(120))},
}
HINGE_LIMITS = {"knee": (-math.pi, 0.0), "elbow": (0.0, math.pi)}


def read_source() -> ET.Element:
    path = Path(pybullet_data.getDataPath()) / "humanoid" / "humanoid.urdf"
    text = path.read_bytes().rstrip(b"\0").decode()
    return ET.fromstring(text)


def vec(s: str) -> list[float]:
    return [float(v) for v in s.split()]


def fmt(v) -> str:
    return " ".join(f"{x:.9g}" for x in v)


def scaled(v) -> list[float]:
    return [round(x * SCALE, 9) for x in v]


def sub(parent, tag, **attrs):
    return ET.SubElement(parent, tag, {k: str(v) for k, v in attrs.items()})


def add_link(robot, name, visuals=()):
    link = sub(robot, "link", name=name)
    for xyz, rpy, kind, dims in visuals:
        vis = sub(link, "visual")
        sub(vis, "origin", xyz=fmt(xyz), rpy=fmt(rpy))
        geom = sub(vis, "geometry")
        sub(geom, kind, **dims)
    return link


def add_joint(robot, name, kind, parent, child, xyz=(0, 0, 0), rpy=(0, 0, 0), axis=None, limit=None):
    j = sub(robot, "joint", name=name, type=kind)
    sub(j, "parent", link=parent)
    sub(j, "child", link=child)
    sub(j, "origin", xyz=fmt(xyz), rpy=fmt(rpy))
    if axis is not None:
        sub(j, "axis", xyz=fmt(axis))
    if limit is not None:
        sub(j, "limit", lower=f"{limit[0]:.9g}", upper=f"{limit[1]:.9g}", effort="1000", velocity="10")
    return j


def main() -> None:
    src = read_source()
    links = {l.get("name"): l for l in src.findall("link")}
    joints = src.findall("joint")

    # --- per-link shapes (scaled collision shapes of the source) -------------------------------------------
    shapes: dict[str, list[dict]] = {}
    for name, link in links.items():
        for col in link.findall("collision"):
            xyz = scaled(vec(col.find("origin").get("xyz")))
            g = col.find("geometry")[0]
            if g.tag == "sphere":
                shapes.setdefault(name, []).append(
                    {"type": "sphere", "center": xyz, "radius": round(float(g.get("radius")) * SCALE, 9)})
            elif g.tag == "capsule":  # along the link's y axis in the source (rpy -90° about x)
                half = float(g.get("length")) * SCALE / 2
                shapes.setdefault(name, []).append(
                    {"type": "capsule", "a": [xyz[0], xyz[1] + half, xyz[2]],
                     "b": [xyz[0], xyz[1] - half, xyz[2]], "radius": round(float(g.get("radius")) * SCALE, 9)})
            elif g.tag == "box":
                shapes.setdefault(name, []).append(
                    {"type": "box", "center": xyz, "size": scaled(vec(g.get("size")))})

    # --- the URDF -------------------------------------------------------------------------------------------
    robot = ET.Element("robot", name="torchtrack_humanoid")
    robot.append(ET.Comment(" generated by scripts/make_rig_urdf.py from pybullet_data/humanoid/humanoid.urdf "
                            "(x 0.25, metres, z-up); do not edit by hand "))
    add_link(robot, "base")
    prev = "base"
    for name, axis in [("root_tx", (1, 0, 0)), ("root_ty", (0, 1, 0)), ("root_tz", (0, 0, 1))]:
        add_link(robot, f"{name}_link")
        add_joint(robot, name, "prismatic", prev, f"{name}_link", axis=axis, limit=(-1000, 1000))
        prev = f"{name}_link"
    for name, axis in [("root_rz", (0, 0, 1)), ("root_ry", (0, 1, 0)), ("root_rx", (1, 0, 0))]:
        add_link(robot, f"{name}_link")
        add_joint(robot, name, "revolute", prev, f"{name}_link", axis=axis, limit=(-1000, 1000))
        prev = f"{name}_link"

    def visuals(name):
        out = []
        for s in shapes.get(name, []):
            if s["type"] == "sphere":
                out.append((s["center"], (0, 0, 0), "sphere", {"radius": s["radius"]}))
            elif s["type"] == "box":
                out.append((s["center"], (0, 0, 0), "box", {"size": fmt(s["size"])}))
            else:
                c = [(a + b) / 2 for a, b in zip(s["a"], s["b"])]
                out.append((c, (math.pi / 2, 0, 0), "cylinder",
                            {"radius": s["radius"], "length": f"{abs(s['a'][1] - s['b'][1]):.9g}"}))
                for end in (s["a"], s["b"]):
                    out.append((end, (0, 0, 0), "sphere", {"radius": s["radius"]}))
        return out

    add_link(robot, "root", visuals("root"))
    add_joint(robot, "root_frame", "fixed", prev, "root", rpy=(math.pi / 2, 0, 0))

    for j in joints:
        name, kind = j.get("name"), j.get("type")
        if name == "root":
            continue
        parent, child = j.find("parent").get("link"), j.find("child").get("link")
        xyz = scaled(vec(j.find("origin").get("xyz")))
        if kind == "spherical":
            lim = SPHERICAL_LIMITS[name]
            p = parent
            for k, (ax, axis) in enumerate([("z", (0, 0, 1)), ("x", (1, 0, 0)), ("y", (0, 1, 0))]):
                c = child if ax == "y" else f"{name}_{ax}_link"
                if ax != "y":
                    add_link(robot, c)
                else:
                    add_link(robot, c, visuals(child))
                add_joint(robot, f"{name}_{ax}", "revolute", p, c, xyz=xyz if k == 0 else (0, 0, 0),
                          axis=axis, limit=lim[ax])
                p = c
        elif kind == "revolute":
            add_link(robot, child, visuals(child))
            lim = HINGE_LIMITS["knee" if "knee" in name else "elbow"]
            add_joint(robot, name, "revolute", parent, child, xyz=xyz, axis=vec(j.find("axis").get("xyz")),
                      limit=lim)
        elif kind == "fixed":
            add_link(robot, child, visuals(child))
            add_joint(robot, name, "fixed", parent, child, xyz=xyz)
        else:
            raise SystemExit(f"unexpected joint type {kind!r} for {name}")

    ET.indent(robot)
    OUT_URDF.parent.mkdir(parents=True, exist_ok=True)
    OUT_URDF.write_text('<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n")

    # --- named points (link, offset in the link frame; all link frames are DeepMimic's y-up frames) ----------
    joint_xyz = {j.get("name"): scaled(vec(j.find("origin").get("xyz"))) for j in joints}
    head = shapes["neck"][0]
    foot = shapes["right_ankle"][0]
    foot_front = round(foot["center"][0] + foot["size"][0] / 2, 9)
    points = {"root": ["root", [0, 0, 0]]}
    for side, s in (("l", "left"), ("r", "right")):
        points.update({
            f"{s[0]}hip": [f"{s}_hip", [0, 0, 0]], f"{s[0]}knee": [f"{s}_knee", [0, 0, 0]],
            f"{s[0]}ankle": [f"{s}_ankle", [0, 0, 0]],
            f"{s[0]}toes": [f"{s}_ankle", [foot_front, foot["center"][1], 0.0]],
            f"{s[0]}shoulder": [f"{s}_shoulder", [0, 0, 0]], f"{s[0]}elbow": [f"{s}_elbow", [0, 0, 0]],
            f"{s[0]}wrist": [f"{s}_wrist", [0, 0, 0]], f"{s[0]}fingers": [f"{s}_wrist", [0, -0.10, 0]],
            f"{s[0]}clavicle": ["neck", [0, 0, 0]],
        })
    points.update({
        "belly": ["root", [0, round(joint_xyz["chest"][1] / 2, 9), 0]],
        "chest": ["chest", [0, 0, 0]],
        "neck": ["neck", [0, 0, 0]],
        "head": ["neck", head["center"]],
        "headtop": ["neck", [0, round(head["center"][1] + head["radius"], 9), 0]],
    })
    feature_points = ["root", "lhip", "lknee", "lankle", "ltoes", "rhip", "rknee", "rankle", "rtoes", "belly",
                      "chest", "neck", "head", "headtop", "lshoulder", "lelbow", "lwrist", "lfingers",
                      "rshoulder", "relbow", "rwrist", "rfingers", "lclavicle", "rclavicle"]
    markers = {"pelvis": "root", "thorax": "neck", "lshoulder": "lshoulder", "lelbow": "lelbow",
               "lwrist": "lwrist", "rshoulder": "rshoulder", "relbow": "relbow", "rwrist": "rwrist",
               "lhip": "lhip", "lknee": "lknee", "lankle": "lankle", "rhip": "rhip", "rknee": "rknee",
               "rankle": "rankle", "head": "headtop"}

    # --- surface shapes for the mesh: the source's collision shapes, torso spheres widened to ellipsoids, a
    # waist between the pelvis and chest spheres, a neck, and hands reaching the finger points --------------
    def ellipsoid(center, radii):
        return {"type": "ellipsoid", "center": center, "radii": radii}

    r_root, r_chest = shapes["root"][0], shapes["chest"][0]
    chest_y = joint_xyz["chest"][1]
    surface = {
        "root": [("trousers", ellipsoid(r_root["center"], [0.085, r_root["radius"], 0.115])),
                 ("shirt", {"type": "capsule", "a": [0, r_root["center"][1] + 0.02, 0],
                            "b": [0, chest_y + 0.02, 0], "radius": 0.085, "scale": [0.9, 1.0, 1.15]})],
        "chest": [("shirt", ellipsoid(r_chest["center"], [0.10, r_chest["radius"], 0.14]))],
        "neck": [("skin", {"type": "capsule", "a": [0, 0.0, 0], "b": [0, 0.08, 0], "radius": 0.045}),
                 ("skin", head)],
    }
    group_of = {"hip": "trousers", "knee": "trousers", "ankle": "shoes", "shoulder": "shirt",
                "elbow": "skin", "wrist": "skin"}
    for s in ("left", "right"):
        for part in ("hip", "knee", "ankle", "shoulder", "elbow"):
            surface[f"{s}_{part}"] = [(group_of[part], shapes[f"{s}_{part}"][0])]
        surface[f"{s}_wrist"] = [("skin", {"type": "capsule", "a": [0, 0, 0], "b": [0, -0.075, 0],
                                           "radius": 0.038})]

    # sole grid: 2 x 3 points on the bottom face of each foot box, inset 1 cm from the edges
    sole = {}
    cx, cy, cz = foot["center"]
    sx, sy, sz = foot["size"]
    for s in ("left", "right"):
        sole[s] = {"link": f"{s}_ankle", "points": [
            [round(cx + u * (sx / 2 - 0.01), 9), round(cy - sy / 2, 9), round(cz + w * (sz / 2 - 0.01), 9)]
            for u in (-1.0, 0.0, 1.0) for w in (-1.0, 1.0)]}

    table = {
        "comment": "generated by scripts/make_rig_urdf.py; offsets in metres in the named link's frame",
        "urdf": OUT_URDF.name,
        "points": {k: {"link": v[0], "offset": v[1]} for k, v in points.items()},
        "feature_points": feature_points,
        "markers": markers,
        "group_names": ["skin", "shirt", "trousers", "shoes"],
        "shapes": [{"link": link, "group": g, **shape} for link, lst in surface.items() for g, shape in lst],
        "sole": sole,
    }
    OUT_JSON.write_text(json.dumps(table, indent=1) + "\n")
    print(f"wrote {OUT_URDF} and {OUT_JSON}")


if __name__ == "__main__":
    main()

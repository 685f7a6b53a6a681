"""Does torchtrack's BVH export come into Blender with the tracked joint positions? Imports the BVH with Blender's
own importer, evaluates the armature at every frame and measures each bone head (and each leaf bone's tail, the
End Site) against the joint positions of the same run's TRC or CSV export.

Setup (once; Blender's Python module, bpy 5.x, needs Python 3.11 and is a ~1 GB install — keep it out of the
project's .venv)::

    python3.11 -m venv bpy_venv && bpy_venv/bin/pip install bpy numpy

Run (from a clone; the script imports only bpy, numpy and the standard library, not torchtrack)::

    torchtrack export RUN --format bvh && torchtrack export RUN --format trc      # or --format csv
    bpy_venv/bin/python scripts/blender_check.py RUN/export/X.bvh RUN/export/X.trc [--out result.json]

Exit status 0 when every distance is within --tol-mm (default 1 mm), 1 when not, 2 on bad input.

What is compared. The BVH's 15 joints are the rig's link origins — the joint centres — and its five End Sites
the head top, toes and finger tips; the TRC and CSV exports hold exactly those points (``JOINT_POINTS``,
``END_POINTS``: pelvis = root joint, thorax = neck joint, head = head top), so the reference is the export
itself, not a recomputation. The import uses the importer's defaults where they are what the file wants:
Forward −Z, Up Y (maps the file's Y-up to Blender's Z-up: Blender (x, y, z) = BVH (X, −Z, Y)), Scale 1 (the
file is in metres), rotation mode Native (the file's Euler orders), Start Frame 1, no FPS scaling, and the
scene's frame rate set from the file's Frame Time. Blender frame ``start + i`` is then the file's frame i, the
TRC's Frame# i + 1 (with start 1: the same number) and the CSV's row i.

Frames. The TRC is in the BVH's own Y-up frame, so its points go through the same axis mapping. The CSV is in
the calibration's frame, which is what Blender shows for a z-up calibration (the BVH is that frame turned
(x, z, −y), the importer turns it back); for a y-up calibration the BVH is the calibration's frame as it is —
pass ``--csv-up y`` there.

Besides the headline figure (Blender vs the export) the JSON has two diagnostics that tell where a difference
comes from: Blender vs a forward kinematics of the BVH text written here (``bvh_fk``: the importer's reading of
the file), and that forward kinematics vs the export (the file's content), and the mean error with the reference
shifted by ±1 frame (an indexing slip shows as a smaller shifted figure).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

# BVH joint -> the exported point at that joint (TRC/CSV names)
JOINT_POINTS: dict[str, str] = {
    "pelvis": "pelvis", "chest": "chest", "neck": "thorax",
    "right_shoulder": "rshoulder", "right_elbow": "relbow", "right_wrist": "rwrist",
    "left_shoulder": "lshoulder", "left_elbow": "lelbow", "left_wrist": "lwrist",
    "right_hip": "rhip", "right_knee": "rknee", "right_ankle": "rankle",
    "left_hip": "lhip", "left_knee": "lknee", "left_ankle": "lankle",
}
# leaf BVH joint -> the exported point at its End Site
END_POINTS: dict[str, str] = {"neck": "head", "right_wrist": "rfingers", "left_wrist": "lfingers",
                              "right_ankle": "rtoes", "left_ankle": "ltoes"}
# Blender's world from the file's Y-up frame under the importer's Forward -Z, Up Y: (X, Y, Z) -> (X, -Z, Y)
BLENDER_FROM_BVH = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


class CheckError(Exception):
    """A bad input file: the message says which file and what."""


# ------------------------------------------------------------------------------------------- BVH, no Blender
def parse_bvh(text: str, source: str = "BVH") -> dict:
    """A BVH file -> {"joints": [{"name", "parent" (index or -1), "offset" (3,), "channels" [str],
    "end" (3,) or None}], "frames": (T, C) float64, "frame_time": float}."""
    tok = text.split()
    pos = 0

    def take() -> str:
        nonlocal pos
        if pos >= len(tok):
            raise CheckError(f"{source}: ends inside the HIERARCHY")
        pos += 1
        return tok[pos - 1]

    def expect(word: str) -> None:
        got = take()
        if got.upper() != word.upper():
            raise CheckError(f"{source}: expected {word!r}, got {got!r} (token {pos})")

    def vec3() -> np.ndarray:
        return np.array([float(take()) for _ in range(3)])

    joints: list[dict] = []

    def joint(parent: int) -> None:
        name = take()
        expect("{")
        expect("OFFSET")
        k = len(joints)
        joints.append({"name": name, "parent": parent, "offset": vec3(), "channels": [], "end": None})
        expect("CHANNELS")
        joints[k]["channels"] = [take() for _ in range(int(take()))]
        while True:
            word = take()
            if word == "}":
                return
            if word.upper() == "JOINT":
                joint(k)
            elif word.upper() == "END":
                take()                                          # "Site"
                expect("{")
                expect("OFFSET")
                joints[k]["end"] = vec3()
                expect("}")
            else:
                raise CheckError(f"{source}: unexpected {word!r} in joint {name}")

    expect("HIERARCHY")
    expect("ROOT")
    joint(-1)
    expect("MOTION")
    expect("Frames:")
    n = int(take())
    expect("Frame")
    expect("Time:")
    frame_time = float(take())
    n_ch = sum(len(j["channels"]) for j in joints)
    values = np.array([float(v) for v in tok[pos:]])
    if values.size != n * n_ch:
        raise CheckError(f"{source}: {values.size} motion values, expected {n} frames x {n_ch} channels")
    return {"joints": joints, "frames": values.reshape(n, n_ch), "frame_time": frame_time}


def _rot(axis: str, deg: np.ndarray) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    one, zero = np.ones_like(c), np.zeros_like(c)
    m = {"X": [[one, zero, zero], [zero, c, -s], [zero, s, c]],
         "Y": [[c, zero, s], [zero, one, zero], [-s, zero, c]],
         "Z": [[c, -s, zero], [s, c, zero], [zero, zero, one]]}[axis]
    return np.moveaxis(np.array(m), (0, 1), (-2, -1))


def bvh_fk(doc: dict) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Forward kinematics of a parsed BVH in the file's frame: ({joint: (T, 3)}, {joint: (T, 3) End Site}).
    The BVH convention: rotations multiply in the listed order, the root's position channels replace its OFFSET
    (which torchtrack writes as zero), a child sits at parent + R_parent · OFFSET."""
    frames = doc["frames"]
    T = len(frames)
    P: list[np.ndarray] = []
    G: list[np.ndarray] = []
    ends: dict[str, np.ndarray] = {}
    col = 0
    for j in doc["joints"]:
        R = np.broadcast_to(np.eye(3), (T, 3, 3))
        shift = None
        for c in j["channels"]:
            v = frames[:, col]
            col += 1
            if c.lower().endswith("position"):
                shift = np.zeros((T, 3)) if shift is None else shift
                shift[:, "XYZ".index(c[0].upper())] = v
            else:
                R = R @ _rot(c[0].upper(), v)
        if j["parent"] < 0:
            p = shift if shift is not None else np.broadcast_to(j["offset"], (T, 3))   # as Blender reads it
            g = R
        else:
            p = P[j["parent"]] + G[j["parent"]] @ j["offset"]
            p = p + (shift if shift is not None else 0)
            g = G[j["parent"]] @ R
        P.append(p)
        G.append(g)
        if j["end"] is not None:
            ends[j["name"]] = p + g @ j["end"]
    return {j["name"]: p for j, p in zip(doc["joints"], P)}, ends


# ------------------------------------------------------------------------------------------- the reference
def read_reference(path: Path, csv_up: str) -> dict:
    """The export's points in Blender's world frame: {"kind", "names" (N,), "X" (T, N, 3) m, "frames" (T,) 0-based,
    "time" (T,) s, "frame_note"}."""
    text = path.read_text()
    if path.suffix.lower() == ".trc":
        lines = text.split("\n")
        keys, vals = lines[1].split("\t"), lines[2].split("\t")
        meta = dict(zip(keys, vals))
        scale = {"m": 1.0, "mm": 1e-3}.get(meta.get("Units", "m").strip())
        if scale is None:
            raise CheckError(f"{path}: Units {meta.get('Units')!r}, expected m or mm")
        names = [n for n in lines[3].split("\t")[2:] if n]
        rows = np.array([[float(v) for v in r.split("\t") if v != ""] for r in lines[5:] if r.strip()])
        if rows.shape[1] != 2 + 3 * len(names):
            raise CheckError(f"{path}: {rows.shape[1]} columns for {len(names)} markers")
        X = rows[:, 2:].reshape(len(rows), len(names), 3) * scale @ BLENDER_FROM_BVH.T
        return {"kind": "trc", "names": names, "X": X, "frames": rows[:, 0].astype(int) - 1, "time": rows[:, 1],
                "frame_note": "TRC: the BVH's Y-up frame, through the importer's axis mapping (X, -Z, Y)"}
    if path.suffix.lower() == ".csv":
        rows = list(csv.reader(text.splitlines()))
        header, data = rows[0], np.array(rows[1:], dtype=np.float64)
        names = [h[:-2] for h in header if h.endswith("_x")]
        cols = [[header.index(f"{n}_{a}") for a in "xyz"] for n in names]
        X = np.stack([data[:, c] for c in cols], axis=1)
        if csv_up == "y":
            X = X @ BLENDER_FROM_BVH.T
            note = "CSV, y-up calibration: the BVH's frame as it is, through the importer's axis mapping"
        else:
            note = "CSV, z-up calibration: the calibration's frame, which the imported BVH stands in"
        return {"kind": "csv", "names": names, "X": X, "frames": data[:, header.index("frame")].astype(int),
                "time": data[:, header.index("time")], "frame_note": note}
    raise CheckError(f"{path}: expected a .trc or .csv export")


# ------------------------------------------------------------------------------------------- Blender
def blender_positions(bvh_path: Path, frame_start: int) -> dict:
    """Import ``bvh_path`` into an empty scene and evaluate it at every imported frame: {"heads": {bone: (T, 3)},
    "tails": {bone: (T, 3)}, "frames": [Blender frame numbers], "fps", "fps_base", "scene_range", "keyed_range",
    "keys", "import_s", "version"}."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    t0 = time.perf_counter()
    res = bpy.ops.import_anim.bvh(filepath=str(bvh_path), target="ARMATURE", global_scale=1.0,
                                  frame_start=frame_start, use_fps_scale=False, update_scene_fps=True,
                                  update_scene_duration=True, rotate_mode="NATIVE", axis_forward="-Z", axis_up="Y")
    import_s = time.perf_counter() - t0
    if res != {"FINISHED"}:
        raise CheckError(f"{bvh_path}: Blender's importer returned {res}")
    scene = bpy.context.scene
    arms = [o for o in scene.objects if o.type == "ARMATURE"]
    if len(arms) != 1:
        raise CheckError(f"{bvh_path}: expected one armature after the import, got {len(arms)}")
    arm = arms[0]
    keys = sorted({round(k.co[0], 6) for fc in _fcurves(arm) for k in fc.keyframe_points})
    if not keys:
        raise CheckError(f"{bvh_path}: the import has no keyframes")
    frames = list(range(int(round(keys[0])), int(round(keys[-1])) + 1))
    names = [b.name for b in arm.pose.bones]
    heads = {n: np.zeros((len(frames), 3)) for n in names}
    tails = {n: np.zeros((len(frames), 3)) for n in names}
    for i, f in enumerate(frames):
        scene.frame_set(f)
        ev = arm.evaluated_get(bpy.context.evaluated_depsgraph_get())
        M = np.array(ev.matrix_world)
        for n in names:
            pb = ev.pose.bones[n]
            heads[n][i] = M[:3, :3] @ np.array(pb.head) + M[:3, 3]
            tails[n][i] = M[:3, :3] @ np.array(pb.tail) + M[:3, 3]
    return {"heads": heads, "tails": tails, "frames": frames, "fps": scene.render.fps,
            "fps_base": scene.render.fps_base, "scene_range": [scene.frame_start, scene.frame_end],
            "keyed_range": [keys[0], keys[-1]], "keys": len(keys), "import_s": import_s,
            "version": bpy.app.version_string}


def _fcurves(obj):
    """The F-curves of an object's action (Blender 4.4+ layered actions, or the older flat list)."""
    ad = obj.animation_data
    if ad is None or ad.action is None:
        return []
    action = ad.action
    if hasattr(action, "fcurves") and len(getattr(action, "fcurves", [])):
        return list(action.fcurves)
    try:
        from bpy_extras import anim_utils
        bag = anim_utils.action_get_channelbag_for_slot(action, ad.action_slot)
        return list(bag.fcurves) if bag is not None else []
    except (ImportError, AttributeError):
        return []


# ------------------------------------------------------------------------------------------- comparison
def _stats(d_mm: np.ndarray, labels: list[str], frames: list[int]) -> dict:
    """{max_mm, mean_mm, worst {point, frame}, per_point {label: {max_mm, mean_mm}}} of (T, N) distances."""
    t, n = np.unravel_index(int(np.argmax(d_mm)), d_mm.shape)
    return {"max_mm": float(d_mm.max()), "mean_mm": float(d_mm.mean()),
            "worst": {"point": labels[n], "blender_frame": int(frames[t])},
            "per_point": {lab: {"max_mm": float(d_mm[:, k].max()), "mean_mm": float(d_mm[:, k].mean())}
                          for k, lab in enumerate(labels)}}


def check(bvh_path: Path, ref_path: Path, frame_start: int = 1, csv_up: str = "z", tol_mm: float = 1.0) -> dict:
    doc = parse_bvh(bvh_path.read_text(), str(bvh_path))
    names = [j["name"] for j in doc["joints"]]
    missing = [n for n in JOINT_POINTS if n not in names]
    if missing:
        raise CheckError(f"{bvh_path}: no joints {missing} (not a torchtrack BVH?)")
    ref = read_reference(ref_path, csv_up)
    need = list(JOINT_POINTS.values()) + list(END_POINTS.values())
    absent = [p for p in need if p not in ref["names"]]
    if absent:
        raise CheckError(f"{ref_path}: no points {absent}")
    T_file = len(doc["frames"])
    if len(ref["X"]) != T_file:
        raise CheckError(f"{ref_path}: {len(ref['X'])} frames, the BVH {T_file}")
    col = {n: k for k, n in enumerate(ref["names"])}
    want_j = ref["X"][:, [col[JOINT_POINTS[n]] for n in JOINT_POINTS]]                # (T, 15, 3)
    want_e = ref["X"][:, [col[END_POINTS[n]] for n in END_POINTS]]                    # (T, 5, 3)

    fk_j, fk_e = bvh_fk(doc)
    fk_j = np.stack([fk_j[n] for n in JOINT_POINTS], axis=1) @ BLENDER_FROM_BVH.T
    fk_e = np.stack([fk_e[n] for n in END_POINTS], axis=1) @ BLENDER_FROM_BVH.T

    b = blender_positions(bvh_path, frame_start)
    from bpy_extras.io_utils import axis_conversion
    mapping = np.array(axis_conversion(from_forward="-Z", from_up="Y").to_3x3())
    if not np.allclose(mapping, BLENDER_FROM_BVH):
        raise CheckError(f"Blender's axis conversion for Forward -Z, Up Y is {mapping.tolist()}, not the "
                         f"{BLENDER_FROM_BVH.tolist()} this script assumes")
    missing = [n for n in JOINT_POINTS if n not in b["heads"]]
    if missing:
        raise CheckError(f"{bvh_path}: Blender made no bones {missing}")
    frames = b["frames"]
    # Blender frame f <-> file frame f - frame_start; compare on the frames both have
    idx = np.array([f - frame_start for f in frames])
    ok = (idx >= 0) & (idx < T_file)
    frames = [f for f, o in zip(frames, ok) if o]
    idx = idx[ok]
    got_j = np.stack([b["heads"][n] for n in JOINT_POINTS], axis=1)[ok]
    got_e = np.stack([b["tails"][n] for n in END_POINTS], axis=1)[ok]
    mm = lambda a, c: 1000.0 * np.linalg.norm(a - c, axis=-1)                          # noqa: E731
    joint_labels = [f"{n} ({JOINT_POINTS[n]})" for n in JOINT_POINTS]
    end_labels = [f"{n} End Site ({END_POINTS[n]})" for n in END_POINTS]
    d_j, d_e = mm(got_j, want_j[idx]), mm(got_e, want_e[idx])
    shifted = {}
    for s in (-1, 1):
        k = idx + s
        v = (k >= 0) & (k < T_file)
        shifted[f"{s:+d}"] = float(mm(got_j[v], want_j[k[v]]).mean())
    fps = b["fps"] / b["fps_base"]
    out = {
        "bvh": str(bvh_path), "reference": str(ref_path), "reference_kind": ref["kind"],
        "reference_frame": ref["frame_note"], "blender_version": b["version"],
        "import": {"axis_forward": "-Z", "axis_up": "Y", "global_scale": 1.0, "rotate_mode": "NATIVE",
                   "frame_start": frame_start, "use_fps_scale": False, "update_scene_fps": True,
                   "seconds": round(b["import_s"], 3)},
        "file": {"frames": T_file, "frame_time": doc["frame_time"], "fps": 1.0 / doc["frame_time"]},
        "blender": {"frames": len(b["frames"]), "keyed_frames": b["keys"], "keyed_range": b["keyed_range"],
                    "scene_range": b["scene_range"], "fps": fps, "render_fps": b["fps"],
                    "fps_base": b["fps_base"]},
        "compared_frames": len(frames),
        "joints": {"count": len(JOINT_POINTS), **_stats(d_j, joint_labels, frames)},
        "end_sites": {"count": len(END_POINTS), **_stats(d_e, end_labels, frames)},
        "all_points": {"max_mm": float(max(d_j.max(), d_e.max())),
                       "mean_mm": float(np.concatenate([d_j, d_e], axis=1).mean())},
        "diagnostics": {
            "blender_vs_bvh_fk_max_mm": float(max(mm(got_j, fk_j[idx]).max(), mm(got_e, fk_e[idx]).max())),
            "bvh_fk_vs_reference_max_mm": float(max(mm(fk_j, want_j).max(), mm(fk_e, want_e).max())),
            "joints_mean_mm_with_reference_shifted": shifted,
            "reference_first_frame_0based": int(ref["frames"][0]),
        },
        "tol_mm": tol_mm,
    }
    out["file"]["frame_rate_matches"] = bool(abs(fps - out["file"]["fps"]) < 1e-6 * out["file"]["fps"])
    out["pass"] = bool(out["all_points"]["max_mm"] <= tol_mm and len(b["frames"]) == T_file
                       and out["file"]["frame_rate_matches"])
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bvh", type=Path, help="the run's BVH export (torchtrack export RUN --format bvh)")
    p.add_argument("reference", type=Path, help="the same run's TRC or CSV export")
    p.add_argument("--out", type=Path, help="write the result as JSON here")
    p.add_argument("--frame-start", type=int, default=1, help="the importer's Start Frame (default 1)")
    p.add_argument("--csv-up", choices=("z", "y"), default="z",
                   help="the calibration's up axis, for a CSV reference (default z)")
    p.add_argument("--tol-mm", type=float, default=1.0, help="pass when every distance is within this (1 mm)")
    args = p.parse_args(argv)
    try:
        import bpy  # noqa: F401
    except ImportError:
        print("blender_check: no bpy in this Python; run it with the bpy venv's python (see the docstring: "
              "python3.11 -m venv bpy_venv && bpy_venv/bin/pip install bpy numpy)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        for f in (args.bvh, args.reference):
            if not f.is_file():
                raise CheckError(f"{f}: no such file")
        res = check(args.bvh, args.reference, args.frame_start, args.csv_up, args.tol_mm)
    except (CheckError, ValueError, IndexError) as e:
        print(f"blender_check: {e}", file=sys.stderr)
        return 2
    res["seconds"] = round(time.perf_counter() - t0, 3)
    j, e, bl = res["joints"], res["end_sites"], res["blender"]
    print(f"Blender {res['blender_version']}: {bl['frames']} frames (scene {bl['scene_range'][0]}-"
          f"{bl['scene_range'][1]}) at {bl['fps']:.6g} fps; the file has {res['file']['frames']} at "
          f"{res['file']['fps']:.6g} fps")
    print(f"bone heads vs {res['reference_kind'].upper()} joint centres ({j['count']} joints x "
          f"{res['compared_frames']} frames): max {j['max_mm']:.4f} mm (worst {j['worst']['point']}, frame "
          f"{j['worst']['blender_frame']}), mean {j['mean_mm']:.4f} mm")
    print(f"leaf bone tails vs End Site points ({e['count']}): max {e['max_mm']:.4f} mm, mean {e['mean_mm']:.4f} mm")
    d = res["diagnostics"]
    print(f"diagnostics: Blender vs BVH FK max {d['blender_vs_bvh_fk_max_mm']:.4f} mm; BVH FK vs export max "
          f"{d['bvh_fk_vs_reference_max_mm']:.4f} mm; reference shifted -1/+1 frame: mean "
          f"{d['joints_mean_mm_with_reference_shifted']['-1']:.2f} / "
          f"{d['joints_mean_mm_with_reference_shifted']['+1']:.2f} mm")
    print(("PASS" if res["pass"] else "FAIL") + f" (tolerance {res['tol_mm']} mm)")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0 if res["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())

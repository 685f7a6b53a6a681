"""BVH (Biovision hierarchy) of the rig: the skeleton and motion format Blender imports (File → Import →
Motion Capture (.bvh)), as do most animation tools.

Skeleton: one BVH joint per body link (``torchtrack.rig.BODY_LINKS``), named like the link except the root,
``pelvis``, parented as in the URDF (pelvis → chest → neck; pelvis → hips → knees → ankles; chest → shoulders →
elbows → wrists), with an End Site at the head top (neck), the toes (ankles) and the finger tips (wrists). The
OFFSETs are the rig's joint offsets in its zero pose — for a subject's body rig (``Rig.load("body.json")``),
that body's segment lengths — so the rest pose is the rig's zero pose: standing, arms down, facing +X. The
root's OFFSET is zero and its position channels hold the pelvis' position itself, which is how Blender reads
them (it subtracts the root's rest offset) and how readers that add the offset read them too.

Units: metres. Blender's importer maps one BVH unit to one Blender unit (1 m) at its default Scale 1.0, so the
skeleton comes in life-size without touching the importer's options. BVH has no unit field (and Blender's
importer refuses anything before ``HIERARCHY``), so the file cannot say so itself: the numbers do (a thigh of
0.4).

Axes: Y-up, as Blender's importer assumes by default. The file's frame is ``frame_from_internal`` @ the
tracker's z-up frame; ``torchtrack.export.export_run`` passes the calibration's frame turned Y-up,
(X, Y, Z) = (x, z, −y) — the inverse of Blender's default import axes (Forward −Z, Up Y), so in Blender the
motion stands in the calibration's z-up frame again.

Channels (degrees; BVH's convention: the rotations multiply in the listed order, R = R_1 · R_2 · R_3, mapping
the joint's frame into its parent's): the root ``Xposition Yposition Zposition Yrotation Zrotation
Xrotation``, every other joint ``Zrotation Xrotation Yrotation``. Under the standard Y-up turn the BVH joint
frames are the rig's DeepMimic link frames (x forward, y up, z right), so a spherical joint's channels are its
pose angles (z, x, y), a knee's or elbow's its angle about Z, and the root's (root_rz, −root_ry, root_rx), wherever
the middle angle is within ±90°. They are not copied from the pose, though: each joint's rotation relative to
its BVH parent is computed from the link transforms and decomposed (``euler_from_matrix``, robust at gimbal
lock), so forward kinematics of the file reproduces the rig's joint positions for any pose and any frame.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import torch

from torchtrack.core import InputError
from torchtrack.rig import BODY_LINKS

ROOT_CHANNELS: tuple[str, ...] = ("Xposition", "Yposition", "Zposition", "Yrotation", "Zrotation", "Xrotation")
JOINT_CHANNELS: tuple[str, ...] = ("Zrotation", "Xrotation", "Yrotation")
ROOT_ORDER, JOINT_ORDER = "YZX", "ZXY"
# BVH joint name of a body link (others keep the link's name)
JOINT_NAMES: dict[str, str] = {"root": "pelvis"}
# leaf body link -> the rig point its End Site ends at
END_SITES: dict[str, str] = {"neck": "headtop", "right_ankle": "rtoes", "left_ankle": "ltoes",
                             "right_wrist": "rfingers", "left_wrist": "lfingers"}
_AXIS = {"X": 0, "Y": 1, "Z": 2}


@dataclass(frozen=True)
class BvhJoint:
    """One joint of the BVH skeleton: ``name`` in the file, the body ``link`` it follows, ``parent`` (index into
    the skeleton list, −1 for the root) and ``end_site`` (a rig point name, or None when it has children)."""

    name: str
    link: str
    parent: int
    end_site: str | None


def skeleton(rig) -> list[BvhJoint]:
    """The BVH joints of ``rig`` in the file's (depth-first) order: each body link's parent is its nearest body
    link ancestor in the rig's URDF; children keep the URDF's order."""
    robot = ET.fromstring(rig.nominal_urdf_text)
    parent_of: dict[str, str] = {}
    order: list[str] = []
    for j in robot.findall("joint"):
        child, parent = j.find("child").get("link"), j.find("parent").get("link")
        parent_of[child] = parent
        order.append(child)
    body = set(BODY_LINKS)

    def body_parent(link: str) -> str | None:
        cur = parent_of.get(link)
        while cur is not None and cur not in body:
            cur = parent_of.get(cur)
        return cur

    children: dict[str, list[str]] = {b: [] for b in BODY_LINKS}
    roots = []
    for link in order:
        if link in body:
            p = body_parent(link)
            (children[p] if p is not None else roots).append(link)
    if roots != ["root"]:
        raise InputError(str(rig.urdf_path), "link root", f"expected the one root body link, got {roots}")
    out: list[BvhJoint] = []

    def visit(link: str, parent: int) -> None:
        k = len(out)
        out.append(BvhJoint(JOINT_NAMES.get(link, link), link, parent,
                            None if children[link] else END_SITES.get(link)))
        for c in children[link]:
            visit(c, k)

    visit("root", -1)
    return out


def euler_from_matrix(R: np.ndarray, order: str) -> np.ndarray:
    """Tait–Bryan angles of rotation matrices: R = R_a(θ1) · R_b(θ2) · R_c(θ3) for ``order`` = "abc" (e.g.
    "ZXY"), with θ2 in [−90°, 90°] and θ1, θ3 in (−180°, 180°].

    Robust: θ2 from atan2 (not asin of a value that rounding may push past 1) and, at gimbal lock (cos θ2 < 1e−9,
    where only θ1 ± θ3 is defined), θ3 = 0 and θ1 from the entries that still determine it.

    Args:
        R: (..., 3, 3) rotation matrices.  order: three distinct axes of "XYZ".
    Returns:
        (..., 3) radians, in ``order``.
    """
    i, j, k = (_AXIS[a] for a in order.upper())
    s = 1.0 if (j - i) % 3 == 1 else -1.0          # cyclic orders (XYZ, YZX, ZXY) vs the others
    R = np.asarray(R, dtype=np.float64)
    cb = np.hypot(R[..., i, i], R[..., i, j])
    b = np.arctan2(s * R[..., i, k], cb)
    a = np.arctan2(-s * R[..., j, k], R[..., k, k])
    c = np.arctan2(-s * R[..., i, j], R[..., i, i])
    lock = cb < 1e-9
    a = np.where(lock, np.arctan2(s * R[..., k, j], R[..., j, j]), a)
    c = np.where(lock, 0.0, c)
    return np.stack([a, b, c], axis=-1)


def matrix_from_euler(angles: np.ndarray, order: str) -> np.ndarray:
    """Inverse of ``euler_from_matrix``: (..., 3) radians in ``order`` -> (..., 3, 3) = R_a · R_b · R_c."""
    angles = np.asarray(angles, dtype=np.float64)
    out = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for n, axis in enumerate(order.upper()):
        ax = _AXIS[axis]
        u, v = (ax + 1) % 3, (ax + 2) % 3
        c, s = np.cos(angles[..., n]), np.sin(angles[..., n])
        E = np.zeros(angles.shape[:-1] + (3, 3))
        E[..., ax, ax] = 1.0
        E[..., u, u], E[..., u, v], E[..., v, u], E[..., v, v] = c, -s, s, c
        out = out @ E
    return out


def bvh_motion(rig, pose, frame_from_internal) -> dict:
    """The BVH skeleton and channel values of ``pose`` in the file's frame.

    Args:
        rig: the ``Rig`` the poses belong to.  pose: (T, P) in the tracker's z-up frame.
        frame_from_internal: (3, 3) rotation from the tracker's frame to the file's (Y-up) frame.
    Returns:
        {"joints": [BvhJoint] (J), "offsets": (J, 3) metres, "end_offsets": {joint index: (3,)},
         "channels": (T, 6 + 3 (J − 1)) root position (m) then rotations (degrees) in file order,
         "positions": (T, J, 3) the joints' positions in the file's frame (the link origins)}.
    """
    A = np.asarray(frame_from_internal, dtype=np.float64)
    joints = skeleton(rig)
    pose = torch.as_tensor(np.asarray(pose), dtype=torch.float64)
    if pose.dim() != 2 or pose.shape[1] != rig.n_params:
        raise InputError(None, "pose", f"expected shape (T, {rig.n_params}), got {tuple(pose.shape)}")
    idx = rig.link_index([j.link for j in joints])
    zero = torch.zeros(1, rig.n_params, dtype=torch.float64)
    T0 = rig.link_transforms(zero)[0, idx].numpy()                 # (J, 4, 4) rest pose
    Tt = rig.link_transforms(pose)[:, idx].numpy()                 # (T, J, 4, 4)
    parent = np.array([j.parent for j in joints])
    p0 = T0[:, :3, 3]
    offsets = np.zeros((len(joints), 3))
    offsets[1:] = (p0[1:] - p0[parent[1:]]) @ A.T
    ends = {k: j.end_site for k, j in enumerate(joints) if j.end_site is not None}
    end_offsets = {}
    if ends:
        tips = rig.points(zero, list(ends.values()))[0].numpy()    # (E, 3) rest positions of the end points
        for (k, _), tip in zip(ends.items(), tips):
            end_offsets[k] = A @ (tip - p0[k])
    # world rotation of each BVH joint in the file's frame: G_j = A · R_j(t) · R_j(0)ᵀ · Aᵀ (identity at rest)
    G = A @ Tt[..., :3, :3] @ np.swapaxes(T0[:, :3, :3], -1, -2) @ A.T          # (T, J, 3, 3)
    local = G.copy()
    local[:, 1:] = np.swapaxes(G[:, parent[1:]], -1, -2) @ G[:, 1:]
    root_angles = euler_from_matrix(local[:, 0], ROOT_ORDER)                     # (T, 3)
    joint_angles = euler_from_matrix(local[:, 1:], JOINT_ORDER)                  # (T, J-1, 3)
    positions = Tt[..., :3, 3] @ A.T                                             # (T, J, 3)
    channels = np.concatenate([positions[:, 0], np.degrees(root_angles),
                               np.degrees(joint_angles).reshape(len(pose), -1)], axis=1)
    return {"joints": joints, "offsets": offsets, "end_offsets": end_offsets, "channels": channels,
            "positions": positions}


def _f(v: float) -> str:
    return f"{0.0 if abs(v) < 5e-7 else v:.6f}"


def bvh_text(rig, pose, fps: float, frame_from_internal) -> str:
    """The BVH file of ``pose`` (module docstring): (T, P) poses at ``fps`` -> text, ``Frame Time: 1/fps``."""
    if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
        raise InputError(None, "fps", f"expected a positive frame rate, got {fps!r}")
    m = bvh_motion(rig, pose, frame_from_internal)
    joints, offsets, ends = m["joints"], m["offsets"], m["end_offsets"]
    children: dict[int, list[int]] = {k: [] for k in range(len(joints))}
    for k, j in enumerate(joints):
        if j.parent >= 0:
            children[j.parent].append(k)
    lines = ["HIERARCHY"]

    def write(k: int, depth: int) -> None:
        ind = "\t" * depth
        j = joints[k]
        lines.append(f"{ind}{'ROOT' if j.parent < 0 else 'JOINT'} {j.name}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}\tOFFSET {' '.join(_f(v) for v in offsets[k])}")
        ch = ROOT_CHANNELS if j.parent < 0 else JOINT_CHANNELS
        lines.append(f"{ind}\tCHANNELS {len(ch)} {' '.join(ch)}")
        for c in children[k]:
            write(c, depth + 1)
        if not children[k]:
            lines.append(f"{ind}\tEnd Site")
            lines.append(f"{ind}\t{{")
            lines.append(f"{ind}\t\tOFFSET {' '.join(_f(v) for v in ends.get(k, np.zeros(3)))}")
            lines.append(f"{ind}\t}}")
        lines.append(f"{ind}}}")

    write(0, 0)
    ch = m["channels"]
    ch = np.where(np.abs(ch) < 5e-7, 0.0, ch)
    lines += ["MOTION", f"Frames: {len(ch)}", f"Frame Time: {1.0 / fps:.10g}"]
    fmt = " ".join(["%.6f"] * ch.shape[1])
    lines += [fmt % tuple(row) for row in ch]
    return "\n".join(lines) + "\n"

"""Pose vector <-> rotation groups, with batched quaternion helpers (x, y, z, w order, float64 torch).

The pose vector (see ``torchtrack.rig``) holds three kinds of entries:
- the root translation (3, linear),
- rotations given as Euler triplets: the root (``root_rz, root_ry, root_rx``: R = Rz·Ry·Rx) and every
  spherical joint (``<j>_z, <j>_x, <j>_y``: R = Rz·Rx·Ry),
- hinge angles (knees, elbows; linear).
Interpolation, blending and mirroring act on quaternions of the rotation groups, never on Euler angles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from torchtrack.rig import PARAM_NAMES, SPHERICAL

ROOT_T = [PARAM_NAMES.index(n) for n in ("root_tx", "root_ty", "root_tz")]
# rotation groups: (name, parameter indices in Euler order, scipy intrinsic sequence)
ROT_GROUPS: list[tuple[str, list[int], str]] = [("root", [PARAM_NAMES.index(n) for n in
                                                          ("root_rz", "root_ry", "root_rx")], "ZYX")]
ROT_GROUPS += [(j, [PARAM_NAMES.index(f"{j}_{a}") for a in "zxy"], "ZXY") for j in SPHERICAL]
HINGES = [PARAM_NAMES.index(n) for n in ("right_knee", "right_elbow", "left_knee", "left_elbow")]


@dataclass
class PoseParts:
    """A pose sequence split by kind: trans (T, 3), quats (T, G, 4) xyzw in ROT_GROUPS order, hinge (T, 4)."""
    trans: torch.Tensor
    quats: torch.Tensor
    hinge: torch.Tensor


def split_pose(pose: torch.Tensor) -> PoseParts:
    """(T, P) float64 -> PoseParts (quaternions made sign-continuous along T)."""
    p = pose.detach().cpu().numpy().astype(np.float64)
    quats = np.stack([Rotation.from_euler(seq, p[:, idx]).as_quat() for _, idx, seq in ROT_GROUPS], axis=1)
    quats = make_continuous(torch.from_numpy(quats))
    return PoseParts(pose[:, ROOT_T].clone(), quats, pose[:, HINGES].clone())


ROT_COLUMNS = [i for _, idx, _ in ROT_GROUPS for i in idx]


def unwrap_angles(pose: torch.Tensor) -> torch.Tensor:
    """Make every Euler column continuous along T (adding 2π to one Euler angle keeps the rotation)."""
    pose = pose.clone()
    pose[:, ROT_COLUMNS] = torch.from_numpy(np.unwrap(pose[:, ROT_COLUMNS].numpy(), axis=0))
    return pose


def join_pose(parts: PoseParts) -> torch.Tensor:
    """PoseParts -> (T, P) float64 pose, Euler angles unwrapped along T."""
    T = parts.trans.shape[0]
    pose = torch.zeros(T, len(PARAM_NAMES), dtype=torch.float64)
    pose[:, ROOT_T] = parts.trans.to(torch.float64)
    pose[:, HINGES] = parts.hinge.to(torch.float64)
    q = parts.quats.detach().cpu().numpy()
    for g, (_, idx, seq) in enumerate(ROT_GROUPS):
        pose[:, idx] = torch.from_numpy(Rotation.from_quat(q[:, g]).as_euler(seq))
    return unwrap_angles(pose)


def make_continuous(q: torch.Tensor) -> torch.Tensor:
    """Flip quaternion signs so consecutive frames lie in the same hemisphere. q: (T, ..., 4)."""
    q = q.clone()
    for t in range(1, q.shape[0]):  # sequential by nature (T steps, vectorised over the rest)
        flip = (q[t] * q[t - 1]).sum(-1, keepdim=True) < 0
        q[t] = torch.where(flip, -q[t], q[t])
    return q


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of xyzw quaternions, broadcasting: (..., 4) x (..., 4) -> (..., 4)."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack([aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw,
                        aw * bw - ax * bx - ay * by - az * bz], -1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    return torch.cat([-q[..., :3], q[..., 3:]], -1)


def quat_log(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (..., 4) -> rotation vector (..., 3) (shortest rotation)."""
    q = torch.where(q[..., 3:] < 0, -q, q)
    v = q[..., :3]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, q[..., 3:])
    scale = torch.where(s > 1e-12, angle / s.clamp_min(1e-12), torch.full_like(s, 2.0))
    return v * scale


def quat_exp(r: torch.Tensor) -> torch.Tensor:
    """Rotation vector (..., 3) -> unit quaternion (..., 4)."""
    angle = r.norm(dim=-1, keepdim=True)
    half = angle / 2
    k = torch.where(angle > 1e-12, torch.sin(half) / angle.clamp_min(1e-12), torch.full_like(angle, 0.5))
    return torch.cat([r * k, torch.cos(half)], -1)


def slerp(q0: torch.Tensor, q1: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Spherical linear interpolation, (..., 4), (..., 4), weights (...) in [0, 1] -> (..., 4)."""
    q1 = torch.where((q0 * q1).sum(-1, keepdim=True) < 0, -q1, q1)
    d = quat_log(quat_mul(quat_conj(q0), q1))
    return quat_mul(q0, quat_exp(d * w.unsqueeze(-1)))


def yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """Rotation about world z by ``yaw`` (...) -> (..., 4)."""
    h = yaw / 2
    z = torch.zeros_like(h)
    return torch.stack([z, z, torch.sin(h), torch.cos(h)], -1)

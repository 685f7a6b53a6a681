"""Reading DeepMimic clips (the ones shipped with pybullet) into the rig's pose vector.

File format: JSON ``{"Loop": "wrap"|"none", "Frames": [[44 floats], ...]}``; a frame is
``[dt, root_pos(3), root_q, chest_q, neck_q, rhip_q, rknee, rankle_q, rshoulder_q, relbow, lhip_q, lknee,
lankle_q, lshoulder_q, lelbow]`` with quaternions w-first, in DeepMimic's y-up world (x forward, right side
at +z). The change to torchtrack's z-up world is the proper rotation C = Rx(+90°): (x, y, z) -> (x, −z, y).
With the rig's fixed Rx(+90°) below the root rotation, the rig's root rotation is R = C·R_dm·Cᵀ; joint
rotations are unchanged (they live in DeepMimic's link frames, which the rig keeps).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from torchtrack.core import InputError
from torchtrack.rig import PARAM_NAMES
from torchtrack.motion.rotations import unwrap_angles

FRAME_WIDTH = 44
C_YUP_TO_ZUP = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])

# (joint, first column in a frame, kind)
_LAYOUT = [("chest", 8, "q"), ("neck", 12, "q"), ("right_hip", 16, "q"), ("right_knee", 20, "a"),
           ("right_ankle", 21, "q"), ("right_shoulder", 25, "q"), ("right_elbow", 29, "a"),
           ("left_hip", 30, "q"), ("left_knee", 34, "a"), ("left_ankle", 35, "q"),
           ("left_shoulder", 39, "q"), ("left_elbow", 43, "a")]


def motions_dir() -> Path:
    import pybullet_data
    return Path(pybullet_data.getDataPath()) / "data" / "motions"


def list_clips() -> list[str]:
    """Names of the humanoid clips installed with pybullet ("humanoid3d_walk", "walker/turn_left0", ...)."""
    d = motions_dir()
    names = [p.stem for p in sorted(d.glob("humanoid3d_*.txt"))]
    names += [f"walker/{p.stem}" for p in sorted((d / "walker").glob("*.txt"))]
    return names


def resolve_clip(name_or_path: str | Path) -> Path:
    """A clip name ("humanoid3d_walk", "walker/turn_left0", with or without .txt) or a file path -> Path."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    cand = motions_dir() / (str(name_or_path) if str(name_or_path).endswith(".txt") else f"{name_or_path}.txt")
    if cand.is_file():
        return cand
    raise InputError(str(name_or_path), None, f"no such clip file (and not a clip name under {motions_dir()}; "
                                              f"known: {', '.join(list_clips())})")


def read_frames(path: str | Path) -> tuple[np.ndarray, str]:
    """Validate and read a clip: -> (frames (T, 44) float64, loop mode)."""
    src = str(path)
    try:
        data = json.loads(Path(path).read_bytes().rstrip(b"\0"))
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(src, None, f"cannot read: {e}") from None
    except json.JSONDecodeError as e:
        raise InputError(src, None, f"not valid JSON: {e}") from None
    if not isinstance(data, dict) or "Frames" not in data:
        raise InputError(src, "Frames", "missing")
    frames = data["Frames"]
    if not isinstance(frames, list) or len(frames) < 2:
        raise InputError(src, "Frames", "expected a list of at least 2 frames")
    for k, f in enumerate(frames):
        if not isinstance(f, list) or len(f) != FRAME_WIDTH:
            width = len(f) if isinstance(f, list) else type(f).__name__
            raise InputError(src, f"Frames[{k}]", f"expected {FRAME_WIDTH} numbers, got {width}")
    try:
        arr = np.asarray(frames, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(src, "Frames", "non-numeric entries") from None
    if not np.isfinite(arr).all():
        bad = int(np.argwhere(~np.isfinite(arr))[0, 0])
        raise InputError(src, f"Frames[{bad}]", "contains NaN or infinite values")
    if (arr[:-1, 0] <= 0).any():
        bad = int(np.argwhere(arr[:-1, 0] <= 0)[0, 0])
        raise InputError(src, f"Frames[{bad}][0]", "frame duration dt must be positive")
    # several shipped clips store quaternions up to ~40 % off unit length (kick, roll, backflip); they are
    # normalised here and only near-zero ones are rejected. pybullet does not normalise the base quaternion:
    # resetBasePositionAndOrientation keeps a non-unit one and its forward kinematics then scales and shears the
    # whole body instead of rotating it (only the spherical joints' quaternions, resetJointStateMultiDof, give the
    # same link positions unnormalised). A quaternion stands for the rotation of its direction, so normalising
    # all of them here is right; tests/test_rig.py compares our FK with pybullet's on these normalised frames.
    quat_cols = [4] + [c for _, c, kind in _LAYOUT if kind == "q"]
    norms = np.linalg.norm(np.stack([arr[:, c:c + 4] for c in quat_cols], 1), axis=-1)  # (T, 9)
    if (norms < 0.1).any():
        t, g = np.argwhere(norms < 0.1)[0]
        raise InputError(src, f"Frames[{t}][{quat_cols[g]}:{quat_cols[g] + 4}]", "quaternion of ~zero length")
    for g, c in enumerate(quat_cols):
        arr[:, c:c + 4] /= norms[:, g:g + 1]
    loop = data.get("Loop", "none")
    return arr, str(loop)


def frames_to_pose(frames: np.ndarray) -> torch.Tensor:
    """DeepMimic frames (T, 44) -> rig pose (T, P) float64 in the z-up world (no floor normalisation)."""
    T = frames.shape[0]
    pose = np.zeros((T, len(PARAM_NAMES)))
    pose[:, 0:3] = frames[:, 1:4] @ C_YUP_TO_ZUP.T
    R_dm = Rotation.from_quat(frames[:, [5, 6, 7, 4]]).as_matrix()      # w-first -> xyzw
    R = C_YUP_TO_ZUP @ R_dm @ C_YUP_TO_ZUP.T
    pose[:, 3:6] = Rotation.from_matrix(R).as_euler("ZYX")             # root_rz, root_ry, root_rx
    for joint, col, kind in _LAYOUT:
        if kind == "q":
            e = Rotation.from_quat(frames[:, [col + 1, col + 2, col + 3, col]]).as_euler("ZXY")
            pose[:, [PARAM_NAMES.index(f"{joint}_{a}") for a in "zxy"]] = e
        else:
            pose[:, PARAM_NAMES.index(joint)] = frames[:, col]
    return unwrap_angles(torch.from_numpy(pose))


def frame_times(frames: np.ndarray) -> np.ndarray:
    """(T,) start time of each frame from the per-frame durations (column 0)."""
    return np.concatenate([[0.0], np.cumsum(frames[:-1, 0])])


def native_fps(frames: np.ndarray) -> float:
    """The clip's rate: 1 / median dt, rounded to an integer when within 0.5 % (the files store 1/30 s as
    0.033332 or 0.0333333015)."""
    fps = 1.0 / float(np.median(frames[:-1, 0]))
    return float(round(fps)) if abs(fps - round(fps)) < 5e-3 * fps else fps


def is_uniform(frames: np.ndarray) -> bool:
    """True when all frame durations agree to 0.1 % (then frame k is taken to be at k / native_fps)."""
    dt = frames[:-1, 0]
    return bool(np.all(np.abs(dt - np.median(dt)) <= 1e-3 * np.median(dt)))

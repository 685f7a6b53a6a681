"""Motion clips in the rig's pose vector and the operations that make long test sequences from short cycles:
resampling (quaternion slerp), cycle tiling with blended joins, bending onto an ellipse, time scaling and
left/right mirroring."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from torchtrack.core import InputError, check_shape
from torchtrack.motion import deepmimic
from torchtrack.motion.rotations import (ROT_COLUMNS, PoseParts, join_pose, quat_conj, quat_exp, quat_log,
                                         quat_mul, slerp, split_pose, yaw_quat)
from torchtrack.rig import PARAM_NAMES, Rig


@dataclass
class Motion:
    """A pose sequence sampled at a constant rate.

    Attributes:
        pose: (T, P) float64, columns in ``param_names`` order (the rig's pose vector).
        fps: frames per second.
        param_names: (P,) names.
        name: where it came from (clip name), for messages.
    """

    pose: torch.Tensor
    fps: float
    param_names: tuple[str, ...] = PARAM_NAMES
    name: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.pose = torch.as_tensor(self.pose, dtype=torch.float64)
        self.param_names = tuple(self.param_names)
        check_shape(self.pose, (None, len(self.param_names)), "pose", self.name or None)
        if self.pose.shape[0] < 1:
            raise InputError(self.name or None, "pose", "no frames")
        if not (self.fps > 0):
            raise InputError(self.name or None, "fps", f"must be positive, got {self.fps}")
        if self.param_names != PARAM_NAMES:
            raise InputError(self.name or None, "param_names", "not the rig's pose vector order")

    @property
    def n_frames(self) -> int:
        return int(self.pose.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame: (T − 1) / fps."""
        return (self.n_frames - 1) / self.fps

    @property
    def times(self) -> torch.Tensor:
        """(T,) frame times in seconds."""
        return torch.arange(self.n_frames, dtype=torch.float64) / self.fps

    def resample(self, fps: float) -> "Motion":
        """Resample to ``fps`` over the same time span (frame k at k / fps, up to ``duration``).

        Root and spherical-joint rotations are slerped as quaternions, translations and hinges linearly.
        Frames that fall on original sample times reproduce them (e.g. 30 -> 60 Hz keeps the originals at
        even indices)."""
        n = int(math.floor(self.duration * fps + 1e-6)) + 1
        t_dst = torch.arange(n, dtype=torch.float64) / fps
        pose = interpolate_pose(self.pose, self.times, t_dst)
        return Motion(pose, float(fps), self.param_names, self.name, dict(self.meta))

    def __getitem__(self, s: slice) -> "Motion":
        return Motion(self.pose[s], self.fps, self.param_names, self.name, dict(self.meta))


def interpolate_pose(pose: torch.Tensor, t_src: torch.Tensor, t_dst: torch.Tensor) -> torch.Tensor:
    """Pose (T, P) sampled at increasing times t_src (T,) -> (N, P) at t_dst (N,) (clamped to the span)."""
    parts = split_pose(pose)
    i = (torch.searchsorted(t_src, t_dst, right=True) - 1).clamp(0, len(t_src) - 2)
    w = ((t_dst - t_src[i]) / (t_src[i + 1] - t_src[i])).clamp(0, 1)
    # exact sample times take the sample itself (no slerp round-off)
    on_next = w >= 1 - 1e-12
    i, w = torch.where(on_next, i + 1, i), torch.where(on_next | (w <= 1e-12), torch.zeros_like(w), w)
    j = (i + 1).clamp(max=len(t_src) - 1)
    lin = lambda x: x[i] + (x[j] - x[i]) * w.unsqueeze(-1)  # noqa: E731
    q = slerp(parts.quats[i], parts.quats[j], w.unsqueeze(-1).expand(-1, parts.quats.shape[1]))
    out = join_pose(PoseParts(lin(parts.trans), q, lin(parts.hinge)))
    # stay on the source's branch of every Euler angle (a multiple of 2π apart at most)
    ref = lin(pose[:, ROT_COLUMNS])
    out[:, ROT_COLUMNS] += 2 * math.pi * torch.round((ref - out[:, ROT_COLUMNS]) / (2 * math.pi))
    # keep exact originals where no interpolation happened (Euler round trip is exact up to 1e-15 anyway)
    exact = w == 0
    out[exact] = pose[i[exact]]
    return out


# --- DeepMimic ------------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def _default_rig() -> Rig:
    return Rig.load(dtype=torch.float64)


def lowest_sole_height(pose: torch.Tensor, rig: Rig | None = None) -> torch.Tensor:
    """(T, P) -> (T,) height of the lowest sole point of either foot in each frame."""
    rig = rig or _default_rig()
    li = torch.cat([rig.sole_points("left")[0], rig.sole_points("right")[0]])
    loc = torch.cat([rig.sole_points("left")[1], rig.sole_points("right")[1]])
    return rig.bound_points(pose, li, loc)[..., 2].min(-1).values


def load_deepmimic(name_or_path: str | Path, fps: float | None = None, normalize_floor: bool = True,
                   rig: Rig | None = None) -> Motion:
    """Read a DeepMimic clip shipped with pybullet ("humanoid3d_walk", "walker/turn_left0") or a file path.

    Args:
        fps: resample to this rate (default: the clip's own, e.g. 30).
        normalize_floor: shift the root height so that the lowest sole point over the clip is at z = 0
            (floor heights differ between clips).
    Returns:
        Motion with pose (T, P) float64 in the z-up world; ``meta["loop"]`` is True for "wrap" clips (one
        loopable cycle whose last frame is the loop point).
    """
    path = deepmimic.resolve_clip(name_or_path)
    frames, loop = deepmimic.read_frames(path)
    pose = deepmimic.frames_to_pose(frames)
    name = str(name_or_path)
    native = deepmimic.native_fps(frames)
    motion = Motion(pose, native, PARAM_NAMES, name, {"loop": loop == "wrap", "path": str(path)})
    if not deepmimic.is_uniform(frames):  # uneven frame durations: resample onto a uniform grid first
        t_src = torch.from_numpy(deepmimic.frame_times(frames))
        n = int(math.floor(float(t_src[-1]) * native + 1e-6)) + 1
        motion.pose = interpolate_pose(pose, t_src, torch.arange(n, dtype=torch.float64) / native)
    if fps is not None and fps != motion.fps:
        motion = motion.resample(fps)
    if normalize_floor:
        motion.pose[:, 2] -= lowest_sole_height(motion.pose, rig).min()
    return motion


# --- heading helpers --------------------------------------------------------------------------------------
def heading(pose: torch.Tensor) -> torch.Tensor:
    """(T, P) -> (T,) unwrapped heading: the angle of the root's forward (x) axis projected on the floor."""
    quats = split_pose(pose).quats[:, 0]
    x, y, z, w = quats.unbind(-1)
    fx, fy = 1 - 2 * (y * y + z * z), 2 * (x * y + w * z)  # first column of R(q)
    return torch.from_numpy(np.unwrap(torch.atan2(fy, fx).numpy()))


def _rotate_xy(xy: torch.Tensor, angle: torch.Tensor | float) -> torch.Tensor:
    """Rotate (..., 2) vectors by angle(s) (...)."""
    c, s = torch.cos(torch.as_tensor(angle, dtype=xy.dtype)), torch.sin(torch.as_tensor(angle, dtype=xy.dtype))
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def _apply_yaw(parts: PoseParts, dyaw: torch.Tensor, new_xy: torch.Tensor) -> PoseParts:
    """Pre-rotate the root rotation by dyaw (T,) about world z and set the root's floor position (T, 2)."""
    trans = parts.trans.clone()
    trans[:, :2] = new_xy
    quats = parts.quats.clone()
    quats[:, 0] = quat_mul(yaw_quat(dyaw), quats[:, 0])
    return PoseParts(trans, quats, parts.hinge)


# --- tiling -------------------------------------------------------------------------------------------------
def tile_cycles(motion: Motion, n_cycles: int, blend_s: float = 0.4) -> Motion:
    """Repeat one loopable cycle ``n_cycles`` times.

    The clip's last frame is the loop point (as in DeepMimic: cycle time = (T − 1)·dt). Cycle k is the clip
    without its last frame, moved by G^k, where G is the floor-plane rigid motion taking the first frame's
    root (position, heading) to the last frame's: so root offsets *and* headings accumulate (turning clips
    keep turning). The loops are not seamless (up to ~28° at an ankle); each join is blended by spreading
    the remaining difference d (per rotation group as a rotation vector, per translation/hinge linearly)
    over ``blend_s`` seconds around the join with raised-cosine weights, half on each side.

    Returns:
        Motion with n_cycles·(T − 1) + 1 frames (ending on the last cycle's loop point).
    """
    if n_cycles < 1:
        raise InputError(motion.name or None, "n_cycles", f"must be >= 1, got {n_cycles}")
    T = motion.n_frames
    if T < 3:
        raise InputError(motion.name or None, "pose", "a cycle needs at least 3 frames")
    parts = split_pose(motion.pose)
    yaw = heading(motion.pose)
    p0, pE = parts.trans[0, :2], parts.trans[-1, :2]
    dyaw = yaw[-1] - yaw[0]
    n = T - 1

    def moved(k: int, rows: slice) -> PoseParts:
        """Frames ``rows`` of the clip moved by G^k: x -> Rz(k·dyaw)(x − p0) + c_k, c_k = G^k(p0)."""
        c = p0.clone()
        for _ in range(k):  # G(x) = Rz(dyaw)(x - p0) + pE, applied k times (k = number of cycles, small)
            c = _rotate_xy(c - p0, dyaw) + pE
        sub = PoseParts(parts.trans[rows], parts.quats[rows], parts.hinge[rows])
        m = len(sub.trans)
        xy = _rotate_xy(sub.trans[:, :2] - p0, k * dyaw) + c
        return _apply_yaw(sub, torch.full((m,), float(k * dyaw), dtype=torch.float64), xy)

    cycles = [moved(k, slice(0, n)) for k in range(n_cycles)] + [moved(n_cycles - 1, slice(n, n + 1))]
    trans = torch.cat([c.trans for c in cycles])
    quats = torch.cat([c.quats for c in cycles])
    hinge = torch.cat([c.hinge for c in cycles])

    # the difference left at every join: the loop point (last clip frame) minus the first frame, both moved
    # to the same place (root floor position and heading agree by construction of G)
    end, start = moved(0, slice(n, n + 1)), moved(1, slice(0, 1))
    d_trans = (end.trans - start.trans)[0]                                 # (3,)
    d_rot = quat_log(quat_mul(quat_conj(start.quats[0]), end.quats[0]))  # (G, 3): end = start · exp(d)
    d_hinge = (end.hinge - start.hinge)[0]                                 # (4,)

    h = min(blend_s / 2, 0.5 * n / motion.fps)
    t = torch.arange(len(trans), dtype=torch.float64) / motion.fps
    weight = torch.zeros(len(trans), dtype=torch.float64)  # signed: + after a join, - before it
    for k in range(1, n_cycles):
        tau = t - k * n / motion.fps  # time since the join (frame k·n is the first frame of cycle k)
        after = (tau >= 0) & (tau < h)
        before = (tau < 0) & (tau > -h)
        if h > 0:
            weight = weight + torch.where(after, 0.5 * (1 + torch.cos(math.pi * tau / h)), 0.0)
            # the frame just before the join is 1/fps before the (dropped) loop point at tau = 0
            weight = weight - torch.where(before, 0.5 * (1 + torch.cos(math.pi * tau / h)), 0.0)
    half = 0.5 * weight
    trans = trans + half[:, None] * d_trans
    hinge = hinge + half[:, None] * d_hinge
    quats = quat_mul(quats, quat_exp(half[:, None, None] * d_rot))
    pose = join_pose(PoseParts(trans, quats, hinge))
    return Motion(pose, motion.fps, motion.param_names, f"{motion.name}x{n_cycles}", dict(motion.meta))


# --- paths ---------------------------------------------------------------------------------------------------
def _smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Moving average along axis 0 with odd-reflection padding (keeps linear trends at the ends). x: (T, D)."""
    if window <= 1:
        return x.copy()
    h = window // 2
    T = len(x)
    h = min(h, T - 1)
    pre = 2 * x[0] - x[1:h + 1][::-1]
    post = 2 * x[-1] - x[-h - 1:-1][::-1]
    xp = np.concatenate([pre, x, post])
    k = np.ones(2 * h + 1) / (2 * h + 1)
    return np.stack([np.convolve(xp[:, d], k, mode="valid") for d in range(x.shape[1])], 1)


def ground_path(motion: Motion, smooth_s: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The root's floor path with the gait sway averaged out.

    Returns:
        path (T, 2) smoothed root xy, tangent angle (T,) (unwrapped), arc length (T,) from frame 0.
    """
    xy = motion.pose[:, :2].numpy()
    path = _smooth(xy, int(round(smooth_s * motion.fps)) | 1)
    d = np.gradient(path, axis=0)
    angle = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    return path, angle, s


def ellipse_table(a: float, b: float, n: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """Arc length along the ellipse (a cos φ, b sin φ): (φ (n+1,), s (n+1,)) with s[-1] the perimeter."""
    phi = np.linspace(0.0, 2 * np.pi, n + 1)
    pts = np.stack([a * np.cos(phi), b * np.sin(phi)], 1)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return phi, s


def bend_onto_ellipse(motion: Motion, a: float, b: float, center: tuple[float, float] = (0.0, 0.0),
                      phase: float = 0.0, clockwise: bool = False, smooth_s: float = 1.0) -> Motion:
    """Re-path a walk or jog so that its root travels along the ellipse center + (a cos φ, b sin φ).

    The motion's own floor path (root xy smoothed over ``smooth_s`` to remove the gait sway) is replaced by
    the ellipse at the same arc length, starting at φ = ``phase`` (counter-clockwise unless ``clockwise``):
    each frame keeps its offset from the path (sway) in the path's frame and its heading relative to the
    path tangent, so the body faces along the ellipse. Speed along the path is unchanged.

    Returns:
        Motion of the same length; root height and all joint angles unchanged.
    """
    if not (a > 0 and b > 0):
        raise InputError(None, "a, b", f"semi-axes must be positive, got {a}, {b}")
    parts = split_pose(motion.pose)
    path, angle, s = ground_path(motion, smooth_s)
    xy = motion.pose[:, :2].numpy()
    offset = _rotate_xy(torch.from_numpy(xy - path), torch.from_numpy(-angle)).numpy()  # in the path frame

    phi_tab, s_tab = ellipse_table(a, b)
    perimeter = s_tab[-1]
    sign = -1.0 if clockwise else 1.0
    s0 = np.interp(phase % (2 * np.pi), phi_tab, s_tab)
    s_on = (s0 + sign * s) % perimeter if not clockwise else (s0 + sign * s) % perimeter
    phi = np.interp(s_on, s_tab, phi_tab)
    e = np.stack([center[0] + a * np.cos(phi), center[1] + b * np.sin(phi)], 1)
    tangent = sign * np.stack([-a * np.sin(phi), b * np.cos(phi)], 1)
    theta = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    new_xy = e + _rotate_xy(torch.from_numpy(offset), torch.from_numpy(theta)).numpy()
    dyaw = torch.from_numpy(theta - angle)
    pose = join_pose(_apply_yaw(parts, dyaw, torch.from_numpy(new_xy)))
    return Motion(pose, motion.fps, motion.param_names, f"{motion.name}@ellipse", dict(motion.meta))


# --- speed ---------------------------------------------------------------------------------------------------
def time_scale(motion: Motion, factor: float) -> Motion:
    """Play ``factor`` times faster (factor < 1: slower) at the same frame rate; root speed scales with it."""
    if not factor > 0:
        raise InputError(None, "factor", f"must be positive, got {factor}")
    return Motion(motion.pose, motion.fps * factor, motion.param_names, motion.name,
                  dict(motion.meta)).resample(motion.fps)


def mean_speed(motion: Motion, smooth_s: float = 1.0) -> float:
    """Mean speed (m/s) of the root along its smoothed floor path."""
    _, _, s = ground_path(motion, smooth_s)
    return float(s[-1] / max(motion.duration, 1e-9))


def with_speed(motion: Motion, speed: float, smooth_s: float = 1.0) -> Motion:
    """Time-scale so that the mean root speed along the path becomes ``speed`` m/s."""
    return time_scale(motion, speed / mean_speed(motion, smooth_s))


# --- mirroring -----------------------------------------------------------------------------------------------
_SWAP = {n: n.replace("right_", "left_") if n.startswith("right_") else n.replace("left_", "right_")
         for n in PARAM_NAMES}
MIRROR_PERM = [PARAM_NAMES.index(_SWAP[n]) for n in PARAM_NAMES]
# reflection y -> -y of the world (the sagittal plane x-z): root ty, rz, rx change sign; in the joints'
# DeepMimic frames the lateral axis is z, so reflecting z leaves Rz and negates Rx and Ry
MIRROR_SIGN = torch.tensor([-1.0 if n in ("root_ty", "root_rz", "root_rx") or n.endswith(("_x", "_y"))
                            and not n.startswith("root_") else 1.0 for n in PARAM_NAMES], dtype=torch.float64)


def mirror_pose(pose: torch.Tensor) -> torch.Tensor:
    """Left/right mirror of poses (..., P) through the world's x-z plane (the sagittal plane of a body at
    y = 0 facing ±x): sides swapped, the appropriate Euler components negated. Exact involution."""
    return pose[..., MIRROR_PERM] * MIRROR_SIGN.to(pose.dtype)


def mirror(motion: Motion) -> Motion:
    """Mirrored motion (see ``mirror_pose``); joint positions are the reflection y -> −y with sides swapped."""
    return Motion(mirror_pose(motion.pose), motion.fps, motion.param_names, f"mirror({motion.name})",
                  dict(motion.meta))

"""The S4-synth motion (docs/benchmark.md §3): walking on an ellipse, a walk-to-jog change, jogging on
the same ellipse, slowing to a stand, then balancing on one foot and then the other.

Walking and jogging come from real motion capture (the `walker/` clips and the slowed `humanoid3d_run`,
docs/benchmark.md §3); they are stitched in a common frame, bent onto the ellipse, and the procedural balancing (in no
template class) is appended in world coordinates with the stance foot pinned to the ground.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchtrack.core import InputError
from torchtrack.motion import Motion, bend_onto_ellipse, load_deepmimic, tile_cycles
from torchtrack.rig import Rig

LABELS = ("walk", "walk2jog", "jog", "balance")
# Root parameters: translation x, y, z then yaw (z), pitch (y), roll (x).
TX, TY, TZ, YAW, PITCH, ROLL = range(6)


def parse_segments(spec: str) -> list[tuple[str, int]]:
    """``"walk:400,walk2jog:30,jog:370,balance:457"`` -> [("walk", 400), ...], validated."""
    out = []
    for item in str(spec).split(","):
        name, _, n = item.strip().partition(":")
        if name not in LABELS or not n.strip().isdigit() or int(n) < 0:
            raise InputError("--segments", item.strip(), f"expected LABEL:FRAMES with LABEL in {', '.join(LABELS)}")
        out.append((name, int(n)))
    names = [n for n, _ in out]
    if names != [n for n in LABELS if n in names]:
        raise InputError("--segments", spec, "segments must keep the order walk, walk2jog, jog, balance")
    if "walk2jog" in names and not {"walk", "jog"} <= set(names):
        raise InputError("--segments", spec, "walk2jog needs both a walk and a jog segment")
    return out


def _scaled_jog(rig_names: list[str], fps: float, speed: float, n_frames: int) -> Motion:
    """The run cycle slowed to a jog: a slightly lower cadence, a shorter stride and smaller joint amplitudes,
    tiled to ``n_frames`` at ``fps``, with its forward progression scaled to ``speed`` m/s."""
    run = load_deepmimic("humanoid3d_run")
    cadence = 0.85  # play the cycle at 85 % of its rate (3.6 m/s -> ~3.1 m/s before the stride is shortened)
    slowed = Motion(pose=run.pose.clone(), fps=run.fps * cadence, param_names=run.param_names)
    n_cycles = math.ceil(n_frames / (slowed.duration * fps)) + 1
    jog = tile_cycles(slowed, n_cycles).resample(fps)
    p = jog.pose.clone()
    joints = p[:, 6:]
    p[:, 6:] = joints.mean(0) + 0.85 * (joints - joints.mean(0))  # smaller amplitudes for a jog
    xy = p[:, :2] - p[:1, :2]
    cur_speed = float((xy[1:] - xy[:-1]).norm(dim=-1).mean() * fps)
    p[:, :2] = p[:1, :2] + xy * (speed / max(cur_speed, 1e-6))
    return Motion(pose=p, fps=fps, param_names=rig_names)


def _attach(prev: torch.Tensor, piece: torch.Tensor) -> torch.Tensor:
    """Rigidly move ``piece`` (T, P) in the ground plane so its first frame continues ``prev`` (last frame, P):
    same heading, root one step further along the piece's own first displacement."""
    dyaw = prev[YAW] - piece[0, YAW]
    c, s = torch.cos(dyaw), torch.sin(dyaw)
    rot = torch.stack([torch.stack([c, -s]), torch.stack([s, c])])
    out = piece.clone()
    rel = (piece[:, :2] - piece[:1, :2]) @ rot.T
    step = rel[1] if len(rel) > 1 else torch.zeros(2, dtype=piece.dtype)
    out[:, :2] = prev[:2] + step + rel
    out[:, YAW] = piece[:, YAW] + dyaw
    return out


def _crossfade(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Blend two equally long, attached pieces (n, P) from ``a`` to ``b``: smoothstep weights on the joint
    angles, root height and tilt, the heading, and the root *velocity* (so the path stays continuous)."""
    n = a.shape[0]
    w = torch.linspace(0, 1, n, dtype=a.dtype)
    w = (w * w * (3 - 2 * w))[:, None]
    out = (1 - w) * a + w * b
    va = torch.diff(a[:, :2], dim=0, prepend=a[:1, :2])
    vb = torch.diff(b[:, :2], dim=0, prepend=b[:1, :2])
    v = (1 - w[:, :1]) * va + w[:, :1] * vb
    out[:, :2] = a[:1, :2] + torch.cumsum(v, 0) - v[:1]
    return out


def _phase_match(a_frame: torch.Tensor, b: torch.Tensor, names: list[str], period: int) -> int:
    """Index in the first ``period`` frames of ``b`` whose leg configuration best matches ``a_frame``."""
    idx = [names.index(n) for n in ("right_hip_z", "left_hip_z", "right_knee", "left_knee")]
    d = (b[:period, idx] - a_frame[idx]).norm(dim=-1)
    return int(d.argmin())


def standing_pose(rig: Rig, like: torch.Tensor) -> torch.Tensor:
    """A relaxed stance (P,) at the root position/heading of ``like``: joints near zero, slight knee and elbow
    bend, soles on the ground."""
    names = rig.param_names
    p = like.clone()
    p[6:] = 0.0
    for n, v in (("right_knee", -0.08), ("left_knee", -0.08), ("right_elbow", 0.25), ("left_elbow", 0.25),
                 ("right_hip_z", 0.04), ("left_hip_z", 0.04), ("right_ankle_z", 0.04), ("left_ankle_z", 0.04)):
        p[names.index(n)] = v
    p[PITCH] = p[ROLL] = 0.0
    return _on_ground(rig, p[None])[0]


def _lowest_sole(rig: Rig, pose: torch.Tensor, sides=("left", "right")) -> torch.Tensor:
    """Lowest sole-point height per frame (T,) of the given feet."""
    z = []
    for s in sides:
        li, loc = rig.sole_points(s)
        z.append(rig.bound_points(pose.float(), li, loc)[..., 2].min(-1).values.double())
    return torch.stack(z).min(0).values


def _above_floor(rig: Rig, pose: torch.Tensor) -> torch.Tensor:
    """Lift the root wherever a sole point would be below z = 0 (blends of two gaits can dip a foot into the
    floor); frames already clear of it (flight phases) are left alone."""
    pose = pose.clone()
    pose[:, TZ] -= _lowest_sole(rig, pose).clamp(max=0.0)
    return pose


def ground_contacts(rig: Rig, pose: torch.Tensor, fps: float, max_speed: float = 0.5,
                    smooth_s: float = 0.03) -> torch.Tensor:
    """Lower the root so that the rendered subject's planted foot stays on the floor (T, P) -> (T, P).

    Motion capture driven through another body floats: the clips' floor is normalised once per clip with the
    nominal rig, a subject with 3 % shorter legs then hovers by that much, and the jog's smaller amplitudes
    lift its stance foot while it is planted (S4-synth v1, seed 0: the lowest sole point 9-30 mm above the floor
    while walking, 23-91 mm while jogging; docs/benchmark.md §3's actor walks on the floor, and the foot-on-ground
    prior, Eq. 8, assumes so). A foot is *planted* at frames where its sole centre moves horizontally at most
    ``max_speed`` m/s; the root offset is the height of the lowest sole point of the lowest planted foot there,
    linearly interpolated across frames with no planted foot (a jog's flight keeps its height above the stances
    on either side), Gaussian-smoothed over ``smooth_s`` and subtracted from root z. Joint angles and the floor
    path are unchanged. The smoothing can push a frame a little into the floor: ``build_s4_motion`` lifts it
    out (``_above_floor``), as it does for every locomotion frame."""
    pose = pose.clone()
    T = pose.shape[0]
    heights, planted = [], []
    for side in ("left", "right"):
        li, loc = rig.sole_points(side)
        X = rig.bound_points(pose.float(), li, loc).double()                        # (T, S, 3)
        centre = X[..., :2].mean(1)                                                  # (T, 2)
        v = torch.zeros(T, dtype=torch.float64)
        if T > 1:
            d = (centre[1:] - centre[:-1]).norm(dim=-1) * fps                        # (T-1,) m/s
            v[1:-1] = 0.5 * (d[1:] + d[:-1])
            v[0], v[-1] = d[0], d[-1]
        heights.append(X[..., 2].min(-1).values)
        planted.append(v <= max_speed)
    h = torch.stack(heights)                                                         # (2, T)
    h = torch.where(torch.stack(planted), h, torch.full_like(h, float("inf"))).min(0).values
    valid = torch.isfinite(h)
    if not bool(valid.any()):
        return pose
    t = np.arange(T, dtype=np.float64)
    offset = torch.from_numpy(np.interp(t, t[valid.numpy()], h[valid].numpy()))
    sig = smooth_s * fps
    if sig > 0:
        r = max(1, int(math.ceil(3 * sig)))
        k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=torch.float64) / sig) ** 2)
        offset = torch.nn.functional.conv1d(torch.nn.functional.pad(offset[None, None], (r, r), mode="replicate"),
                                            (k / k.sum())[None, None])[0, 0]
    pose[:, TZ] -= offset.to(pose.dtype)
    return pose


def _on_ground(rig: Rig, pose: torch.Tensor, side: str | None = None) -> torch.Tensor:
    """Shift root z so the lowest sole point (of ``side``, or of both feet) is at z = 0, per frame (T, P)."""
    pose = pose.clone()
    pose[:, TZ] -= _lowest_sole(rig, pose, [side] if side else ["left", "right"])
    return pose


def balance_motion(rig: Rig, start: torch.Tensor, n_frames: int, fps: float, cfg: dict,
                   rng: np.random.Generator) -> torch.Tensor:
    """Procedural balancing (T, P): from a stand, lift one leg and hold, lower it, then the other.

    The stance foot is pinned: each frame the root is shifted so that the pinned point (the stance ankle, or
    the midpoint of both ankles in double support) does not move, and root z keeps the lowest sole on z = 0.
    """
    names = rig.param_names
    ix = {n: i for i, n in enumerate(names)}
    b = cfg["balance"]
    first = b["first_side"]
    if first not in ("left", "right"):
        raise InputError("config", "balance.first_side", "must be 'left' or 'right'")
    second = "right" if first == "left" else "left"
    tr = max(1, min(int(round(b["transition_s"] * fps)), n_frames // 7))  # short segments: faster lifts
    t = torch.arange(n_frames, dtype=torch.float64) / fps
    # Schedule: [stand 0.3 s] lift(second) hold lower [shift] lift(first) hold lower [stand]; `first` is the
    # foot that stays on the ground first, so the *other* leg lifts first.
    stand = int(0.3 * fps)
    hold = max(1, (n_frames - 2 * stand - 4 * tr - stand) // 2)
    lift_a = torch.zeros(n_frames, dtype=torch.float64)  # lift amount of the first lifted leg, 0..1
    lift_b = torch.zeros_like(lift_a)
    s0 = stand
    for lift, t0 in ((lift_a, s0), (lift_b, s0 + 2 * tr + hold + stand)):
        ramp_up = ((torch.arange(n_frames) - t0) / tr).clamp(0, 1)
        ramp_dn = ((torch.arange(n_frames) - (t0 + tr + hold)) / tr).clamp(0, 1)
        u = ramp_up - ramp_dn
        lift += u * u * (3 - 2 * u)
    base = standing_pose(rig, start)
    pose = base.expand(n_frames, -1).clone()
    hip, knee = math.radians(b["lift_hip_deg"]), math.radians(b["lift_knee_deg"])
    arm = math.radians(b["arm_abduct_deg"])
    sway = math.radians(b["sway_deg"]) * torch.sin(2 * math.pi * b["sway_hz"] * t + rng.uniform(0, 2 * math.pi))
    for side, lift in ((second, lift_a), (first, lift_b)):
        pre = "left" if side == "left" else "right"
        pose[:, ix[f"{pre}_hip_z"]] += hip * lift
        pose[:, ix[f"{pre}_knee"]] += -knee * lift
        pose[:, ix[f"{pre}_ankle_z"]] += -0.3 * lift
    up = torch.maximum(lift_a, lift_b)
    # arms out while on one foot (abduction: -x rotation on the right shoulder, +x on the left)
    pose[:, ix["right_shoulder_x"]] += -arm * up
    pose[:, ix["left_shoulder_x"]] += arm * up
    pose[:, ix["right_elbow"]] += 0.3 * up
    pose[:, ix["left_elbow"]] += 0.3 * up
    pose[:, ix["chest_x"]] += sway * up
    pose[:, ix["chest_z"]] += 0.5 * sway
    pinned = []
    for k in range(n_frames):
        if lift_a[k] > 0.02:
            pinned.append(first)
        elif lift_b[k] > 0.02:
            pinned.append(second)
        else:
            pinned.append("both")
    # pin the stance point in the ground plane, frame by frame
    for k in range(1, n_frames):
        sel = {"left": [0], "right": [1], "both": [0, 1]}[pinned[k]]
        prev_pts = rig.points(pose[k - 1:k].float(), ["lankle", "rankle"]).double()[0]
        cur_pts = rig.points(pose[k:k + 1].float(), ["lankle", "rankle"]).double()[0]
        drift = cur_pts[sel, :2].mean(0) - prev_pts[sel, :2].mean(0)
        pose[k:, :2] -= drift
    return _on_ground(rig, pose)  # the lowest sole point of either foot on z = 0


def build_s4_motion(cfg: dict, rig: Rig, rng: np.random.Generator) -> tuple[Motion, list[str]]:
    """The S4-synth motion (T, P) at cfg['fps'] and its per-frame labels."""
    fps = float(cfg["fps"])
    segs = dict(parse_segments(cfg["segments"]))
    path = cfg["path"]
    names = rig.param_names
    n_walk, n_w2j, n_jog, n_bal = (segs.get(k, 0) for k in LABELS)
    stop = int(round(path["stop_s"] * fps)) if n_bal else 0
    stop = min(stop, n_bal)
    pieces: list[torch.Tensor] = []
    labels: list[str] = []
    last = None

    if n_walk:
        clip = path["walk_clips"][int(rng.integers(len(path["walk_clips"])))]
        walk_cycle = load_deepmimic(clip)
        n_cycles = math.ceil((n_walk + n_w2j + 2) / (walk_cycle.duration * fps)) + 1
        walk = tile_cycles(walk_cycle, n_cycles).resample(fps).pose
        pieces.append(walk[:n_walk])
        labels += ["walk"] * n_walk
        last = walk[n_walk - 1]
    if n_jog:
        jog = _scaled_jog(names, fps, float(path["jog_speed"]), n_jog + n_w2j + stop + 80).pose
        offset = 0
        if n_walk:
            period = int(round(load_deepmimic("humanoid3d_run").duration / 0.85 * fps))
            offset = _phase_match(walk[n_walk + n_w2j], jog, names, period)
        jog = jog[offset:]
        if n_w2j:
            a = walk[n_walk:n_walk + n_w2j]
            bpart = _attach(a[0], jog[:n_w2j])
            pieces.append(_crossfade(a, bpart))
            labels += ["walk2jog"] * n_w2j
            jog = jog[n_w2j:]
        start = pieces[-1][-1] if pieces else jog[0]
        jog = _attach(start, jog) if pieces else jog
        pieces.append(jog[:n_jog])
        labels += ["jog"] * n_jog
        last = jog[n_jog - 1]
        tail = jog[n_jog:n_jog + stop]
    elif n_walk:
        tail = walk[n_walk:n_walk + stop]
    else:
        tail = None
    if stop and tail is not None and len(tail) == stop:
        still = _attach(last, standing_pose(rig, tail[0]).expand(stop, -1).clone())
        pieces.append(_crossfade(_attach(last, tail), still))
        labels += ["balance"] * stop
    if not pieces:
        raise InputError("--segments", cfg["segments"], "no walking or jogging segment to build on")
    loco = torch.cat(pieces)
    if path.get("ground_contacts", False):     # off = S4-synth v1 (the subject hovers; ground_contacts above)
        loco = ground_contacts(rig, loco, fps, float(path.get("contact_speed", 0.5)))
    loco = Motion(pose=_above_floor(rig, loco), fps=fps, param_names=names)
    loco = bend_onto_ellipse(loco, float(path["semi_major"]), float(path["semi_minor"]))
    pose = loco.pose
    if n_bal - stop > 0:
        bal = balance_motion(rig, pose[-1], n_bal - stop, fps, cfg, rng)
        pose = torch.cat([pose, bal])
        labels += ["balance"] * (n_bal - stop)
    return Motion(pose=pose, fps=fps, param_names=names), labels

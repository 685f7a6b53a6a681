"""The motion-template database (docs/benchmark.md §8 "template database"; docs/retrieval.md §4 "training units").

Six gait classes — walk2StepsL/R, jog2StepsL/R, walk2jogL/R — learned from two-step units cut out of varied
training clips generated ONLY from the DeepMimic training cycles ``humanoid3d_walk`` and ``humanoid3d_run`` (the
latter slowed to jogging speed). Every clip has its own recorded seed; its variation is a cadence change (time
scaling), a small stride-length change, a smooth non-uniform time warp, a joint-angle amplitude scale, smoothed
joint-angle noise, optional left/right mirroring and limb proportions (``rig.with_proportions``). Walk-to-jog
clips blend a tiled walk into a tiled jog at a matching gait phase.

Action classes (ours, beyond the paper; ``[database] actions``): one class per further DeepMimic clip (jump,
dance_a, ...), or two for a clip performed with one side's limb (kickR and kickL, the mirrored clip). A unit is
the whole clip, or the middle one of three tiled cycles of a loopable clip, varied in the same ways.

Step segmentation (§4, ours): a lift is a rising edge of footHighVel (F25 right, F26 left) at 30 Hz preceded by
at least 3 zero frames; a unit runs from a lift of one foot to the next lift of the same foot, columns [a, b).
"L" classes start with a lift of the left foot.

``build_database(cfg)`` is deterministic for a given config (seed included). The default database is shipped as
``assets/templates.json`` (built by ``torchtrack templates build --out assets/templates.json``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path

import numpy as np
import torch

from torchtrack.core import InputError, atomic_write_json
from torchtrack.retrieval.features import compute_relational_features, feature_number, subsample_indices
from torchtrack.retrieval.templates import (
    MotionTemplate, grounded_foot_priors, learn_class_template, learn_pose_table,
)
from torchtrack.retrieval.threads import intra_op_threads, single_threaded

CLASS_NAMES = ("walk2StepsL", "walk2StepsR", "jog2StepsL", "jog2StepsR", "walk2jogL", "walk2jogR")
DEFAULT_PATH = Path(str(files("torchtrack") / "assets" / "templates.json"))  # package data (assets/ links here)
FORMAT = "torchtrack-motion-templates/1"


@dataclass
class TemplateDatabase:
    """The class MTs and how they were made (config, per-unit provenance)."""
    templates: list[MotionTemplate]
    info: dict = field(default_factory=dict)

    @property
    def class_names(self) -> list[str]:
        return [t.name for t in self.templates]

    def __getitem__(self, name: str) -> MotionTemplate:
        for t in self.templates:
            if t.name == name:
                return t
        raise KeyError(name)

    def to_dict(self) -> dict:
        return {"format": FORMAT, "info": self.info, "templates": [t.to_dict() for t in self.templates]}

    def save(self, path: str | Path) -> Path:
        return atomic_write_json(path, self.to_dict(), indent=1)

    @classmethod
    def load(cls, path: str | Path) -> "TemplateDatabase":
        path = Path(path)
        if not path.is_file():
            raise InputError(str(path), None, "template database not found")
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise InputError(str(path), None, f"not valid JSON: {e}") from None
        if d.get("format") != FORMAT:
            raise InputError(str(path), "format", f"expected {FORMAT!r}, got {d.get('format')!r}")
        try:
            templates = [MotionTemplate.from_dict(t) for t in d["templates"]]
        except (KeyError, ValueError, TypeError) as e:
            raise InputError(str(path), "templates", f"malformed template: {e}") from None
        if not templates:
            raise InputError(str(path), "templates", "no templates")
        return cls(templates, d.get("info", {}))


# ----------------------------------------------------------------------------------------------------------
# Step segmentation

def find_lifts(foot_high_vel: torch.Tensor, min_zeros: int = 3) -> list[int]:
    """Rising edges of a 30 Hz footHighVel row (L,) preceded by at least ``min_zeros`` zero frames."""
    x = foot_high_vel.to(torch.bool).tolist()
    return [t for t in range(min_zeros, len(x)) if x[t] and not any(x[t - min_zeros: t])]


def two_step_units(features30: torch.Tensor, min_zeros: int = 3) -> dict[str, list[tuple[int, int]]]:
    """Units [a, b) from a lift of one foot to the next lift of the same foot: {"L": [...], "R": [...]}."""
    out = {}
    for side, name in (("R", "footRHighVel"), ("L", "footLHighVel")):
        lifts = find_lifts(features30[feature_number(name) - 1], min_zeros)
        out[side] = list(zip(lifts[:-1], lifts[1:]))
    return out


# ----------------------------------------------------------------------------------------------------------
# Clip generation (needs torchtrack.rig and torchtrack.motion)

def _joint_columns(param_names) -> list[int]:
    return [i for i, n in enumerate(param_names) if not n.startswith("root_")]


def _without_root(pose: torch.Tensor, param_names) -> torch.Tensor:
    """A copy of poses (T, P) with the root columns 0 (the MT pose table's input: joint angles only)."""
    out = pose.clone()
    out[:, [i for i, n in enumerate(param_names) if n.startswith("root_")]] = 0.0
    return out


def _lift_frames(rig, motion, side: str = "R") -> list[int]:
    """Capture frames of the lifts of one foot (30 Hz lifts mapped back) on the nominal rig."""
    with intra_op_threads(1):
        pts = rig.points(motion.pose)
    F = compute_relational_features(pts[None], motion.fps)[0]
    kept = subsample_indices(F.shape[-1], motion.fps)
    f = feature_number("footRHighVel" if side == "R" else "footLHighVel")
    return [int(kept[t]) for t in find_lifts(F[f - 1, kept])]


def blend_motions(a, b, i0: int, j0: int, n_blend: int):
    """``a`` up to frame i0, then a raised-cosine cross-fade over ``n_blend`` frames into ``b`` from frame j0 on
    (b moved on the floor so that its frame j0 has a's root position and heading at i0); then ``b``.
    Both at the same fps. Rotations are slerped, translations and hinges blended linearly."""
    from torchtrack.motion.motion import Motion, heading
    from torchtrack.motion.rotations import PoseParts, join_pose, quat_mul, slerp, split_pose, yaw_quat

    if a.fps != b.fps:
        raise ValueError("blend_motions: different frame rates")
    if i0 + n_blend > a.n_frames or j0 >= b.n_frames:
        raise ValueError("blend_motions: blend runs past the end of a clip")
    A, B = split_pose(a.pose), split_pose(b.pose[j0:])
    dyaw = float(heading(a.pose)[i0] - heading(b.pose)[j0])
    c, s = math.cos(dyaw), math.sin(dyaw)
    R = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    Bt = B.trans.clone()
    Bt[:, :2] = (B.trans[:, :2] - B.trans[0, :2]) @ R.T + A.trans[i0, :2]
    Bq = B.quats.clone()
    Bq[:, 0] = quat_mul(yaw_quat(torch.full((len(Bq),), dyaw, dtype=torch.float64)), Bq[:, 0])
    k = torch.arange(n_blend, dtype=torch.float64)
    w = 0.5 * (1 - torch.cos(math.pi * (k + 1) / (n_blend + 1)))              # (n_blend,) in (0, 1)
    sl = slice(i0, i0 + n_blend)
    mid_t = A.trans[sl] + (Bt[:n_blend] - A.trans[sl]) * w[:, None]
    mid_h = A.hinge[sl] + (B.hinge[:n_blend] - A.hinge[sl]) * w[:, None]
    mid_q = slerp(A.quats[sl], Bq[:n_blend], w[:, None].expand(-1, A.quats.shape[1]))
    parts = PoseParts(torch.cat([A.trans[:i0], mid_t, Bt[n_blend:]]),
                      torch.cat([A.quats[:i0], mid_q, Bq[n_blend:]]),
                      torch.cat([A.hinge[:i0], mid_h, B.hinge[n_blend:]]))
    return Motion(join_pose(parts), a.fps, a.param_names, f"blend({a.name},{b.name})")


def vary_motion(motion, rng: np.random.Generator, cfg: dict) -> tuple[object, dict]:
    """Non-uniform time warp, joint-angle amplitude, smoothed noise and optional mirroring of one clip.
    Returns the new Motion and the drawn parameters."""
    from torchtrack.motion.motion import Motion, interpolate_pose, mirror

    T, fps = motion.n_frames, motion.fps
    t = torch.arange(T, dtype=torch.float64) / fps
    period = float(rng.uniform(0.8, 1.6))
    warp = float(rng.uniform(-cfg["time_warp_s"], cfg["time_warp_s"]))
    warp = math.copysign(min(abs(warp), 0.9 * period / (2 * math.pi)), warp)    # keep the warp monotone
    t_src = t + warp * torch.sin(2 * math.pi * t / period + float(rng.uniform(0, 2 * math.pi)))
    pose = interpolate_pose(motion.pose, t, t_src.clamp(0, float(t[-1])))
    cols = _joint_columns(motion.param_names)
    amp = float(rng.uniform(1 - cfg["amplitude"], 1 + cfg["amplitude"]))
    mean = pose[:, cols].mean(0)
    pose[:, cols] = mean + amp * (pose[:, cols] - mean)
    noise = torch.from_numpy(rng.normal(0.0, math.radians(cfg["noise_deg"]), (T, len(cols))))
    win = max(1, int(round(cfg["noise_smooth_s"] * fps))) | 1      # odd, centred
    kernel = torch.ones(1, 1, win, dtype=torch.float64) / win
    noise = torch.nn.functional.conv1d(noise.T[:, None], kernel, padding="same")[:, 0].T * math.sqrt(win)
    pose[:, cols] += noise
    out = Motion(pose, fps, motion.param_names, motion.name)
    mirrored = bool(rng.uniform() < cfg["mirror_probability"])
    if mirrored:
        out = mirror(out)
    return out, {"warp_s": round(warp, 4), "warp_period_s": round(period, 4), "amplitude": round(amp, 4),
                 "mirrored": mirrored}


PROPORTION_GROUPS = {"thigh": ("right_hip", "left_hip"), "shin": ("right_knee", "left_knee"),
                     "upper_arm": ("right_shoulder", "left_shoulder"), "forearm": ("right_elbow", "left_elbow"),
                     "torso": ("root", "chest"), "neck": ("neck",)}


def _draw_proportions(rng, spread: float) -> dict[str, float]:
    return {g: round(float(rng.uniform(1 - spread, 1 + spread)), 4) for g in PROPORTION_GROUPS}


def _rig_with(rig, groups: dict[str, float]):
    return rig.with_proportions({link: s for g, s in groups.items() for link in PROPORTION_GROUPS[g]})


def with_cadence_and_stride(motion, cadence: float, stride: float):
    """Play a cycle ``cadence`` times as fast (time scaling: the legs stay consistent with the ground) and scale
    its floor progression by ``stride`` (a factor near 1: the stance foot then slips by (1 - stride) of the
    speed, a small inconsistency that stands in for stride-length variation without inverse kinematics).
    Speed = the clip's speed × cadence × stride."""
    from torchtrack.motion.motion import Motion, time_scale

    m = time_scale(motion, cadence)
    p = m.pose.clone()
    p[:, :2] = p[:1, :2] + (p[:, :2] - p[:1, :2]) * stride
    return Motion(p, m.fps, m.param_names, m.name, dict(m.meta))


def generate_clip(kind: str, rig, base: dict, rng: np.random.Generator, cfg: dict, with_pose: bool = False):
    """One varied training clip of ``kind`` in {"walk", "jog", "walk2jog"} -> (features (41, T30) bool at 30 Hz,
    provenance dict; for walk2jog it includes the blend's 30 Hz columns); with ``with_pose`` also its joint angles
    at the same 30 Hz columns, (T30, P) with the root columns 0 (the MT pose table's input)."""
    from torchtrack.motion.motion import mean_speed, tile_cycles

    fps = cfg["fps"]
    info: dict = {"kind": kind}
    draws = {g: (float(rng.uniform(*cfg[f"{g}_cadence"])), float(rng.uniform(*cfg[f"{g}_stride"])))
             for g in ("walk", "jog")}
    if kind in ("walk", "walk2jog"):
        walk = tile_cycles(with_cadence_and_stride(base["walk"], *draws["walk"]), cfg["cycles"])
        info.update(walk_cadence=round(draws["walk"][0], 4), walk_stride=round(draws["walk"][1], 4),
                    walk_speed=round(mean_speed(walk), 3))
    if kind in ("jog", "walk2jog"):
        jog = tile_cycles(with_cadence_and_stride(base["jog"], *draws["jog"]), cfg["cycles"])
        info.update(jog_cadence=round(draws["jog"][0], 4), jog_stride=round(draws["jog"][1], 4),
                    jog_speed=round(mean_speed(jog), 3))
    if kind == "walk":
        motion = walk
    elif kind == "jog":
        motion = jog
    else:
        # blend at a matching gait phase: phase φ after a right-foot lift in both clips
        lw, lj = _lift_frames(rig, walk), _lift_frames(rig, jog)
        cyc_w, cyc_j = lw[1] - lw[0], lj[1] - lj[0]
        phi = float(rng.uniform(0, 1))
        i0 = lw[1] + int(round(phi * cyc_w))
        j0 = lj[0] + int(round(phi * cyc_j))
        n_blend = max(1, int(round(cfg["blend_s"] * fps)))
        motion = blend_motions(walk, jog, i0, j0, n_blend)
        k = fps / 30.0
        info.update(phase=round(phi, 4), blend_frames=[i0, i0 + n_blend - 1],
                    blend30=[int(math.floor(i0 / k)), int(math.ceil((i0 + n_blend - 1) / k))])
    motion, var = vary_motion(motion, rng, cfg)
    props = _draw_proportions(rng, cfg["proportion"])
    info.update(var, proportions=props)
    with intra_op_threads(1):
        pts = _rig_with(rig, props).points(motion.pose)
    F = compute_relational_features(pts[None], fps)[0]
    kept = subsample_indices(F.shape[-1], fps)
    if not with_pose:
        return F[:, kept], info
    return F[:, kept], info, _without_root(motion.pose[kept], motion.param_names)


# ----------------------------------------------------------------------------------------------------------
# Action classes (ours, beyond the paper): further classes, each from one more DeepMimic clip

ACTION_KIND_OFFSET = 3  # action i's clips are seeded [seed, 3 + i, clip]: after the walk, jog and walk2jog kinds


@dataclass(frozen=True)
class Action:
    """A further template class from one DeepMimic clip (``[database] actions``).

    ``side`` "R" or "L": the clip performs the action with that side's limb; it gives two classes, ``name`` + side
    (the clip as recorded) and ``name`` + the other side (the clip mirrored). ``side`` "": one class ``name``,
    from clips mirrored at random (``mirror_probability``)."""
    name: str
    clip: str
    side: str

    @property
    def spec(self) -> str:
        """The ``[database] actions`` entry this action was parsed from."""
        return f"{self.clip}:{self.side}" if self.side else self.clip

    @property
    def class_names(self) -> list[str]:
        if not self.side:
            return [self.name]
        other = "L" if self.side == "R" else "R"
        return [self.name + self.side, self.name + other]


def parse_actions(spec, source: str | None = "configs/retrieval.toml", field: str | None = "database.actions"
                  ) -> list[Action]:
    """``["humanoid3d_kick:R", "humanoid3d_jump", "path/to/my_clip.txt"]`` -> Actions: an installed clip's name or
    a DeepMimic-format file of one's own; the class name is the clip's file name without ``.txt`` and the
    ``humanoid3d_`` prefix. Validated (an ``InputError`` naming ``source`` and ``field``): a list of strings,
    the side R or L, the clip installed, class names unique and different from the gait classes."""
    from torchtrack.motion.deepmimic import resolve_clip

    if not isinstance(spec, (list, tuple)):
        raise InputError(source, field, f"expected a list of clip names, got {spec!r}")
    out: list[Action] = []
    taken = set(CLASS_NAMES)
    for item in spec:
        if not isinstance(item, str) or not item.strip():
            raise InputError(source, field, f"expected 'clip' or 'clip:R|L', got {item!r}")
        clip, _, side = item.strip().partition(":")
        if side not in ("", "R", "L"):
            raise InputError(source, field, f"{item!r}: the side after ':' must be R or L, got {side!r}")
        try:
            resolve_clip(clip)
        except InputError as e:
            raise InputError(source, field, f"{item!r}: {e.problem}") from None
        stem = Path(clip).stem if clip.endswith(".txt") else Path(clip).name
        action = Action(stem.removeprefix("humanoid3d_"), clip, side)
        clash = taken.intersection(action.class_names)
        if clash:
            raise InputError(source, field, f"{item!r}: class name {sorted(clash)[0]!r} is already taken")
        taken.update(action.class_names)
        out.append(action)
    return out


def database_class_names(cfg: dict) -> list[str]:
    """The classes ``build_database(cfg)`` makes, in order: the six gait classes, then the actions'."""
    return list(CLASS_NAMES) + [c for a in parse_actions(cfg.get("actions", [])) for c in a.class_names]


def generate_action_clip(action: Action, base, rng: np.random.Generator, cfg: dict, mirrored: bool | None = None,
                         rig=None, cycles: int = 3):
    """One varied clip of an action -> (features (41, T30) bool at 30 Hz, provenance, joint angles (T30, P) with the
    root columns 0, the unit's 30 Hz columns (a, b), foot heights (T30, 2): the left and right foot's lowest sole
    point above the clip's lowest).

    ``base`` is the clip at ``cfg["fps"]``. The clip is time-scaled by a cadence drawn from ``action_cadence``; a
    loopable clip is tiled to ``cycles`` cycles and its unit is the middle cycle (away from the edges, where the
    features' smoothing and the blend at the joins differ from a performance within a sequence), a clip that
    does not loop is one unit as a whole. Then the time warp, amplitude, noise and limb proportions of
    ``vary_motion``; mirrored as given, or at random with ``mirror_probability`` when ``mirrored`` is None."""
    from torchtrack.motion.motion import mirror, tile_cycles, time_scale

    if rig is None:
        from torchtrack.rig import Rig
        rig = Rig.load(dtype=torch.float64)
    fps = cfg["fps"]
    cadence = float(rng.uniform(*cfg["action_cadence"]))
    motion = time_scale(base, cadence)
    looped = bool(base.meta.get("loop"))
    n_cycle = motion.n_frames - 1
    if looped:
        motion = tile_cycles(motion, cycles)
    motion, var = vary_motion(motion, rng, {**cfg, "mirror_probability": 0.0})
    if mirrored is None:
        mirrored = bool(rng.uniform() < cfg["mirror_probability"])
    if mirrored:
        motion = mirror(motion)
    props = _draw_proportions(rng, cfg["proportion"])
    varied_rig = _rig_with(rig, props)
    with intra_op_threads(1):
        pts = varied_rig.points(motion.pose)
        soles = [varied_rig.bound_points(motion.pose, *varied_rig.sole_points(s))[..., 2].min(-1).values
                 for s in ("left", "right")]
    F = compute_relational_features(pts[None], fps)[0]
    kept = subsample_indices(F.shape[-1], fps)
    heights = torch.stack(soles, -1)
    heights = (heights - heights.min())[kept]
    if looped:
        mid = cycles // 2
        a, b = (int(torch.searchsorted(kept, torch.tensor(f))) for f in (mid * n_cycle, (mid + 1) * n_cycle))
    else:
        a, b = 0, len(kept)
    pose = _without_root(motion.pose[kept], motion.param_names)
    info = {"kind": action.name, "clip": action.clip, "cadence": round(cadence, 4), **var, "mirrored": mirrored,
            "proportions": props}
    return F[:, kept], info, pose, (a, b), heights


def collect_action_units(rig, cfg: dict, log=None) -> tuple[dict[str, list[torch.Tensor]], list[dict],
                                                             dict[str, list[torch.Tensor]],
                                                             dict[str, list[torch.Tensor]]]:
    """``units_per_action`` units per action class: ``collect_training_units``' outputs for the actions, and the
    units' foot heights ((m, 2) each, ``generate_action_clip``). Clip k of action i is seeded [seed, 3 + i, k]; a
    sided action alternates the clip as recorded (even k) and mirrored."""
    from torchtrack.motion.motion import load_deepmimic

    n = cfg["units_per_action"]
    units: dict[str, list[torch.Tensor]] = {}
    poses: dict[str, list[torch.Tensor]] = {}
    heights: dict[str, list[torch.Tensor]] = {}
    records: list[dict] = []
    for i, action in enumerate(parse_actions(cfg.get("actions", []))):
        base = load_deepmimic(action.clip, fps=cfg["fps"])
        names = action.class_names
        for c in names:
            units[c], poses[c], heights[c] = [], [], []
        for k in range(n * len(names)):
            seed = [int(cfg["seed"]), ACTION_KIND_OFFSET + i, k]
            mirrored = None if not action.side else bool(k % 2)
            F, info, pose, (a, b), h = generate_action_clip(action, base, np.random.default_rng(seed), cfg,
                                                            mirrored, rig)
            c = names[0] if not action.side else names[int(info["mirrored"])]
            units[c].append(F[:, a:b])
            poses[c].append(pose[a:b])
            heights[c].append(h[a:b])
            records.append({"class": c, "seed": seed, "columns": [a, b], **info})
        if log:
            log(f"{action.name}: {n * len(names)} clips -> " + ", ".join(f"{c} {len(units[c])}" for c in names))
    return units, records, poses, heights


def learn_action_template(name: str, units: list[torch.Tensor], poses: list[torch.Tensor],
                          heights: list[torch.Tensor], cfg: dict) -> MotionTemplate:
    """An action class's MT as a gait class's (``learn_class_template``), its foot_on_ground priors then cut to the
    columns where the training units' foot is within ``action_contact_height`` of the floor
    (``grounded_foot_priors``; the foot heights aligned to the template like the pose table)."""
    mt = learn_class_template(name, units, delta=cfg["delta"], max_iterations=cfg["max_iterations"],
                              tolerance=cfg["tolerance"], prior_min_columns=cfg["prior_min_columns"], poses=poses)
    table = learn_pose_table(mt.quantized, units, heights)
    n_before = len(mt.priors)
    mt.priors = grounded_foot_priors(mt.priors, table, cfg["action_contact_height"], cfg["prior_min_columns"])
    mt.info["foot_height_max_m"] = [round(float(x), 4) for x in table.max(0).values]
    mt.info["priors_before_contact_check"] = n_before
    return mt


def build_action_templates(rig, cfg: dict, log=None) -> tuple[list[MotionTemplate], list[dict]]:
    """The action classes' MTs of ``cfg["actions"]``, in ``database_class_names`` order, and their units'
    provenance records (``collect_action_units``, ``learn_action_template``)."""
    units, records, poses, heights = collect_action_units(rig, cfg, log)
    templates = []
    for c in database_class_names(cfg)[len(CLASS_NAMES):]:
        templates.append(learn_action_template(c, units[c], poses[c], heights[c], cfg))
        _log_template(log, templates[-1], len(units[c]))
    return templates, records


def _log_template(log, mt: MotionTemplate, n_units: int) -> None:
    if log:
        log(f"{mt.name}: {n_units} units, {mt.n_columns} columns, {mt.info['iterations']} iterations, "
            f"error {mt.info['errors'][-1]:.4f}, {len(mt.priors)} priors")


def select_units(kind: str, features30: torch.Tensor, info: dict, cfg: dict) -> dict[str, list[tuple[int, int]]]:
    """The usable two-step units of a clip per starting foot. Walk/jog: up to ``units_per_clip`` per foot with
    plausible length. Walk-to-jog: the unit that starts before the blend and ends after it."""
    units = two_step_units(features30)
    lo, hi = cfg["unit_columns"]
    out = {}
    for side, us in units.items():
        ok = [(a, b) for a, b in us if lo <= b - a <= hi]
        if kind == "walk2jog":
            s0, s1 = info["blend30"]
            ok = [(a, b) for a, b in ok if a <= s0 and b >= s1][-1:]
        else:
            ok = ok[: cfg["units_per_clip"]]
        out[side] = ok
    return out


def collect_training_units(rig, cfg: dict, log=None) -> tuple[dict[str, list[torch.Tensor]], list[dict],
                                                               dict[str, list[torch.Tensor]]]:
    """Generate clips until every class has ``units_per_class`` units. Returns the units per class, the
    provenance records (clip seed, variation, unit columns, class) and the units' poses per class ((m, P) each,
    root columns 0; ``generate_clip``)."""
    from torchtrack.motion.motion import load_deepmimic

    fps = cfg["fps"]
    base = {"walk": load_deepmimic(cfg["walk_clip"], fps=fps), "jog": load_deepmimic(cfg["run_clip"], fps=fps)}
    n = cfg["units_per_class"]
    units: dict[str, list[torch.Tensor]] = {c: [] for c in CLASS_NAMES}
    poses: dict[str, list[torch.Tensor]] = {c: [] for c in CLASS_NAMES}
    records: list[dict] = []
    class_of = {"walk": "walk2Steps", "jog": "jog2Steps", "walk2jog": "walk2jog"}
    for k_idx, kind in enumerate(("walk", "jog", "walk2jog")):
        names = [class_of[kind] + s for s in ("L", "R")]
        clip = 0
        while min(len(units[c]) for c in names) < n:
            if clip >= cfg["max_clips_per_kind"]:
                raise RuntimeError(f"database: only {[len(units[c]) for c in names]} {kind} units after "
                                   f"{clip} clips")
            seed = [int(cfg["seed"]), k_idx, clip]
            F, info, pose = generate_clip(kind, rig, base, np.random.default_rng(seed), cfg, with_pose=True)
            for side, us in select_units(kind, F, info, cfg).items():
                c = class_of[kind] + side
                for a, b in us:
                    if len(units[c]) < n:
                        units[c].append(F[:, a:b])
                        poses[c].append(pose[a:b])
                        records.append({"class": c, "seed": seed, "columns": [a, b], **info})
            clip += 1
        if log:
            log(f"{kind}: {clip} clips -> " + ", ".join(f"{c} {len(units[c])}" for c in names))
    return units, records, poses


@single_threaded
def build_database(cfg: dict, rig=None, log=None) -> TemplateDatabase:
    """Build the six gait class templates, then the action classes (``cfg["actions"]``), from ``cfg`` (the
    [database] and [templates] sections of configs/retrieval.toml, merged). Deterministic for a given config."""
    if rig is None:
        from torchtrack.rig import Rig
        rig = Rig.load(dtype=torch.float64)
    units, records, poses = collect_training_units(rig, cfg, log)
    templates = []
    for c in CLASS_NAMES:
        templates.append(learn_class_template(c, units[c], delta=cfg["delta"], max_iterations=cfg["max_iterations"],
                                              tolerance=cfg["tolerance"], prior_min_columns=cfg["prior_min_columns"],
                                              poses=poses[c]))
        _log_template(log, templates[-1], len(units[c]))
    if cfg.get("actions"):
        action_templates, action_records = build_action_templates(rig, cfg, log)
        templates, records = templates + action_templates, records + action_records
    return TemplateDatabase(templates, {"config": cfg, "units": records})


def load_database(path: str | Path | None = None) -> TemplateDatabase:
    """Load a database; ``None`` loads the shipped default ``assets/templates.json``."""
    return TemplateDatabase.load(DEFAULT_PATH if path is None else path)

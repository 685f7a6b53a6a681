"""Prior allocation: retrieval hits → constraint specs as plain data (Baak et al. 2009, Sects. 3.3 and 4;
docs/retrieval.md §6).

Two kinds of priors come out of one classification of a tracked run:

- **Tracking priors** (foot_on_ground, foot_to_front, hand_to_front, elbow_bent): each hit's class MT carries
  marked MT priors (a feature row consistent on a column range); the hit's DTW path aligns template columns with
  30 Hz sequence columns, which stand for capture frames, so each MT prior becomes a capture-frame range
  (``retrieval.priors.transfer_priors``), e.g. "frames 812–840: left foot on ground".
- **Pose priors** (paper Figs. 6, 8): hits of one class are all aligned to the same MT, which mediates frame
  correspondences between them. For capture frame t of a hit h, its template position is
  u_h(t) = the expanded template column that h's path matches to t (piecewise linear between path steps; a
  subsequence-DTW path advances both indices at every step, so u_h is strictly increasing and invertible);
  the reference hit r of the class (lowest cost) is at frame t_r = u_r⁻¹(u_h(t)). The tracked joint angles
  Θ(t_r) (linearly interpolated between frames) become the target of frame t, for every hit of the class
  with a higher cost than r. The root is never a target.
- **Database pose priors** (ours, ``pose_reference = "database"``): the motions of the template database lend
  their joint angles instead of another tracked repetition. Each MT carries a pose table (the median over its
  training units of their joint angles at each template column, ``retrieval.templates.learn_pose_table``), and
  every hit h (the lowest-cost one and a class's only hit included) gets as target of frame t the table at
  u_h(t). A tracked repetition passes on its own tracking errors (the legs worst of all); the database's motion
  has none, only the difference in style between the training actor and the tracked one.

Confidence (beyond the paper, ``[confidence]`` in configs/priors.toml; 1 when switched off):

- τ margin: c_τ(h) = (1 − cost_h/τ)^γ — a hit just under the threshold is barely a hit.
- agreement between repetitions: d(h, k) = mean over h's frames of the RMS joint-angle difference (degrees)
  between h and another hit k of its class at the MT-corresponding frames; d_h = median over k;
  a_h = exp(−½ (d_h/scale)²). A hit whose motion looks unlike the other repetitions of its class (a likely
  misclassification) is down-weighted; a class with one hit gets ``lone_agreement``.
- tracking prior of hit h: c = c_τ(h)·a_h; pose prior of target h from reference r: c = c_τ(r)·a_r·c_τ(h)
  (the reference must be credible; the target's own disagreement is what the prior corrects); a database
  target c = c_τ(h).

The specs never depend on ground truth: only the classification of the tracked poses and those poses. This
module may import retrieval; ``torchtrack.tracking`` never imports it — the pipeline hands a spec's
``modality_args(frame)`` to ``tracking.modalities.priors.build_prior_modality``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from torchtrack.core import InputError, atomic_write_bytes, known_keys, read_json_object
from torchtrack.retrieval.classify import Classification, Hit
from torchtrack.retrieval.priors import transfer_priors

FORMAT = "torchtrack-priors/1"
TRACKING_KINDS = ("foot_on_ground", "foot_to_front", "hand_to_front", "elbow_bent")
KINDS = TRACKING_KINDS + ("pose",)
SIDES = ("left", "right", "both")

POSE_REFERENCES = ("lowest", "database")
DEFAULT_CONFIG = {
    "allocation": {"kinds": list(KINDS), "trim_frames": 0, "pose_min_cost_ratio": 1.0,
                   "pose_reference": "database"},
    "confidence": {"tau_margin": False, "agreement": False, "gamma": 1.0, "agreement_scale_deg": 10.0,
                   "lone_agreement": 0.5},
}


@dataclass(frozen=True)
class HitRef:
    """The hit a prior comes from: its index in the classification, class, capture-frame range and cost."""
    index: int
    class_name: str
    start: int
    end: int
    cost: float

    @classmethod
    def of(cls, k: int, hit: Hit, first_frame: int = 0) -> "HitRef":
        return cls(k, hit.class_name, hit.start + first_frame, hit.end + first_frame, float(hit.cost))

    def to_dict(self) -> dict:
        return {"hit": self.index, "class": self.class_name, "start": self.start, "end": self.end,
                "cost": round(self.cost, 6)}

    @classmethod
    def from_dict(cls, d: dict) -> "HitRef":
        return cls(int(d["hit"]), str(d["class"]), int(d["start"]), int(d["end"]), float(d["cost"]))


@dataclass(eq=False)
class PriorSpec:
    """One allocated prior as data.

    Attributes:
        kind: one of ``KINDS``.  side: "left" | "right" (tracking priors) or "both" (pose priors).
        start, end: capture-frame range, inclusive (in the run's frame numbering).
        confidence: weight factor in [0, 1] (1 when confidence weighting is off); the modality's weight is the
            configured weight of the kind times this.
        source: the hit the prior comes from (for a pose prior, the low-cost reference hit giving Θ).
        target_hit: pose priors: the higher-cost hit whose frames get the targets.
        details: the confidence's components (tau_margin, agreement, ...), for the record.
        targets: pose priors: (end − start + 1, J) joint-angle targets, row k for frame start + k.
        reference_frames: pose priors: (end − start + 1,) the (fractional) source frame of each target frame.
        joint_names: pose priors: the J parameters of ``targets``.

    Compared by identity (it holds arrays).
    """
    kind: str
    side: str
    start: int
    end: int
    confidence: float
    source: HitRef
    target_hit: Optional[HitRef] = None
    details: dict = field(default_factory=dict)
    targets: Optional[np.ndarray] = field(default=None, repr=False)
    reference_frames: Optional[np.ndarray] = field(default=None, repr=False)
    joint_names: Optional[tuple[str, ...]] = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"prior kind must be one of {KINDS}, got {self.kind!r}")
        if self.side not in SIDES:
            raise ValueError(f"prior side must be one of {SIDES}, got {self.side!r}")
        if self.end < self.start:
            raise ValueError(f"prior frame range {self.start}..{self.end} is empty")
        if self.kind == "pose":
            n = self.end - self.start + 1
            if self.targets is None or self.targets.ndim != 2 or self.targets.shape[0] != n:
                raise ValueError(f"pose prior {self.start}..{self.end}: targets must be ({n}, J)")

    def active(self, frame: int) -> bool:
        return self.start <= frame <= self.end

    def target(self, frame: int) -> Optional[np.ndarray]:
        """Pose priors: Θ* (J,) of ``frame``; None for tracking priors."""
        if self.targets is None:
            return None
        if not self.active(frame):
            raise ValueError(f"frame {frame} outside the prior's range {self.start}..{self.end}")
        return self.targets[frame - self.start]

    def modality_args(self, frame: int) -> dict:
        """Keyword arguments of ``tracking.modalities.priors.build_prior_modality(rig, **args, ...)``."""
        return {"kind": self.kind, "side": self.side, "confidence": self.confidence, "target": self.target(frame)}

    def to_dict(self) -> dict:
        d = {"kind": self.kind, "side": self.side, "start": self.start, "end": self.end,
             "confidence": round(self.confidence, 4), "source": self.source.to_dict()}
        if self.target_hit is not None:
            d["target_hit"] = self.target_hit.to_dict()
        if self.details:
            d["details"] = {k: round(v, 4) if isinstance(v, float) else v for k, v in self.details.items()}
        if self.targets is not None:
            d["joint_names"] = list(self.joint_names or ())
            d["reference_frames"] = [round(float(x), 3) for x in self.reference_frames]
            d["targets"] = [[round(float(x), 6) for x in row] for row in self.targets]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PriorSpec":
        pose = "targets" in d
        return cls(
            kind=str(d["kind"]), side=str(d["side"]), start=int(d["start"]), end=int(d["end"]),
            confidence=float(d["confidence"]), source=HitRef.from_dict(d["source"]),
            target_hit=HitRef.from_dict(d["target_hit"]) if "target_hit" in d else None,
            details=dict(d.get("details", {})),
            targets=np.asarray(d["targets"], dtype=np.float64) if pose else None,
            reference_frames=np.asarray(d["reference_frames"], dtype=np.float64) if pose else None,
            joint_names=tuple(d["joint_names"]) if pose else None)


# ----------------------------------------------------------------------------------------------------------
# MT-mediated frame correspondences

def template_positions(hit: Hit) -> tuple[np.ndarray, np.ndarray]:
    """The hit's path as a monotone map capture frame ↔ template position.

    Returns:
        frames (K,) float: the first capture frame of each path step's 30 Hz column, strictly increasing;
        u (K,) float: the expanded template column of each step, strictly increasing.
    """
    frames = hit.frame_ranges[hit.path[:, 1], 0].astype(np.float64)
    u = hit.path[:, 0].astype(np.float64)
    if not (np.all(np.diff(frames) > 0) and np.all(np.diff(u) > 0)):
        raise ValueError(f"hit {hit.class_name} {hit.start}..{hit.end}: path is not strictly monotone")
    return frames, u


def template_columns(hit: Hit, frames: np.ndarray) -> np.ndarray:
    """Fractional expanded template columns u_h(t) (n,) of capture ``frames`` (n,) of ``hit`` (clamped to the
    path's span)."""
    f_h, u_h = template_positions(hit)
    return np.interp(frames, f_h, u_h)


def corresponding_frames(hit: Hit, reference: Hit, frames: np.ndarray) -> np.ndarray:
    """Fractional capture frames of ``reference`` corresponding, through their shared MT, to ``frames`` (n,) of
    ``hit`` (both of the same class). Outside a path's span the map is clamped to its ends."""
    if hit.class_name != reference.class_name:
        raise ValueError(f"corresponding_frames: hits of different classes {hit.class_name}, "
                         f"{reference.class_name}")
    f_r, u_r = template_positions(reference)
    return np.interp(template_columns(hit, frames), u_r, f_r)


def interpolate_rows(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rows of x (T, D) at fractional indices t (n,), linear between neighbours, clamped to [0, T − 1]."""
    t = np.clip(t, 0, x.shape[0] - 1)
    i0 = np.floor(t).astype(np.int64)
    i1 = np.minimum(i0 + 1, x.shape[0] - 1)
    a = (t - i0)[:, None]
    return (1 - a) * x[i0] + a * x[i1]


def hit_frames(hit: Hit) -> np.ndarray:
    return np.arange(hit.start, hit.end + 1)


def repetition_distance(hit: Hit, other: Hit, angles: np.ndarray) -> float:
    """Mean over ``hit``'s frames of the RMS joint-angle difference (degrees) to ``other`` at the MT-corresponding
    frames. angles (T, J) radians."""
    t = hit_frames(hit)
    diff = angles[t] - interpolate_rows(angles, corresponding_frames(hit, other, t.astype(np.float64)))
    return float(np.degrees(np.sqrt((diff ** 2).mean(axis=1))).mean())


def hit_confidences(classification: Classification, angles: np.ndarray, cfg: dict) -> list[dict]:
    """Per hit: {"tau_margin": c_τ, "agreement": a, "repetition_deg": d_h (or None)}; components switched off
    in ``cfg["confidence"]`` are 1."""
    conf = cfg["confidence"]
    tau, hits = classification.tau, classification.hits
    out = []
    for k, h in enumerate(hits):
        c_tau = max(0.0, 1.0 - h.cost / tau) ** float(conf["gamma"]) if conf["tau_margin"] else 1.0
        d = None
        agreement = 1.0
        if conf["agreement"]:
            others = [o for j, o in enumerate(hits) if j != k and o.class_name == h.class_name]
            if others:
                d = float(np.median([repetition_distance(h, o, angles) for o in others]))
                agreement = math.exp(-0.5 * (d / float(conf["agreement_scale_deg"])) ** 2)
            else:
                agreement = float(conf["lone_agreement"])
        out.append({"tau_margin": c_tau, "agreement": agreement, "repetition_deg": d})
    return out


# ----------------------------------------------------------------------------------------------------------
# Allocation

def merged_config(cfg: Optional[dict], source: Optional[str] = "configs/priors.toml") -> dict:
    """configs/priors.toml's [allocation] and [confidence] over the defaults (an unknown key is an InputError
    naming ``source``)."""
    out = {sec: dict(vals) for sec, vals in DEFAULT_CONFIG.items()}
    for sec in out:
        out[sec].update(known_keys((cfg or {}).get(sec, {}), out[sec], source, sec))
    if out["allocation"]["pose_reference"] not in POSE_REFERENCES:
        raise ValueError(f"[allocation] pose_reference: expected one of {POSE_REFERENCES}, "
                         f"got {out['allocation']['pose_reference']!r}")
    bad = sorted(set(out["allocation"]["kinds"]) - set(KINDS))
    if bad:
        raise ValueError(f"[allocation] kinds: unknown {bad}; expected some of {list(KINDS)}")
    return out


def allocate_priors(classification: Classification, database, fps: float, poses, cfg: Optional[dict] = None, *,
                    param_names: Optional[Sequence[str]] = None, first_frame: int = 0) -> list[PriorSpec]:
    """Constraint specs for the next tracking iteration from the classification of the tracked run.

    Args:
        classification: ``retrieval.classify.Classification`` of ``poses`` (its frames index ``poses``).
        database: ``TemplateDatabase`` or a list of ``MotionTemplate`` (the MTs with their marked priors).
        fps: capture rate of ``poses`` (must equal the classification's).
        poses: (T, P) tracked poses (numpy or torch), radians.
        cfg: configs/priors.toml as a dict (sections [allocation], [confidence]); None = defaults.
        param_names: the P parameter names (default ``torchtrack.rig.PARAM_NAMES``); the joint angles are those
            not starting with ``root_``.
        first_frame: added to every frame number (the run's first data-set frame).
    Returns:
        Tracking priors (hit order, then the template's prior order), then pose priors (by class, then hit).
    """
    cfg = merged_config(cfg)
    alloc = cfg["allocation"]
    if abs(float(fps) - classification.fps) > 1e-9:
        raise ValueError(f"allocate_priors: fps {fps} differs from the classification's {classification.fps}")
    poses = np.asarray(poses.detach().cpu() if hasattr(poses, "detach") else poses, dtype=np.float64)
    if param_names is None:
        from torchtrack.rig import PARAM_NAMES
        param_names = PARAM_NAMES
    names = list(param_names)
    if poses.ndim != 2 or poses.shape[1] != len(names) or poses.shape[0] != classification.labels.shape[0]:
        raise ValueError(f"allocate_priors: poses must be (T={classification.labels.shape[0]}, P={len(names)}), "
                         f"got {poses.shape}")
    joints = [i for i, n in enumerate(names) if not n.startswith("root_")]
    angles = poses[:, joints]
    templates = {t.name: t for t in (database.templates if hasattr(database, "templates") else database)}
    hits = classification.hits
    conf = hit_confidences(classification, angles, cfg)
    kinds = set(alloc["kinds"])
    trim = int(alloc["trim_frames"])
    specs: list[PriorSpec] = []

    for k, h in enumerate(hits):
        c = conf[k]
        for kind, side, s, e in transfer_priors(h, templates[h.class_name]):
            if kind not in kinds or e - s < 2 * trim:
                continue
            specs.append(PriorSpec(kind, side, s + trim + first_frame, e - trim + first_frame,
                                   c["tau_margin"] * c["agreement"], HitRef.of(k, h, first_frame),
                                   details=_details(c)))

    if "pose" in kinds and alloc["pose_reference"] == "database":
        specs += database_pose_priors(hits, templates, names, joints, conf, first_frame)
    elif "pose" in kinds:                 # "lowest": the paper's rule
        ratio = float(alloc["pose_min_cost_ratio"])
        joint_names = tuple(names[i] for i in joints)
        for cls in dict.fromkeys(h.class_name for h in hits):
            members = sorted((k for k, h in enumerate(hits) if h.class_name == cls),
                             key=lambda k: (hits[k].cost, hits[k].start))
            r = members[0]
            for k in members[1:]:
                h = hits[k]
                if not h.cost > ratio * hits[r].cost:
                    continue
                ref_frames = corresponding_frames(h, hits[r], hit_frames(h).astype(np.float64))
                c_ref = conf[r]["tau_margin"] * conf[r]["agreement"]
                details = {"reference_tau_margin": conf[r]["tau_margin"],
                           "reference_agreement": conf[r]["agreement"], "tau_margin": conf[k]["tau_margin"]}
                specs.append(PriorSpec(
                    "pose", "both", h.start + first_frame, h.end + first_frame, c_ref * conf[k]["tau_margin"],
                    HitRef.of(r, hits[r], first_frame), target_hit=HitRef.of(k, h, first_frame),
                    details=details, targets=interpolate_rows(angles, ref_frames),
                    reference_frames=ref_frames + first_frame, joint_names=joint_names))
    return specs


def database_pose_priors(hits: Sequence[Hit], templates: dict, names: Sequence[str], joints: Sequence[int],
                         conf: list[dict], first_frame: int = 0) -> list[PriorSpec]:
    """Pose priors from the MTs' pose tables (``pose_reference = "database"``): for every hit, Θ*(t) = the
    table of its class's MT at u_h(t), the table's columns repeated as the MT is expanded for matching
    (``MotionTemplate.expanded``) and interpolated linearly between them. ``reference_frames`` holds u_h(t)
    (template columns, not capture frames). Confidence c_τ(h)."""
    from torchtrack.rig import PARAM_NAMES

    if list(names) != list(PARAM_NAMES):
        raise ValueError("allocate_priors: database pose priors need the rig's parameters (torchtrack.rig."
                         "PARAM_NAMES), the pose tables' columns")
    joint_names = tuple(names[i] for i in joints)
    tables: dict[str, np.ndarray] = {}      # class -> (n', J): the pose table at the expanded MT's columns
    out = []
    for k, h in enumerate(hits):
        if h.class_name not in tables:
            mt = templates[h.class_name]
            if mt.poses is None:
                raise ValueError(f"[allocation] pose_reference = \"database\": template {mt.name} has no pose "
                                 f"table (rebuild the database: torchtrack templates build)")
            tables[h.class_name] = mt.poses.numpy()[mt.expanded()[2].numpy()][:, list(joints)]
        table = tables[h.class_name]
        u = template_columns(h, hit_frames(h).astype(np.float64))
        ref = HitRef.of(k, h, first_frame)
        out.append(PriorSpec("pose", "both", ref.start, ref.end, conf[k]["tau_margin"], ref, target_hit=ref,
                             details={"reference": "database", "tau_margin": conf[k]["tau_margin"]},
                             targets=interpolate_rows(table, u), reference_frames=u, joint_names=joint_names))
    return out


def _details(c: dict) -> dict:
    d = {"tau_margin": c["tau_margin"], "agreement": c["agreement"]}
    if c["repetition_deg"] is not None:
        d["repetition_deg"] = c["repetition_deg"]
    return d


def active_specs(specs: Sequence[PriorSpec], frame: int, merge: bool = True) -> list[PriorSpec]:
    """The specs active at ``frame``. With ``merge``, one per (kind, side): the most confident (overlapping hits,
    e.g. an L and an R class over the same steps, would otherwise count one constraint twice)."""
    act = [s for s in specs if s.active(frame)]
    if not merge:
        return act
    best: dict[tuple[str, str], PriorSpec] = {}
    for s in act:
        key = (s.kind, s.side)
        if key not in best or s.confidence > best[key].confidence:
            best[key] = s
    return list(best.values())


def frame_coverage(specs: Sequence[PriorSpec], n_frames: int, first_frame: int = 0) -> dict[str, np.ndarray]:
    """(n_frames,) bool per "kind/side": frames where some spec holds (for figures and summaries)."""
    out: dict[str, np.ndarray] = {}
    for s in specs:
        m = out.setdefault(f"{s.kind}/{s.side}", np.zeros(n_frames, dtype=bool))
        a, b = max(s.start - first_frame, 0), min(s.end - first_frame, n_frames - 1)
        if a <= b:
            m[a: b + 1] = True
    return out


# ----------------------------------------------------------------------------------------------------------
# priors.json

def dumps_priors(specs: Sequence[PriorSpec], meta: Optional[dict] = None) -> str:
    """priors.json text: one prior per line (kind, side, frame range, confidence, source hit and cost first;
    a pose prior's targets at the end of its line), so it reads with grep/less and parses as JSON."""
    head = {"format": FORMAT, **(meta or {}), "n_priors": len(specs),
            "counts": {k: sum(s.kind == k for s in specs) for k in KINDS}}
    lines = [json.dumps(s.to_dict(), separators=(", ", ": ")) for s in specs]
    head_txt = json.dumps(head, indent=1)[:-2]          # drop the closing "\n}"
    body = ",\n  ".join(lines)
    return f'{head_txt},\n "priors": [\n  {body}\n ]\n}}\n' if lines else f'{head_txt},\n "priors": []\n}}\n'


def save_priors(path: str | Path, specs: Sequence[PriorSpec], meta: Optional[dict] = None) -> Path:
    """Write priors.json atomically (``dumps_priors``)."""
    return atomic_write_bytes(path, dumps_priors(specs, meta).encode())


def load_priors(path: str | Path) -> tuple[list[PriorSpec], dict]:
    """Read priors.json -> (specs, meta); InputError naming the file and field on a bad file."""
    path = Path(path)
    d = read_json_object(path, "'format' and 'priors'")
    if d.get("format") != FORMAT:
        raise InputError(str(path), "format", f"expected {FORMAT!r}")
    specs = []
    for i, p in enumerate(d.get("priors", [])):
        try:
            specs.append(PriorSpec.from_dict(p))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(str(path), f"priors[{i}]", f"malformed prior: {e}") from None
    meta = {k: v for k, v in d.items() if k not in ("priors", "format", "n_priors", "counts")}
    return specs, meta

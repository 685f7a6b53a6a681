"""Relational features (Müller, Röder, Clausen 2005; Müller & Röder 2006; Baak et al. 2009): 41 Boolean
functions of 24 body points per frame, with smoothing and lenient/strict hysteresis.

Reference: ``docs/retrieval.md`` §§1–3. Features are numbered 1..41 as in the table of §3 (right side
first in each pair); the row index of the ``(B, 41, T)`` output is ``number - 1``.

Pipeline (each step is a public function that returns its intermediates):

1. ``compute_body_lengths(points)``: hl, hl_L, sw, hw, chest_len, body_len from the first frame (§1).
2. ``compute_feature_values(points, fps, up)``: the real-valued quantity behind every feature ``(B, 41, T)``
   (velocities in m/s, angles in degrees) and the unit each threshold is a multiple of ``(B, 41)``.
3. ``threshold_features(values, units)``: lenient and strict Boolean tests ``(B, 41, T)``.
4. ``apply_hysteresis(lenient, strict)``: the state machine of §2, vectorised (no loop over T).
5. ``subsample_to_30hz(features, fps)``: keep every k-th frame starting at frame 0 (§1).

``compute_relational_features`` chains 1–4; ``compute_features_30hz`` chains 1–5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchtrack.core import check_finite, check_shape
from torchtrack.retrieval.threads import single_threaded

# The 24 points of §1, in this order. lclavicle = rclavicle = neck in the rig.
POINT_NAMES = (
    "root", "lhip", "lknee", "lankle", "ltoes", "rhip", "rknee", "rankle", "rtoes", "belly", "chest", "neck",
    "head", "headtop", "lshoulder", "lelbow", "lwrist", "lfingers", "rshoulder", "relbow", "rwrist", "rfingers",
    "lclavicle", "rclavicle",
)
_P = {name: i for i, name in enumerate(POINT_NAMES)}


@dataclass(frozen=True)
class FeatureSpec:
    """One row of the table in §3. ``number`` is 1-based; the test is ``value <op> theta * unit``."""
    number: int
    name: str
    op: str  # one of ">", ">=", "<", "<="
    lenient: float
    strict: float
    unit: str  # "hl", "hl_L", "sw", "hw", "chest_len", "body_len", "deg"
    smoothing_ms: float | None  # None: no smoothing (L = 1) or no velocity involved


# Table of §3. F25/26 ("speed(toes) >= θ·hl and speed(ankle) >= θ·hl") use value = min of the two speeds, which
# is the same test. F32 ("angle in [90-θ, 90+θ]") uses value = |angle - 90| <= θ. F9/F19 use the absolute value.
FEATURES: tuple[FeatureSpec, ...] = (
    FeatureSpec(1, "handRToFrontRelTorso", ">", 1.3, 1.8, "hl_L", 250),
    FeatureSpec(2, "handLToFrontRelTorso", ">", 1.3, 1.8, "hl_L", 250),
    FeatureSpec(3, "handRRaisedRelSpine", ">=", 0.0, 0.2, "chest_len", None),
    FeatureSpec(4, "handLRaisedRelSpine", ">=", 0.0, 0.2, "chest_len", None),
    FeatureSpec(5, "handRToTopRelSpine", ">", 1.3, 1.8, "hl_L", 250),
    FeatureSpec(6, "handLToTopRelSpine", ">", 1.3, 1.8, "hl_L", 250),
    FeatureSpec(7, "elbowRBent", "<=", 120.0, 110.0, "deg", None),
    FeatureSpec(8, "elbowLBent", "<=", 120.0, 110.0, "deg", None),
    FeatureSpec(9, "handsApartRelShoulders", ">=", 2.0, 2.5, "sw", None),
    FeatureSpec(10, "handsMoveTogether", ">=", 1.2, 1.4, "hl", 100),
    FeatureSpec(11, "handRMoveApartRelRoot", ">=", 1.2, 1.4, "hl", None),
    FeatureSpec(12, "handLMoveApartRelRoot", ">=", 1.2, 1.4, "hl", None),
    FeatureSpec(13, "handRHighVel", ">=", 2.0, 2.5, "hl", 100),
    FeatureSpec(14, "handLHighVel", ">=", 2.0, 2.5, "hl", 100),
    FeatureSpec(15, "footRightBackRelLegLeft", ">=", 0.0, 0.375, "hl", None),
    FeatureSpec(16, "footLeftBackRelLegRight", ">=", 0.0, 0.375, "hl", None),
    FeatureSpec(17, "footRRaisedRelYBodyMin", ">=", 1.0, 1.2, "hl", None),
    FeatureSpec(18, "footLRaisedRelYBodyMin", ">=", 1.0, 1.2, "hl", None),
    FeatureSpec(19, "feetApartRelHips", ">=", 1.8, 2.1, "hl", None),
    FeatureSpec(20, "kneeRBent", "<=", 120.0, 110.0, "deg", None),
    FeatureSpec(21, "kneeLBent", "<=", 120.0, 110.0, "deg", None),
    FeatureSpec(22, "footCrossover", "<=", -0.0, -0.125, "hw", None),
    FeatureSpec(23, "feetMoveTogetherRelHips", ">=", 1.3, 1.5, "hl", 100),
    FeatureSpec(24, "feetMoveApartRelHips", ">=", 1.3, 1.5, "hl", 100),
    FeatureSpec(25, "footRHighVel", ">=", 2.0, 2.5, "hl", 100),
    FeatureSpec(26, "footLHighVel", ">=", 2.0, 2.5, "hl", 100),
    FeatureSpec(27, "humerusRAbductRelSpine", "<", 155.0, 150.0, "deg", None),
    FeatureSpec(28, "humerusLAbductRelSpine", "<", 155.0, 150.0, "deg", None),
    FeatureSpec(29, "femurRAbductRelSpine", ">", 45.0, 50.0, "deg", None),
    FeatureSpec(30, "femurLAbductRelSpine", ">", 45.0, 50.0, "deg", None),
    FeatureSpec(31, "rootBehindFeetLeftRightNeck", "<", -0.35, -0.5, "hl", None),
    FeatureSpec(32, "spineHorizontalRelY", "<=", 30.0, 20.0, "deg", None),
    FeatureSpec(33, "handRLowRelYBodyMin", "<", 1.4, 1.2, "hl", None),
    FeatureSpec(34, "handLLowRelYBodyMin", "<", 1.4, 1.2, "hl", None),
    FeatureSpec(35, "shouldersRotatedRightRelHip", ">", 0.35, 0.40, "hl_L", None),
    FeatureSpec(36, "shouldersRotatedLeftRelHip", "<", -0.35, -0.40, "hl_L", None),
    FeatureSpec(37, "bodyExtentRelY", "<=", 0.9, 0.8, "body_len", None),
    FeatureSpec(38, "bodyExtentExtremitiesRelXZ", ">=", 3.0, 3.25, "hl", None),
    FeatureSpec(39, "rootHighVel", ">=", 2.0, 2.3, "hl", None),
    FeatureSpec(40, "footRMovesToFront", ">", 1.3, 1.8, "hl_L", 250),
    FeatureSpec(41, "footLMovesToFront", ">", 1.3, 1.8, "hl_L", 250),
)
FEATURE_NAMES: tuple[str, ...] = tuple(f.name for f in FEATURES)
N_FEATURES = len(FEATURES)

# Left/right mirror permutation of §3, 1-based: row r of a mirrored matrix is row MIRROR_PERMUTATION[r]-1.
MIRROR_PERMUTATION = (2, 1, 4, 3, 6, 5, 8, 7, 9, 10, 12, 11, 14, 13, 16, 15, 18, 17, 19, 21, 20, 22, 23, 24, 26,
                      25, 28, 27, 30, 29, 31, 32, 34, 33, 36, 35, 37, 38, 39, 41, 40)
UNITS = ("hl", "hl_L", "sw", "hw", "chest_len", "body_len", "deg")


def feature_number(name: str) -> int:
    """1-based number of the feature called ``name`` (e.g. ``"footRHighVel" -> 25``)."""
    return FEATURE_NAMES.index(name) + 1


# ----------------------------------------------------------------------------------------------------------
# Generic functions of §2. Points are (..., T, 3) tensors; scalars come out as (..., T).

def _normalize(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1)


def smoothing_length(ms: float | None, fps: float) -> int:
    """L = max(1, ceil(ms/1000·fps)) frames (§2); ``None`` ("none") gives 1."""
    if ms is None:
        return 1
    return max(1, math.ceil(ms * fps / 1000.0 - 1e-9))


def smooth_moving_average(x: torch.Tensor, length: int, dim: int = -2) -> torch.Tensor:
    """smooth_L of §2 along ``dim``: output t averages frames [t-h+1, t-h+L] with h = ceil(L/2), with symmetric
    (edge-including) padding, i.e. frame -1 reads frame 0, frame T reads frame T-1."""
    if length <= 1:
        return x
    T = x.shape[dim]
    h = math.ceil(length / 2)
    idx = torch.arange(T, device=x.device)[:, None] - h + 1 + torch.arange(length, device=x.device)[None, :]
    idx = idx % (2 * T)                      # symmetric extension has period 2T
    idx = torch.where(idx >= T, 2 * T - 1 - idx, idx)
    xm = x.movedim(dim, -1)                  # (..., T)
    out = xm[..., idx].mean(-1)              # (..., T, L) -> (..., T)
    return out.movedim(-1, dim)


def compute_velocity(p: torch.Tensor, fps: float, smoothing_ms: float | None) -> torch.Tensor:
    """smooth_L(Δp)·fps for p (..., T, 3): forward difference, last value repeated (§1), in units per second."""
    d = torch.diff(p, dim=-2)
    d = torch.cat([d, d[..., -1:, :]], dim=-2) if d.shape[-2] > 0 else torch.zeros_like(p)
    return smooth_moving_average(d, smoothing_length(smoothing_ms, fps), dim=-2) * fps


def plane(p1, p2, p3, q):
    """⟨n, q-p3⟩ with n = normalize((p1-p3)×(p2-p3))."""
    n = _normalize(torch.cross(p1 - p3, p2 - p3, dim=-1))
    return _dot(n, q - p3)


def nplane(p1, p2, p3, q):
    """⟨(p2-p1)/|p2-p1|, q-p3⟩: signed distance of q from the plane through p3 with normal p1->p2."""
    return _dot(_normalize(p2 - p1), q - p3)


def angle_between(a, b):
    """Angle in degrees between vectors a and b (..., 3)."""
    c = _dot(_normalize(a), _normalize(b)).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.acos(c))


def angle_joint(p1, p2, q):
    """Angle at q between p1-q and p2-q (degrees)."""
    return angle_between(p1 - q, p2 - q)


def angle_seg(p1, p2, p3, p4):
    """Angle between p1-p2 and p3-p4 (degrees)."""
    return angle_between(p1 - p2, p3 - p4)


def speed(p, fps, smoothing_ms):
    """|smooth_L(Δp)|·fps."""
    return compute_velocity(p, fps, smoothing_ms).norm(dim=-1)


def vel_plane(p1, p2, p3, q, fps, smoothing_ms):
    """⟨n_plane(p1,p2,p3), smooth_L(Δ(q-p3))·fps⟩; the normal is not smoothed."""
    n = _normalize(torch.cross(p1 - p3, p2 - p3, dim=-1))
    return _dot(n, compute_velocity(q - p3, fps, smoothing_ms))


def vel_nplane(p1, p2, p3, q, fps, smoothing_ms):
    """⟨(p2-p1)/|p2-p1|, smooth_L(Δ(q-p3))·fps⟩."""
    return _dot(_normalize(p2 - p1), compute_velocity(q - p3, fps, smoothing_ms))


# ----------------------------------------------------------------------------------------------------------

def compute_body_lengths(points: torch.Tensor) -> dict[str, torch.Tensor]:
    """Body lengths of §1 from the first frame. points (B, T, 24, 3) -> dict of (B,) tensors, plus "deg" = 1."""
    f0 = points[:, 0]

    def dist(a, b):
        return (f0[:, _P[a]] - f0[:, _P[b]]).norm(dim=-1)

    body = (dist("rankle", "rknee") + dist("rknee", "rhip") + dist("root", "belly") + dist("belly", "chest")
            + dist("chest", "neck") + dist("neck", "head") + dist("head", "headtop"))
    return {
        "hl": dist("rshoulder", "relbow"), "hl_L": dist("lshoulder", "lelbow"),
        "sw": dist("rshoulder", "lshoulder"), "hw": dist("rhip", "lhip"),
        "chest_len": dist("chest", "neck"), "body_len": body, "deg": torch.ones_like(body),
    }


def _check_points(points: torch.Tensor, fps: float, up: int) -> torch.Tensor:
    check_shape(points, (None, None, len(POINT_NAMES), 3), "points")
    check_finite(points, "points")
    if points.shape[1] < 2:
        raise ValueError("points: need at least 2 frames")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if up not in (0, 1, 2):
        raise ValueError(f"up must be an axis index 0, 1 or 2, got {up}")
    return points.to(torch.float64)


@single_threaded
def compute_feature_values(points: torch.Tensor, fps: float, up: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """The real-valued quantity of each feature of §3 and the unit of its threshold.

    Args:
        points: (B, T, 24, 3) positions of ``POINT_NAMES`` in a right-handed world, metres.
        fps: capture rate (velocities are ×fps, smoothing windows are in ms).
        up: index of the world up axis (2 for torchtrack's z-up world).
    Returns:
        values (B, 41, T) float64, units (B, 41) float64 (the length each θ multiplies; 1 for angles).
    """
    X = _check_points(points, fps, up)

    def P(name):  # (B, T, 3)
        return X[:, :, _P[name]]

    sm = {f.number: f.smoothing_ms for f in FEATURES}
    up_vals = X[..., up]                                                   # (B, T, 24)
    min_up = up_vals.min(-1).values
    v = {}
    for s, o in (("R", "r"), ("L", "l")):
        n = 1 if s == "R" else 2
        wrist, fingers = P(o + "wrist"), P(o + "fingers")
        v[n] = vel_plane(P("neck"), P("rhip"), P("lhip"), wrist, fps, sm[n])
        v[n + 2] = nplane(P("chest"), P("neck"), P("neck"), wrist)
        v[n + 4] = vel_nplane(P("chest"), P("neck"), P("neck"), wrist, fps, sm[n + 4])
        v[n + 6] = angle_joint(P(o + "shoulder"), wrist, P(o + "elbow"))
        v[n + 10] = vel_nplane(wrist, P("root"), wrist, P("root"), fps, sm[n + 10])
        v[n + 12] = speed(fingers, fps, sm[n + 12])
        v[n + 16] = P(o + "toes")[..., up] - min_up
        v[n + 19] = angle_joint(P(o + "hip"), P(o + "ankle"), P(o + "knee"))
        v[n + 24] = torch.minimum(speed(P(o + "toes"), fps, sm[n + 24]), speed(P(o + "ankle"), fps, sm[n + 24]))
        v[n + 26] = angle_seg(P("neck"), P("root"), P(o + "elbow"), P(o + "shoulder"))
        v[n + 28] = angle_seg(P("neck"), P("root"), P(o + "hip"), P(o + "knee"))
        others = [i for name, i in _P.items() if name not in (o + "fingers", o + "wrist")]
        v[n + 32] = fingers[..., up] - up_vals[..., others].min(-1).values
        v[n + 39] = vel_plane(P("neck"), P("rhip"), P("lhip"), P(o + "ankle"), fps, sm[n + 39])
    v[9] = nplane(P("lshoulder"), P("rshoulder"), P("lwrist"), P("rwrist")).abs()
    v[10] = vel_nplane(P("lwrist"), P("rwrist"), P("rwrist"), P("lwrist"), fps, sm[10])
    v[15] = plane(P("root"), P("lhip"), P("lankle"), P("rankle"))
    v[16] = plane(P("root"), P("rankle"), P("rhip"), P("lankle"))
    v[19] = nplane(P("lhip"), P("rhip"), P("lankle"), P("rankle")).abs()
    d_r = nplane(P("lhip"), P("rhip"), P("lhip"), P("rankle"))
    d_l = nplane(P("lhip"), P("rhip"), P("lhip"), P("lankle"))
    v[22] = d_r - d_l
    v_r = vel_nplane(P("lhip"), P("rhip"), P("rhip"), P("rankle"), fps, sm[23])
    v_l = vel_nplane(P("lhip"), P("rhip"), P("rhip"), P("lankle"), fps, sm[23])
    v[23] = v_l - v_r
    v[24] = v_r - v_l
    v[31] = plane(P("lankle"), P("neck"), P("rankle"), P("root"))
    up_vec = torch.zeros(3, dtype=X.dtype)
    up_vec[up] = 1.0
    v[32] = (angle_between(P("neck") - P("root"), up_vec.expand_as(P("root"))) - 90.0).abs()
    rot = plane(P("rhip"), P("lhip"), P("neck"), P("lshoulder")) - plane(P("rhip"), P("lhip"), P("neck"),
                                                                         P("rshoulder"))
    v[35] = rot
    v[36] = rot
    v[37] = up_vals.max(-1).values - min_up
    ext = X[:, :, [_P[n] for n in ("lankle", "rankle", "lwrist", "rwrist", "headtop", "root")]]   # (B, T, 6, 3)
    horiz = ext.clone()
    horiz[..., up] = 0.0
    v[38] = (horiz[:, :, :, None] - horiz[:, :, None, :]).norm(dim=-1).flatten(-2).max(-1).values
    v[39] = speed(P("root"), fps, sm[39])

    values = torch.stack([v[f.number] for f in FEATURES], dim=1)           # (B, 41, T)
    lengths = compute_body_lengths(X)
    units = torch.stack([lengths[f.unit] for f in FEATURES], dim=1)        # (B, 41)
    return values, units


_OPS = {">": torch.gt, ">=": torch.ge, "<": torch.lt, "<=": torch.le}


def threshold_features(values: torch.Tensor, units: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lenient and strict tests ``value <op> θ·unit`` of §3. values (B, 41, T), units (B, 41) -> two (B, 41, T)
    bool tensors with strict ⊆ lenient."""
    lenient = torch.stack([_OPS[f.op](values[:, r], f.lenient * units[:, r, None]) for r, f in enumerate(FEATURES)],
                          dim=1)
    strict = torch.stack([_OPS[f.op](values[:, r], f.strict * units[:, r, None]) for r, f in enumerate(FEATURES)],
                         dim=1)
    return lenient, strict


def apply_hysteresis(lenient: torch.Tensor, strict: torch.Tensor) -> torch.Tensor:
    """The state machine of §2, ``s=0; if not s and strict: s=1; elif s and not lenient: s=0``, vectorised.

    With strict ⊆ lenient every frame either sets the state (strict), resets it (not lenient) or keeps it, so the
    output at t is the value of the last deciding frame at or before t (0 if none): found with a cumulative max
    of the deciding frames' indices. lenient, strict (..., T) bool -> (..., T) bool.
    """
    if (strict & ~lenient).any():
        raise ValueError("apply_hysteresis: strict must imply lenient")
    T = lenient.shape[-1]
    t = torch.arange(T, device=lenient.device).expand(lenient.shape)
    decides = strict | ~lenient
    last = torch.where(decides, t, torch.full_like(t, -1)).cummax(dim=-1).values
    state = torch.gather(strict, -1, last.clamp_min(0))
    return state & (last >= 0)


@single_threaded
def compute_relational_features(points: torch.Tensor, fps: float, up: int = 2) -> torch.Tensor:
    """All 41 features at the capture rate. points (B, T, 24, 3) -> (B, 41, T) bool (row r = feature r+1)."""
    values, units = compute_feature_values(points, fps, up)
    lenient, strict = threshold_features(values, units)
    return apply_hysteresis(lenient, strict)


def subsample_indices(n_frames: int, fps: float, target_fps: float = 30.0) -> torch.Tensor:
    """Capture-frame indices kept when sub-sampling to ``target_fps``: every k-th frame from frame 0 when
    fps = k·target_fps (§1); otherwise the nearest frame to each target time. -> (T30,) long."""
    k = fps / target_fps
    if abs(k - round(k)) < 1e-9 and round(k) >= 1:
        return torch.arange(0, n_frames, int(round(k)))
    n_out = int(math.floor((n_frames - 1) / k + 1e-9)) + 1
    return torch.round(torch.arange(n_out, dtype=torch.float64) * k).long().clamp_max(n_frames - 1)


def subsample_to_30hz(features: torch.Tensor, fps: float) -> torch.Tensor:
    """(..., T) -> (..., T30), keeping ``subsample_indices(T, fps)``."""
    return features[..., subsample_indices(features.shape[-1], fps)]


def compute_features_30hz(points: torch.Tensor, fps: float, up: int = 2) -> torch.Tensor:
    """Features at the capture rate, then sub-sampled to 30 Hz. (B, T, 24, 3) -> (B, 41, T30) bool."""
    return subsample_to_30hz(compute_relational_features(points, fps, up), fps)


def compute_features_from_poses(rig, pose: torch.Tensor, fps: float) -> torch.Tensor:
    """Features of pose sequences via the rig (z-up world). pose (B, T, P) -> (B, 41, T) bool, capture rate."""
    names = tuple(rig.feature_point_names)
    if names != POINT_NAMES:
        raise ValueError(f"rig.feature_point_names {names} differ from the 24 points of docs/retrieval.md §1")
    with torch.no_grad():
        pts = rig.points(pose, list(names))
    return compute_relational_features(pts, fps, up=2)


def mirror_feature_rows(x: torch.Tensor, dim: int = -2) -> torch.Tensor:
    """Swap left and right rows with ``MIRROR_PERMUTATION`` along ``dim`` (size 41)."""
    perm = torch.tensor(MIRROR_PERMUTATION, device=x.device) - 1
    return x.index_select(dim, perm)

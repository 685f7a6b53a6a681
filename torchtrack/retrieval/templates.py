"""Motion templates (Müller & Röder, SCA 2006; docs/retrieval.md §4): learning by iterated DTW warping and weighted
averaging with length re-balancing, quantization into {0, 1, *}, left/right mirroring, expansion for matching,
the automatic marking of MT priors (§6), the MT's pose table (ours: the training units' joint angles carried onto
the template columns, ``learn_pose_table``), and (de)serialisation of a template database.

Feature matrices are (f, n) float tensors (rows = features, columns = 30 Hz frames) with values in [0, 1];
column weights are (n,) float tensors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from torchtrack.core import true_runs
from torchtrack.retrieval.dtw import global_dtw_batched
from torchtrack.retrieval.mtcost import STAR, compute_mt_cost
from torchtrack.retrieval.threads import single_threaded
from torchtrack.retrieval.features import FEATURE_NAMES, MIRROR_PERMUTATION, feature_number, mirror_feature_rows


# ----------------------------------------------------------------------------------------------------------
# Length re-balancing (§4 step 4)

def round_half_away(x: torch.Tensor) -> torch.Tensor:
    """Round half away from zero (§4, ours)."""
    return torch.sign(x) * torch.floor(x.abs() + 0.5)


def expand_weighted_sequence(V: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Expand column i into max(1, round(w_i)) copies of weight w_i / copies.

    V (f, n), w (n,) -> V' (f, n'), w' (n',), origin (n',) long (source column of each output column)."""
    counts = round_half_away(w).clamp_min(1).long()
    origin = torch.repeat_interleave(torch.arange(w.shape[0]), counts)
    return V[:, origin], (w / counts)[origin], origin


def contract_weighted_sequence(V: torch.Tensor, w: torch.Tensor, min_weight: float = 0.75) -> tuple[torch.Tensor,
                                                                                                     torch.Tensor]:
    """Merge runs of light columns: scanning left to right, a column of weight >= ``min_weight`` is kept; a lighter
    one starts a group that takes the following columns until the group's weight reaches ``min_weight``; the
    group becomes one column (weighted mean, summed weight). A trailing group that never reaches it merges into
    the output column before it (§4, ours). V (f, n), w (n,) -> V' (f, n'), w' (n',)."""
    n = w.shape[0]
    cols: list[torch.Tensor] = []   # weighted sums
    ws: list[float] = []
    i = 0
    wl = w.tolist()
    while i < n:
        if wl[i] >= min_weight:
            cols.append(V[:, i] * wl[i])
            ws.append(wl[i])
            i += 1
            continue
        j, s = i, wl[i]
        while s < min_weight and j + 1 < n:
            j += 1
            s += wl[j]
        acc = (V[:, i:j + 1] * w[i:j + 1]).sum(dim=1)
        if s < min_weight and cols:   # hit the right border: merge into the previous output column
            cols[-1] = cols[-1] + acc
            ws[-1] += s
        else:
            cols.append(acc)
            ws.append(s)
        i = j + 1
    wt = torch.tensor(ws, dtype=w.dtype)
    return torch.stack(cols, dim=1) / wt, wt


def rebalance_weighted_sequence(V: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Expand, contract, expand again (§4 step 4)."""
    V, w, _ = expand_weighted_sequence(V, w)
    V, w = contract_weighted_sequence(V, w)
    V, w, _ = expand_weighted_sequence(V, w)
    return V, w


# ----------------------------------------------------------------------------------------------------------
# Learning (§4 steps 1–3)

def compute_weighted_cost_matrices(X: list[torch.Tensor], W: list[torch.Tensor], pairs: torch.Tensor) -> tuple[
        torch.Tensor, torch.Tensor, torch.Tensor]:
    """C(i, j) = mean_f |X_k(f, i) - X_l(f, j)| · (w_k(i) + w_l(j)) / 2 for the pairs (k, l) (§4 step 1).

    Returns the padded costs (B, N, M) and the valid sizes n (B,), m (B,)."""
    lengths = torch.tensor([x.shape[1] for x in X])
    nmax, f = int(lengths.max()), X[0].shape[0]
    A = torch.zeros(len(X), nmax, f, dtype=torch.float64)
    Wp = torch.zeros(len(X), nmax, dtype=torch.float64)
    for k, (x, w) in enumerate(zip(X, W)):
        A[k, : x.shape[1]] = x.T
        Wp[k, : x.shape[1]] = w
    k, l = pairs[:, 0], pairs[:, 1]
    C = torch.cdist(A[k], A[l], p=1) / f * (Wp[k][:, :, None] + Wp[l][:, None, :]) / 2
    return C, lengths[k], lengths[l]


def warp_onto_reference(x_l: torch.Tensor, w_l: torch.Tensor, path: torch.Tensor, n_ref: int) -> tuple[
        torch.Tensor, torch.Tensor]:
    """§4 step 2: each column of X_l matched to r reference columns gives each of them 1/r of its weight; a
    reference column gets the weighted sum of its matched columns. Returns the weighted column sums (f, n_ref)
    (= ww·Xwarp) and the weights ww (n_ref,)."""
    i, j = path[:, 0], path[:, 1]
    r = torch.bincount(j, minlength=x_l.shape[1]).to(w_l.dtype)
    share = w_l[j] / r[j]
    ww = torch.zeros(n_ref, dtype=w_l.dtype).index_add_(0, i, share)
    num = torch.zeros(x_l.shape[0], n_ref, dtype=x_l.dtype).index_add_(1, i, x_l[:, j] * share)
    return num, ww


@dataclass
class TemplateLearningResult:
    """The template built on the first reference, its weights, and the run's history."""
    values: torch.Tensor          # (f, n) in [0, 1]
    weights: torch.Tensor         # (n,)
    errors: list[float]           # error after each iteration
    n_iterations: int
    all_values: list[torch.Tensor] = field(default_factory=list)   # the K templates of the last iteration
    all_weights: list[torch.Tensor] = field(default_factory=list)


@single_threaded
def learn_motion_template(features: list[torch.Tensor], weights: list[torch.Tensor] | None = None,
                          max_iterations: int = 10, tolerance: float = 0.005) -> TemplateLearningResult:
    """Iterative warping and averaging of §4.

    Each iteration, for every reference k: align every other X_l to X_k by global DTW on the weighted cost
    (step 1), warp it onto X_k (step 2), average with the reference (step 3: T(:,i) = Σ_l ww_l(i)·Xwarp_l(:,i)
    / Σ_l ww_l(i), W(i) = Σ_l ww_l(i) / K) and re-balance the length (step 4). All K inputs are then replaced by
    their templates; error = max over pairs (k, l) of DTW cost / Σ W_k (the reference's new weights). Stops after
    ``max_iterations`` or when the error is ≤ ``tolerance`` or unchanged.

    Args:
        features: K matrices (f, n_k), Boolean or in [0, 1].
        weights: K column weights (n_k,), default 1.
    """
    K = len(features)
    if K == 0:
        raise ValueError("learn_motion_template: no feature matrices")
    X = [x.to(torch.float64) for x in features]
    W = [torch.ones(x.shape[1], dtype=torch.float64) for x in X] if weights is None else [
        w.to(torch.float64) for w in weights]
    if K == 1:
        return TemplateLearningResult(X[0], W[0], [0.0], 0, X, W)
    pairs = torch.tensor([(k, l) for k in range(K) for l in range(K) if k != l])
    errors: list[float] = []
    it = 0
    for it in range(1, max_iterations + 1):
        C, n, m = compute_weighted_cost_matrices(X, W, pairs)
        totals, paths = global_dtw_batched(C, n, m)
        newX, newW = [], []
        for k in range(K):
            num, den = X[k] * W[k], W[k].clone()
            for b in torch.nonzero(pairs[:, 0] == k)[:, 0].tolist():
                l = int(pairs[b, 1])
                nl, wl = warp_onto_reference(X[l], W[l], paths[b], X[k].shape[1])
                num, den = num + nl, den + wl
            Tk, Wk = rebalance_weighted_sequence(num / den, den / K)
            newX.append(Tk)
            newW.append(Wk)
        ref_weight = torch.tensor([float(newW[int(k)].sum()) for k in pairs[:, 0]], dtype=torch.float64)
        err = float((totals / ref_weight).max())
        X, W = newX, newW
        unchanged = bool(errors) and abs(err - errors[-1]) < 1e-12
        errors.append(err)
        if err <= tolerance or unchanged:
            break
    return TemplateLearningResult(X[0], W[0], errors, it, X, W)


# ----------------------------------------------------------------------------------------------------------
# Quantization, priors, the template object

def quantize_template(values: torch.Tensor, delta: float = 0.1) -> torch.Tensor:
    """§4: value ≤ δ -> 0, ≥ 1-δ -> 1, otherwise '*' (stored as ``STAR`` = 0.5). (f, n) -> (f, n)."""
    q = torch.full_like(values, STAR)
    q[values <= delta] = 0.0
    q[values >= 1.0 - delta] = 1.0
    return q


# kind -> (feature name for the right side, for the left side, consistent value); §6.
PRIOR_KINDS = {
    "foot_on_ground": ("footRHighVel", "footLHighVel", 0.0),
    "foot_to_front": ("footRMovesToFront", "footLMovesToFront", 1.0),
    "hand_to_front": ("handRToFrontRelTorso", "handLToFrontRelTorso", 1.0),
    "elbow_bent": ("elbowRBent", "elbowLBent", 1.0),
}


@dataclass(frozen=True)
class MTPrior:
    """A marked region of a quantized MT (§6): feature row ``feature`` (1-based) equals ``value`` on template
    columns [start, end] (inclusive, unexpanded columns)."""
    kind: str
    side: str     # "right" | "left"
    feature: int
    start: int
    end: int

    def to_dict(self) -> dict:
        return {"kind": self.kind, "side": self.side, "feature": self.feature, "start": self.start, "end": self.end}


def mark_mt_priors(quantized: torch.Tensor, min_columns: int = 3) -> list[MTPrior]:
    """Maximal runs of at least ``min_columns`` columns where the prior's feature row has its consistent value
    (§6, ours). quantized (41, n) -> list of MTPrior, ordered by kind, side, start."""
    out = []
    for kind, (right, left, value) in PRIOR_KINDS.items():
        for side, name in (("right", right), ("left", left)):
            f = feature_number(name)
            runs = true_runs((quantized[f - 1] == value).tolist(), min_columns)
            out += [MTPrior(kind, side, f, a, b) for a, b in runs]
    return out


def grounded_foot_priors(priors: list[MTPrior], heights: torch.Tensor, max_height: float, min_columns: int = 3
                         ) -> list[MTPrior]:
    """Cut the foot_on_ground priors to the template columns where the foot is at the floor (ours, for the action
    classes): footHighVel = 0 says the foot is slow, which in walking and jogging is the stance, but a crawl's or a
    getting-up's slow foot can be off the floor. ``heights`` (n, 2): per template column, the height of the left
    and right foot's lowest sole point above the clip's floor in the training units (their median, aligned as the
    pose table is, ``learn_pose_table``). A foot_on_ground prior keeps its maximal runs of at least
    ``min_columns`` columns with height ≤ ``max_height``; the other priors are kept as they are."""
    out = []
    for p in priors:
        if p.kind != "foot_on_ground":
            out.append(p)
            continue
        low = (heights[p.start: p.end + 1, 0 if p.side == "left" else 1] <= max_height).tolist()
        out += [MTPrior(p.kind, p.side, p.feature, p.start + a, p.start + b) for a, b in true_runs(low, min_columns)]
    return out


def mirror_class_name(name: str) -> str:
    """walk2StepsL <-> walk2StepsR (the trailing L/R letter)."""
    if name.endswith("L"):
        return name[:-1] + "R"
    if name.endswith("R"):
        return name[:-1] + "L"
    return name


# ----------------------------------------------------------------------------------------------------------
# The pose table (ours): what the training motions' joints do at each template column

@single_threaded
def learn_pose_table(quantized: torch.Tensor, units: list[torch.Tensor], unit_poses: list[torch.Tensor]
                     ) -> torch.Tensor:
    """The MT's pose table (ours): every training unit k (features (f, m_k), poses (m_k, P)) is aligned to the
    quantized MT (f, n) by global DTW on §5's local cost (``mtcost.compute_mt_cost`` with unit column weights);
    template column i takes the mean pose of the unit columns matched to it, and the table is the element-wise
    median over the units, (n, P).

    The MT says *what* the class's motion does column by column (relational features); the table says with which
    joint angles the training motions did it there, so a hit's DTW path can carry concrete joint-angle targets
    onto capture frames (``priors.allocate_priors`` with ``pose_reference = "database"``)."""
    if len(units) != len(unit_poses) or not units:
        raise ValueError(f"learn_pose_table: {len(units)} feature units and {len(unit_poses)} pose units")
    bad = [k for k, (u, p) in enumerate(zip(units, unit_poses)) if p.dim() != 2 or p.shape[0] != u.shape[1]]
    if bad:
        raise ValueError(f"learn_pose_table: units {bad} have poses of another length than their features")
    n = quantized.shape[1]
    lengths = torch.tensor([u.shape[1] for u in units])
    padded = torch.zeros(len(units), quantized.shape[0], int(lengths.max()), dtype=torch.float64)
    for k, u in enumerate(units):
        padded[k, :, : u.shape[1]] = u
    C = compute_mt_cost(quantized, torch.ones(n, dtype=torch.float64), padded)  # (K, n, M); padding ignored below
    _, paths = global_dtw_batched(C, torch.full((len(units),), n), lengths)
    tables = []
    for path, pose in zip(paths, unit_poses):
        i, j = path[:, 0], path[:, 1]
        p = pose.to(torch.float64)
        total = torch.zeros(n, p.shape[1], dtype=torch.float64).index_add_(0, i, p[j])
        tables.append(total / torch.bincount(i, minlength=n).to(torch.float64)[:, None])
    return torch.stack(tables).median(dim=0).values


@dataclass
class MotionTemplate:
    """A learned MT: averaged feature values (f, n) in [0, 1], column weights (n,), its quantization and
    marked priors; optionally its pose table ``poses`` (n, P) in radians (``learn_pose_table``; the rig's
    parameters ``torchtrack.rig.PARAM_NAMES``, root columns 0: the root is never a target)."""
    name: str
    values: torch.Tensor
    weights: torch.Tensor
    delta: float = 0.1
    priors: list[MTPrior] = field(default_factory=list)
    info: dict = field(default_factory=dict)
    poses: torch.Tensor | None = None

    @property
    def quantized(self) -> torch.Tensor:
        return quantize_template(self.values, self.delta)

    @property
    def n_columns(self) -> int:
        return int(self.values.shape[1])

    def expanded(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The quantized MT expanded by its weights for matching (§5): (f, n') values, (n',) weights,
        (n',) origin column."""
        return expand_weighted_sequence(self.quantized, self.weights)

    def mirrored(self) -> "MotionTemplate":
        """Left/right mirror: rows permuted by ``MIRROR_PERMUTATION``, priors' sides swapped, L <-> R name."""
        swap = {"right": "left", "left": "right"}
        priors = [MTPrior(p.kind, swap[p.side], MIRROR_PERMUTATION[p.feature - 1], p.start, p.end)
                  for p in self.priors]
        poses = None
        if self.poses is not None:
            from torchtrack.motion.motion import mirror_pose
            poses = mirror_pose(self.poses)
        return MotionTemplate(mirror_class_name(self.name), mirror_feature_rows(self.values, dim=0),
                              self.weights.clone(), self.delta, priors, dict(self.info), poses)

    def to_dict(self) -> dict:
        d = {"name": self.name, "delta": self.delta, "weights": [round(float(w), 6) for w in self.weights],
             "values": [[round(float(v), 6) for v in row] for row in self.values],
             "priors": [p.to_dict() for p in self.priors], "info": self.info}
        if self.poses is not None:
            d["poses"] = [[round(float(v), 6) for v in row] for row in self.poses]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "MotionTemplate":
        values = torch.tensor(d["values"], dtype=torch.float64)
        weights = torch.tensor(d["weights"], dtype=torch.float64)
        if values.dim() != 2 or values.shape[0] != len(FEATURE_NAMES) or weights.shape != (values.shape[1],):
            raise ValueError(f"template {d.get('name')!r}: expected values (41, n) and weights (n,), got "
                             f"{tuple(values.shape)} and {tuple(weights.shape)}")
        priors = [MTPrior(p["kind"], p["side"], int(p["feature"]), int(p["start"]), int(p["end"]))
                  for p in d.get("priors", [])]
        poses = None
        if "poses" in d:
            from torchtrack.rig import PARAM_NAMES
            poses = torch.tensor(d["poses"], dtype=torch.float64)
            if poses.shape != (values.shape[1], len(PARAM_NAMES)):
                raise ValueError(f"template {d.get('name')!r}: expected poses ({values.shape[1]}, "
                                 f"{len(PARAM_NAMES)}), got {tuple(poses.shape)}")
        return cls(d["name"], values, weights, float(d.get("delta", 0.1)), priors, dict(d.get("info", {})), poses)


def learn_class_template(name: str, features: list[torch.Tensor], delta: float = 0.1, max_iterations: int = 10,
                         tolerance: float = 0.005, prior_min_columns: int = 3,
                         poses: list[torch.Tensor] | None = None) -> MotionTemplate:
    """Learn one class's MT (§4) and mark its priors (§6) on the quantization; with the units' ``poses``
    (K of (m_k, P)), also its pose table (``learn_pose_table``)."""
    res = learn_motion_template([f.to(torch.float64) for f in features], max_iterations=max_iterations,
                                tolerance=tolerance)
    mt = MotionTemplate(name, res.values, res.weights, delta, info={
        "n_training": len(features), "iterations": res.n_iterations, "errors": [round(e, 6) for e in res.errors],
        "training_lengths": [int(f.shape[1]) for f in features]})
    mt.priors = mark_mt_priors(mt.quantized, prior_min_columns)
    if poses is not None:
        mt.poses = learn_pose_table(mt.quantized, features, poses)
    return mt


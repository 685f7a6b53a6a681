"""Retrieval: relational features, motion templates, subsequence DTW, classification, MT priors
(Baak et al. 2009, Sects. 3.1-3.3; reference: docs/retrieval.md).

- ``features``: the 41 Boolean features (B, T, 24, 3) -> (B, 41, T), hysteresis, 30 Hz sub-sampling.
- ``templates``: MT learning (warping, averaging, re-balancing), quantization, mirroring, MT priors.
- ``dtw``: subsequence DTW (``subsequence_dtw``), backtracking, Δ^min / Δ^arg, hit selection; global DTW.
- ``mtcost``: the quantized-MT value convention (``STAR``) and the MT cost (Eq. 5), shared by learning and
  classification.
- ``classify``: Δ_p for all classes, hits, per-frame labels.
- ``priors``: ``transfer_priors(hit, template)`` -> [(kind, side, start, end)] in capture frames (data only).
- ``database``: the six-class template database (generated from the training cycles; needs rig and motion).
"""

from torchtrack.retrieval.classify import Classification, Hit, classify_features, classify_points
from torchtrack.retrieval.dtw import (
    backtrack_subsequence_path, compute_accumulated_cost_subsequence_dtw, compute_delta_min, select_hits,
    subsequence_dtw,
)
from torchtrack.retrieval.mtcost import compute_mt_cost
from torchtrack.retrieval.features import (
    FEATURE_NAMES, MIRROR_PERMUTATION, POINT_NAMES, compute_features_30hz, compute_features_from_poses,
    compute_relational_features,
)
from torchtrack.retrieval.priors import transfer_priors
from torchtrack.retrieval.templates import MotionTemplate, learn_motion_template, quantize_template

__all__ = [
    "Classification", "Hit", "classify_features", "classify_points", "compute_mt_cost",
    "backtrack_subsequence_path", "compute_accumulated_cost_subsequence_dtw", "compute_delta_min", "select_hits",
    "subsequence_dtw", "FEATURE_NAMES", "MIRROR_PERMUTATION", "POINT_NAMES", "compute_features_30hz",
    "compute_features_from_poses", "compute_relational_features", "transfer_priors", "MotionTemplate",
    "learn_motion_template", "quantize_template",
]

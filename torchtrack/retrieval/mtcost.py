"""The quantized-MT value convention and §5's local cost between a quantized MT and a feature sequence
(docs/retrieval.md §§4–5; Baak et al. 2009, Eq. 5).

Both MT learning (``templates.learn_pose_table`` aligns training units to the MT on this cost) and classification
(``classify.compute_delta_functions``) use it; it lives here, below both, so that neither imports the other for it.
"""

from __future__ import annotations

import torch

STAR = 0.5  # the value that stores '*' in a quantized template


def compute_mt_cost(template_values: torch.Tensor, template_weights: torch.Tensor,
                    features: torch.Tensor) -> torch.Tensor:
    """Local cost between an expanded quantized MT and a Boolean feature sequence (§5):

    c(i, j) = #{f: T(f,i) ≠ * and T(f,i) ≠ Y(f,j)} / max(1, #{f: T(f,i) ≠ *}) · (w_T(i) + 1)/2 / n.

    Args:
        template_values: (f, n) in {0, 1, STAR}; template_weights: (n,); features: (..., f, L) bool.
    Returns:
        (..., n, L) float64.
    """
    T = template_values.to(torch.float64)
    care = (T != STAR).to(torch.float64)                          # (f, n)
    Y = features.to(torch.float64)
    ones = care * (T == 1.0)
    zeros = care * (T == 0.0)
    # mismatches: template 1 where Y is 0, or template 0 where Y is 1
    mism = ones.T @ (1.0 - Y) + zeros.T @ Y                       # (..., n, L)
    n = T.shape[1]
    scale = (template_weights.to(torch.float64) + 1.0) / 2.0 / n / care.sum(0).clamp_min(1.0)
    return mism * scale[:, None]

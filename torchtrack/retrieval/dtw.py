"""Dynamic time warping in torch: the subsequence DTW of MT matching (docs/retrieval.md §5) and the plain global DTW
of MT learning (§4), with backtracking, Δ^min / Δ^arg (Baak et al. 2009, Eqs. 6, 7) and hit selection.

Axis convention everywhere: cost (..., n, L) with n = template (query) columns on axis -2 and L = sequence
frames on axis -1; this is librosa's ``C`` with ``subseq=True`` (its first axis is the query).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchtrack.retrieval.threads import single_threaded
# Subsequence DTW steps (Δi, Δj) and weights of §5, in order of preference on ties (first wins, as librosa).
SUBSEQ_STEPS = ((1, 1), (1, 2), (2, 1))
SUBSEQ_WEIGHTS = (1.0, 1.0, 2.0)


@single_threaded
def compute_accumulated_cost_subsequence_dtw(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor,
                                                                           torch.Tensor]:
    """Accumulated cost of subsequence DTW (§5), with the step taken and the start of each best path.

    D(0, j) = c(0, j) (free start); for i >= 1
    D(i, j) = min{ D(i-1, j-1) + c(i, j),  D(i-1, j-2) + c(i, j),  D(i-2, j-1) + 2·c(i, j) },
    +inf where unreachable. Vectorised over j and the leading dims; the only loop is over the n template rows.

    Args:
        cost: (..., n, L) local cost, template rows × sequence columns.
    Returns:
        D (..., n, L); step (..., n, L) int8, index into ``SUBSEQ_STEPS`` of the chosen predecessor (-1 on row 0
        and where unreachable); start (..., n, L) long, the sequence column where the best path into (i, j)
        begins (meaningful where D is finite).
    """
    if cost.dim() < 2:
        raise ValueError(f"cost: expected (..., n, L), got {tuple(cost.shape)}")
    if torch.isnan(cost).any():
        raise ValueError("cost: contains NaN")
    n, L = cost.shape[-2:]
    lead = cost.shape[:-2]
    # D and the start indices padded with two columns on the left (+inf / 0), so that the shifted predecessors
    # D(i-1, j-1), D(i-1, j-2), D(i-2, j-1) are plain slices.
    Dp = torch.full(lead + (n, L + 2), math.inf, dtype=cost.dtype, device=cost.device)
    Sp = torch.zeros(lead + (n, L + 2), dtype=torch.long, device=cost.device)
    step = torch.zeros(lead + (n, L), dtype=torch.int8, device=cost.device)
    Dp[..., 0, 2:] = cost[..., 0, :]
    Sp[..., 0, 2:] = torch.arange(L, device=cost.device)
    for i in range(1, n):
        c = cost[..., i, :]
        best = Dp[..., i - 1, 1:-1] + SUBSEQ_WEIGHTS[0] * c          # step (1, 1)
        s = Sp[..., i - 1, 1:-1]
        cand = Dp[..., i - 1, :-2] + SUBSEQ_WEIGHTS[1] * c           # step (1, 2)
        take = cand < best                                           # strict: the earlier step wins ties
        best = torch.where(take, cand, best)
        s = torch.where(take, Sp[..., i - 1, :-2], s)
        st = take.to(torch.int8)
        if i >= 2:
            cand = Dp[..., i - 2, 1:-1] + SUBSEQ_WEIGHTS[2] * c      # step (2, 1)
            take = cand < best
            best = torch.where(take, cand, best)
            s = torch.where(take, Sp[..., i - 2, 1:-1], s)
            st = torch.where(take, torch.full_like(st, 2), st)
        Dp[..., i, 2:] = best
        Sp[..., i, 2:] = s
        step[..., i, :] = st
    D = Dp[..., 2:]
    step[..., 0, :] = -1
    step[~torch.isfinite(D)] = -1
    start = Sp[..., 2:]
    return D, step, start


def subsequence_dtw(cost: torch.Tensor) -> torch.Tensor:
    """Accumulated cost matrix D (..., n, L) of subsequence DTW (§5); Δ = D[..., -1, :]."""
    return compute_accumulated_cost_subsequence_dtw(cost)[0]


def backtrack_subsequence_path(step: torch.Tensor, end: int) -> torch.Tensor:
    """Full alignment path of the best subsequence match ending at sequence column ``end``.

    Args:
        step: (n, L) int8 from ``compute_accumulated_cost_subsequence_dtw``.
        end: sequence column j with D(n-1, j) finite.
    Returns:
        path (K, 2) long, rows (i, j) from (0, start) to (n-1, end), in increasing order. Intermediate sequence
        columns skipped by a (1, 2) step, and template rows skipped by a (2, 1) step, are not listed.
    """
    st = step.cpu().numpy()
    i, j = st.shape[0] - 1, int(end)
    path = [(i, j)]
    while i > 0:
        s = int(st[i, j])
        if s < 0:
            raise ValueError(f"backtrack_subsequence_path: cell ({i}, {j}) is unreachable")
        di, dj = SUBSEQ_STEPS[s]
        i, j = i - di, j - dj
        path.append((i, j))
    return torch.tensor(path[::-1], dtype=torch.long)


def compute_delta_min(deltas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Δ^min(j) = min_p Δ_p(j) (Eq. 6) and Δ^arg(j) = argmin_p Δ_p(j) (Eq. 7). deltas (..., P, L) -> two (..., L)."""
    return deltas.min(dim=-2)


@dataclass
class RawHit:
    """A hit of §5 in 30 Hz sequence columns: inclusive [start, end], the class index and the cost Δ(end)."""
    start: int
    end: int
    class_index: int
    cost: float


def select_hits(delta: torch.Tensor, starts: torch.Tensor, tau: float,
                classes: torch.Tensor | None = None) -> list[RawHit]:
    """Hit selection of docs/retrieval.md §5 (the toolbox's essential local minima), exactly:

    repeat while min Δ <= τ: e = argmin Δ; s = start of the best path ending at e; L = e-s+1; if s lies in the
    start zone of an earlier hit record nothing, else record (s, e, class, cost) and mark the start zone
    [s-⌈0.1L⌉, s+⌈0.5L⌉); in both cases set Δ = ∞ on [e-⌈0.5L⌉, e+⌈0.1L⌉] (closed).

    The start zone is half-open (docs/retrieval.md §5): the next two-step unit of the other foot starts half a unit
    later, exactly on the zone's upper end s+⌈0.5L⌉, and a closed zone dropped it.

    Args:
        delta: (L,) Δ (e.g. Δ^min); starts: (L,) long start column of the path ending at each j;
        classes: (L,) long class index per column (e.g. Δ^arg), default 0.
    Returns:
        hits in the order found (increasing cost).
    """
    d = delta.detach().to(torch.float64).cpu().clone()
    st = starts.cpu()
    cl = classes.cpu() if classes is not None else torch.zeros_like(st)
    Ln = d.shape[0]
    in_start_zone = torch.zeros(Ln, dtype=torch.bool)
    hits: list[RawHit] = []
    while Ln and float(d.min()) <= tau:
        e = int(d.argmin())
        s = int(st[e])
        length = e - s + 1
        if not in_start_zone[s]:
            hits.append(RawHit(s, e, int(cl[e]), float(delta[e])))
            in_start_zone[max(0, s - math.ceil(0.1 * length)): s + math.ceil(0.5 * length)] = True   # [a, b)
        d[max(0, e - math.ceil(0.5 * length)): e + math.ceil(0.1 * length) + 1] = math.inf
    return hits


# ----------------------------------------------------------------------------------------------------------
# Global DTW for MT learning (§4, step 1).

@single_threaded
def global_dtw_batched(cost: torch.Tensor, n: torch.Tensor, m: torch.Tensor) -> tuple[torch.Tensor,
                                                                                      list[torch.Tensor]]:
    """Plain global DTW with steps (1,1), (0,1), (1,0) of weight 1, both ends fixed, ties preferring the diagonal
    (then the (0,1) step), for a batch of padded cost matrices.

    Args:
        cost: (B, N, M) local costs; pair b uses the top-left n[b] × m[b] block (the rest is ignored).
        n, m: (B,) long valid sizes.
    Returns:
        total (B,) accumulated cost D(n-1, m-1); paths: list of B (K_b, 2) long tensors of (i, j), start to end.
    Loops over anti-diagonals (N+M-1 steps), vectorised over the batch and the cells of each anti-diagonal.
    """
    B, N, M = cost.shape
    D = torch.full((B, N + 1, M + 1), math.inf, dtype=cost.dtype)
    D[:, 0, 0] = 0.0
    arg = torch.zeros((B, N, M), dtype=torch.int8)
    c = cost.clone()
    valid = (torch.arange(N)[None, :, None] < n[:, None, None]) & (torch.arange(M)[None, None, :] < m[:, None, None])
    c[~valid] = math.inf
    for k in range(N + M - 1):
        i = torch.arange(max(0, k - M + 1), min(N, k + 1))
        j = k - i
        # predecessors: diagonal (i-1, j-1), then (i, j-1) [a (0,1) step], then (i-1, j) [a (1,0) step]
        cand = torch.stack([D[:, i, j], D[:, i + 1, j], D[:, i, j + 1]], dim=-1)
        best, a = cand.min(dim=-1)
        D[:, i + 1, j + 1] = best + c[:, i, j]
        arg[:, i, j] = a.to(torch.int8)
    bidx = torch.arange(B)
    total = D[bidx, n, m]
    # Vectorised backtracking over the batch: every pair steps back until it reaches (0, 0).
    ii, jj = (n - 1).clone(), (m - 1).clone()
    steps_i, steps_j = [ii.clone()], [jj.clone()]
    di = torch.tensor([1, 0, 1])
    dj = torch.tensor([1, 1, 0])
    while bool(((ii > 0) | (jj > 0)).any()):
        active = (ii > 0) | (jj > 0)
        a = arg[bidx, ii.clamp_min(0), jj.clamp_min(0)].long()
        # On the borders only one move is possible (D is +inf outside), which arg already encodes.
        ii = torch.where(active, ii - di[a], ii)
        jj = torch.where(active, jj - dj[a], jj)
        steps_i.append(torch.where(active, ii, torch.full_like(ii, -1)))
        steps_j.append(torch.where(active, jj, torch.full_like(jj, -1)))
    I = torch.stack(steps_i[::-1], dim=1)
    J = torch.stack(steps_j[::-1], dim=1)
    paths = [torch.stack([I[b][I[b] >= 0], J[b][J[b] >= 0]], dim=-1) for b in range(B)]
    return total, paths

"""Subsequence DTW (docs/retrieval.md §5) against librosa, backtracking, Δ^min/Δ^arg and hit selection."""

import math

import librosa
import numpy as np
import pytest
import torch

from torchtrack.retrieval.dtw import (
    backtrack_subsequence_path, compute_accumulated_cost_subsequence_dtw, compute_delta_min, global_dtw_batched,
    select_hits, subsequence_dtw,
)

STEPS = np.array([[1, 1], [1, 2], [2, 1]])
WEIGHTS = np.array([1.0, 1.0, 2.0])


def librosa_subseq(C, backtrack=True):
    """librosa's C is (query N, sequence M) with subseq=True: its first axis is our template axis."""
    return librosa.sequence.dtw(C=C, subseq=True, step_sizes_sigma=STEPS, weights_mul=WEIGHTS, backtrack=backtrack)


@pytest.mark.parametrize("n,L,seed", [(1, 6, 0), (2, 9, 1), (3, 3, 2), (7, 50, 3), (33, 300, 4), (40, 20, 5)])
def test_accumulated_cost_equals_librosa_exactly(n, L, seed):
    C = np.random.default_rng(seed).random((n, L))
    D = subsequence_dtw(torch.from_numpy(C)).numpy()
    D_ref = librosa_subseq(C, backtrack=False)
    # same definitions (free start D[0] = C[0], +inf where unreachable, same sums): bitwise equal, inf included
    assert np.array_equal(D, D_ref)


def test_path_equals_librosa_and_start_matches_backtracking():
    rng = np.random.default_rng(11)
    for _ in range(5):
        C = rng.random((12, 80))
        D, step, start = compute_accumulated_cost_subsequence_dtw(torch.from_numpy(C))
        e = int(torch.argmin(D[-1]))
        path = backtrack_subsequence_path(step, e).numpy()
        _, wp = librosa_subseq(C)           # librosa backtracks from the argmin of the last row
        assert np.array_equal(path, wp[::-1])
        assert path[0, 0] == 0 and path[-1].tolist() == [11, e] and start[-1, e] == path[0, 1]
        # the path's weighted cost is D at its end
        w = {(1, 1): 1.0, (1, 2): 1.0, (2, 1): 2.0}
        total = C[path[0, 0], path[0, 1]] + sum(w[tuple(b - a)] * C[b[0], b[1]] for a, b in zip(path, path[1:]))
        assert total == pytest.approx(float(D[-1, e]))
        # every start agrees with backtracking from every finite end
        for j in torch.nonzero(torch.isfinite(D[-1]))[:, 0].tolist()[::7]:
            assert backtrack_subsequence_path(step, j)[0, 1] == start[-1, j]


def test_batched_over_leading_dims_and_unreachable_cells():
    C = torch.rand(2, 3, 6, 40, dtype=torch.float64)
    D = subsequence_dtw(C)
    for a in range(2):
        for b in range(3):
            assert torch.equal(D[a, b], subsequence_dtw(C[a, b]))
    # row i can only be reached from column ceil(i/2) on (the steepest step is (2, 1))
    D = subsequence_dtw(torch.rand(9, 12, dtype=torch.float64))
    for i in range(9):
        first = math.ceil(i / 2)
        assert torch.isinf(D[i, :first]).all() and torch.isfinite(D[i, first:]).all()


def test_finds_an_embedded_pattern():
    rng = np.random.default_rng(0)
    seq = rng.random(120)
    q = seq[50:70]
    C = torch.from_numpy(np.abs(q[:, None] - seq[None, :]))
    D, step, start = compute_accumulated_cost_subsequence_dtw(C)
    e = int(torch.argmin(D[-1]))
    assert D[-1, e] == 0 and e == 69 and start[-1, e] == 50


def test_delta_min_and_arg():
    d = torch.tensor([[0.3, 0.1, 0.5], [0.2, 0.4, 0.5]])
    m, a = compute_delta_min(d)
    assert m.tolist() == pytest.approx([0.2, 0.1, 0.5]) and a.tolist() == [1, 0, 0]


def test_hit_selection_rules():
    # two clean minima of length 10 and a spurious minimum whose start lies in the first hit's start zone
    L = 60
    delta = torch.full((L,), 1.0, dtype=torch.float64)
    starts = torch.arange(L) - 9
    delta[20], delta[45] = 0.02, 0.05
    delta[30] = 0.04           # ends at 30, but give it the start of the first hit's zone
    starts[30] = 12            # first hit: s = 11, L = 10 -> start zone [10, 16)
    classes = torch.zeros(L, dtype=torch.long)
    classes[45] = 2
    hits = select_hits(delta, starts.clamp_min(0), tau=0.1, classes=classes)
    assert [(h.start, h.end, h.class_index) for h in hits] == [(11, 20, 0), (36, 45, 2)]
    assert hits[0].cost == pytest.approx(0.02)
    # above tau: nothing; the suppression window [e - 5, e + 1] removes a neighbouring minimum
    assert select_hits(delta, starts.clamp_min(0), tau=0.01) == []
    delta[24] = 0.03          # e = 24 with s = 15 (in zone) is recorded as nothing
    delta[21] = 0.03          # inside [20 - 5, 20 + 1]: suppressed by the first hit
    hits = select_hits(delta, starts.clamp_min(0), tau=0.1, classes=classes)
    assert [(h.start, h.end) for h in hits] == [(11, 20), (36, 45)]


def test_start_zone_is_half_open():
    """docs/retrieval.md §5: the start zone of a hit (s, L) is [s - ⌈0.1L⌉, s + ⌈0.5L⌉): a unit starting
    exactly on its upper end (the next two-step unit of the other foot) is a hit; one starting a column earlier,
    or on the zone's lower end, is not."""
    L = 60
    delta = torch.full((L,), 1.0, dtype=torch.float64)
    starts = torch.arange(L) - 9
    delta[20] = 0.02           # first hit: s = 11, e = 20, L = 10 -> start zone [10, 16), Δ = ∞ on [15, 21]
    classes = torch.zeros(L, dtype=torch.long)
    classes[25] = 1
    delta[25], starts[25] = 0.03, 16   # starts exactly on the zone's upper end 11 + ⌈0.5·10⌉ = 16: recorded
    hits = select_hits(delta, starts.clamp_min(0), tau=0.1, classes=classes)
    assert [(h.start, h.end, h.class_index) for h in hits] == [(11, 20, 0), (16, 25, 1)]
    for inside in (15, 10):    # the last column of the zone and its (closed) lower end: nothing recorded
        starts[25] = inside
        hits = select_hits(delta, starts.clamp_min(0), tau=0.1, classes=classes)
        assert [(h.start, h.end) for h in hits] == [(11, 20)], inside
    starts[25] = 9             # just below the lower end: recorded
    assert [(h.start, h.end) for h in select_hits(delta, starts.clamp_min(0), tau=0.1)] == [(11, 20), (9, 25)]


def test_global_dtw_equals_librosa_default():
    rng = np.random.default_rng(5)
    sizes = [(10, 12), (5, 12), (10, 3), (1, 4), (7, 7)]
    C = torch.from_numpy(rng.random((len(sizes), 10, 12)))
    n, m = torch.tensor([s[0] for s in sizes]), torch.tensor([s[1] for s in sizes])
    total, paths = global_dtw_batched(C, n, m)
    for b, (nn, mm) in enumerate(sizes):
        D, wp = librosa.sequence.dtw(C=C[b, :nn, :mm].numpy(), backtrack=True)   # steps (1,1),(0,1),(1,0)
        assert total[b].item() == pytest.approx(D[-1, -1]) and np.array_equal(paths[b].numpy(), wp[::-1])
    # ties prefer the diagonal
    total, paths = global_dtw_batched(torch.zeros(1, 4, 4, dtype=torch.float64), torch.tensor([4]),
                                      torch.tensor([4]))
    assert paths[0].tolist() == [[0, 0], [1, 1], [2, 2], [3, 3]]

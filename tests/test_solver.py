"""Batched Levenberg–Marquardt: exactness on linear problems, batching, bounds, masks, robust IRLS, fallbacks."""

import math

import pytest
import torch

from torchtrack.tracking import robust
from torchtrack.tracking.modality import LinearModality, Modality, Residuals
from torchtrack.tracking.solver import (
    COST_TOL, GRAD_TOL, STEP_TOL, levenberg_marquardt, normal_equations, robust_cost, solve_alternating,
    solve_damped,
)



@pytest.fixture(autouse=True)
def _float64_default():
    """These tests check exactness, so they run in float64 (restored afterwards for other test files)."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def _linear_problem(B=3, M=20, P=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, M, P, generator=g)
    b = torch.randn(B, M, generator=g)
    w = torch.rand(B, M, generator=g) + 0.5
    return A, b, w


class Rosenbrock(Modality):
    """r = [a (y − x²), 1 − x] per problem, a (B,): minimum at (1, 1), curved valley (GN overshoots)."""

    def __init__(self, a):
        super().__init__("rosenbrock")
        self.a = a

    def residuals(self, pose, with_jacobian=True):
        x, y = pose[:, 0], pose[:, 1]
        a = self.a.to(pose.dtype)
        r = torch.stack([a * (y - x * x), 1 - x], dim=1)
        J = None
        if with_jacobian:
            z = torch.zeros_like(x)
            J = torch.stack([torch.stack([-2 * a * x, a], -1), torch.stack([-torch.ones_like(x), z], -1)], 1)
        return Residuals(r, J, name=self.name)


class ExpFit(Modality):
    """Fit y_j ≈ p0 exp(p1 t_j) + p2 for each problem's own data (t (M,), y (B, M))."""

    def __init__(self, t, y, loss="l2", k=1.0):
        super().__init__("expfit", loss=loss, loss_scale=k)
        self.t, self.y = t, y

    def residuals(self, pose, with_jacobian=True):
        p0, p1, p2 = pose[:, :1], pose[:, 1:2], pose[:, 2:3]
        e = torch.exp(p1 * self.t)
        r = p0 * e + p2 - self.y
        J = torch.stack([e, p0 * self.t * e, torch.ones_like(e)], -1) if with_jacobian else None
        return Residuals(r, J, name=self.name)


def test_lm_zero_damping_solves_weighted_linear_least_squares_in_one_step():
    A, b, w = _linear_problem()
    x_star = torch.linalg.solve(A.mT @ (w[..., None] * A), A.mT @ (w * b)[..., None]).squeeze(-1)
    x0 = torch.randn(3, 5)
    for mode in ("lm", "gn"):
        x, info = levenberg_marquardt(x0, [LinearModality(A, b, w)], max_iters=1, mode=mode, damping_init=0.0)
        assert torch.allclose(x, x_star, atol=1e-10), mode
        assert info.iterations.tolist() == [1, 1, 1]
        expected = 0.5 * (w * (torch.einsum("bmp,bp->bm", A, x_star) - b) ** 2).sum(-1)
        assert torch.allclose(info.final_cost, expected, rtol=1e-10)
    # With the default damping LM needs more than one step but gets there and says so.
    x, info = levenberg_marquardt(x0, [LinearModality(A, b, w)], max_iters=30)
    assert torch.allclose(x, x_star, atol=1e-8) and info.converged.all()


def test_two_modalities_sum_and_weights_scale_the_energy():
    A, b, w = _linear_problem(B=2, M=12, P=4)
    m1 = LinearModality(A[:, :6], b[:, :6], name="a", weight=2.0)
    m2 = LinearModality(A[:, 6:], b[:, 6:], name="b", weight=torch.tensor([0.5, 3.0]))
    wt = torch.cat([torch.full((2, 6), 2.0), torch.tensor([0.5, 3.0])[:, None].expand(2, 6)], 1)
    x_star = torch.linalg.solve(A.mT @ (wt[..., None] * A), A.mT @ (wt * b)[..., None]).squeeze(-1)
    x, info = levenberg_marquardt(torch.zeros(2, 4), [m1, m2], max_iters=1, damping_init=0.0)
    assert torch.allclose(x, x_star, atol=1e-10)
    _, parts = robust_cost([m1.residuals(x), m2.residuals(x)], [m1, m2])
    assert torch.allclose(parts["a"] + parts["b"], info.final_cost)


def test_tikhonov_regularises_the_update():
    A, b, w = _linear_problem(B=2)
    x0 = torch.randn(2, 5)
    T = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    H = A.mT @ (w[..., None] * A)
    g = (A.mT @ (w * (torch.einsum("bmp,bp->bm", A, x0) - b))[..., None]).squeeze(-1)
    expected = x0 - torch.linalg.solve(H + torch.diag(T), g[..., None]).squeeze(-1)
    x, _ = levenberg_marquardt(x0, [LinearModality(A, b, w)], 1, mode="gn", tikhonov=T)
    assert torch.allclose(x, expected, atol=1e-10)


def test_rosenbrock_lm_rejects_overshoots_and_converges():
    a = torch.tensor([10.0, 10.0, 10.0])
    x0 = torch.tensor([[-1.2, 1.0], [2.0, -1.0], [0.0, 3.0]])
    seen = []
    x, info = levenberg_marquardt(x0, [Rosenbrock(a)], 200, callback=seen.append, step_tol=1e-12)
    assert torch.allclose(x, torch.ones(3, 2), atol=1e-8)
    assert info.converged.all()
    hist = info.cost_history
    assert (hist[:, 1:] <= hist[:, :-1]).all(), "LM cost must never increase"
    assert (info.accepted < info.iterations).any(), "this problem needs rejected steps"
    assert len(seen) == hist.shape[1] - 1 and seen[0].iteration == 1
    assert torch.allclose(torch.stack([s.cost for s in seen], 1), hist[:, 1:])


def test_batch_equals_separate_runs():
    g = torch.Generator().manual_seed(3)
    B, M = 5, 40
    t = torch.linspace(0, 2, M)
    truth = torch.stack([torch.rand(B, generator=g) + 0.5, torch.rand(B, generator=g) - 0.5,
                         torch.randn(B, generator=g)], 1)
    y = truth[:, :1] * torch.exp(truth[:, 1:2] * t) + truth[:, 2:] + 0.01 * torch.randn(B, M, generator=g)
    x0 = truth + 0.5 * torch.randn(B, 3, generator=g)
    xb, ib = levenberg_marquardt(x0, [ExpFit(t, y)], 50)
    assert len(set(ib.iterations.tolist())) > 1, "problems should need different iteration counts"
    for i in range(B):
        xi, ii = levenberg_marquardt(x0[i:i + 1], [ExpFit(t, y[i:i + 1])], 50)
        assert torch.allclose(xb[i], xi[0], atol=1e-12, rtol=0)
        assert ii.iterations.item() == ib.iterations[i].item()
        k = ii.cost_history.shape[1]
        assert torch.allclose(ib.cost_history[i, :k], ii.cost_history[0], rtol=1e-12)
        assert torch.allclose(ib.cost_history[i, k:], ii.final_cost.expand(ib.cost_history.shape[1] - k))


def test_free_mask_keeps_fixed_parameters_and_solves_the_rest():
    A, b, w = _linear_problem(B=2, P=6)
    x0 = torch.randn(2, 6)
    free = torch.tensor([True, False, True, True, False, True])
    x, _ = levenberg_marquardt(x0, [LinearModality(A, b, w)], 1, damping_init=0.0, free_mask=free)
    assert torch.equal(x[:, ~free], x0[:, ~free])
    Af = A[:, :, free]
    bf = b - torch.einsum("bmp,bp->bm", A[:, :, ~free], x0[:, ~free])
    xf = torch.linalg.solve(Af.mT @ (w[..., None] * Af), Af.mT @ (w * bf)[..., None]).squeeze(-1)
    assert torch.allclose(x[:, free], xf, atol=1e-10)


def test_bounds_projected_lm_satisfies_kkt():
    A, b, w = _linear_problem(B=4, M=30, P=6, seed=5)
    mod = LinearModality(A, b, w)
    x_unc, _ = levenberg_marquardt(torch.zeros(4, 6), [mod], 1, damping_init=0.0)
    lower = torch.full((6,), -0.1)
    upper = torch.full((6,), 0.1)
    assert ((x_unc < lower) | (x_unc > upper)).any(-1).all(), "the bounds must bind in every problem"
    x, info = levenberg_marquardt(torch.zeros(4, 6), [mod], 200, lower=lower, upper=upper, step_tol=1e-12)
    assert ((x >= lower) & (x <= upper)).all()
    _, g = normal_equations([mod.residuals(x)], [mod])
    at_lo, at_hi = x <= lower + 1e-9, x >= upper - 1e-9
    free = ~(at_lo | at_hi)
    assert (g[free].abs() < 1e-6).all(), "stationary in the free parameters"
    assert (g[at_lo] >= -1e-6).all() and (g[at_hi] <= 1e-6).all(), "bound multipliers have the right sign"
    assert (at_lo | at_hi).any()


def test_rank_deficient_gauss_newton_falls_back_to_minimum_norm_step():
    A, b, _ = _linear_problem(B=2, M=15, P=3)
    A = torch.cat([A, A[:, :, :1]], 2)          # column 3 duplicates column 0: H singular
    x, info = levenberg_marquardt(torch.zeros(2, 4), [LinearModality(A, b)], 1, mode="gn")
    assert (info.cholesky_failures == 1).all()
    assert torch.allclose(x, (torch.linalg.pinv(A) @ b[..., None]).squeeze(-1), atol=1e-8)


def test_solve_damped_marquardt_scaling_matches_dense_solve():
    A, b, w = _linear_problem(B=3)
    H = A.mT @ A
    g = torch.randn(3, 5)
    lam = torch.tensor([0.0, 1.0, 100.0])
    d, failed = solve_damped(H, g, lam)
    ref = -torch.linalg.solve(H + lam[:, None, None] * torch.diag_embed(H.diagonal(dim1=1, dim2=2)), g)
    assert not failed.any() and torch.allclose(d, ref, atol=1e-10)


@pytest.mark.parametrize("loss", ["huber", "cauchy", "tukey"])
def test_robust_weights_are_rho_prime_over_s(loss):
    s = torch.linspace(0.01, 5, 200, requires_grad=True)
    r = robust.rho(loss, s, 1.3)
    (dr,) = torch.autograd.grad(r.sum(), s)
    assert torch.allclose(robust.irls_weight(loss, s.detach(), 1.3), dr / s.detach(), atol=1e-9)
    small = torch.tensor([1e-3])
    assert torch.allclose(robust.rho(loss, small, 1.3), 0.5 * small ** 2, rtol=1e-5)
    with pytest.raises(ValueError):
        robust.rho("bogus", s, 1.0)


def test_robust_loss_rejects_gross_outliers_in_a_line_fit():
    g = torch.Generator().manual_seed(11)
    B, M = 4, 100
    t = torch.linspace(-1, 1, M)
    truth = torch.randn(B, 2, generator=g)
    y = truth[:, :1] * t + truth[:, 1:] + 0.01 * torch.randn(B, M, generator=g)
    bad = torch.rand(B, M, generator=g) < 0.2
    y = torch.where(bad, y + 3.0 + 2.0 * torch.rand(B, M, generator=g), y)   # one-sided gross outliers
    A = torch.stack([t, torch.ones_like(t)], -1).expand(B, M, 2)
    err, x = {}, torch.zeros(B, 2)
    for loss in ("l2", "huber", "tukey"):    # Tukey (redescending) needs a start in the basin: Huber's result
        start = x if loss == "tukey" else torch.zeros(B, 2)
        x, info = levenberg_marquardt(start, [LinearModality(A, y, loss=loss, loss_scale=0.05)], 50)
        err[loss] = (x - truth).abs().max().item()
    assert err["l2"] > 0.3
    assert err["huber"] < 0.05 and err["tukey"] < 0.01, err
    # Tukey from the far start sees only outlier-sized residuals: every weight is 0 and nothing moves.
    x, info = levenberg_marquardt(torch.zeros(B, 2), [LinearModality(A, y, loss="tukey", loss_scale=0.05)], 5)
    assert (x - truth).abs().max() > 0.3


def test_robust_irls_normal_equations_use_unit_norms():
    """A group of 3 rows is one robust unit: its weight depends on the norm of the 3-vector."""
    r = torch.tensor([[3.0, 4.0, 0.0, 0.1, 0.0, 0.0]])
    J = torch.eye(6)[None]
    blk = Residuals(r, J, group=3)

    class M(Modality):
        pass

    mod = M("m", loss="huber", loss_scale=1.0)
    H, g = normal_equations([blk], [mod])
    assert torch.allclose(H.diagonal(dim1=-2, dim2=-1)[0], torch.tensor([0.2, 0.2, 0.2, 1, 1, 1.0]))
    cost, _ = robust_cost([blk], [mod])
    assert math.isclose(cost.item(), 1.0 * (5 - 0.5) + 0.5 * 0.01, rel_tol=1e-12)


def test_convergence_status_and_alternating_schedule():
    A, b, w = _linear_problem(B=2)

    class Counting(LinearModality):
        calls = 0

        def update_correspondences(self, pose):
            Counting.calls += 1

    mod = Counting(A, b, w)
    x, infos = solve_alternating(torch.zeros(2, 5), [mod], correspondence_iters=3, update_iters=4)
    assert Counting.calls == 3 and len(infos) == 3
    assert torch.equal(infos[1].initial_cost, infos[0].final_cost)
    x2, info = levenberg_marquardt(x, [mod], 20)
    assert info.converged.all()
    assert set(info.status.tolist()) <= {STEP_TOL, COST_TOL, GRAD_TOL}


def test_float32_pose_keeps_dtype_and_solves():
    A, b, w = _linear_problem(B=2)
    x, info = levenberg_marquardt(torch.zeros(2, 5, dtype=torch.float32),
                                  [LinearModality(A.float(), b.float(), w.float())], 1, damping_init=0.0)
    x_star = torch.linalg.solve(A.mT @ (w[..., None] * A), A.mT @ (w * b)[..., None]).squeeze(-1)
    assert x.dtype == torch.float32 and torch.allclose(x.double(), x_star, atol=1e-4)


def test_bad_arguments_raise():
    A, b, _ = _linear_problem(B=2)
    with pytest.raises(ValueError, match="mode"):
        levenberg_marquardt(torch.zeros(2, 5), [LinearModality(A, b)], mode="newton")
    with pytest.raises(ValueError, match="free_mask"):
        levenberg_marquardt(torch.zeros(2, 5), [LinearModality(A, b)], free_mask=torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="columns"):
        levenberg_marquardt(torch.zeros(2, 4), [LinearModality(A, b)])

    class WrongShape(LinearModality):
        def residuals(self, pose, with_jacobian=True):
            res = super().residuals(pose, with_jacobian)
            return Residuals(res.r, res.J[:, :, :-1], name="wrong")

    with pytest.raises(ValueError, match="wrong: J must be"):
        levenberg_marquardt(torch.zeros(2, 5), [WrongShape(A, b)])


def test_wrong_jacobian_is_rejected_until_stalled_and_pose_is_unchanged():
    """A modality whose Jacobian has the wrong sign proposes only uphill steps: LM rejects every one, λ grows
    past damping_max, the problem stops as stalled (not converged) and keeps its start pose."""
    from torchtrack.tracking.solver import STALLED

    A, b, w = _linear_problem(B=2)

    class Flipped(LinearModality):
        def residuals(self, pose, with_jacobian=True):
            res = super().residuals(pose, with_jacobian)
            return Residuals(res.r, None if res.J is None else -res.J, res.w, self.name)

    x0 = torch.randn(2, 5)
    x, info = levenberg_marquardt(x0, [Flipped(A, b, w)], 100, damping_max=1e6, step_tol=0.0)
    assert torch.equal(x, x0) and (info.accepted == 0).all()
    assert (info.status == STALLED).all() and not info.converged.any()
    assert torch.equal(info.final_cost, info.initial_cost)

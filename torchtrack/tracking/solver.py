"""Batched Levenberg–Marquardt over modalities (B independent problems, per-problem damping).

The energy (see ``modality.py``) is E(χ) = Σ_m weight_m Σ_u ρ_m(‖√w r_u(χ)‖). One iteration, per problem b,
follows Theseus' fixed skeleton (compute step → retract → new error → accept/reject per batch element):

1. Normal equations at the current point, summed block by block (never concatenated), IRLS weights ω_u =
   ρ'(s_u)/s_u frozen at the current point (Triggs et al., "Bundle adjustment – a modern synthesis", §4.3):
       H = Σ_m weight_m Jᵀ diag(w ω) J,      g = Σ_m weight_m Jᵀ diag(w ω) r.
2. Damped step (Marquardt 1963; Nocedal & Wright §10.3), solved by a batched Cholesky in ``solve_dtype``:
       (H + λ_b D + T) δ = −g,     D = diag(max(diag H, d_min)) (Marquardt scaling) or I,  T = Tikhonov
   (a fixed diagonal on the update, as SRT3D/M3T regularise their Newton step). Frozen parameters (free_mask,
   active bounds) get δ = 0. A problem whose matrix is not positive definite (λ = 0 and a rank-deficient H)
   falls back to a truncated eigen-decomposition, i.e. the minimum-norm step.
3. Retract χ' = Π(retract(χ, δ)), Π = clamp to [lower, upper].
4. New cost E(χ'). LM accepts where E(χ') < E(χ) and then λ ← λ·down, else rejects and λ ← max(λ, λ_floor)·up.
   Gauss–Newton mode (``mode="gn"``) keeps λ = 0 and accepts every finite step.
5. Convergence per problem (the problem is frozen from then on; the batch stops when all are):
   ‖δ‖ ≤ step_tol (‖χ‖ + step_tol), or an accepted step with E − E' ≤ cost_tol·E, or ‖g_free‖∞ ≤ grad_tol;
   λ > damping_max stops a problem as stalled (not converged).

Joint limits — projected LM with an active set: before solving, a parameter at a bound whose gradient points
out of the box (at lower with g > 0, at upper with g < 0) is frozen for that iteration; after the step the
pose is clamped into the box. This keeps the step of the free parameters a proper LM step (plain clamping
after an unconstrained step would let a limb pushed against its limit distort the rest of the update) and
costs nothing extra. The start pose is clamped into the box first.

Correspondences are *not* refreshed inside one call (the cost must be one function for accept/reject to be
meaningful); ``solve_alternating`` schedules correspondence updates and LM runs as M3T's tracker does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import torch

from torchtrack.tracking import robust
from torchtrack.tracking.modality import Modality, Residuals

# Per-problem stop status (LMInfo.status).
RUNNING, STEP_TOL, COST_TOL, GRAD_TOL, STALLED = 0, 1, 2, 3, 4
STATUS_NAMES = {RUNNING: "max_iters", STEP_TOL: "step_tol", COST_TOL: "cost_tol", GRAD_TOL: "grad_tol",
                STALLED: "damping_max"}

_ROW_CHUNK = 65536  # rows per matrix product in normal_equations (bounds the temporaries for huge M)


@dataclass
class LMInfo:
    """Batched record of one ``levenberg_marquardt`` call (all tensors have B first).

    Attributes:
        iterations: (B,) long, iterations each problem ran (up to and including the one that stopped it).
        converged: (B,) bool, stopped by a tolerance (status STEP_TOL, COST_TOL or GRAD_TOL).
        status: (B,) long, one of RUNNING (hit max_iters), STEP_TOL, COST_TOL, GRAD_TOL, STALLED.
        initial_cost: (B,) float64, E(χ0) (after clamping χ0 into the limits).
        final_cost: (B,) float64, E(χ) of the returned pose.
        cost_history: (B, K+1) float64, E after each of the K iterations the batch ran (column 0 = initial;
            a stopped problem repeats its final cost).
        damping: (B,) final λ (pass as ``damping_init`` to warm-start the next call).
        accepted: (B,) long, number of accepted steps.
        cholesky_failures: (B,) long, steps that needed the eigen-decomposition fallback.
    """

    iterations: torch.Tensor
    converged: torch.Tensor
    status: torch.Tensor
    initial_cost: torch.Tensor
    final_cost: torch.Tensor
    cost_history: torch.Tensor
    damping: torch.Tensor
    accepted: torch.Tensor
    cholesky_failures: torch.Tensor


@dataclass
class LMIterate:
    """State handed to the per-iteration callback (after accept/reject of iteration ``iteration``).

    Attributes:
        iteration: 1-based iteration index.
        pose: (B, P) current (accepted) pose.
        cost: (B,) float64 current cost; ``modality_costs`` splits it per modality name.
        damping: (B,) λ for the next iteration.
        accepted: (B,) bool, step of this iteration accepted.
        step_norm: (B,) ‖χ' − χ‖ of the step tried.
        active: (B,) bool, problems still iterating after this iteration.
    """

    iteration: int
    pose: torch.Tensor
    cost: torch.Tensor
    damping: torch.Tensor
    accepted: torch.Tensor
    step_norm: torch.Tensor
    active: torch.Tensor
    modality_costs: dict = field(default_factory=dict)


def evaluate_modalities(modalities: Sequence[Modality], pose: torch.Tensor, with_jacobian: bool = True
                        ) -> list[Residuals]:
    """Residual blocks of all modalities at ``pose`` (B, P), shape-checked."""
    B, P = pose.shape
    return [m.residuals(pose, with_jacobian=with_jacobian).validate(B, P) for m in modalities]


def modality_weight(mod: Modality, batch: int, like: torch.Tensor) -> torch.Tensor:
    """The modality's weight as a (B,) tensor."""
    w = torch.as_tensor(mod.weight, dtype=like.dtype, device=like.device)
    return w.expand(batch) if w.dim() == 0 else w.reshape(batch)


def _unit_norms(block: Residuals) -> tuple[torch.Tensor, torch.Tensor]:
    """Whitened rows e = √w·r (B, M) and the norm of each robust unit s (B, M/group)."""
    e = block.r if block.w is None else block.r * block.w.clamp_min(0).sqrt()
    B, M = e.shape
    s = e.abs() if block.group == 1 else e.reshape(B, M // block.group, block.group).norm(dim=-1)
    return e, s


def robust_cost(blocks: Sequence[Residuals], modalities: Sequence[Modality]) -> tuple[torch.Tensor, dict]:
    """E = Σ_m weight_m Σ_u ρ_m(s_u): total (B,) float64 and a dict name → (B,) float64 per modality."""
    total, parts = None, {}
    for blk, mod in zip(blocks, modalities):
        _, s = _unit_norms(blk)
        c = robust.rho(mod.loss, s.double(), mod.loss_scale).sum(-1) * modality_weight(mod, s.shape[0], s).double()
        parts[mod.name] = parts.get(mod.name, 0) + c
        total = c if total is None else total + c
    return total, parts


def normal_equations(blocks: Sequence[Residuals], modalities: Sequence[Modality],
                     dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """IRLS Gauss–Newton system H = Σ weight Jᵀ diag(wω) J (B, P, P) and g = Σ weight Jᵀ diag(wω) r (B, P).

    Computed as (SJ)ᵀ(SJ) and (SJ)ᵀ(Sr) with S = diag(√(weight·w·ω)) (weights are ≥ 0), in the Jacobian's
    dtype, per block and per chunk of rows (no concatenation over modalities), accumulated in ``dtype``.
    A negative modality weight is not a least-squares term and is clamped to 0.
    """
    H = g = None
    for blk, mod in zip(blocks, modalities):
        if blk.J is None:
            raise ValueError(f"{blk.name}: normal_equations needs the Jacobian")
        _, s = _unit_norms(blk)
        omega = robust.irls_weight(mod.loss, s, mod.loss_scale)
        if blk.group > 1:
            omega = omega.repeat_interleave(blk.group, dim=1)
        c = omega if blk.w is None else omega * blk.w.clamp_min(0)
        sq = (c * modality_weight(mod, c.shape[0], c)[:, None]).clamp_min(0).sqrt()   # (B, M)
        for a in range(0, blk.r.shape[1], _ROW_CHUNK):
            sJ = blk.J[:, a:a + _ROW_CHUNK] * sq[:, a:a + _ROW_CHUNK, None]            # (B, m, P)
            sJt = sJ.transpose(1, 2)                                                   # (B, P, m)
            Hk = torch.bmm(sJt, sJ).to(dtype)
            gk = torch.bmm(sJt, (blk.r[:, a:a + _ROW_CHUNK] * sq[:, a:a + _ROW_CHUNK])[..., None])
            H = Hk if H is None else H + Hk
            g = gk.squeeze(-1).to(dtype) if g is None else g + gk.squeeze(-1).to(dtype)
    return H, g


def solve_damped(H: torch.Tensor, g: torch.Tensor, damping: torch.Tensor, *, frozen: Optional[torch.Tensor] = None,
                 tikhonov: float | torch.Tensor = 0.0, marquardt: bool = True, min_diag: float = 1e-9,
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve (H + λ D + T) δ = −g per problem.

    Args:
        H: (B, P, P) symmetric PSD; g: (B, P); damping: λ (B,).
        frozen: (B, P) bool, parameters held fixed (δ = 0).
        tikhonov: T as a float or (P,) / (B, P) diagonal.
        marquardt: D = diag(max(diag H, min_diag·max(1, max diag H))) (scale invariant) if True, else I.
    Returns:
        δ (B, P) in H's dtype, and fallback (B,) bool: Cholesky failed, the truncated eigen-solve was used.
    """
    B, P = g.shape
    d = H.diagonal(dim1=-2, dim2=-1)
    if marquardt:
        floor = min_diag * d.amax(-1, keepdim=True).clamp_min(1.0)
        D = torch.maximum(d, floor)
    else:
        D = torch.ones_like(d)
    add = damping.to(H.dtype)[:, None] * D + torch.as_tensor(tikhonov, dtype=H.dtype, device=H.device)
    A = H + torch.diag_embed(add.expand(B, P))
    if frozen is not None and bool(frozen.any()):
        keep = (~frozen).to(H.dtype)
        A = A * keep[:, :, None] * keep[:, None, :] + torch.diag_embed(frozen.to(H.dtype))
        g = g * keep
    L, info = torch.linalg.cholesky_ex(A)
    delta = -torch.cholesky_solve(g[..., None], L).squeeze(-1)
    # A factorisation that "succeeds" with a near-zero pivot (a singular H in floating point) gives a huge,
    # meaningless step: treat a pivot ratio below ~P·eps (squared: an estimate of 1/cond) as a failure too.
    piv = L.diagonal(dim1=-2, dim2=-1).abs()
    rcond = (piv.amin(-1) / piv.amax(-1).clamp_min(torch.finfo(A.dtype).tiny)) ** 2
    failed = (info != 0) | ~(rcond > 10 * P * torch.finfo(A.dtype).eps)
    if bool(failed.any()):
        ev, V = torch.linalg.eigh(A[failed])
        tol = ev.abs().amax(-1, keepdim=True) * (P * torch.finfo(A.dtype).eps)
        inv = torch.where(ev > tol, 1.0 / ev.clamp_min(torch.finfo(A.dtype).tiny), torch.zeros_like(ev))
        coef = (V.transpose(-1, -2) @ g[failed][..., None]).squeeze(-1) * inv
        delta[failed] = -(V @ coef[..., None]).squeeze(-1)
    return delta, failed


def _broadcast_param(x, B: int, P: int, like: torch.Tensor, name: str) -> Optional[torch.Tensor]:
    if x is None:
        return None
    t = torch.as_tensor(x, dtype=like.dtype, device=like.device)
    if t.shape not in ((P,), (B, P), (1, P)):
        raise ValueError(f"{name} must be (P,) or (B, P) with P = {P}, got {tuple(t.shape)}")
    return t.expand(B, P)


def levenberg_marquardt(
    pose0: torch.Tensor,
    modalities: Sequence[Modality],
    max_iters: int = 20,
    *,
    mode: str = "lm",
    damping_init: float | torch.Tensor = 1e-3,
    damping_up: float = 10.0,
    damping_down: float = 0.1,
    damping_floor: float = 1e-6,
    damping_max: float = 1e10,
    marquardt: bool = True,
    tikhonov: float | torch.Tensor = 0.0,
    lower: Optional[torch.Tensor] = None,
    upper: Optional[torch.Tensor] = None,
    free_mask: Optional[torch.Tensor] = None,
    step_tol: float = 1e-6,
    cost_tol: float = 1e-8,
    grad_tol: float = 0.0,
    solve_dtype: torch.dtype = torch.float64,
    retract: Optional[Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = None,
    callback: Optional[Callable[[LMIterate], None]] = None,
) -> tuple[torch.Tensor, LMInfo]:
    """Minimise Σ_m weight_m Σ_u ρ_m(‖√w r_u‖) over the pose of B independent problems (module docstring).

    Args:
        pose0: (B, P) start poses (float32 or float64; the result has the same dtype).
        modalities: residual sources (``Modality`` protocol: ``residuals(pose, with_jacobian)``, ``name``,
            ``weight``, ``loss``, ``loss_scale``); their blocks are summed.
        max_iters: iteration limit (each iteration evaluates every modality once, with its Jacobian).
        mode: "lm" (damped, accept/reject) or "gn" (λ = 0, every finite step accepted).
        damping_init: λ0, float or (B,) (e.g. the previous call's ``info.damping``).
        damping_up, damping_down: λ factors on reject / accept; damping_floor: λ restarts from at least this on
            reject (so λ0 = 0 can grow); damping_max: above it a problem stops as stalled.
        marquardt: scale the damping by diag(H) (Marquardt) rather than the identity (Levenberg).
        tikhonov: fixed diagonal added to H (float, (P,) or (B, P)), in cost units per parameter unit².
        lower, upper: (P,) or (B, P) bounds (±inf allowed); projected LM with an active set.
        free_mask: (P,) or (B, P) bool, True = optimised; others stay at pose0.
        step_tol, cost_tol, grad_tol: convergence tolerances (module docstring, step 5).
        solve_dtype: dtype of the P×P system and its Cholesky solve.
        retract: χ' = retract(χ (B, P), δ (B, P)); default χ + δ.
        callback: called with an ``LMIterate`` after every iteration (TensorBoard hook).
    Returns:
        pose (B, P) and an ``LMInfo``.
    """
    if mode not in ("lm", "gn"):
        raise ValueError(f"mode must be 'lm' or 'gn', got {mode!r}")
    if pose0.dim() != 2:
        raise ValueError(f"pose0 must be (B, P), got {tuple(pose0.shape)}")
    if not modalities:
        raise ValueError("levenberg_marquardt needs at least one modality")
    B, P = pose0.shape
    dev = pose0.device
    lo = _broadcast_param(lower, B, P, pose0, "lower")
    hi = _broadcast_param(upper, B, P, pose0, "upper")
    fixed = torch.zeros(B, P, dtype=torch.bool, device=dev)
    if free_mask is not None:
        fm = torch.as_tensor(free_mask, dtype=torch.bool, device=dev)
        if fm.shape not in ((P,), (B, P), (1, P)):
            raise ValueError(f"free_mask must be (P,) or (B, P), got {tuple(fm.shape)}")
        fixed = ~fm.expand(B, P)
    gn = mode == "gn"

    def project(x):
        if lo is not None:
            x = torch.maximum(x, lo)
        if hi is not None:
            x = torch.minimum(x, hi)
        return x

    x = project(pose0.clone())
    lam = torch.as_tensor(damping_init, dtype=torch.float64, device=dev).expand(B).clone()
    if gn:
        lam.zero_()
    blocks = evaluate_modalities(modalities, x, with_jacobian=True)
    cost, _ = robust_cost(blocks, modalities)
    initial_cost = cost.clone()

    active = torch.isfinite(cost)
    status = torch.full((B,), RUNNING, dtype=torch.long, device=dev)
    status[~active] = STALLED
    iterations = torch.zeros(B, dtype=torch.long, device=dev)
    n_accepted = torch.zeros(B, dtype=torch.long, device=dev)
    n_fallback = torch.zeros(B, dtype=torch.long, device=dev)
    history = [cost.clone()]

    for it in range(1, max_iters + 1):
        if not bool(active.any()):
            break
        running = active.clone()
        iterations += running.long()

        # 1. normal equations; frozen = fixed parameters + bounds active against the descent direction
        H, g = normal_equations(blocks, modalities, solve_dtype)
        frozen = fixed.clone()
        if lo is not None:
            frozen |= (x <= lo) & (g > 0)
        if hi is not None:
            frozen |= (x >= hi) & (g < 0)
        small_grad = running & (g.masked_fill(frozen, 0).abs().amax(-1) <= grad_tol)

        # 2. damped step
        delta, failed = solve_damped(H, g, lam, frozen=frozen, tikhonov=tikhonov, marquardt=marquardt)
        n_fallback += (failed & running).long()
        delta = delta.to(x.dtype) * running[:, None].to(x.dtype)

        # 3. retract and project
        x_new = project(x + delta if retract is None else retract(x, delta))
        x_new = torch.where(running[:, None], x_new, x)
        step = (x_new - x).norm(dim=-1)

        # 4. new cost, accept / reject per problem
        trial = evaluate_modalities(modalities, x_new, with_jacobian=True)
        cost_new, parts = robust_cost(trial, modalities)
        ok = running & torch.isfinite(cost_new)
        accept = ok if gn else ok & (cost_new < cost)
        x = torch.where(accept[:, None], x_new, x)
        if bool(accept.all()):                   # every problem took its step (B = 1: the usual case)
            blocks = trial
        elif bool(accept.any()):
            blocks = [t.where(accept, b) for t, b in zip(trial, blocks)]
        cost_prev = cost
        cost = torch.where(accept, cost_new, cost)
        n_accepted += accept.long()
        if not gn:
            lam = torch.where(accept, lam * damping_down,
                              torch.where(running, lam.clamp_min(damping_floor) * damping_up, lam))

        # 5. convergence per problem (first reason wins)
        x_norm = x.norm(dim=-1)
        tests = [
            (GRAD_TOL, small_grad),
            (STEP_TOL, running & (step <= step_tol * (x_norm + step_tol))),
            (COST_TOL, accept & (cost_prev - cost <= cost_tol * cost_prev)),
            (STALLED, running & (lam > damping_max)),
            (STALLED, running & ~torch.isfinite(cost_new) if gn else torch.zeros_like(running)),
        ]
        for code, hit in tests:
            hit = hit & active
            status[hit] = code
            active &= ~hit
        history.append(cost.clone())

        if callback is not None:
            total_parts = {k: torch.where(accept, v, torch.full_like(v, float("nan"))) for k, v in parts.items()}
            callback(LMIterate(iteration=it, pose=x, cost=cost, damping=lam.clone(), accepted=accept,
                               step_norm=step, active=active.clone(), modality_costs=total_parts))

    info = LMInfo(
        iterations=iterations,
        converged=(status == STEP_TOL) | (status == COST_TOL) | (status == GRAD_TOL),
        status=status,
        initial_cost=initial_cost,
        final_cost=cost,
        cost_history=torch.stack(history, dim=1),
        damping=lam,
        accepted=n_accepted,
        cholesky_failures=n_fallback,
    )
    return x, info


def solve_alternating(
    pose0: torch.Tensor,
    modalities: Sequence[Modality],
    correspondence_iters: int = 5,
    update_iters: int = 2,
    **lm_kwargs,
) -> tuple[torch.Tensor, list[LMInfo]]:
    """M3T's schedule: ``correspondence_iters`` times, every modality updates its correspondences at the
    current pose, then ``levenberg_marquardt`` runs ``update_iters`` iterations (λ warm-started across runs).

    Returns the pose (B, P) and the ``LMInfo`` of each run. ``lm_kwargs`` go to ``levenberg_marquardt``.
    """
    pose, infos = pose0, []
    for _ in range(correspondence_iters):
        for m in modalities:
            m.update_correspondences(pose)
        pose, info = levenberg_marquardt(pose, modalities, update_iters, **lm_kwargs)
        lm_kwargs["damping_init"] = info.damping
        infos.append(info)
    return pose, infos

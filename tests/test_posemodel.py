"""The class-agnostic pose model (motion/posemodel.py) and its modality (tracking/modalities/posemodel.py)."""

from __future__ import annotations

import math

import pytest
import torch

from torchtrack.core import InputError
from torchtrack.motion.posemodel import (BENCHMARK_CLIPS, PoseModelConfig, build_pose_model, fit_gmm,
                                         joint_indices, training_poses)
from torchtrack.rig import PARAM_NAMES, Rig
from torchtrack.tracking.modality import LinearModality
from torchtrack.tracking.modalities.posemodel import PoseModelModality
from torchtrack.tracking.solver import levenberg_marquardt

SMALL = PoseModelConfig(clips=("humanoid3d_walk", "humanoid3d_kick", "humanoid3d_punch"), components=4,
                        iterations=15)


@pytest.fixture(scope="module")
def gmm():
    return build_pose_model(SMALL)


def test_training_is_reproducible_and_em_climbs(gmm):
    build_pose_model.cache_clear()
    again = build_pose_model(SMALL)
    assert again is not gmm
    for a, b in ((gmm.means, again.means), (gmm.whiten, again.whiten), (gmm.log_norm, again.log_norm)):
        assert torch.equal(a, b)
    other = build_pose_model(PoseModelConfig(clips=SMALL.clips, components=4, iterations=15, seed=1))
    assert not torch.equal(other.means, gmm.means)
    hist = gmm.extra["log_likelihood"]
    assert all(b >= a - 1e-9 for a, b in zip(hist, hist[1:])), hist       # EM never lowers the likelihood
    assert gmm.joint_idx.tolist() == [i for i, n in enumerate(PARAM_NAMES) if not n.startswith("root_")]
    assert torch.isclose(torch.logsumexp(gmm.log_norm + 0.5 * len(gmm.joint_idx) * math.log(2 * math.pi)
                                         + torch.log(torch.diagonal(torch.linalg.inv(gmm.whiten), dim1=1,
                                                                    dim2=2)).sum(1), 0),
                         torch.tensor(0.0, dtype=torch.float64), atol=1e-9)   # the weights sum to one


def test_fit_recovers_a_known_mixture():
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(600, 2, generator=gen, dtype=torch.float64) * 0.1 + torch.tensor([1.0, 0.0])
    b = torch.randn(300, 2, generator=gen, dtype=torch.float64) * torch.tensor([0.3, 0.05]) + torch.tensor([-1.0, 1.0])
    mu, cov, w, _ = fit_gmm(torch.cat([a, b]), 2, 40, 1e-6)
    order = mu[:, 0].argsort(descending=True)
    assert torch.allclose(mu[order], torch.tensor([[1.0, 0.0], [-1.0, 1.0]], dtype=torch.float64), atol=0.05)
    assert torch.allclose(w[order], torch.tensor([2 / 3, 1 / 3], dtype=torch.float64), atol=0.01)
    assert torch.allclose(cov[order][1].diagonal(), torch.tensor([0.09, 0.0025], dtype=torch.float64), rtol=0.2)


def test_the_model_knows_human_motion_it_was_not_trained_on(gmm):
    """The benchmark's own clips (left out of training) are far likelier than poses drawn uniformly within the
    joint limits."""
    idx = joint_indices()
    held = training_poses(list(BENCHMARK_CLIPS), mirror=False)[:, idx]
    rig = Rig.load(dtype=torch.float64)
    u = torch.rand(500, len(PARAM_NAMES), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    rand = (rig.lower + (rig.upper - rig.lower) * u)[:, idx]
    assert gmm.log_likelihood(held).median() > gmm.log_likelihood(rand).median() + 20


def test_residuals_and_jacobian_against_finite_differences(gmm):
    gen = torch.Generator().manual_seed(2)
    idx = joint_indices()
    pose = torch.zeros(3, len(PARAM_NAMES), dtype=torch.float64)
    pose[:, idx] = gmm.means[torch.tensor([0, 1, 2])] + 0.1 * torch.randn(3, len(idx), generator=gen,
                                                                         dtype=torch.float64)
    pose[:, :6] = torch.randn(3, 6, generator=gen, dtype=torch.float64)
    mod = PoseModelModality(gmm, len(PARAM_NAMES))
    mod.update_correspondences(pose)
    res = mod.residuals(pose)
    # ½‖r‖² is the component's Mahalanobis term: −log N + its normaliser
    k = mod.component
    logn = gmm.log_components(pose[:, idx])[torch.arange(3), k]
    assert torch.allclose(-0.5 * res.r.pow(2).sum(1) + gmm.log_norm[k], logn, atol=1e-9)
    eps = 1e-6
    for p in (0, 5, 6, 14, 33):
        d = torch.zeros_like(pose)
        d[:, p] = eps
        fd = (mod.residuals(pose + d, False).r - mod.residuals(pose - d, False).r) / (2 * eps)
        assert torch.allclose(res.J[:, :, p], fd, atol=1e-7)
    assert (res.J[:, :, :6] == 0).all()                                          # the root is not modelled


def test_zero_weight_changes_nothing_and_a_weight_pulls_towards_the_model(gmm):
    """With weight 0 the solve is the one without the modality; with a weight, an unconstrained joint moves
    towards a plausible value while the constrained ones stay."""
    P = len(PARAM_NAMES)
    gen = torch.Generator().manual_seed(3)
    target = torch.zeros(1, P, dtype=torch.float64)
    target[0, joint_indices()] = gmm.means[0]
    target = target + 0.05 * torch.randn(1, P, generator=gen, dtype=torch.float64)
    free = PARAM_NAMES.index("left_knee")
    rows = [i for i in range(P) if i != free]                                   # the images leave one joint open
    A = torch.zeros(1, len(rows), P, dtype=torch.float64)
    A[0, torch.arange(len(rows)), rows] = 100.0
    data = LinearModality(A, (A[0] @ target[0])[None], name="data")
    start = target.clone()
    start[0, free] = -2.0
    kw = dict(tikhonov=1e-3, step_tol=1e-12, cost_tol=1e-14)
    alone, _ = levenberg_marquardt(start, [data], 30, **kw)
    off = PoseModelModality(gmm, P, weight=0.0)
    off.update_correspondences(start)
    with_zero, _ = levenberg_marquardt(start, [data, off], 30, **kw)
    assert torch.equal(alone, with_zero)
    on = PoseModelModality(gmm, P, weight=10.0)
    on.update_correspondences(start)
    pulled, _ = levenberg_marquardt(start, [data, on], 30, **kw)
    assert abs(float(alone[0, free]) + 2.0) < 1e-6                              # alone: nothing moves it
    assert gmm.log_likelihood(pulled[:, joint_indices()]) > gmm.log_likelihood(alone[:, joint_indices()])
    assert (pulled[0, rows] - target[0, rows]).abs().max() < 0.02               # the data still decide


def test_config_is_checked():
    from torchtrack.pipeline import pose_model_modality

    rig = Rig.load()
    assert pose_model_modality({"pose_model": {"enabled": False}}, rig) is None
    with pytest.raises(InputError, match="pose_model.wieght"):
        pose_model_modality({"pose_model": {"enabled": True, "wieght": 3}}, rig)
    with pytest.raises(InputError, match="pose_model.clips"):
        pose_model_modality({"pose_model": {"enabled": True, "clips": ["no_such_clip"]}}, rig)
    with pytest.raises(InputError, match="pose_model"):
        PoseModelConfig(components=0)


def test_information_scale_keeps_the_prior_off_what_the_images_determine(gmm):
    """With κ > 0 the prior acts in the directions the image modality leaves open: a strong weight then moves
    the undetermined joint as before but leaves the determined ones where the data put them."""
    P = len(PARAM_NAMES)
    target = torch.zeros(1, P, dtype=torch.float64)
    target[0, joint_indices()] = gmm.means[1] + 0.3                              # data far from the model
    free = PARAM_NAMES.index("right_elbow")
    rows = [i for i in range(P) if i != free]
    A = torch.zeros(1, len(rows), P, dtype=torch.float64)
    A[0, torch.arange(len(rows)), rows] = 30.0                                   # curvature 900 per rad²
    data = LinearModality(A, (A[0] @ target[0])[None], name="data")
    start = target.clone()
    start[0, free] = 0.0
    kw = dict(tikhonov=1e-3, step_tol=1e-12, cost_tol=1e-14)

    def solve(scale):
        mod = PoseModelModality(gmm, P, image=data, information_scale=scale, weight=50.0)
        x = start
        for _ in range(4):                                                     # as the tracker alternates
            mod.update_correspondences(x)
            x, _ = levenberg_marquardt(x, [data, mod], 20, **kw)
        return x, mod

    plain, _ = solve(0.0)
    deferring, mod = solve(10.0)
    assert mod.factors is not None and mod.factors.shape == (1, len(joint_indices()))
    assert mod.factors.min() < 0.02 and mod.factors.max() > 0.99                # determined / open directions
    off_plain = (plain[0, rows] - target[0, rows]).abs().max()
    off_deferring = (deferring[0, rows] - target[0, rows]).abs().max()
    assert off_plain > 0.05 and off_deferring < 0.2 * off_plain, (off_plain, off_deferring)
    assert abs(float(deferring[0, free] - start[0, free])) > 0.05               # the open joint still moves


def test_conditional_mean_is_gaussian_conditioning_under_the_likeliest_component(gmm):
    """E[θ_a | θ_b] equals the covariance form μ_a + Σ_ab Σ_bb⁻¹ (θ_b − μ_b) of the component most likely for
    θ_b alone, and leaves θ_b as it is; θ_b at a component's mean gives that mean's θ_a."""
    idx = joint_indices()
    J = len(idx)
    free = torch.zeros(J, dtype=torch.bool)
    free[[i for i, n in enumerate(PARAM_NAMES[j] for j in idx.tolist()) if n.startswith("left_")]] = True
    gen = torch.Generator().manual_seed(5)
    theta = gmm.means[torch.tensor([0, 2])] + 0.2 * torch.randn(2, J, generator=gen, dtype=torch.float64)
    out = gmm.conditional_mean(theta, free)
    assert torch.equal(out[:, ~free], theta[:, ~free])
    a, b = free.nonzero()[:, 0], (~free).nonzero()[:, 0]
    cov = torch.linalg.inv(gmm.whiten.transpose(1, 2) @ gmm.whiten)
    # the likeliest component for θ_b: brute force over the marginals
    log_pi = gmm.log_norm + 0.5 * torch.logdet(cov) + 0.5 * J * math.log(2 * math.pi)
    for n in range(2):
        scores = []
        for k in range(gmm.n_components):
            mvn = torch.distributions.MultivariateNormal(gmm.means[k, b], cov[k][b][:, b])
            scores.append(float(log_pi[k] + mvn.log_prob(theta[n, b])))
        k = int(torch.tensor(scores).argmax())
        ref = gmm.means[k, a] + cov[k][a][:, b] @ torch.linalg.solve(cov[k][b][:, b], theta[n, b] - gmm.means[k, b])
        torch.testing.assert_close(out[n, a], ref, atol=1e-8, rtol=0)
    at_mean = gmm.conditional_mean(gmm.means[:1], free)
    torch.testing.assert_close(at_mean, gmm.means[:1], atol=1e-8, rtol=0)

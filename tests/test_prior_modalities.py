"""Prior soft constraints (Baak et al. 2009, Sect. 4) on the free real rig, no images: analytic Jacobians against
finite differences; each constraint alone, solved with ``levenberg_marquardt`` from a violating pose, moves the
rig the expected way; each residual is exactly zero when the constraint already holds; the safeguard keeps a
prior that the image does not contradict and drops one that it does."""

import math

import pytest
import torch

from torchtrack.tracking.modalities.priors import (
    ElbowBentModality, FootOnGroundModality, MovesToFrontModality, PosePriorModality, SafeguardedPrior,
    ImageEvidence, build_prior_modality, elbow_angle, forward_normal, safeguard_priors,
)
from torchtrack.tracking.modality import LinearModality
from torchtrack.tracking.solver import levenberg_marquardt, solve_alternating

DT = torch.float64


@pytest.fixture(scope="module")
def rig():
    from torchtrack.rig import Rig
    return Rig.load(dtype=DT)


def pose_with(rig, **values):
    """(1, P) float64 pose: zeros except the named parameters; root_tz = 0.8814 puts the rest-pose soles at z = 0."""
    p = torch.zeros(1, rig.n_params, dtype=DT)
    p[0, rig.param_names.index("root_tz")] = 0.8814
    for k, v in values.items():
        p[0, rig.param_names.index(k)] = v
    return p


def idx(rig, name):
    return rig.param_names.index(name)


def check_jacobian(mod, pose, eps=1e-6, atol=1e-5):
    """Central differences of residuals(pose) against the analytic J (B=1)."""
    blk = mod.residuals(pose)
    P = pose.shape[1]
    J_fd = torch.zeros_like(blk.J)
    for p in range(P):
        d = torch.zeros_like(pose)
        d[0, p] = eps
        J_fd[:, :, p] = (mod.residuals(pose + d, with_jacobian=False).r
                         - mod.residuals(pose - d, with_jacobian=False).r) / (2 * eps)
    torch.testing.assert_close(blk.J, J_fd, atol=atol, rtol=1e-4)
    return blk


def solve(pose0, mods, iters=30, **kw):
    return levenberg_marquardt(pose0, mods, iters, tikhonov=1e-4, **kw)


# ---------------------------------------------------------------------------------------------------------
# foot on ground (Eq. 8)

def test_foot_on_ground_pushes_soles_to_the_floor(rig):
    pose0 = pose_with(rig, root_tz=0.95, right_hip_z=0.3, right_knee=-0.4)     # right foot lifted, ahead
    mod = FootOnGroundModality(rig, "right", sigma=0.02, tolerance=0.0)
    mod.update_correspondences(pose0)
    check_jacobian(mod, pose0)
    z0 = mod.sole_positions(pose0)[..., 2]
    assert (z0 > 0.05).all()
    # alternate: new ground projections z_s at each correspondence update (held fixed inside one LM run)
    pose, _ = solve_alternating(pose0, [mod], correspondence_iters=4, update_iters=10, tikhonov=1e-4)
    z = mod.sole_positions(pose)[..., 2]
    assert z.abs().max() < 2e-3, z
    # the other foot is not a constraint: the left sole was at z ~ 0.07 and only moves with the root
    xy0, xy = mod.sole_positions(pose0)[..., :2], mod.sole_positions(pose)[..., :2]
    assert (xy - xy0).norm(dim=-1).max() < 0.05          # the x, y rows resist sliding


def test_foot_on_ground_also_lifts_a_foot_below_the_floor(rig):
    pose0 = pose_with(rig, root_tz=0.85)
    mod = FootOnGroundModality(rig, "left", tolerance=0.0, pose=pose0)
    pose, info = solve(pose0, [mod])
    assert mod.sole_positions(pose)[..., 2].abs().max() < 1e-3
    assert info.final_cost.item() < 1e-4 * info.initial_cost.item()


def test_foot_on_ground_is_exactly_zero_within_tolerance(rig):
    pose = pose_with(rig, root_tz=0.8814 + 0.003)        # flat sole 3 mm above the floor, tolerance 5 mm
    mod = FootOnGroundModality(rig, "right", tolerance=0.005, pose=pose)
    blk = mod.residuals(pose)
    assert torch.count_nonzero(blk.r) == 0 and torch.count_nonzero(blk.J[:, 2::3]) == 0
    assert blk.group == 3 and blk.r.shape == (1, 18)
    with pytest.raises(RuntimeError, match="update_correspondences"):
        FootOnGroundModality(rig, "right").residuals(pose)


def heel_off(rig, lift=0.0):
    """Right foot rolled over its toe (ankle -0.3 rad): toe row at z = lift, middle row 2.3 cm and heel row
    4.6 cm above it."""
    return pose_with(rig, root_tz=0.8814 + 0.0343 + lift, right_ankle_z=-0.3)


def test_foot_on_ground_contact_band_leaves_a_rolling_foot_alone(rig):
    pose = heel_off(rig)
    paper = FootOnGroundModality(rig, "right", pose=pose)
    band = FootOnGroundModality(rig, "right", contact_band=0.02, pose=pose)
    assert band.contact[0].tolist() == [False, False, False, False, True, True]
    blk = band.residuals(pose)                  # zero; only the toe row's x, y rows resist sliding
    assert torch.count_nonzero(blk.r) == 0 and torch.count_nonzero(blk.J[:, 2::3]) == 0
    assert torch.count_nonzero(blk.J[:, :12]) == 0
    assert torch.count_nonzero(paper.residuals(pose).r) == 4       # Eq. 8 pushes the heel and middle rows down
    flat, _ = solve_alternating(pose, [paper], correspondence_iters=4, update_iters=10, tikhonov=1e-4)
    assert paper.sole_positions(flat)[..., 2].max() < 0.006         # ... and flattens the foot
    kept, _ = solve_alternating(pose, [band], correspondence_iters=4, update_iters=10, tikhonov=1e-4)
    torch.testing.assert_close(kept, pose)


def test_foot_on_ground_contact_band_puts_a_hovering_toe_down_and_keeps_the_roll(rig):
    pose0 = heel_off(rig, lift=0.03)
    mod = FootOnGroundModality(rig, "right", contact_band=0.02, tolerance=0.0, pose=pose0)
    check_jacobian(mod, pose0)
    pose, _ = solve_alternating(pose0, [mod], correspondence_iters=4, update_iters=10, tikhonov=1e-4)
    z = mod.sole_positions(pose)[0, :, 2]
    assert z[4:].abs().max() < 2e-3, z                               # toe row on the floor
    assert (z[:2] > 0.04).all() and (z[2:4] > 0.018).all(), z       # heel still up: the foot still rolls


def test_foot_on_ground_contact_band_lifts_other_points_only_out_of_the_floor(rig):
    pose = heel_off(rig, lift=-0.05)                  # toe 5 cm, middle row 2.7 cm, heel 0.4 cm below the floor
    mod = FootOnGroundModality(rig, "right", contact_band=0.01, pose=pose)
    blk = check_jacobian(mod, pose)
    r = blk.r.reshape(6, 3)
    assert (r[2:4, :2] == 0).all() and (r[2:4, 2] < 0).all()        # middle row: z hinge only, no x, y rows
    assert (r[:2, 2] == 0).all() and (r[4:, 2] < r[2:4, 2]).all()   # heel within tolerance; toe pushed most
    with pytest.raises(ValueError, match="contact_band"):
        FootOnGroundModality(rig, "right", contact_band=float("nan"))


# ---------------------------------------------------------------------------------------------------------
# hand / foot moves to front

def test_forward_normal_points_forward(rig):
    X = rig.points(pose_with(rig, root_rz=0.5), ["neck", "rhip", "lhip"])[0]
    n = forward_normal(X[0], X[1], X[2])
    torch.testing.assert_close(n, torch.tensor([math.cos(0.5), math.sin(0.5), 0.0], dtype=DT))


@pytest.mark.parametrize("limb,side,joint", [("hand", "right", "right_shoulder_z"),
                                             ("foot", "left", "left_hip_z")])
def test_limb_moves_to_front(rig, limb, side, joint):
    prev = pose_with(rig, **{joint: 0.2})
    pose0 = pose_with(rig, **{joint: -0.1}, root_tx=0.02)            # limb swung back, body forward
    mod = MovesToFrontModality(rig, limb, side, prev, min_displacement=0.004, sigma=0.01)
    d0, _ = mod.displacement(pose0)
    assert d0.item() < -0.02
    check_jacobian(mod, pose0)
    pose, info = solve(pose0, [mod])
    d, _ = mod.displacement(pose)
    assert d.item() >= 0.004 - 1e-4 and info.final_cost.item() < 1e-6
    assert pose[0, idx(rig, joint)] > pose0[0, idx(rig, joint)]     # by swinging the limb forward
    # the root translation alone does not change the torso-relative displacement
    assert (mod.residuals(pose0).J[0, 0, :3].abs() < 1e-12).all()


def test_moves_to_front_is_exactly_zero_when_moving_forward(rig):
    prev = pose_with(rig, right_shoulder_z=-0.2)
    mod = MovesToFrontModality(rig, "hand", "right", prev, min_displacement=0.0)
    blk = mod.residuals(pose_with(rig, right_shoulder_z=0.1, root_rz=0.02))
    assert torch.count_nonzero(blk.r) == 0 and torch.count_nonzero(blk.J) == 0


# ---------------------------------------------------------------------------------------------------------
# elbow bent

@pytest.mark.parametrize("start", [0.3, 0.0])          # 0.0 = the straight arm at its joint limit
def test_elbow_bends(rig, start):
    pose0 = pose_with(rig, right_elbow=start, right_shoulder_x=-0.3, left_elbow=0.1)
    mod = ElbowBentModality(rig, "right", max_angle_deg=110.0, sigma_deg=5.0)
    a0 = mod.angle(pose0).item()
    assert math.degrees(a0) > 160
    if start > 0:
        check_jacobian(mod, pose0)
    pose, _ = solve(pose0, [mod], lower=rig.lower.double(), upper=rig.upper.double())
    assert math.degrees(mod.angle(pose).item()) <= 110.0 + 0.05
    assert pose[0, idx(rig, "right_elbow")] > 1.2                       # by bending the elbow joint
    assert pose[0, idx(rig, "left_elbow")] == pose0[0, idx(rig, "left_elbow")]
    # the rig's interior angle is π − θ_elbow, as the feature sees it
    X = rig.points(pose, ["rshoulder", "relbow", "rwrist"])[0]
    assert abs(elbow_angle(X[0], X[1], X[2]).item() - (math.pi - pose[0, idx(rig, "right_elbow")].item())) < 1e-9


def test_elbow_is_exactly_zero_when_bent(rig):
    blk = ElbowBentModality(rig, "left").residuals(pose_with(rig, left_elbow=1.5))
    assert torch.count_nonzero(blk.r) == 0 and torch.count_nonzero(blk.J) == 0


# ---------------------------------------------------------------------------------------------------------
# pose prior

def test_pose_prior_pulls_joint_angles_to_the_target_and_leaves_the_root(rig):
    g = torch.Generator().manual_seed(0)
    joints = [n for n in rig.param_names if not n.startswith("root_")]
    target = 0.3 * torch.randn(1, len(joints), generator=g, dtype=DT)
    pose0 = pose_with(rig, root_tx=1.0, root_rz=0.4)
    mod = PosePriorModality(rig.param_names, target, sigma_deg=5.0)
    blk = check_jacobian(mod, pose0)
    assert torch.count_nonzero(blk.J[..., :6]) == 0
    pose, _ = solve(pose0, [mod])
    torch.testing.assert_close(pose[:, mod.joint_idx], target, atol=1e-6, rtol=0)
    torch.testing.assert_close(pose[:, :6], pose0[:, :6])
    exact = pose0.clone()
    exact[:, mod.joint_idx] = target
    assert torch.count_nonzero(mod.residuals(exact).r) == 0


def test_pose_prior_subset_and_errors(rig):
    mod = PosePriorModality(rig.param_names, torch.tensor([0.5, -0.5]), joints=["right_knee", "left_knee"])
    assert mod.residuals(pose_with(rig)).r.shape == (1, 2)
    with pytest.raises(ValueError, match="unknown joints"):
        PosePriorModality(rig.param_names, torch.zeros(1), joints=["knee"])
    with pytest.raises(ValueError, match="target"):
        mod.set_target(torch.zeros(1, 3))


def test_pose_prior_deferring_to_the_images_moves_only_what_they_leave_open(rig):
    """With an image modality and κ > 0 (information.py) the prior's pull is masked by the images' curvature: the
    joints the images pin stay at the images' angles while the prior still sets a joint they do not see; the
    masked rows are exact against finite differences; κ = 0, or no update yet, is the plain prior, bit for bit."""
    pinned, free = ["right_knee", "left_knee", "right_elbow"], "left_elbow"
    joints = pinned + [free]
    image = _image_holding(rig, pinned, [0.2, -0.3, 0.4], weight=1e4)            # curvature 1e4 per rad²
    target = torch.tensor([[0.9, 0.5, 1.2, 1.0]], dtype=DT)                    # far from the images on the pinned
    start = pose_with(rig, right_knee=0.2, left_knee=-0.3, right_elbow=0.4)

    def run(scale):
        mod = PosePriorModality(rig.param_names, target, joints=joints, sigma_deg=5.0, image=image,
                                information_scale=scale, weight=50.0)
        x = start
        for _ in range(4):                                                     # as the tracker alternates
            image.update_correspondences(x)
            mod.update_correspondences(x)
            x, _ = solve(x, [image, mod])
        return x, mod

    plain, mod0 = run(0.0)
    deferring, mod = run(100.0)
    assert mod0.mask is None and mod.factors.shape == (1, 4)
    f = mod.factors[0].sort().values
    assert f[:3].max() < 0.02 and f[3] > 0.999                                 # three pinned, one open direction
    M = mod.mask[0]
    torch.testing.assert_close(M, M.T)
    pin = [idx(rig, n) for n in pinned]
    off_plain = (plain[0, pin] - start[0, pin]).abs().max()
    off_deferring = (deferring[0, pin] - start[0, pin]).abs().max()
    assert off_plain > 0.1 and off_deferring < 0.1 * off_plain, (off_plain, off_deferring)
    assert abs(float(deferring[0, idx(rig, free)]) - 1.0) < 1e-3                 # the open joint reaches the target
    check_jacobian(mod, deferring + 0.05)

    again = PosePriorModality(rig.param_names, target, joints=joints, sigma_deg=5.0, image=image,
                              information_scale=0.0, weight=50.0)
    again.update_correspondences(start)
    bare = PosePriorModality(rig.param_names, target, joints=joints, sigma_deg=5.0, weight=50.0)
    assert torch.equal(again.residuals(start).r, bare.residuals(start).r)
    assert torch.equal(again.residuals(start).J, bare.residuals(start).J)
    with pytest.raises(ValueError, match="information_scale"):
        PosePriorModality(rig.param_names, target, joints=joints, information_scale=-1.0)


def test_a_deferring_prior_bends_only_the_elbow_the_images_leave_open(rig):
    """DeferringPrior: the elbow-bent hinge, wrapped, bends the elbow the images do not see as the plain prior does,
    and hardly moves the one they pin; the wrapped rows are exact against finite differences and equal the plain
    prior's at the linearisation point; the factory wraps every kind but the pose prior when told to."""
    from torchtrack.tracking.modalities.priors import DeferringPrior

    joints = torch.tensor([i for i, n in enumerate(rig.param_names) if not n.startswith("root_")])
    image = _image_holding(rig, ["right_elbow"], [0.3], weight=1e4)               # pins the right elbow
    start = pose_with(rig, right_elbow=0.3, left_elbow=0.3, right_shoulder_x=-0.3)
    bounds = dict(lower=rig.lower.double(), upper=rig.upper.double())

    def run(wrap):
        mods = [ElbowBentModality(rig, side, sigma_deg=5.0, weight=1e4) for side in ("right", "left")]
        if wrap:
            mods = [DeferringPrior(m, image, 10.0, joints) for m in mods]
        x = start
        for _ in range(4):
            for m in [image, *mods]:
                m.update_correspondences(x)
            x, _ = solve(x, [image, *mods], **bounds)
        return x, mods

    plain, _ = run(False)
    deferring, mods = run(True)
    r, l = idx(rig, "right_elbow"), idx(rig, "left_elbow")
    moved_plain = float(plain[0, r] - start[0, r])
    moved_deferring = float(deferring[0, r] - start[0, r])
    assert moved_plain > 0.5 and abs(moved_deferring) < 0.1 * moved_plain, (moved_plain, moved_deferring)
    hinge = ElbowBentModality(rig, "left")
    assert math.degrees(hinge.angle(deferring).item()) <= 110.0 + 0.05                # the open elbow still bends
    assert abs(float(deferring[0, l] - plain[0, l])) < 1e-3

    wrapped = mods[0]
    wrapped.update_correspondences(start)
    assert torch.equal(wrapped.residuals(start).r, wrapped.prior.residuals(start).r)
    check_jacobian(wrapped, start + 0.01)
    with pytest.raises(ValueError, match="information_scale"):
        DeferringPrior(hinge, image, 0.0, joints)

    opts = {"information_scale": 10.0, "sigma_deg": 5.0}
    assert isinstance(build_prior_modality(rig, "elbow_bent", "left", options=opts, image=image), DeferringPrior)
    assert isinstance(build_prior_modality(rig, "elbow_bent", "left", options=opts), ElbowBentModality)


# ---------------------------------------------------------------------------------------------------------
# safeguard and factory

def _image_holding(rig, names, values, weight):
    """A stand-in image modality: strong linear evidence χ_j = value for the named parameters."""
    P = rig.n_params
    A = torch.zeros(1, len(names), P, dtype=DT)
    for k, n in enumerate(names):
        A[0, k, idx(rig, n)] = 1.0
    return LinearModality(A, torch.tensor([values], dtype=DT), name="image", weight=weight)


def test_safeguard_keeps_unseen_priors_and_drops_contradicted_ones(rig):
    pose0 = pose_with(rig, right_elbow=0.2)
    joints = [n for n in rig.param_names if not n.startswith("root_")]
    # the "image" sees the right elbow straight (0.2 rad) and nothing about the left knee
    image = _image_holding(rig, ["right_elbow"], [0.2], weight=1e4)
    fights = PosePriorModality(rig.param_names, torch.tensor([[0.2, 1.2]]), joints=["left_knee", "right_elbow"],
                               sigma_deg=5.0, weight=10.0)
    agrees = ElbowBentModality(rig, "left", weight=10.0)          # left elbow: unobserved by the image
    guarded = safeguard_priors([fights, agrees], image, tolerance=0.05, tikhonov=1e-4)
    assert guarded[0].evidence is guarded[1].evidence and [g.leader for g in guarded] == [True, False]
    for m in [image, *guarded]:
        m.update_correspondences(pose0)
    assert guarded[1].factor.item() > 0.99 and guarded[1].fight.item() < 1e-6
    assert guarded[0].factor.item() < 0.1
    # the weights the solver will use: the fighting prior's is cut from 10, the unseen one's kept
    assert torch.as_tensor(guarded[0].weight).item() < 1.0 and torch.as_tensor(guarded[1].weight).item() > 9.9
    pose, _ = solve(pose0, [image, *guarded])
    assert abs(pose[0, idx(rig, "right_elbow")].item() - 0.2) < 0.05      # the image wins where it sees
    assert pose[0, idx(rig, "left_elbow")].item() > 1.0                   # the unseen prior still acts
    assert len(joints) == 28
    # a new correspondence round with other image evidence (same pose) is seen: the leader refreshes the model
    image.b = torch.tensor([[1.2]], dtype=DT)            # the image now sees the elbow at 1.2 rad, as the prior
    for m in [image, *guarded]:
        m.update_correspondences(pose0)
    assert guarded[0].factor.item() > 0.9


def test_safeguard_factor_matches_the_closed_form(rig):
    """The factor against an independent closed form: an image of two rows on the right elbow (targets 0 and
    0.4 rad, weight w_I) is minimised at 0.2 rad with cost E_min = ½·w_I·(0.2² + 0.2²); with a pose prior toward
    1.2 rad (residual (χ−1.2)/σ, weight w_p) the joint minimum is the weighted mean χ* = (2w_I·0.2 + k·1.2) /
    (2w_I + k), k = w_p/σ², where the image cost is E_min + w_I·(χ*−0.2)². Undamped, the safeguard's two trial
    steps land on these minima, so f = w_I·(χ*−0.2)²/E_min and s = 1/(1 + (f/tolerance)²)."""
    P = rig.n_params
    A = torch.zeros(1, 2, P, dtype=DT)
    A[0, :, idx(rig, "right_elbow")] = 1.0
    w_i, w_p, sigma_deg, tol = 1.0, 0.004, 10.0, 0.1
    image = LinearModality(A, torch.tensor([[0.0, 0.4]], dtype=DT), name="image", weight=w_i)
    prior = PosePriorModality(rig.param_names, torch.tensor([[1.2]]), joints=["right_elbow"], sigma_deg=sigma_deg,
                              weight=w_p)
    g = SafeguardedPrior(prior, ImageEvidence(image), tolerance=tol, damping=0.0)
    pose0 = pose_with(rig, right_elbow=0.2)
    image.update_correspondences(pose0)
    g.update_correspondences(pose0)
    k = w_p / math.radians(sigma_deg) ** 2
    chi = (2 * w_i * 0.2 + k * 1.2) / (2 * w_i + k)
    f = w_i * (chi - 0.2) ** 2 / (0.5 * w_i * (0.2 ** 2 + 0.2 ** 2))
    s = 1.0 / (1.0 + (f / tol) ** 2)
    assert 0.3 < s < 0.7                     # a partial cut: neither the floor nor the full weight
    assert g.fight.item() == pytest.approx(f, rel=1e-6)
    assert g.factor.item() == pytest.approx(s, rel=1e-6)
    assert torch.as_tensor(g.weight).item() == pytest.approx(w_p * s, rel=1e-6)


def test_safeguard_without_image_cost(rig):
    """Where the image is already satisfied (E_I = 0), any image cost a prior's pull adds is an unbounded relative
    increase: the factor drops to ``min_factor`` exactly; a prior on a joint the image does not see adds none and
    keeps its full weight."""
    image = _image_holding(rig, ["right_elbow"], [0.0], weight=1.0)      # rest pose: right elbow at 0, as seen
    fights = SafeguardedPrior(ElbowBentModality(rig, "right"), ImageEvidence(image), min_factor=0.25)
    unseen = SafeguardedPrior(ElbowBentModality(rig, "left"), ImageEvidence(image), min_factor=0.25)
    for g in (fights, unseen):
        g.update_correspondences(pose_with(rig))
    assert fights.factor.item() == 0.25 and fights.fight.item() > 1e6
    assert unseen.factor.item() == 1.0 and unseen.fight.item() == 0.0


def test_factory_builds_every_kind(rig):
    prev = pose_with(rig)
    opts = {"foot_on_ground": {"weight": 2.0, "sigma": 0.02, "tolerance": 0.005},
            "foot_to_front": {"weight": 1.0, "sigma": 0.01, "min_speed": 0.3},
            "hand_to_front": {"weight": 1.0, "sigma": 0.01, "min_speed": 0.0, "loss": "huber", "loss_scale": 2.0},
            "elbow_bent": {"weight": 1.0, "max_angle_deg": 110.0, "sigma_deg": 10.0},
            "pose": {"weight": 0.5, "sigma_deg": 10.0}}
    mods = {k: build_prior_modality(rig, k, "left", confidence=0.5, target=torch.zeros(28), previous_pose=prev,
                                    dt=1 / 60, options=o) for k, o in opts.items()}
    assert isinstance(mods["foot_on_ground"], FootOnGroundModality) and mods["foot_on_ground"].weight == 1.0
    assert mods["foot_to_front"].min_displacement == pytest.approx(0.3 / 60)
    assert mods["hand_to_front"].loss == "huber" and mods["pose"].weight == 0.25
    assert mods["foot_to_front"].name == "foot_to_front_left"
    image = _image_holding(rig, ["left_knee"], [0.1], weight=1.0)
    deferring = build_prior_modality(rig, "pose", "left", target=torch.zeros(28), image=image,
                                     options={"information_scale": 50.0})
    assert deferring.image is image and deferring.information_scale == 50.0
    with pytest.raises(ValueError, match="previous_pose"):
        build_prior_modality(rig, "hand_to_front", "left", options={})
    with pytest.raises(ValueError, match="unknown prior kind"):
        build_prior_modality(rig, "knee_bent", "left")
    with pytest.raises(TypeError):
        build_prior_modality(rig, "elbow_bent", "left", options={"sigma": 1.0})

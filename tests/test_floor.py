"""The floor modality (tracking/modalities/floor.py) on the free real rig, no images: zero rows when a person
could stand so, analytic Jacobian against finite differences, alone it brings a floating body down to the floor
and a sunken one up, it leaves a foot in a jog's flight alone, and the tracker adds it only when configured."""

import pytest
import torch

from torchtrack.tracking.modalities.floor import FloorModality
from torchtrack.tracking.solver import levenberg_marquardt

DT = torch.float64
REST_Z = 0.8814                  # root_tz that puts the rest pose's soles at z = 0 (tests/test_prior_modalities.py)


@pytest.fixture(scope="module")
def rig():
    from torchtrack.rig import Rig
    return Rig.load(dtype=DT)


def pose_with(rig, **values):
    p = torch.zeros(1, rig.n_params, dtype=DT)
    p[0, rig.param_names.index("root_tz")] = REST_Z
    for k, v in values.items():
        p[0, rig.param_names.index(k)] = v
    return p


def jacobian_fd(mod, pose, eps=1e-6):
    J = torch.zeros(pose.shape[0], mod.residuals(pose, False).r.shape[1], pose.shape[1], dtype=DT)
    for p in range(pose.shape[1]):
        d = torch.zeros_like(pose)
        d[:, p] = eps
        J[:, :, p] = (mod.residuals(pose + d, False).r - mod.residuals(pose - d, False).r) / (2 * eps)
    return J


def test_zero_where_a_person_could_stand(rig):
    mod = FloorModality(rig)
    standing = pose_with(rig)
    one_leg = pose_with(rig, right_hip_z=0.9, right_knee=-1.3)       # right foot lifted, left on the floor
    flight = pose_with(rig, root_tz=REST_Z + 0.08)                   # both feet 8 cm up (< max_height 0.1)
    for pose in (standing, one_leg, flight):
        blk = mod.residuals(pose)
        assert blk.r.shape == (1, 1 + 2 * rig.sole_points("left")[0].numel())
        assert torch.count_nonzero(blk.r) == 0 and torch.count_nonzero(blk.J) == 0


def test_rows_and_jacobian_when_violated(rig):
    mod = FloorModality(rig, sigma=0.02, max_height=0.1, tolerance=0.03)
    floating = pose_with(rig, root_tz=REST_Z + 0.3, left_knee=-0.5)
    sunk = pose_with(rig, root_tz=REST_Z - 0.1)
    pose = torch.cat([floating, sunk])
    blk = mod.residuals(pose)
    h = mod.heights(floating)
    m = mod.support_height(floating)
    assert h.min() - 0.01 * torch.log(torch.tensor(12.0)) <= m <= h.min()
    torch.testing.assert_close(blk.r[0, 0], (m[0] - 0.1) / 0.02)
    assert (blk.r[0, 1:] == 0).all()                                  # nothing below the floor
    assert blk.r[1, 0] == 0
    torch.testing.assert_close(blk.r[1, 1:], (mod.heights(sunk)[0] + 0.03).clamp_max(0) / 0.02)
    assert (blk.r[1, 1:] < 0).all()
    torch.testing.assert_close(blk.J, jacobian_fd(mod, pose), atol=1e-5, rtol=1e-4)


def test_alone_it_brings_the_body_to_the_floor(rig):
    mod = FloorModality(rig, max_height=0.1, tolerance=0.03)
    for dz, lo, hi in ((0.4, 0.09, 0.101), (-0.2, -0.031, 0.0)):
        pose0 = pose_with(rig, root_tz=REST_Z + dz, right_hip_z=0.4)
        # identity damping: the one support row is rank 1, and Marquardt's diag(JᵀJ) scaling with a tiny Tikhonov
        # term would spread its step evenly over the joints (in the tracker the image rows fill the rank)
        pose, _ = levenberg_marquardt(pose0, [mod], 30, tikhonov=1e-2, marquardt=False)
        h = mod.support_height(pose) if dz > 0 else mod.heights(pose)
        assert lo <= float(h.min()) <= hi, (dz, h.min())
        if dz > 0:
            assert float(h.min()) < float(mod.heights(pose0).min())


def test_invalid_settings_are_refused(rig):
    for kw in ({"sigma": 0.0}, {"max_height": -0.1}, {"tolerance": float("nan")}, {"height": float("inf")},
               {"softness": 0.0}):
        with pytest.raises(ValueError, match="floor"):
            FloorModality(rig, **kw)


def test_tracker_adds_it_only_when_configured():
    from torchtrack.rig import Rig
    from torchtrack.tracking.tracker import Tracker, TrackerConfig
    from scenes import make_cameras
    rig = Rig.load()
    cams = make_cameras()
    assert not any(isinstance(m, FloorModality) for m in Tracker(rig, cams, TrackerConfig()).modalities)
    tr = Tracker(rig, cams, TrackerConfig(floor_weight=20.0, floor_max_height=0.05))
    floor = [m for m in tr.modalities if isinstance(m, FloorModality)]
    assert len(floor) == 1 and floor[0].weight == 20.0 and floor[0].max_height == 0.05

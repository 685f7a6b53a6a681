"""The keypoint fit of the first poses and the body (torchtrack.tracking.bodyfit) on a synthetic subject seen by
the demo's calibrated cameras, and ``torchtrack init`` (torchtrack.initialise) on the real demo recording."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from torchtrack.camera import CameraSet
from torchtrack.camera.calibration import load_calibration
from torchtrack.core import load_config
from torchtrack.data.dataset import load_init_pose
from torchtrack.data.keypoints import KEYPOINT_SETS, KEYPOINT_SITES
from torchtrack.initialise import initialise
from torchtrack.rig import Rig
from torchtrack.rig.body import LENGTH_SEGMENTS, Body, load_body, segment_lengths_m
from torchtrack.tracking.bodyfit import BodyFitConfig, BodyFitModality, fit_body, start_pose, triangulate
from torchtrack.tracking.modalities.keypoints import project_with_jacobian, site_binding

DEMO = Path(__file__).resolve().parents[1] / "examples" / "pose2sim_demo"
TRUE_BODY = {"thigh": 1.08, "shank": 0.94, "upper_arm": 1.1, "forearm": 0.93, "trunk": 1.05, "shoulder_width": 1.06,
             "pelvis_width": 0.95, "head": 1.0, "foot": 1.0}
# blazepose33's sites, in KEYPOINT_SITES order
SITES = [s for s in KEYPOINT_SITES if s in KEYPOINT_SETS["blazepose33"][1].values()]
JOINTS = ["root", "lhip", "rhip", "lknee", "rknee", "lankle", "rankle", "lshoulder", "rshoulder", "lelbow", "relbow",
          "lwrist", "rwrist", "neck", "head"]
NOISE_PX = 2.0
# Measured over 3 headings × 3 noise seeds (2 px noise, 5 frames): factors within 1.9 %, segment lengths within
# 4.8 mm, joints within 10.4 mm (mean ≤ 3.7 mm). The bounds leave room for changes to the fit's settings.
FACTOR_TOL = 0.03
LENGTH_TOL_M = 0.01
JOINT_MAX_M = 0.03
JOINT_MEAN_M = 0.01


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Single-threaded, as ``torchtrack track --threads 1``: on the shared 2-core machine torch's thread pool makes
    these many small operations several times slower."""
    from torchtrack.retrieval.threads import intra_op_threads

    with intra_op_threads(1):
        yield


@pytest.fixture(scope="module")
def rig():
    return Rig.load(dtype=torch.float64)


@pytest.fixture(scope="module")
def cameras():
    """The demo's 4 cameras as full-resolution pinhole cameras (keypoints are fitted in undistorted pixels)."""
    return CameraSet([c.pinhole(1.0, c.width, c.height) for c in load_calibration(DEMO / "calibration" / "Calib.toml")])


def pose_of(rig, **values):
    p = torch.zeros(rig.n_params, dtype=torch.float64)
    for k, v in values.items():
        p[list(rig.param_names).index(k)] = v
    return p


def motion(rig, heading, frames=5):
    """A short motion (frames, P) with bent knees and elbows, arms raised unevenly, the trunk and head turned,
    where the demo's subject stands (about x = −1.4 m), facing ``heading`` + 0.6 … 1.0 rad."""
    a = pose_of(rig, root_tx=-1.35, root_ty=0.0, root_tz=0.86, root_rz=0.6 + heading, chest_x=0.1, right_hip_z=0.5,
                right_knee=-0.9, left_hip_z=0.2, left_knee=-0.4, right_shoulder_x=-1.0, right_elbow=1.0,
                left_shoulder_x=0.9, left_elbow=0.6, left_shoulder_z=0.4, right_ankle_z=0.2, neck_x=0.2)
    b = pose_of(rig, root_tx=-1.45, root_ty=0.1, root_tz=0.84, root_rz=1.0 + heading, root_ry=0.1, chest_z=0.2,
                right_hip_z=0.8, right_hip_x=0.2, right_knee=-1.3, left_hip_z=0.5, left_knee=-0.8,
                right_shoulder_x=-0.6, right_shoulder_z=0.6, right_elbow=1.5, left_shoulder_x=1.2, left_elbow=0.3,
                left_shoulder_z=0.8, right_ankle_z=-0.1, neck_x=-0.1, neck_y=0.3)
    assert (a >= rig.lower).all() and (a <= rig.upper).all() and (b >= rig.lower).all() and (b <= rig.upper).all()
    w = torch.linspace(0, 1, frames, dtype=torch.float64)[:, None]
    return a + w * (b - a)


def synthetic_keypoints(truth, cameras, poses, seed):
    """(uv (F, C, N, 2) with NaN outside the frames, conf (F, C, N), exact uv) of the sites of ``truth``."""
    li, lo = site_binding(truth, SITES, KEYPOINT_SITES)
    exact = project_with_jacobian(cameras, truth.bound_points(poses, li, lo))[0].permute(0, 2, 1, 3)
    g = torch.Generator().manual_seed(seed)
    uv = exact + NOISE_PX * torch.randn(exact.shape, generator=g, dtype=torch.float64)
    W = torch.tensor(cameras.widths, dtype=torch.float64)[None, :, None]
    H = torch.tensor(cameras.heights, dtype=torch.float64)[None, :, None]
    inside = (exact[..., 0] >= 0) & (exact[..., 0] < W) & (exact[..., 1] >= 0) & (exact[..., 1] < H)
    assert inside.float().mean() > 0.95
    uv[~inside] = float("nan")
    return uv, inside.double(), exact


# ------------------------------------------------------------------------------------------- synthetic subject
@pytest.mark.parametrize("heading,seed", [(0.0, 0), (2.6, 1), (-1.8, 2)])
def test_fit_recovers_a_synthetic_body(rig, cameras, heading, seed):
    truth = rig.with_body(Body(TRUE_BODY))
    poses = motion(rig, heading)
    uv, conf, _ = synthetic_keypoints(truth, cameras, poses, seed)
    fit = fit_body(rig, cameras, SITES, KEYPOINT_SITES, uv, conf, BodyFitConfig())
    assert fit.poses.shape == poses.shape and fit.rig.body is fit.body and len(fit.cost) == 3
    assert fit.cost[0] >= fit.cost[1] >= fit.cost[2]
    for k in LENGTH_SEGMENTS:
        assert abs(fit.body.lengths[k] / TRUE_BODY[k] - 1) <= FACTOR_TOL, (k, fit.body.lengths[k], TRUE_BODY[k])
    want, got = segment_lengths_m(truth), segment_lengths_m(fit.rig)
    for k in LENGTH_SEGMENTS:
        assert abs(got[k] - want[k]) <= LENGTH_TOL_M, (k, got[k], want[k])
    err = (fit.rig.points(fit.poses, JOINTS) - truth.points(poses, JOINTS)).norm(dim=-1)
    assert err.max() <= JOINT_MAX_M and err.mean() <= JOINT_MEAN_M, (float(err.max()), float(err.mean()))
    # what is left is the noise: the median of a 2D Gaussian error of σ = 2 px is σ·√(2 ln 2) ≈ 2.4 px
    px = fit.reprojection_px
    assert px.shape == conf.shape and torch.isnan(px[conf == 0]).all()
    assert 1.0 < float(px.nanmedian()) < 3.5 and float(np.nanmax(px.numpy())) < 12.0


def test_fit_without_body_keeps_the_bundled_proportions(rig, cameras):
    truth = rig.with_body(Body())
    poses = motion(rig, 0.4, frames=3)
    uv, conf, _ = synthetic_keypoints(truth, cameras, poses, 5)
    fit = fit_body(rig, cameras, SITES, KEYPOINT_SITES, uv, conf, BodyFitConfig(fit_body=False))
    assert fit.body.lengths == {k: 1.0 for k in LENGTH_SEGMENTS} and len(fit.cost) == 2
    err = (fit.rig.points(fit.poses, JOINTS) - truth.points(poses, JOINTS)).norm(dim=-1)
    assert err.max() <= JOINT_MAX_M, float(err.max())


def test_fit_refuses_unseen_hips_and_shoulders(rig, cameras):
    poses = motion(rig, 0.0, frames=2)
    uv, conf, _ = synthetic_keypoints(rig, cameras, poses, 0)
    for s in ("lhip", "rhip", "lshoulder", "rshoulder"):                # frame 0: each of them in one view only
        conf[0, 1:, SITES.index(s)] = 0.0
    with pytest.raises(ValueError, match="neither both hips nor both shoulders"):
        fit_body(rig, cameras, SITES, KEYPOINT_SITES, uv, conf)


def test_body_fit_modality_jacobian(rig, cameras):
    """The analytic Jacobian of x = [χ_1, χ_2, s] against central differences of the residuals."""
    truth = rig.with_body(Body(TRUE_BODY))
    poses = motion(rig, 0.3, frames=2)
    uv, conf, _ = synthetic_keypoints(truth, cameras, poses, 3)
    conf = conf * 0.9
    mod = BodyFitModality(rig, cameras, SITES, KEYPOINT_SITES, uv, conf, sigma_px=3.0)
    s = torch.tensor([0.97, 1.03, 1.02, 1.05, 0.95, 1.04, 1.06, 0.96, 1.01], dtype=torch.float64)
    x = torch.cat([(poses + 0.05).reshape(-1), s])[None]
    res = mod.residuals(x)
    F, C, N = 2, len(cameras), len(SITES)
    assert res.r.shape == (1, F * N * C * 2) and res.J.shape == (1, F * N * C * 2, F * rig.n_params + 9)
    # pose columns of one frame do not act on the other frame's rows
    rows = N * C * 2
    assert res.J[0, :rows, rig.n_params:2 * rig.n_params].abs().max() == 0
    assert res.J[0, rows:, :rig.n_params].abs().max() == 0
    fd = torch.zeros_like(res.J)
    for p in range(x.shape[1]):
        eps = 1e-6 if p < F * rig.n_params else 1e-3       # body steps: URDF offsets are parsed in float32
        d = torch.zeros_like(x)
        d[0, p] = eps
        fd[0, :, p] = (mod.residuals(x + d, with_jacobian=False).r - mod.residuals(x - d, with_jacobian=False).r)[0] \
            / (2 * eps)
    P = F * rig.n_params
    scale = res.J.abs().max()
    assert (res.J[..., :P] - fd[..., :P]).abs().max() < 1e-5 * scale
    assert (res.J[..., P:] - fd[..., P:]).abs().max() < 1e-4 * res.J[..., P:].abs().max()
    # reprojection in pixels where seen, NaN elsewhere
    px = mod.reprojection_px(x)
    assert px.shape == (F, C, N) and (torch.isnan(px) == (conf < 0.3)).all()


def test_triangulate_and_start_pose(rig, cameras):
    poses = motion(rig, 1.1, frames=1)
    poses[0, 3:] = 0.0                                           # upright, joints straight
    poses[0, 3] = 2.2
    li, lo = site_binding(rig, SITES, KEYPOINT_SITES)
    X = rig.bound_points(poses, li, lo)[0]
    uv = project_with_jacobian(cameras, X[None])[0][0].permute(1, 0, 2).numpy()     # (C, N, 2)
    w = np.ones(uv.shape[:2])
    Xt = triangulate(cameras, uv, w)
    assert np.abs(Xt - X.numpy()).max() < 1e-6
    w[1:, 0] = 0.0                                               # the nose in one view only: not triangulated
    w[:, 1] = 0.0
    Xt = triangulate(cameras, uv, w)
    assert np.isnan(Xt[:2]).all() and np.isfinite(Xt[2:]).all()
    p0 = start_pose(rig, SITES, Xt)
    names = list(rig.param_names)
    assert torch.allclose(p0[:3], poses[0, :3], atol=1e-6)       # the root is the hips' midpoint
    assert abs(float(p0[names.index("root_rz")]) - 2.2) < 1e-6
    assert (p0[6:] == 0).all()
    # from the shoulders when the hips are missing: the heading still right, the root below the shoulders
    Xs = Xt.copy()
    Xs[[SITES.index("lhip"), SITES.index("rhip")]] = np.nan
    p1 = start_pose(rig, SITES, Xs)
    assert abs(float(p1[names.index("root_rz")]) - 2.2) < 1e-6 and abs(float(p1[2] - poses[0, 2])) < 0.2


# ------------------------------------------------------------------------------------------- the real demo
def copy_recording(dst: Path, pose=True) -> Path:
    for part in ("calibration", "videos") + (("pose",) if pose else ()):
        shutil.copytree(DEMO / part, dst / part)
    return dst


def test_init_on_the_demo_recording(tmp_path):
    """``initialise`` on a copy of the demo (~4 s keypoint fit, then the limb-thickness fit on frame 0):
    init_pose.json and body.json written, the per-view keypoint reprojection (through the lens distortion, original
    pixels; measured 8–14 px mean) below 20 px."""
    root = copy_recording(tmp_path / "rec")
    lines = []
    summary = initialise(root, load_config(None, "recording.toml"), log=lines.append)
    assert sorted(p.name for p in root.iterdir()) == ["body.json", "calibration", "init_pose.json", "pose",
                                                      "videos"]                     # nothing else (no temp files)
    assert summary["keypoint_set"] == "blazepose33" and summary["frames"] == [0, 10]
    assert summary["cameras"] == ["int_cam01_img", "int_cam02_img", "int_cam03_img", "int_cam04_img"]
    for name, v in summary["reprojection"].items():
        assert v["mean_px"] < 20.0 and v["median_px"] < 15.0, (name, v)
        assert v["keypoints"] >= 150, (name, v)                 # 10 frames × 21 sites, a few below min_conf
    assert any("reprojection" in line for line in lines) and any("wrote" in line for line in lines)
    # init_pose.json: the tracker's parameters, the subject standing on the platform
    rig = Rig.load()
    pose, names = load_init_pose(root / "init_pose.json", rig.param_names)
    doc = json.loads((root / "init_pose.json").read_text())
    assert doc["up_axis"] == "z" and doc["floor_height"] == pytest.approx(summary["floor_height"])
    assert abs(summary["floor_height"]) < 0.1
    assert 0.7 < float(pose[2]) < 1.1                            # the root (pelvis) height
    # body.json: loads as a Rig, its lengths those printed; an adult's proportions
    body = load_body(root / "body.json")
    subject = Rig.load(root / "body.json", dtype=torch.float64)
    assert subject.body.lengths == body.lengths
    assert segment_lengths_m(subject) == pytest.approx(summary["segment_lengths_m"], abs=1e-9)
    assert all(0.7 <= f <= 1.4 for f in body.lengths.values()), body.lengths
    assert 0.3 < summary["segment_lengths_m"]["thigh"] < 0.5 and 0.3 < summary["segment_lengths_m"]["shank"] < 0.5
    assert body.info["fitted_by"] == "torchtrack init"
    # the subject's feet are on the floor at frame 0 (the lowest sole point is the floor, within 5 cm)
    soles = torch.cat([subject.bound_points(pose.double(), *subject.sole_points(s)) for s in ("left", "right")])
    assert abs(float(soles[:, 2].min()) - summary["floor_height"]) < 0.05

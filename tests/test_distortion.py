"""Lens distortion against OpenCV on the real calibration of the Pose2Sim demo (examples/pose2sim_demo)."""

import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchtrack.camera.distortion import (check_distortion, distort_normalized, project_distorted, remap_bilinear,
                                          undistort_map, undistort_normalized, undistort_pixels)
from torchtrack.core import InputError

DEMO = Path(__file__).resolve().parents[1] / "examples" / "pose2sim_demo"
CONVERGED = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-14)


def cv2_undistort_points(uv_d, K, dist, P):
    """OpenCV's undistortPoints, iterated to convergence (OpenCV 5: a criteria argument; 4.x: ...Iter)."""
    if hasattr(cv2, "undistortPointsIter"):
        return cv2.undistortPointsIter(uv_d[:, None], K, dist, None, P, CONVERGED)[:, 0]
    return cv2.undistortPoints(uv_d[:, None], K, dist, P=P, criteria=CONVERGED)[:, 0]


def demo_cameras():
    """(name, K, dist, rvec, tvec, width, height) of the demo's 4 cameras, read with tomllib (not our reader)."""
    doc = tomllib.loads((DEMO / "calibration" / "Calib.toml").read_text())
    return [(t["name"], np.array(t["matrix"]), np.array(t["distortions"]), np.array(t["rotation"]),
             np.array(t["translation"]), int(t["size"][0]), int(t["size"][1]))
            for k, t in doc.items() if k != "metadata"]


CAMS = demo_cameras()
# Other lens models: 5 coefficients (k3, a stronger lens) and the rational model (8).
STRONG5 = np.array([-0.28, 0.07, 0.0012, -0.0007, 0.02])
RATIONAL8 = np.array([0.35, -0.12, 0.0008, 0.0004, 0.01, 0.6, -0.05, 0.02])


def pixel_grid(width, height, n=41, margin=0.5):
    """(N, 2) float64 grid covering the whole image, corners (pixel edges) included."""
    u, v = np.meshgrid(np.linspace(-margin, width - 1 + margin, n), np.linspace(-margin, height - 1 + margin, n))
    return np.stack([u.ravel(), v.ravel()], axis=-1)


def lens_cases():
    cases = [(name, K, d, W, H) for name, K, d, _, _, W, H in CAMS]          # the demo's 4-coefficient lenses
    K0, W0, H0 = CAMS[0][1], CAMS[0][5], CAMS[0][6]
    cases.append(("k3", K0 * [[0.6, 1, 1], [1, 0.6, 1], [1, 1, 1]], STRONG5, W0, H0))   # wider lens, 5 coeffs
    cases.append(("rational", K0, RATIONAL8, W0, H0))
    return cases


LENSES = lens_cases()
LENS_IDS = [c[0] for c in LENSES]


@pytest.mark.parametrize("name,K,dist,W,H", LENSES, ids=LENS_IDS)
def test_distort_matches_project_points(name, K, dist, W, H):
    # Ideal rays through every part of the image (and a bit beyond), distorted by us and by OpenCV.
    x = np.linalg.solve(K, np.c_[pixel_grid(W, H, margin=40.0), np.ones(41 * 41)].T).T
    ref = cv2.projectPoints(x, np.zeros(3), np.zeros(3), K, dist)[0][:, 0]
    ours = project_distorted(torch.tensor(x), K, dist)
    assert np.abs(ours.numpy() - ref).max() < 1e-6
    xy_d = distort_normalized(torch.tensor(x[:, :2]), torch.tensor(dist))
    assert np.abs((xy_d.numpy() @ K[:2, :2].T + K[:2, 2]) - ref).max() < 1e-6


def test_project_world_points_matches_project_points():
    g = torch.Generator().manual_seed(0)
    X = (torch.rand(500, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([2.0, 2.0, 2.0]) \
        + torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    for name, K, dist, rvec, tvec, W, H in CAMS:
        R = cv2.Rodrigues(rvec)[0]
        assert ((X.numpy() @ R.T + tvec)[:, 2] > 0).all()
        ref = cv2.projectPoints(X.numpy(), rvec, tvec, K, dist)[0][:, 0]
        ours = project_distorted(X, K, dist, R, tvec)
        assert np.abs(ours.numpy() - ref).max() < 1e-6, name
        # float32 points give float32 pixels, still well within 0.01 px
        ours32 = project_distorted(X.float(), K, dist, R, tvec)
        assert ours32.dtype == torch.float32 and np.abs(ours32.double().numpy() - ref).max() < 0.01, name


@pytest.mark.parametrize("name,K,dist,W,H", LENSES, ids=LENS_IDS)
def test_undistort_matches_undistort_points(name, K, dist, W, H):
    uv_d = pixel_grid(W, H)                      # distorted pixels over the whole image, corners included
    ref = cv2_undistort_points(uv_d, K, dist, K)
    ours = undistort_pixels(torch.tensor(uv_d), K, dist)
    assert np.abs(ours.numpy() - ref).max() < 0.01
    # and ours is exact: distorting back gives the input to ~1e-9 px (everywhere, corners included)
    back = project_distorted(torch.cat([undistort_normalized(
        (torch.tensor(uv_d) - torch.tensor(K[:2, 2])) / torch.tensor(np.diag(K)[:2]), dist),
        torch.ones(len(uv_d), 1, dtype=torch.float64)], dim=-1), K, dist)
    assert np.abs(back.numpy() - uv_d).max() < 1e-6


def test_undistort_to_a_new_camera_matches_undistort_points():
    name, K, dist, _, _, W, H = CAMS[1]
    K_new = K.copy()
    K_new[:2, :2] *= 0.5
    K_new[:2, 2] = (K[:2, 2] + 0.5) * 0.5 - 0.5
    uv_d = pixel_grid(W, H)
    ref = cv2_undistort_points(uv_d, K, dist, K_new)
    ours = undistort_pixels(torch.tensor(uv_d), torch.tensor(K), torch.tensor(dist), torch.tensor(K_new))
    assert np.abs(ours.numpy() - ref).max() < 0.01


@pytest.mark.parametrize("name,K,dist,W,H", LENSES, ids=LENS_IDS)
def test_round_trip(name, K, dist, W, H):
    x = np.linalg.solve(K, np.c_[pixel_grid(W, H), np.ones(41 * 41)].T).T[:, :2]
    x = torch.tensor(x).reshape(41, 41, 2)                      # batched (..., 2)
    xd = distort_normalized(x, dist)
    assert xd.shape == x.shape
    assert (undistort_normalized(xd, dist) - x).abs().max() * K[0, 0] < 1e-6       # pixels
    assert (distort_normalized(undistort_normalized(x, dist), dist) - x).abs().max() * K[0, 0] < 1e-6
    x32 = undistort_normalized(xd.float(), torch.tensor(dist, dtype=torch.float32))
    assert x32.dtype == torch.float32 and (x32.double() - x).abs().max() * K[0, 0] < 0.01


def test_undistort_beyond_the_lens_stays_finite():
    # Far outside the calibrated field the polynomial folds over; the inverse must not blow up.
    xd = torch.tensor([[3.0, 2.0], [-5.0, 0.5], [0.0, 0.0]], dtype=torch.float64)
    x = undistort_normalized(xd, STRONG5)
    assert torch.isfinite(x).all() and x[2].abs().max() == 0


@pytest.mark.parametrize("scale,size", [(1.0, None), (0.5, (544, 960)), (0.37, (400, 700))])
def test_undistort_map_matches_init_undistort_rectify_map(scale, size):
    for name, K, dist, _, _, W, H in CAMS:
        K_new = K.copy()
        K_new[:2, :2] *= scale
        K_new[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
        w, h = size or (W, H)
        mx, my = cv2.initUndistortRectifyMap(K, dist, None, K_new, (w, h), cv2.CV_32FC1)
        m = undistort_map(K, dist, K_new, w, h)
        assert m.shape == (h, w, 2) and m.dtype == torch.float32
        assert np.abs(m[..., 0].numpy() - mx).max() < 0.01 and np.abs(m[..., 1].numpy() - my).max() < 0.01


def first_frame(name="cam01"):
    cap = cv2.VideoCapture(str(DEMO / "videos" / f"{name}.mp4"))
    ok, frame = cap.read()
    cap.release()
    assert ok, f"could not decode {name}.mp4"
    return frame


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_remap_matches_cv2_on_a_real_frame(scale):
    frame = first_frame("cam01")                 # (1920, 1080, 3) BGR uint8
    H, W = frame.shape[:2]
    name, K, dist = CAMS[0][:3]
    K_new = K.copy()
    K_new[:2, :2] *= scale
    K_new[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
    w, h = round(W * scale), round(H * scale)
    m = undistort_map(K, dist, K_new, w, h)
    ref = cv2.remap(frame, m[..., 0].numpy(), m[..., 1].numpy(), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    ours = remap_bilinear(torch.from_numpy(frame), m)
    assert ours.shape == (h, w, 3) and ours.dtype == torch.uint8
    diff = np.abs(ours.numpy().astype(int) - ref.astype(int))
    assert (diff <= 1).mean() >= 0.99 and diff.max() <= 8


def test_remap_identity_border_and_gray():
    frame = torch.from_numpy(first_frame("cam03")[::8, ::8].copy())   # small, (240, 136, 3)
    H, W = frame.shape[:2]
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32),
                          indexing="ij")
    ident = torch.stack([u, v], dim=-1)
    assert torch.equal(remap_bilinear(frame, ident), frame)
    # half-pixel shifts average neighbours; far outside replicates the border pixel
    probe = torch.tensor([[[0.5, 0.0], [-50.0, -50.0], [W + 50.0, H - 1.0]]])
    out = remap_bilinear(frame, probe)
    assert torch.equal(out[0, 0], ((frame[0, 0].float() + frame[0, 1].float()) / 2).round().to(torch.uint8))
    assert torch.equal(out[0, 1], frame[0, 0]) and torch.equal(out[0, 2], frame[H - 1, W - 1])
    gray = frame[..., 1]
    assert torch.equal(remap_bilinear(gray, ident), gray)
    f64 = frame.double()
    assert torch.allclose(remap_bilinear(f64, probe)[0, 0], (f64[0, 0] + f64[0, 1]) / 2)


@pytest.mark.parametrize("dist", [[0.1, 0.2, 0.0], [0.1] * 6, [0.0] * 12, [0.1, float("nan"), 0, 0], "abc"])
def test_bad_distortion_coefficients(dist):
    with pytest.raises(InputError, match="dist"):
        check_distortion(dist)
    with pytest.raises(InputError):
        distort_normalized(torch.zeros(3, 2), dist)


def test_opencv_matrix_shapes_are_accepted():
    d = np.array([[-0.05, 0.15, 0.0, 0.0, 0.01]])
    assert check_distortion(d).shape == (5,) and check_distortion(d.T).shape == (5,)
    assert check_distortion(CAMS[0][2]).dtype == torch.float64


def test_bad_points_and_matrices():
    K, dist = CAMS[0][1], CAMS[0][2]
    with pytest.raises(InputError, match="xy"):
        distort_normalized(torch.zeros(4, 3), dist)
    with pytest.raises(InputError, match="X"):
        project_distorted(torch.zeros(4, 2), K, dist)
    with pytest.raises(InputError, match="K"):
        undistort_pixels(torch.zeros(4, 2), np.eye(2), dist)
    with pytest.raises(InputError, match="R/t"):
        project_distorted(torch.zeros(4, 3), K, dist, R=np.eye(3))
    with pytest.raises(InputError, match="width_new"):
        undistort_map(K, dist, K, 0, 10)
    with pytest.raises(InputError, match="map_uv"):
        remap_bilinear(torch.zeros(4, 4, 3, dtype=torch.uint8), torch.zeros(4, 4))

"""torchtrack.motion.smoothing: the Gaussian over time of a pose sequence (rotations as quaternions, back onto the
tracked Euler branch), and its use by the export and the pipeline's metrics."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from torchtrack.core import InputError
from torchtrack.motion.rotations import ROT_GROUPS
from torchtrack.motion.smoothing import gaussian_kernel, jitter_mm, nearest_euler, smooth_poses, smooth_series
from torchtrack.rig import Rig

FPS = 60.0


@pytest.fixture(scope="module")
def rig():
    return Rig.load()


def smooth_motion(rig, T: int = 240) -> torch.Tensor:
    """(T, P) a smooth pose sequence inside the joint limits: every angle a slow sine around its range's middle,
    the root walking forward and turning twice around (root_rz past ±π, as the tracker writes it: unwrapped)."""
    t = torch.arange(T, dtype=torch.float64) / FPS
    lo, hi = rig.lower.double(), rig.upper.double()
    mid = torch.where(torch.isfinite(lo), (lo + hi) / 2, torch.zeros_like(lo))
    amp = torch.where(torch.isfinite(lo), (hi - lo) / 4, torch.full_like(lo, 0.3)).clamp(max=0.5)
    phase = torch.arange(rig.n_params, dtype=torch.float64)
    pose = mid + amp * torch.sin(2 * math.pi * 1.2 * t[:, None] + phase)       # 1.2 Hz: a gait's rhythm
    names = list(rig.param_names)
    pose[:, names.index("root_tx")] = 1.3 * t
    pose[:, names.index("root_ty")] = 0.1 * torch.sin(2 * math.pi * 0.5 * t)
    pose[:, names.index("root_tz")] = 0.95 + 0.02 * torch.sin(2 * math.pi * 2.4 * t)
    pose[:, names.index("root_rz")] = 4 * math.pi * t / t[-1]
    return torch.minimum(torch.maximum(pose, lo), hi)


def jittered(rig, pose: torch.Tensor, deg: float = 3.0, seed: int = 0) -> torch.Tensor:
    """``pose`` with white noise of ``deg`` degrees on every angle and deg mm on the root translation."""
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(pose.shape, generator=g, dtype=torch.float64) * math.radians(deg)
    trans = [i for i, n in enumerate(rig.param_names) if n.startswith("root_t")]
    noise[:, trans] = noise[:, trans] / math.radians(deg) * deg * 1e-3
    return torch.minimum(torch.maximum(pose + noise, rig.lower.double()), rig.upper.double())


def marker_error_mm(rig, a: torch.Tensor, b: torch.Tensor) -> float:
    return float((rig.markers(a) - rig.markers(b)).norm(dim=-1).mean() * 1000)


def test_gaussian_kernel_and_series_match_scipy():
    w = gaussian_kernel(1.5)
    assert w.numel() == 2 * 6 + 1 and torch.allclose(w, w.flip(0)) and abs(float(w.sum()) - 1) < 1e-12
    x = torch.randn(50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    ours = smooth_series(x, 1.5)
    # the same as scipy's Gaussian on the sequence continued by point reflection at both ends
    R = 6
    a = x.numpy()
    padded = np.concatenate([2 * a[:1] - a[R:0:-1], a, 2 * a[-1:] - a[-2:-R - 2:-1]])
    ref = gaussian_filter1d(padded, 1.5, axis=0, mode="nearest", truncate=4.0)[R:-R]
    assert np.abs(ours.numpy() - ref).max() < 1e-12
    line = torch.linspace(0, 1, 40, dtype=torch.float64)[:, None] * torch.tensor([[1.0, -3.0]])
    assert torch.allclose(smooth_series(line, 2.0), line, atol=1e-12)      # a trend stays, ends included
    short = x[:3]                                                          # shorter than the kernel
    assert torch.isfinite(smooth_series(short, 1.5)).all()
    assert torch.equal(smooth_series(x, 0.0), x)


def test_nearest_euler_gives_the_same_rotation_on_the_reference_branch():
    g = torch.Generator().manual_seed(2)
    half = torch.tensor([math.pi, math.pi / 2, math.pi], dtype=torch.float64)
    e = (torch.rand(200, 3, generator=g, dtype=torch.float64) - 0.5) * 2 * half
    turns = torch.randint(-2, 3, (200, 3), generator=g).double()
    alt = torch.stack([e[:, 0] + math.pi, math.pi - e[:, 1], e[:, 2] - math.pi], 1) + 2 * math.pi * turns
    ref = alt + 0.05 * torch.randn(200, 3, generator=g, dtype=torch.float64)          # near the other branch
    got = nearest_euler(e, ref)
    for seq in ("ZXY", "ZYX"):
        assert np.allclose(Rotation.from_euler(seq, got.numpy()).as_matrix(),
                           Rotation.from_euler(seq, e.numpy()).as_matrix(), atol=1e-9)
    assert (got - alt).abs().max() < 1e-9                                  # the equivalent triplet nearest ref


def test_smoothing_removes_jitter_and_keeps_the_motion(rig):
    truth = smooth_motion(rig)
    noisy = jittered(rig, truth)
    smooth = smooth_poses(noisy, FPS, 0.015, rig.lower, rig.upper)
    assert smooth.shape == noisy.shape and smooth.dtype == torch.float64
    before, after = marker_error_mm(rig, noisy, truth), marker_error_mm(rig, smooth, truth)
    assert after < 0.7 * before                                            # the white noise mostly goes
    assert jitter_mm(rig.markers(smooth)) < 0.5 * jitter_mm(rig.markers(noisy))
    # the clean motion itself passes nearly unchanged (1.2 Hz is far below the cut-off: 0.6 % attenuation)
    assert marker_error_mm(rig, smooth_poses(truth, FPS, 0.015, rig.lower, rig.upper), truth) < 0.1 * before
    # each rotation stays near the tracked one, and its angles on the tracked branch (no whole turns; the root's
    # two turns kept), though near gimbal lock (the shoulders) the Euler angles of a near rotation may differ more
    for _, idx, seq in ROT_GROUPS:
        Ra, Rb = (Rotation.from_euler(seq, p[:, idx].numpy()) for p in (smooth, noisy))
        assert (Ra.inv() * Rb).magnitude().max() < 0.25
        assert (smooth - noisy)[:, idx].abs().max() < math.pi / 2
    assert ((smooth >= rig.lower.double()) & (smooth <= rig.upper.double())).all()


def test_rotations_are_averaged_as_rotations_not_euler_angles(rig):
    """A joint whose Euler triplet jumps to its other branch between frames (the same rotation) is a constant
    rotation; averaging Euler angles would blur it, the quaternion average keeps it."""
    names = list(rig.param_names)
    T = 30
    pose = smooth_motion(rig, T)[:1].repeat(T, 1)
    _, idx, seq = ROT_GROUPS[0]                                             # the root: its range is unlimited
    e = torch.tensor([0.4, 0.3, -0.2], dtype=torch.float64)
    other = torch.tensor([0.4 + math.pi, math.pi - 0.3, -0.2 + math.pi], dtype=torch.float64)
    pose[:, idx] = e
    pose[T // 2:, idx] = other
    smooth = smooth_poses(pose, FPS, 0.03)
    R = Rotation.from_euler(seq, smooth[:, idx].numpy()).as_matrix()
    assert np.abs(R - Rotation.from_euler(seq, e.numpy()).as_matrix()).max() < 1e-9
    assert torch.allclose(smooth[:, idx], pose[:, idx], atol=1e-9)           # each frame on its own branch
    assert names[idx[0]] == "root_rz"


def test_zero_sigma_is_the_identity_and_bad_values_are_refused(rig):
    pose = jittered(rig, smooth_motion(rig, 20))
    assert torch.equal(smooth_poses(pose, FPS, 0.0), pose)
    with pytest.raises(ValueError, match="sigma_s"):
        smooth_poses(pose, FPS, -0.01)
    with pytest.raises(ValueError, match="fps"):
        smooth_poses(pose, 0.0, 0.01)
    line = torch.linspace(0, 1, 10, dtype=torch.float64)[:, None, None].expand(10, 2, 3)
    assert jitter_mm(line) < 1e-9 and abs(jitter_mm(line ** 2) - 1000 * 2 / 81 * 3 ** 0.5) < 1e-9   # x'' = 2/81


def test_export_smooths_with_the_config_and_metrics_score_it(tmp_path, rig):
    from test_export import make_run
    from torchtrack.export import export_run, export_smoothing, load_run_poses, smoothed
    from torchtrack.pipeline import smoothing_summary

    truth = smooth_motion(rig, 120)
    run, _ = make_run(tmp_path, rig, T=120, fps=FPS, iterations=(0,), pose=jittered(rig, truth))
    raw = export_run(run, "csv", out=tmp_path / "raw.csv")
    smooth = export_run(run, "csv", out=tmp_path / "smooth.csv", smooth_s=0.015)
    assert raw.read_text() != smooth.read_text()
    data = load_run_poses(run, rig=rig)
    assert torch.equal(smoothed(data, rig, 0.0).pose, data.pose)
    assert marker_error_mm(rig, smoothed(data, rig, 0.015).pose, truth) < marker_error_mm(rig, data.pose, truth)
    with pytest.raises(InputError) as e:
        export_run(run, "bvh", smooth_s=-1)
    assert e.value.field == "smooth_s"
    assert not (run / "export").exists()                                  # nothing written on the error

    assert export_smoothing({}) == 0.0 and export_smoothing({"export": {"smooth_s": 0.02}}) == 0.02
    from torchtrack.core import load_config
    assert export_smoothing(load_config(None, "track.toml")) > 0           # the documented default smooths
    with pytest.raises(InputError) as e:
        export_smoothing({"export": {"smooth_s": "a lot"}}, "my.toml")
    assert (e.value.source, e.value.field) == ("my.toml", "export.smooth_s")
    with pytest.raises(InputError) as e:
        export_smoothing({"export": {"smoth_s": 0.01}}, "my.toml")
    assert e.value.source == "my.toml" and "smoth_s" in str(e.value)

    noisy = jittered(rig, truth)
    labels = ["walk"] * 60 + ["balance"] * 60
    row = smoothing_summary(rig, noisy, FPS, 0.015, 3, rig.markers(truth).float(), labels, 10, 120)
    assert row["iteration"] == 3 and row["frames"] == [10, 120] and len(row["per_frame_mm"]) == 110
    assert row["jitter_mm"]["smoothed"] < row["jitter_mm"]["tracked"]
    raw_err = float((rig.markers(noisy) - rig.markers(truth)).norm(dim=-1).mean(-1)[10:].mean() * 1000)
    assert row["mean_mm"] < raw_err and set(row["by_segment"]) == {"walk", "balance"}
    no_gt = smoothing_summary(rig, noisy, FPS, 0.015, 0, None, None, 0, 120)
    assert "mean_mm" not in no_gt and json.dumps(no_gt)

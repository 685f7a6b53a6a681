"""HumanEva error (report/metrics.py) and the evaluate command on a hand-made run."""

import json

import numpy as np
import pytest

from torchtrack.core import InputError, atomic_save_npz
from torchtrack.report.metrics import error_by_segment, humaneva_error, per_frame_error_mm, summarize


def test_per_frame_error_is_mean_marker_distance_in_mm():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(4, 15, 3))
    est = gt.copy()
    est[0, 0] += [0.3, 0.4, 0.0]            # one marker 0.5 m off in frame 0
    est[2] += [0.0, 0.0, 0.01]              # every marker 1 cm off in frame 2
    e = per_frame_error_mm(est, gt)
    np.testing.assert_allclose(e, [500.0 / 15, 0.0, 10.0, 0.0], atol=1e-9)
    s = summarize(e)
    assert s["mean_mm"] == pytest.approx(np.mean(e))
    assert s["std_mm"] == pytest.approx(np.std(e))        # population σ over frames
    assert s["max_mm"] == pytest.approx(500.0 / 15)
    assert s["per_frame_mm"] == pytest.approx(list(e))


def test_marker_names_reorder_ground_truth():
    rng = np.random.default_rng(1)
    gt = rng.normal(size=(3, 3, 3))
    est = gt[:, [2, 0, 1]]
    r = humaneva_error(est, gt, ["c", "a", "b"], ["a", "b", "c"])
    assert r["max_mm"] == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(InputError):
        humaneva_error(est, gt, ["c", "a", "x"], ["a", "b", "c"])
    with pytest.raises(InputError):
        per_frame_error_mm(est[:2], gt)


def test_error_by_segment():
    seg = error_by_segment([1.0, 3.0, 10.0], ["walk", "walk", "jog"])
    assert seg == {"walk": {"mean_mm": 2.0, "max_mm": 3.0, "n": 2}, "jog": {"mean_mm": 10.0, "max_mm": 10.0, "n": 1}}


def test_evaluate_command_prints_scores(tmp_path, capsys):
    from torchtrack.cli import main
    from torchtrack.data import save_groundtruth
    from torchtrack.rig import MARKER_NAMES, PARAM_NAMES

    T = 5
    rng = np.random.default_rng(2)
    gt = rng.normal(size=(T, 15, 3))
    save_groundtruth(tmp_path / "ds", gt, MARKER_NAMES, np.zeros((T, len(PARAM_NAMES))), PARAM_NAMES,
                     ["walk"] * 3 + ["jog"] * 2, 60.0)
    est = gt[1:4] + np.array([0.0, 0.02, 0.0])            # frames 1..3, 20 mm off
    atomic_save_npz(tmp_path / "run" / "iter0" / "markers.npz", markers=est, marker_names=np.array(MARKER_NAMES),
                    frames=np.arange(1, 4))
    assert main(["evaluate", str(tmp_path / "run"), str(tmp_path / "ds"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mean_mm"] == pytest.approx(20.0) and out["max_mm"] == pytest.approx(20.0)
    assert out["segments"]["walk"]["n"] == 2 and out["segments"]["jog"]["n"] == 1
    assert main(["evaluate", str(tmp_path / "nothing"), str(tmp_path / "ds")]) == 2

"""The iterative loop (track -> classify -> allocate -> re-track) on a tiny S4-synth: the files of every
iteration, and priors/poses that do not depend on the ground truth being present."""

import copy
import json
import shutil

import numpy as np
import pytest
import torch

from torchtrack.core import apply_overrides, load_config
from torchtrack.pipeline import run_pipeline
from torchtrack.tracking.confidence import frame_confidence
from torchtrack.synth.generate import synthesize

W, H = 200, 150


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipe")
    cfg = apply_overrides(load_config(None, "s4_synth.toml"), [
        "segments='walk:140,balance:10'", f"cameras.width={W}", f"cameras.height={H}",
        f"cameras.focal_px={1050.0 * W / 656}", "checks.measure_every=10", "checks.height_span=[0.0, 1.0]",
        "checks.bhattacharyya=[0.0, 1.0]"])
    synthesize(root / "data", cfg, progress=False)
    s = W / 656
    track = apply_overrides(load_config(None, "track.toml"), [
        "tracker.correspondence_iters=2", "region.scales=[4, 2]", f"region.sigmas=[{15 * s}, {5 * s}]",
        "region.roi_margin=40", "colour.bg_band_px=12", "surface.offset=auto"])
    return root, track


def _run(data, out, track, iterations=1):
    return run_pipeline(data, out, iterations=iterations, track_cfg=track,
                        retrieval_cfg=load_config(None, "retrieval.toml"), prior_cfg=load_config(None, "priors.toml"),
                        progress=False, tensorboard=False)


@pytest.fixture(scope="module")
def runs(tiny, tmp_path_factory):
    """One iteration on the data set, and on a copy of it without groundtruth.npz."""
    root, track = tiny
    out = tmp_path_factory.mktemp("runs")
    blind = out / "blind_data"
    shutil.copytree(root / "data", blind)
    (blind / "groundtruth.npz").unlink()
    return (_run(root / "data", out / "a", track), out / "a"), (_run(blind, out / "b", track), out / "b")


def test_iteration_outputs(runs, tiny):
    (doc, run), _ = runs
    track = tiny[1]
    for k in (0, 1):
        pz = np.load(run / f"iter{k}" / "poses.npz")
        assert pz["pose"].shape == (150, 34) and np.isfinite(pz["pose"]).all()
        assert np.load(run / f"iter{k}" / "markers.npz")["markers"].shape == (150, 15, 3)
    assert not (run / "iter0" / "priors.json").exists()
    cls = json.loads((run / "iter1" / "classification.json").read_text())
    priors = json.loads((run / "iter1" / "priors.json").read_text())
    assert cls["n_frames"] == 150 and "hits" in cls
    assert priors["n_priors"] == len(priors["priors"])
    if cls["hits"]:  # every tracking prior lies inside the frames of the hit it came from
        for p in priors["priors"]:
            assert p["source"]["start"] <= p["start"] <= p["end"] <= p["source"]["end"] or p["kind"] == "pose"
    metrics = json.loads((run / "metrics.json").read_text())
    assert [r["iteration"] for r in metrics["iterations"]] == [0, 1] == [r["iteration"] for r in doc["iterations"]]
    for r in metrics["iterations"]:
        assert len(r["per_frame_mm"]) == 150 and r["max_mm"] >= r["mean_mm"] > 0
    t = metrics["timing"]["iterations"][1]
    assert {"classify_ms", "allocate_ms", "track_s", "hits", "priors"} <= set(t)
    for k, c in enumerate(metrics["confidence"]):        # per-frame confidence from the recorded agreement
        z = np.load(run / f"iter{k}" / "agreement.npz")
        assert c["iteration"] == k and z["agreement"].shape == z["pixels"].shape == (150, len(z["link_names"]))
        np.testing.assert_allclose(c["per_frame"], frame_confidence(z["agreement"], z["pixels"]), atol=1e-4)
        assert 0 <= c["min"] <= c["mean"] <= 1 and len(c["per_frame"]) == 150
    final = json.loads((run / "final" / "classification.json").read_text())   # of iteration 1's poses
    assert final["n_frames"] == 150 and final["hits"] == metrics["final_hits"]
    # the export's smoothing of the last iteration, scored like an iteration (configs/track.toml's [export])
    sm = metrics["smoothed"]
    assert sm["iteration"] == 1 and sm["sigma_s"] == track["export"]["smooth_s"] > 0
    assert len(sm["per_frame_mm"]) == 150 and sm["max_mm"] >= sm["mean_mm"] > 0
    assert sm["jitter_mm"]["smoothed"] < sm["jitter_mm"]["tracked"]
    blind = json.loads((runs[1][1] / "metrics.json").read_text())["smoothed"]         # no ground truth: jitter only
    assert "mean_mm" not in blind and blind["jitter_mm"]["smoothed"] < blind["jitter_mm"]["tracked"]


def test_priors_do_not_depend_on_ground_truth(runs):
    """The same data set without groundtruth.npz gives the same poses, classification and priors."""
    (_, a), (doc, b) = runs
    assert doc["iterations"] == []  # nothing scored without ground truth
    for name, key in (("iter1/priors.json", "priors"), ("iter1/classification.json", "hits")):
        assert json.loads((a / name).read_text())[key] == json.loads((b / name).read_text())[key]
    np.testing.assert_array_equal(np.load(a / "iter1/poses.npz")["pose"], np.load(b / "iter1/poses.npz")["pose"])


def test_reused_initial_step_gives_the_same_iteration(tiny, runs, tmp_path):
    """An ablation run reusing another run's initial step reproduces that run's iteration 1 exactly."""
    root, track = tiny
    (doc_a, a), _ = runs
    doc = run_pipeline(root / "data", tmp_path / "c", iterations=1, track_cfg=track,
                       retrieval_cfg=load_config(None, "retrieval.toml"), prior_cfg=load_config(None, "priors.toml"),
                       progress=False, tensorboard=False, initial=a)
    assert doc["timing"]["iterations"][0]["reused_from"] == str(a.resolve())
    assert [r["mean_mm"] for r in doc["iterations"]] == [r["mean_mm"] for r in doc_a["iterations"]]
    np.testing.assert_array_equal(np.load(tmp_path / "c/iter1/poses.npz")["pose"], np.load(a / "iter1/poses.npz")["pose"])


def test_report_prints_table1_and_writes_the_figures(runs, capsys):
    from torchtrack.cli import main

    (_, run), _ = runs
    assert main(["report", str(run), "--names", "tiny"]) == 0
    out = capsys.readouterr().out
    assert "initial" in out.lower() and "mean" in out.lower()
    rep = run / "report"
    for name in ("fig11_error_per_frame.png", "fig9_iter0.png", "fig9_iter1.png", "priors_from_iter0.png",
                 "priors_used_by_iter1.png",
                 "fig10_overlays.png"):
        assert (rep / name).is_file() and (rep / name).stat().st_size > 1000, name
    assert any(f.name.startswith("events") for f in (run / "tb" / "report").iterdir())
    assert "error change where each prior kind acted" in out
    assert json.loads((rep / "prior_effect.json").read_text())["rows"][-1]["kind"] == "none"
    # Fig. 9 classifies iteration 0's poses as the loop did (the run's ignored features): the hits of iter1
    n_hits = len(json.loads((run / "iter1/classification.json").read_text())["hits"])
    assert f"tiny: Fig. 9 of iteration 0's poses: {n_hits} hits" in out
    cov = json.loads((rep / "final_coverage.json").read_text())             # the classification after iteration 1
    metrics = json.loads((run / "metrics.json").read_text())
    assert cov["hits"] == len(metrics["final_hits"]) and set(cov["coverage"]) <= {"walk", "balance"}
    assert f"tiny: classification after the last iteration: {cov['hits']} hits" in out
    assert main(["report", str(run), str(run), str(run)]) == 2                  # at most two runs


def test_iteration_summary_reads_each_iteration_and_the_ratio(runs, tmp_path):
    from torchtrack.core import InputError
    from torchtrack.report.table import iteration_summary

    (doc, run), (_, blind) = runs
    s = iteration_summary(run)
    assert [r["iteration"] for r in s["iterations"]] == [0, 1]
    assert s["iterations"][1]["mean_mm"] == doc["iterations"][1]["mean_mm"]
    assert s["ratio_last_to_initial"] == pytest.approx(doc["iterations"][1]["mean_mm"] / doc["iterations"][0]["mean_mm"])
    assert s["total_s"] == doc["timing"]["total_s"]
    with pytest.raises(InputError, match="iterations"):
        iteration_summary(blind)                                   # nothing scored without ground truth
    with pytest.raises(InputError, match="metrics.json"):
        iteration_summary(tmp_path)


def test_the_run_records_the_surface_it_tracked_with(runs, tiny, tmp_path):
    """[surface] offset = "auto" (the fixture's; the default is the rig's own, 0): the estimate from the first frame
    is in metrics.json with its candidates; a given offset is taken as it is; a bad value is refused, naming the
    key, before anything is written."""
    from torchtrack.core import InputError
    from torchtrack.pipeline import open_input, subject_surface
    from torchtrack.tracking.tracker import config_from_dict

    (doc, run), _ = runs
    root, track = tiny
    surf = json.loads((run / "metrics.json").read_text())["surface"]
    assert surf == doc["surface"]
    assert surf["grid_m"] == track["surface"]["grid"] and len(surf["scores"]) == len(surf["grid_m"])
    assert min(surf["grid_m"]) <= surf["offset_m"] <= max(surf["grid_m"])
    ds, rig = open_input(root / "data")
    try:
        given = apply_overrides(track, ["surface.offset=0.012"])
        assert subject_surface(ds, rig, given, config_from_dict(given)).offset == 0.012
        auto = apply_overrides(track, ["surface.offset=auto", "surface.grid=[0.0, 0.01, 0.02]"])
        fit = subject_surface(ds, rig, auto, config_from_dict(auto))
        assert fit.grid == (0.0, 0.01, 0.02) and 0.0 <= fit.offset <= 0.02
        raw = apply_overrides(auto, ["surface.blur=false"])              # on the images without the pre-filter
        assert subject_surface(ds, rig, raw, config_from_dict(raw)).scores != fit.scores
    finally:
        ds.close()
    for bad, key in ((["surface.offset=0.5"], "surface.offset"), (["surface.offset=thick"], "surface.offset"),
                     (["surface.grid=[0.02, 0.01]"], "surface.grid"), (["surface.grid=[]"], "surface.grid"),
                     (["surface.blur=maybe"], "surface.blur")):
        with pytest.raises(InputError, match=key.replace(".", r"\.")):
            _run(root / "data", tmp_path / "bad", apply_overrides(track, bad), iterations=0)
        assert not (tmp_path / "bad").exists()


def test_hit_coverage_counts_label_frames_inside_hits():
    from torchtrack.report.table import format_coverage, hit_coverage

    labels = ["walk"] * 10 + ["jog"] * 10 + ["balance"] * 5
    hits = [{"class": "walk2StepsL", "start": 0, "end": 4}, {"class": "jog2StepsR", "start": 12, "end": 21},
            {"class": "walk2StepsR", "start": 3, "end": 6}]
    cov = hit_coverage(hits, labels)
    assert cov["hits"] == 3
    assert cov["coverage"] == {"walk": 0.7, "jog": 0.8, "balance": 0.4}
    assert cov["reaching"]["balance"] == [["jog2StepsR", 12, 21, 2]]
    assert cov["reaching"]["walk"] == [["walk2StepsL", 0, 4, 5], ["walk2StepsR", 3, 6, 4]]
    assert format_coverage(cov) == "3 hits; walk 70 %, jog 80 %, balance 40 %"
    assert hit_coverage([], labels)["coverage"] == {"walk": 0.0, "jog": 0.0, "balance": 0.0}


def test_prior_effect_splits_the_error_change_by_prior_kind(tmp_path):
    from torchtrack.report.table import prior_effect

    e0 = np.full(10, 50.0)
    e1 = e0.copy()
    e1[2:5] = 20.0                        # better where the foot prior acted
    e1[7:] = 80.0                         # worse where none did
    doc = {"iterations": [{"iteration": 0, "per_frame_mm": e0.tolist(), "frames": [0, 10]},
                          {"iteration": 1, "per_frame_mm": e1.tolist(), "frames": [0, 10]}]}
    (tmp_path / "iter1").mkdir()
    (tmp_path / "iter1/priors.json").write_text(json.dumps({"priors": [
        {"kind": "foot_on_ground", "start": 2, "end": 4}, {"kind": "pose", "start": 3, "end": 5}]}))
    rows = {r["kind"]: r for r in prior_effect(doc, tmp_path)}
    assert rows["foot_on_ground"]["frames"] == 3 and rows["foot_on_ground"]["vs_initial_mm"] == -30.0
    assert rows["pose"]["frames"] == 3 and rows["pose"]["vs_previous_mm"] == -20.0
    assert rows["none"]["frames"] == 6 and rows["none"]["vs_initial_mm"] == 15.0


def test_specs_signature_is_exact():
    from torchtrack.pipeline import specs_signature
    from torchtrack.priors import HitRef, PriorSpec

    src = HitRef(0, "walk2StepsL", 10, 80, 0.03)
    foot = PriorSpec("foot_on_ground", "left", 12, 20, 1.0, src)
    pose = PriorSpec("pose", "both", 30, 31, 1.0, src, target_hit=HitRef(1, "walk2StepsL", 90, 160, 0.05),
                     targets=np.zeros((2, 3)), reference_frames=np.array([11.0, 12.0]),
                     joint_names=("left_knee", "right_knee", "chest_x"))
    assert specs_signature([]) == specs_signature(None)                          # no priors = the initial step
    assert specs_signature([foot, pose]) == specs_signature([foot, pose])
    assert specs_signature([foot]) != specs_signature([])
    nudged = PriorSpec("pose", "both", 30, 31, 1.0, pose.source, target_hit=pose.target_hit,
                       targets=np.full((2, 3), 1e-12), reference_frames=pose.reference_frames,
                       joint_names=pose.joint_names)
    assert specs_signature([foot, nudged]) != specs_signature([foot, pose])       # below any JSON rounding
    earlier = torch.zeros(3, 4, dtype=torch.float64)
    assert specs_signature([foot], earlier) != specs_signature([foot])            # the poses it may keep count
    assert specs_signature([foot], earlier) == specs_signature([foot], earlier.clone())
    assert specs_signature([foot], earlier, True) != specs_signature([foot], earlier)
    assert specs_signature([foot], earlier, True, 0.1) != specs_signature([foot], earlier, True)
    assert specs_signature([pose, foot]) != specs_signature([foot, pose])
    # the hypothesis veto changes a pass with priors (with its slack), not one without
    vetoed = specs_signature([foot], earlier, True, 0.1, 0.0, True)
    assert vetoed != specs_signature([foot], earlier, True, 0.1) and vetoed != specs_signature([foot], earlier, True,
                                                                                               0.1, 5.0, True)
    assert specs_signature([], earlier, True, 0.1, 0.0, True) == specs_signature([], earlier, True, 0.1)


def test_keep_better_earlier_keeps_the_earlier_pose_only_where_no_prior_acts(tiny):
    """track_pass(earlier=...) scores the earlier pass's pose at every frame where no prior acts and keeps it,
    exactly, where it explains the images better; frames where a prior acts never take it. The earlier pass
    here is the true motion (a test-only stand-in for a better pass), every 3rd frame shifted by 12 cm."""
    from torchtrack.data import load_dataset, load_groundtruth
    from torchtrack.pipeline import _FirstFrames, track_pass
    from torchtrack.priors import HitRef, PriorSpec
    from torchtrack.rig import Rig
    from torchtrack.tracking.tracker import config_from_dict

    root, track = tiny
    # colour models from the current split alone: with the first frame's share (colour.first_frame_fg) the tracked
    # pose of this small scene outscores the true motion on every prior frame, and there is nothing to keep there
    track = apply_overrides(track, ["colour.first_frame_fg=0"])
    rig = Rig.load()
    ds = load_dataset(root / "data", param_names=rig.param_names)
    gt = load_groundtruth(root / "data")
    T = 40
    earlier = gt.pose[:T].double().clone()
    spoiled = torch.arange(T) % 3 == 0
    earlier[spoiled, rig.param_names.index("root_tx")] += 0.12
    src = HitRef(0, "walk2StepsL", 0, 30, 0.03)
    specs = [PriorSpec("foot_on_ground", "left", 10, 19, 1.0, src)]
    view = _FirstFrames(ds, T)
    try:
        res = track_pass(view, rig, config_from_dict(track), specs=specs, prior_cfg=load_config(None, "priors.toml"),
                         progress=False, earlier=earlier)
        # also at the prior frames (earlier_at_prior_frames), where the true pose must also be no worse on the
        # foot prior (the unit rule: tests/test_tracker.py)
        res_all = track_pass(view, rig, config_from_dict(track), specs=specs,
                             prior_cfg=load_config(None, "priors.toml"), progress=False, earlier=earlier,
                             earlier_at_priors=True)
        # at the prior frames by the image margin alone (0: wherever the images prefer it, whatever the prior)
        res_m = track_pass(view, rig, config_from_dict(track), specs=specs,
                           prior_cfg=load_config(None, "priors.toml"), progress=False, earlier=earlier,
                           earlier_margin=0.0)
        # two earlier passes ([loop] earlier_passes): the second is true exactly where the first is shifted
        other = gt.pose[:T].double().clone()
        other[~spoiled, rig.param_names.index("root_tx")] += 0.12
        res_2 = track_pass(view, rig, config_from_dict(track), specs=specs,
                           prior_cfg=load_config(None, "priors.toml"), progress=False,
                           earlier=torch.stack([earlier, other]))
    finally:
        ds.close()
    kept_all = np.concatenate([[False], np.asarray(res_all.taken) > 0.5])
    assert kept_all[10:20].any() and not kept_all[spoiled.numpy()].any()
    np.testing.assert_array_equal(res_all.pose[kept_all].numpy(), earlier[kept_all].clamp(
        rig.lower.double(), rig.upper.double()).float().double().numpy())
    kept_m = np.concatenate([[False], np.asarray(res_m.taken) > 0.5])
    assert kept_m[10:20].any() and not kept_m[spoiled.numpy()].any()
    kept = np.concatenate([[False], np.asarray(res.taken) > 0.5])
    assert (res.prior_count[10:20] > 0).all() and (res.prior_count[20:] == 0).all()
    assert not kept[10:20].any() and not kept[spoiled.numpy()].any()
    assert kept.sum() >= 5
    np.testing.assert_array_equal(res.pose[kept].numpy(), earlier[kept].clamp(
        rig.lower.double(), rig.upper.double()).float().double().numpy())
    kept_2 = np.concatenate([[False], np.asarray(res_2.taken) > 0.5])
    assert not kept_2[10:20].any() and kept_2[spoiled.numpy()].any() and kept_2.sum() > kept.sum()
    truth = gt.pose[:T].double().clamp(rig.lower.double(), rig.upper.double()).float().double()
    np.testing.assert_array_equal(res_2.pose[kept_2].numpy(), truth[kept_2].numpy())   # the true one of the two


def test_hypothesis_veto_hands_the_frames_template_priors_to_the_tracker(tiny, monkeypatch, tmp_path):
    """track_pass(hypothesis_veto=True): at a frame with template priors, Tracker.step gets them by name with the
    prior slack as its veto (the choice itself: tests/test_tracker.py); at other frames, and without it, none. The
    frames with a veto survive save_pass / load_pass."""
    from torchtrack.data import load_dataset
    from torchtrack.pipeline import _FirstFrames, track_pass
    from torchtrack.priors import HitRef, PriorSpec
    from torchtrack.rig import Rig
    from torchtrack.tracking.tracker import Tracker, config_from_dict

    root, track = tiny
    rig = Rig.load()
    ds = load_dataset(root / "data", param_names=rig.param_names)
    specs = [PriorSpec("foot_on_ground", "left", 3, 5, 1.0, HitRef(0, "walk2StepsL", 0, 30, 0.03))]
    seen = []
    step = Tracker.step

    def spy(self, images, *args, **kwargs):
        prior_names = [m.name for m in self.modalities if m is not self.region]
        seen.append((self.frame + 1, kwargs.get("veto"), prior_names))
        return step(self, images, *args, **kwargs)

    monkeypatch.setattr(Tracker, "step", spy)
    try:
        for veto in (True, False):
            seen.clear()
            res = track_pass(_FirstFrames(ds, 8), rig, config_from_dict(track), specs=specs,
                             prior_cfg=load_config(None, "priors.toml"), progress=False, hypothesis_veto=veto,
                             earlier_slack=2.5)
            assert set(res.vetoed) <= ({3, 4, 5} if veto else set())       # where a prior refused a hypothesis
            for t, got, names in seen:
                if veto and 3 <= t <= 5:
                    assert got and set(got) <= set(names) and set(got.values()) == {2.5}, (t, got, names)
                else:
                    assert got is None, (t, got)
        # a reused pass (``--initial``) reports the frames it was saved with, cut to its first ``stop`` frames
        from torchtrack.pipeline import load_pass, save_pass
        res.vetoed = [3, 5]
        save_pass(tmp_path, rig, res, ds.fps)
        assert load_pass(tmp_path, rig).vetoed == [3, 5] and load_pass(tmp_path, rig, stop=5).vetoed == [3]
        res.vetoed = []
        save_pass(tmp_path, rig, res, ds.fps)
        assert load_pass(tmp_path, rig).vetoed == []
    finally:
        ds.close()


def test_loop_options_are_validated(tiny, runs, tmp_path):
    root, track = tiny
    (_, a), _ = runs
    assert "earlier_kept" in np.load(a / "iter1/poses.npz")                  # on by default
    with pytest.raises(ValueError, match="loop"):
        run_pipeline(root / "data", tmp_path / "bad", iterations=1, track_cfg=track,
                     retrieval_cfg=load_config(None, "retrieval.toml"),
                     prior_cfg=apply_overrides(load_config(None, "priors.toml"), ["loop.sideways=true"]),
                     progress=False, tensorboard=False, initial=a)
    with pytest.raises(ValueError, match="image_margin"):
        run_pipeline(root / "data", tmp_path / "bad", iterations=1, track_cfg=track,
                     retrieval_cfg=load_config(None, "retrieval.toml"),
                     prior_cfg=apply_overrides(load_config(None, "priors.toml"), ['loop.image_margin="big"']),
                     progress=False, tensorboard=False, initial=a)
    assert not (tmp_path / "bad").exists()
    for bad in ("loop.earlier_passes=0", "loop.earlier_passes=1.5"):
        with pytest.raises(ValueError, match="earlier_passes"):
            run_pipeline(root / "data", tmp_path / "bad", iterations=1, track_cfg=track,
                         retrieval_cfg=load_config(None, "retrieval.toml"),
                         prior_cfg=apply_overrides(load_config(None, "priors.toml"), [bad]),
                         progress=False, tensorboard=False, initial=a)


def test_initial_upto_reuses_earlier_iterations_only_when_they_match(tiny, runs, tmp_path):
    """--initial RUN --initial-upto 1: RUN's iteration 1 is reused (its priors re-allocated and checked), the
    next iteration tracked with two earlier passes on offer; a changed configuration is refused."""
    root, track = tiny
    (doc_a, a), _ = runs
    retrieval = load_config(None, "retrieval.toml")
    priors2 = apply_overrides(load_config(None, "priors.toml"), ["loop.earlier_passes=2"])
    doc = run_pipeline(root / "data", tmp_path / "c", iterations=2, track_cfg=track, retrieval_cfg=retrieval,
                       prior_cfg=priors2, progress=False, tensorboard=False, initial=a, initial_upto=1)
    assert doc["timing"]["iterations"][1]["reused_from"] == str(a.resolve())
    assert doc["iterations"][1]["mean_mm"] == doc_a["iterations"][1]["mean_mm"]
    mine, theirs = np.load(tmp_path / "c/iter1/poses.npz"), np.load(a / "iter1/poses.npz")
    for key in ("pose", "prior_count", "earlier_kept"):
        np.testing.assert_array_equal(mine[key], theirs[key])
    assert (tmp_path / "c/iter2/poses.npz").is_file() and "earlier_pose_kept_frames" in doc["timing"]["iterations"][2]
    same = run_pipeline(root / "data", tmp_path / "d", iterations=2, track_cfg=track, retrieval_cfg=retrieval,
                        prior_cfg=priors2, progress=False, tensorboard=False, initial=tmp_path / "c", initial_upto=2)
    assert [r["mean_mm"] for r in same["iterations"]] == [r["mean_mm"] for r in doc["iterations"]]   # nothing tracked
    assert (tmp_path / "d/final/classification.json").is_file()
    from torchtrack.pipeline import check_same_pass_config
    check_same_pass_config(a / "metrics.json", track, priors2, 1, threads=1)
    with pytest.raises(ValueError, match="timing.threads"):      # another thread count: other float sums
        check_same_pass_config(a / "metrics.json", track, priors2, 1, threads=2)
    bad_track = apply_overrides(track, ["tracker.correspondence_iters=1"])
    with pytest.raises(ValueError, match="config.track"):
        run_pipeline(root / "data", tmp_path / "bad", iterations=2, track_cfg=bad_track, retrieval_cfg=retrieval,
                     prior_cfg=priors2, progress=False, tensorboard=False, initial=a, initial_upto=1)
    other = apply_overrides(load_config(None, "priors.toml"), ["modalities.pose.weight=50"])
    with pytest.raises(ValueError, match="priors"):
        run_pipeline(root / "data", tmp_path / "bad2", iterations=2, track_cfg=track, retrieval_cfg=retrieval,
                     prior_cfg=other, progress=False, tensorboard=False, initial=a, initial_upto=1)
    assert not (tmp_path / "bad" / "iter1").exists() and not (tmp_path / "bad2" / "iter1").exists()
    from torchtrack.pipeline import check_same_priors
    from torchtrack.priors import HitRef, PriorSpec, save_priors
    spec = PriorSpec("foot_on_ground", "left", 10, 19, 0.123456789, HitRef(0, "walk2StepsL", 0, 30, 0.03))
    save_priors(tmp_path / "p.json", [spec])
    check_same_priors([spec], tmp_path / "p.json", 1)                # a fresh spec equals its saved round trip
    moved = PriorSpec("foot_on_ground", "left", 11, 19, 0.123456789, HitRef(0, "walk2StepsL", 0, 30, 0.03))
    for specs in ([moved], [spec, spec], []):
        with pytest.raises(ValueError, match="cannot be reused"):
            check_same_priors(specs, tmp_path / "p.json", 1)
    for n, its in ((2, 1), (2, 2)):
        with pytest.raises(ValueError, match="initial-upto"):
            run_pipeline(root / "data", tmp_path / "bad3", iterations=its, track_cfg=track,
                         retrieval_cfg=retrieval, prior_cfg=priors2, progress=False, tensorboard=False,
                         initial=a if n == 1 else None, initial_upto=n)


def test_tracked_ignore_features_are_recorded_and_validated(tiny, runs, tmp_path):
    from torchtrack.pipeline import tracked_ignore_features

    root, track = tiny
    (_, a), _ = runs
    default = tracked_ignore_features(load_config(None, "retrieval.toml"))
    assert default and all(1 <= f <= 41 for f in default)
    assert json.loads((a / "iter1/classification.json").read_text())["ignored_features"] == default
    assert tracked_ignore_features({"classify": {}}) == []
    for bad in ("classify.tracked_ignore_features=7", "classify.tracked_ignore_features=[0, 3]"):
        with pytest.raises(ValueError, match="tracked_ignore_features"):
            run_pipeline(root / "data", tmp_path / "bad", iterations=1, track_cfg=track,
                         retrieval_cfg=apply_overrides(load_config(None, "retrieval.toml"), [bad]),
                         prior_cfg=load_config(None, "priors.toml"), progress=False, tensorboard=False, initial=a)
        assert not (tmp_path / "bad" / "iter1").exists()


def test_tracked_hybrid_is_validated_and_recorded(tiny, runs, tmp_path):
    from torchtrack.pipeline import tracked_hybrid_overlap

    root, track = tiny
    (_, a), _ = runs
    assert tracked_hybrid_overlap({"classify": {}}) is None
    assert tracked_hybrid_overlap({"classify": {"tracked_hybrid": True}}) == 0.5
    assert tracked_hybrid_overlap({"classify": {"tracked_hybrid": True, "hybrid_max_overlap": 0}}) == 0.0
    assert tracked_hybrid_overlap({"classify": {"tracked_hybrid": False, "hybrid_max_overlap": 7}}) is None
    for bad, key in (({"tracked_hybrid": 1}, "tracked_hybrid"),
                     ({"hybrid_max_overlap": 1.5, "tracked_hybrid": True}, "hybrid_max_overlap")):
        cfg = load_config(None, "retrieval.toml")      # values --set would refuse, as a config file may hold them
        cfg["classify"].update(bad)
        with pytest.raises(ValueError, match=key):
            run_pipeline(root / "data", tmp_path / "bad", iterations=1, track_cfg=track, retrieval_cfg=cfg,
                         prior_cfg=load_config(None, "priors.toml"), progress=False, tensorboard=False, initial=a)
        assert not (tmp_path / "bad" / "iter1").exists()
    recorded = json.loads((a / "iter1/classification.json").read_text())
    expect = tracked_hybrid_overlap(load_config(None, "retrieval.toml"))
    assert recorded["hybrid_max_overlap"] == expect
    assert all("ignored_features" in h for h in recorded["hits"])
    # the hybrid classification (of the true poses: the tiny track's legs are too poor for any hit)
    from torchtrack.pipeline import TrackedMatching, classify_poses, tracked_ignore_features
    from torchtrack.retrieval.database import load_database
    from torchtrack.rig import Rig
    rig, db = Rig.load(), load_database()
    with np.load(root / "data" / "groundtruth.npz") as z:
        pose, fps = torch.as_tensor(z["pose"]), float(z["fps"])
    ignore = tuple(tracked_ignore_features(load_config(None, "retrieval.toml")))
    full = classify_poses(rig, pose, fps, db, 0.07)
    reduced = classify_poses(rig, pose, fps, db, 0.07, TrackedMatching(ignore))
    both = classify_poses(rig, pose, fps, db, 0.07, TrackedMatching(ignore, hybrid_overlap=0.5))
    key = lambda h: (h.class_name, h.start, h.end, h.ignored)      # noqa: E731
    assert {key(h) for h in full.hits} <= {key(h) for h in both.hits} <= {key(h) for h in full.hits + reduced.hits}
    assert len(both.hits) >= max(len(full.hits), 1)


def test_tracked_matching_is_read_and_recorded(runs):
    """[classify] of configs/retrieval.toml -> TrackedMatching (missing keys = off); classification.json records
    the default's settings."""
    from torchtrack.pipeline import TrackedMatching, tracked_matching

    (_, a), _ = runs
    assert tracked_matching({"classify": {}}) == TrackedMatching()
    cfg = {"classify": {"tracked_ignore_features": [16, 15], "tracked_hybrid": True, "hybrid_max_overlap": 0.25}}
    assert tracked_matching(cfg) == TrackedMatching((15, 16), 0.25)
    assert TrackedMatching((15, 16), 0.25).to_dict() == {"ignored_features": [15, 16], "hybrid_max_overlap": 0.25}
    default = tracked_matching(load_config(None, "retrieval.toml"))
    recorded = json.loads((a / "iter1/classification.json").read_text())
    assert {k: recorded[k] for k in default.to_dict()} == default.to_dict()


def test_oracle_floor_script(tiny, tmp_path):
    """scripts/oracle_floor.py: the true pose through the nominal rig and solved from there, as JSON."""
    from torchtrack.data import load_groundtruth
    from torchtrack.report.metrics import per_frame_error_mm
    from torchtrack.rig import Rig

    root, _ = tiny
    mod = _script("oracle_floor")
    out = tmp_path / "floor.json"
    assert mod.main([str(root / "data"), "--out", str(out), "--every", "50", "--batch", "2",
                     "--set", "surface.offset=0.01"]) == 0
    doc = json.loads(out.read_text())
    assert doc["surface"]["offset_m"] == 0.01
    assert doc["frames"] == [1, 51, 101]
    rig, gt = Rig.load(), load_groundtruth(root / "data")
    names = list(gt.marker_names)
    f = doc["frames"]
    want = per_frame_error_mm(rig.markers(gt.pose[f].float()).double(),
                              gt.markers[f][:, [names.index(n) for n in rig.marker_names]].double())
    assert doc["true_pose_nominal_rig"]["mean_mm"] == pytest.approx(float(np.mean(want)), rel=1e-4)
    assert 0 < doc["oracle_solved"]["mean_mm"] < 100
    assert set(doc["oracle_solved"]["by_segment"]) <= {"walk", "balance"}
    for part in ("oracle_solved", "true_pose_nominal_rig"):        # the per-marker means average to the mean
        d = doc[part]
        assert list(d["by_marker"]) == list(rig.marker_names)
        assert np.mean(list(d["by_marker"].values())) == pytest.approx(d["mean_mm"], rel=1e-9)
        assert len(d["per_frame_mm"]) == len(f)


def test_pass_config_ignores_only_what_does_not_change_a_pass(tmp_path):
    """check_same_pass_config: [confidence] and [export] of track.toml (reporting, exported files) and [allocation] /
    [confidence] of priors.toml (compared through the priors they allocate) may differ; a tracker or loop key may
    not."""
    from torchtrack.pipeline import check_same_pass_config
    track, priors = load_config(None, "track.toml"), load_config(None, "priors.toml")
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps({"config": {"track": track, "priors": priors}, "timing": {"threads": 1}}))
    check_same_pass_config(path, track, priors, 3, threads=1)
    check_same_pass_config(path, apply_overrides(track, ["confidence.threshold=0.5", "export.smooth_s=0.0"]),
                           apply_overrides(priors, ["allocation.trim_frames=2", "confidence.tau_margin=true"]),
                           3, threads=1)
    no_export = {k: v for k, v in track.items() if k != "export"}          # a run from before [export]
    path.write_text(json.dumps({"config": {"track": no_export, "priors": priors}, "timing": {"threads": 1}}))
    check_same_pass_config(path, track, priors, 3, threads=1)
    for on in ("tracker.leg_hypothesis_every=3", "tracker.temporal_sigma_deg=5.0"):
        with pytest.raises(ValueError, match="config.track"):
            check_same_pass_config(path, apply_overrides(track, [on]), priors, 3, threads=1)
    with pytest.raises(ValueError, match="config.priors"):
        check_same_pass_config(path, track, apply_overrides(priors, ["loop.image_margin=0.2"]), 3, threads=1)
    # a margin per iteration: the passes up to N are reusable where their margins are the run's
    per_iteration = apply_overrides(priors, ["loop.image_margin=[0.1, 0.02]"])
    check_same_pass_config(path, track, per_iteration, 1, threads=1)
    with pytest.raises(ValueError, match="config.priors"):
        check_same_pass_config(path, track, per_iteration, 2, threads=1)
    # the prior slack likewise: the default's [0, 5] written out another way reuses every pass; 0 (as before the
    # default changed) or another list starting with 0 reuses iteration 1 only
    check_same_pass_config(path, track, apply_overrides(priors, ["loop.prior_slack=[0, 5, 5]"]), 3, threads=1)
    for other in ("loop.prior_slack=0", "loop.prior_slack=[0, 2]"):
        slack = apply_overrides(priors, [other])
        check_same_pass_config(path, track, slack, 1, threads=1)
        with pytest.raises(ValueError, match="config.priors"):
            check_same_pass_config(path, track, slack, 2, threads=1)
    # the hypothesis veto acts in every loop pass: on, no pass is reusable; off, as in a run from before the key
    with pytest.raises(ValueError, match="config.priors"):
        check_same_pass_config(path, track, apply_overrides(priors, ["loop.hypothesis_veto=true"]), 1, threads=1)
    before = copy.deepcopy(priors)
    before["loop"].pop("hypothesis_veto")
    path.write_text(json.dumps({"config": {"track": track, "priors": before}, "timing": {"threads": 1}}))
    check_same_pass_config(path, track, priors, 3, threads=1)


def test_image_margin_per_loop_iteration():
    from torchtrack.pipeline import _loop_options, image_margin_at
    priors = load_config(None, "priors.toml")
    *_, margins, _ = _loop_options(apply_overrides(priors, ["loop.image_margin=[0.1, -1, 0.02]"]))
    assert [image_margin_at(margins, k) for k in (1, 2, 3, 4)] == [0.1, None, 0.02, 0.02]
    *_, margins, _ = _loop_options(priors)
    assert [image_margin_at(margins, k) for k in (1, 5)] == [0.1, 0.1]
    for bad in ("loop.image_margin=[]", 'loop.image_margin=[0.1, "x"]', "loop.image_margin=[true]"):
        with pytest.raises(ValueError, match="image_margin"):
            _loop_options(apply_overrides(priors, [bad]))


def test_prior_slack_per_loop_iteration():
    from torchtrack.pipeline import _loop_options, _prior_slacks, image_margin_at
    priors = load_config(None, "priors.toml")
    slacks = _prior_slacks(priors["loop"])                  # the default: none in iteration 1, 5 units from 2 on
    assert [image_margin_at(slacks, k) for k in (1, 2, 3)] == [0.0, 5.0, 5.0]
    assert _prior_slacks({}) == (0.0,)                      # runs from before the key: every increase blocks
    assert _prior_slacks(apply_overrides(priors, ["loop.prior_slack=0"])["loop"]) == (0.0,)
    for bad in ("loop.prior_slack=-1", "loop.prior_slack=[]", 'loop.prior_slack=[1, "x"]', "loop.prior_slack=[true]",
                "loop.prior_slack=nan"):
        with pytest.raises(ValueError, match="prior_slack"):
            _loop_options(apply_overrides(priors, [bad]))
    assert priors["loop"]["hypothesis_veto"] is False
    _loop_options(apply_overrides(priors, ["loop.hypothesis_veto=true"]))
    for bad in (1, "yes"):                                  # as a configuration file may write it (--set checks)
        with pytest.raises(ValueError, match="hypothesis_veto"):
            _loop_options({**priors, "loop": {**priors["loop"], "hypothesis_veto": bad}})


def _script(name):
    import importlib.util
    from pathlib import Path
    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / f"scripts/{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_spread_script_pieces(tiny, tmp_path):
    """scripts/spread.py: a perturbed copy links every file but init_pose.json, whose pose moves by at most the
    jitter (and does move); the statistics over samples; a folder that is not a data set is refused."""
    from torchtrack.data.dataset import load_init_pose
    mod = _script("spread")
    root, _ = tiny
    data = root / "data"
    dest = mod.perturbed_copy(data, tmp_path / "copy", np.random.default_rng(0), np.radians(0.01), 1e-4)
    for entry in data.iterdir():
        if entry.name != "init_pose.json":
            assert (dest / entry.name).is_symlink() and (dest / entry.name).resolve() == entry.resolve()
    p0, names = load_init_pose(data / "init_pose.json")
    p1, names1 = load_init_pose(dest / "init_pose.json")
    assert names1 == names
    d = (p1.double() - p0.double()).abs().numpy()
    trans = np.array([n.startswith("root_t") for n in names])
    assert d[trans].max() <= 1e-4 + 1e-6 and d[~trans].max() <= np.radians(0.01) + 1e-6
    assert (d > 0).sum() >= len(names) // 2
    samples = {"0": {"iterations": [{"mean_mm": 40.0, "max_mm": 90.0}, {"mean_mm": 24.0}],
                     "ratio_last_to_initial": 0.6},
               "1": {"iterations": [{"mean_mm": 50.0, "max_mm": 150.0}, {"mean_mm": 35.0}],
                     "ratio_last_to_initial": 0.7},
               "2": {"error": "track failed"}}
    st = mod.statistics(samples)
    assert st["iteration_0_mean_mm"]["mean"] == 45.0 and st["iteration_0_mean_mm"]["n"] == 2
    assert st["ratio_last_to_initial"]["min"] == 0.6 and st["ratio_last_to_initial"]["max"] == 0.7
    assert st["iteration_1_mean_mm"]["sd"] == pytest.approx(np.std([24.0, 35.0], ddof=1))
    assert (st["iteration_0_max_mm"]["min"], st["iteration_0_max_mm"]["max"]) == (90.0, 150.0)
    assert "iteration_1_max_mm" not in st                                     # not in every sample
    assert mod.main([str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    samples["0"]["iterations"] = [{"iteration": k, **it} for k, it in enumerate(samples["0"]["iterations"])]
    samples["1"]["iterations"] = [{"iteration": k, **it} for k, it in enumerate(samples["1"]["iterations"])]
    png = mod.plot_spread({"data": str(data), "jitter_deg": 0.01, "jitter_mm": 0.1, "samples": samples},
                          tmp_path / "spread.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not list(tmp_path.glob("*.tmp.png"))


def test_read_ahead_yields_every_frame_in_order_and_raises_where_reading_fails():
    from torchtrack.pipeline import read_ahead

    class Frames:
        def __init__(self):
            self.calls = []

        def frames(self, t):
            self.calls.append(t)
            if t == 3:
                raise ValueError("frame 3 is missing")
            return torch.full((1,), t)

    ds = Frames()
    assert [int(x) for x in read_ahead(ds, 3)] == [0, 1, 2] and ds.calls == [0, 1, 2]
    it = read_ahead(Frames(), 5)
    assert [int(next(it)) for _ in range(3)] == [0, 1, 2]
    with pytest.raises(ValueError, match="frame 3"):
        next(it)
    assert list(read_ahead(Frames(), 0)) == []


def test_pose_prior_joins_only_prior_free_frames_and_waits_for_the_gate(tiny, monkeypatch):
    """track_pass(pose_model=...) adds the class-agnostic prior at every frame where no template prior acts; with
    a gate, only after ``gate_frames`` frames in a row below it (counted from frame REFERENCE_FRAMES + 1)."""
    from torchtrack.data import load_dataset
    from torchtrack.motion.posemodel import PoseModelConfig, build_pose_model
    from torchtrack.pipeline import _FirstFrames, track_pass
    from torchtrack.priors import HitRef, PriorSpec
    from torchtrack.rig import Rig
    from torchtrack.tracking import tracker as tracker_mod
    from torchtrack.tracking.confidence import REFERENCE_FRAMES
    from torchtrack.tracking.modalities.posemodel import PoseModelModality
    from torchtrack.tracking.tracker import config_from_dict

    root, track = tiny
    rig = Rig.load()
    gmm = build_pose_model(PoseModelConfig(clips=("humanoid3d_walk",), components=2, iterations=5))
    seen = []
    step = tracker_mod.Tracker.step

    def spy(self, images, *a, **k):
        seen.append("pose_model" in [m.name for m in self.modalities])
        return step(self, images, *a, **k)

    monkeypatch.setattr(tracker_mod.Tracker, "step", spy)
    ds = load_dataset(root / "data", param_names=rig.param_names)
    T = 24
    specs = [PriorSpec("foot_on_ground", "left", 5, 8, 1.0, HitRef(0, "walk2StepsL", 0, 30, 0.03))]
    make = (lambda image: PoseModelModality(gmm, rig.n_params, image=image, information_scale=100.0, weight=1.0))
    try:
        for gate, frames in ((0.0, 1), (1.5, 3)):           # 1.5: every frame is "below", the count decides
            seen.clear()
            track_pass(_FirstFrames(ds, T), rig, config_from_dict(track), specs=specs,
                       prior_cfg=load_config(None, "priors.toml"), progress=False, pose_model=(make, gate, frames))
            on = [t for t, x in zip(range(1, T), seen) if x]
            if gate == 0.0:
                assert on == [t for t in range(1, T) if not 5 <= t <= 8]
            else:
                assert on == list(range(REFERENCE_FRAMES + 1 + frames, T))
    finally:
        ds.close()


def test_bench_tracking_paired_workers_take_turns_on_the_same_frames():
    """scripts/bench_tracking.py --paired: two live worker processes (here both of this checkout) track the
    same frames of the rendered rig scene in turns of ``chunk`` frames; every chunk is timed in both, and they
    end at the same pose."""
    bench = _script("bench_tracking")
    spec = {"kind": "scene", "views": 2, "scale": 0.25, "frames": 9, "B": 1, "threads": 1}
    out = bench.paired({"current": bench.ROOT, "baseline": bench.ROOT}, spec, chunk=3)
    assert len(out["chunks"]) == 2 and all(set(c) == {"current", "baseline"} for c in out["chunks"])
    for name in ("current", "baseline"):
        assert out[name]["frames_timed"] == 6 and out[name]["mean_ms_per_frame"] > 0
        assert out[name]["wall_ms_per_frame"] >= out[name]["mean_ms_per_frame"]     # the steps and the waits
    assert out["last_pose_max_abs_diff"] == 0.0
    assert out["speedup"]["total"] > 0
    # --set goes to this checkout's tracker, --baseline-set to the baseline's
    bench.OVERRIDES[:], bench.BASELINE_OVERRIDES[:] = ["tracker.workers=1"], ["tracker.parallel=thread"]
    try:
        assert bench.for_tree("current", spec)["set"] == ["tracker.workers=1"]
        assert bench.for_tree("baseline", spec)["set"] == ["tracker.parallel=thread"]
    finally:
        bench.OVERRIDES[:], bench.BASELINE_OVERRIDES[:] = [], []
    # the peak memory counts the tracker's hypothesis processes (here: this process, standing in for one)
    import os
    from types import SimpleNamespace

    worker = SimpleNamespace(proc=SimpleNamespace(pid=os.getpid()))
    alone = bench.peak_rss_mb(object())
    assert bench.peak_rss_mb(SimpleNamespace(_processes=[worker])) > 1.5 * alone


def test_prior_markers_script_splits_the_frames_by_pose_prior(tmp_path):
    """scripts/prior_markers.py: per marker, the initial step's and the last iteration's mean error over the frames
    where a template pose prior acts and over the others; a run without metrics.json is one clear error."""
    mod = _script("prior_markers")
    names = ["pelvis", "head"]
    truth = np.zeros((6, 2, 3))
    data, run = tmp_path / "data", tmp_path / "run"
    data.mkdir()
    np.savez(data / "groundtruth.npz", markers=truth, marker_names=np.array(names))
    initial, last = truth.copy(), truth.copy()
    initial[:, 1, 0] = 0.010                                   # the head 10 mm off everywhere at first
    last[2:5, 1, 0] = 0.017                                    # 17 mm where the pose prior acts (frames 2-4) ...
    last[:, 0, 1] = 0.004                                      # ... and the pelvis 4 mm off everywhere
    for k, m in (("iter0", initial), ("iter2", last)):
        (run / k).mkdir(parents=True)
        np.savez(run / k / "markers.npz", markers=m)
    (run / "iter2" / "priors.json").write_text(json.dumps({"priors": [
        {"kind": "pose", "start": 2, "end": 4}, {"kind": "foot_on_ground", "start": 0, "end": 5}]}))
    (run / "metrics.json").write_text(json.dumps({"dataset": str(data),
                                                  "iterations": [{"iteration": 0}, {"iteration": 2}]}))
    got = mod.run_figures(run)
    assert got["iteration"] == 2
    pose, other = got["kinds"]["pose_prior"], got["kinds"]["other"]
    assert pose["frames"] == 3 and other["frames"] == 3
    assert pose["initial"]["head"] == pytest.approx(10.0) and pose["last"]["head"] == pytest.approx(17.0)
    assert other["last"]["head"] == pytest.approx(0.0) and other["last"]["pelvis"] == pytest.approx(4.0)
    assert "+7.0" in mod.markdown([got], "pose_prior")
    out = tmp_path / "m.json"
    assert mod.main([str(run), "--out", str(out)]) == 0 and json.loads(out.read_text())["runs"][0]["iteration"] == 2
    assert mod.main([str(tmp_path / "nothing"), "--out", str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()


def test_plot_tracking_error_zooms_and_compares_two_iterations_of_one_run(tmp_path):
    """scripts/plot_tracking.py error: --frames A:B draws only that window (the legend's means are the window's),
    --iteration2 takes run 2's curve from another iteration (here the same run's); a bad window is one error."""
    from types import SimpleNamespace

    from torchtrack.data import save_groundtruth

    mod = _script("plot_tracking")
    T = 40
    data, run = tmp_path / "data", tmp_path / "run"
    data.mkdir()
    run.mkdir()
    save_groundtruth(data, np.zeros((T, 1, 3)), ["pelvis"], np.zeros((T, 1)), ["root_x"],
                     ["walk"] * 20 + ["jog"] * 20, 60.0)
    err = {0: np.arange(T, dtype=float), 3: np.full(T, 5.0)}
    (run / "metrics.json").write_text(json.dumps({"iterations": [
        {"iteration": k, "frames": [0, T], "per_frame_mm": e.tolist(), "mean_mm": float(e.mean()),
         "std_mm": float(e.std()), "max_mm": float(e.max())} for k, e in err.items()]}))
    args = SimpleNamespace(run=str(run), dataset=str(data), run2=str(run), label="initial", label2="last",
                           iteration=0, iteration2=3, frames="10:30", title="t", out=str(tmp_path / "f.png"))
    drawn = mod.plot_error(args)
    assert (tmp_path / "f.png").stat().st_size > 1000
    f, e = drawn["initial"]
    assert f.tolist() == list(range(10, 30)) and e.tolist() == list(range(10, 30))
    f, e = drawn["last"]
    assert f.tolist() == list(range(10, 30)) and (e == 5.0).all()
    args.frames, args.iteration2 = None, None                    # the whole sequence, both curves iteration 0
    drawn = mod.plot_error(args)
    assert len(drawn["last"][0]) == T and drawn["last"][1].tolist() == err[0].tolist()
    from torchtrack.core import InputError
    for bad in ("30:10", "0:41", "a:b"):
        args.frames = bad
        with pytest.raises(InputError, match="--frames"):
            mod.plot_error(args)


def test_hypothesis_gains_script_groups_the_kept_hypotheses_by_gain(tmp_path):
    """scripts/hypothesis_gains.py: from a run's TensorBoard log and metrics.json, per gain bin the kept hypotheses
    and the change of the error they brought; a run without the log is one clear error."""
    from torchtrack.report.tb import TrackingBoard
    from torchtrack.tracking.tracker import FrameInfo, HypothesisChoice

    mod = _script("hypothesis_gains")
    run = tmp_path / "run"
    err = np.full(30, 10.0)
    err[5:10] = 40.0                                            # a kept hypothesis at 5 with a small gain: +30 mm
    err[15:20] = 4.0                                            # one at 15 with a large gain: -6 mm
    board = TrackingBoard(run / "tb" / "iter0")                 # the tags as tracking writes them
    one = torch.ones(1)
    for t in range(1, 30):
        info = FrameInfo(lm_iterations=one, cost=one, initial_cost=one, lines=one, abs_mu_px=one, ms=1.0)
        hyp = {5: (0.002, 0), 10: (0.004, -1), 15: (0.03, 2), 20: (0.0, -1)}.get(t)
        if hyp is not None:                                     # the tracked pose's energy 1000, three hypotheses
            scores = torch.tensor([[1000.0], [1000.0], [1000.0]])
            scores[max(hyp[1], 0), 0] = 1000.0 * (1 + hyp[0])
            info.hypotheses = HypothesisChoice(torch.zeros(1, 3), ("uncrossed", "mirror_left", "mirror_right"),
                                               torch.tensor([1000.0]), scores, torch.tensor([hyp[1]]))
        board.frame(t, info, float(err[t]))
    board.close()
    kinds = ["uncrossed", "mirror_left", "mirror_right"]
    (run / "metrics.json").write_text(json.dumps({"iterations": [{"iteration": 0, "per_frame_mm": err.tolist()}],
                                                  "config": {"track": {"tracker": {"leg_hypotheses": kinds}}}}))
    got = mod.run_figures(run, after=5, bins=[0.0, 1.0])
    assert got["hypothesis_frames"] == 4 and got["kept"] == 2
    assert [r["kept"] for r in got["by_kind"]["uncrossed"]] == [1, 0]          # frame 5
    assert [r["kept"] for r in got["by_kind"]["mirror_right"]] == [0, 1]       # frame 15
    assert [r["kept"] for r in got["by_kind"]["mirror_left"]] == [0, 0]
    small, large = got["table"]
    assert small["kept"] == 1 and small["mean_change_mm"] == pytest.approx(30.0) and small["worse_20mm"] == 1
    assert large["kept"] == 1 and large["mean_change_mm"] == pytest.approx(-6.0) and large["better_20mm"] == 0
    assert "+30.0" in mod.markdown([got])
    out = tmp_path / "g.json"
    assert mod.main([str(run), "--out", str(out), "--bins", "0,1"]) == 0
    assert json.loads(out.read_text())["runs"][0]["kept"] == 2
    (run / "tb").rename(tmp_path / "tb_moved")
    assert mod.main([str(run), "--out", str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()

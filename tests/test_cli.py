"""The console script on bad user input: one line ``torchtrack <cmd>: error: ...`` and exit code 2, checked before
any work and with nothing written; ``track``'s run folder (refused when it holds a run, replaced whole with
--overwrite, put back when the new run fails at once), ``evaluate``'s default iteration, the short-sequence
warning and the top-level help. A tiny rendered data set (2 views of 80 × 60, 4 frames) and hand-made runs."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from scenes import base_pose, make_backgrounds, make_cameras, render_subject
from torchtrack.cli import build_parser, main

W, H, T, FPS = 80, 60, 4, 60.0
# a tracker small enough for 80 × 60 images and a few seconds per run
SMALL = ["--no-progress", "--no-tb", "--set", "region.scales=[2, 1]", "--set", "region.sigmas=[2.0, 1.0]",
         "--set", "colour.bg_band_px=6", "--set", "tracker.correspondence_iters=2", "--set", "region.roi_margin=20"]


def tree(root):
    """{relative path: bytes} of every file under ``root`` (what a command may not change)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def fails(capsys, argv, *words):
    """``torchtrack argv`` exits 2 with one line ``torchtrack <cmd>: error: ...`` holding every one of ``words``."""
    capsys.readouterr()
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"torchtrack {argv[0]}: error: "), err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A data set (cameras.json, images/, init_pose.json, groundtruth.npz) and a run of it like `torchtrack track`
    writes (iterations 0 and 1, hand-made: iteration 0's markers 20 mm off the truth, iteration 1's 5 mm)."""
    from torchtrack.camera import save_cameras
    from torchtrack.data import save_groundtruth, save_init_pose, write_frame_png
    from torchtrack.render import Renderer
    from torchtrack.rig import Rig

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("cli")
    ds = root / "ds"
    rig = Rig.load()
    cams = make_cameras(W, H, n=2)
    bg = make_backgrounds(cams)
    poses = torch.stack([base_pose(rig) + torch.eye(rig.n_params)[0] * 0.02 * t for t in range(T)])
    with Renderer(W, H) as renderer:
        for t in range(T):
            img = render_subject(rig, cams, poses[t], bg, renderer)
            for c, cam in enumerate(cams):
                write_frame_png(ds / "images" / cam.name / f"{t:06d}.png", img[c])
    save_cameras(ds / "cameras.json", cams, FPS)
    save_init_pose(ds / "init_pose.json", poses[0], rig.param_names)
    markers = rig.markers(poses).double()
    save_groundtruth(ds, markers, rig.marker_names, poses, rig.param_names, ["walk"] * T, FPS)

    run = root / "run"
    for k, off in ((0, 0.02), (1, 0.005)):
        d = run / f"iter{k}"
        d.mkdir(parents=True)
        np.savez(d / "poses.npz", pose=poses.double().numpy(), param_names=np.array(rig.param_names),
                 fps=np.float64(FPS), frames=np.arange(T))
        np.savez(d / "markers.npz", markers=markers.numpy() + np.array([off, 0.0, 0.0]),
                 marker_names=np.array(rig.marker_names), frames=np.arange(T))
    rows = [{"iteration": k, "mean_mm": m, "std_mm": 0.0, "max_mm": m, "per_frame_mm": [m] * T, "frames": [0, T]}
            for k, m in ((0, 20.0), (1, 5.0))]
    (run / "metrics.json").write_text(json.dumps({"dataset": str(ds.resolve()), "iterations": rows,
                                                  "timing": {"iterations": [{"iteration": 0}, {"iteration": 1}]}}))
    return root, ds, run


# ---------------------------------------------------------------------------------------------- help
def test_top_level_help_is_a_full_sentence(capsys):
    desc = build_parser().description
    assert desc.endswith(".") and "motion capture" in desc and "Each subcommand lives in" not in desc
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert " ".join(desc.split()) in out


# ---------------------------------------------------------------------------------------------- typed --set
def test_wrongly_typed_set_values_are_refused_before_any_work(data, tmp_path, capsys):
    root, ds, _ = data
    out = tmp_path / "new_run"
    for item, words in (("tracker.update_iters=2.5", ("tracker.update_iters", "an integer", "'2.5'")),
                        ("tracker.velocity=fast", ("tracker.velocity", "a number", "'fast'")),
                        ("region.scales=abc", ("region.scales", "a list of integers", "'abc'")),
                        ("colour.local_bg=maybe", ("colour.local_bg", "true or false", "'maybe'")),
                        ("priors.safeguard.enabled=2", ("safeguard.enabled", "true or false", "'2'")),
                        ("tracker=1", ("tracker", "section"))):
        fails(capsys, ["track", ds, "--out", out, "--set", item], "--set", *words)
    assert not out.exists()
    fails(capsys, ["templates", "build", "--out", tmp_path / "t.json", "--set", "database.units_per_class=abc"],
          "--set", "database.units_per_class", "an integer")
    fails(capsys, ["synth", "--out", tmp_path / "s", "--set", "noise.sigma=loud"], "noise.sigma", "a number")
    assert not (tmp_path / "t.json").exists() and not (tmp_path / "s").exists()


# ---------------------------------------------------------------------------------------------- report, sheet
def test_report_frames_out_of_range_or_malformed(data, capsys):
    _, _, run = data
    before = tree(run)
    fails(capsys, ["report", run, "--frames", "9", "--no-tb"], "--frames", "[9]", "outside 0..3")
    fails(capsys, ["report", run, "--frames", "0,-1", "--no-tb"], "--frames", "[-1]")
    fails(capsys, ["report", run, "--frames", "0,x", "--no-tb"], "--frames", "comma-separated")
    fails(capsys, ["report", run, "--tau", "0", "--no-tb"], "--tau", "positive")
    assert tree(run) == before and not (run / "report").exists()


def test_sheet_frames_scale_and_per_segment(data, tmp_path, capsys):
    _, ds, run = data
    png = tmp_path / "sheet.png"
    fails(capsys, ["sheet", ds, "--out", png, "--frames", "1,4"], "--frames", "[4]", "outside 0..3")
    fails(capsys, ["sheet", ds, "--out", png, "--frames", "-1"], "--frames", "[-1]")
    fails(capsys, ["sheet", ds, "--out", png, "--frames", "a"], "--frames", "comma-separated")
    for scale in ("0", "-0.5", "nan"):
        fails(capsys, ["sheet", ds, "--out", png, "--scale", scale], "--scale", "positive")
    fails(capsys, ["sheet", ds, "--out", png, "--per-segment", "0"], "--per-segment", "at least 1")
    fails(capsys, ["sheet", ds, "--run", run, "--out", png, "--frames", "7"], "--frames", "[7]")
    assert not png.exists() and not (ds / "contact_sheet.png").exists()


# ---------------------------------------------------------------------------------------------- templates, synth
def test_templates_build_units_and_seed(tmp_path, capsys):
    out = tmp_path / "db.json"
    for units in ("0", "-2"):
        fails(capsys, ["templates", "build", "--out", out, "--units", units], "--units", "at least 1")
    fails(capsys, ["templates", "build", "--out", out, "--seed", "-1"], "--seed")
    fails(capsys, ["templates", "build", "--out", out, "--set", "database.units_per_class=0"],
          "database.units_per_class", ">= 1")
    fails(capsys, ["templates", "build", "--out", out, "--set", "database.units_per_action=0"],
          "--set", "database.units_per_action", ">= 1")
    fails(capsys, ["templates", "build", "--out", out, "--set", "database.action_cadence=[1.2, 0.9]"],
          "database.action_cadence", "low <= high")
    fails(capsys, ["templates", "build", "--out", out, "--set", "database.action_contact_height=-0.1"],
          "--set", "database.action_contact_height", "> 0")
    fails(capsys, ["templates", "build", "--out", out, "--set", 'database.actions=["humanoid3d_kick:Q"]'],
          "--set", "database.actions", "must be R or L")
    fails(capsys, ["templates", "build", "--out", out, "--set", 'database.actions=["humanoid3d_nothing"]'],
          "database.actions", "no such clip")
    assert not out.exists()


def test_synth_refuses_an_existing_out(data, tmp_path, capsys):
    _, ds, _ = data
    before = tree(ds)
    fails(capsys, ["synth", "--out", ds, "--no-progress"], "--out", "already exists", "--overwrite")
    assert tree(ds) == before
    other = tmp_path / "notes"
    other.mkdir()
    (other / "a.txt").write_text("mine")
    fails(capsys, ["synth", "--out", other, "--overwrite", "--no-progress"], "--out", "not a data set folder")
    assert (other / "a.txt").read_text() == "mine"
    for flag, value in (("--seed", "-1"), ("--cameras", "0"), ("--noise", "-3")):
        fails(capsys, ["synth", "--out", tmp_path / "new", flag, value], flag)
    assert not (tmp_path / "new").exists()


# ---------------------------------------------------------------------------------------------- classify
def test_classify_says_what_it_expected(data, tmp_path, capsys):
    _, ds, run = data
    out = tmp_path / "cls"
    expected = "expected a ground truth"
    fails(capsys, ["classify", ds / "cameras.json", "--out", out], "cameras.json", "not an .npz file", expected)
    fails(capsys, ["classify", run / "iter1" / "markers.npz", "--out", out], "pose", "missing field", expected)
    fails(capsys, ["classify", run, "--out", out], "a tracking run folder", str(run / "iter1" / "poses.npz"))
    fails(capsys, ["classify", ds / "images", "--out", out], "no groundtruth.npz or poses.npz", expected)
    np.save(tmp_path / "a.npy", np.zeros(3))
    fails(capsys, ["classify", tmp_path / "a.npy", "--out", out], "a.npy", "not an .npz file")
    assert not list(tmp_path.glob("cls*"))
    capsys.readouterr()
    assert main(["classify", str(run / "iter1"), "--out", str(out), "--no-figures"]) == 0     # a run's iteration
    assert json.loads(out.with_suffix(".json").read_text())["n_frames"] == T


# ---------------------------------------------------------------------------------------------- evaluate
def test_evaluate_scores_the_last_iteration_by_default(data, capsys):
    _, ds, run = data
    capsys.readouterr()
    assert main(["evaluate", str(run), str(ds), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["iteration"] == 1 and doc["mean_mm"] == pytest.approx(5.0, abs=1e-3)
    assert main(["evaluate", str(run), str(ds), "--json", "--iteration", "0"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["iteration"] == 0 and doc["mean_mm"] == pytest.approx(20.0, abs=1e-3)
    fails(capsys, ["evaluate", run, ds, "--iteration", "3"], "iter3", "[0, 1]")
    fails(capsys, ["evaluate", ds, ds], "not a tracking run")


# ---------------------------------------------------------------------------------------------- track
def test_short_sequence_warning():
    from torchtrack.commands.track import short_sequence_warning, shortest_template
    from torchtrack.retrieval.database import load_database

    name, columns = shortest_template()
    db = load_database()
    lengths = {t.name: t.expanded()[0].shape[1] for t in db.templates}          # as the classification matches
    assert columns == min(lengths.values()) and lengths[name] == columns
    frames = 2 * columns                                                        # at 60 fps: `columns` at 30 Hz
    assert short_sequence_warning(frames, 60.0) is None
    msg = short_sequence_warning(frames - 2, 60.0)
    assert msg.startswith("warning:") and name in msg and "no prior can fire" in msg and "\n" not in msg
    assert short_sequence_warning(columns - 1, 30.0) is not None and short_sequence_warning(columns, 30.0) is None


def test_track_output_folder_is_checked_before_any_work(data, tmp_path, capsys):
    root, ds, run = data
    before = tree(run)
    fails(capsys, ["track", ds, "--out", run], "--out", "already holds a tracking run", "--overwrite")
    fails(capsys, ["track", ds, "--out", ds], "--out", "data set folder")
    fails(capsys, ["track", ds, "--out", ds / "images" / "run"], "--out", "images/")
    fails(capsys, ["track", ds, "--out", run, "--iterations", "1", "--initial", run, "--overwrite"],
          "--initial", "the --out folder")
    fails(capsys, ["track", ds, "--out", tmp_path / "r", "--iterations", "1", "--initial", ds], "--initial",
          "not a tracking run")
    fails(capsys, ["track", ds, "--out", ds / "cameras.json"], "--out", "not a folder")
    assert tree(run) == before and not (tmp_path / "r").exists() and not (ds / "images" / "run").exists()
    assert not (ds / "iter0").exists() and not (ds / "metrics.json").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["track", str(ds), "--out", str(empty), "--frames", "0:2", "--no-export", *SMALL]) == 0
    assert "warning" not in capsys.readouterr().out                        # no --iterations, no warning
    assert (empty / "iter0" / "poses.npz").is_file()


def test_track_overwrite_replaces_the_whole_run(data, tmp_path, capsys):
    root, ds, run = data
    old = tmp_path / "old"
    shutil.copytree(run, old)
    for extra in ("iter5", "report", "export", "tb/iter5", "final"):
        (old / extra).mkdir(parents=True, exist_ok=True)
    (old / "iter5" / "poses.npz").write_bytes(b"old")
    (old / "sheet_iter5.png").write_bytes(b"old")
    (old / "notes.txt").write_text("mine")
    before = tree(old)

    # a new run that fails before its first pass (a bad tracker setting) puts the old run back
    fails(capsys, ["track", ds, "--out", old, "--overwrite", "--set", "region.inner_contours=bogus", *SMALL],
          "inner_contours")
    assert tree(old) == before and not (old / ".replaced-run").exists()

    capsys.readouterr()
    assert main(["track", str(ds), "--out", str(old), "--overwrite", "--iterations", "1", "--no-export",
                 *SMALL]) == 0
    out = capsys.readouterr().out
    assert sum("no prior can fire" in line for line in out.splitlines()) == 1        # 4 frames: shorter than any MT
    assert sorted(p.name for p in old.iterdir()) == ["final", "iter0", "iter1", "metrics.json", "notes.txt"]
    assert (old / "notes.txt").read_text() == "mine"                                  # not the run's: kept
    with np.load(old / "iter1" / "poses.npz") as z:
        assert z["pose"].shape[0] == T
    assert [r["iteration"] for r in json.loads((old / "metrics.json").read_text())["iterations"]] == [0, 1]

"""The track on the footage (``report.overlay``, ``torchtrack overlay``): a tiny rendered data set (2 cameras, 5
frames of the rig mesh, odd image size) and a run folder holding its true poses; the videos are read back with
``VideoReader`` and the drawing is compared with the rendered outline and the projected markers."""

import argparse
import json
import shutil

import numpy as np
import pytest
import torch
from PIL import Image
from scipy import ndimage

from scenes import base_pose, make_backgrounds, make_cameras, render_subject
from torchtrack.camera import save_cameras
from torchtrack.commands import overlay as overlay_cmd
from torchtrack.core import InputError
from torchtrack.data import load_dataset, save_init_pose, write_frame_png
from torchtrack.data.video import VideoReader
from torchtrack.report.overlay import (CENTRE_COLOUR, LEFT_COLOUR, OUTLINE_COLOUR, RIGHT_COLOUR, TITLE_PX,
                                       bone_side, draw_frame, line_width, marker_side, overlay_sheet,
                                       write_overlay_videos)
from torchtrack.report.sheet import BONES, mesh_outlines
from torchtrack.rig import Rig

W, H, T, FPS = 201, 151, 5, 25          # odd size: the videos are padded to 202 × 152
SIDE = {"left": LEFT_COLOUR, "right": RIGHT_COLOUR, "centre": CENTRE_COLOUR}


def true_poses(rig):
    p = base_pose(rig).repeat(T, 1)
    names = list(rig.param_names)
    for t in range(T):
        p[t, names.index("root_tx")] += 0.04 * t
        p[t, names.index("left_elbow")] += 0.2 * t
        p[t, names.index("right_shoulder_x")] -= 0.15 * t
    return p


def save_run(run, dataset, poses_by_iteration, names=None):
    run.mkdir(parents=True, exist_ok=True)
    for k, pose in poses_by_iteration.items():
        (run / f"iter{k}").mkdir(parents=True)
        np.savez(run / f"iter{k}" / "poses.npz", pose=np.asarray(pose, dtype=np.float64),
                 param_names=np.array(names), fps=np.float64(FPS))
    doc = {} if dataset is None else {"dataset": str(dataset)}
    (run / "metrics.json").write_text(json.dumps(doc))
    return run


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from torchtrack.render import Renderer

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("overlay")
    rig = Rig.load()
    cams = make_cameras(W, H, n=2)
    poses = true_poses(rig)
    bg = make_backgrounds(cams)
    ds_dir = root / "ds"
    save_cameras(ds_dir / "cameras.json", cams, fps=FPS)
    with Renderer(W, H) as renderer:
        for t in range(T):
            images = render_subject(rig, cams, poses[t], bg, renderer)
            for c, cam in enumerate(cams):
                write_frame_png(ds_dir / "images" / cam.name / f"{t:06d}.png", images[c])
    save_init_pose(ds_dir / "init_pose.json", poses[0], rig.param_names)
    shifted = poses.clone()
    shifted[:, list(rig.param_names).index("root_tz")] += 0.15           # 15 cm up: ~8 px in both views
    run = save_run(root / "run", ds_dir, {0: shifted, 1: poses}, rig.param_names)
    ds = load_dataset(ds_dir, param_names=rig.param_names)
    outlines = mesh_outlines(rig, poses, ds.cameras)                              # (T, C, H, W)
    X = rig.markers(poses.float()).double()                                       # (T, 15, 3)
    uv = ds.cameras.project(X).movedim(-2, -3).numpy()                            # (T, C, 15, 2)
    yield dict(root=root, ds_dir=ds_dir, ds=ds, rig=rig, poses=poses, shifted=shifted, run=run,
               outlines=outlines, uv=uv, names=list(rig.marker_names))
    ds.close()


def cmd(*argv):
    p = argparse.ArgumentParser()
    overlay_cmd.add_arguments(p)
    return overlay_cmd.run(p.parse_args([str(a) for a in argv]))


def is_colour(img, colour):
    return (img == np.asarray(colour, dtype=np.uint8)).all(-1)


def yellowish(img):
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 150) & (g > 150) & (b < np.minimum(r, g) - 70)


def segment_distance(shape, segments):
    """(H, W) distance of every pixel centre to the nearest of the segments [(p, q), ...] (points as (u, v))."""
    v, u = np.mgrid[:shape[0], :shape[1]]
    P = np.stack([u, v], -1).astype(float)
    best = np.full(shape, np.inf)
    for p, q in segments:
        p, q = np.asarray(p, float), np.asarray(q, float)
        d = q - p
        s = np.clip(((P - p) @ d) / max(d @ d, 1e-12), 0, 1)
        best = np.minimum(best, np.linalg.norm(P - (p + s[..., None] * d), axis=-1))
    return best


def check_skeleton(out, uv, names, tol):
    """Every pixel of a side's colour lies on that side's bones or joints (within ``tol`` px); ``out`` shows the
    side's colour at most projected markers and bone midpoints."""
    idx = {n: i for i, n in enumerate(names)}
    lw = line_width(W, H)
    for side, colour in SIDE.items():
        segs = [(uv[idx[a]], uv[idx[b]]) for a, b in BONES if bone_side(a, b) == side]
        segs += [(uv[i], uv[i]) for i, n in enumerate(names) if marker_side(n) == side]
        painted = is_colour(out, colour) if tol == 0 else \
            (np.abs(out.astype(int) - np.asarray(colour)).max(-1) < 40)
        assert painted.sum() > 10, side
        d = segment_distance(out.shape[:2], segs)
        assert d[painted].max() <= lw / 2 + lw + 1.0 + tol, side
    near = 1 if tol == 0 else 2                              # look this far around a point (px)

    def shows(p, colour):
        u, v = int(round(p[0])), int(round(p[1]))
        patch = out[max(v - near, 0):v + near + 1, max(u - near, 0):u + near + 1].astype(int)
        return bool((np.abs(patch - np.asarray(colour)).max(-1) < (1 if tol == 0 else 70)).any())

    own = sum(shows(uv[i], SIDE[marker_side(n)]) for i, n in enumerate(names))
    long = [(a, b) for a, b in BONES if np.linalg.norm(uv[idx[a]] - uv[idx[b]]) > 2 * lw + 2]
    mids = sum(shows((uv[idx[a]] + uv[idx[b]]) / 2, SIDE[bone_side(a, b)]) for a, b in long)
    mids += len(BONES) - len(long)
    misses = 1 if tol == 0 else 2                            # where bones cross, one hides the other
    assert own >= len(names) - 1 and mids >= len(BONES) - misses, (own, mids)


def test_draw_frame_outline_is_the_rendered_outline_and_skeleton_on_the_markers(scene):
    ds, names = scene["ds"], scene["names"]
    for t in (0, 3):
        for c in range(2):
            img = ds.image(c, t).numpy()
            outline = scene["outlines"][t, c]
            assert not is_colour(img, OUTLINE_COLOUR).any() and outline.sum() > 100
            bare = draw_frame(img, outline, np.full((15, 2), np.nan), names)     # no markers drawn
            assert np.array_equal(is_colour(bare, OUTLINE_COLOUR), outline)
            assert np.array_equal(bare[~outline], img[~outline])
            out = draw_frame(img, outline, scene["uv"][t, c], names)
            assert out.dtype == np.uint8 and out.shape == img.shape
            yellow = is_colour(out, OUTLINE_COLOUR)
            assert not (yellow & ~outline).any() and yellow.sum() > 0.6 * outline.sum()
            check_skeleton(out, scene["uv"][t, c], names, tol=0)
            assert np.array_equal(img, ds.image(c, t).numpy())                   # the input is not modified
    with pytest.raises(InputError, match="uv_markers"):
        draw_frame(img, outline, np.zeros((14, 2)), names)
    with pytest.raises(InputError, match="outline"):
        draw_frame(img, outline[1:], scene["uv"][0, 0], names)


@pytest.fixture(scope="module")
def command_output(scene):
    assert cmd(scene["run"], "--no-progress") == 0
    return scene["run"] / "overlay" / "iter1"


def test_command_writes_one_video_per_camera(scene, command_output, capsys):
    out = command_output
    assert sorted(p.name for p in out.iterdir()) == ["C1.mp4", "C2.mp4", "sheet.png"]     # no temp files left
    for c, cam in enumerate(scene["ds"].cameras):
        with VideoReader(out / f"{cam.name}.mp4") as v:
            assert (v.n_frames, v.width, v.height) == (T, W + 1, H + 1) and v.fps == pytest.approx(FPS)
            for t in range(T):
                frame = v.read(t)
                assert frame[:, W].mean() < 30 and frame[H].mean() < 30                # the black padding
                frame = frame[:H, :W]
                outline = scene["outlines"][t, c]
                yel = yellowish(frame)
                assert yel.sum() > 0.3 * outline.sum()
                to_outline = ndimage.distance_transform_edt(~outline)
                d = to_outline[yel]
                assert np.median(d) <= 1.0 and (d <= 2).mean() >= 0.9, (np.median(d), (d <= 2).mean())
                covered = ndimage.distance_transform_edt(~yel)[outline] <= 1.5
                assert covered.mean() > 0.7
                check_skeleton(frame, scene["uv"][t, c], scene["names"], tol=2)


def test_sheet_tiles_are_the_drawn_frames(scene, command_output, tmp_path):
    ds, names = scene["ds"], scene["names"]
    sheet = np.asarray(Image.open(command_output / "sheet.png").convert("RGB"))
    alone = overlay_sheet(ds, scene["rig"], scene["poses"], range(T), tmp_path / "sheet.png")
    assert np.array_equal(np.asarray(Image.open(alone).convert("RGB")), sheet)         # = the command's
    assert sheet.shape[1] == 2 * W and sheet.shape[0] > T * (H + TITLE_PX)          # 5 frames = all of them
    for t in range(T):
        for c in range(2):
            y = t * (H + TITLE_PX) + TITLE_PX
            tile = sheet[y:y + H, c * W:(c + 1) * W]
            want = draw_frame(ds.image(c, t).numpy(), scene["outlines"][t, c], scene["uv"][t, c], names)
            assert np.array_equal(tile, want), (t, c)


def test_the_overlay_draws_the_surface_the_run_tracked_with(scene, command_output, tmp_path):
    """A run whose metrics.json records a surface offset is drawn with that surface, not the rig's own."""
    run = save_run(tmp_path / "run", scene["ds_dir"], {1: scene["poses"]}, scene["rig"].param_names)
    doc = json.loads((run / "metrics.json").read_text())
    (run / "metrics.json").write_text(json.dumps({**doc, "surface": {"offset_m": 0.04}}))
    assert cmd(run, "--no-progress") == 0
    sheet = np.asarray(Image.open(run / "overlay" / "iter1" / "sheet.png").convert("RGB"))
    grown = overlay_sheet(scene["ds"], scene["rig"].with_surface_offset(0.04), scene["poses"], range(T),
                          tmp_path / "grown.png")
    assert np.array_equal(np.asarray(Image.open(grown).convert("RGB")), sheet)
    own = np.asarray(Image.open(command_output / "sheet.png").convert("RGB"))
    assert not np.array_equal(own, sheet)


def test_frames_iteration_out_and_a_moved_dataset(scene, tmp_path, capsys):
    moved = save_run(tmp_path / "run", tmp_path / "gone", {0: scene["shifted"], 1: scene["poses"]},
                     scene["rig"].param_names)
    with pytest.raises(InputError, match="not there") as e:
        cmd(moved, "--iteration", "0")
    assert e.value.source == str(moved / "metrics.json") and e.value.field == "dataset"
    out = tmp_path / "out"
    assert cmd(moved, "--iteration", "0", "--frames", "1:4", "--out", out, "--dataset", scene["ds_dir"],
               "--no-progress") == 0
    printed = capsys.readouterr().out
    assert str(out / "C1.mp4") in printed and str(out / "sheet.png") in printed
    rig, ds = scene["rig"], scene["ds"]
    shifted = mesh_outlines(rig, scene["shifted"][1:4], ds.cameras)
    with VideoReader(out / "C2.mp4") as v:
        assert v.n_frames == 3
        for i in range(3):                                   # video frame i = data set frame 1 + i, iteration 0
            yel = yellowish(v.read(i)[:H, :W])
            d_iter0 = ndimage.distance_transform_edt(~shifted[i, 1])[yel]
            d_iter1 = ndimage.distance_transform_edt(~scene["outlines"][1 + i, 1])[yel]
            assert (d_iter0 <= 2).mean() > 0.9 and (d_iter1 <= 2).mean() < 0.75     # not the outline of iteration 1
            frame = v.read(i)[:H, :W].astype(int)
            diffs = [np.abs(frame - ds.image(1, t).numpy()).mean() for t in range(T)]
            assert int(np.argmin(diffs)) == 1 + i


def expect(source, field, message, *argv):
    with pytest.raises(InputError) as e:
        cmd(*argv)
    assert e.value.source == str(source) and e.value.field == field and message in str(e.value), str(e.value)


def test_command_errors(scene, tmp_path):
    rig, ds_dir, poses = scene["rig"], scene["ds_dir"], scene["poses"]
    names = rig.param_names
    expect(tmp_path / "nope", None, "not found", tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    expect(tmp_path / "empty" / "metrics.json", None, "file not found", tmp_path / "empty")
    empty = save_run(tmp_path / "noiter", ds_dir, {})
    expect(empty, None, "not a tracking run", empty)
    run = scene["run"]
    expect(run / "iter7" / "poses.npz", None, "iterations with poses: [0, 1]", run, "--iteration", 7)
    expect("--frames", "3:9", "need 0 <= A < B <= 5", run, "--frames", "3:9")
    nodata = save_run(tmp_path / "nodata", None, {0: poses}, names)
    expect(nodata / "metrics.json", "dataset", "missing", nodata)
    short = save_run(tmp_path / "short", ds_dir, {0: poses[:3]}, names)
    expect(short / "iter0" / "poses.npz", "pose", "--frames 0:5 needs 5", short, "--frames", "0:5")
    long = save_run(tmp_path / "long", ds_dir, {0: torch.cat([poses, poses])}, names)
    expect(long / "iter0" / "poses.npz", "pose", "not a run of this data set", long)
    other = save_run(tmp_path / "other", ds_dir, {0: poses}, ["x"] * len(names))
    expect(other / "iter0" / "poses.npz", "param_names", "do not match", other)
    assert not any((tmp_path / d / "overlay").exists() for d in ("short", "long", "other"))


def test_a_failed_write_leaves_no_file(scene, tmp_path):
    broken = tmp_path / "ds"
    shutil.copytree(scene["ds_dir"], broken)
    png = broken / "images" / "C2" / "000003.png"
    png.write_bytes(png.read_bytes()[:60])                   # the header survives, the image data does not
    out = tmp_path / "out"
    with load_dataset(broken, param_names=scene["rig"].param_names) as ds:
        with pytest.raises(InputError, match="000003.png"):
            write_overlay_videos(ds, scene["rig"], scene["poses"], out, FPS, progress=False)
        with pytest.raises(InputError, match="frames"):
            write_overlay_videos(ds, scene["rig"], scene["poses"], out, FPS, frames=[0, 5], progress=False)
    assert list(out.iterdir()) == []


def test_report_of_a_run_without_ground_truth(scene, tmp_path):
    """``torchtrack report`` on a run whose data set has no ground truth prints no error table and writes what it
    can: Fig. 9 of the first and last iteration, the confidence curve and the tracked mesh drawn over every view
    (the overlay sheet, equal to ``overlay_sheet``'s drawing)."""
    from torchtrack.commands import report as report_cmd

    run = save_run(tmp_path / "run", scene["ds_dir"], {0: scene["shifted"], 1: scene["poses"]},
                   list(scene["rig"].param_names))
    conf = [{"iteration": k, "per_frame": [1.0, 0.9, 0.5, 0.4, 0.45], "mean": 0.65, "min": 0.4, "threshold": 0.8,
             "min_frames": 3, "lost": [{"frames": [2, 4], "min_confidence": 0.4, "weakest_links": ["root"]}],
             "lost_frames": 3, "lost_share": 0.6} for k in (0, 1)]
    (run / "metrics.json").write_text(json.dumps({"dataset": str(scene["ds_dir"]), "iterations": [],
                                                  "timing": {"iterations": [{"iteration": 0}, {"iteration": 1}]},
                                                  "confidence": conf}))
    p = argparse.ArgumentParser()
    report_cmd.add_arguments(p)
    assert report_cmd.run(p.parse_args([str(run), "--no-tb", "--frames", "0,4"])) == 0
    out = run / "report"
    assert (out / "fig9_iter0.png").is_file() and (out / "fig9_iter1.png").is_file()
    assert not (out / "fig11_error_per_frame.png").exists()               # no ground truth: no error curve
    assert Image.open(out / "confidence_per_frame.png").size[0] > 500        # but the confidence curve
    sheet = np.asarray(Image.open(out / "overlay_sheet_iter1.png").convert("RGB"))
    ref = overlay_sheet(scene["ds"], scene["rig"], scene["poses"], [0, 4], tmp_path / "ref.png")
    assert np.array_equal(sheet, np.asarray(Image.open(ref).convert("RGB")))

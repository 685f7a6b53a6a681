"""A user's recording folder (torchtrack.data.recording) on the Pose2Sim demo: opening, the working cameras and
images, the up axis, and every bad input as one InputError that leaves nothing written (torchtrack.initialise).

Bad inputs are built by copying only the needed parts of the demo into tmp_path and breaking one thing."""

import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchtrack.camera import Camera
from torchtrack.camera.calibration import load_calibration
from torchtrack.core import InputError, load_config
from torchtrack.data.recording import (Recording, is_recording, load_recording, open_source, up_rotation,
                                       working_size)
from torchtrack.initialise import initialise
from torchtrack.rig import Rig
from inputs import remux

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "examples" / "pose2sim_demo"
CAMS = ["cam01", "cam02", "cam03", "cam04"]
NAMES = ["int_cam01_img", "int_cam02_img", "int_cam03_img", "int_cam04_img"]
SCALE = 0.25          # explicit working scale for most tests: 272×480 working images, fast


@pytest.fixture(scope="module")
def param_names():
    return Rig.load().param_names


def quiet(*_):
    pass


def copy_recording(root: Path, videos=CAMS, pose=True, calibration=True) -> Path:
    """The parts of the demo a test needs, as real copies (never links: tests overwrite files)."""
    (root / "videos").mkdir(parents=True)
    for c in videos:
        shutil.copyfile(DEMO / "videos" / f"{c}.mp4", root / "videos" / f"{c}.mp4")
    if calibration:
        shutil.copytree(DEMO / "calibration", root / "calibration")
    if pose:
        shutil.copytree(DEMO / "pose", root / "pose")
    return root


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    """A copy of the demo recording with its init_pose.json and body.json (``torchtrack init``, without the
    thickness fit to keep it quick): a clone has neither, ``init`` or ``track`` writes them."""
    root = copy_recording(tmp_path_factory.mktemp("demo"))
    initialise(root, recording_cfg(fit_thickness=False), log=quiet)
    return root


def write_init_pose(root: Path, param_names, floor=None) -> torch.Tensor:
    """A simple init_pose.json: the bundled rig's zero pose at x = 0, y = 0, z = 1."""
    pose = torch.zeros(len(param_names))
    pose[2] = 1.0
    doc = {"param_names": list(param_names), "pose": pose.tolist()}
    if floor is not None:
        doc["floor_height"] = floor
    (root / "init_pose.json").write_text(json.dumps(doc))
    return pose


def recording_cfg(**over) -> dict:
    cfg = load_config(None, "recording.toml")
    cfg["recording"].update(over)
    return cfg


def check_error(e: InputError, source, field, words):
    msg = str(e)
    assert e.source == str(source) and str(source) in msg, msg
    assert e.field == field and (field is None or field in msg), msg
    for w in words:
        assert w in e.problem, msg


def assert_init_fails(root: Path, source, field, *words, cfg=None):
    """``initialise`` raises one InputError naming ``source`` and ``field`` and writes nothing."""
    before = sorted(p.name for p in root.iterdir())
    with pytest.raises(InputError) as ei:
        initialise(root, cfg or recording_cfg(), log=quiet)
    check_error(ei.value, source, field, words)
    assert not (root / "init_pose.json").exists() and not (root / "body.json").exists()
    assert sorted(p.name for p in root.iterdir()) == before            # no temporary files either
    return ei.value


def assert_open_fails(root: Path, source, field, *words, up_axis="z"):
    with pytest.raises(InputError) as ei:
        open_source(root, up_axis, log=quiet)
    check_error(ei.value, source, field, words)
    return ei.value


# ------------------------------------------------------------------------------------------- opening the demo
def test_demo_is_a_recording(tmp_path):
    assert is_recording(DEMO)
    assert not is_recording(tmp_path)
    (tmp_path / "calibration").mkdir()
    assert not is_recording(tmp_path)                                # no videos/ or images/
    (tmp_path / "images").mkdir()
    assert is_recording(tmp_path)
    (tmp_path / "cameras.json").write_text("{}")                    # a torchtrack data set, not a recording
    assert not is_recording(tmp_path)


def test_open_the_demo():
    lines = []
    with open_source(DEMO, log=lines.append) as src:
        assert [c.name for c in src.cameras] == NAMES
        assert [r.path for r in src.readers] == [DEMO / "videos" / f"{c}.mp4" for c in CAMS]
        assert src.matching.startswith("by name") and all(f"{c} <- int_{c}_img" in src.matching for c in CAMS)
        assert any("cameras matched by name" in line for line in lines)
        assert (src.n_frames, src.fps) == (100, 60.0)
        assert src.keypoint_dirs == [DEMO / "pose" / f"{c}_json" for c in CAMS]
        assert np.array_equal(src.world_from_internal, np.eye(3))
        # cam01/02 are 1080 wide, calibrated at 1088 (within the 2 % size tolerance): the frame size is the video's
        assert [(c.width, c.height) for c in src.cameras] == [(1080, 1920), (1080, 1920), (1088, 1920), (1088, 1920)]
        assert sum("note: cam0" in line for line in lines) == 2
        cal = load_calibration(DEMO / "calibration" / "Calib.toml")
        for a, b in zip(src.cameras, cal):
            assert torch.equal(a.K, b.K) and torch.equal(a.R, b.R) and torch.equal(a.t, b.t)
    with pytest.raises(ValueError):                                 # the context closed the readers
        src.readers[0].read(0)


def test_load_the_demo_recording(param_names, demo):
    """The demo after ``init`` (its init_pose.json and body.json): frames (C, H, W, 3) uint8 at the working scale,
    pinhole working cameras that project like the undistorted original cameras."""
    with load_recording(demo, {"working_scale": SCALE}, param_names, log=quiet) as rec:
        assert isinstance(rec, Recording) and len(rec) == rec.n_frames == 100 and rec.fps == 60.0
        assert rec.scale == SCALE and rec.body_path == demo / "body.json"
        assert rec.floor_height == pytest.approx(json.loads((demo / "init_pose.json").read_text())["floor_height"])
        W, H = working_size(rec.source.cameras, SCALE)
        assert (W, H) == (272, 480) == rec.cameras.image_size
        frames = rec.frames(0)
        assert frames.shape == (4, H, W, 3) and frames.dtype == torch.uint8
        assert frames.float().std() > 20                            # an image, not a constant
        assert torch.equal(rec.image(2, 0), frames[2])
        assert not torch.equal(rec.frames(50), frames)              # the subject moves
        assert rec.original(0, 0).shape == (1920, 1080, 3)
        g = torch.Generator().manual_seed(0)
        X = (torch.rand(300, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([1.5, 1.5, 2.0],
                                                                                         dtype=torch.float64)
        X = X + torch.tensor([-1.4, 0.0, 1.0], dtype=torch.float64)  # around the subject
        for c, (work, cam) in enumerate(zip(rec.cameras, rec.source.cameras)):
            assert isinstance(work, Camera) and (work.width, work.height) == (W, H)
            uv, depth = work.project(X)
            assert (depth > 0).all()
            ref = cam.undistort_pixels(cam.project(X), SCALE)
            assert (uv - ref).abs().max() < 1e-6, c
        assert "Recording(" in repr(rec)
    with pytest.raises(IndexError):
        rec._check_index(0, 100)


def test_working_images_equal_an_opencv_computation(param_names, demo):
    """The working image of each camera against OpenCV: (a) the same steps — an area reduction by the integer
    factor k = ⌊1/scale⌋ (cv2.resize INTER_AREA), then the undistortion map of cv2.initUndistortRectifyMap into
    the working pinhole camera, shifted into the reduced frame, applied by cv2.remap — equal up to rounding (≤ 1
    grey level); (b) the other order — cv2.remap undistorting the full-resolution frame, then cv2.resize — differs
    only by the resampling (measured: mean 0.8–1.6 grey levels, sub-pixel shift < 0.1 px)."""
    for scale in (SCALE, 0.3):                                       # k = 4 and 3 (0.3 is not 1/k)
        with load_recording(demo, {"working_scale": scale}, param_names, log=quiet) as rec:
            W, H = rec.cameras.image_size
            k = int(np.floor(1 / scale + 1e-9))
            frames = rec.frames(7).numpy()
            for c, cam in enumerate(rec.source.cameras):
                orig = rec.original(c, 7)
                h, w = orig.shape[:2]
                K, dist, Kw = cam.K.numpy(), cam.dist.numpy(), cam.pinhole_K(scale).numpy()
                small = cv2.resize(orig[:h // k * k, :w // k * k], (w // k, h // k), interpolation=cv2.INTER_AREA)
                mx, my = cv2.initUndistortRectifyMap(K, dist, None, Kw, (W, H), cv2.CV_32FC1)
                a = cv2.remap(small, (mx + 0.5) / k - 0.5, (my + 0.5) / k - 0.5, cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
                d = np.abs(a.astype(int) - frames[c].astype(int))
                assert d.max() <= 1 and d.mean() < 0.25, (scale, c, d.max(), d.mean())
                if scale != SCALE:
                    continue
                fx, fy = cv2.initUndistortRectifyMap(K, dist, None, K, (round(W / scale), round(H / scale)),
                                                     cv2.CV_32FC1)
                full = cv2.remap(orig, fx, fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                b = cv2.resize(full, (W, H), interpolation=cv2.INTER_AREA).astype(np.float64).mean(-1)
                g = frames[c].astype(np.float64).mean(-1)
                (dx, dy), _ = cv2.phaseCorrelate(b[20:-20, 20:-20], g[20:-20, 20:-20])
                assert abs(dx) < 0.15 and abs(dy) < 0.15, (c, dx, dy)
                assert np.abs(b - g)[4:-4, 4:-4].mean() < 3.0, c


def test_auto_working_scale(tmp_path, param_names):
    """working_scale = 0: the subject (the rig at the first pose) is target_subject_px tall in the working images."""
    root = copy_recording(tmp_path / "rec", pose=False)
    write_init_pose(root, param_names, floor=0.02)
    lines = []
    with load_recording(root, {"working_scale": 0.0, "target_subject_px": 215.0}, param_names, log=lines.append) \
            as rec:
        assert rec.body_path is None and rec.floor_height == pytest.approx(0.02)
        from torchtrack.data.recording import subject_height_px
        heights = subject_height_px(Rig.load(), rec.init_pose, rec.source.cameras)
        assert rec.scale == pytest.approx(215.0 / float(np.median(heights)))
        assert 0.1 < rec.scale < 1.0 and any("working scale" in line for line in lines)
        # the working cameras see the subject that tall
        V = Rig.load().mesh_vertices(rec.init_pose[None].double())[0]
        tall = [float(cam.project(V)[0][:, 1].max() - cam.project(V)[0][:, 1].min()) for cam in rec.cameras]
        assert float(np.median(tall)) == pytest.approx(215.0, rel=0.02)
    # a floor height in the configuration overrides the one of init_pose.json
    with load_recording(root, {"working_scale": SCALE, "floor_height": -0.05}, param_names, log=quiet) as rec:
        assert rec.floor_height == -0.05


# ------------------------------------------------------------------------------------------- the up axis
@pytest.mark.parametrize("axis,up", [("z", [0, 0, 1]), ("+z", [0, 0, 1]), ("-z", [0, 0, -1]), ("y", [0, 1, 0]),
                                     ("-y", [0, -1, 0]), ("x", [1, 0, 0]), ("-x", [-1, 0, 0]), (" Y ", [0, 1, 0])])
def test_up_rotation(axis, up):
    """Q is a rotation (X_int = Q·X_world) taking the calibration's up axis to +z."""
    Q = up_rotation(axis)
    assert Q.shape == (3, 3)
    assert np.abs(Q @ Q.T - np.eye(3)).max() < 1e-12 and abs(np.linalg.det(Q) - 1) < 1e-12
    assert np.allclose(Q @ np.array(up, dtype=float), [0.0, 0.0, 1.0]), (axis, Q)
    if axis.strip() in ("z", "+z"):
        assert np.array_equal(Q, np.eye(3))


def test_up_rotation_y_maps_y_to_z():
    Q = up_rotation("y")
    assert np.allclose(Q @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    assert np.allclose(Q @ [0.0, -1.0, 0.0], [0.0, 0.0, -1.0])


@pytest.mark.parametrize("axis", ["w", "", "zz", "up"])
def test_bad_up_axis(axis):
    with pytest.raises(InputError) as ei:
        up_rotation(axis)
    check_error(ei.value, "configs/recording.toml", "recording.up_axis", [repr(axis)])


def test_y_up_calibration_frame(param_names, demo):
    """recording.up_axis = "y": the tracker works in a frame Q·X (its +z the calibration's +y); its cameras see
    Q·X where the calibration's see X, and world_from_internal (written with the markers) maps back."""
    Q = up_rotation("y")
    g = torch.Generator().manual_seed(1)
    X = torch.rand(50, 3, generator=g, dtype=torch.float64) + torch.tensor([-1.9, -0.5, 0.5], dtype=torch.float64)
    X_int = X @ torch.from_numpy(Q).T
    cal = load_calibration(DEMO / "calibration" / "Calib.toml")
    with open_source(DEMO, "y", log=quiet) as src:
        assert np.allclose(src.world_from_internal, Q.T)
        for a, b in zip(src.cameras, cal):
            assert (a.project(X_int) - b.project(X)).abs().max() < 1e-9
            assert torch.allclose(a.center, torch.from_numpy(Q) @ b.center, atol=1e-12)
    with load_recording(demo, {"working_scale": SCALE, "up_axis": "y"}, param_names, log=quiet) as rec:
        W = rec.world_from_internal
        assert np.allclose(W, Q.T) and np.allclose(W @ Q, np.eye(3))
        markers = X_int.numpy()[None]                                 # (T, 15, 3) in the tracker's frame ...
        assert np.allclose(markers @ W.T, X.numpy()[None])            # ... written as save_pass writes them
        for work, b in zip(rec.cameras, cal):
            uv, _ = work.project(X_int)
            assert (uv - b.undistort_pixels(b.project(X), SCALE)).abs().max() < 1e-6


# ------------------------------------------------------------------------------------------- bad inputs
def test_no_calibration(tmp_path):
    root = copy_recording(tmp_path / "rec", videos=["cam01"], pose=False)
    (root / "calibration" / "Calib.toml").unlink()
    assert_init_fails(root, root / "calibration", None, "no calibration", ".toml", "intri.yml")
    shutil.rmtree(root / "calibration")
    assert not is_recording(root)
    assert_open_fails(root, root / "calibration", None, "no calibration")
    assert_open_fails(tmp_path / "nowhere", tmp_path / "nowhere", None, "not found")


def test_two_calibration_files(tmp_path):
    root = copy_recording(tmp_path / "rec", videos=["cam01"], pose=False)
    shutil.copyfile(root / "calibration" / "Calib.toml", root / "calibration" / "Calib_old.toml")
    assert_init_fails(root, root / "calibration", None, "several calibration files", "Calib.toml",
                      "Calib_old.toml")


def test_camera_without_video(tmp_path):
    root = copy_recording(tmp_path / "rec", videos=CAMS[:3])          # cam04's video deleted
    assert_init_fails(root, root / "calibration" / "Calib.toml", "cameras", "int_cam04_img", "['cam01', 'cam02', "
                                                                                              "'cam03']")


def test_video_without_calibration(tmp_path):
    root = copy_recording(tmp_path / "rec")
    shutil.copyfile(root / "videos" / "cam01.mp4", root / "videos" / "cam05.mp4")
    assert_init_fails(root, root / "calibration" / "Calib.toml", "cameras", "cam05")


def test_video_that_cannot_be_decoded(tmp_path):
    root = copy_recording(tmp_path / "rec")
    (root / "videos" / "cam02.mp4").write_text("not a video, just text\n" * 50)
    assert_init_fails(root, root / "videos" / "cam02.mp4", None, "not a readable video")


def test_videos_of_different_lengths(tmp_path, param_names):
    root = copy_recording(tmp_path / "rec", pose=False)
    remux(DEMO / "videos" / "cam03.mp4", root / "videos" / "cam03.mp4", n_frames=50)
    assert_init_fails(root, root / "videos" / "cam03.mp4", "frame count", "50 frames", "100")
    write_init_pose(root, param_names)                                 # load_recording says the same
    with pytest.raises(InputError) as ei:
        load_recording(root, {"working_scale": SCALE}, param_names, log=quiet)
    check_error(ei.value, root / "videos" / "cam03.mp4", "frame count", ["50 frames"])


def test_videos_of_different_frame_rates(tmp_path):
    root = copy_recording(tmp_path / "rec", pose=False)
    remux(DEMO / "videos" / "cam03.mp4", root / "videos" / "cam03.mp4", slow_down=2)
    assert_init_fails(root, root / "videos" / "cam03.mp4", "fps", "30 fps", "60 fps")


def test_calibration_size_far_from_the_video(tmp_path):
    root = copy_recording(tmp_path / "rec", pose=False)
    toml = root / "calibration" / "Calib.toml"
    text = toml.read_text()
    doc = tomllib.loads(text)
    assert doc["int_cam02_img"]["size"] == [1088.0, 1920.0]
    head, _, tail = text.partition("[int_cam02_img]")
    toml.write_text(head + "[int_cam02_img]" + tail.replace("size = [ 1088.0, 1920.0]", "size = [ 1440.0, 1920.0]",
                                                            1))
    assert tomllib.loads(toml.read_text())["int_cam02_img"]["size"] == [1440.0, 1920.0]
    assert_init_fails(root, root / "videos" / "cam02.mp4", "size", "1080×1920", "1440×1920")


def test_non_positive_focal_length(tmp_path):
    root = copy_recording(tmp_path / "rec", videos=["cam01"], pose=False)
    toml = root / "calibration" / "Calib.toml"
    doc = tomllib.loads(toml.read_text())
    fx = doc["int_cam03_img"]["matrix"][0][0]
    text = toml.read_text()
    assert text.count(repr(fx)) == 1
    toml.write_text(text.replace(repr(fx), repr(-fx)))
    assert_init_fails(root, toml, "int_cam03_img.matrix", "focal lengths must be positive")


def test_rotation_that_is_not_a_rotation(tmp_path):
    """A Rodrigues vector is always a rotation; an EasyMocap extri.yml gives matrices. The reader's checks are in
    tests/test_calibration.py (test_easymocap_bad_value, test_easymocap_rot_only_must_be_a_rotation); here only
    that a recording with such a calibration fails as one InputError before anything is written."""
    root = copy_recording(tmp_path / "rec", pose=False)
    cams = load_calibration(DEMO / "calibration" / "Calib.toml")
    (root / "calibration" / "Calib.toml").unlink()
    intri = cv2.FileStorage(str(root / "calibration" / "intri.yml"), cv2.FILE_STORAGE_WRITE)
    extri = cv2.FileStorage(str(root / "calibration" / "extri.yml"), cv2.FILE_STORAGE_WRITE)
    intri.write("names", CAMS)
    extri.write("names", CAMS)
    for name, cam in zip(CAMS, cams):
        intri.write(f"K_{name}", cam.K.numpy())
        intri.write(f"dist_{name}", cam.dist.numpy()[None])
        R = cam.R.numpy() * (1.05 if name == "cam02" else 1.0)       # cam02: scaled, not orthonormal
        extri.write(f"Rot_{name}", R)
        extri.write(f"T_{name}", cam.t.numpy()[:, None])
    intri.release()
    extri.release()
    assert_init_fails(root, root / "calibration" / "extri.yml", "Rot_cam02", "not a rotation")


# ---------------------------------------------------------------------------------- bad keypoints (init)
def test_keypoint_file_malformed(tmp_path):
    root = copy_recording(tmp_path / "rec")
    bad = root / "pose" / "cam03_json" / "cam03_000004.json"
    bad.write_text('{"version": 1.3, "people": [{"pose_keypoints_2d": [1.0, 2.0')
    assert_init_fails(root, bad, None, "not JSON")


def test_no_person_at_frame_0_in_any_view(tmp_path):
    root = copy_recording(tmp_path / "rec")
    for c in CAMS:
        (root / "pose" / f"{c}_json" / f"{c}_000000.json").write_text('{"version": 1.3, "people": []}')
    assert_init_fails(root, root / "pose" / "cam01_json" / "cam01_000000.json", "people[].pose_keypoints_2d",
                      "seen in 0 view(s)", "at least 2")


def test_no_person_in_any_file(tmp_path):
    root = copy_recording(tmp_path / "rec")
    for f in (root / "pose").glob("*/*.json"):
        f.write_text('{"people": []}')
    assert_init_fails(root, root / "pose", None, "no person detected")


def test_missing_pose_folder(tmp_path):
    root = copy_recording(tmp_path / "rec")
    shutil.rmtree(root / "pose" / "cam03_json")
    assert_init_fails(root, root / "pose", None, "no keypoints for camera(s) ['int_cam03_img']")
    shutil.rmtree(root / "pose")
    assert_init_fails(root, root / "pose", None, "no keypoints for camera(s)", "int_cam01_img", "int_cam04_img")


def test_keypoints_in_only_one_view(tmp_path):
    root = copy_recording(tmp_path / "rec")
    for c in CAMS[1:]:                                                # only cam01 sees the subject
        for f in (root / "pose" / f"{c}_json").glob("*.json"):
            f.write_text('{"people": []}')
    assert_init_fails(root, root / "pose" / "cam01_json" / "cam01_000000.json", "people[].pose_keypoints_2d",
                      "seen in 1 view(s)", "at least 2")


def test_keypoint_count_of_no_known_set(tmp_path):
    root = copy_recording(tmp_path / "rec")
    bad = root / "pose" / "cam02_json" / "cam02_000000.json"
    bad.write_text(json.dumps({"people": [{"pose_keypoints_2d": [100.0, 200.0, 0.9] * 18}]}))
    assert_init_fails(root, bad, "people[].pose_keypoints_2d", "18 keypoints")


@pytest.mark.parametrize("section,key,value", [
    ("init", "sigma_px", 0.0), ("init", "smooth_rad", 0.0), ("init", "body_sigma", -1.0),
    ("init", "min_conf", 1.5), ("init", "loss", "square"), ("init", "iterations", [15, 30]),
    ("init", "fit_body", "yes"), ("recording", "init_frames", 0), ("recording", "min_views", 1),
    ("recording", "up_axis", "w"), ("recording", "keypoint_set", "openpose"), ("recording", "fit_thickness", "no"),
])
def test_bad_configuration(tmp_path, section, key, value):
    """A bad value of configs/recording.toml is one InputError naming the key, before anything is fitted."""
    root = copy_recording(tmp_path / "rec")
    cfg = load_config(None, "recording.toml")
    cfg[section][key] = value
    assert_init_fails(root, "configs/recording.toml", f"{section}.{key}", cfg=cfg)


def test_load_recording_needs_init_pose(tmp_path, param_names):
    root = copy_recording(tmp_path / "rec", videos=CAMS, pose=False)
    with pytest.raises(InputError) as ei:
        load_recording(root, {"working_scale": SCALE}, param_names, log=quiet)
    check_error(ei.value, root / "init_pose.json", None, ["torchtrack init"])
    write_init_pose(root, param_names)
    with pytest.raises(InputError) as ei:
        load_recording(root, {"working_scale": SCALE, "floor_height": "low"}, param_names, log=quiet)
    check_error(ei.value, "configs/recording.toml", "recording.floor_height", ["'low'"])
    with pytest.raises(InputError) as ei:
        load_recording(root, {"working_scale": SCALE}, param_names[:-1], log=quiet)
    check_error(ei.value, root / "init_pose.json", "param_names", ["do not match"])
    for key, value in (("working_scale", "half"), ("working_scale", -0.5), ("working_scale", float("nan")),
                       ("target_subject_px", 0.0), ("floor_height", float("inf")), ("up_axis", 2)):
        cfg = {"working_scale": 0.0, key: value}
        with pytest.raises(InputError) as ei:
            load_recording(root, cfg, param_names, log=quiet)
        check_error(ei.value, "configs/recording.toml", f"recording.{key}", [repr(value)])
    doc = json.loads((root / "init_pose.json").read_text())
    doc["floor_height"] = "ground"
    (root / "init_pose.json").write_text(json.dumps(doc))
    with pytest.raises(InputError) as ei:
        load_recording(root, {"working_scale": SCALE}, param_names, log=quiet)
    check_error(ei.value, root / "init_pose.json", "floor_height", ["'ground'"])


def test_image_folders_need_a_frame_rate(tmp_path):
    """images/<camera>/ instead of videos: the frame rate comes from the configuration."""
    root = tmp_path / "rec"
    shutil.copytree(DEMO / "calibration", root / "calibration")
    for c in CAMS:
        (root / "images" / c).mkdir(parents=True)
        for t in range(2):
            cv2.imwrite(str(root / "images" / c / f"{t:06d}.png"), np.zeros((1920 // 8, 1088 // 8, 3), np.uint8))
    assert is_recording(root)
    assert_open_fails(root, root / "images" / "cam01", "fps", "give fps")
    with pytest.raises(InputError) as ei:                             # with a rate: the frames' size is wrong
        open_source(root, fps=30.0, log=quiet)
    check_error(ei.value, root / "images" / "cam01", "size", ["136×240", "1088×1920"])


# ------------------------------------------------------------------------------------------- track runs init
def test_track_runs_init_first(tmp_path):
    """``torchtrack track REC`` on a recording without init_pose.json fits it first, then tracks (--frames 0:2;
    about 9 s in all without the limb-thickness fit, which tests/test_bodyfit.py's init test runs)."""
    root = copy_recording(tmp_path / "rec")
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-m", "torchtrack.cli", "track", str(root), "--out", str(run),
                          "--frames", "0:2", "--no-progress", "--no-tb", "--set", "recording.fit_thickness=false"], capture_output=True, text=True, env=env,
                         cwd=tmp_path, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "has no init_pose.json: fitting" in out.stdout
    assert (root / "init_pose.json").is_file() and (root / "body.json").is_file()
    with np.load(run / "iter0" / "markers.npz") as m:
        assert m["markers"].shape[1:] == (15, 3) and np.isfinite(m["markers"]).all()
    with np.load(run / "iter0" / "poses.npz") as p:
        assert np.allclose(p["pose"][0], json.loads((root / "init_pose.json").read_text())["pose"], atol=1e-5)


def test_keypoint_modality_of_a_recording(param_names, demo):
    """``[recording] keypoint_weight`` > 0 gives a keypoint modality at the frames with keypoint files (0–9 in the
    demo) in the working images' pixels, none at the others; weight 0 (the default) gives none at all."""
    from torchtrack.pipeline import keypoint_modalities
    from torchtrack.tracking.modalities.keypoints import KeypointModality

    rig = Rig.load(demo / "body.json")
    with load_recording(demo, {"working_scale": SCALE}, param_names, log=quiet) as rec:
        assert keypoint_modalities(rec, {}) is None
        at = keypoint_modalities(rec, {"keypoint_weight": 2.0})
        mods = at(0, rig)
        assert len(mods) == 1 and isinstance(mods[0], KeypointModality) and mods[0].weight == 2.0
        assert at(50, rig) == []
        # the fitted first pose projects onto its keypoints within a few working pixels
        pose = torch.tensor(json.loads((demo / "init_pose.json").read_text())["pose"], dtype=torch.float64)
        err = mods[0].reprojection_px(pose[None])
        assert torch.nanmedian(err) < 6.0 * SCALE * 4

"""Calibration readers (Pose2Sim TOML, EasyMocap YAML) on the real calibration of the Pose2Sim demo, and
camera ↔ video matching."""

import json
import math
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchtrack.camera import Camera
from torchtrack.camera.calibration import (CalibratedCamera, load_calibration, match_cameras,
                                           read_easymocap_calibration, read_toml_calibration, rodrigues)
from torchtrack.camera.distortion import remap_bilinear, undistort_pixels
from torchtrack.core import InputError

DEMO_TOML = Path(__file__).resolve().parents[1] / "examples" / "pose2sim_demo" / "calibration" / "Calib.toml"
NAMES = ["int_cam01_img", "int_cam02_img", "int_cam03_img", "int_cam04_img"]
VIDEOS = ["cam01", "cam02", "cam03", "cam04"]


def demo_doc() -> dict:
    return tomllib.loads(DEMO_TOML.read_text())


def points_in_front(n=400, seed=0):
    """(n, 3) float64 world points in the capture volume (around the force platform, z up)."""
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * 2.0 + torch.tensor([0.0, 0.0, 1.0],
                                                                                          dtype=torch.float64)


def assert_input_error(fn, source, field, match=None):
    with pytest.raises(InputError) as e:
        fn()
    msg = str(e.value)
    if source is None:
        assert e.value.source is None, msg
    else:
        assert e.value.source == str(source) and str(source) in msg, msg
    assert e.value.field == field and (field is None or field in msg), msg
    if match:
        assert match in msg, msg
    return msg


# ---------------------------------------------------------------------------------------------- TOML
def test_toml_reader_on_the_demo():
    cams = load_calibration(DEMO_TOML)
    doc = demo_doc()
    assert [c.name for c in cams] == NAMES
    for cam, key in zip(cams, NAMES):
        t = doc[key]
        assert isinstance(cam, CalibratedCamera) and cam.source == str(DEMO_TOML)
        assert (cam.width, cam.height) == (1088, 1920)
        for x in (cam.K, cam.dist, cam.R, cam.t):
            assert x.dtype == torch.float64
        assert np.array_equal(cam.K.numpy(), np.array(t["matrix"]))
        assert np.array_equal(cam.dist.numpy(), np.array(t["distortions"])) and cam.dist.shape == (4,)
        assert np.abs(cam.R.numpy() - cv2.Rodrigues(np.array(t["rotation"]))[0]).max() < 1e-14
        assert np.array_equal(cam.t.numpy(), np.array(t["translation"]))
    # the same through the folder and the explicit reader
    assert [c.name for c in load_calibration(DEMO_TOML.parent)] == NAMES
    assert [c.name for c in read_toml_calibration(DEMO_TOML)] == NAMES


def test_rodrigues_matches_cv2():
    g = torch.Generator().manual_seed(3)
    for r in [*torch.randn(20, 3, generator=g, dtype=torch.float64), torch.zeros(3, dtype=torch.float64),
              torch.tensor([1e-8, -2e-8, 3e-9], dtype=torch.float64), torch.tensor([math.pi, 0, 0])]:
        assert np.abs(rodrigues(r).numpy() - cv2.Rodrigues(r.double().numpy())[0]).max() < 1e-12


def test_project_matches_project_points():
    X = points_in_front()
    for cam in load_calibration(DEMO_TOML):
        assert (cam.to_camera(X)[:, 2] > 0).all()
        rvec = cv2.Rodrigues(cam.R.numpy())[0]
        ref = cv2.projectPoints(X.numpy(), rvec, cam.t.numpy(), cam.K.numpy(), cam.dist.numpy())[0][:, 0]
        uv = cam.project(X)
        assert uv.shape == (len(X), 2) and np.abs(uv.numpy() - ref).max() < 1e-6
        assert cam.project(X.reshape(20, 20, 3)).shape == (20, 20, 2)


def test_pinhole_is_the_undistorted_camera():
    X = points_in_front()
    for cam in load_calibration(DEMO_TOML):
        full = cam.pinhole(1.0, 1088, 1920)
        assert isinstance(full, Camera) and full.name == cam.name and (full.width, full.height) == (1088, 1920)
        assert torch.allclose(full.R.double(), cam.R, atol=1e-7) and torch.allclose(full.center.double(),
                                                                                     cam.center, atol=1e-6)
        uv_ideal, depth = full.project(X)
        assert (depth > 0).all()
        assert (uv_ideal - undistort_pixels(cam.project(X), cam.K, cam.dist)).abs().max() < 1e-6
        # half-size working images: pixel centres at integers, c' = (c + 0.5)·s − 0.5
        half = cam.pinhole(0.5, 544, 960, name="w")
        assert half.name == "w"
        uv_half, _ = half.project(X)
        assert (uv_half - ((uv_ideal + 0.5) * 0.5 - 0.5)).abs().max() < 1e-6
        assert (uv_half - cam.undistort_pixels(cam.project(X), 0.5)).abs().max() < 1e-6
        # the undistortion map sends a working pixel to where the 3D point it sees lands in the original frame
        m = cam.undistort_map(0.5, 544, 960)
        uv_grid = torch.tensor([[0.0, 0.0], [543.0, 959.0], [271.0, 480.0], [100.0, 800.0]], dtype=torch.float64)
        Xg = half.unproject(uv_grid, torch.full((4,), 3.0, dtype=torch.float64))
        src = m[uv_grid[:, 1].long(), uv_grid[:, 0].long()].double()
        assert (src - cam.project(Xg)).abs().max() < 1e-3
        assert_input_error(lambda: cam.pinhole(0.0, 10, 10), None, "scale")


def test_with_size():
    cam = load_calibration(DEMO_TOML)[0]
    cam2 = cam.with_size(1080, 1920)
    assert (cam2.width, cam2.height) == (1080, 1920) and cam2.name == cam.name and cam.width == 1088
    assert_input_error(lambda: cam.with_size(0, 1920), str(DEMO_TOML), "int_cam01_img.width")


# ---------------------------------------------------------------------------------------------- EasyMocap
def easymocap_entries(rot="R", sizes=True, names=VIDEOS):
    """(intri, extri) dicts key → value from the demo's TOML, as EasyMocap writes them."""
    doc = demo_doc()
    intri, extri = {"names": list(names)}, {"names": list(names)}
    for n, key in zip(names, NAMES):
        t = doc[key]
        intri[f"K_{n}"] = np.array(t["matrix"])
        intri[f"dist_{n}"] = np.array([t["distortions"] + [0.0]])          # 1×5, k3 = 0
        if sizes:
            intri[f"H_{n}"], intri[f"W_{n}"] = int(t["size"][1]), int(t["size"][0])
        rvec = np.array(t["rotation"]).reshape(3, 1)
        if rot in ("R", "both"):
            extri[f"R_{n}"] = rvec
        if rot in ("Rot", "both"):
            extri[f"Rot_{n}"] = cv2.Rodrigues(rvec)[0]
        extri[f"T_{n}"] = np.array(t["translation"]).reshape(3, 1)
    return intri, extri


def write_fs(path, entries):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in entries.items():
        if v is not None:
            fs.write(k, v)
    fs.release()
    return path


def write_easymocap(folder, intri, extri):
    folder.mkdir(parents=True, exist_ok=True)
    return write_fs(folder / "intri.yml", intri), write_fs(folder / "extri.yml", extri)


@pytest.mark.parametrize("rot", ["R", "Rot", "both"])
def test_easymocap_reader_equals_the_toml(tmp_path, rot):
    ipath, epath = write_easymocap(tmp_path, *easymocap_entries(rot))
    toml = load_calibration(DEMO_TOML)
    X = points_in_front()
    for cams in (load_calibration(tmp_path), load_calibration(ipath), load_calibration(epath),
                 read_easymocap_calibration(ipath, epath)):
        assert [c.name for c in cams] == VIDEOS
        for a, b in zip(cams, toml):
            assert a.source == str(ipath) and (a.width, a.height) == (b.width, b.height)
            assert torch.equal(a.K, b.K) and torch.equal(a.t, b.t)
            assert (a.R - b.R).abs().max() < 1e-12
            assert a.dist.shape == (5,) and torch.equal(a.dist[:4], b.dist) and a.dist[4] == 0
            assert (a.project(X) - b.project(X)).abs().max() < 1e-9


def test_easymocap_without_sizes_and_with_opencv_1_0_header(tmp_path):
    intri, extri = easymocap_entries(sizes=False)
    write_easymocap(tmp_path, intri, extri)
    cams = load_calibration(tmp_path)
    assert all(c.width is None and c.height is None for c in cams)
    assert (cams[0].with_size(1080, 1920).pinhole(1.0, 1080, 1920).width) == 1080
    # Files in the wild start with "%YAML:1.0" (OpenCV 3/4) and may quote nothing; D_ instead of dist_.
    K = demo_doc()[NAMES[0]]["matrix"]
    flat = ", ".join(repr(v) for row in K for v in row)
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "intri.yml").write_text(
        "%YAML:1.0\n---\nnames:\n  - \"01\"\n"
        f"K_01: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n  data: [ {flat} ]\n"
        "D_01: !!opencv-matrix\n  rows: 5\n  cols: 1\n  dt: d\n  data: [ -0.05, 0.15, 0., 0., 0. ]\n")
    (tmp_path / "old" / "extri.yml").write_text(
        "%YAML:1.0\n---\nR_01: !!opencv-matrix\n  rows: 3\n  cols: 1\n  dt: d\n  data: [ 0.1, 0.2, 0.3 ]\n"
        "T_01: !!opencv-matrix\n  rows: 3\n  cols: 1\n  dt: d\n  data: [ 0., 0., 3. ]\n")
    (cam,) = load_calibration(tmp_path / "old")
    assert cam.name == "01" and cam.dist.tolist() == [-0.05, 0.15, 0.0, 0.0, 0.0]
    assert np.abs(cam.R.numpy() - cv2.Rodrigues(np.array([0.1, 0.2, 0.3]))[0]).max() < 1e-14


# ---------------------------------------------------------------------------------------------- matching
def test_match_by_name_tokens():
    pairs, how = match_cameras(NAMES, VIDEOS)
    assert pairs == [(0, 0), (1, 1), (2, 2), (3, 3)]
    assert how.startswith("by name") and "cam01 <- int_cam01_img" in how
    pairs, how = match_cameras(NAMES, ["cam03", "Cam01", "CAM04", "cam02"])     # any order, any case
    assert pairs == [(0, 1), (1, 3), (2, 0), (3, 2)]


def test_match_exact_and_by_number():
    pairs, how = match_cameras(["b", "a"], ["a", "b"])
    assert pairs == [(0, 1), (1, 0)] and "exact" in how
    pairs, how = match_cameras(["camera_1", "camera_2", "camera_3"], ["cam03", "cam01", "cam02"])
    assert pairs == [(0, 1), (1, 2), (2, 0)] and "number" in how


def test_match_by_order():
    pairs, how = match_cameras(["front", "left", "back", "right"], VIDEOS)
    assert pairs == [(0, 0), (1, 1), (2, 2), (3, 3)]
    assert how.startswith("by order") and "cam01 <- front" in how


@pytest.mark.parametrize("cal,vid,match", [
    (NAMES, VIDEOS[:3], "unmatched or ambiguous calibration cameras ['int_cam04_img'], videos []"),
    (NAMES[:3], VIDEOS, "calibration cameras [], videos ['cam04']"),      # a video without calibration
    (NAMES, ["cam01", "cam02", "cam03", "side"], "only partly"),           # some names match, others not
    (["front", "left", "back"], VIDEOS, "3 calibration cameras but 4 videos"),
    (NAMES, ["cam01", "cam01", "cam02", "cam03"], "duplicate"),
    (["cam1_2", "x"], ["cam1", "cam2"], "ambiguous"),
])
def test_match_errors_name_both_lists(cal, vid, match):
    with pytest.raises(InputError) as e:
        match_cameras(cal, vid, source="Calib.toml")
    msg = str(e.value)
    assert match in msg and str(list(cal)) in msg and str(list(vid)) in msg and "Calib.toml" in msg


# ---------------------------------------------------------------------------------------------- bad TOML
def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return json.dumps(v)


def write_toml(path, doc) -> Path:
    lines = []
    for table, entries in doc.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in entries.items()]
        lines.append("")
    path.write_text("\n".join(lines))
    return path


def test_toml_writer_round_trip(tmp_path):
    p = write_toml(tmp_path / "c.toml", demo_doc())
    assert tomllib.loads(p.read_text()) == demo_doc()
    assert [c.name for c in load_calibration(p)] == NAMES


def bad_toml(tmp_path, table, key, value=None, delete=False):
    doc = demo_doc()
    if delete:
        del doc[table][key]
    else:
        doc[table][key] = value
    return write_toml(tmp_path / "Calib.toml", doc)


@pytest.mark.parametrize("key", ["size", "matrix", "distortions", "rotation", "translation"])
def test_toml_missing_field(tmp_path, key):
    p = bad_toml(tmp_path, "int_cam02_img", key, delete=True)
    assert_input_error(lambda: load_calibration(p), p, f"int_cam02_img.{key}", "missing field")


@pytest.mark.parametrize("key,value,match", [
    ("matrix", [[1671.5, 0.0, 564.6], [0.0, 1671.4, 933.0]], "3×3"),
    ("matrix", [[1671.5, 0.0, 564.6], [0.0, 1671.4, 933.0], [0.0, 0.0, 2.0]], "bottom row"),
    ("matrix", "K", "3×3"),
    ("matrix", [[float("nan"), 0.0, 564.6], [0.0, 1671.4, 933.0], [0.0, 0.0, 1.0]], "NaN"),
    ("matrix", [[-1671.5, 0.0, 564.6], [0.0, 1671.4, 933.0], [0.0, 0.0, 1.0]], "focal lengths must be positive"),
    ("matrix", [[1671.5, 0.0, 564.6], [0.0, 0.0, 933.0], [0.0, 0.0, 1.0]], "focal lengths must be positive"),
    ("rotation", [1.6, 1.0], "3 numbers"),
    ("rotation", [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "3 numbers"),
    ("rotation", [1.6, float("inf"), 0.1], "infinite"),
    ("translation", [0.26, 0.96, 2.93, 1.0], "length-3"),
    ("translation", [0.26, float("nan"), 2.93], "NaN"),
    ("distortions", [-0.05, 0.15, 0.0], "4, 5 or 8"),
    ("distortions", [-0.05, 0.15, 0.0, 0.0, 0.0, 0.0], "4, 5 or 8"),
    ("distortions", [-0.05, float("nan"), 0.0, 0.0], "NaN"),
    ("size", [1088.0], "[width, height]"),
    ("size", [0.0, 1920.0], "positive"),
    ("size", [1088.0, -1920.0], "positive"),
    ("size", [1088.5, 1920.0], "whole number"),
    ("size", "1088x1920", "[width, height]"),
    ("fisheye", True, "fisheye lenses are not supported"),
    ("fisheye", "no", "true or false"),
    ("name", "", "camera name"),
    ("name", "int_cam01_img", "duplicate camera name"),
])
def test_toml_bad_value(tmp_path, key, value, match):
    p = bad_toml(tmp_path, "int_cam02_img", key, value)
    assert_input_error(lambda: load_calibration(p), p, f"int_cam02_img.{key}", match)


def test_toml_without_cameras(tmp_path):
    p = write_toml(tmp_path / "Calib.toml", {"metadata": {"adjusted": False, "error": 0.0}})
    assert_input_error(lambda: load_calibration(p), p, None, "no camera tables")


def test_toml_not_toml(tmp_path):
    p = tmp_path / "Calib.toml"
    p.write_text("[int_cam01_img\nname = 'x'\n")
    assert_input_error(lambda: load_calibration(p), p, None, "not valid TOML")


def test_calibration_not_found_or_unknown(tmp_path):
    assert_input_error(lambda: load_calibration(tmp_path / "nope.toml"), tmp_path / "nope.toml", None, "not found")
    p = tmp_path / "cameras.json"
    p.write_text("{}")
    assert_input_error(lambda: load_calibration(p), p, None, "unknown calibration format")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_input_error(lambda: load_calibration(empty), empty, None, "no .toml file")


# ---------------------------------------------------------------------------------------------- bad YAML
def test_easymocap_unparseable(tmp_path):
    write_easymocap(tmp_path, *easymocap_entries())
    (tmp_path / "intri.yml").write_text("%YAML:1.0\n---\nK_cam01: !!opencv-matrix\n  rows: [3\n  cols: {{\n")
    assert_input_error(lambda: load_calibration(tmp_path), tmp_path / "intri.yml", None,
                       "cannot be parsed as OpenCV FileStorage YAML")
    (tmp_path / "intri.yml").write_text("just some words\n")
    assert_input_error(lambda: load_calibration(tmp_path), tmp_path / "intri.yml", None, "cannot be parsed")
    # an !!opencv-matrix whose data does not fit rows × cols (names come from extri.yml)
    (tmp_path / "intri.yml").write_text("%YAML:1.0\n---\nK_cam01: !!opencv-matrix\n  rows: 3\n  cols: 3\n"
                                        "  dt: d\n  data: [ 1., 2., 3. ]\n")
    assert_input_error(lambda: load_calibration(tmp_path), tmp_path / "intri.yml", "K_cam01", "rows × cols")


def test_easymocap_missing_extri(tmp_path):
    intri, _ = easymocap_entries()
    write_fs(tmp_path / "intri.yml", intri)
    assert_input_error(lambda: load_calibration(tmp_path), tmp_path / "extri.yml", None, "not found")


ROT = cv2.Rodrigues(np.array(demo_doc()[NAMES[0]]["rotation"]))[0]


@pytest.mark.parametrize("which,key,value,match", [
    ("intri", "names", None, "missing field"),
    ("intri", "names", ["cam01", "cam01", "cam02", "cam03"], "duplicate camera names"),
    ("intri", "K_cam01", None, "missing field"),
    ("intri", "K_cam01", np.eye(3)[:2], "3×3"),
    ("intri", "K_cam01", 1671.5, "!!opencv-matrix"),
    ("intri", "K_cam01", np.array([[np.nan, 0, 564.6], [0, 1671.4, 933.0], [0, 0, 1]]), "NaN"),
    ("intri", "K_cam01", np.array([[0.0, 0, 564.6], [0, 1671.4, 933.0], [0, 0, 1]]), "focal lengths"),
    ("intri", "dist_cam01", None, "missing field"),
    ("intri", "dist_cam01", np.array([[-0.05, 0.15, 0.0]]), "4, 5 or 8"),
    ("intri", "dist_cam01", np.array([[-0.05, np.inf, 0.0, 0.0, 0.0]]), "infinite"),
    ("intri", "H_cam01", 0, "positive"),
    ("intri", "W_cam01", None, "give both"),
    ("extri", "Rot_cam01", ROT * 1.1, "not a rotation"),
    ("extri", "Rot_cam01", ROT @ np.diag([1.0, 1.0, -1.0]), "not a rotation"),          # a reflection
    ("extri", "Rot_cam01", ROT @ cv2.Rodrigues(np.array([0.0, 0.0, 0.01]))[0], "disagrees with R_cam01"),
    ("extri", "Rot_cam01", np.eye(3)[:2], "3×3"),
    ("extri", "R_cam01", np.array([[0.1], [0.2]]), "3×1"),
    ("extri", "R_cam01", np.array([[0.1], [np.nan], [0.2]]), "NaN"),
    ("extri", "T_cam01", None, "missing field"),
    ("extri", "T_cam01", np.array([[0.1], [0.2]]), "3×1"),
    ("extri", "T_cam01", np.array([[0.1], [np.nan], [0.2]]), "NaN"),
])
def test_easymocap_bad_value(tmp_path, which, key, value, match):
    intri, extri = easymocap_entries(rot="both")
    target = intri if which == "intri" else extri
    target[key] = value
    if key == "names":
        extri["names"] = value                    # names are looked for in intri.yml, then extri.yml
    write_easymocap(tmp_path, intri, extri)
    assert_input_error(lambda: load_calibration(tmp_path), tmp_path / f"{which}.yml", key, match)


def test_easymocap_without_any_rotation(tmp_path):
    intri, extri = easymocap_entries(rot="R")
    del extri["R_cam02"]
    write_easymocap(tmp_path, intri, extri)
    assert_input_error(lambda: load_calibration(tmp_path), tmp_path / "extri.yml", "R_cam02", "Rot_cam02")


def test_easymocap_rot_only_must_be_a_rotation(tmp_path):
    intri, extri = easymocap_entries(rot="Rot")
    extri["Rot_cam03"] = extri["Rot_cam03"] * 0.9
    write_easymocap(tmp_path, intri, extri)
    assert_input_error(lambda: load_calibration(tmp_path), tmp_path / "extri.yml", "Rot_cam03", "not a rotation")


def test_undistorted_working_frame_from_the_calibration():
    """End to end on a real frame: the undistortion map of pinhole(0.5) applied with remap_bilinear."""
    cam = load_calibration(DEMO_TOML)[0]
    cap = cv2.VideoCapture(str(DEMO_TOML.parents[1] / "videos" / "cam01.mp4"))
    ok, frame = cap.read()
    cap.release()
    assert ok
    work = remap_bilinear(torch.from_numpy(frame), cam.undistort_map(0.5, 540, 960))
    assert work.shape == (960, 540, 3) and work.dtype == torch.uint8 and work.float().std() > 10

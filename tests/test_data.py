import json
import math
import os

import numpy as np
import pytest
import torch

from torchtrack.camera import look_at, save_cameras
from torchtrack.core import InputError
from torchtrack.data import (load_dataset, load_groundtruth, read_png, save_groundtruth, save_init_pose,
                             write_frame_png)

W, H, T = 24, 16, 5
NAMES = ["root_tx", "root_ty", "root_tz", "chest_z"]


def frame_image(c, t):
    img = torch.zeros(H, W, 3, dtype=torch.uint8)
    img[..., 0] = 10 * c
    img[..., 1] = t
    img[t, c] = 255
    return img


@pytest.fixture
def ds_dir(tmp_path):
    root = tmp_path / "ds"
    cams = [look_at((3 * math.cos(a), 3 * math.sin(a), 2), (0, 0, 1), fov=1.0, width=W, height=H, name=f"cam{c}")
            for c, a in enumerate((0.3, 2.0, 4.1))]
    save_cameras(root / "cameras.json", cams, fps=60)
    for c, cam in enumerate(cams):
        for t in range(T):
            write_frame_png(root / "images" / cam.name / f"{t:06d}.png", frame_image(c, t))
    save_init_pose(root / "init_pose.json", [0.1, 0.2, 0.9, 0.05], NAMES)
    return root


def expect_error(root, source, field, message, **kw):
    with pytest.raises(InputError) as ei:
        load_dataset(root, **kw)
    e = ei.value
    assert e.source == str(source), str(e)
    assert e.field == field, str(e)
    assert message in str(e), str(e)
    return e


def test_load_and_read(ds_dir):
    with load_dataset(ds_dir, param_names=NAMES) as ds:
        assert ds.n_frames == T and len(ds.cameras) == 3 and ds.fps == 60.0 and ds.image_size == (W, H)
        assert ds.param_names == NAMES and torch.allclose(ds.init_pose, torch.tensor([0.1, 0.2, 0.9, 0.05]))
        assert torch.equal(ds.image(1, 3), frame_image(1, 3))
        seen = []
        for t, imgs in ds.iter_frames():            # sequential reads go through the prefetcher
            assert imgs.shape == (3, H, W, 3) and imgs.dtype == torch.uint8
            assert all(torch.equal(imgs[c], frame_image(c, t)) for c in range(3))
            seen.append(t)
        assert seen == list(range(T))
        a = ds.frames(4)
        a[:] = 0                                    # callers get copies: the cache is not modified
        assert torch.equal(ds.frames(4)[2], frame_image(2, 4)) and torch.equal(ds.frames(0)[0], frame_image(0, 0))
        with pytest.raises(IndexError):
            ds.frames(T)


def test_missing_cameras_field(ds_dir):
    doc = json.loads((ds_dir / "cameras.json").read_text())
    del doc["cameras"][1]["t"]
    (ds_dir / "cameras.json").write_text(json.dumps(doc))
    expect_error(ds_dir, ds_dir / "cameras.json", "cameras[1].t", "missing field")


def test_malformed_cameras_field(ds_dir):
    doc = json.loads((ds_dir / "cameras.json").read_text())
    doc["cameras"][0]["width"] = "wide"
    (ds_dir / "cameras.json").write_text(json.dumps(doc))
    expect_error(ds_dir, ds_dir / "cameras.json", "cameras[0].width", "positive integer")


def test_K_not_3x3(ds_dir):
    doc = json.loads((ds_dir / "cameras.json").read_text())
    doc["cameras"][2]["K"] = [[100, 0, 12], [0, 100, 8]]
    (ds_dir / "cameras.json").write_text(json.dumps(doc))
    expect_error(ds_dir, ds_dir / "cameras.json", "cameras[2].K", "3×3")


def test_R_not_rotation(ds_dir):
    doc = json.loads((ds_dir / "cameras.json").read_text())
    doc["cameras"][1]["R"] = (np.asarray(doc["cameras"][1]["R"]) * 1.01).tolist()
    (ds_dir / "cameras.json").write_text(json.dumps(doc))
    expect_error(ds_dir, ds_dir / "cameras.json", "cameras[1].R", "not a rotation")


def test_missing_cameras_json(ds_dir):
    os.remove(ds_dir / "cameras.json")
    expect_error(ds_dir, ds_dir / "cameras.json", None, "file not found")


def test_image_size_differs_from_calibration(ds_dir):
    path = ds_dir / "images" / "cam1" / "000002.png"
    write_frame_png(path, torch.zeros(H, W + 2, 3, dtype=torch.uint8))
    expect_error(ds_dir, path, "size", f"image is {W + 2}×{H} but cameras.json gives cameras[1]")


def test_missing_frame_gap(ds_dir):
    os.remove(ds_dir / "images" / "cam2" / "000002.png")
    expect_error(ds_dir, ds_dir / "images" / "cam2" / "000002.png", "frame", "missing frame 2 of camera 'cam2'")


def test_different_frame_counts(ds_dir):
    os.remove(ds_dir / "images" / "cam0" / f"{T - 1:06d}.png")
    expect_error(ds_dir, ds_dir / "images" / "cam0" / f"{T - 1:06d}.png", "frame count",
                 "different frame counts")


def test_unreadable_png_header(ds_dir):
    path = ds_dir / "images" / "cam1" / "000001.png"
    path.write_bytes(b"this is not a png at all, just some bytes")
    expect_error(ds_dir, path, None, "unreadable PNG")


def test_corrupt_png_data_reported_on_read(ds_dir):
    path = ds_dir / "images" / "cam0" / "000003.png"
    data = path.read_bytes()
    path.write_bytes(data[:40])                     # the header survives, the image data does not
    ds = load_dataset(ds_dir)                       # headers are fine …
    with pytest.raises(InputError, match="unreadable PNG") as ei:
        ds.image(0, 3)                              # … decoding is not
    assert ei.value.source == str(path)
    with pytest.raises(InputError, match="unreadable PNG"):
        ds.frames(3)
    ds.close()


def test_missing_image_folder(ds_dir):
    folder = ds_dir / "images" / "cam2"
    for f in folder.iterdir():
        f.unlink()
    folder.rmdir()
    expect_error(ds_dir, folder, "cameras[2].name", "image folder for camera 'cam2' is missing")


def test_nan_in_init_pose(ds_dir):
    (ds_dir / "init_pose.json").write_text(json.dumps({"param_names": NAMES, "pose": [0, 0, float("nan"), 0]}))
    expect_error(ds_dir, ds_dir / "init_pose.json", "pose[2]", "NaN")


def test_init_pose_names_mismatch(ds_dir):
    wrong = NAMES[:3] + ["chest_x"]
    expect_error(ds_dir, ds_dir / "init_pose.json", "param_names", "param_names[3] is 'chest_z', expected 'chest_x'",
                 param_names=wrong)
    expect_error(ds_dir, ds_dir / "init_pose.json", "param_names", "4 parameters, expected 5",
                 param_names=NAMES + ["neck_z"])
    (ds_dir / "init_pose.json").write_text(json.dumps({"param_names": NAMES, "pose": [0, 0, 0]}))
    expect_error(ds_dir, ds_dir / "init_pose.json", "pose", "expected a list of 4 numbers")


def test_write_frame_png_round_trip_and_checks(tmp_path):
    img = torch.randint(0, 256, (H, W, 3), dtype=torch.uint8)
    p = write_frame_png(tmp_path / "a" / "000000.png", img)
    assert torch.equal(read_png(p), img) and [f.name for f in p.parent.iterdir()] == ["000000.png"]
    with pytest.raises(InputError, match="uint8"):
        write_frame_png(tmp_path / "b.png", img.float())
    with pytest.raises(InputError, match="NaN"):
        save_init_pose(tmp_path / "init_pose.json", [0.0, float("inf")], ["a", "b"])


def test_groundtruth_round_trip_and_validation(tmp_path):
    rng = np.random.default_rng(0)
    markers, pose = rng.normal(size=(T, 15, 3)), rng.normal(size=(T, 4))
    mnames = [f"m{i}" for i in range(15)]
    labels = ["walk"] * 3 + ["jog"] * 2
    p = save_groundtruth(tmp_path, markers, mnames, pose, NAMES, labels, fps=60)
    gt = load_groundtruth(tmp_path)
    assert gt.n_frames == T and gt.marker_names == mnames and gt.param_names == NAMES and gt.labels == labels
    assert torch.allclose(gt.markers, torch.tensor(markers, dtype=torch.float32)) and gt.fps == 60.0
    assert gt["labels"] == labels and gt["fps"] == 60.0 and set(gt.keys()) >= {"markers", "pose"}
    # a file written by someone else with one bad field
    good = dict(np.load(p))
    for key, value, message in [("markers", good["markers"][:, :, :2], "expected shape"),
                                ("pose", good["pose"][:-1], "expected shape"),
                                ("labels", good["labels"][:-1], "array of strings"),
                                ("marker_names", good["marker_names"][:-1], "array of strings"),
                                ("markers", np.where(good["markers"] > 1, np.nan, good["markers"]), "NaN")]:
        bad = dict(good, **{key: value})
        np.savez(tmp_path / "groundtruth.npz", **bad)
        with pytest.raises(InputError, match=message) as ei:
            load_groundtruth(tmp_path)
        assert ei.value.field == key and ei.value.source == str(tmp_path / "groundtruth.npz")
    bad = {k: v for k, v in good.items() if k != "fps"}
    np.savez(tmp_path / "groundtruth.npz", **bad)
    with pytest.raises(InputError, match="missing field"):
        load_groundtruth(tmp_path)
    (tmp_path / "groundtruth.npz").write_bytes(b"junk")
    with pytest.raises(InputError, match="readable"):
        load_groundtruth(tmp_path)

"""torchtrack.export and `torchtrack export`: BVH / TRC / C3D / CSV of small runs built here (no tracking), read
back with independent readers (the PyPI ``bvh`` parser and a forward kinematics written here, the ``c3d``
reader, plain text parsing) and compared with the rig's joint positions within 1 mm at every frame."""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import warnings

import bvh          # the independent BVH parser (PyPI bvh), test only
import c3d          # the C3D library the export writes with, here reading back
import numpy as np
import pytest
import torch

from torchtrack.core import InputError
from torchtrack.export import export_run, load_run_poses
from torchtrack.rig import Rig
from torchtrack.rig.body import Body, save_body

TOL_M = 1e-3

# the BVH skeleton, depth first: joint -> (parent, the rig point at the joint)
BVH_JOINTS = {
    "pelvis": (None, "root"), "chest": ("pelvis", "chest"), "neck": ("chest", "neck"),
    "right_shoulder": ("chest", "rshoulder"), "right_elbow": ("right_shoulder", "relbow"),
    "right_wrist": ("right_elbow", "rwrist"),
    "left_shoulder": ("chest", "lshoulder"), "left_elbow": ("left_shoulder", "lelbow"),
    "left_wrist": ("left_elbow", "lwrist"),
    "right_hip": ("pelvis", "rhip"), "right_knee": ("right_hip", "rknee"), "right_ankle": ("right_knee", "rankle"),
    "left_hip": ("pelvis", "lhip"), "left_knee": ("left_hip", "lknee"), "left_ankle": ("left_knee", "lankle"),
}
END_SITES = {"neck": "headtop", "right_wrist": "rfingers", "left_wrist": "lfingers", "right_ankle": "rtoes",
             "left_ankle": "ltoes"}
EXTRA = ["chest", "head_centre", "ltoes", "rtoes", "lfingers", "rfingers"]       # exported after the 15 markers
EXTRA_POINTS = ["chest", "head", "ltoes", "rtoes", "lfingers", "rfingers"]      # their rig points
BODY = Body({"thigh": 1.2, "shank": 1.05, "trunk": 0.9, "upper_arm": 1.1, "forearm": 0.95, "pelvis_width": 1.15,
             "shoulder_width": 0.9, "foot": 1.3, "head": 1.25}, {"torso": 1.1})
# the calibration of a y-up lab: X_cal = Q X_internal (internal z -> calibration y)
Q_Y_UP = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def y_up(X):
    """(..., 3) z-up -> Y-up (x, z, -y), written out independently of the module."""
    X = np.asarray(X)
    return np.stack([X[..., 0], X[..., 2], -X[..., 1]], axis=-1)


@pytest.fixture(scope="module")
def rigs():
    nominal = Rig.load()
    return {"bundled": nominal, "body": nominal.with_body(BODY)}


def random_poses(rig, T: int, seed: int, gimbal: bool = True, max_mid: float | None = None) -> torch.Tensor:
    """(T, P) float64 poses within the joint limits, root anywhere near the origin and turned any way; with
    ``gimbal`` the last frame has the root and both shoulders at gimbal lock of their Euler orders; with
    ``max_mid`` the middle (x) angles of the spherical joints and the root's pitch stay within ±max_mid."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = rig.lower.double(), rig.upper.double()
    if max_mid is not None:                   # and every angle off ±180°, where its Euler angle would wrap
        for i, n in enumerate(rig.param_names):
            m = max_mid if n.endswith("_x") else math.pi - 0.05
            if math.isfinite(lo[i]):
                lo[i], hi[i] = max(float(lo[i]), -m), min(float(hi[i]), m)
    u = torch.rand(T, rig.n_params, generator=g, dtype=torch.float64)
    pose = torch.where(torch.isfinite(lo), lo + u * (hi - lo), torch.zeros_like(u))
    names = list(rig.param_names)
    pose[:, 0:2] = (torch.rand(T, 2, generator=g, dtype=torch.float64) - 0.5) * 4
    pose[:, 2] = 0.8 + 0.3 * torch.rand(T, generator=g, dtype=torch.float64)
    pose[:, 3] = (torch.rand(T, generator=g, dtype=torch.float64) - 0.5) * 2 * (math.pi - 0.05)
    pitch = 0.7 if max_mid is None else min(0.7, max_mid)
    pose[:, 4:6] = (torch.rand(T, 2, generator=g, dtype=torch.float64) - 0.5) * 2 * pitch
    if gimbal:
        pose[-1, names.index("root_ry")] = math.pi / 2
        pose[-1, names.index("right_shoulder_x")] = -math.pi / 2
        pose[-1, names.index("left_shoulder_x")] = math.pi / 2
    return pose


def make_run(tmp_path, rig, name="run", T=6, fps=30.0, Q=None, iterations=(0, 1), seed=0, dataset=True,
             pose=None, body=None):
    """A run folder like `torchtrack track` writes: iter<k>/poses.npz and markers.npz, metrics.json naming a
    data set folder (with ``body``'s body.json when given). Returns (run, {k: pose})."""
    run = tmp_path / name
    Q = np.eye(3) if Q is None else Q
    poses = {}
    for k in iterations:
        p = random_poses(rig, T, seed + k) if pose is None else pose
        d = run / f"iter{k}"
        d.mkdir(parents=True)
        np.savez(d / "poses.npz", pose=p.numpy(), param_names=np.array(rig.param_names), fps=np.float64(fps),
                 frames=np.arange(len(p)), world_from_internal=Q)
        np.savez(d / "markers.npz", markers=rig.markers(p).numpy() @ Q.T, marker_names=np.array(rig.marker_names),
                 frames=np.arange(len(p)))
        poses[k] = p
    if dataset:
        ds = tmp_path / f"{name}_dataset"
        ds.mkdir()
        if body is not None:
            save_body(ds / "body.json", body, rig)
        (run / "metrics.json").write_text(json.dumps({"dataset": str(ds.resolve()), "iterations": []}))
    return run, poses


def bvh_fk(doc):
    """Forward kinematics of a parsed BVH (independent of torchtrack): {joint: (T, 3)}, {joint: (T, 3) end site}."""
    def rot(axis: str, deg):
        c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        one, zero = np.ones_like(c), np.zeros_like(c)
        m = {"X": [[one, zero, zero], [zero, c, -s], [zero, s, c]],
             "Y": [[c, zero, s], [zero, one, zero], [-s, zero, c]],
             "Z": [[c, -s, zero], [s, c, zero], [zero, zero, one]]}[axis]
        return np.moveaxis(np.array(m), (0, 1), (-2, -1))              # (T, 3, 3)

    T = doc.nframes
    P, G, ends = {}, {}, {}
    for name in doc.get_joints_names():
        channels = doc.joint_channels(name)
        values = np.array(doc.frames_joint_channels(name, channels))  # (T, C)
        R = np.broadcast_to(np.eye(3), (T, 3, 3))
        shift = np.zeros((T, 3))
        for c, v in zip(channels, values.T):
            if c.endswith("position"):
                shift[:, "XYZ".index(c[0])] = v
            else:
                R = R @ rot(c[0], v)
        offset = np.array(doc.joint_offset(name))
        parent = doc.joint_parent(name)
        if parent is None:
            P[name], G[name] = offset + shift, R
        else:
            P[name] = P[parent.name] + G[parent.name] @ offset
            G[name] = G[parent.name] @ R
        site = next(doc.get_joint(name).filter("End"), None)
        if site is not None:
            ends[name] = P[name] + G[name] @ np.array([float(v) for v in site["OFFSET"]])
    return P, ends


# ------------------------------------------------------------------------------------------------------ BVH
@pytest.mark.parametrize("kind", ["bundled", "body"])
def test_bvh_round_trip(tmp_path, rigs, kind):
    rig = rigs[kind]
    fps = 29.97
    run, poses = make_run(tmp_path, rig, fps=fps, body=BODY if kind == "body" else None)
    path = export_run(run, "bvh")
    assert path == run / "export" / "run_iter1.bvh"
    doc = bvh.Bvh(path.read_text())
    names = doc.get_joints_names()
    assert names == list(BVH_JOINTS)
    for n, (parent, _) in BVH_JOINTS.items():
        got = doc.joint_parent(n)
        assert (got.name if got is not None else None) == parent
    assert doc.joint_channels("pelvis") == ["Xposition", "Yposition", "Zposition", "Yrotation", "Zrotation",
                                            "Xrotation"]
    assert all(doc.joint_channels(n) == ["Zrotation", "Xrotation", "Yrotation"] for n in names[1:])
    assert doc.nframes == len(doc.frames) == len(poses[1])
    assert all(len(f) == 6 + 3 * 14 for f in doc.frames)
    assert doc.frame_time == pytest.approx(1 / fps, rel=1e-8)
    assert doc.joint_offset("pelvis") == (0.0, 0.0, 0.0)

    pose = poses[1]
    P, ends = bvh_fk(doc)
    want = y_up(rig.points(pose, [p for _, p in BVH_JOINTS.values()]).numpy())          # (T, 15, 3) metres
    got = np.stack([P[n] for n in BVH_JOINTS], axis=1)
    err = np.abs(got - want).max()
    assert err < TOL_M, f"joint positions differ by {err * 1000:.4f} mm"
    want_end = y_up(rig.points(pose, list(END_SITES.values())).numpy())
    err_end = np.abs(np.stack([ends[n] for n in END_SITES], axis=1) - want_end).max()
    assert err_end < TOL_M
    # the offsets are this rig's bones: the thigh of the body rig is its hip -> knee distance in the zero pose
    zero = torch.zeros(1, rig.n_params, dtype=torch.float64)
    hip, knee = rig.points(zero, ["rhip", "rknee"])[0].numpy()
    assert np.linalg.norm(doc.joint_offset("right_knee")) == pytest.approx(np.linalg.norm(knee - hip), abs=1e-6)


def test_bvh_channels_are_the_pose_angles(tmp_path, rigs):
    """With the standard Y-up turn the BVH joint frames are the rig's link frames: away from gimbal lock the
    channels are the pose vector's angles in degrees (root: rz, -ry, rx)."""
    rig = rigs["bundled"]
    pose = random_poses(rig, 5, seed=3, gimbal=False, max_mid=math.radians(80))
    run, _ = make_run(tmp_path, rig, pose=pose, iterations=(0,))
    doc = bvh.Bvh(export_run(run, "bvh", iteration=0).read_text())
    names = list(rig.param_names)
    deg = np.degrees(pose.numpy())
    col = {n: i for i, n in enumerate(names)}
    root = np.array(doc.frames_joint_channels("pelvis", doc.joint_channels("pelvis")))
    np.testing.assert_allclose(root[:, :3], y_up(pose[:, :3].numpy()), atol=1e-5)
    np.testing.assert_allclose(root[:, 3:], np.stack([deg[:, col["root_rz"]], -deg[:, col["root_ry"]],
                                                      deg[:, col["root_rx"]]], 1), atol=1e-4)
    for joint in ("chest", "neck", "right_hip", "left_shoulder", "right_ankle"):
        got = np.array(doc.frames_joint_channels(joint, ["Zrotation", "Xrotation", "Yrotation"]))
        want = deg[:, [col[f"{joint}_z"], col[f"{joint}_x"], col[f"{joint}_y"]]]
        np.testing.assert_allclose(got, want, atol=1e-4)
    knee = np.array(doc.frames_joint_channels("left_knee", ["Zrotation", "Xrotation", "Yrotation"]))
    np.testing.assert_allclose(knee, np.stack([deg[:, col["left_knee"]], 0 * deg[:, 0], 0 * deg[:, 0]], 1), atol=1e-4)


# ------------------------------------------------------------------------------------------------------ TRC
def parse_trc(text):
    lines = text.split("\n")
    assert lines[-1] == "" and "" not in lines[:-1]
    head = lines[0].split("\t")
    keys, values = lines[1].split("\t"), lines[2].split("\t")
    names = [n for n in lines[3].split("\t")[2:] if n]
    assert lines[3].split("\t")[:2] == ["Frame#", "Time"]
    xyz = [c for c in lines[4].split("\t") if c]
    rows = [list(map(float, r.split("\t"))) for r in lines[5:-1]]
    return head, dict(zip(keys, values)), names, xyz, np.array(rows)


@pytest.mark.parametrize("kind", ["bundled", "body"])
def test_trc(tmp_path, rigs, kind):
    rig = rigs[kind]
    run, poses = make_run(tmp_path, rig, fps=50.0, body=BODY if kind == "body" else None)
    path = export_run(run, "trc", iteration=0)
    assert path.name == "run_iter0.trc"
    head, meta, names, xyz, rows = parse_trc(path.read_text())
    assert head == ["PathFileType", "4", "(X/Y/Z)", "run_iter0.trc"]
    assert list(meta) == ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
                          "OrigDataStartFrame", "OrigNumFrames"]
    T = len(poses[0])
    assert float(meta["DataRate"]) == float(meta["CameraRate"]) == float(meta["OrigDataRate"]) == 50.0
    assert int(meta["NumFrames"]) == int(meta["OrigNumFrames"]) == T and int(meta["OrigDataStartFrame"]) == 1
    assert meta["Units"] == "m"
    assert names == list(rig.marker_names) + EXTRA and int(meta["NumMarkers"]) == len(names) == 21
    assert xyz == [f"{a}{i}" for i in range(1, 22) for a in "XYZ"]
    assert rows.shape == (T, 2 + 3 * 21)
    np.testing.assert_array_equal(rows[:, 0], np.arange(1, T + 1))
    np.testing.assert_allclose(rows[:, 1], np.arange(T) / 50.0, atol=1e-6)
    want = y_up(np.concatenate([rig.markers(poses[0]).numpy(), rig.points(poses[0], EXTRA_POINTS).numpy()], 1))
    err = np.abs(rows[:, 2:].reshape(T, 21, 3) - want).max()
    assert err < TOL_M


# ------------------------------------------------------------------------------------------------------ C3D
@pytest.mark.parametrize("kind", ["bundled", "body"])
def test_c3d(tmp_path, rigs, kind):
    rig = rigs[kind]
    run, poses = make_run(tmp_path, rig, fps=120.0, body=BODY if kind == "body" else None)
    path = export_run(run, "c3d")
    assert path.suffix == ".c3d"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                      # "No analog data found": none is written
        reader = c3d.Reader(io.BytesIO(path.read_bytes()))
        frames = [(i, p.copy()) for i, p, _ in reader.read_frames()]
    assert reader.point_rate == pytest.approx(120.0)
    assert [s.strip() for s in reader.point_labels] == list(rig.marker_names) + EXTRA
    assert reader.get("POINT:UNITS").string_value.strip() == "mm"
    assert reader.first_frame == 1 and len(frames) == reader.frame_count == len(poses[1])
    got = np.stack([p[:, :3] for _, p in frames])                                      # (T, 21, 3) mm
    assert (np.stack([p[:, 3] for _, p in frames]) >= 0).all()                         # all valid
    want = 1000 * np.concatenate([rig.markers(poses[1]).numpy(), rig.points(poses[1], EXTRA_POINTS).numpy()], 1)
    err_mm = np.abs(got - want).max()
    assert err_mm < 1.0


# ------------------------------------------------------------------------------------------------------ CSV
def test_csv_in_the_calibration_frame(tmp_path, rigs):
    rig = rigs["body"]
    run, poses = make_run(tmp_path, rig, fps=25.0, Q=Q_Y_UP, body=BODY)
    path = export_run(run, "csv")
    rows = list(csv.reader(path.read_text().splitlines()))
    header, data = rows[0], np.array(rows[1:], dtype=np.float64)
    names = list(rig.marker_names) + EXTRA
    angles = [n for n in rig.param_names if n not in ("root_tx", "root_ty", "root_tz")]
    assert header == ["frame", "time"] + [f"{n}_{a}" for n in names for a in "xyz"] + angles
    T = len(poses[1])
    np.testing.assert_array_equal(data[:, 0], np.arange(T))
    np.testing.assert_allclose(data[:, 1], np.arange(T) / 25.0, atol=1e-6)
    X = np.concatenate([rig.markers(poses[1]).numpy(), rig.points(poses[1], EXTRA_POINTS).numpy()], 1) @ Q_Y_UP.T
    assert np.abs(data[:, 2:2 + 63].reshape(T, 21, 3) - X).max() < TOL_M
    np.testing.assert_allclose(data[:, 2 + 63:], poses[1][:, 3:].numpy(), atol=1e-7)
    # the markers match the run's markers.npz (the tracker's own, calibration frame)
    with np.load(run / "iter1" / "markers.npz") as z:
        assert np.abs(data[:, 2:2 + 45].reshape(T, 15, 3) - z["markers"]).max() < TOL_M


# ------------------------------------------------------------------------------------------------------ axes
@pytest.mark.parametrize("Q", [None, Q_Y_UP], ids=["z-up calibration", "y-up calibration"])
def test_axis_conventions(tmp_path, rigs, Q):
    """A point at height h above the floor has Y = h in BVH and TRC and Z = h in C3D, whatever the calibration's
    up axis; the calibration's own horizontal axes are kept where it already has the format's up axis."""
    rig = rigs["bundled"]
    h = 0.937
    pose = torch.zeros(2, rig.n_params, dtype=torch.float64)
    pose[:, 0], pose[:, 1], pose[:, 2] = 0.25, -0.4, h
    pose[1, 3] = 0.8                                                      # turned about the vertical
    run, _ = make_run(tmp_path, rig, pose=pose, Q=Q, iterations=(0,), dataset=False)
    doc = bvh.Bvh(export_run(run, "bvh").read_text())
    root = np.array(doc.frames_joint_channels("pelvis", ["Xposition", "Yposition", "Zposition"]))
    np.testing.assert_allclose(root[:, 1], h, atol=1e-6)
    _, _, _, _, rows = parse_trc(export_run(run, "trc").read_text())
    np.testing.assert_allclose(rows[:, 3], h, atol=1e-6)                  # pelvis Y
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = c3d.Reader(io.BytesIO(export_run(run, "c3d").read_bytes()))
        pelvis = np.array([p[0, :3] for _, p, _ in reader.read_frames()])
    np.testing.assert_allclose(pelvis[:, 2], 1000 * h, atol=1e-3)
    cal = np.array([0.25, -0.4, h]) @ (np.eye(3) if Q is None else Q).T  # the pelvis in the calibration frame
    if Q is None:
        np.testing.assert_allclose(rows[0, 2:5], [0.25, h, 0.4], atol=1e-6)   # (x, z, -y)
        np.testing.assert_allclose(pelvis[0], 1000 * cal, atol=1e-3)
    else:
        np.testing.assert_allclose(rows[0, 2:5], cal, atol=1e-6)             # already y-up: unchanged
        np.testing.assert_allclose(pelvis[0], 1000 * np.array([0.25, -0.4, h]), atol=1e-3)  # turned z-up
    rows_csv = list(csv.DictReader(export_run(run, "csv").read_text().splitlines()))
    np.testing.assert_allclose([float(rows_csv[0][f"pelvis_{a}"]) for a in "xyz"], cal, atol=1e-6)


# ------------------------------------------------------------------------------------------------------ runs
def test_iteration_out_and_rig_choice(tmp_path, rigs):
    body_rig, bundled = rigs["body"], rigs["bundled"]
    run, poses = make_run(tmp_path, body_rig, body=BODY, iterations=(0, 1, 2))
    assert load_run_poses(run).iteration == 2
    assert export_run(run, "trc", iteration=1) == run / "export" / "run_iter1.trc"
    out_dir = tmp_path / "elsewhere"
    out_dir.mkdir()
    assert export_run(run, "csv", out=out_dir) == out_dir / "run_iter2.csv"
    assert export_run(run, "bvh", out=tmp_path / "x" / "walk.bvh") == tmp_path / "x" / "walk.bvh"
    assert not [p for p in (run / "export").iterdir() if p.name.startswith(".")]     # no temporary files left
    # the body from the data set's body.json: BVH bones of that body
    doc = bvh.Bvh((tmp_path / "x" / "walk.bvh").read_text())
    zero = torch.zeros(1, body_rig.n_params, dtype=torch.float64)
    hip, knee = body_rig.points(zero, ["rhip", "rknee"])[0].numpy()
    assert np.linalg.norm(doc.joint_offset("right_knee")) == pytest.approx(np.linalg.norm(knee - hip), abs=1e-6)
    # a run without metrics.json gets the bundled rig; its markers.npz then says it is not the run's body
    (run / "metrics.json").unlink()
    with pytest.raises(InputError) as e:
        export_run(run, "bvh")
    assert e.value.source == str(run / "iter2" / "markers.npz") and e.value.field == "markers"
    export_run(run, "bvh", rig=body_rig)                         # the right rig passed explicitly
    # a bundled-rig run (S4-synth: no body.json) exports with the bundled rig
    run2, _ = make_run(tmp_path, bundled, name="synth", iterations=(0,))
    assert export_run(run2, "c3d").is_file()


def test_the_run_rig_has_the_surface_the_run_tracked_with(tmp_path, rigs):
    from torchtrack.export import run_rig

    run, _ = make_run(tmp_path, rigs["body"], body=BODY, iterations=(0,))
    doc = json.loads((run / "metrics.json").read_text())
    rig, text = run_rig(run)
    assert rig.surface_offset == 0.0 and "surface" not in text           # a run from before [surface]
    (run / "metrics.json").write_text(json.dumps({**doc, "surface": {"offset_m": 0.018, "grid_m": [], "scores": []}}))
    rig, text = run_rig(run)
    assert rig.surface_offset == 0.018 and "surface 18.0 mm" in text and text.startswith("body ")
    assert torch.equal(rig.markers(torch.zeros(rig.n_params)), rigs["body"].markers(torch.zeros(rig.n_params)))
    (run / "metrics.json").write_text(json.dumps({**doc, "surface": {"offset_m": "thick"}}))
    with pytest.raises(InputError) as e:
        run_rig(run)
    assert e.value.source == str(run / "metrics.json") and e.value.field == "surface.offset_m"


def _command(argv):
    from torchtrack.commands import export as cmd

    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    return cmd.run(p.parse_args(argv))


def test_command(tmp_path, rigs, capsys, monkeypatch):
    import torchtrack.cli as cli

    run, _ = make_run(tmp_path, rigs["body"], body=BODY)
    assert _command([str(run), "--format", "BVH", "--iteration", "0"]) == 0
    out = capsys.readouterr().out
    assert "run_iter0.bvh" in out and "metres" in out and "Y-up" in out and "body.json" in out
    assert (run / "export" / "run_iter0.bvh").is_file()
    monkeypatch.setitem(cli.SUBCOMMANDS, "export", "export a run")
    assert cli.main(["export", str(run), "--format", "trc", "--out", str(tmp_path / "a.trc")]) == 0
    assert (tmp_path / "a.trc").is_file()
    assert cli.main(["export", str(run), "--format", "fbx"]) == 2
    assert "format" in capsys.readouterr().err
    # --body overrides the data set's body: the bundled rig does not fit this run's markers
    assert cli.main(["export", str(run), "--format", "csv", "--body", "bundled"]) == 2
    assert "markers.npz" in capsys.readouterr().err
    # the smoothing: the run's own [export] smooth_s (as `track` exported it), else the default; --smooth-s wins
    assert cli.main(["export", str(run), "--format", "csv", "--out", str(tmp_path / "d.csv")]) == 0
    assert "smoothed over time, sigma 15 ms" in capsys.readouterr().out
    doc = json.loads((run / "metrics.json").read_text())
    (run / "metrics.json").write_text(json.dumps({**doc, "config": {"track": {"export": {"smooth_s": 0.0}}}}))
    assert cli.main(["export", str(run), "--format", "csv", "--out", str(tmp_path / "r.csv")]) == 0
    assert "as tracked" in capsys.readouterr().out
    assert cli.main(["export", str(run), "--format", "csv", "--smooth-s", "0.03",
                     "--out", str(tmp_path / "s.csv")]) == 0
    assert "sigma 30 ms" in capsys.readouterr().out
    (run / "metrics.json").write_text(json.dumps({**doc, "config": {"track": {"export": {"smooth_s": -1}}}}))
    assert cli.main(["export", str(run), "--format", "csv"]) == 2
    err = capsys.readouterr().err
    assert "metrics.json (config.track)" in err and "export.smooth_s" in err


def _rewrite(path, **changes):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(path, **arrays)


def test_errors(tmp_path, rigs):
    rig = rigs["bundled"]
    run, poses = make_run(tmp_path, rig, iterations=(0, 1))

    def error(*args, **kw):
        with pytest.raises(InputError) as e:
            export_run(*args, **kw)
        return e.value

    e = error(run, "bvh", iteration=7)
    assert e.source == str(run / "iter7" / "poses.npz") and e.field == "iteration" and "[0, 1]" in e.problem
    e = error(run, "obj")
    assert e.field == "format" and "bvh" in e.problem
    e = error(tmp_path / "nowhere", "bvh")
    assert e.source == str(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    e = error(tmp_path / "empty", "trc")
    assert e.source == str(tmp_path / "empty") and "poses.npz" in e.problem

    p0, p1 = run / "iter0" / "poses.npz", run / "iter1" / "poses.npz"
    names = list(rig.param_names)
    names[7] = "chest_q"
    _rewrite(p1, param_names=np.array(names))
    e = error(run, "bvh")
    assert e.source == str(p1) and e.field == "param_names" and "chest_q" in e.problem
    _rewrite(p1, param_names=np.array(rig.param_names[:-1]), pose=poses[1].numpy()[:, :-1])
    assert error(run, "bvh").field == "param_names"

    bad = poses[0].numpy().copy()
    bad[3, 10] = np.nan
    _rewrite(p0, pose=bad)
    e = error(run, "c3d", iteration=0)
    assert e.source == str(p0) and e.field == "pose" and "frame 3" in e.problem
    _rewrite(p0, pose=poses[0].numpy(), fps=np.float64(0.0))
    assert error(run, "csv", iteration=0).field == "fps"
    _rewrite(p0, fps=np.float64(30.0), world_from_internal=2 * np.eye(3))
    assert error(run, "csv", iteration=0).field == "world_from_internal"
    p0.write_bytes(b"not a zip")
    e = error(run, "trc", iteration=0)
    assert e.source == str(p0) and "not a poses file" in e.problem
    (run / "metrics.json").write_text("{")
    assert error(run, "trc", iteration=1).source == str(run / "metrics.json")
    assert not (run / "export").exists()                              # nothing written on any error

    with pytest.raises(InputError) as e:
        _command([str(run), "--format", "bvh", "--iteration", "5", "--body", "bundled"])
    assert e.value.field == "iteration"

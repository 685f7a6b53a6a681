"""2D keypoints (OpenPose JSON, torchtrack.data.keypoints) and their reprojection modality
(torchtrack.tracking.modalities.keypoints)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from torchtrack.camera import Camera, CameraSet
from torchtrack.camera.calibration import load_calibration
from torchtrack.data.keypoints import (KEYPOINT_SETS, KEYPOINT_SITES, SITE_NAMES, find_keypoint_folder,
                                       keypoint_files, load_keypoints, read_openpose_json)
from torchtrack.rig import Rig
from torchtrack.rig.body import Body
from torchtrack.tracking.modalities.keypoints import (KeypointModality, keypoint_modality_from,
                                                      project_with_jacobian, site_binding)

from inputs import assert_input_error

DEMO = Path(__file__).resolve().parents[1] / "examples" / "pose2sim_demo"
CAMS = ["cam01", "cam02", "cam03", "cam04"]


def folders(root=DEMO):
    return [root / "pose" / f"{c}_json" for c in CAMS]


def person(n, conf=0.9, seed=0):
    """A flat OpenPose keypoint list of n keypoints: x, y, confidence."""
    g = np.random.default_rng(seed)
    xy = g.uniform(100, 900, (n, 2))
    return np.column_stack([xy, np.full(n, conf)]).ravel().tolist()


def write(path, doc):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


# ------------------------------------------------------------------------------------------- the demo's files
def test_demo_keypoints():
    kp = load_keypoints(folders(), list(range(10)))
    assert kp.keypoint_set == "blazepose33" and kp.sites == SITE_NAMES and kp.frames == list(range(10))
    assert kp.uv.shape == (10, 4, len(SITE_NAMES), 2) and kp.conf.shape == (10, 4, len(SITE_NAMES))
    assert kp.uv.dtype == np.float64 and kp.conf.dtype == np.float64
    assert ((kp.conf >= 0) & (kp.conf <= 1)).all()
    detected = kp.conf > 0
    assert detected.mean() > 0.9                                 # MediaPipe reports (almost) every keypoint
    assert np.isfinite(kp.uv[detected]).all() and np.isnan(kp.uv[~detected]).all()
    assert kp.files[3][2] == str(DEMO / "pose" / "cam03_json" / "cam03_000003.json")
    # the numbers themselves: BlazePose index 11 is the left shoulder, 28 the right ankle
    raw = np.asarray(json.loads(Path(kp.files[0][0]).read_text())["people"][0]["pose_keypoints_2d"]).reshape(-1, 3)
    for idx, site in ((11, "lshoulder"), (28, "rankle"), (0, "nose"), (32, "rtoe")):
        j = SITE_NAMES.index(site)
        assert np.array_equal(kp.uv[0, 0, j], raw[idx, :2]) and kp.conf[0, 0, j] == min(raw[idx, 2], 1.0), site
    # inside the portrait frames, the person upright (head above the ankles: smaller v)
    u, v = kp.uv[..., 0][detected], kp.uv[..., 1][detected]
    assert u.min() > 0 and u.max() < 1088 and v.min() > 0 and v.max() < 1920
    nose, ankle = SITE_NAMES.index("nose"), SITE_NAMES.index("rankle")
    assert (kp.uv[:, :, nose, 1] < kp.uv[:, :, ankle, 1]).all()
    # a sub-range of frames; frames beyond the files are undetected, not an error
    part = load_keypoints(folders(), [8, 9, 10, 11])
    assert np.array_equal(part.uv[:2], kp.uv[8:], equal_nan=True) and (part.conf[2:] == 0).all()
    assert part.files[2] == ["", "", "", ""]


def test_keypoint_files_and_folders(tmp_path):
    files = keypoint_files(DEMO / "pose" / "cam02_json")
    assert sorted(files) == list(range(10)) and files[4].name == "cam02_000004.json"
    # OpenPose's own naming: <video>_<12 digits>_keypoints.json; a name without a number is ignored
    d = tmp_path / "pose" / "front_json"
    for name in ("front_000000000007_keypoints.json", "front_000000000012_keypoints.json", "notes.json"):
        write(d / name, {"people": []})
    assert {k: p.name for k, p in keypoint_files(d).items()} == {7: "front_000000000007_keypoints.json",
                                                                 12: "front_000000000012_keypoints.json"}
    assert find_keypoint_folder(tmp_path / "pose", "int_front_img", "front") == d
    (tmp_path / "pose" / "int_side_img").mkdir()
    assert find_keypoint_folder(tmp_path / "pose", "int_side_img", "side") == tmp_path / "pose" / "int_side_img"
    assert find_keypoint_folder(tmp_path / "pose", "int_back_img", "back") is None


# ------------------------------------------------------------------------------------------- one file
def test_most_confident_person_is_chosen(tmp_path):
    a, b, c = person(33, 0.4, 1), person(33, 0.95, 2), person(33, 0.7, 3)
    p = write(tmp_path / "x_000000.json", {"people": [{"pose_keypoints_2d": a}, {"pose_keypoints_2d": b},
                                                      {"pose_keypoints_2d": c}]})
    got = read_openpose_json(p)
    assert got.shape == (33, 3) and np.array_equal(got, np.asarray(b).reshape(-1, 3))
    # confidence counts clipped to [0, 1]: one keypoint at 50 does not outweigh 33 confident ones
    d = person(33, 0.0, 4)
    d[2] = 50.0
    p = write(tmp_path / "y_000000.json", {"people": [{"pose_keypoints_2d": d}, {"pose_keypoints_2d": c}]})
    assert np.array_equal(read_openpose_json(p), np.asarray(c).reshape(-1, 3))


def test_file_without_person(tmp_path):
    p = write(tmp_path / "cam_000000.json", {"version": 1.3, "people": []})
    assert read_openpose_json(p) is None


@pytest.mark.parametrize("doc,field,words", [
    ('{"people": [', None, ["not JSON"]),
    ("\xff\xfe not text", None, ["not JSON"]),
    ({"version": 1.3}, "people", ["missing"]),
    ({"people": {"pose_keypoints_2d": [1, 2, 3]}}, "people", ["missing"]),
    ([1, 2, 3], "people", ["missing"]),
    ({"people": [{"pose_keypoints_2d": [1.0, 2.0, 1.0, 3.0]}]}, "people[0].pose_keypoints_2d", ["triples"]),
    ({"people": [{"pose_keypoints_2d": person(33)}, {"face": []}]}, "people[1].pose_keypoints_2d", ["triples"]),
    ({"people": [{"pose_keypoints_2d": []}]}, "people[0].pose_keypoints_2d", ["triples"]),
    ({"people": ["x"]}, "people[0].pose_keypoints_2d", ["triples"]),
    ({"people": [{"pose_keypoints_2d": ["a", "b", "c"]}]}, "people[0].pose_keypoints_2d", ["numbers"]),
    ({"people": [{"pose_keypoints_2d": [[1, 2], 3, 4]}]}, "people[0].pose_keypoints_2d", ["numbers"]),
    ('{"people": [{"pose_keypoints_2d": [1.0, NaN, 1.0]}]}', "people[0].pose_keypoints_2d", ["NaN"]),
    ('{"people": [{"pose_keypoints_2d": [1.0, 2.0, Infinity]}]}', "people[0].pose_keypoints_2d", ["infinite"]),
])
def test_malformed_files(tmp_path, doc, field, words):
    p = tmp_path / "cam01_000000.json"
    if isinstance(doc, str) and doc.startswith("\xff"):
        p.write_bytes(b"\xff\xfe\x00 not text")
    else:
        write(p, doc)
    assert_input_error(lambda: read_openpose_json(p), p, field, *words)
    # the same through load_keypoints
    assert_input_error(lambda: load_keypoints([tmp_path], [0]), p, field, *words)


def test_unreadable_file(tmp_path):
    p = tmp_path / "cam01_000000.json"
    p.mkdir()                                                     # a folder with a keypoint file's name
    assert_input_error(lambda: read_openpose_json(p), p, None, "cannot read")


# ------------------------------------------------------------------------------------------- several files
def test_undetected_views_and_frames(tmp_path):
    root = tmp_path / "rec"
    for c in CAMS:
        shutil.copytree(DEMO / "pose" / f"{c}_json", root / "pose" / f"{c}_json")
    write(root / "pose" / "cam02_json" / "cam02_000003.json", {"people": []})         # nobody in cam02, frame 3
    (root / "pose" / "cam04_json" / "cam04_000005.json").unlink()                       # no file for cam04, frame 5
    doc = json.loads((root / "pose" / "cam01_json" / "cam01_000000.json").read_text())
    kp_list = doc["people"][0]["pose_keypoints_2d"]
    kp_list[3 * 11 + 2] = 0.0                                                           # lshoulder undetected
    write(root / "pose" / "cam01_json" / "cam01_000000.json", doc)
    kp = load_keypoints(folders(root), list(range(10)))
    ref = load_keypoints(folders(), list(range(10)))
    assert (kp.conf[3, 1] == 0).all() and np.isnan(kp.uv[3, 1]).all()
    assert (kp.conf[5, 3] == 0).all() and kp.files[5][3] == "" and kp.files[3][1].endswith("cam02_000003.json")
    j = SITE_NAMES.index("lshoulder")
    assert kp.conf[0, 0, j] == 0 and np.isnan(kp.uv[0, 0, j]).all()
    keep = np.ones(kp.conf.shape, bool)
    keep[3, 1] = keep[5, 3] = False
    keep[0, 0, j] = False
    assert np.array_equal(kp.conf[keep], ref.conf[keep]) and np.array_equal(kp.uv[keep], ref.uv[keep],
                                                                                equal_nan=True)


def test_no_file_for_the_frames_or_no_person_at_all(tmp_path):
    a, b = tmp_path / "pose" / "a_json", tmp_path / "pose" / "b_json"
    write(a / "a_000000.json", {"people": []})
    write(b / "b_000020.json", {"people": [{"pose_keypoints_2d": person(17)}]})
    assert_input_error(lambda: load_keypoints([a, b], [0, 1, 2]), b, None, "no keypoint file", "0..2")
    write(b / "b_000001.json", {"people": []})
    assert_input_error(lambda: load_keypoints([a, b], [0, 1, 2]), tmp_path / "pose", None, "no person detected")


def test_unknown_keypoint_count(tmp_path):
    p = write(tmp_path / "cam_000000.json", {"people": [{"pose_keypoints_2d": person(18)}]})   # OpenPose COCO-18
    assert_input_error(lambda: load_keypoints([tmp_path], [0]), p, "people[].pose_keypoints_2d", "18 keypoints",
                       "BlazePose 33")


def test_mixed_sets_across_files(tmp_path):
    a, b = tmp_path / "a_json", tmp_path / "b_json"
    write(a / "a_000000.json", {"people": [{"pose_keypoints_2d": person(33)}]})
    write(a / "a_000001.json", {"people": [{"pose_keypoints_2d": person(33)}]})
    write(b / "b_000000.json", {"people": []})
    p = write(b / "b_000001.json", {"people": [{"pose_keypoints_2d": person(25)}]})
    assert_input_error(lambda: load_keypoints([a, b], [0, 1]), p, "people[].pose_keypoints_2d", "25 keypoints",
                       "body25", "blazepose33")
    # a set given in the configuration must match the files
    assert_input_error(lambda: load_keypoints([a], [0], "coco17"), a / "a_000000.json",
                       "people[].pose_keypoints_2d", "33 keypoints", "coco17")
    assert load_keypoints([a], [0, 1], "blazepose33").keypoint_set == "blazepose33"
    assert_input_error(lambda: load_keypoints([a], [0], "openpose"), "configs/recording.toml",
                       "recording.keypoint_set", "'openpose'", "blazepose33")


@pytest.mark.parametrize("name", sorted(KEYPOINT_SETS))
def test_every_set_reads_and_maps_to_existing_sites(tmp_path, name):
    n, mapping = KEYPOINT_SETS[name]
    assert all(0 <= k < n for k in mapping), name
    assert all(s in KEYPOINT_SITES for s in mapping.values()), name
    assert len(set(mapping.values())) == len(mapping), f"{name}: two keypoints on one site"
    for side in ("l", "r"):                                          # the main joints are always there
        for j in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle"):
            assert side + j in mapping.values(), (name, side + j)
    flat = person(n, 0.8, 11)
    write(tmp_path / "v_000000.json", {"people": [{"pose_keypoints_2d": flat}]})
    kp = load_keypoints([tmp_path], [0])
    assert kp.keypoint_set == name
    arr = np.asarray(flat).reshape(-1, 3)
    for k, site in mapping.items():
        assert np.array_equal(kp.uv[0, 0, SITE_NAMES.index(site)], arr[k, :2]), (name, k, site)
    unmapped = [s for s in SITE_NAMES if s not in mapping.values()]
    assert all(kp.conf[0, 0, SITE_NAMES.index(s)] == 0 for s in unmapped)


def test_sites_are_on_rig_links():
    rig = Rig.load()
    for site, (link, offset) in KEYPOINT_SITES.items():
        assert link in rig.link_names, site
        assert len(offset) == 3 and all(abs(v) < 0.25 for v in offset), site
    # the joint-centre sites sit on the rig's own joint points
    pose = torch.zeros(1, rig.n_params)
    li, lo = site_binding(rig, list(SITE_NAMES), KEYPOINT_SITES)
    X = rig.bound_points(pose, li, lo)[0]
    for site, point in (("lknee", "lknee"), ("rwrist", "rwrist"), ("lhip", "lhip"), ("rshoulder", "rshoulder")):
        assert (X[SITE_NAMES.index(site)] - rig.points(pose, [point])[0, 0]).abs().max() < 1e-6, site


# ------------------------------------------------------------------------------------------- the modality
@pytest.fixture(scope="module")
def cameras():
    """The demo's 4 cameras as full-resolution pinhole cameras, plus one with skew."""
    cams = [c.pinhole(1.0, c.width, c.height) for c in load_calibration(DEMO / "calibration" / "Calib.toml")]
    c0 = cams[0]
    K = c0.K.double().clone()
    K[0, 1] = 12.0
    cams.append(Camera("skewed", K, c0.R.double(), c0.t.double(), c0.width, c0.height))
    return CameraSet(cams)


def standing_pose(rig, seed, n=1):
    g = torch.Generator().manual_seed(seed)
    pose = torch.zeros(n, rig.n_params, dtype=torch.float64)
    names = list(rig.param_names)
    pose[:, names.index("root_tz")] = 0.95
    pose[:, names.index("root_rz")] = 0.7
    joints = ~torch.tensor([p.startswith("root_") for p in names])
    lo, hi = rig.lower.double(), rig.upper.double()
    r = torch.rand(n, rig.n_params, generator=g, dtype=torch.float64)
    bent = (lo + (hi - lo) * (0.4 + 0.2 * r)).clamp(-1.0, 1.0)         # moderate angles within the limits
    pose[:, joints] = bent[:, joints]
    pose[:, :3] += 0.1 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    return pose


def test_project_with_jacobian(cameras):
    g = torch.Generator().manual_seed(0)
    X = torch.randn(2, 7, 3, generator=g, dtype=torch.float64) * 0.5 + torch.tensor([0.0, 0.0, 1.0],
                                                                                     dtype=torch.float64)
    uv, D = project_with_jacobian(cameras, X)
    assert uv.shape == (2, 7, len(cameras), 2) and D.shape == (2, 7, len(cameras), 2, 3)
    for c, cam in enumerate(cameras):
        ref, depth = cam.project(X)
        assert (depth > 0).all()
        assert (uv[:, :, c] - ref).abs().max() < 1e-9
    eps = 1e-6
    fd = torch.zeros_like(D)
    for i in range(3):
        dX = torch.zeros(3, dtype=torch.float64)
        dX[i] = eps
        fd[..., i] = (project_with_jacobian(cameras, X + dX)[0] - project_with_jacobian(cameras, X - dX)[0]) / (2 * eps)
    assert (D - fd).abs().max() < 1e-6 * D.abs().max(), float((D - fd).abs().max())


def test_keypoint_modality_jacobian_matches_finite_differences(cameras):
    rig = Rig.load(dtype=torch.float64).with_body(Body({"thigh": 1.1, "forearm": 0.9, "head": 1.05}))
    sites = list(SITE_NAMES)
    pose = standing_pose(rig, 1, n=2)
    li, lo = site_binding(rig, sites, KEYPOINT_SITES)
    X = rig.bound_points(pose, li, lo)
    uv_true, _ = project_with_jacobian(cameras, X)                             # (B, N, C, 2)
    g = torch.Generator().manual_seed(2)
    uv = uv_true.permute(0, 2, 1, 3) + 5.0 * torch.randn(2, len(cameras), len(sites), 2, generator=g,
                                                         dtype=torch.float64)
    conf = 0.2 + 0.8 * torch.rand(2, len(cameras), len(sites), generator=g, dtype=torch.float64)
    uv[0, 1, 3] = float("nan")                                                 # missing keypoints
    conf[1, 2, 5] = 0.0
    mod = keypoint_modality_from(rig, cameras, sites, uv, conf, KEYPOINT_SITES, sigma_px=4.0, min_conf=0.3)
    assert isinstance(mod, KeypointModality)
    pose0 = standing_pose(rig, 3, n=2)                                          # not at the optimum
    res = mod.residuals(pose0)
    B, M = res.r.shape
    assert M == 2 * len(cameras) * len(sites) and res.J.shape == (B, M, rig.n_params) and res.group == 2
    assert torch.isfinite(res.r).all() and torch.isfinite(res.J).all()
    # rows view-major: view c, site n at 2·(c·N + n); weight √conf/σ; zero where missing or below min_conf
    r = res.r.view(B, len(cameras), len(sites), 2)
    Xp = rig.bound_points(pose0, li, lo)
    uvp = project_with_jacobian(cameras, Xp)[0].permute(0, 2, 1, 3)
    use = (conf >= 0.3) & torch.isfinite(uv).all(-1)
    want = torch.where(use[..., None], (uvp - uv.nan_to_num()) * conf.sqrt()[..., None] / 4.0,
                       torch.zeros_like(uvp))
    assert (r - want).abs().max() < 1e-9
    assert (r[0, 1, 3] == 0).all() and (r[1, 2, 5] == 0).all() and not use.all() and use.float().mean() > 0.8
    eps = 1e-6
    fd = torch.zeros_like(res.J)
    for p in range(rig.n_params):
        d = torch.zeros(rig.n_params, dtype=torch.float64)
        d[p] = eps
        fd[:, :, p] = (mod.residuals(pose0 + d, with_jacobian=False).r
                       - mod.residuals(pose0 - d, with_jacobian=False).r) / (2 * eps)
    err = (res.J - fd).abs().max()
    assert err < 1e-5 * res.J.abs().max(), (float(err), float(res.J.abs().max()))
    # reprojection_px: the pixel distance, NaN where missing
    px = mod.reprojection_px(pose0)
    assert px.shape == (B, len(cameras), len(sites))
    assert torch.isnan(px[0, 1, 3]) and torch.isnan(px[1, 2, 5])
    ok = ~torch.isnan(px)
    assert (px[ok] - (uvp - uv).norm(dim=-1)[ok]).abs().max() < 1e-9
    # at the true pose without noise the residuals vanish
    exact = KeypointModality(rig, cameras, li, lo, uv_true.permute(0, 2, 1, 3), torch.ones_like(conf))
    assert exact.residuals(pose, with_jacobian=False).r.abs().max() < 1e-9
    with pytest.raises(ValueError):
        KeypointModality(rig, cameras, li, lo, uv, conf, sigma_px=0.0)


def test_site_binding_scales_with_the_body():
    rig = Rig.load(dtype=torch.float64)
    body = rig.with_body(Body({"head": 1.2, "foot": 0.8, "thigh": 1.3}))
    sites = ["nose", "rtoe", "lheel", "rknee", "lear"]
    _, nominal = site_binding(rig, sites, KEYPOINT_SITES)
    _, scaled = site_binding(body, sites, KEYPOINT_SITES)
    _, unscaled = site_binding(body, sites, KEYPOINT_SITES, nominal=True)
    table = torch.tensor([KEYPOINT_SITES[s][1] for s in sites], dtype=torch.float64)
    assert torch.equal(nominal, table) and torch.equal(unscaled, table)
    assert torch.allclose(scaled[0], table[0] * 1.2) and torch.allclose(scaled[4], table[4] * 1.2)
    assert torch.allclose(scaled[1], table[1] * 0.8) and torch.allclose(scaled[2], table[2] * 0.8)
    assert torch.equal(scaled[3], table[3])                               # a joint centre: no offset

"""S4-synth: sequence structure, determinism, model mismatch, atomic output (small images, short segments)."""

import json

import numpy as np
import pytest
import torch

from torchtrack.core import InputError, apply_overrides, load_config
from torchtrack.rig import Rig
from torchtrack.synth import generate
from torchtrack.synth.generate import plan_scene, prepare_scene, room_draws, synthesize
from torchtrack.synth.sequence import build_s4_motion, parse_segments

SEGMENTS = "walk:40,walk2jog:20,jog:40,balance:260"


def small_cfg(**extra):
    cfg = load_config(None, "s4_synth.toml")
    sets = [f"segments='{SEGMENTS}'", "cameras.width=164", "cameras.height=123", "cameras.focal_px=262.5",
            "checks.measure_every=5"] + [f"{k}={v}" for k, v in extra.items()]
    return apply_overrides(cfg, sets)


def test_parse_segments():
    assert parse_segments("walk:400,walk2jog:30,jog:370,balance:457") == [
        ("walk", 400), ("walk2jog", 30), ("jog", 370), ("balance", 457)]
    with pytest.raises(InputError, match="segments"):
        parse_segments("walk:10,run:5")
    with pytest.raises(InputError, match="order"):
        parse_segments("jog:10,walk:10")


@pytest.fixture(scope="module")
def s4_motion():
    cfg = small_cfg()
    rig = Rig.load()
    motion, labels = build_s4_motion(cfg, rig, np.random.default_rng(1))
    return cfg, rig, motion, np.array(labels)


def test_sequence_structure(s4_motion):
    cfg, rig, motion, labels = s4_motion
    assert motion.pose.shape == (360, len(rig.param_names)) and len(labels) == 360
    assert [(lab, int((labels == lab).sum())) for lab in ("walk", "walk2jog", "jog", "balance")] == [
        ("walk", 40), ("walk2jog", 20), ("jog", 40), ("balance", 260)]
    pose = motion.pose.float()
    speed = (pose[1:, :2] - pose[:-1, :2]).norm(dim=-1) * cfg["fps"]
    walk, jog = speed[labels[1:] == "walk"].mean(), speed[labels[1:] == "jog"].mean()
    assert 0.6 < walk < 1.5 and 2.0 < jog < 3.0  # docs/benchmark.md §3: jogging at 2-3 m/s
    # the locomotion follows the ellipse (root within 25 cm of it: gait sway only)
    a, b = cfg["path"]["semi_major"], cfg["path"]["semi_minor"]
    loco = torch.from_numpy(np.isin(labels, ["walk", "walk2jog", "jog"]))
    x, y = pose[loco, 0], pose[loco, 1]
    r_ell = 1.0 / torch.sqrt((torch.cos(torch.atan2(y, x)) / a) ** 2 + (torch.sin(torch.atan2(y, x)) / b) ** 2)
    assert ((torch.sqrt(x**2 + y**2) - r_ell).abs() < 0.25).all()
    # nothing below the floor; no joint jumps between frames
    for side in ("left", "right"):
        li, loc = rig.sole_points(side)
        assert rig.bound_points(pose, li, loc)[..., 2].min() > -2e-3
    assert (pose[1:, 6:] - pose[:-1, 6:]).abs().max() < 0.35


def test_balance_lifts_each_foot(s4_motion):
    cfg, rig, motion, labels = s4_motion
    stop = int(round(cfg["path"]["stop_s"] * cfg["fps"]))  # the first frames of 'balance' slow to a stand
    bal = motion.pose[labels == "balance"][stop:].float()
    ankles = rig.points(bal, ["lankle", "rankle"])[..., 2]  # (T, 2)
    lifted = ankles - ankles.min(0).values
    assert (lifted[:, 0] > 0.15).any() and (lifted[:, 1] > 0.15).any()
    assert not ((lifted[:, 0] > 0.05) & (lifted[:, 1] > 0.05)).any()  # never both feet up
    # the stance foot stays put while the other is lifted
    one_up = (lifted > 0.1).any(-1)
    stance = rig.points(bal[one_up], ["lankle", "rankle"])
    side = (lifted[one_up, 0] > 0.1).long()  # 1: left up -> right (index 1) is the stance foot
    st = stance[torch.arange(len(side)), side, :2]
    for s in (0, 1):
        sel = st[side == s]
        assert (sel - sel.mean(0)).norm(dim=-1).max() < 0.03


def test_ground_contacts_keep_the_planted_foot_on_the_floor():
    """[path] ground_contacts: a subject with shorter legs than the nominal rig (as make_subject draws them)
    hovers in S4-synth v1; with the option a foot is on the floor at every walking frame and at the jog's
    stances, the jog keeps flight phases, nothing goes below the floor, and only root z changes."""
    from torchtrack.synth.sequence import _lowest_sole

    rig = Rig.load().with_proportions({"left_hip": 0.972, "left_knee": 0.971, "right_hip": 0.99})
    v1, labels = build_s4_motion(small_cfg(**{"path.ground_contacts": "false"}), rig, np.random.default_rng(1))
    v2, _ = build_s4_motion(small_cfg(**{"path.ground_contacts": "true"}), rig, np.random.default_rng(1))
    labels = np.array(labels)
    walk, jog = torch.from_numpy(labels == "walk"), torch.from_numpy(labels == "jog")
    h1, h2 = _lowest_sole(rig, v1.pose), _lowest_sole(rig, v2.pose)
    assert h1[walk].max() > 0.015 and (h1[jog] <= 0.005).float().mean() < 0.05, "v1 hovers (the flaw fixed here)"
    assert h2[walk].max() < 0.005
    on_floor = float((h2[jog] <= 0.005).float().mean())
    assert 0.4 < on_floor < 0.85, on_floor                  # stances on the floor, flight phases kept
    assert h2.min() > -2e-3
    assert torch.equal(v1.pose[:, 6:], v2.pose[:, 6:]) and torch.equal(v1.pose[:, :2], v2.pose[:, :2])
    assert torch.equal(v1.pose[:, 3:6], v2.pose[:, 3:6])


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "s4"
    scene = synthesize(out, small_cfg(**{"segments": "'walk:12,walk2jog:6,jog:12,balance:30'"}), progress=False)
    return out, scene


def test_dataset_files(small_dataset):
    from torchtrack.data import load_dataset, load_groundtruth

    out, scene = small_dataset
    ds = load_dataset(out)
    gt = load_groundtruth(out)
    assert ds.n_frames == 60 and len(ds.cameras) == 4
    assert ds.frames(0).shape == (4, 123, 164, 3)
    assert gt["markers"].shape == (60, 15, 3) and gt["pose"].shape == (60, 34)
    assert list(gt["labels"][:12]) == ["walk"] * 12
    np.testing.assert_allclose(ds.init_pose.numpy(), gt["pose"][0], atol=1e-6)
    init = json.loads((out / "init_pose.json").read_text())
    assert set(init) >= {"param_names", "pose"} and np.asarray(init["pose"]).ndim == 1  # frame 0 only
    d = scene["difficulty"]
    assert all(0.3 <= v <= 0.6 for v in d["bhattacharyya_rgb16"].values())
    written = json.loads((out / "scene.json").read_text())
    assert written["seed"] == scene["seed"] and written["plan"] == scene["plan"]
    # seed 0 meets the ranges with its own room and the configured cameras: the plan keeps both
    plan = scene["plan"]
    assert plan["room_draw"] == 0 and plan["focal_px"] == plan["focal_px_config"] == 262.5
    assert plan["layout"].startswith("benchmark cameras, other segments") and not plan["enforced"]
    assert all(0.31 <= v <= 0.59 for v in plan["predicted"]["bhattacharyya_rgb16"].values())
    assert 0.41 <= plan["predicted"]["height_span_median"] <= 0.69


def test_model_mismatch(small_dataset):
    """The rendered subject is not the nominal rig: its markers differ from the nominal rig's at the same pose,
    by a few centimetres at most (±3 % proportions)."""
    from torchtrack.data import load_groundtruth

    out, _ = small_dataset
    gt = load_groundtruth(out)
    nominal = Rig.load().markers(torch.as_tensor(gt["pose"], dtype=torch.float32))
    diff = (nominal - torch.as_tensor(gt["markers"], dtype=torch.float32)).norm(dim=-1)
    assert 0.002 < diff.mean() < 0.04 and diff.max() < 0.08


def test_deterministic_and_seeded(small_dataset, tmp_path):
    out, _ = small_dataset
    cfg = small_cfg(**{"segments": "'walk:12,walk2jog:6,jog:12,balance:30'"})
    again = tmp_path / "again"
    synthesize(again, cfg, progress=False)
    a = np.load(out / "groundtruth.npz")
    b = np.load(again / "groundtruth.npz")
    np.testing.assert_array_equal(a["markers"], b["markers"])
    assert (out / "images/C2/000007.png").read_bytes() == (again / "images/C2/000007.png").read_bytes()
    other = tmp_path / "other"
    # (the difficulty ranges are checked at full resolution; this tiny scene is only about seeding)
    synthesize(other, apply_overrides(cfg, ["seed=5", "checks.bhattacharyya=[0.0, 1.0]"]), progress=False)
    assert not np.array_equal(np.load(other / "groundtruth.npz")["markers"], a["markers"])


def test_noise_variant_and_other_layouts_warn(tmp_path):
    # 8 frames, 2 cameras: not the benchmark's layout, so the seed's own room and the configured focal length,
    # and a figure outside its range is a warning in scene.json, not a refusal
    cfg = small_cfg(**{"segments": "'walk:4,jog:4'", "cameras.count": "2"})
    noisy = tmp_path / "noisy"
    synthesize(noisy, apply_overrides(cfg, ["noise.sigma=40.0"]), progress=False)
    clean = tmp_path / "clean"
    scene = synthesize(clean, apply_overrides(cfg, ["checks.bhattacharyya=[0.95, 1.0]"]), progress=False)
    from PIL import Image
    a = np.asarray(Image.open(noisy / "images/C1/000002.png")).astype(float)
    b = np.asarray(Image.open(clean / "images/C1/000002.png")).astype(float)
    assert 25 < (a - b).std() < 45  # sigma 40, reduced by clipping at 0 and 255
    assert scene["plan"]["predicted"] is None and not scene["plan"]["enforced"]
    assert any("colour overlap" in w for w in scene["warnings"])
    assert json.loads((clean / "scene.json").read_text())["warnings"] == scene["warnings"]


def test_benchmark_layout_refused_before_rendering(tmp_path, monkeypatch):
    """The benchmark's layout (4 cameras, the full sequence) meets its ranges by construction: a range no room
    can meet is refused by the plan, before any frame is rendered or written, and leaves nothing behind."""
    def no_frames(*args, **kwargs):
        raise AssertionError("a frame was written")
    monkeypatch.setattr(generate, "write_frame_png", no_frames)
    cfg = small_cfg(**{"segments": f"'{generate.BENCHMARK_SEGMENTS}'", "checks.measure_every": "40",
                       "checks.bhattacharyya": "[0.95, 1.0]", "checks.room_draws": "2"})
    assert generate.is_benchmark_layout(cfg)
    bad = tmp_path / "bad"
    with pytest.raises(InputError, match="colour overlap.*before rendering"):
        synthesize(bad, cfg, progress=False)
    assert not list(tmp_path.iterdir())


def test_room_redrawn_deterministically():
    """A seed whose own room misses the colour-overlap range (90417: 0.12-0.24 measured before the plan existed)
    gets the first of its seeded candidate rooms that meets it; the candidates are a function of the seed."""
    assert room_draws(7, 3) == room_draws(7, 3) and room_draws(7, 3)[0] == 7 and len(set(room_draws(7, 3))) == 3
    cfg = small_cfg(**{"seed": "90417", "segments": "'walk:2'", "checks.measure_every": "40"})
    sc = prepare_scene(cfg)   # plans on the seed's benchmark sequence; renders nothing of the data set
    plan = sc.plan
    assert plan["room_draw"] > 0 and plan["room_seed"] == room_draws(plan["candidates"][0]["room_seed"], 64)[
        plan["room_draw"]] == sc.room_seed
    assert any(not 0.31 <= x <= 0.59 for x in plan["candidates"][0]["bhattacharyya_rgb16"])
    assert all(0.31 <= x <= 0.59 for x in plan["predicted"]["bhattacharyya_rgb16"].values())


def test_plan_predicts_the_measured_figures(tmp_path):
    """The pre-render prediction agrees with the post-render measurement: colour overlap (subject-only pass and
    a strided room), subject height (projected vertices) and self-occlusion, on a tiny render of 20 frames."""
    cfg = small_cfg(**{"segments": "'walk:10,jog:10'", "checks.measure_every": "2", "cameras.count": "3",
                       "cameras.width": "328", "cameras.height": "245", "cameras.focal_px": "525.0"})
    scene = synthesize(tmp_path / "d", cfg, progress=False)   # 3 cameras: the seed's own room, unplanned
    sc = prepare_scene(cfg)
    cams, room, plan, _ = plan_scene(apply_overrides(cfg, ["checks.room_draws=1", "checks.height_span=[0.0, 1.0]"]),
                                     sc.subject, sc.cameras, sc.room_seed, sc.renderer,
                                     sc.motion.pose.to(torch.float32), enforce=False)
    assert room == sc.room_seed and cams is sc.cameras
    pred, meas = plan["predicted"], scene["difficulty"]
    for name, v in meas["bhattacharyya_rgb16"].items():
        assert abs(pred["bhattacharyya_rgb16"][name] - v) < 0.01, (name, pred["bhattacharyya_rgb16"][name], v)
    assert abs(pred["height_span_median"] - meas["height_span_median"]) < 0.01
    assert abs(pred["selfocclusion_max_over_cameras_min_over_frames"]
               - meas["selfocclusion_max_over_cameras_min_over_frames"]) < 1e-6

"""Prior allocation (torchtrack/priors.py): tracking priors carried along the DTW paths, MT-mediated pose priors,
confidence weighting, priors.json round trip, per-frame selection, a sequence of S4-synth's length; on DeepMimic
cycles through the real rig and the shipped template database (the poses stand in for a tracked run: nothing here
reads ground truth)."""

import json

import numpy as np
import pytest
import torch

from torchtrack.core import InputError
from torchtrack.priors import (
    KINDS, PriorSpec, active_specs, allocate_priors, corresponding_frames, dumps_priors, frame_coverage,
    load_priors, save_priors,
)
from torchtrack.retrieval.classify import classify_features
from torchtrack.retrieval.database import load_database
from torchtrack.retrieval.features import compute_features_from_poses
from torchtrack.retrieval.priors import transfer_priors
from torchtrack.retrieval.threads import intra_op_threads

FPS = 60.0
TAU = 0.07
PAPER = {"allocation": {"pose_reference": "lowest"}}     # the paper's pose priors (the default is "database")


@pytest.fixture(scope="module")
def rig():
    from torchtrack.rig import Rig
    return Rig.load(dtype=torch.float64)


@pytest.fixture(scope="module")
def db():
    return load_database()


def classify(rig, db, pose):
    with intra_op_threads(1):
        F = compute_features_from_poses(rig, pose[None], FPS)[0]
    return classify_features(db.templates, F, FPS, TAU)


@pytest.fixture(scope="module")
def jog(rig, db):
    from torchtrack.motion.motion import load_deepmimic, tile_cycles, time_scale
    m = tile_cycles(time_scale(load_deepmimic("humanoid3d_run", fps=FPS), 0.75), 6)
    pose = m.pose.to(torch.float64)
    return pose, classify(rig, db, pose)


def by_class(cls):
    out = {}
    for k, h in enumerate(cls.hits):
        out.setdefault(h.class_name, []).append(k)
    return out


def test_tracking_priors_are_the_mt_priors_carried_along_each_hit(jog, db):
    pose, cls = jog
    assert len(cls.hits) >= 4
    specs = allocate_priors(cls, db, FPS, pose)
    tracking = [s for s in specs if s.kind != "pose"]
    want = [(k, *p) for k, h in enumerate(cls.hits) for p in transfer_priors(h, db[h.class_name])]
    assert [(s.source.index, s.kind, s.side, s.start, s.end) for s in tracking] == want
    for s in tracking:
        h = cls.hits[s.source.index]
        assert h.start <= s.start <= s.end <= h.end and s.confidence == 1.0
        assert (s.source.class_name, s.source.cost) == (h.class_name, h.cost) and s.targets is None
    assert {s.kind for s in tracking} >= {"foot_on_ground", "foot_to_front", "hand_to_front", "elbow_bent"}
    # trimming shrinks every range; a frame offset shifts everything
    trimmed = allocate_priors(cls, db, FPS, pose, {"allocation": {"trim_frames": 2, "kinds": ["elbow_bent"]}},
                              first_frame=100)
    full = {(s.source.index, s.side, s.start): s for s in tracking if s.kind == "elbow_bent"}
    assert trimmed and all(s.kind == "elbow_bent" for s in trimmed)
    for s in trimmed:
        f = full[s.source.index, s.side, s.start - 102]
        assert (s.start, s.end) == (f.start + 102, f.end + 98)


def test_pose_priors_come_from_the_lowest_cost_hit_of_the_class(jog, db):
    pose, cls = jog
    specs = [s for s in allocate_priors(cls, db, FPS, pose, PAPER) if s.kind == "pose"]
    assert specs
    angles = pose[:, 6:].numpy()
    for name, members in by_class(cls).items():
        ref = min(members, key=lambda k: cls.hits[k].cost)
        mine = [s for s in specs if s.source.class_name == name]
        higher = [k for k in members if cls.hits[k].cost > cls.hits[ref].cost]
        assert sorted(s.target_hit.index for s in mine) == sorted(higher)
        for s in mine:
            assert s.source.index == ref and s.side == "both"
            h = cls.hits[s.target_hit.index]
            assert (s.start, s.end) == (h.start, h.end) and s.targets.shape == (h.end - h.start + 1, 28)
            r = cls.hits[ref]
            assert (r.start <= s.reference_frames).all() and (s.reference_frames <= r.end).all()
            assert (np.diff(s.reference_frames) > 0).all()
            # the MT aligns the repetitions: targets match the (periodic) motion's own angles within a few
            # degrees, far better than a quarter-cycle shift
            t = np.arange(s.start, s.end + 1)
            err = np.degrees(np.sqrt(((s.targets - angles[t]) ** 2).mean(1))).mean()
            shifted = np.degrees(np.sqrt(((np.roll(s.targets, 8, 0) - angles[t]) ** 2).mean(1))).mean()
            assert err < 6.0 and shifted > 3 * err, (err, shifted)


def test_pose_reference_is_validated(jog, db):
    pose, cls = jog
    for bad in ("mean", "consensus"):
        with pytest.raises(ValueError, match="pose_reference"):
            allocate_priors(cls, db, FPS, pose, {"allocation": {"pose_reference": bad}})


def test_database_pose_priors_are_the_mt_pose_table_along_each_hit(jog, db):
    """[allocation] pose_reference = "database": every hit (the lowest-cost one too) gets the pose table of its
    class's MT at its template columns; the targets do not depend on the tracked poses (a badly tracked run gets
    the same), they follow the motion (the jog clip is the database's run cycle: the targets lie near its angles,
    and a shift by a third of a cycle is far off), and the confidence is the hit's τ margin."""
    pose, cls = jog
    cfg = {"allocation": {"pose_reference": "database"}, "confidence": {"tau_margin": True}}
    specs = [s for s in allocate_priors(cls, db, FPS, pose, cfg) if s.kind == "pose"]
    assert sorted(s.target_hit.index for s in specs) == list(range(len(cls.hits)))
    angles = pose[:, 6:].numpy()
    bad = pose.clone()
    bad[:, 6:] += 0.5
    again = [s for s in allocate_priors(cls, db, FPS, bad, cfg) if s.kind == "pose"]
    for s, b in zip(specs, again):
        h = cls.hits[s.target_hit.index]
        assert s.source == s.target_hit and s.details["reference"] == "database"
        assert s.confidence == pytest.approx(1 - h.cost / TAU)
        np.testing.assert_array_equal(s.targets, b.targets)
        mt = db[h.class_name]
        u = s.reference_frames
        assert (np.diff(u) >= 0).all() and 0 <= u[0] and u[-1] <= mt.expanded()[0].shape[1] - 1
        whole = u == np.round(u)                            # at whole template columns: the table's rows
        assert whole.any()
        rows = mt.poses.numpy()[mt.expanded()[2].numpy()[u[whole].astype(int)], 6:]
        np.testing.assert_allclose(s.targets[whole], rows, atol=1e-12)
        t = np.arange(s.start, s.end + 1)
        err = np.degrees(np.sqrt(((s.targets - angles[t]) ** 2).mean(1))).mean()
        shifted = np.degrees(np.sqrt(((np.roll(s.targets, 8, 0) - angles[t]) ** 2).mean(1))).mean()
        assert err < 8.0 and shifted > 2 * err, (h.class_name, err, shifted)
    # a database without pose tables is refused by name
    from torchtrack.retrieval.database import TemplateDatabase
    from torchtrack.retrieval.templates import MotionTemplate
    plain = TemplateDatabase([MotionTemplate(t.name, t.values, t.weights, t.delta, t.priors) for t in db.templates])
    with pytest.raises(ValueError, match="pose table"):
        allocate_priors(cls, plain, FPS, pose, cfg)


def test_pose_targets_are_the_given_poses_at_the_reference_frames(jog, db):
    pose, cls = jog
    moved = pose.clone()
    moved[:, 6:] += 0.1                                    # the "tracked" angles, not the motion's own
    moved[:, :6] += 5.0                                    # the root is never a target
    a = [s for s in allocate_priors(cls, db, FPS, pose, PAPER) if s.kind == "pose"]
    b = [s for s in allocate_priors(cls, db, FPS, moved, PAPER) if s.kind == "pose"]
    assert len(a) == len(b) > 0
    for sa, sb in zip(a, b):
        np.testing.assert_allclose(sb.targets - sa.targets, 0.1, atol=1e-12)
    h = cls.hits[a[0].target_hit.index]
    f = corresponding_frames(h, cls.hits[a[0].source.index], np.arange(h.start, h.end + 1.0))
    np.testing.assert_allclose(f, a[0].reference_frames)


def test_confidence_from_tau_margin_and_agreement(jog, db):
    pose, cls = jog
    cfg = {**PAPER, "confidence": {"tau_margin": True, "agreement": False}}
    for s in allocate_priors(cls, db, FPS, pose, cfg):
        if s.kind != "pose":
            assert s.confidence == pytest.approx(1 - s.source.cost / TAU)
        else:
            assert s.confidence == pytest.approx((1 - s.source.cost / TAU) * (1 - s.target_hit.cost / TAU))
    # a repetition tracked badly (its joint angles disturbed) disagrees with the others of its class
    name, members = max(by_class(cls).items(), key=lambda kv: len(kv[1]))
    assert len(members) >= 3
    bad = members[-1]
    h = cls.hits[bad]
    noisy = pose.clone()
    g = torch.Generator().manual_seed(0)
    noisy[h.start:h.end + 1, 6:] += 0.4 * torch.randn(h.end - h.start + 1, 28, generator=g, dtype=torch.float64)
    cfg = {"confidence": {"tau_margin": False, "agreement": True}}
    conf = {}
    for s in allocate_priors(cls, db, FPS, noisy, cfg):
        if s.kind != "pose" and s.source.class_name == name:
            conf[s.source.index] = s.details["agreement"]
    assert conf[bad] < 0.5 and min(v for k, v in conf.items() if k != bad) > 0.8, conf
    lone = [k for k, m in by_class(cls).items() if len(m) == 1]
    for s in allocate_priors(cls, db, FPS, pose, {"confidence": {"agreement": True, "lone_agreement": 0.3}}):
        if s.source.class_name in lone and s.kind != "pose":
            assert s.confidence == pytest.approx(0.3)


def test_priors_json_round_trip_and_readability(jog, db, tmp_path):
    pose, cls = jog
    specs = allocate_priors(cls, db, FPS, pose, {"confidence": {"tau_margin": True, "agreement": True}})
    path = save_priors(tmp_path / "iter1" / "priors.json", specs, {"fps": FPS, "tau": TAU})
    back, meta = load_priors(path)
    assert meta == {"fps": FPS, "tau": TAU} and len(back) == len(specs)
    def hit(r):
        return None if r is None else (r.index, r.class_name, r.start, r.end, round(r.cost, 6))

    for a, b in zip(specs, back):
        assert (a.kind, a.side, a.start, a.end) == (b.kind, b.side, b.start, b.end)
        assert hit(a.source) == hit(b.source) and hit(a.target_hit) == hit(b.target_hit)
        assert abs(a.confidence - b.confidence) < 1e-4 and abs(a.source.cost - b.source.cost) < 1e-6
        if a.kind == "pose":
            np.testing.assert_allclose(a.targets, b.targets, atol=1e-6)
            assert b.joint_names == a.joint_names
    lines = path.read_text().splitlines()
    prior_lines = [json.loads(line.strip().rstrip(",")) for line in lines if line.lstrip().startswith('{"kind"')]
    assert len(prior_lines) == len(specs)          # one prior per line, each its own JSON object
    first = prior_lines[0]
    assert list(first)[:6] == ["kind", "side", "start", "end", "confidence", "source"]
    assert set(first["source"]) == {"hit", "class", "start", "end", "cost"}
    assert json.loads(dumps_priors([]))["priors"] == []
    (tmp_path / "bad.json").write_text('{"format": "torchtrack-priors/1", "priors": [{"kind": "knee"}]}')
    with pytest.raises(InputError, match=r"priors\[0\]"):
        load_priors(tmp_path / "bad.json")
    with pytest.raises(InputError, match="not found"):
        load_priors(tmp_path / "none.json")


def _hit_ref(cost, k=0):
    from torchtrack.priors import HitRef
    return HitRef(k, "walk2StepsL", 0, 50, cost)


def test_active_specs_keep_one_per_kind_and_side():
    a = PriorSpec("foot_on_ground", "left", 10, 20, 0.5, _hit_ref(0.03, 0))
    b = PriorSpec("foot_on_ground", "left", 15, 30, 0.8, _hit_ref(0.01, 1))
    c = PriorSpec("foot_on_ground", "right", 10, 20, 0.2, _hit_ref(0.03, 0))
    d = PriorSpec("pose", "both", 15, 16, 1.0, _hit_ref(0.01, 1), targets=np.zeros((2, 28)),
                  reference_frames=np.zeros(2), joint_names=tuple(f"j{i}" for i in range(28)))
    assert active_specs([a, b, c, d], 12) == [a, c]
    assert active_specs([a, b, c, d], 16) == [b, c, d]                 # b (0.8) replaces a (0.5)
    assert active_specs([a, b, c, d], 16, merge=False) == [a, b, c, d]
    assert active_specs([a, b, c], 25) == [b] and active_specs([a, b, c], 31) == []
    args = d.modality_args(16)
    assert args["kind"] == "pose" and args["target"].shape == (28,)
    assert a.modality_args(12)["target"] is None
    cov = frame_coverage([a, b, c], 40)
    assert cov["foot_on_ground/left"].sum() == 21 and cov["foot_on_ground/right"].sum() == 11
    with pytest.raises(ValueError, match="kind"):
        PriorSpec("knee_bent", "left", 0, 1, 1.0, _hit_ref(0.01))
    with pytest.raises(ValueError, match="targets"):
        PriorSpec("pose", "both", 0, 3, 1.0, _hit_ref(0.01), targets=np.zeros((2, 28)))


def test_specs_build_the_tracking_modalities(jog, db, rig):
    from torchtrack.tracking.modalities.priors import build_prior_modality
    import tomllib
    from torchtrack.core.config import CONFIG_DIR
    cfg = tomllib.loads((CONFIG_DIR / "priors.toml").read_text())
    assert set(cfg["modalities"]) == set(KINDS)
    pose, cls = jog
    specs = allocate_priors(cls, db, FPS, pose, cfg)
    t = specs[-1].start + 3                                  # inside a pose prior
    act = active_specs(specs, t)
    assert any(s.kind == "pose" for s in act)
    prev = pose[t - 1:t]
    mods = [build_prior_modality(rig, **s.modality_args(t), previous_pose=prev, dt=1 / FPS,
                                 options=cfg["modalities"][s.kind]) for s in act]
    for m in mods:
        m.update_correspondences(pose[t:t + 1])
        blk = m.residuals(pose[t:t + 1]).validate(1, rig.n_params)
        assert torch.isfinite(blk.r).all()


def test_bad_inputs(jog, db):
    pose, cls = jog
    with pytest.raises(ValueError, match="fps"):
        allocate_priors(cls, db, 50.0, pose)
    with pytest.raises(ValueError, match="poses"):
        allocate_priors(cls, db, FPS, pose[:-1])
    with pytest.raises(ValueError, match=r"confidence\.tau: unknown key"):
        allocate_priors(cls, db, FPS, pose, {"confidence": {"tau": 1}})
    with pytest.raises(ValueError, match="kinds"):
        allocate_priors(cls, db, FPS, pose, {"allocation": {"kinds": ["knee"]}})


def test_classification_and_allocation_of_1257_frames(rig, db):
    """The S4-synth-length path (1257 frames, both confidence components on): every prior lies inside the hit
    it comes from and carries that hit's confidence, c_τ = 1 − cost/τ (γ = 1) computed here from the hit's cost,
    times the agreement (tracking priors) or alone (pose priors); noisy repetitions give unequal confidences."""
    from torchtrack.motion.motion import load_deepmimic, tile_cycles
    T = 1257
    pose = tile_cycles(load_deepmimic("humanoid3d_walk", fps=FPS), 20).pose.to(torch.float64)[:T]
    assert pose.shape[0] == T
    g = torch.Generator().manual_seed(1)                     # joint-angle noise: repetitions of unequal cost
    pose[:, 6:] += 0.05 * torch.randn(T, 28, generator=g, dtype=torch.float64)
    cls = classify(rig, db, pose)
    specs = allocate_priors(cls, db, FPS, pose, {"confidence": {"tau_margin": True, "agreement": True}})
    assert len(cls.hits) > 10 and any(s.kind == "pose" for s in specs)
    assert {s.kind for s in specs} >= {"foot_on_ground", "pose"}
    for s in specs:
        h = cls.hits[s.source.index]
        assert (s.source.class_name, s.source.start, s.source.end) == (h.class_name, h.start, h.end)
        assert 0 <= h.start <= s.start <= s.end <= h.end < T, (s.kind, s.start, s.end, h.start, h.end)
        c_tau = 1.0 - h.cost / TAU
        assert s.details["tau_margin"] == pytest.approx(c_tau, rel=1e-12)
        if s.kind == "pose":
            assert s.confidence == pytest.approx(c_tau, rel=1e-12)
            assert s.targets.shape == (s.end - s.start + 1, 28) and np.isfinite(s.targets).all()
        else:
            a = s.details["agreement"]
            assert 0.0 < a <= 1.0 and s.confidence == pytest.approx(c_tau * a, rel=1e-12)
    assert len({round(s.confidence, 9) for s in specs}) > 1
    # every hit's frames are labelled, by the lowest-cost hit covering them
    for h in cls.hits:
        assert (cls.labels[h.start: h.end + 1] >= 0).all()


def test_prior_truth_script_tells_a_misplaced_prior_from_a_mistimed_one(rig):
    """scripts/prior_truth.py scores priors against a known motion: a foot-on-ground prior on the stance foot
    holds, on the held-up foot it is violated (geometry) but not mistimed (the foot is slow), and a pose prior's
    target error is its offset from the truth."""
    import importlib.util
    from pathlib import Path

    from torchtrack.core import apply_overrides, load_config
    from torchtrack.priors import HitRef
    from torchtrack.synth.sequence import build_s4_motion

    spec = importlib.util.spec_from_file_location("prior_truth", Path(__file__).parents[1] / "scripts/prior_truth.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    cfg = apply_overrides(load_config(None, "s4_synth.toml"),
                          ["segments='walk:40,walk2jog:20,jog:40,balance:260'", "path.ground_contacts=true"])
    motion, labels = build_s4_motion(cfg, rig, np.random.default_rng(1))
    truth = motion.pose.double()
    ankles = rig.points(truth.float(), ["lankle", "rankle"])[..., 2]
    lifted = ankles - ankles[-260:].min(0).values
    bal = torch.arange(len(labels)) >= len(labels) - 260
    def longest_run(mask):                              # (first, last) frame of the longest run of True
        best, start = (0, -1), None
        for t, m in enumerate(mask.tolist() + [False]):
            if m and start is None:
                start = t
            elif not m and start is not None:
                best = max(best, (start, t - 1), key=lambda r: r[1] - r[0])
                start = None
        return best

    left_up, right_up = longest_run(bal & (lifted[:, 0] > 0.15)), longest_run(bal & (lifted[:, 1] > 0.15))
    assert left_up[1] - left_up[0] > 10 and right_up[1] - right_up[0] > 10
    src = HitRef(0, "walk2StepsL", 0, 10, 0.01)
    stance = PriorSpec("foot_on_ground", "left", right_up[0] + 2, right_up[1] - 2, 1.0, src)
    held_up = PriorSpec("foot_on_ground", "left", left_up[0] + 2, left_up[1] - 2, 1.0, src)
    names = [n for n in rig.param_names if not n.startswith("root_")]
    joints = np.array([not n.startswith("root_") for n in rig.param_names])
    a, b = 50, 69
    pose = PriorSpec("pose", "both", a, b, 1.0, src, target_hit=src, joint_names=tuple(names),
                     targets=truth[a:b + 1].numpy()[:, joints] + 0.1, reference_frames=np.arange(a, b + 1.0))
    features = compute_features_from_poses(rig, truth[None].float(), FPS)[0]
    out = mod.score_iteration(rig, truth, truth.numpy(), [stance, held_up, pose],
                              load_config(None, "priors.toml")["modalities"], FPS, list(labels), features)
    fog = out["kinds"]["foot_on_ground"]
    assert fog["frames"] == (stance.end - stance.start + 1) + (held_up.end - held_up.start + 1)
    share = (held_up.end - held_up.start + 1) / fog["frames"]
    # beyond one sigma exactly on the held-up frames (the swaying stance foot tilts a few mm off the floor)
    assert fog["strongly_violated_fraction"] == pytest.approx(share, abs=0.01)
    assert fog["violated_fraction"] == pytest.approx(share, abs=0.01)
    assert fog["mistimed_fraction"] < 0.5 * share                                # ... mostly slow, so not mistimed
    assert out["kinds"]["pose"]["target_rms_deg"] == pytest.approx(np.degrees(0.1), abs=0.1)
    assert out["kinds"]["pose"]["replaced_rms_deg"] == 0.0
    # per class of the hit that gave the target: a second class's prior, 0.3 rad off, is told apart
    other = PriorSpec("pose", "both", 80, 89, 1.0, HitRef(1, "jog2StepsR", 80, 89, 0.01),
                      target_hit=HitRef(1, "jog2StepsR", 80, 89, 0.01), joint_names=tuple(names),
                      targets=truth[80:90].numpy()[:, joints] - 0.3, reference_frames=np.arange(80, 90.0))
    by = mod.score_iteration(rig, truth, truth.numpy(), [pose, other], load_config(None, "priors.toml")["modalities"],
                             FPS, list(labels), features)["kinds"]["pose"]
    assert by["frames"] == 30 and set(by["by_class"]) == {"walk2StepsL", "jog2StepsR"}
    assert by["by_class"]["walk2StepsL"] == {"frames": 20, "target_rms_deg": pytest.approx(np.degrees(0.1), abs=0.1),
                                             "replaced_rms_deg": 0.0}
    assert by["by_class"]["jog2StepsR"]["frames"] == 10
    assert by["by_class"]["jog2StepsR"]["target_rms_deg"] == pytest.approx(np.degrees(0.3), abs=0.1)
    overall = np.degrees(np.sqrt((20 * 0.1 ** 2 + 10 * 0.3 ** 2) / 30))
    assert by["target_rms_deg"] == pytest.approx(overall, abs=0.1)
    # the contact model (only the lowest sole point pushed down) still finds the held-up foot, and only it
    band = apply_overrides(load_config(None, "priors.toml"), ["modalities.foot_on_ground.contact_band=0.0"])
    fog = mod.score_iteration(rig, truth, truth.numpy(), [stance, held_up], band["modalities"], FPS, list(labels),
                              features)["kinds"]["foot_on_ground"]
    assert fog["strongly_violated_fraction"] == pytest.approx(share, abs=0.01)
    assert fog["violated_fraction"] == pytest.approx(share, abs=0.01)

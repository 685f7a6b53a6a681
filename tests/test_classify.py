"""MT classification end to end (docs/retrieval.md §§4–6): the template database, the classify command, prior
transfer; on DeepMimic training cycles through the real rig."""

import json
import math

import numpy as np
import pytest
import torch

from torchtrack.cli import main
from torchtrack.core import InputError, load_config
from torchtrack.retrieval.classify import (
    Hit, classify_features, combine_classifications, compute_mt_cost, contact_lifts, frame_labels, frame_overlap,
    starting_foot_ok,
)
from torchtrack.retrieval.database import (
    CLASS_NAMES, find_lifts, generate_clip, load_database, select_units, two_step_units,
)
from torchtrack.retrieval.features import compute_relational_features, feature_number
from torchtrack.retrieval.io import read_pose_file
from torchtrack.retrieval.priors import transfer_priors
from torchtrack.retrieval.templates import STAR
from torchtrack.retrieval.threads import intra_op_threads


@pytest.fixture(scope="module")
def rig():
    from torchtrack.rig import Rig
    return Rig.load(dtype=torch.float64)


@pytest.fixture(scope="module")
def db():
    return load_database()


@pytest.fixture(scope="module")
def clips():
    from torchtrack.motion.motion import load_deepmimic, tile_cycles, time_scale
    walk = tile_cycles(load_deepmimic("humanoid3d_walk", fps=60.0), 4)
    jog = tile_cycles(time_scale(load_deepmimic("humanoid3d_run", fps=60.0), 0.75), 5)
    return {"walk": walk, "jog": jog}


def features(rig, motion):
    with intra_op_threads(1):
        return compute_relational_features(rig.points(motion.pose)[None], motion.fps)[0]


def test_lifts_and_units():
    row = torch.tensor([1, 1, 0, 0, 0, 1, 1, 0, 1, 0, 0, 0, 1, 1, 0, 0, 0, 0, 1], dtype=torch.bool)
    assert find_lifts(row) == [5, 12, 18]        # the rise at 8 follows a single zero: hysteresis flicker
    F = torch.zeros(41, 19, dtype=torch.bool)
    F[feature_number("footRHighVel") - 1] = row
    assert two_step_units(F) == {"R": [(5, 12), (12, 18)], "L": []}


def test_contact_lifts_find_brief_and_rolling_contacts():
    fps = 60.0
    t = np.arange(240)
    h = np.full(240, 0.30)                          # swing height
    v = np.full(240, 3.0)                           # swing speed
    h[20:60] = 0.02; v[20:60] = 0.1                 # a long walking stance: lift at 60
    h[60:70] = 0.02; v[60:70] = 1.5                 # ... the foot slides along the ground: still on it -> 70
    h[100:104] = 0.03                               # a 4-frame toe-clearance dip in mid-swing: no contact phase
    h[140:148] = 0.01                               # a brief (8-frame) touch-down while moving fast: lift at 148
    h[180:190] = 0.04; v[180:190] = 0.2             # a stance rolling onto the toes: slow and a little raised,
    h[190:196] = 0.09; v[190:196] = 0.3             # ... still on the ground until 196
    assert contact_lifts(h, v, fps) == [70, 148, 196]
    # a raised local ground level (e.g. a stance height offset) is followed by the moving-window floor
    assert contact_lifts(h + 0.2 * (t >= 120), v, fps) == [70, 148, 196]
    with pytest.raises(ValueError):
        contact_lifts(h, v[:-1], fps)


def test_starting_foot_is_the_nearest_lift():
    def hit(name, start):
        return Hit(name, 0, start, start + 50, 0.0, start // 2, start // 2 + 25, np.zeros((0, 2)), np.zeros(0),
                   np.zeros((0, 2)))
    lifts = {"L": [100, 160], "R": [131, 190]}
    hits = [hit("jog2StepsL", 102), hit("jog2StepsR", 102), hit("jog2StepsR", 130), hit("jog2StepsL", 116),
            hit("walk2StepsR", 195), hit("walk2StepsR", 175)]
    # 102: L 2 frames away (ok), R 29; 130: R 1 away; 116: nearest is L at 16 > tolerance; 195: R at 5;
    # 175: L at 15, R at 15 -> no lift within tolerance
    assert starting_foot_ok(hits, lifts, tolerance=6) == [True, False, True, False, True, False]
    assert starting_foot_ok([hit("jog2StepsL", 145)], {"L": [139], "R": [151]}, 6) == [False]   # a tie is wrong


def test_mt_cost_counts_mismatches_outside_stars():
    T = torch.tensor([[1.0, STAR], [0.0, STAR], [1.0, 1.0]], dtype=torch.float64)     # f = 3, n = 2
    w = torch.tensor([1.0, 3.0], dtype=torch.float64)
    Y = torch.tensor([[1, 0], [1, 0], [0, 1]], dtype=torch.bool)                      # L = 2
    c = compute_mt_cost(T, w, Y)
    # column 0: 3 cared-for rows; Y col 0 = (1, 1, 0) mismatches rows 1, 2; Y col 1 = (0, 0, 1): row 0
    # column 1: 1 cared-for row (row 2); Y col 0 mismatches, Y col 1 matches; weight factor (3 + 1)/2
    assert c.flatten().tolist() == pytest.approx([2 / 3 / 2, 1 / 3 / 2, 1 * 2 / 2, 0.0])


def test_shipped_database(db):
    from torchtrack.core import load_config
    from torchtrack.retrieval.database import database_class_names

    cfg = load_config(None, "retrieval.toml")["database"]
    assert db.class_names == database_class_names(cfg) and db.class_names[:6] == list(CLASS_NAMES)
    for t in db.templates[:6]:
        assert 25 <= t.n_columns <= 45 and t.info["n_training"] >= 30
        kinds = {(p.kind, p.side) for p in t.priors}
        assert ("foot_on_ground", "right") in kinds or ("foot_on_ground", "left") in kinds
    for t in db.templates[6:]:
        assert t.info["n_training"] == cfg["units_per_action"] and t.poses is not None
    # foot_on_ground only where the training feet are at the floor: crawling and rolling feet are slow but up
    feet = {t.name: {p.side for p in t.priors if p.kind == "foot_on_ground"} for t in db.templates[6:]}
    assert feet["crawl"] == feet["roll"] == set() and feet["jump"] == feet["kickR"] == {"left", "right"}
    # L and R classes are (nearly) mirror images of each other: learned separately, from mirrored material
    for a, b in (("walk2StepsL", "walk2StepsR"), ("jog2StepsL", "jog2StepsR"), ("kickR", "kickL")):
        m, o = db[a].mirrored().quantized, db[b].quantized
        n = min(m.shape[1], o.shape[1])
        assert (m[:, :n] == o[:, :n]).float().mean() > 0.6


def test_walk_and_jog_are_classified(rig, db, clips):
    for kind, ok in (("walk", {0, 1}), ("jog", {2, 3})):
        res = classify_features(db.templates, features(rig, clips[kind]), 60.0, 0.07)
        assert res.hits and all(h.class_index in ok for h in res.hits), [h.class_name for h in res.hits]
        assert np.isin(res.labels, list(ok)).mean() > 0.8
        # consistent bookkeeping: hit frames are labelled, Δ^min at a hit's end is its cost
        h = res.hits[0]
        assert res.labels[h.start] == h.class_index and res.delta_min[h.end30].item() == pytest.approx(h.cost)


def test_units_of_both_feet_are_found(rig, db, clips):
    """docs/retrieval.md §5's half-open start zone [s - ⌈0.1L⌉, s + ⌈0.5L⌉): on a cyclic walk or jog, the next
    two-step unit of the other foot starts half a unit after a hit, exactly on the upper end of its start zone.
    A closed zone drops every such unit (only one foot's hits, ~94 % of the frames covered)."""
    for kind, names in (("walk", ("walk2StepsL", "walk2StepsR")), ("jog", ("jog2StepsL", "jog2StepsR"))):
        hits = sorted(classify_features(db.templates, features(rig, clips[kind]), 60.0, 0.07).hits,
                      key=lambda h: h.start30)
        assert {h.class_name for h in hits} == set(names), [(h.class_name, h.start30) for h in hits]
        # the feet alternate, and some unit of the other foot starts on an earlier hit's zone end
        assert all(a.class_name != b.class_name for a, b in zip(hits, hits[1:])), [h.class_name for h in hits]
        on_end = [b for a in hits for b in hits if b.class_name != a.class_name
                  and b.start30 == a.start30 + math.ceil(0.5 * (a.end30 - a.start30 + 1))]
        assert on_end, [(h.class_name, h.start30, h.end30) for h in hits]


def test_standing_still_gives_no_hit(rig, db, clips):
    from torchtrack.motion.motion import Motion
    pose = clips["walk"].pose[:1].repeat(240, 1)
    res = classify_features(db.templates, features(rig, Motion(pose, 60.0)), 60.0, 0.07)
    assert res.hits == [] and (res.labels < 0).all()


def test_priors_transfer_to_the_frames_where_they_hold(rig, db, clips):
    F = features(rig, clips["walk"])
    res = classify_features(db.templates, F, 60.0, 0.07)
    checked = 0
    for h in res.hits:
        mt = db.templates[h.class_index]
        for kind, side, s, e in transfer_priors(h, mt):
            assert h.start <= s <= e <= h.end
            if kind == "foot_on_ground":
                row = feature_number("footRHighVel" if side == "right" else "footLHighVel") - 1
                assert (~F[row, s: e + 1]).float().mean() > 0.8    # the foot really rests there
                checked += 1
    assert checked >= 4
    with pytest.raises(ValueError):
        transfer_priors(res.hits[0], db.templates[(res.hits[0].class_index + 2) % 6])


def test_clip_generation_is_deterministic_and_units_are_found(rig):
    from torchtrack.motion.motion import load_deepmimic
    cfg = load_config(None, "retrieval.toml")
    cfg = {**cfg["database"], **cfg["templates"]}
    base = {"walk": load_deepmimic(cfg["walk_clip"], fps=60.0), "jog": load_deepmimic(cfg["run_clip"], fps=60.0)}
    F1, info1 = generate_clip("walk2jog", rig, base, np.random.default_rng([0, 2, 5]), cfg)
    F2, info2 = generate_clip("walk2jog", rig, base, np.random.default_rng([0, 2, 5]), cfg)
    assert torch.equal(F1, F2) and info1 == info2
    F3, _ = generate_clip("walk2jog", rig, base, np.random.default_rng([0, 2, 6]), cfg)
    assert not torch.equal(F1[:, : F3.shape[1]], F3[:, : F1.shape[1]])
    units = select_units("walk2jog", F1, info1, cfg)
    s0, s1 = info1["blend30"]
    for us in units.values():
        for a, b in us:
            assert a <= s0 and b >= s1
    Fw, infow = generate_clip("walk", rig, base, np.random.default_rng([0, 0, 1]), cfg)
    uw = select_units("walk", Fw, infow, cfg)
    assert len(uw["L"]) == len(uw["R"]) == cfg["units_per_clip"]


def _write_npz(path, **arrays):
    np.savez(path, **arrays)
    return str(path)


def test_classify_command_outputs(tmp_path, rig, clips):
    m = clips["jog"]
    src = _write_npz(tmp_path / "poses.npz", pose=m.pose.numpy(), param_names=np.array(rig.param_names),
                     fps=np.array(60.0), frames=np.arange(m.n_frames))
    assert main(["classify", src, "--out", str(tmp_path / "out" / "cls.json"), "--tau", "0.07"]) == 0
    doc = json.loads((tmp_path / "out" / "cls.json").read_text())
    assert doc["tau"] == 0.07 and len(doc["labels"]) == m.n_frames and doc["hits"]
    assert {"class", "start", "end", "cost"} <= set(doc["hits"][0]) and doc["priors"]
    assert all(h["class"].startswith("jog") for h in doc["hits"])
    # a run that starts at data-set frame 100: same hits, numbered from 100
    src = _write_npz(tmp_path / "late.npz", pose=m.pose.numpy(), param_names=np.array(rig.param_names),
                     fps=np.array(60.0), frames=100 + np.arange(m.n_frames))
    assert main(["classify", src, "--out", str(tmp_path / "late"), "--tau", "0.07", "--no-figures"]) == 2
    assert main(["classify", src, "--out", str(tmp_path / "late.json"), "--no-figures"]) == 2   # the input's npz
    assert np.load(src)["pose"].shape == m.pose.shape                    # refused before writing anything
    assert main(["classify", src, "--out", str(tmp_path / "late_cls"), "--tau", "0.07", "--no-figures"]) == 0
    late = json.loads((tmp_path / "late_cls.json").read_text())
    assert late["first_frame"] == 100
    assert [h["start"] - 100 for h in late["hits"]] == [h["start"] for h in doc["hits"]]
    z = np.load(tmp_path / "out" / "cls.npz")
    assert z["deltas"].shape[0] == len(doc["classes"]) == 22
    assert z["delta_min"].shape == z["delta_arg"].shape == z["frames30"].shape
    for fig in ("cls_fig9.png", "cls_fig4.png"):
        assert (tmp_path / "out" / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert doc["ignored_features"] == [] and doc["hybrid_max_overlap"] is None
    # --tracked: as the loop classifies a tracked pass (the config's ignored rows; by default the hybrid, which on
    # mocap keeps the all-feature hits, or the reduced matching alone)
    cfg = load_config(None, "retrieval.toml")["classify"]
    ignore = cfg["tracked_ignore_features"]
    default_hybrid = cfg["hybrid_max_overlap"] if cfg["tracked_hybrid"] else None

    def opts(hybrid):
        return ["--set", f"classify.tracked_hybrid={str(hybrid).lower()}"]

    # the default's hits: mixed (hybrid) or reduced only
    default_ignored = None if default_hybrid is not None else ignore
    for extra, hybrid, ignored in (([], default_hybrid, default_ignored),
                                   (opts(False), None, ignore),
                                   (opts(True), cfg["hybrid_max_overlap"], None)):
        assert main(["classify", src, "--out", str(tmp_path / "tr"), "--tracked", "--no-figures", *extra]) == 0
        tr = json.loads((tmp_path / "tr.json").read_text())
        assert tr["ignored_features"] == ignore and tr["hybrid_max_overlap"] == hybrid and tr["hits"]
        if ignored is not None:
            assert all(h["ignored_features"] == ignored for h in tr["hits"])
        else:
            assert [] in [h["ignored_features"] for h in tr["hits"]]


def test_bad_inputs_are_input_errors(tmp_path, rig, capsys):
    names = np.array(rig.param_names)
    pose = np.zeros((10, len(names)))
    cases = {
        "nofps.npz": dict(pose=pose, param_names=names),
        "nan.npz": dict(pose=np.where(np.arange(10)[:, None] == 3, np.nan, pose), param_names=names, fps=60.0),
        "names.npz": dict(pose=pose, param_names=names[::-1], fps=60.0),
        "shape.npz": dict(pose=pose[:, :5], param_names=names, fps=60.0),
        "frames.npz": dict(pose=pose, param_names=names, fps=60.0, frames=np.arange(10) * 2),
    }
    fields = {"nofps.npz": "fps", "nan.npz": "pose", "names.npz": "param_names", "shape.npz": "pose", "frames.npz": "frames"}
    for fname, arrays in cases.items():
        src = _write_npz(tmp_path / fname, **arrays)
        with pytest.raises(InputError) as e:
            read_pose_file(src, tuple(rig.param_names))
        assert e.value.field == fields[fname] and e.value.source == src
        assert main(["classify", src, "--out", str(tmp_path / "x")]) == 2
    assert "nan.npz: pose: contains NaN" in capsys.readouterr().err
    assert main(["classify", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "x")]) == 2
    src = _write_npz(tmp_path / "ok.npz", pose=pose, param_names=names, fps=60.0)
    assert main(["classify", src, "--out", str(tmp_path / "x"), "--templates", str(tmp_path / "none.json")]) == 2


def test_templates_show(capsys):
    assert main(["templates", "show"]) == 0
    out = capsys.readouterr().out
    assert all(c in out for c in CLASS_NAMES)


def test_ignored_features_leave_the_mt_cost(rig, db, clips):
    F = features(rig, clips["walk"])
    legs = [15, 16, 20, 21, 25, 26, 40, 41]
    spoiled = F.clone()
    spoiled[[f - 1 for f in legs]] = ~spoiled[[f - 1 for f in legs]]      # every leg row of the track wrong
    clean = classify_features(db.templates, F, 60.0, 0.07, ignore=legs)
    full = classify_features(db.templates, spoiled, 60.0, 0.07)
    masked = classify_features(db.templates, spoiled, 60.0, 0.07, ignore=legs)
    assert torch.equal(masked.deltas, clean.deltas)           # the ignored rows do not enter Eq. 5 at all
    assert masked.delta_min.min() < full.delta_min.min() - 0.02
    assert masked.hits and all(h.class_index in (0, 1) for h in masked.hits)
    assert len(full.hits) < len(masked.hits)
    for bad in ([0], [42], ["15"], [True], [1.5]):
        with pytest.raises(ValueError, match="feature numbers"):
            classify_features(db.templates, F, 60.0, 0.07, ignore=bad)


def test_hybrid_keeps_all_feature_hits_and_fills_in_with_reduced_ones(rig, db, clips):
    F = features(rig, clips["walk"])
    legs = [15, 16, 20, 21, 25, 26, 40, 41]
    T = F.shape[1]
    spoiled = F.clone()
    rows = [f - 1 for f in legs]
    spoiled[rows, T // 2:] = ~spoiled[rows, T // 2:]         # the legs of the second half tracked wrong
    full = classify_features(db.templates, spoiled, 60.0, 0.07)
    reduced = classify_features(db.templates, spoiled, 60.0, 0.07, ignore=legs)
    assert full.hits and all(h.ignored == () for h in full.hits)
    assert all(h.ignored == tuple(sorted(legs)) for h in reduced.hits)
    assert max(h.end for h in full.hits) < max(h.end for h in reduced.hits)   # full misses the spoiled half
    both = combine_classifications(full, reduced, 0.5)
    ids = {id(h) for h in both.hits}
    assert all(id(h) in ids for h in full.hits)                 # every all-feature hit is kept
    extra = [h for h in both.hits if h.ignored]
    assert extra and all(frame_overlap(h, full.hits) <= 0.5 * (h.end - h.start + 1) for h in extra)
    left_out = [h for h in reduced.hits if id(h) not in ids]
    assert all(frame_overlap(h, full.hits) > 0.5 * (h.end - h.start + 1) for h in left_out)
    assert (both.labels >= 0).sum() > (full.labels >= 0).sum()  # the reduced hits cover the spoiled half
    assert [h.cost for h in both.hits] == sorted(h.cost for h in both.hits)
    np.testing.assert_array_equal(both.labels, frame_labels(both.hits, T))
    assert torch.equal(both.delta_min, reduced.delta_min)
    assert len(combine_classifications(full, reduced, 1.0).hits) == len(full.hits) + len(reduced.hits)
    none = combine_classifications(full, reduced, 0.0)
    assert all(frame_overlap(h, full.hits) == 0 for h in none.hits if h.ignored)
    assert both.hits[0].to_dict()["ignored_features"] in ([], sorted(legs))
    with pytest.raises(ValueError, match="max_overlap"):
        combine_classifications(full, reduced, 1.5)
    other = classify_features(db.templates, spoiled[:, : T // 2], 60.0, 0.07)
    with pytest.raises(ValueError, match="same sequence"):
        combine_classifications(other, reduced, 0.5)


def test_frame_labels_prefer_the_lowest_cost_hit():
    def hit(c, s, e, cost):
        return Hit(f"c{c}", c, s, e, cost, 0, 0, np.zeros((1, 2), int), np.zeros(1, int), np.zeros((1, 2), int))
    hits = [hit(1, 5, 14, 0.05), hit(0, 0, 9, 0.02)]
    lab = frame_labels(hits, 20)
    assert list(lab[:10]) == [0] * 10 and list(lab[10:15]) == [1] * 5 and list(lab[15:]) == [-1] * 5
    assert frame_overlap(hits[0], [hits[1]]) == 5 and frame_overlap(hits[1], []) == 0

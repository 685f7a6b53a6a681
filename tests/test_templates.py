"""Motion templates (docs/retrieval.md §4, §6): learning, re-balancing, quantization, mirroring, priors."""

import pytest
import torch

from torchtrack.retrieval.features import MIRROR_PERMUTATION, feature_number
from torchtrack.retrieval.templates import (
    STAR, MotionTemplate, MTPrior, contract_weighted_sequence, expand_weighted_sequence, grounded_foot_priors,
    learn_class_template, learn_motion_template, learn_pose_table, mark_mt_priors, quantize_template,
    rebalance_weighted_sequence, warp_onto_reference,
)


def motion(seed=0, n=33, f=41):
    """A Boolean feature matrix (f, n) made of runs of 3-8 frames (like real features at 30 Hz)."""
    g = torch.Generator().manual_seed(seed)
    X = torch.zeros(f, n)
    for r in range(f):
        c, v = 0, bool(torch.rand(1, generator=g) < 0.5)
        while c < n:
            k = int(torch.randint(3, 9, (1,), generator=g))
            X[r, c: c + k] = float(v)
            c, v = c + k, not v
    return X


def warp_columns(n_src, n, power=1.0):
    """(n,) long: the source column of each of n columns along a (possibly non-linear) monotone warp."""
    u = torch.linspace(0, 1, n) ** power
    return torch.round(u * (n_src - 1)).long()


def time_warp(X, n, power=1.0):
    """Resample the columns of X to n columns along a (possibly non-linear) monotone warp."""
    return X[:, warp_columns(X.shape[1], n, power)]


def test_template_of_identical_copies_is_that_motion():
    X = motion(1)
    res = learn_motion_template([X.clone() for _ in range(6)])
    assert torch.equal(res.values, X.double()) and torch.equal(res.weights, torch.ones(33, dtype=torch.float64))
    assert res.errors == [0.0] and res.n_iterations == 1


def test_time_warped_copies_give_the_original_length_class():
    X = motion(2)
    copies = [time_warp(X, n, p) for n, p in [(26, 1.0), (30, 1.2), (33, 1.0), (36, 0.85), (40, 1.0), (33, 1.3)]]
    res = learn_motion_template(copies)
    total = float(res.weights.sum())
    assert abs(total - 33) <= 2 and 30 <= res.values.shape[1] <= 36
    # and it still looks like X: aligned, the template quantizes back to X nearly everywhere
    q = quantize_template(res.values)
    assert ((q == STAR).float().mean() < 0.1)


def test_noisy_copies_average_and_converge():
    X = motion(3)
    g = torch.Generator().manual_seed(0)
    copies = []
    for k in range(8):
        Y = time_warp(X, 28 + k)
        flip = torch.rand(Y.shape, generator=g) < 0.05
        copies.append(torch.where(flip, 1 - Y, Y))
    res = learn_motion_template(copies)
    assert 1 <= res.n_iterations <= 10 and len(res.errors) == res.n_iterations
    assert res.errors[-1] <= res.errors[0] + 1e-12
    # the averaged template is fractional where copies disagree, and its quantization recovers most of X
    q = quantize_template(res.values)
    Xw = time_warp(X, q.shape[1])
    agree = ((q == Xw) | (q == STAR)).float().mean()
    assert agree > 0.9 and (res.values > 0).logical_and(res.values < 1).any()


def test_rebalancing():
    V = torch.ones(1, 7)
    w = torch.tensor([1, 0.5, 0.125, 0.125, 1, 0.25, 0.4], dtype=torch.float64)
    Vc, wc = contract_weighted_sequence(V, w)
    assert wc.tolist() == pytest.approx([1, 0.75, 1.65])         # the trailing 0.65 merges into the column before
    V = torch.tensor([[0.0, 1.0, 1.0]], dtype=torch.float64)
    Ve, we, origin = expand_weighted_sequence(V, torch.tensor([2.5, 0.4, 1.49], dtype=torch.float64))
    assert origin.tolist() == [0, 0, 0, 1, 2] and we.tolist() == pytest.approx([2.5 / 3] * 3 + [0.4, 1.49])
    Vb, wb = rebalance_weighted_sequence(torch.tensor([[0.0, 1.0, 0.0, 1.0]], dtype=torch.float64),
                                         torch.tensor([0.5, 0.5, 2.0, 1.0], dtype=torch.float64))
    assert wb.tolist() == pytest.approx([1.0, 1.0, 1.0, 1.0]) and Vb.tolist() == [[0.5, 0.0, 0.0, 1.0]]
    assert float(wb.sum()) == pytest.approx(4.0)


def test_warping_shares_weight_of_a_column_matched_twice():
    x_l = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    path = torch.tensor([[0, 0], [1, 1], [2, 1]])     # column 1 of l matched to reference columns 1 and 2
    num, ww = warp_onto_reference(x_l, torch.ones(2, dtype=torch.float64), path, 3)
    assert ww.tolist() == [1.0, 0.5, 0.5] and (num / ww).tolist() == [[0.0, 1.0, 1.0]]


def test_quantization():
    v = torch.tensor([[0.0, 0.1, 0.11, 0.5, 0.89, 0.9, 1.0]], dtype=torch.float64)
    assert quantize_template(v, 0.1).tolist() == [[0, 0, STAR, STAR, STAR, 1, 1]]


def _template(seed=4):
    X = motion(seed)
    return learn_class_template("walk2StepsL", [X, time_warp(X, 30), time_warp(X, 36)])


def test_mirroring_twice_is_identity():
    mt = _template()
    mm = mt.mirrored()
    assert mm.name == "walk2StepsR"
    assert torch.equal(mm.values[0], mt.values[1]) and torch.equal(mm.values[24], mt.values[25])
    assert torch.equal(mm.values[8], mt.values[8])        # F9 has no side
    back = mm.mirrored()
    assert back.name == mt.name and torch.equal(back.values, mt.values) and back.priors == mt.priors
    # mirrored priors are the priors of the mirrored template
    assert sorted(mm.priors, key=str) == sorted(mark_mt_priors(mm.quantized), key=str)
    assert len(MIRROR_PERMUTATION) == 41


def phase_poses(n, P=34):
    """(n, P) poses, a smooth distinct function of the motion's phase per parameter (radians)."""
    phase = torch.arange(n, dtype=torch.float64)[:, None] / n
    return torch.sin(2 * torch.pi * phase + torch.arange(P, dtype=torch.float64)[None] * 0.3)


def test_pose_table_carries_each_units_poses_onto_the_template_columns():
    """Time-warped copies of one motion, each with the poses of its own columns: the table at template column i is
    the motion's pose there (the units agree once aligned); one unit's poses off by 1 rad move the median by
    nothing; and the table is what learn_class_template stores, mirrored with the template, serialised with it."""
    X = motion(6)
    P0 = phase_poses(33)
    warps = [warp_columns(33, n, p) for n, p in [(33, 1.0), (28, 1.0), (38, 1.0), (33, 1.2), (36, 0.9)]]
    units, poses = [X[:, w] for w in warps], [P0[w] for w in warps]
    q = quantize_template(X.double())
    table = learn_pose_table(q, units, poses)
    assert table.shape == (33, 34)
    step = float((P0[1:] - P0[:-1]).abs().max())
    assert float((table - P0).abs().max()) <= step + 1e-9           # at most a column's change off
    assert float((table - P0).abs().mean()) < 0.25 * step
    bad = [p.clone() for p in poses]
    bad[1] += 1.0
    assert torch.allclose(learn_pose_table(q, units, bad), table)
    shifted = learn_pose_table(q, units, [torch.roll(p, 8, 0) for p in poses])
    assert float((shifted - P0).abs().mean()) > 5 * float((table - P0).abs().mean()) + 0.1
    with pytest.raises(ValueError, match="length"):
        learn_pose_table(q, units, [p[:-1] for p in poses])
    mt = learn_class_template("walk2StepsL", units, poses=poses)
    assert mt.poses.shape == (mt.n_columns, 34)
    from torchtrack.motion.motion import mirror_pose
    assert torch.equal(mt.mirrored().poses, mirror_pose(mt.poses))
    assert torch.equal(mt.mirrored().mirrored().poses, mt.poses)
    back = MotionTemplate.from_dict(mt.to_dict())
    assert torch.allclose(back.poses, mt.poses, atol=1e-6)
    d = mt.to_dict()
    d["poses"] = d["poses"][:-1]
    with pytest.raises(ValueError, match="poses"):
        MotionTemplate.from_dict(d)
    assert _template().poses is None and "poses" not in _template().to_dict()


def test_priors_are_maximal_runs_of_the_consistent_value():
    q = torch.full((41, 12), STAR, dtype=torch.float64)
    r = feature_number("footRHighVel") - 1
    q[r] = torch.tensor([0, 0, 0, 1, 1, 0, 0, STAR, 0, 0, 0, 0])
    q[feature_number("elbowLBent") - 1, 2:9] = 1
    pri = mark_mt_priors(q, min_columns=3)
    assert [(p.kind, p.side, p.start, p.end) for p in pri] == [
        ("foot_on_ground", "right", 0, 2), ("foot_on_ground", "right", 8, 11), ("elbow_bent", "left", 2, 8)]


def test_serialisation_round_trip():
    mt = _template(5)
    back = MotionTemplate.from_dict(mt.to_dict())
    assert back.name == mt.name and back.priors == mt.priors
    assert torch.allclose(back.values, mt.values, atol=1e-6) and torch.equal(back.quantized, mt.quantized)
    with pytest.raises(ValueError):
        MotionTemplate.from_dict({"name": "x", "values": [[0.0]], "weights": [1.0]})


def test_small_database_build_is_deterministic_and_complete(tmp_path):
    from torchtrack.core import load_config
    from torchtrack.retrieval.database import CLASS_NAMES, TemplateDatabase, build_database

    cfg = load_config(None, "retrieval.toml")
    cfg = {**cfg["database"], **cfg["templates"], "units_per_class": 2, "cycles": 3, "seed": 7, "actions": []}
    db = build_database(cfg)
    assert db.class_names == list(CLASS_NAMES)
    assert all(t.info["n_training"] == 2 for t in db.templates)
    units = db.info["units"]
    assert len(units) == 12 and all(u["seed"][0] == 7 for u in units)
    assert {u["kind"] for u in units if u["class"].startswith("walk2jog")} == {"walk2jog"}
    # deterministic for a config; the database round-trips through its JSON file
    assert build_database(cfg).to_dict() == db.to_dict()
    back = TemplateDatabase.load(db.save(tmp_path / "db.json"))
    assert back.class_names == db.class_names and back.info["units"] == units
    assert all(torch.equal(a.quantized, b.quantized) and a.priors == b.priors
               for a, b in zip(back.templates, db.templates))
    # every template has a pose table of joint angles (root columns 0) within the rig's joint limits
    from torchtrack.rig import Rig
    rig = Rig.load(dtype=torch.float64)
    for t in back.templates:
        assert t.poses.shape == (t.n_columns, rig.n_params) and float(t.poses[:, :6].abs().max()) == 0.0
        assert bool(((t.poses >= rig.lower - 1e-6) & (t.poses <= rig.upper + 1e-6)).all()), t.name


def test_action_classes_parse_and_validate(tmp_path):
    from torchtrack.core import InputError
    from torchtrack.retrieval.database import database_class_names, parse_actions

    kick, jump = parse_actions(["humanoid3d_kick:R", "humanoid3d_jump"])
    assert (kick.name, kick.side, kick.class_names) == ("kick", "R", ["kickR", "kickL"])
    assert (jump.name, jump.side, jump.class_names) == ("jump", "", ["jump"])
    assert parse_actions(["humanoid3d_punch:L"])[0].class_names == ["punchL", "punchR"]
    assert database_class_names({"actions": ["humanoid3d_jump"]})[-1] == "jump"
    import shutil
    from torchtrack.motion.deepmimic import resolve_clip
    own = tmp_path / "my_kick.txt"                                   # a clip file of one's own
    shutil.copy(resolve_clip("humanoid3d_kick"), own)
    assert parse_actions([f"{own}:L"])[0].class_names == ["my_kickL", "my_kickR"]
    for bad, says in ((["humanoid3d_kick:X"], "side"), (["no_such_clip"], "no such clip"),
                      (["humanoid3d_jump", "humanoid3d_jump"], "already taken"), ("humanoid3d_jump", "list"),
                      ([3], "clip")):
        with pytest.raises(InputError, match=says):
            parse_actions(bad)


def test_action_classes_build_and_find_their_held_out_clips_on_the_right_side():
    """Two action classes beside the gait classes: provenance and determinism; a varied kick from seeds no
    training clip used is found as kickR, the mirrored one as kickL (not swapped), and neither as the jump."""
    import numpy as np

    from torchtrack.core import load_config
    from torchtrack.motion.motion import load_deepmimic
    from torchtrack.retrieval.classify import classify_features
    from torchtrack.retrieval.database import CLASS_NAMES, build_database, generate_action_clip, parse_actions

    cfg = load_config(None, "retrieval.toml")
    cfg = {**cfg["database"], **cfg["templates"], "units_per_class": 1, "cycles": 3, "seed": 7,
           "units_per_action": 3, "actions": ["humanoid3d_kick:R", "humanoid3d_jump"]}
    db = build_database(cfg)
    assert db.class_names == list(CLASS_NAMES) + ["kickR", "kickL", "jump"]
    actions = [u for u in db.info["units"] if u["class"] in ("kickR", "kickL", "jump")]
    assert [u["seed"] for u in actions if u["kind"] == "kick"] == [[7, 3, k] for k in range(6)]
    assert all(u["mirrored"] == (u["class"] == "kickL") for u in actions if u["kind"] == "kick")
    assert [u["seed"] for u in actions if u["kind"] == "jump"] == [[7, 4, k] for k in range(3)]
    jump_cols = [u["columns"] for u in actions if u["kind"] == "jump"]
    assert all(0 < a < b for a, b in jump_cols)            # the middle of three tiled cycles, not from column 0
    assert build_database(cfg).to_dict() == db.to_dict()
    kick = parse_actions(["humanoid3d_kick:R"])[0]
    base = load_deepmimic(kick.clip, fps=cfg["fps"])
    for mirrored, want in ((False, "kickR"), (True, "kickL")):
        F, info, pose, (a, b), heights = generate_action_clip(kick, base, np.random.default_rng([99, 3, 0]), cfg,
                                                             mirrored)
        assert info["mirrored"] is mirrored and (a, b) == (0, F.shape[1]) and pose.shape[0] == F.shape[1]
        kicking = 0 if mirrored else 1                            # the kicking foot: right as recorded
        assert heights.shape == (F.shape[1], 2) and 0.0 <= float(heights.min()) < 0.01
        assert float(heights[:, kicking].max()) > 0.8 > 0.1 > float(heights[:, 1 - kicking].max())
        res = classify_features(db.templates, F, 30.0, 0.07)
        labels = np.asarray(res.labels)
        assert np.mean(labels == db.class_names.index(want)) > 0.8, (want, [h.class_name for h in res.hits])
        assert {h.class_name for h in res.hits} == {want}


def test_grounded_foot_priors_keep_only_the_columns_at_the_floor():
    heights = torch.zeros(12, 2)
    heights[4:6, 1] = 0.2            # the right foot off the floor on columns 4-5
    heights[9:, 1] = 0.2             # ... and from column 9 on
    heights[:, 0] = 0.3              # the left foot never at the floor
    priors = [MTPrior("foot_on_ground", "right", 25, 0, 11), MTPrior("foot_on_ground", "left", 26, 2, 8),
              MTPrior("elbow_bent", "left", 8, 0, 11)]
    out = grounded_foot_priors(priors, heights, 0.05, min_columns=3)
    assert out == [MTPrior("foot_on_ground", "right", 25, 0, 3), MTPrior("foot_on_ground", "right", 25, 6, 8),
                   MTPrior("elbow_bent", "left", 8, 0, 11)]
    assert grounded_foot_priors(priors, heights, 0.05, min_columns=4) == [out[0], out[2]]
    assert grounded_foot_priors(priors, torch.zeros(12, 2), 0.05) == priors

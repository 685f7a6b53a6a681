"""Relational features (docs/retrieval.md §§1–3) on a hand-posed stick figure: z up, x forward, right side at -y."""

import math

import pytest
import torch

from torchtrack.retrieval.features import (
    FEATURE_NAMES, MIRROR_PERMUTATION, N_FEATURES, POINT_NAMES, apply_hysteresis, compute_body_lengths,
    compute_feature_values, compute_features_30hz, compute_relational_features, feature_number,
    mirror_feature_rows, smooth_moving_average, smoothing_length, subsample_indices,
)

FPS = 60.0
STAND = {
    "root": (0, 0, 1.0), "lhip": (0, 0.1, 0.95), "rhip": (0, -0.1, 0.95), "lknee": (0, 0.1, 0.5),
    "rknee": (0, -0.1, 0.5), "lankle": (0, 0.1, 0.08), "rankle": (0, -0.1, 0.08), "ltoes": (0.15, 0.1, 0.0),
    "rtoes": (0.15, -0.1, 0.0), "belly": (0, 0, 1.12), "chest": (0, 0, 1.3), "neck": (0, 0, 1.5),
    "head": (0, 0, 1.6), "headtop": (0, 0, 1.75), "lshoulder": (0, 0.2, 1.45), "rshoulder": (0, -0.2, 1.45),
    "lelbow": (0, 0.22, 1.17), "relbow": (0, -0.22, 1.17), "lwrist": (0, 0.23, 0.92), "rwrist": (0, -0.23, 0.92),
    "lfingers": (0, 0.23, 0.83), "rfingers": (0, -0.23, 0.83), "lclavicle": (0, 0, 1.5), "rclavicle": (0, 0, 1.5),
}
IDX = {n: i for i, n in enumerate(POINT_NAMES)}


def stand() -> torch.Tensor:
    return torch.tensor([STAND[n] for n in POINT_NAMES], dtype=torch.float64)


def sequence(modify=None, T=40) -> torch.Tensor:
    """(1, T, 24, 3): the standing pose, frame t changed in place by modify(P, t_seconds)."""
    frames = []
    for t in range(T):
        P = stand()
        if modify is not None:
            modify(P, t / FPS)
        frames.append(P)
    return torch.stack(frames)[None]


def setp(P, name, xyz=None, **axis):
    if xyz is not None:
        P[IDX[name]] = torch.tensor(xyz, dtype=torch.float64)
    for a, v in axis.items():
        P[IDX[name], "xyz".index(a)] = v


def move(P, names, t, velocity):
    for n in names:
        P[IDX[n]] += t * torch.tensor(velocity, dtype=torch.float64)


def features_mid(points):
    F = compute_relational_features(points, FPS)[0]   # (41, T)
    return F[:, 15:25]


def test_table_and_permutation():
    assert N_FEATURES == 41 and len(set(FEATURE_NAMES)) == 41
    assert feature_number("footRHighVel") == 25 and feature_number("footLMovesToFront") == 41
    perm = torch.tensor(MIRROR_PERMUTATION) - 1
    assert torch.equal(perm[perm], torch.arange(41))


def test_standing_still_gives_all_zero():
    F = compute_relational_features(sequence(), FPS)[0]
    assert not F.any(), [FEATURE_NAMES[i] for i in torch.nonzero(F.any(1))[:, 0]]


def _hand_forward(P, t):
    move(P, ["rwrist", "rfingers"], t, (1.5, 0, 0))


def _foot_forward_moving(P, t):
    move(P, ["rankle", "rtoes"], t, (1.5, 0, 0))


CASES = {
    # feature name: (modify, features that must be off at the same time)
    "handRToFrontRelTorso": (_hand_forward, ["handLToFrontRelTorso"]),
    "handLToFrontRelTorso": (lambda P, t: move(P, ["lwrist", "lfingers"], t, (1.5, 0, 0)), ["handRToFrontRelTorso"]),
    "handRRaisedRelSpine": (lambda P, t: setp(P, "rwrist", z=1.7), ["handLRaisedRelSpine"]),
    "handLRaisedRelSpine": (lambda P, t: setp(P, "lwrist", z=1.7), ["handRRaisedRelSpine"]),
    "handRToTopRelSpine": (lambda P, t: move(P, ["rwrist", "rfingers"], t, (0, 0, 1.5)), ["handLToTopRelSpine"]),
    "handLToTopRelSpine": (lambda P, t: move(P, ["lwrist", "lfingers"], t, (0, 0, 1.5)), ["handRToTopRelSpine"]),
    "elbowRBent": (lambda P, t: setp(P, "rwrist", (0.25, -0.22, 1.17)), ["elbowLBent"]),
    "elbowLBent": (lambda P, t: setp(P, "lwrist", (0.25, 0.22, 1.17)), ["elbowRBent"]),
    "handsApartRelShoulders": (lambda P, t: (setp(P, "rwrist", y=-0.6), setp(P, "lwrist", y=0.6)), []),
    "handsMoveTogether": (lambda P, t: move(P, ["lwrist"], t, (0, -1.0, 0)), []),
    "handRMoveApartRelRoot": (lambda P, t: move(P, ["rwrist"], t, (0, -1.0, 0)), ["handLMoveApartRelRoot"]),
    "handLMoveApartRelRoot": (lambda P, t: move(P, ["lwrist"], t, (0, 1.0, 0)), ["handRMoveApartRelRoot"]),
    "handRHighVel": (_hand_forward, ["handLHighVel"]),
    "handLHighVel": (lambda P, t: move(P, ["lfingers"], t, (0, 0, -1.5)), ["handRHighVel"]),
    "footRightBackRelLegLeft": (lambda P, t: move(P, ["rankle", "rtoes"], 1.0, (-0.3, 0, 0)),
                                ["footLeftBackRelLegRight"]),
    # the right foot clearly in front: the LEFT foot is behind the right leg (and F15 is off)
    "footLeftBackRelLegRight": (lambda P, t: move(P, ["rankle", "rtoes"], 1.0, (0.3, 0, 0)),
                                ["footRightBackRelLegLeft"]),
    "footRRaisedRelYBodyMin": (lambda P, t: move(P, ["rankle", "rtoes"], 1.0, (0, 0, 0.5)),
                               ["footLRaisedRelYBodyMin"]),
    "footLRaisedRelYBodyMin": (lambda P, t: move(P, ["lankle", "ltoes"], 1.0, (0, 0, 0.5)),
                               ["footRRaisedRelYBodyMin"]),
    "feetApartRelHips": (lambda P, t: (setp(P, "rankle", y=-0.4), setp(P, "lankle", y=0.4)), []),
    "kneeRBent": (lambda P, t: setp(P, "rankle", (-0.4, -0.1, 0.5)), ["kneeLBent"]),
    "kneeLBent": (lambda P, t: setp(P, "lankle", (-0.4, 0.1, 0.5)), ["kneeRBent"]),
    "footCrossover": (lambda P, t: (setp(P, "rankle", y=0.3), setp(P, "lankle", y=-0.3)), []),
    "feetMoveTogetherRelHips": (lambda P, t: move(P, ["lankle"], t, (0, -1.0, 0)), ["feetMoveApartRelHips"]),
    "feetMoveApartRelHips": (lambda P, t: move(P, ["rankle"], t, (0, -1.0, 0)), ["feetMoveTogetherRelHips"]),
    "footRHighVel": (_foot_forward_moving, ["footLHighVel"]),
    "footLHighVel": (lambda P, t: move(P, ["lankle", "ltoes"], t, (1.5, 0, 0)), ["footRHighVel"]),
    "humerusRAbductRelSpine": (lambda P, t: setp(P, "relbow", (0, -0.48, 1.45)), ["humerusLAbductRelSpine"]),
    "humerusLAbductRelSpine": (lambda P, t: setp(P, "lelbow", (0.28, 0.2, 1.45)), ["humerusRAbductRelSpine"]),
    "femurRAbductRelSpine": (lambda P, t: setp(P, "rknee", (0.45, -0.1, 0.95)), ["femurLAbductRelSpine"]),
    "femurLAbductRelSpine": (lambda P, t: setp(P, "lknee", (0, 0.55, 0.95)), ["femurRAbductRelSpine"]),
    "rootBehindFeetLeftRightNeck": (lambda P, t: setp(P, "root", x=-0.3), []),
    "spineHorizontalRelY": (lambda P, t: setp(P, "neck", (0.5, 0, 1.0)), []),
    "handRLowRelYBodyMin": (lambda P, t: setp(P, "rfingers", z=0.2), ["handLLowRelYBodyMin"]),
    "handLLowRelYBodyMin": (lambda P, t: setp(P, "lfingers", z=0.2), ["handRLowRelYBodyMin"]),
    "shouldersRotatedRightRelHip": (lambda P, t: (setp(P, "lshoulder", x=0.2), setp(P, "rshoulder", x=-0.2)),
                                    ["shouldersRotatedLeftRelHip"]),
    "shouldersRotatedLeftRelHip": (lambda P, t: (setp(P, "lshoulder", x=-0.2), setp(P, "rshoulder", x=0.2)),
                                   ["shouldersRotatedRightRelHip"]),
    # frame 0 stands (body lengths are read there), then the body is squashed to half height
    "bodyExtentRelY": (lambda P, t: P[:, 2].mul_(0.5 if t > 0 else 1.0), []),
    "bodyExtentExtremitiesRelXZ": (lambda P, t: (setp(P, "rwrist", x=0.6), setp(P, "lwrist", x=-0.6)), []),
    "rootHighVel": (lambda P, t: P[:, 0].add_(1.0 * t), ["handRToFrontRelTorso", "footRMovesToFront"]),
    "footRMovesToFront": (_foot_forward_moving, ["footLMovesToFront"]),
    "footLMovesToFront": (lambda P, t: move(P, ["lankle", "ltoes"], t, (1.5, 0, 0)), ["footRMovesToFront"]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_feature_on_constructed_pose(name):
    modify, off = CASES[name]
    F = features_mid(sequence(modify))
    assert F[feature_number(name) - 1].all(), name
    for other in off:
        assert not F[feature_number(other) - 1].any(), (name, other)


def test_every_feature_has_a_positive_case():
    covered = {feature_number(n) for n in CASES}
    assert covered == set(range(1, 42))


def mirror_points(X):
    """Reflect y -> -y and swap the l/r point names: the mirrored motion."""
    swap = []
    for n in POINT_NAMES:
        if n.startswith("l") and ("r" + n[1:]) in IDX:
            swap.append(IDX["r" + n[1:]])
        elif n.startswith("r") and ("l" + n[1:]) in IDX and n != "root":
            swap.append(IDX["l" + n[1:]])
        else:
            swap.append(IDX[n])
    Y = X[:, :, swap].clone()
    Y[..., 1] *= -1
    return Y


def wobbly_motion(T=120, seed=0):
    """Every point oscillates about the standing pose (frame 0 is the standing pose itself, so that left and
    right body lengths agree there) while the body walks forward. The hips and the root share one oscillation:
    F1/2 and F40/41 measure velocities relative to the left hip for both sides, so they are mirror-symmetric
    only when both hips move alike."""
    g = torch.Generator().manual_seed(seed)
    amp = 0.25 * torch.randn(24, 3, generator=g, dtype=torch.float64)
    freq = 0.5 + 2.0 * torch.rand(24, 3, generator=g, dtype=torch.float64)
    for name in ("lhip", "rhip"):
        amp[IDX[name]], freq[IDX[name]] = amp[IDX["root"]], freq[IDX["root"]]
    amp[[IDX["lhip"], IDX["rhip"]], 1] = 0.0
    t = torch.arange(T, dtype=torch.float64)[:, None, None] / FPS
    X = stand()[None] + amp * torch.sin(2 * math.pi * freq * t)
    X[:, :, 0] += 0.8 * t[:, :, 0]   # walk forward a little
    return X[None]


def test_mirroring_the_motion_permutes_the_features():
    X = torch.cat([wobbly_motion(seed=s) for s in range(4)])
    F = compute_relational_features(X, FPS)
    Fm = compute_relational_features(mirror_points(X), FPS)
    assert F.any(-1).sum() > 20     # the test motion switches many features on
    assert torch.equal(mirror_feature_rows(F), Fm)


def test_rotation_and_translation_invariance():
    X = wobbly_motion(seed=7)
    c, s = math.cos(0.7), math.sin(0.7)
    R = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)
    Y = X @ R.T + torch.tensor([3.0, -2.0, 0.0], dtype=torch.float64)
    assert torch.equal(compute_relational_features(X, FPS), compute_relational_features(Y, FPS))


def test_up_axis_is_explicit():
    X = wobbly_motion(seed=3)
    Y = X[..., [0, 2, 1]].clone()     # (x, y, z) -> (x, z, y) then flip to keep it a proper rotation
    Y[..., 2] *= -1                   # (x, y, z) -> (x, -z, y)'s inverse: y-up world, right side at +z
    assert torch.equal(compute_relational_features(X, FPS, up=2), compute_relational_features(Y, FPS, up=1))


def test_body_lengths_from_first_frame():
    L = compute_body_lengths(sequence()[:, :2])
    assert L["hl"].item() == pytest.approx(math.hypot(0.02, 0.28))
    assert L["hw"].item() == pytest.approx(0.2) and L["sw"].item() == pytest.approx(0.4)
    assert L["body_len"].item() == pytest.approx(0.42 + 0.45 + 0.12 + 0.18 + 0.2 + 0.1 + 0.15)


def test_velocity_is_per_second_and_smoothing_window():
    # a hand moving forward at 0.9 m/s: F1's value (velPlane) reads 0.9 whatever the frame rate
    for fps in (30.0, 60.0, 120.0):
        T = int(fps)
        X = torch.stack([stand() for _ in range(T)])[None]
        X[0, :, IDX["rwrist"], 0] = 0.9 * torch.arange(T, dtype=torch.float64) / fps
        v, _ = compute_feature_values(X, fps)
        assert torch.allclose(v[0, 0, 5:-5], torch.tensor(0.9, dtype=torch.float64))
    assert smoothing_length(100, 60) == 6 and smoothing_length(250, 60) == 15 and smoothing_length(None, 60) == 1
    assert smoothing_length(100, 120) == 12 and smoothing_length(10, 30) == 1
    # L = 6, h = 3: output t averages frames [t-2, t+3]; an impulse at 10 reaches outputs 7..12
    x = torch.zeros(20, 1, dtype=torch.float64)
    x[10] = 6.0
    y = smooth_moving_average(x, 6, dim=0)[:, 0]
    assert torch.nonzero(y)[:, 0].tolist() == [7, 8, 9, 10, 11, 12] and torch.allclose(y[7:13], torch.ones(6,
                                                                                    dtype=torch.float64))
    # symmetric padding: frame -1 reads frame 0, frame T reads frame T-1
    x = torch.arange(5, dtype=torch.float64)[:, None]
    assert smooth_moving_average(x, 4, dim=0)[0, 0].item() == pytest.approx((0 + 0 + 1 + 2) / 4)   # h = 2: [t-1, t+2]
    assert smooth_moving_average(x, 4, dim=0)[4, 0].item() == pytest.approx((3 + 4 + 4 + 3) / 4)


def hysteresis_loop(lenient, strict):
    s, out = False, []
    for le, st in zip(lenient.tolist(), strict.tolist()):
        if not s and st:
            s = True
        elif s and not le:
            s = False
        out.append(s)
    return torch.tensor(out)


def test_hysteresis_matches_state_machine():
    g = torch.Generator().manual_seed(1)
    v = torch.cumsum(torch.randn(6, 41, 200, generator=g), -1)
    lenient, strict = v > 0.0, v > 1.0
    out = apply_hysteresis(lenient, strict)
    for b in range(6):
        for f in range(41):
            assert torch.equal(out[b, f], hysteresis_loop(lenient[b, f], strict[b, f]))
    # the documented behaviour: lenient alone never switches on; once on, it stays on while lenient
    le = torch.tensor([1, 1, 1, 1, 1, 0, 1, 1, 1], dtype=torch.bool)
    st = torch.tensor([0, 0, 1, 0, 0, 0, 0, 1, 0], dtype=torch.bool)
    assert apply_hysteresis(le, st).int().tolist() == [0, 0, 1, 1, 1, 0, 0, 1, 1]
    with pytest.raises(ValueError):
        apply_hysteresis(torch.tensor([False]), torch.tensor([True]))


def test_hysteresis_suppresses_flicker_in_a_feature():
    # a hand speed oscillating between 2.2 and 2.7 hl/s (between lenient 2 and strict 2.5): once on, stays on
    X = torch.stack([stand() for _ in range(80)])[None]
    hl = compute_body_lengths(X)["hl"].item()
    t = torch.arange(80, dtype=torch.float64) / FPS
    spd = hl * (2.45 + 0.25 * torch.sign(torch.sin(2 * math.pi * 3 * t)))
    x = torch.cumsum(spd / FPS, 0)
    X[0, :, IDX["rfingers"], 0] = x
    v, _ = compute_feature_values(X, FPS)
    raw = v[0, 12] >= 2.5 * hl
    F = compute_relational_features(X, FPS)[0, 12]
    first = int(torch.nonzero(F)[0])
    assert raw[10:-10].float().mean() < 0.9 and F[first:-8].all()


def test_subsampling_keeps_every_kth_from_frame_0():
    assert subsample_indices(9, 60).tolist() == [0, 2, 4, 6, 8]
    assert subsample_indices(10, 120).tolist() == [0, 4, 8]
    assert subsample_indices(4, 30).tolist() == [0, 1, 2, 3]
    F = compute_features_30hz(wobbly_motion(T=61), FPS)
    assert F.shape == (1, 41, 31)
    assert torch.equal(F, compute_relational_features(wobbly_motion(T=61), FPS)[..., ::2])


def test_bad_input():
    with pytest.raises(Exception):
        compute_relational_features(torch.zeros(1, 10, 23, 3), FPS)
    X = sequence()
    X[0, 3, 0, 0] = float("nan")
    with pytest.raises(Exception, match="NaN"):
        compute_relational_features(X, FPS)

"""Motion: DeepMimic loading and validation, resampling, tiling, ellipse paths, speed, mirroring."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from torchtrack.core import InputError
from torchtrack.motion import (Motion, bend_onto_ellipse, heading, load_deepmimic, lowest_sole_height, mean_speed,
                               mirror, tile_cycles, time_scale, with_speed)
from torchtrack.rig import Rig


@pytest.fixture(scope="module")
def rig():
    return Rig.load(dtype=torch.float64)


@pytest.fixture(scope="module")
def walk():
    return load_deepmimic("humanoid3d_walk")


def max_step(rig, motion):
    """(T-1,) largest per-frame displacement over the 24 feature points."""
    X = rig.points(motion.pose)
    return (X[1:] - X[:-1]).norm(dim=-1).max(-1).values


def test_load_and_floor(rig, walk):
    assert walk.pose.dtype == torch.float64 and walk.pose.shape == (39, 34) and walk.fps == 30
    assert walk.duration == pytest.approx(38 / 30) and walk.meta["loop"]
    for name in ("humanoid3d_run", "walker/turn_left0"):
        m = load_deepmimic(name)
        assert lowest_sole_height(m.pose, rig).min().item() == pytest.approx(0.0, abs=1e-9)
    # upright: head well above the floor, z-up
    assert rig.points(walk.pose, ["headtop"])[:, 0, 2].min() > 1.4
    m60 = load_deepmimic("humanoid3d_walk", fps=60)
    assert m60.fps == 60 and m60.n_frames == 77


def test_load_validation(tmp_path):
    with pytest.raises(InputError, match="no such clip"):
        load_deepmimic("humanoid3d_moonwalk")
    bad = tmp_path / "bad.txt"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="bad.txt: not valid JSON"):
        load_deepmimic(bad)
    bad.write_text(json.dumps({"Loop": "wrap"}))
    with pytest.raises(InputError, match="bad.txt: Frames: missing"):
        load_deepmimic(bad)
    frame = [0.0333] + [0.0] * 3 + [1, 0, 0, 0] * 3 + [1, 0, 0, 0] + [0.0] + [1, 0, 0, 0] * 2 + [0.0]
    frame += [1, 0, 0, 0] + [0.0] + [1, 0, 0, 0] * 2 + [0.0]
    assert len(frame) == 44
    bad.write_text(json.dumps({"Frames": [frame, frame[:-1]]}))
    with pytest.raises(InputError, match=r"bad.txt: Frames\[1\]: expected 44 numbers, got 43"):
        load_deepmimic(bad)
    zero_q = list(frame)
    zero_q[8:12] = [0, 0, 0, 0]
    bad.write_text(json.dumps({"Frames": [frame, zero_q]}))
    with pytest.raises(InputError, match=r"Frames\[1\]\[8:12\]"):
        load_deepmimic(bad)
    bad.write_text(json.dumps({"Frames": [frame, frame]}))
    assert load_deepmimic(bad).n_frames == 2


def test_resample_keeps_originals(rig, walk):
    m60 = walk.resample(60)
    assert m60.n_frames == 2 * walk.n_frames - 1
    assert torch.allclose(m60.pose[::2], walk.pose, atol=1e-12)
    # in-between frames lie between their neighbours (joint positions close to the midpoint)
    X = rig.points(m60.pose)
    mid = 0.5 * (X[0:-2:2] + X[2::2])
    assert (X[1:-1:2] - mid).norm(dim=-1).max() < 0.02
    m20 = walk.resample(20)
    assert m20.n_frames == int(walk.duration * 20) + 1


def test_slerp_not_euler_lerp():
    """A rotation through the Euler wrap (yaw 179° -> -179°) must interpolate the short way."""
    pose = torch.zeros(2, 34, dtype=torch.float64)
    pose[0, 3], pose[1, 3] = math.radians(179), math.radians(-179)
    mid = Motion(pose, 1.0).resample(2.0).pose[1]
    yaw = math.atan2(math.sin(mid[3]), math.cos(mid[3]))
    assert abs(abs(yaw) - math.pi) < 1e-6


def test_tiling_continuity(rig, walk):
    n = walk.n_frames - 1
    tiled = tile_cycles(walk, 4, blend_s=0.4)
    assert tiled.n_frames == 4 * n + 1
    step = max_step(rig, tiled)
    within = max_step(rig, walk).max()
    joins = torch.tensor([k * n - 1 for k in range(1, 4)])
    assert step[joins].max() <= 1.05 * within          # no jump at the joins
    raw = max_step(rig, tile_cycles(walk, 4, blend_s=0.0))
    assert raw[joins].max() > 2 * step[joins].max()     # ... and the blend is what removes it
    # the root keeps advancing: 4 cycles cover ~4x the distance of one
    d1 = (walk.pose[-1, :2] - walk.pose[0, :2]).norm()
    assert (tiled.pose[-1, :2] - tiled.pose[0, :2]).norm().item() == pytest.approx(4 * d1.item(), rel=0.05)


def test_tiling_turning_accumulates_heading():
    turn = load_deepmimic("walker/turn_left0")
    h1 = heading(turn.pose)
    d = h1[-1] - h1[0]
    tiled = tile_cycles(turn, 5)
    h = heading(tiled.pose)
    assert h[-1] - h[0] == pytest.approx(5 * d.item(), abs=0.05)
    # heading is continuous across joins
    assert (h[1:] - h[:-1]).abs().max() < 0.1


def test_ellipse_path(rig):
    walk = tile_cycles(load_deepmimic("walker/0walk_forward"), 8)
    a, b = 2.0, 1.5
    e = bend_onto_ellipse(walk, a, b)
    xy = e.pose[:, :2].numpy()
    phi = np.linspace(0, 2 * np.pi, 4000)
    ell = np.stack([a * np.cos(phi), b * np.sin(phi)], 1)
    dist = np.linalg.norm(xy[:, None] - ell[None], axis=-1).min(1)
    assert dist.max() < 0.05
    # same speed as the straight walk; heading tangent (counter-clockwise: heading ~ polar angle + 90°)
    assert mean_speed(e) == pytest.approx(mean_speed(walk), rel=0.03)
    h = heading(e.pose).numpy()
    pol = np.arctan2(xy[:, 1] / b, xy[:, 0] / a)
    tang = np.arctan2(b * np.cos(pol), -a * np.sin(pol))
    err = np.angle(np.exp(1j * (h - tang)))
    assert np.abs(err).mean() < math.radians(10)
    # joint angles untouched, feet still on the floor
    assert torch.allclose(e.pose[:, 6:], walk.pose[:, 6:], atol=1e-9)
    assert lowest_sole_height(e.pose, rig).min().item() == pytest.approx(0.0, abs=1e-6)


def test_speed_helpers(walk):
    run = load_deepmimic("humanoid3d_run")
    jog = with_speed(tile_cycles(run, 3), 2.5)
    assert mean_speed(jog) == pytest.approx(2.5, rel=0.03) and jog.fps == run.fps
    slow = time_scale(walk, 0.5)
    assert slow.duration == pytest.approx(2 * walk.duration, abs=1 / 30)


def test_mirror(rig, walk):
    assert torch.equal(mirror(mirror(walk)).pose, walk.pose)
    names = list(rig.feature_point_names)
    other = {"l": "r", "r": "l"}
    swap = [other[n[0]] + n[1:] if n[0] in other and other[n[0]] + n[1:] in names else n for n in names]
    X = rig.points(walk.pose, names)
    Xm = rig.points(mirror(walk).pose, swap)
    reflect = torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64)
    assert torch.allclose(Xm, X * reflect, atol=1e-9)

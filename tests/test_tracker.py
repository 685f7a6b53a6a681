"""Tracker: rigid and articulated recovery from rendered images, batch == separate runs, and the `track`
command's outputs (atomic, with an error naming an unreadable frame). Small images, few frames."""

import json
import math
import os
import sys
import threading

import numpy as np
import pytest
import torch

from torchtrack.camera import save_cameras
from torchtrack.rig import Rig
from torchtrack.tracking.colour import ColourConfig
from torchtrack.tracking.modalities.region import RegionConfig
from torchtrack.tracking.tracker import Tracker, TrackerConfig

from scenes import W, make_scene, render_subject

def small_configs(iters=8):
    s = W / 656
    region = RegionConfig(lines_per_link=24, segments=8, scales=(4, 2, 1, 1),
                          sigmas=tuple(x * s for x in (15, 5, 3.5, 1.5)))
    return TrackerConfig(correspondence_iters=iters), region, ColourConfig(bg_band_px=12)


def started_tracker(scene, iters, **kwargs):
    """A Tracker with ``small_configs(iters)`` started on the scene's base pose and images."""
    rig, cams, renderer, _, pose, img = scene
    tc, rc, cc = small_configs(iters)
    tracker = Tracker(rig, cams, tc, rc, cc, renderer=renderer, **kwargs)
    tracker.start(pose[None], img[None])
    return tracker


def moving_frames(scene, n, step_m, joint, step_rad):
    """Images (1, C, H, W, 3) of ``n`` frames of the scene's subject moving ``step_m`` along x and bending
    ``joint`` by ``step_rad`` per frame."""
    rig, cams, renderer, bg, pose, _ = scene
    frames = []
    for t in range(n):
        p = pose.clone()
        p[0] += step_m * t
        p[list(rig.param_names).index(joint)] += step_rad * t
        frames.append(render_subject(rig, cams, p, bg, renderer)[None])
    return frames


def moved(rig, pose, **deltas):
    """A copy of ``pose`` (P,) with the named parameters moved by the given radians / metres."""
    out = pose.clone()
    for name, d in deltas.items():
        out[list(rig.param_names).index(name)] += d
    return out


def marker_error_mm(rig, a, b):
    return 1000 * (rig.markers(a) - rig.markers(b)).norm(dim=-1).mean(-1)


JOINT_PERTURBATION = {"right_hip_x": 0.17, "left_knee": -0.17, "right_shoulder_z": 0.17, "left_elbow": 0.17,
                      "chest_y": 0.10, "left_shoulder_x": -0.17}


@pytest.fixture(scope="module")
def scene():
    return make_scene()


def test_rigid_body_recovers_a_6dof_offset(scene):
    rig, pose = scene[0], scene[4]
    tracker = started_tracker(scene, 6, free_mask=torch.arange(rig.n_params) < 6)
    start = pose.clone()
    start[:6] += torch.tensor([0.05, -0.04, 0.03, 0.10, 0.05, -0.05])       # 5 cm, ~6°
    est, info = tracker.solve(start[None])
    assert marker_error_mm(rig, start, pose) > 60
    assert marker_error_mm(rig, est[0], pose) < 8
    assert (est[0, :3] - pose[:3]).abs().max() < 0.01
    assert (est[0, 3:6] - pose[3:6]).abs().max() < math.radians(1.5)
    assert torch.equal(est[0, 6:], start[6:]), "joints outside the free mask stay put"
    assert info.lm_iterations[0] <= 6 * tracker.cfg.update_iters


def test_articulated_rig_recovers_10_degree_joint_perturbations(scene):
    rig, pose = scene[0], scene[4]
    tracker = started_tracker(scene, 12)
    names = list(rig.param_names)
    start = pose.clone()
    start[:6] += torch.tensor([0.03, -0.02, 0.02, 0.05, 0.0, 0.0])
    for n, v in JOINT_PERTURBATION.items():
        start[names.index(n)] += v
    est, _ = tracker.solve(start[None])
    e0, e1 = marker_error_mm(rig, start, pose), marker_error_mm(rig, est[0], pose)
    assert e0 > 60
    assert e1 < 15, f"marker error {e0:.0f} -> {e1:.0f} mm"
    # the limb ends moved by the perturbed joints come back (joint angles themselves are partly redundant:
    # a twist about a limb's axis does not change its silhouette)
    err = dict(zip(rig.marker_names, (1000 * (rig.markers(est[0]) - rig.markers(pose)).norm(dim=-1)).tolist()))
    moved = dict(zip(rig.marker_names, (1000 * (rig.markers(start) - rig.markers(pose)).norm(dim=-1)).tolist()))
    for m in ("rknee", "rankle", "lankle", "relbow", "rwrist", "lwrist"):
        assert err[m] < 25 and err[m] < moved[m] / 2, (m, moved[m], err[m])


def test_batch_gives_the_same_result_as_separate_runs(scene):
    rig, cams, renderer, bg, pose, img = scene
    names = list(rig.param_names)
    starts = pose.repeat(2, 1)
    starts[0, :3] += torch.tensor([0.03, 0.0, -0.02])
    starts[1, names.index("left_knee")] -= 0.17
    starts[1, names.index("right_shoulder_z")] += 0.17
    tc, rc, cc = small_configs(3)
    # the two problems see different images: problem 1 with image noise
    noisy = (img.float() + 25 * torch.randn(img.shape, generator=torch.Generator().manual_seed(1))).clamp(0, 255)
    images = torch.stack([img, noisy.round().to(torch.uint8)])

    def run(p, im):
        tr = Tracker(rig, cams, tc, rc, cc, renderer=renderer)
        tr.start(pose.repeat(p.shape[0], 1), im)
        return tr.solve(p)[0]

    together = run(starts, images)
    apart = torch.cat([run(starts[:1], images[:1]), run(starts[1:], images[1:])])
    torch.testing.assert_close(together, apart, atol=2e-5, rtol=0)
    assert not torch.allclose(together[0], together[1])


def test_step_tracks_a_moving_subject_with_constant_velocity(scene):
    rig, cams, renderer, bg, pose, _ = scene
    tc, rc, cc = small_configs(4)
    tracker = Tracker(rig, cams, tc, rc, cc, renderer=renderer)
    names = list(rig.param_names)
    truth = []
    for t in range(4):                                  # walk 3 cm per frame along x, swing the left knee
        p = pose.clone()
        p[0] += 0.03 * t
        p[names.index("left_knee")] -= 0.06 * t
        truth.append(p)
    tracker.start(truth[0][None], render_subject(rig, cams, truth[0], bg, renderer)[None])
    for t in range(1, 4):
        est, info = tracker.step(render_subject(rig, cams, truth[t], bg, renderer)[None])
        assert marker_error_mm(rig, est[0], truth[t]) < 15, t
        assert info.lines[0] > 500 and info.ms > 0
    pred = tracker.predict()[0]
    assert abs(float(pred[0] - est[0, 0]) - tc.velocity * 0.03) < 0.01, "prediction continues the velocity"


def test_next_images_prepared_in_a_thread_change_nothing(scene):
    """``step(next_images=...)``: the next frame's colour cells, quantised in the tail thread at the next
    prediction, are those the next step would make itself, so poses and agreements are the same as without;
    cells prepared for other images than the step gets are not used. On Linux the tail thread runs at a lower
    priority (``core.threads.lower_priority``) than the caller."""
    from torchtrack.core.threads import BACKGROUND_NICE

    rig, cams, renderer, bg, pose, _ = scene
    nice = (lambda: os.getpriority(os.PRIO_PROCESS, threading.get_native_id())) if sys.platform.startswith("linux") \
        else (lambda: 0)
    own = nice()
    frames = moving_frames(scene, 5, 0.03, "right_knee", -0.05)
    runs = {}
    for mode in ("plain", "ahead", "wrong"):
        tc, rc, cc = small_configs(2)
        tc.leg_hypothesis_every, tc.leg_hypotheses = 2, ("mirror_left",)
        tracker = Tracker(rig, cams, tc, rc, cc, renderer=renderer)
        threads, quantise = [], tracker.region._cells
        tracker.region._cells = lambda *a: threads.append((threading.current_thread().name, nice())) or quantise(*a)
        nxt = (lambda t: None) if mode == "plain" else \
            (lambda t: frames[t + 1] if mode == "ahead" else frames[t + 1].clone())
        tracker.start(pose[None], frames[0], next_images=nxt(0))
        out = []
        for t in range(1, 4):
            if mode == "ahead":
                assert tracker._ahead is not None and tracker._ahead[0] is frames[t]
            est, info = tracker.step(frames[t], next_images=nxt(t))
            out.append((est, info.agreement, info.pixels, tracker.region.cells.clone()))
            hyp = info.hypotheses                                  # hypotheses at every 2nd frame only
            assert (hyp is None) == (t % 2 == 1), t
            if hyp is not None:
                assert hyp.kinds == ("mirror_left",) and hyp.scores.shape == (1, 1) and hyp.kept.shape == (1,)
                assert torch.equal(hyp.pose, est) and hyp.gain.shape == (1,)
        tracker.close()
        runs[mode] = out
        tail = [n.startswith("torchtrack-tail") for n, _ in threads]
        lowered = min(19, own + BACKGROUND_NICE) if sys.platform.startswith("linux") else own
        assert [p for _, p in threads] == [lowered if t else own for t in tail], threads
        assert tail == ([False] + [True] * 4 if mode == "ahead" else [False] * 4 if mode == "plain"
                        else [False] + [True, False] * 3 + [True]), (mode, threads)
    for mode in ("ahead", "wrong"):
        for a, b in zip(runs["plain"], runs[mode]):
            for x, y in zip(a, b):
                assert torch.equal(x, y), mode
    with pytest.raises(ValueError, match="cells"):
        tracker.region.set_images(frames[0], torch.zeros(1, 1, 2, 2, dtype=torch.int16))


# ---------------------------------------------------------------------------------------------- command
def write_dataset(root, rig, cams, poses, bg, renderer):
    from torchtrack.data import save_groundtruth, save_init_pose, write_frame_png

    for c in cams:
        (root / "images" / c.name).mkdir(parents=True)
    for t, p in enumerate(poses):
        img = render_subject(rig, cams, p, bg, renderer)
        for c, cam in enumerate(cams):
            write_frame_png(root / "images" / cam.name / f"{t:06d}.png", img[c])
    save_cameras(root / "cameras.json", cams, 60.0)
    save_init_pose(root / "init_pose.json", poses[0], rig.param_names)
    save_groundtruth(root, rig.markers(torch.stack(poses)), rig.marker_names, torch.stack(poses), rig.param_names,
                     ["walk"] * len(poses), 60.0)


def test_track_command_writes_outputs_and_keeps_them_on_error(scene, tmp_path, capsys):
    from torchtrack.cli import main

    rig, cams, renderer, bg, pose, _ = scene
    poses = [pose + torch.eye(rig.n_params)[0] * 0.02 * t for t in range(3)]
    ds = tmp_path / "ds"
    write_dataset(ds, rig, cams, poses, bg, renderer)
    run = tmp_path / "run"
    # the scene is rendered with the rig's own surface; at 200×150 (under 1 px per cm) the first-frame estimate
    # of [surface] runs about a pixel outward (tracking/surface.py), so the surface is given
    small = ["--set", "region.scales=[4, 2, 1]", "--set", "region.sigmas=[4.5, 1.5, 1.0]",
             "--set", "colour.bg_band_px=12", "--set", "tracker.correspondence_iters=3", "--set", "surface.offset=0"]
    assert main(["track", str(ds), "--out", str(run), "--no-progress", *small]) == 0
    assert json.loads((run / "metrics.json").read_text())["surface"]["offset_m"] == 0.0
    with np.load(run / "iter0" / "poses.npz") as z:
        assert z["pose"].shape == (3, rig.n_params) and list(z["param_names"]) == list(rig.param_names)
        assert float(z["fps"]) == 60.0
    with np.load(run / "iter0" / "markers.npz") as z:
        assert z["markers"].shape == (3, 15, 3) and list(z["marker_names"]) == list(rig.marker_names)
    metrics = json.loads((run / "metrics.json").read_text())
    it0 = metrics["iterations"][0]
    assert it0["iteration"] == 0 and len(it0["per_frame_mm"]) == 3 and it0["max_mm"] < 15
    assert metrics["timing"]["track_ms_per_frame"] > 0
    assert any(f.name.startswith("events") for f in (run / "tb" / "iter0").iterdir())
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    events = EventAccumulator(str(run / "tb" / "iter0"), size_guidance={"images": 0})
    events.Reload()
    shots = events.Images("overlay/views")                       # every 25 frames: frame 0 of these 3
    assert [e.step for e in shots] == [0] and shots[0].width == len(cams) * cams[0].width
    assert sorted(p.suffix for p in (run / "export").iterdir()) == [".bvh", ".c3d", ".csv", ".trc"]  # by default
    capsys.readouterr()

    before = {p: p.read_bytes() for p in (run / "iter0").iterdir()} | {run / "metrics.json": (run / "metrics.json").read_bytes()}
    bad = ds / "images" / cams[1].name / "000002.png"
    bad.write_bytes(bad.read_bytes()[:200])            # header intact, data truncated
    assert main(["track", str(ds), "--out", str(run), "--no-progress", "--overwrite", *small]) == 2
    assert "000002.png" in capsys.readouterr().err
    after = {p: p.read_bytes() for p in (run / "iter0").iterdir()} | {run / "metrics.json": (run / "metrics.json").read_bytes()}
    assert after == before, "earlier outputs intact"
    assert not [f for f in os.listdir(run / "iter0") if f.endswith(".tmp")]
    assert main(["track", str(ds), "--out", str(run), "--iterations", "-1"]) == 2
    assert "--iterations" in capsys.readouterr().err
    assert main(["track", str(ds), "--out", str(run), "--initial", str(run)]) == 2    # --initial needs iterations
    assert "--initial" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- temporal
def test_temporal_term_pulls_only_toward_the_prediction_and_in_its_units():
    from torchtrack.tracking.modalities.temporal import temporal_modality
    from torchtrack.tracking.solver import levenberg_marquardt

    rig = Rig.load()
    names = list(rig.param_names)
    target = torch.randn(2, rig.n_params, generator=torch.Generator().manual_seed(0)).double() * 0.2
    mod = temporal_modality(names, sigma_deg=4.0)           # root translation free
    mod.set_target(target)
    pose = target.clone()
    pose[0, names.index("left_knee")] += math.radians(8.0)
    pose[1, names.index("root_tx")] += 0.3
    res = mod.residuals(pose)
    assert res.r.shape == (2, rig.n_params - 3) and res.J.shape == (2, rig.n_params - 3, rig.n_params)
    assert res.r[0].abs().max() == pytest.approx(2.0)           # 8° at σ = 4°
    assert res.r[1].abs().max() < 1e-12, "the root translation is not constrained"
    # a linear problem: one Gauss-Newton step lands on the prediction (translation untouched)
    est, _ = levenberg_marquardt(pose, [mod], 1, mode="gn")
    torch.testing.assert_close(est[:, 3:], target[:, 3:])
    torch.testing.assert_close(est[:, :3], pose[:, :3])
    with pytest.raises(ValueError, match="sigma_deg"):
        temporal_modality(names, sigma_deg=0.0)


def test_tracker_sets_the_temporal_target_to_its_prediction(scene):
    rig, cams, renderer, bg, pose, img = scene
    tc, rc, cc = small_configs(2)
    tc.temporal_sigma_deg = 5.0
    tracker = Tracker(rig, cams, tc, rc, cc, renderer=renderer)
    assert tracker.temporal is not None and tracker.temporal in tracker.modalities
    tracker.start(pose[None], img[None])
    tracker.step(img[None])
    pred = tracker.predict()
    tracker.step(img[None])
    torch.testing.assert_close(tracker.temporal.target, pred)


# ---------------------------------------------------------------------------------------------- hypotheses
def test_uncrossed_legs_swaps_knees_and_ankles_and_the_image_score_prefers_the_truth(scene):
    from torchtrack.tracking.hypotheses import leg_mask, uncrossed_legs

    rig, pose = scene[0], scene[4]
    tracker = started_tracker(scene, 2)
    alt = uncrossed_legs(rig, pose[None], tracker.lower, tracker.upper)
    names = list(rig.marker_names)
    m0, m1 = rig.markers(pose[None])[0], rig.markers(alt)[0]
    for a, b in (("lankle", "rankle"), ("rankle", "lankle"), ("lknee", "rknee")):
        assert (m1[names.index(a)] - m0[names.index(b)]).norm() < 0.04, a
    legs = leg_mask(rig.param_names)
    assert legs.sum() == 14
    torch.testing.assert_close(alt[0, ~legs], pose[~legs])
    s_true, s_alt = tracker.region.image_score(pose[None]), tracker.region.image_score(alt)
    assert s_true.shape == (1,) and s_true[0] > s_alt[0], "the true split explains the images better"


def test_mirrored_leg_copies_the_other_leg_and_the_better_hypothesis_is_kept(scene):
    from torchtrack.motion.motion import mirror_pose
    from torchtrack.tracking.hypotheses import leg_param_mask, mirrored_leg

    rig, pose = scene[0], scene[4]
    tracker = started_tracker(scene, 2)
    names = list(rig.param_names)
    left = leg_param_mask(names, "left")
    assert left.sum() == 7 and not (left & leg_param_mask(names, "right")).any()
    alt = mirrored_leg(rig, pose[None], "left", tracker.lower, tracker.upper)[0]
    torch.testing.assert_close(alt[~left], pose[~left])
    torch.testing.assert_close(alt[left], mirror_pose(pose)[left])
    # the markers: without the root's yaw the body's sagittal plane is the world x-z plane, and the left ankle
    # lands at the mirror image (y -> -y about the pelvis) of the right one
    upright = pose.clone()
    upright[names.index("root_rz")] = 0.0
    m = rig.markers(mirrored_leg(rig, upright[None], "left", tracker.lower, tracker.upper))[0]
    mn = list(rig.marker_names)
    la, ra, pel = (m[mn.index(n)] for n in ("lankle", "rankle", "pelvis"))
    torch.testing.assert_close(la - pel, (ra - pel) * torch.tensor([1.0, -1.0, 1.0]), atol=1e-5, rtol=0)
    # a lost left leg (swung out): the tracker keeps whichever of it and the refined hypothesis scores higher
    lost = pose.clone()
    lost[names.index("left_hip_x")] += 0.9
    lost[names.index("left_knee")] -= 0.8
    tracker.cfg.leg_hypotheses = ("mirror_left",)
    best, switched = tracker.try_leg_hypotheses(lost[None])
    s_best, s_lost = tracker.region.image_score(best), tracker.region.image_score(lost[None])
    assert switched == 1.0 and s_best[0] > s_lost[0]


def test_a_hypothesis_is_kept_only_where_it_wins_by_more_than_the_margin(scene):
    rig, pose = scene[0], scene[4]
    names = list(rig.param_names)
    lost = pose.clone()[None]
    lost[0, names.index("left_hip_x")] += 0.9                     # the left leg swung out
    lost[0, names.index("left_knee")] -= 0.8
    tracker = started_tracker(scene, 2)
    tracker.cfg.leg_hypotheses = ("mirror_left",)
    alt, s_alt = tracker.solve_and_score(tracker.leg_hypothesis("mirror_left", lost))
    s_lost = tracker.region.image_score(lost)
    gain = float((s_alt - s_lost) / s_lost.abs())
    assert gain > 0.01, "the refined hypothesis explains the images clearly better"
    tracker.cfg.hypothesis_margin = 0.9 * gain
    got, switched = tracker.try_leg_hypotheses(lost)
    assert switched == 1.0 and torch.equal(got, alt)
    tracker.cfg.hypothesis_margin = 1.1 * gain
    got, switched = tracker.try_leg_hypotheses(lost)
    assert switched == 0.0 and torch.equal(got, lost)
    # the "uncrossed" hypothesis has a margin of its own, which leaves the others alone
    tracker.cfg.hypothesis_margin, tracker.cfg.uncrossed_margin = 0.0, 1.1 * gain
    choice = tracker.choose_leg_hypothesis(lost)
    assert choice.kept.tolist() == [0] and torch.equal(choice.pose, alt)
    with pytest.raises(ValueError, match="hypothesis_margin"):
        TrackerConfig(hypothesis_margin=-0.01)
    with pytest.raises(ValueError, match="uncrossed_margin"):
        TrackerConfig(uncrossed_margin=-0.01)


def test_the_uncrossed_margin_holds_back_only_the_uncrossed_hypothesis(scene):
    from torchtrack.tracking.hypotheses import uncrossed_legs

    rig, pose = scene[0], scene[4]
    tracker = started_tracker(scene, 2)
    crossed = uncrossed_legs(rig, pose[None], tracker.lower, tracker.upper)      # each hip to the other foot
    tracker.cfg.leg_hypotheses = ("uncrossed",)
    free = tracker.choose_leg_hypothesis(crossed)
    assert free.kept.tolist() == [0] and float(free.gain[0]) > 0, "uncrossing the crossed legs explains more"
    tracker.cfg.hypothesis_margin = 2.0 * float(free.gain[0])                  # not this hypothesis's margin
    assert torch.equal(tracker.choose_leg_hypothesis(crossed).pose, free.pose)
    tracker.cfg.hypothesis_margin, tracker.cfg.uncrossed_margin = 0.0, 1.1 * float(free.gain[0])
    held = tracker.choose_leg_hypothesis(crossed)
    assert held.kept.tolist() == [-1] and torch.equal(held.pose, crossed)
    torch.testing.assert_close(held.gain, free.gain)                          # the gain is logged all the same


def exhaustive_leg_hypotheses(tracker, pose):
    """The reference choice: every hypothesis refined fully, each kept against the pose the ones before it left."""
    best, score = pose, tracker.region.image_score(pose)
    for kind in tracker.cfg.leg_hypotheses:
        alt, _ = tracker.solve(tracker.leg_hypothesis(kind, pose))
        s = tracker.region.image_score(alt)
        best = torch.where((s > score)[:, None], alt, best)
        score = torch.maximum(s, score)
    return best


def test_the_kept_hypothesis_is_the_best_of_all_and_beats_the_tracked_pose(scene):
    rig, pose = scene[0], scene[4]
    names = list(rig.param_names)
    lost = pose.repeat(2, 1)
    lost[0, names.index("left_hip_x")] += 0.9                     # problem 0: the left leg swung out
    lost[0, names.index("left_knee")] -= 0.8
    lost[1, names.index("right_knee")] -= 0.3                     # problem 1: a small error on the right
    tracker = started_tracker(scene, 3)
    tracker.region.set_images(tracker.region.images.repeat(2, 1, 1, 1, 1))
    tracker.region.update_colours(pose.repeat(2, 1), reset=True)
    tracker.cfg.leg_hypotheses = ("uncrossed", "mirror_left", "mirror_right")
    got, switched = tracker.try_leg_hypotheses(lost)
    assert torch.equal(got, exhaustive_leg_hypotheses(tracker, lost))
    s_got, s_lost = tracker.region.image_score(got), tracker.region.image_score(lost)
    assert (s_got >= s_lost).all() and s_got[0] > s_lost[0] and switched >= 0.5
    with pytest.raises(ValueError, match="workers"):
        TrackerConfig(workers=0)


@pytest.mark.parametrize("parallel", ["thread", "process"])
def test_hypotheses_solved_side_by_side_equal_one_after_another(scene, parallel):
    """workers = 2: the hypotheses are shared out to a thread or a process with its own GL context; the result is
    the same, with the temporal term and the pose prior in the frame's modalities, and with a prior of the kind
    the loop adds (each solver works on copies of the modalities)."""
    from torchtrack.motion.posemodel import PoseModelConfig, build_pose_model
    from torchtrack.tracking.hypotheses import PointTargetModality
    from torchtrack.tracking.modalities.posemodel import PoseModelModality
    from torchtrack.tracking.modalities.temporal import temporal_modality

    rig, pose = scene[0], scene[4]
    names = list(rig.param_names)
    lost = pose.clone()
    lost[names.index("left_hip_x")] += 0.9
    lost[names.index("left_knee")] -= 0.8
    gmm = build_pose_model(PoseModelConfig(clips=("humanoid3d_walk",), components=2, iterations=5))
    link_idx, local = rig.marker_binding()
    results = {}
    for extra in ("prior", "point"):
        for workers in (1, 2):
            tracker = started_tracker(scene, 2)
            tracker.cfg.leg_hypotheses = ("uncrossed", "mirror_left", "mirror_right", "model_left")
            tracker.cfg.workers, tracker.cfg.parallel = workers, parallel
            tracker.pose_model = gmm
            temporal = temporal_modality(names, 20.0)
            temporal.set_target(pose[None].double())
            mods = [temporal, PoseModelModality(gmm, rig.n_params, image=tracker.region, information_scale=1.0)]
            if extra == "point":
                mods.append(PointTargetModality(rig, link_idx, local, rig.markers(pose[None].double()), sigma=0.05))
            tracker.modalities = [tracker.region, *mods]
            results[extra, workers] = tracker.try_leg_hypotheses(lost[None])[0]
            shared = workers == 2
            assert (tracker._workers is not None) == (shared and parallel == "thread")
            assert len(tracker._processes) == (shared and parallel == "process")
            tracker.close()
    for extra in ("prior", "point"):
        assert torch.equal(results[extra, 1], results[extra, 2]), extra
    assert not torch.equal(results["prior", 1], lost[None])
    # close() releases the workers' renderers and stops them; the tracker then starts new ones
    tracker = started_tracker(scene, 2)
    tracker.cfg.leg_hypotheses, tracker.cfg.workers = ("uncrossed", "mirror_left", "mirror_right"), 2
    tracker.cfg.parallel = parallel
    first = tracker.try_leg_hypotheses(lost[None])[0]
    if parallel == "thread":
        shadow = tracker._workers.pool.submit(lambda: tracker._workers.local.tracker).result()
    else:
        proc = tracker._processes[0].proc
    tracker.close()
    assert tracker._workers is None and tracker._processes == []
    if parallel == "thread":
        with pytest.raises(RuntimeError, match="released"):
            shadow.region.renderer.render(rig.mesh_vertices(pose[None])[0], rig.mesh.faces, shadow.region.cams)
    else:
        assert proc.returncode == 0                               # the process has ended, of itself
    assert torch.equal(tracker.try_leg_hypotheses(lost[None])[0], first)
    tracker.close()


def test_hypotheses_from_the_prediction_are_spread_and_solved_while_the_frame_is_tracked(scene):
    """``hypothesis_start = "prediction"``: hypothesis j on the frames t ≡ j (mod every), started from the frame's
    prediction. Solved in the hypothesis process while the frame is tracked (its frame state handed over before
    the first render) or after it in this process, the poses, choices and scores are the same; a leg lost
    in the prediction is found again by its mirror hypothesis."""
    rig, cams, renderer, bg, pose, _ = scene
    names = list(rig.param_names)
    from torchtrack.motion.posemodel import PoseModelConfig, build_pose_model

    frames = moving_frames(scene, 6, 0.02, "left_knee", -0.04)
    kinds = ("uncrossed", "mirror_left", "mirror_right", "model_right")
    gmm = build_pose_model(PoseModelConfig(clips=("humanoid3d_walk",), components=2, iterations=5))
    runs, due = {}, {}
    for workers, parallel in ((1, "process"), (2, "process"), (2, "thread")):
        tc, rc, cc = small_configs(2)
        tc.leg_hypothesis_every, tc.leg_hypotheses, tc.hypothesis_start = 2, kinds, "prediction"
        tc.workers, tc.parallel = workers, parallel
        tracker = Tracker(rig, cams, tc, rc, cc, renderer=renderer)
        if workers == 2 and parallel == "process":     # the pose model is needed, and checked, here
            with pytest.raises(ValueError, match="needs the pose model"):
                tracker.begin_leg_hypotheses((3,), pose[None])
        tracker.pose_model = gmm
        tracker.start(pose[None], frames[0])
        out = []
        for t in range(1, 6):
            if t == 3:     # the left leg lost in the history: the prediction of frame 3 has it far out
                lost = tracker.history[-1].clone()
                lost[0, names.index("left_hip_x")] += 0.9
                lost[0, names.index("left_knee")] -= 0.8
                tracker.history = [lost, lost]
            est, info = tracker.step(frames[t])
            hyp = info.hypotheses
            due[t] = hyp.which
            out.append((est, hyp.kinds, hyp.kept, hyp.scores, hyp.score))
        assert len(tracker._processes) == (workers == 2 and parallel == "process")
        tracker.close()
        runs[workers, parallel] = out
    # every 2: hypotheses 0 and 2 on even frames, 1 and 3 on odd ones
    assert due == {1: (1, 3), 2: (0, 2), 3: (1, 3), 4: (0, 2), 5: (1, 3)}
    for key in ((2, "process"), (2, "thread")):
        for a, b in zip(runs[1, "process"], runs[key]):
            for x, y in zip(a, b):
                assert x == y if isinstance(x, tuple) else torch.equal(x, y), key
    est3, kinds3, kept3 = runs[1, "process"][2][:3]
    assert kinds3 == ("mirror_left", "model_right") and int(kept3[0]) == 0
    assert abs(float(est3[0, names.index("left_hip_x")] - pose[names.index("left_hip_x")])) < 0.3
    with pytest.raises(ValueError, match="hypothesis_start"):
        TrackerConfig(hypothesis_start="later")
    tracker = Tracker(rig, cams, TrackerConfig(leg_hypothesis_every=5, leg_hypotheses=kinds[:3]), renderer=renderer)
    assert [tracker.hypotheses_due(t) for t in range(1, 6)] == [(), (), (), (), (0, 1, 2)]
    with pytest.raises(ValueError, match="positions"):
        tracker.choose_leg_hypothesis(pose[None], (3,))


def test_hypotheses_leave_the_frame_s_priors_as_its_own_solve_left_them(scene):
    """The loop's priors keep state between their correspondence updates (a foot prior's ground points, the mask
    by which it defers to the images). Hypotheses are solved on copies of them, in this process, a thread or a
    hypothesis process alike, so that ``keep_better`` weighs a candidate at the frame's own correspondences:
    the poses, the candidates taken and the priors' state after each frame are the same on every path, and
    after a frame the priors hold what they held without any hypothesis."""
    from torchtrack.tracking.modalities.priors import DeferringPrior, FootOnGroundModality

    rig, cams, renderer, _, pose, _ = scene
    names = list(rig.param_names)
    joints = torch.tensor([i for i, n in enumerate(names) if not n.startswith("root_")])
    frames = moving_frames(scene, 4, 0.02, "left_knee", -0.04)
    off = pose.clone()
    off[names.index("right_hip_x")] += 0.3
    runs = {}
    for workers, parallel, every in ((1, "process", 1), (2, "process", 1), (2, "thread", 1), (1, "process", 0)):
        tc, rc, cc = small_configs(2)
        tc.leg_hypothesis_every, tc.leg_hypotheses, tc.hypothesis_start = every, ("mirror_left",), "prediction"
        tc.workers, tc.parallel = workers, parallel
        tracker = Tracker(rig, cams, tc, rc, cc, renderer=renderer)
        tracker.start(pose[None], frames[0])
        out = []
        for t in range(1, 4):
            foot = DeferringPrior(FootOnGroundModality(rig, "left", sigma=0.05, contact_band=0.02), tracker.region,
                                  1.0, joints)
            tracker.modalities = [tracker.region, foot]
            est, info = tracker.step(frames[t], candidates=off[None])
            out.append((est, info.timing["candidate_taken"], foot.anchor.clone(), foot.mask.clone(),
                        foot.prior.projection.clone(), foot.prior.contact.clone()))
        assert len(tracker._processes) == (workers == 2 and parallel == "process" and every > 0)
        tracker.close()
        runs[workers, parallel, every] = out
    for key in ((2, "process", 1), (2, "thread", 1)):
        for a, b in zip(runs[1, "process", 1], runs[key]):
            for x, y in zip(a, b):
                assert x == y if isinstance(x, float) else torch.equal(x, y), key
    # frame 1 starts from the same history with and without the hypothesis: the priors' state is the same
    for x, y in zip(runs[1, "process", 1][0][2:], runs[1, "process", 0][0][2:]):
        assert torch.equal(x, y)


def test_a_failing_hypothesis_process_raises_its_error(scene):
    """An error in the worker process comes back as a RuntimeError with its traceback; a worker that died is
    reported as such."""
    rig, pose = scene[0], scene[4]
    tracker = started_tracker(scene, 2)
    tracker.cfg.leg_hypotheses, tracker.cfg.workers, tracker.cfg.parallel = ("mirror_left", "mirror_right"), 2, \
        "process"
    tracker.try_leg_hypotheses(pose[None])
    worker = tracker._processes[0]
    worker.submit(tracker, [pose[None, :5]])                     # a pose of the wrong width
    with pytest.raises(RuntimeError, match="worker process failed"):
        worker.results()
    worker.proc.kill()
    worker.proc.wait()
    with pytest.raises(RuntimeError, match="worker process exited"):
        tracker.try_leg_hypotheses(pose[None])
    tracker.close()
    with pytest.raises(ValueError, match="tracker.parallel"):
        TrackerConfig(parallel="fork")


def test_leg_hypotheses_are_validated():
    from torchtrack.tracking.tracker import TrackerConfig

    with pytest.raises(ValueError, match="leg_hypotheses"):
        TrackerConfig(leg_hypotheses=("sideways",))


def test_leg_hypothesis_vetoed_by_a_prior_that_costs_more_at_it(scene):
    """``veto`` (the loop's ``[loop] hypothesis_veto``): a hypothesis the images prefer is refused where a vetoing
    prior of the frame costs more at it than at the tracked pose, beyond that prior's slack; a prior that is not
    named, or that likes the hypothesis too, does not stop it; without a veto the images alone choose."""
    from torchtrack.tracking.hypotheses import PointTargetModality

    rig, pose = scene[0], scene[4]
    tracker = started_tracker(scene, 2)
    off = moved(rig, pose, left_hip_x=0.6, left_knee=-0.5)
    score_true, score_off = tracker.region.image_score(pose[None]), tracker.region.image_score(off[None])
    assert float(score_true) > float(score_off)
    # the tracked pose is ``off``; the one hypothesis tried solved to the truth, which the images prefer
    solved = [(pose[None], score_true)]
    link_idx, local = rig.marker_binding()
    choice = tracker._choose(off[None], (0,), solved)
    assert choice.kept.tolist() == [0] and choice.vetoed is None
    torch.testing.assert_close(choice.pose[0], pose)
    # a point prior at the tracked (wrong) pose's markers costs more at the hypothesis: vetoed by name
    prior = PointTargetModality(rig, link_idx, local, rig.markers(off[None].double()), sigma=0.05)
    tracker.modalities.append(prior)
    excess = float(tracker.other_modality_costs(pose[None])[prior.name][0]) / float(prior.weight)
    assert excess > 0
    choice = tracker._choose(off[None], (0,), solved, veto={prior.name: 0.0})
    assert choice.kept.tolist() == [-1] and choice.vetoed.tolist() == [[True]]
    torch.testing.assert_close(choice.pose[0], off)
    assert choice.switched == 0.0
    # beyond its slack only; a prior of another name vetoes nothing; no veto: the images choose as before
    assert tracker._choose(off[None], (0,), solved, veto={prior.name: 1.01 * excess}).kept.tolist() == [0]
    assert tracker._choose(off[None], (0,), solved, veto={prior.name: 0.99 * excess}).kept.tolist() == [-1]
    assert tracker._choose(off[None], (0,), solved, veto={"another": 0.0}).kept.tolist() == [0]
    assert tracker._choose(off[None], (0,), solved).kept.tolist() == [0]
    # a prior that likes the hypothesis as much lets it through
    tracker.modalities[-1] = PointTargetModality(rig, link_idx, local, rig.markers(pose[None].double()), sigma=0.05)
    choice = tracker._choose(off[None], (0,), solved, veto={tracker.modalities[-1].name: 0.0})
    assert choice.kept.tolist() == [0] and choice.vetoed.tolist() == [[False]]
    # a hypothesis the images do not prefer is not "vetoed": it loses on the images
    tracker.modalities[-1] = prior
    choice = tracker._choose(pose[None], (0,), [(off[None], score_off)], veto={prior.name: 0.0})
    assert choice.kept.tolist() == [-1] and choice.vetoed is None
    tracker.close()


def test_keep_better_takes_the_candidate_only_where_it_explains_the_images_better(scene):
    rig, pose = scene[0], scene[4]
    tracker = started_tracker(scene, 2)
    off = moved(rig, pose, left_hip_x=0.6, right_shoulder_z=-0.5)
    kept, taken = tracker.keep_better(off[None], pose[None])          # tracked badly: the candidate is taken
    assert taken.tolist() == [True]
    torch.testing.assert_close(kept[0], pose)
    kept, taken = tracker.keep_better(pose[None], off[None])          # tracked well: kept
    assert taken.tolist() == [False]
    torch.testing.assert_close(kept[0], pose)
    # a better-explaining candidate that a prior of the frame likes less is not taken
    from torchtrack.tracking.hypotheses import PointTargetModality

    link_idx, local = rig.marker_binding()
    target = rig.markers(off[None].double())
    assert tracker.costlier_modalities(off[None], pose[None]) == {}                 # the region modality only
    tracker.modalities.append(PointTargetModality(rig, link_idx, local, target, sigma=0.05))
    costlier = tracker.costlier_modalities(off[None], pose[None])
    assert len(costlier) == 1 and [c.tolist() for c in costlier.values()] == [[True]]
    assert [c.tolist() for c in tracker.costlier_modalities(pose[None], off[None]).values()] == [[False]]
    assert [c.tolist() for c in tracker.costlier_modalities(off[None], off[None]).values()] == [[False]]
    # the costs behind the test: the point prior's weighted robust cost, 0 at its own target
    prior = tracker.modalities[-1]
    costs = {name: float(c[0]) for name, c in tracker.other_modality_costs(pose[None]).items()}
    r = prior.residuals(pose[None].double(), with_jacobian=False)
    assert list(costs) == [prior.name]
    assert costs[prior.name] == pytest.approx(float(prior.weight) * 0.5 * float((r.r ** 2).sum()))
    assert float(tracker.other_modality_costs(off[None])[prior.name][0]) == pytest.approx(0.0, abs=1e-12)
    # a slack (in the prior's own units, cost / weight) lets an increase below it pass, not one above it
    excess = costs[prior.name] / float(prior.weight)
    assert [c.tolist() for c in tracker.costlier_modalities(off[None], pose[None], 1.01 * excess).values()] == [[False]]
    assert [c.tolist() for c in tracker.costlier_modalities(off[None], pose[None], 0.99 * excess).values()] == [[True]]
    prior.weight = 4.0                                    # the allowance scales with the weight
    assert [c.tolist() for c in tracker.costlier_modalities(off[None], pose[None], 1.01 * excess).values()] == [[False]]
    assert tracker.keep_better(off[None], pose[None], slack=1.01 * excess)[1].tolist() == [True]
    assert tracker.keep_better(off[None], pose[None], slack=0.99 * excess)[1].tolist() == [False]
    # per modality name: only the named ones get it
    assert tracker.keep_better(off[None], pose[None], slack={prior.name: 1.01 * excess})[1].tolist() == [True]
    assert tracker.keep_better(off[None], pose[None], slack={"another": 1e9})[1].tolist() == [False]
    prior.weight = 1.0
    kept, taken = tracker.keep_better(off[None], pose[None])
    assert taken.tolist() == [False]
    torch.testing.assert_close(kept[0], off)
    # ... unless it explains the images better by more than the margin (a fraction of its image energy)
    s_c, s_p = float(tracker.region.image_score(pose[None])), float(tracker.region.image_score(off[None]))
    gap = (s_c - s_p) / abs(s_c)
    assert gap > 0
    kept, taken = tracker.keep_better(off[None], pose[None], margin=0.5 * gap)
    assert taken.tolist() == [True]
    torch.testing.assert_close(kept[0], pose)
    assert tracker.keep_better(off[None], pose[None], margin=2.0 * gap)[1].tolist() == [False]
    assert tracker.keep_better(off[None], pose[None], margin=0.5 * gap, dominance=False)[1].tolist() == [True]
    tracker.modalities.pop()
    # without the margin rule and without dominance nothing is taken where other modalities are present
    tracker.modalities.append(PointTargetModality(rig, link_idx, local, rig.markers(pose[None].double()),
                                                  sigma=0.05))
    assert tracker.keep_better(off[None], pose[None], dominance=False)[1].tolist() == [False]
    assert tracker.keep_better(off[None], pose[None])[1].tolist() == [True]      # the prior likes it too
    tracker.modalities.pop()
    # through step(): a candidate worse than what the frame tracks to is not taken
    _, img = scene[4], scene[5]
    tracker.step(img[None], candidates=off[None])
    out, info = tracker.step(img[None], candidates=off[None])
    assert info.timing["candidate_taken"] == 0.0 and marker_error_mm(rig, out[0], pose) < 20


def test_model_leg_hypothesis_restarts_a_leg_from_the_pose_model(scene):
    """"model_left" puts the left leg at the pose model's mean given the rest of the body; it needs the model,
    and like every hypothesis is kept only where it explains the images better."""
    from torchtrack.motion.posemodel import PoseModelConfig, build_pose_model
    from torchtrack.tracking.hypotheses import leg_param_mask, model_leg

    rig, pose = scene[0], scene[4]
    tracker = started_tracker(scene, 2)
    names = list(rig.param_names)
    gmm = build_pose_model(PoseModelConfig(clips=("humanoid3d_walk",), components=2, iterations=5))
    left = leg_param_mask(names, "left")
    alt = model_leg(rig, pose[None], "left", gmm, tracker.lower, tracker.upper)[0]
    torch.testing.assert_close(alt[~left], pose[~left])
    idx = gmm.joint_idx
    want = gmm.conditional_mean(pose[None, idx].double(), left[idx])[0]
    torch.testing.assert_close(alt[idx].double(), torch.minimum(torch.maximum(want, tracker.lower[idx].double()),
                                                                 tracker.upper[idx].double()), atol=1e-6, rtol=0)
    tracker.cfg.leg_hypotheses = ("model_left",)
    with pytest.raises(ValueError, match="pose model"):
        tracker.try_leg_hypotheses(pose[None])
    tracker.pose_model = gmm
    best, _ = tracker.try_leg_hypotheses(pose[None])
    assert tracker.region.image_score(best)[0] >= tracker.region.image_score(pose[None])[0]

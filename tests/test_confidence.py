"""Per-frame tracking confidence: the silhouette agreement of the region modality, the frame confidence built on
it and the lost-track runs (tracking/confidence.py)."""

import numpy as np
import pytest
import torch

from torchtrack.tracking.colour import ColourConfig
from torchtrack.tracking.confidence import (REFERENCE_FRAMES, ConfidenceConfig, confidence_at, frame_confidence,
                                            low_runs, reference_agreement, relative_agreement, summarize_confidence,
                                            weakest_links)
from torchtrack.tracking.modalities.region import RegionModality
from torchtrack.tracking.tracker import Tracker

from scenes import make_scene
from test_region import small_region_config


@pytest.fixture(scope="module")
def scene():
    return make_scene()


def test_frame_confidence_is_the_area_weighted_share_explained_as_at_the_start():
    ref = np.array([0.9, 0.8, 0.6])
    n0 = np.array([100, 300, 600], dtype=float)
    a = np.vstack([[0.99, 0.99, 0.99],                    # frame 0: models fitted to it, not the reference
                   np.tile(ref, (REFERENCE_FRAMES, 1)),   # frames 1..10: the reference
                   [0.9, 0.4, 0.6],                       # link 1 at half its reference agreement
                   [0.99, 0.8, 0.0]])                     # better than the reference counts 1; link 2 lost
    n = np.vstack([n0, np.ones((REFERENCE_FRAMES + 2, 3))])
    np.testing.assert_allclose(reference_agreement(a), ref)
    np.testing.assert_allclose(reference_agreement(a[:1]), a[0])          # only frame 0 so far
    c = frame_confidence(a, n)
    assert c[1] == pytest.approx(1.0) and c[0] == pytest.approx(1.0)
    # weights 0.1, 0.3, 0.6: frame 0's pixel shares
    assert c[-2] == pytest.approx(0.1 + 0.3 * 0.5 + 0.6)
    assert c[-1] == pytest.approx(0.1 + 0.3)
    assert confidence_at(a[-2], ref, n0) == pytest.approx(c[-2])
    np.testing.assert_allclose(relative_agreement(a, ref)[-2], [1.0, 0.5, 1.0])
    with pytest.raises(ValueError):
        frame_confidence(a, n[:, :2])


def test_low_runs_are_maximal_and_at_least_min_frames_long():
    c = np.array([1, 0.5, 0.5, 1, 0.2, 0.2, 0.2, 0.9, 0.1, 0.1, 0.1, 0.1])
    assert low_runs(c, 0.8, 3) == [(4, 6), (8, 11)]
    assert low_runs(c, 0.8, 2) == [(1, 2), (4, 6), (8, 11)]
    assert low_runs(c, 0.05, 1) == []


def test_summary_names_the_weakest_links_of_a_lost_stretch():
    T, L = 20, 4
    a = np.full((T, L), 0.9)
    n = np.full((T, L), 50.0)
    a[12:17, 2] = 0.1                    # link 2 leaves the person for five frames
    s = summarize_confidence(a, n, ["a", "b", "c", "d"], ConfidenceConfig(threshold=0.9, min_frames=3))
    assert s["lost"] == [{"frames": [12, 16], "min_confidence": pytest.approx(0.75 + 0.25 / 9),
                          "weakest_links": ["c", "a", "b"]}]
    assert s["lost_frames"] == 5 and s["lost_share"] == pytest.approx(0.25)
    assert weakest_links(a, ["a", "b", "c", "d"], np.arange(12, 17), k=1) == ["c"]
    assert len(s["per_frame"]) == T and s["min"] < s["mean"] < 1


def test_agreement_drops_where_a_limb_leaves_the_person(scene):
    rig, cams, renderer, bg, pose, img = scene
    mod = RegionModality(rig, cams, small_region_config(), ColourConfig(bg_band_px=12), renderer=renderer)
    mod.set_images(img[None])
    mod.update_colours(pose[None], reset=True)
    a0, n0 = mod.link_agreement(pose[None])
    assert a0.shape == n0.shape == (1, len(cams), len(mod.link_names))
    seen = n0[0] > 0
    assert seen.sum(0).min() >= 1, "every link seen in some view"
    assert float(a0[0][seen].min()) > 0.5, "at the true pose every link is explained by its colours"
    # swing the right arm far off (onto the background) and move nothing else
    moved = pose.clone()
    names = list(rig.param_names)
    moved[names.index("right_shoulder_x")] = 1.4
    moved[names.index("right_shoulder_y")] = 1.2
    a1, n1 = mod.link_agreement(moved[None])
    arm = [mod.link_names.index(n) for n in mod.link_names if n.startswith("right_") and
           any(k in n for k in ("elbow", "wrist"))]
    still = [i for i, n in enumerate(mod.link_names) if n.startswith("left_") or "hip" in n or "knee" in n]

    def mean(a, n, ix):
        return float((a[0][:, ix] * n[0][:, ix]).sum() / n[0][:, ix].sum())

    assert mean(a1, n1, arm) < 0.75 * mean(a0, n0, arm), "the moved forearm covers background"
    assert mean(a1, n1, still) == pytest.approx(mean(a0, n0, still), rel=0.1), "the other limbs are unchanged"


def test_tracker_records_agreement_per_frame(scene):
    rig, cams, renderer, bg, pose, img = scene
    tr = Tracker(rig, cams, region=small_region_config(), colour=ColourConfig(bg_band_px=12), renderer=renderer)
    tr.cfg.correspondence_iters, tr.cfg.update_iters = 1, 1
    tr.start(pose[None], img[None])
    _, info = tr.step(img[None])
    L = len(tr.region.link_names)
    assert info.agreement.shape == info.pixels.shape == tr.agreement0.shape == (1, L)
    c = confidence_at(info.agreement[0].numpy(), tr.agreement0[0].numpy(), tr.pixels0[0].numpy())
    assert c > 0.9, "the same images at (nearly) the same pose: as confident as at frame 0"
    torch.testing.assert_close(info.pixels.sum(), tr.pixels0.sum(), rtol=0.05, atol=0)


def test_low_confidence_gate_opens_after_a_run_of_low_frames_past_the_reference():
    from torchtrack.tracking.confidence import REFERENCE_FRAMES, LowConfidenceGate, gate_open_frames

    R = REFERENCE_FRAMES
    c = np.ones(R + 12)
    c[3:R + 1] = 0.5                                   # low inside the reference frames: never counted
    c[R + 1:R + 4] = 0.9                               # three low frames in a row ...
    c[R + 4] = 0.99                                    # ... then one good frame, then two low ones
    c[R + 5:R + 7] = 0.9
    open_ = gate_open_frames(c, 0.95, 3)
    assert not open_[:R + 4].any()
    assert open_[R + 4]                                # decided by frames R+1..R+3
    assert not open_[R + 5:].any()                     # the good frame closed it; two low frames do not reopen it
    assert gate_open_frames(c, 0.0, 3).tolist() == [False] + [True] * (len(c) - 1)   # gate 0: always (frame 0 given)
    g = LowConfidenceGate(0.95, 1)
    g.update(R + 1, 0.2)
    assert g.is_open()
    g.update(R + 2, 0.96)
    assert not g.is_open()


def test_joint_limbs_are_unbranched_chains_of_the_rig():
    from torchtrack.pipeline import limb_groups, pose_model_limbs
    from torchtrack.rig import Rig
    from torchtrack.motion.posemodel import joint_indices

    rig = Rig.load()
    links = ["root", "chest", "right_hip", "left_hip", "right_knee", "left_knee", "neck", "right_shoulder",
             "left_shoulder", "right_elbow", "left_elbow", "right_ankle", "left_ankle", "right_wrist", "left_wrist"]
    idx = joint_indices()
    limbs = pose_model_limbs(rig, links, idx)
    names = [rig.param_names[i] for i in idx.tolist()]
    of = lambda joint: sorted(links[l] for l in np.flatnonzero(limbs[names.index(joint)]))   # noqa: E731
    leg = sorted(["left_hip", "left_knee", "left_ankle"])
    assert of("left_hip_x") == of("left_knee") == of("left_ankle_y") == leg
    assert of("right_elbow") == sorted(["right_shoulder", "right_elbow", "right_wrist"])
    assert of("neck_x") == ["neck"]
    assert of("chest_z") == sorted(["chest", "neck", "right_shoulder", "left_shoulder", "right_elbow",
                                    "left_elbow", "right_wrist", "left_wrist"])   # branches: keeps its own
    members, markers = limb_groups(rig, limbs, idx)
    assert members.sum(0).tolist() == [1] * len(idx)                          # each joint in one limb
    by_joint = {names[np.flatnonzero(m)[0]]: sorted(rig.marker_names[k] for k in np.flatnonzero(mk))
                for m, mk in zip(members, markers)}
    assert by_joint["left_hip_z"] == sorted(["lhip", "lknee", "lankle"])
    assert by_joint["right_shoulder_z"] == sorted(["rshoulder", "relbow", "rwrist"])


def test_limb_confidence_tells_the_lost_limb():
    from torchtrack.tracking.confidence import REFERENCE_FRAMES, joint_limbs, limb_confidence

    # links: 0 trunk, 1-2 a leg (thigh, shin), 3 an arm; joints: trunk, hip, knee, shoulder
    parent = [-1, 0, 1, 0]
    moves = np.array([[1, 1, 1, 1], [0, 1, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=bool)
    limbs = joint_limbs(moves, parent)
    assert limbs.tolist() == [[True] * 4, [False, True, True, False], [False, True, True, False],
                              [False, False, False, True]]
    T = REFERENCE_FRAMES + 8
    agree = np.full((T, 4), 0.8)
    agree[REFERENCE_FRAMES + 1:, 2] = 0.2                     # the shin leaves the person
    pixels0 = np.array([100.0, 50.0, 50.0, 30.0])
    c = limb_confidence(agree, agree[1], pixels0, limbs)
    assert c.shape == (T, 4)
    assert np.allclose(c[-1], [1 - 0.75 * 50 / 230, 1 - 0.75 * 0.5, 1 - 0.75 * 0.5, 1.0])
    assert np.allclose(c[:REFERENCE_FRAMES + 1], 1.0)

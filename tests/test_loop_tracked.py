"""The prior path of the loop on a *tracked* pass: iteration 0's tracked poses are classified with the motion
templates, their hits allocate priors, and iteration 1 re-tracks with those priors active. The run must score
lower than the initial step.

tests/test_pipeline.py's tiny run (200×150, 2 correspondence iterations) tracks so poorly (~175 mm) that its
tracked pass has no hit, so its iteration 1 has no priors. This module uses a sequence long enough to hold
several template units, rendered at the benchmark's resolution.

Why this fixture gives hits. S4-synth seed 0, no noise, ``walk:150``: 2.5 s of the held-out walker clip at 60 Hz,
or 75 feature columns at the templates' 30 Hz. A walk two-step unit there lasts about 70 frames (35 columns), so
the sequence holds about four steps and two overlapping units of each starting foot. The ground-truth poses have
three hits (walk2StepsL 12–83, walk2StepsR 50–121, walk2StepsL 88–149; costs 0.008–0.026). On the tracked legs
the leg rows of the MTs fail. The classification of a tracked pass leaves those rows out (configs/retrieval.toml
``tracked_ignore_features``, hybrid matching), so the hits come from the arms and trunk. At 656×490 with 4
correspondence iterations the initial step tracks the elbows and wrists to 7–12 mm (mean) and the ankles to
150–160 mm.

Measured on this fixture (2-core CPU, one thread):

- Tracked pass: 2 hits, walk2StepsR 54–125 (cost 0.040) and walk2StepsL 14–71 (0.060), against τ = 0.07.
- Priors: 14 specs (6 tracking priors and a pose prior per hit), active on 112 frames.
- Mean error: 46.2 → 21.5 mm. On the prior frames it falls 46.0 → 14.2 mm; on the 24 frames after the priors,
  46.7 → 43.0 mm.

At lower cost the fixture fails:

- At 328×245 the arms are tracked worse: the best unit costs 0.083 and there is no hit.
- At 492×368, or with 3 correspondence iterations, there is 1 hit. The frames after it drift by up to 60 mm.
- ``walk:160`` gives 2 hits of the same classes (50.9 → 24.8 mm).

Leg hypotheses are off (``tracker.leg_hypothesis_every=0``); they would add ~60 % to the time. With them on, the
same data gives the same 2 hits, at 31.6 → 23.5 mm.

Runtime is about 3 minutes on the shared 2-core machine: synthesis ~35 s, then two passes of ~70 s.
"""

import json

import numpy as np
import pytest
import torch

from torchtrack.core import apply_overrides, load_config
from torchtrack.pipeline import classify_poses, run_pipeline, tracked_matching
from torchtrack.synth.generate import synthesize

W, H = 656, 490            # the benchmark's resolution: lower ones lose the tracked arms' hits (docstring)
SEGMENTS = "walk:150"
T = 150


@pytest.fixture(scope="module")
def tracked_loop(tmp_path_factory):
    """Synthesize the sequence (seed 0, no noise) and run the initial step plus one prior-stabilised iteration
    with one torch thread. Returns (metrics document, run folder, data folder)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        root = tmp_path_factory.mktemp("loop_tracked")
        cfg = apply_overrides(load_config(None, "s4_synth.toml"), [
            "seed=0", "noise.sigma=0.0", f"segments='{SEGMENTS}'", f"cameras.width={W}", f"cameras.height={H}",
            "checks.measure_every=50", "checks.height_span=[0.0, 1.0]", "checks.bhattacharyya=[0.0, 1.0]"])
        synthesize(root / "data", cfg, progress=False)
        track = apply_overrides(load_config(None, "track.toml"), ["tracker.leg_hypothesis_every=0"])
        doc = run_pipeline(root / "data", root / "run", iterations=1, track_cfg=track,
                           retrieval_cfg=load_config(None, "retrieval.toml"),
                           prior_cfg=load_config(None, "priors.toml"), progress=False, tensorboard=False, threads=1)
    finally:
        torch.set_num_threads(threads)
    return doc, root / "run", root / "data"


def _errors(doc):
    rows = {r["iteration"]: r for r in doc["iterations"]}
    return np.asarray(rows[0]["per_frame_mm"]), np.asarray(rows[1]["per_frame_mm"]), rows


def test_tracked_pass_has_hits_and_their_priors_act(tracked_loop):
    """The classification of iteration 0's tracked poses has hits. It is the one written to iter1 (recomputed
    here from iter0/poses.npz), and the priors allocated from it lie inside its hits and act in iteration 1."""
    from torchtrack.retrieval.database import load_database
    from torchtrack.rig import Rig

    doc, run, _ = tracked_loop
    timing = {t["iteration"]: t for t in doc["timing"]["iterations"]}
    assert timing[1]["hits"] >= 1, "no motion-template hit on the tracked initial step"
    assert timing[1]["priors"] >= 1 and "reused_pass_of_iteration" not in timing[1]

    cls = json.loads((run / "iter1/classification.json").read_text())
    assert cls["source"] == "previous pass" and cls["n_frames"] == T
    hits = cls["hits"]
    assert len(hits) == timing[1]["hits"]
    assert all(h["class"].startswith("walk") for h in hits)          # a walk, classified as walking

    # the hits are those of the *tracked* poses (iteration 0), not of the ground truth
    with np.load(run / "iter0/poses.npz") as z:
        pose0, fps = torch.as_tensor(z["pose"]), float(z["fps"])
    again = classify_poses(Rig.load(), pose0, fps, load_database(), float(cls["tau"]),
                           tracked_matching(load_config(None, "retrieval.toml")))
    assert [(h.class_name, h.start, h.end) for h in again.hits] == [(h["class"], h["start"], h["end"]) for h in hits]

    priors = json.loads((run / "iter1/priors.json").read_text())
    assert priors["n_priors"] == len(priors["priors"]) == timing[1]["priors"]
    spans = {(h["class"], h["start"], h["end"]) for h in hits}
    for p in priors["priors"]:     # the hit whose frames a prior acts on: a pose prior's target hit, else its source
        hit = p.get("target_hit", p["source"])
        assert (hit["class"], hit["start"], hit["end"]) in spans, p
        assert hit["start"] <= p["start"] <= p["end"] <= hit["end"], p

    with np.load(run / "iter1/poses.npz") as z:
        count = z["prior_count"]
    active = np.zeros(T, dtype=bool)
    for p in priors["priors"]:
        active[p["start"]:p["end"] + 1] = True
    active[0] = False                                                 # frame 0 is given, never tracked
    assert (count > 0).sum() >= 30, f"priors active on only {(count > 0).sum()} tracked frames"
    np.testing.assert_array_equal(count > 0, active)                 # active exactly on the specs' frames
    assert not (run / "iter0/priors.json").exists() and (run / "iter0/poses.npz").is_file()


def test_priors_lower_the_error_of_the_tracked_pass(tracked_loop):
    """Iteration 1 scores lower than the initial step, overall and on the frames where priors acted, where
    its poses differ from iteration 0's. The frames before the first prior are tracked exactly as in
    iteration 0. The frames after the last one (no prior; iteration 0's pose is offered at each by [loop]
    keep_better_earlier) are no worse than iteration 0's beyond a tolerance."""
    doc, run, _ = tracked_loop
    e0, e1, rows = _errors(doc)
    assert len(e0) == len(e1) == T
    gain = rows[0]["mean_mm"] - rows[1]["mean_mm"]
    msg = (f"initial {rows[0]['mean_mm']:.2f} mm, iteration 1 {rows[1]['mean_mm']:.2f} mm "
           f"({gain:+.2f} mm, {rows[1]['mean_mm'] / rows[0]['mean_mm']:.2f}x)")
    assert rows[1]["mean_mm"] < rows[0]["mean_mm"], msg
    # a real stabilisation, not a float-level change: at least 10 % lower (measured: 0.46x)
    assert rows[1]["mean_mm"] < 0.9 * rows[0]["mean_mm"], msg

    with np.load(run / "iter0/poses.npz") as z:
        pose0 = z["pose"]
    with np.load(run / "iter1/poses.npz") as z:
        pose1, count, kept = z["pose"], z["prior_count"], z["earlier_kept"]
    prior = count > 0
    first, last = np.flatnonzero(prior)[[0, -1]]

    # where priors acted, iteration 1 re-tracked (except where it kept iteration 0's pose, [loop]
    # earlier_at_prior_frames) and scores lower there
    retracked = prior & ~kept
    assert retracked.sum() >= 0.8 * prior.sum()
    assert (np.abs(pose1 - pose0).max(axis=1)[retracked] > 1e-6).all()
    assert e1[prior].mean() < e0[prior].mean(), (e0[prior].mean(), e1[prior].mean())

    # before the first prior, the same modalities from the same state: tracking is deterministic and causal, so
    # iteration 1 reproduces iteration 0 exactly there (its own pose is then never worse than the one offered)
    np.testing.assert_array_equal(pose1[:first], pose0[:first])
    assert not kept[:first].any()

    # after the last prior, no prior acts, and iteration 0's pose was offered at every frame and kept where it
    # explains the images better. The images, not the hidden ground truth, decide, and the tracker arrives from
    # another state. So a kept re-tracked pose can be a little off in the legs where the two explain the images
    # about equally: allow 10 % of iteration 0's mean there (~5 mm; measured: 43.0 against 46.7 mm).
    # Losing what iteration 0 tracked well, which keep_better_earlier exists to prevent, costs tens of mm.
    after = np.arange(T) > last
    assert after.sum() >= 10, "the fixture should leave frames without priors after the hits"
    assert e1[after].mean() <= 1.10 * e0[after].mean(), (e0[after].mean(), e1[after].mean())

"""The iterative loop of Baak et al. 2009 (Sects. 3 and 4): track → classify → allocate priors → re-track.

Iteration 0 is the initial step (region-based tracking without priors). Each later iteration k classifies
the poses of iteration k−1 with the motion templates (subsequence DTW, docs/retrieval.md §5), allocates the MT priors
of the hits as constraint specs (tracking priors along the DTW paths, MT-mediated pose priors; §6) and tracks
the whole sequence again from the given first-frame pose with the specs active at each frame added to the
solver as soft-constraint modalities (Sect. 4). Beyond the paper (``[loop]`` in configs/priors.toml), each
re-track also scores the previous iteration's pose at every frame and keeps it where it explains the images
better and costs no more on any active prior, or explains them better by more than ``image_margin`` of their
energy whatever the priors say (``Tracker.keep_better``): without it a re-track can lose, in stretches where no
prior acts, what the previous pass had tracked well, since the unconstrained tracker is sensitive to its state,
and a re-aligned prior could drag the body into a pose the images reject. The classification of a tracked pass
leaves the leg rows out of the MT cost (``[classify] tracked_ignore_features`` in configs/retrieval.toml): the
tracked legs are the least reliable part of a track, and matching on them hides the gait that the arms and trunk
still show; the hybrid matching (``tracked_hybrid``) also matches on all 41 features and keeps those hits, whose
leg rows sharpen the alignments where the legs are good enough (``TrackedMatching``). Nothing here
reads ground truth except to *score* a pass
(``gt_markers``), which never reaches the tracker, the classification or the priors.

Outputs per iteration in ``RUN/iter<k>/``: poses.npz, markers.npz and, for k ≥ 1, classification.json (+ .npz)
of the poses the priors were allocated from, and priors.json; after the last iteration, the classification of
its poses in ``RUN/final/classification.json`` (+ .npz).
"""

from __future__ import annotations

import shutil
import copy
import dataclasses
import itertools
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from tqdm import tqdm

from torchtrack.core import atomic_save_npz
from torchtrack.priors import active_specs, allocate_priors, save_priors
from torchtrack.report.metrics import per_frame_error_mm
from torchtrack.tracking.confidence import (REFERENCE_FRAMES, ConfidenceConfig, LowConfidenceGate, confidence_at,
                                            joint_limbs, reference_agreement, summarize_confidence)
from torchtrack.retrieval.classify import Classification, classify_features, combine_classifications
from torchtrack.retrieval.features import compute_features_from_poses
from torchtrack.retrieval.io import write_classification
from torchtrack.retrieval.priors import transfer_all_priors
from torchtrack.retrieval.threads import intra_op_threads
from torchtrack.tracking.modalities.priors import build_prior_modality, safeguard_priors
from torchtrack.tracking.tracker import Tracker


@dataclass
class PassResult:
    """One tracking pass over frames 0..T−1.

    Attributes: pose (T, P) float64, markers (T, 15, 3) float64, per-frame error in mm (T,) or None,
    ms / lm_iterations per tracked frame (frame 0 is given), prior_count (T,) active priors per frame, taken: per
    tracked frame, 1 where the earlier pass's pose was kept (``track_pass(earlier=...)``); vetoed: the frames where
    a prior refused a leg hypothesis that the images preferred (``track_pass(hypothesis_veto=True)``).
    """

    pose: torch.Tensor
    markers: torch.Tensor
    error_mm: Optional[np.ndarray]
    ms: list[float] = field(default_factory=list)
    lm_iterations: list[int] = field(default_factory=list)
    prior_count: Optional[np.ndarray] = None
    taken: list[float] = field(default_factory=list)
    vetoed: list[int] = field(default_factory=list)
    agreement: Optional[np.ndarray] = None
    agreement_pixels: Optional[np.ndarray] = None
    link_names: list[str] = field(default_factory=list)


def prior_modalities(specs, frame: int, rig, tracker: Tracker, prior_cfg: dict, fps: float) -> list:
    """The soft-constraint modalities of the priors active at ``frame`` (paper Sect. 4), safeguarded when the
    config says so. The "moves to front" priors take the previous frame's tracked pose as their reference; a pose
    prior with ``information_scale`` > 0 defers to the tracker's region modality."""
    mods = []
    for spec in active_specs(specs, frame):
        kind = spec.kind
        mods.append(build_prior_modality(rig, **spec.modality_args(frame), previous_pose=tracker.history[-1],
                                         dt=1.0 / fps, options=prior_cfg["modalities"][kind],
                                         image=tracker.region))
    guard = dict(prior_cfg.get("safeguard", {}))
    if mods and guard.pop("enabled", False):
        mods = safeguard_priors(mods, tracker.region, tikhonov=tracker.tikhonov, **guard)
    return mods


def pose_model_modality(prior_cfg: dict, rig):
    """The class-agnostic pose prior of ``[pose_model]`` in configs/priors.toml: (``make(image) ->
    PoseModelModality``, the function of the image modality it defers to; ``gate`` and ``gate_frames``: it acts
    after that many frames in a row of confidence below the gate, the lost-track rule), or None where it is off."""
    from torchtrack.core import InputError, known_keys
    from torchtrack.motion.posemodel import PoseModelConfig, build_pose_model, pose_model_config
    from torchtrack.tracking.modalities.posemodel import PoseModelModality

    sec = dict(prior_cfg.get("pose_model", {}))
    known = {"enabled", "weight", "loss", "loss_scale", "information_scale", "gate", "gate_frames",
             *PoseModelConfig.__dataclass_fields__}
    known_keys(sec, known, "configs/priors.toml", "pose_model")
    if not sec.get("enabled", False):
        return None
    gmm = build_pose_model(pose_model_config(sec))

    def make(image):
        return PoseModelModality(gmm, rig.n_params, image=image,
                                 information_scale=float(sec.get("information_scale", 0.0)),
                                 weight=float(sec.get("weight", 1.0)), loss=sec.get("loss", "l2"),
                                 loss_scale=float(sec.get("loss_scale", 1.0)))
    gate, frames = float(sec.get("gate", 0.0)), int(sec.get("gate_frames", 1))
    if not 0.0 <= gate <= 1.0:
        raise InputError("configs/priors.toml", "pose_model.gate", f"expected a confidence in [0, 1], got {gate}")
    if frames < 1:
        raise InputError("configs/priors.toml", "pose_model.gate_frames", f"expected at least 1, got {frames}")
    return make, gate, frames


def pose_model_limbs(rig, link_names: list[str], joint_idx: torch.Tensor) -> np.ndarray:
    """(J, L) bool: the limb (``confidence.joint_limbs``) of each of the pose model's joints (``joint_idx`` into
    the pose vector) over the region modality's ``link_names``, for per-limb diagnosis
    (scripts/limb_confidence.py)."""
    moves = rig.moved_links(link_names)[joint_idx].numpy()
    return joint_limbs(moves, rig.link_parents(link_names))


def limb_groups(rig, limbs: np.ndarray, joint_idx: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The distinct limbs of ``pose_model_limbs``' (J, L) result: (members (G, J) bool, the joints of each;
    markers (G, M) bool, the rig's markers that each limb's topmost joint moves), for per-limb reports."""
    rows, group = np.unique(limbs, axis=0, return_inverse=True)
    members = np.stack([group.ravel() == g for g in range(len(rows))])
    idx = np.asarray(joint_idx)
    moves = rig.moved_links(rig.link_names).numpy()                                  # (P, every link)
    top = [idx[m][np.argmax(moves[idx[m]].sum(1))] for m in members]                 # each limb's topmost joint
    return members, moves[top][:, rig.marker_binding()[0].numpy()]


def read_ahead(dataset, n: int):
    """``dataset.frames(t)`` for t < n, each read (decoded, converted) in a worker thread while the caller works
    on the one before: image decoding releases the GIL, so on two cores it costs the tracker nothing."""
    with ThreadPoolExecutor(1) as pool:
        pending = pool.submit(dataset.frames, 0) if n > 0 else None
        for t in range(n):
            images = pending.result()
            pending = pool.submit(dataset.frames, t + 1) if t + 1 < n else None
            yield images


def with_next(items):
    """(item, the next item) for every item of an iterable; the last one's next is None."""
    now, ahead = itertools.tee(items)
    next(ahead, None)
    return itertools.zip_longest(now, ahead)


def track_pass(dataset, rig, configs: tuple, *, specs=None, prior_cfg: Optional[dict] = None,
               gt_markers: Optional[torch.Tensor] = None, board=None, progress: bool = True,
               desc: str = "track", earlier: Optional[torch.Tensor] = None,
               earlier_at_priors: bool = False, earlier_margin: Optional[float] = None, earlier_slack: float = 0.0,
               hypothesis_veto: bool = False,
               keypoints=None, pose_model=None) -> PassResult:
    """Track every frame of ``dataset`` from its given first-frame pose, with the priors in ``specs`` (a list of
    ``PriorSpec``; none for the initial step) added per frame as modalities.

    Args:
        dataset: ``torchtrack.data.Dataset``.  rig: the nominal ``Rig``.
        configs: (TrackerConfig, RegionConfig, ColourConfig).
        gt_markers: (T, 15, 3) in the rig's marker order, only to score and show progress.
        board: optional ``report.tb.TrackingBoard``-like object with ``frame(t, info, err)``.
        earlier: optional (T, P) poses of an earlier pass (the previous iteration), or (K, T, P) of K earlier
            passes (newest first, ``[loop] earlier_passes``): at every frame where no prior acts, an earlier pose
            replaces the tracked one if it explains the images better (``Tracker.keep_better``, region energy), so
            that a re-track cannot lose, far from the priors, what an earlier pass had tracked well (``[loop]
            keep_better_earlier``).
        earlier_at_priors: also at frames where priors act, where the earlier pose must then also cost no more
            on each active prior (``Tracker.keep_better``; ``[loop] earlier_at_prior_frames``).
        earlier_margin: at frames where priors act, also keep the earlier pose where it explains the images
            better by more than this fraction of its image energy, whatever the priors say (``[loop]
            image_margin``; None = not).
        hypothesis_veto: the priors of ``specs`` also veto a leg hypothesis that costs them more (beyond
            ``earlier_slack``) at a frame (``Tracker.step``'s ``veto``; ``[loop] hypothesis_veto``).
        earlier_slack: ``Tracker.keep_better``'s slack for the priors of ``specs``: one of them blocks the earlier
            pose only where it costs more there by more than this, in its own units (``[loop] prior_slack``; 0 =
            any increase blocks; the pose model and a temporal term keep 0).
        keypoints: optional ``keypoints(t, rig) -> list of modalities``: the 2D keypoints of frame t as a
            modality where a recording has them (``keypoint_modalities``; off by default).
        pose_model: optional (``make(image) -> PoseModelModality``, gate, gate_frames) (``pose_model_modality``):
            the class-agnostic pose prior, deferring to this pass's region modality, added at every frame where no
            prior of ``specs`` acts and, with gate > 0, the confidence (``tracking/confidence.py``, from frame
            REFERENCE_FRAMES + 1 on) was below the gate at the gate_frames frames before it (``[pose_model]`` of
            configs/priors.toml).
    """
    tcfg, rcfg, ccfg = configs
    tracker = Tracker(rig, dataset.cameras, tcfg, rcfg, ccfg)
    if any(h.startswith("model_") for h in tcfg.leg_hypotheses) and tcfg.leg_hypothesis_every > 0:
        from torchtrack.core import load_config
        from torchtrack.motion.posemodel import build_pose_model, pose_model_config

        cfg = prior_cfg if prior_cfg is not None else load_config(None, "priors.toml")
        tracker.pose_model = build_pose_model(pose_model_config(dict(cfg.get("pose_model", {}))))
    own = list(tracker.modalities)                # region (+ the tracker's temporal term if configured)
    pose_prior, gate = (pose_model[0](tracker.region), LowConfidenceGate(*pose_model[1:])) \
        if pose_model is not None else (None, None)
    T = dataset.n_frames
    poses, errors, counts, agree, pixels = [], [], np.zeros(T, dtype=np.int64), [], []
    result = PassResult(pose=torch.empty(0), markers=torch.empty(0), error_mm=None)
    bar = tqdm(total=T, desc=desc, unit="frame", disable=not progress)
    drawer = None
    if board is not None and getattr(board, "image_every", 0) > 0 and getattr(board, "writer", None) is not None:
        from torchtrack.report.overlay import FrameDrawer
        drawer = FrameDrawer(dataset, rig)                      # TensorBoard overlay images every N frames
    # the next frame is read while this one is tracked, unless the overlay drawer reads the data set too
    frames = read_ahead(dataset, T) if drawer is None else (dataset.frames(t) for t in range(T))
    try:
        for t, (images, next_images) in enumerate(with_next(f[None] for f in frames)):   # (1, C, H, W, 3)
            if t == 0:
                pose = tracker.start(dataset.init_pose[None], images, next_images=next_images)
                info = None
                agree.append(tracker.agreement0[0].numpy())
                pixels.append(tracker.pixels0[0].numpy())
            else:
                mods = prior_modalities(specs, t, rig, tracker, prior_cfg, dataset.fps) if specs else []
                counts[t] = len(mods)
                if keypoints is not None:
                    mods += keypoints(t, rig)
                pose_term = [pose_prior] if pose_prior is not None and counts[t] == 0 and gate.is_open() else []
                tracker.modalities = [*own, *mods, *pose_term]
                cand = None
                if earlier is not None and (earlier_at_priors or earlier_margin is not None or not mods):
                    cand = earlier[t][None] if earlier.dim() == 2 else earlier[:, t, None]
                named = {m.name: earlier_slack for m in mods}
                pose, info = tracker.step(images, candidates=cand, margin=earlier_margin,
                                          dominance=earlier_at_priors or not mods, next_images=next_images,
                                          slack=named if earlier_slack else 0.0,
                                          veto=named if hypothesis_veto and mods else None)
                if earlier is not None:
                    result.taken.append(info.timing.get("candidate_taken", 0.0))
                if info.hypotheses is not None and info.hypotheses.vetoed is not None \
                        and bool(info.hypotheses.vetoed.any()):
                    result.vetoed.append(t)
                result.ms.append(info.ms)
                result.lm_iterations.append(int(info.lm_iterations[0]))
                agree.append(info.agreement[0].numpy())
                pixels.append(info.pixels[0].numpy())
            poses.append(pose[0].double())
            # this frame's confidence (the reference is fixed once frame REFERENCE_FRAMES is tracked)
            confidence = float(confidence_at(agree[-1], reference_agreement(agree[:REFERENCE_FRAMES + 1]), pixels[0]))
            if gate is not None:
                gate.update(t, confidence)
            post = {}
            if gt_markers is not None:
                err = float(per_frame_error_mm(rig.markers(pose[0])[None], gt_markers[t:t + 1])[0])
                errors.append(err)
                post = {"err_mm": f"{err:.0f}", "mean_mm": f"{np.mean(errors):.1f}"}
            if board is not None and info is not None:
                board.frame(t, info, errors[-1] if errors else None, confidence=confidence)
            if drawer is not None and board.wants_image(t):
                board.overlay(t, drawer.draw(t, pose[0].double().numpy()))
            bar.set_postfix(post, refresh=False)
            bar.update(1)
    finally:
        bar.close()
        frames.close()
        tracker.close()
        if drawer is not None:
            drawer.close()
    result.pose = torch.stack(poses)
    result.markers = rig.markers(result.pose.float()).double()
    result.error_mm = np.asarray(errors) if errors else None
    result.prior_count = counts
    result.agreement, result.agreement_pixels = np.stack(agree), np.stack(pixels)
    result.link_names = list(tracker.region.link_names)
    return result


def keypoint_modalities(dataset, rc: dict):
    """``keypoints(t, rig)`` for ``track_pass``: a ``KeypointModality`` of a recording's keypoints at frame t
    (``[recording] keypoint_weight`` > 0; σ ``keypoint_sigma_px`` in original pixels, scaled to the working
    images), or None when off or the data set has no keypoints."""
    from torchtrack.data.keypoints import KEYPOINT_SITES
    from torchtrack.tracking.modalities.keypoints import keypoint_modality_from

    weight = float(rc.get("keypoint_weight", 0.0))
    if weight <= 0 or not hasattr(dataset, "keypoints"):
        return None
    sigma = float(rc.get("keypoint_sigma_px", 8.0)) * dataset.scale
    kset = rc.get("keypoint_set", "auto")

    def at(t: int, rig) -> list:
        kp = dataset.keypoints(t, kset)
        if kp is None:
            return []
        sites, uv, conf = kp
        return [keypoint_modality_from(rig, dataset.cameras, sites, uv[None], conf[None], KEYPOINT_SITES,
                                       sigma_px=sigma, weight=weight)]
    return at


def specs_signature(specs, earlier: Optional[torch.Tensor] = None, earlier_at_priors: bool = False,
                    earlier_margin: Optional[float] = None, earlier_slack: float = 0.0,
                    hypothesis_veto: bool = False) -> str:
    """An exact fingerprint of what a pass depends on besides the data: the list of ``PriorSpec`` (every field,
    arrays by their bytes) and, with ``[loop] keep_better_earlier``, the earlier poses it may keep and where.
    Two iterations with the same signature track with the same modalities and candidates at every frame, and
    tracking is deterministic, so the second can reuse the first one's pass. No priors and no earlier poses =
    the initial step's signature."""
    import hashlib

    h = hashlib.sha256()
    if hypothesis_veto and specs:
        h.update(f"veto:{float(earlier_slack)!r}".encode())
    for sp in specs or ():
        h.update(repr((sp.kind, sp.side, sp.start, sp.end, float(sp.confidence), sp.source, sp.target_hit,
                       sp.joint_names)).encode())
        for arr in (sp.targets, sp.reference_frames):
            h.update(b"-" if arr is None else np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    if earlier is not None:
        h.update(f"earlier:{bool(earlier_at_priors)}:{earlier_margin!r}".encode())
        if earlier_slack:
            h.update(f"slack:{float(earlier_slack)!r}".encode())
        h.update(np.ascontiguousarray(earlier.detach().double().numpy()).tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class TrackedMatching:
    """How a *tracked* pass is matched to the MTs (configs/retrieval.toml ``[classify]``, ``tracked_matching``):
    ignore: 1-based features left out of the MT cost (``tracked_ignore_features``); hybrid_overlap: with ignore,
    also match on all 41 features and combine (``tracked_hybrid``, ``combine_classifications``); None = off."""
    ignore: tuple[int, ...] = ()
    hybrid_overlap: Optional[float] = None

    def to_dict(self) -> dict:
        """The settings as classification.json records them."""
        return {"ignored_features": list(self.ignore), "hybrid_max_overlap": self.hybrid_overlap}


def classify_poses(rig, pose: torch.Tensor, fps: float, database, tau: float,
                   matching: TrackedMatching = TrackedMatching()) -> Classification:
    """MT classification (docs/retrieval.md §5) of tracked poses (T, P) through the nominal rig's points, matched as
    ``matching`` says: without its ``ignore`` features, or (hybrid) both ways with the hits combined. Each hit
    records the features it was matched without (``Hit.ignored``)."""
    with intra_op_threads(1):
        features = compute_features_from_poses(rig, pose.double()[None], fps)[0]
    reduced = classify_features(database.templates, features, fps, tau, matching.ignore)
    if not matching.ignore or matching.hybrid_overlap is None:
        return reduced
    full = classify_features(database.templates, features, fps, tau)
    return combine_classifications(full, reduced, matching.hybrid_overlap)


def tracked_matching(retrieval_cfg: dict) -> TrackedMatching:
    """The ``TrackedMatching`` of configs/retrieval.toml's ``[classify]``, validated (missing keys = off)."""
    return TrackedMatching(tuple(tracked_ignore_features(retrieval_cfg)), tracked_hybrid_overlap(retrieval_cfg))


def tracked_ignore_features(retrieval_cfg: dict) -> list[int]:
    """``[classify] tracked_ignore_features`` of configs/retrieval.toml, validated (missing = none)."""
    from torchtrack.core import InputError
    from torchtrack.retrieval.classify import check_ignored_features

    value = retrieval_cfg.get("classify", {}).get("tracked_ignore_features", [])
    if not isinstance(value, (list, tuple)):
        raise InputError("configs/retrieval.toml", "classify.tracked_ignore_features",
                         f"expected a list of feature numbers, got {value!r}")
    try:
        return check_ignored_features(value, "classify.tracked_ignore_features")
    except ValueError as e:
        raise InputError("configs/retrieval.toml", "classify.tracked_ignore_features", str(e)) from None


def tracked_hybrid_overlap(retrieval_cfg: dict) -> Optional[float]:
    """``[classify] tracked_hybrid`` and ``hybrid_max_overlap`` of configs/retrieval.toml, validated: the overlap
    fraction for ``classify_poses`` when the hybrid matching is on, None when off (or missing)."""
    from torchtrack.core import InputError

    c = retrieval_cfg.get("classify", {})
    on = c.get("tracked_hybrid", False)
    if not isinstance(on, bool):
        raise InputError("configs/retrieval.toml", "classify.tracked_hybrid", f"expected true or false, got {on!r}")
    if not on:
        return None
    v = c.get("hybrid_max_overlap", 0.5)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= float(v) <= 1.0:
        raise InputError("configs/retrieval.toml", "classify.hybrid_max_overlap",
                         f"expected a fraction in [0, 1], got {v!r}")
    return float(v)


def open_input(path: str | Path, recording_cfg: Optional[dict] = None, log=print):
    """(dataset, rig) of a data set folder (``cameras.json``) or a user's recording (``data.recording``). The
    rig is the subject's body where the folder has a ``body.json`` (``torchtrack init``), else the bundled one."""
    from torchtrack.core import load_config
    from torchtrack.data import load_dataset
    from torchtrack.data.recording import appearance_groups, is_recording, load_recording
    from torchtrack.rig import Rig

    body = Path(path) / "body.json"
    rig = Rig.load(body) if body.is_file() else Rig.load()
    if is_recording(path):
        cfg = recording_cfg if recording_cfg is not None else load_config(None, "recording.toml")
        rc = cfg.get("recording", {})
        rig = appearance_groups(rig, rc.get("appearance_groups", "rig"))
        return load_recording(path, rc, rig.param_names, rig=rig, log=log), rig
    return load_dataset(path, param_names=rig.param_names), rig


def subject_surface(dataset, rig, track_cfg: dict, configs: tuple):
    """The subject's surface offset of configs/track.toml's ``[surface]``: its ``offset`` in metres, or with
    ``offset = "auto"`` the one that best explains the first frame at its given pose among ``grid``
    (``tracking.surface.estimate_surface_offset``; with ``blur = false`` on colour models of the images without
    ``[colour] blur_sigma``'s pre-filter). Returns a ``SurfaceOffsetFit`` (grid and scores empty for a
    given offset); an InputError naming the key for a value out of range."""
    from torchtrack.core import InputError, known_keys
    from torchtrack.rig.rig import is_surface_offset
    from torchtrack.tracking.surface import SurfaceOffsetFit, estimate_surface_offset

    src = "configs/track.toml"
    sec = known_keys(track_cfg.get("surface", {}), ("offset", "grid", "blur"), src, "surface")
    offset = sec.get("offset", 0.0)
    if offset != "auto":
        if not is_surface_offset(offset):
            raise InputError(src, "surface.offset", f"expected \"auto\" or metres in [-0.05, 0.1], got {offset!r}")
        return SurfaceOffsetFit(float(offset), (), ())
    grid = sec.get("grid", [])
    if (not isinstance(grid, list) or not grid
            or not all(is_surface_offset(d) for d in grid)
            or any(b <= a for a, b in zip(grid, grid[1:]))):
        raise InputError(src, "surface.grid", f"expected increasing metres in [-0.05, 0.1], got {grid!r}")
    blur = sec.get("blur", True)
    if not isinstance(blur, bool):
        raise InputError(src, "surface.blur", f"expected true or false, got {blur!r}")
    if not blur:                                   # the colour models of the estimate on the raw images
        tcfg, rcfg, ccfg = configs
        configs = (tcfg, rcfg, dataclasses.replace(ccfg, blur_sigma=0.0))
    t0 = time.perf_counter()
    images = torch.as_tensor(dataset.frames(0))[None]
    fit = estimate_surface_offset(rig, dataset.cameras, images, dataset.init_pose[None], configs, grid)
    print(f"surface: {1000 * fit.offset:.1f} mm over the rig's body, from the first frame "
          f"({len(grid)} candidates, {time.perf_counter() - t0:.1f} s)")
    if len(grid) > 1 and fit.offset in (grid[0], grid[-1]):
        print(f"surface: warning: the best offset is at the end of surface.grid ({1000 * fit.offset:.1f} mm); the "
              f"first frame does not pin it down (set surface.offset to metres, or widen the grid)")
    return fit


def save_pass(it_dir: Path, rig, res: PassResult, fps: float, world_from_internal: Optional[np.ndarray] = None
              ) -> None:
    """poses.npz (pose (T, P), param_names, fps, frames, prior_count (T,) priors active per frame, with
    ``[loop] keep_better_earlier`` earlier_kept (T,) bool and, where a prior refused a leg hypothesis
    (``[loop] hypothesis_veto``), hypothesis_vetoed (T,) bool) and markers.npz of one pass, written atomically.
    The markers are in the calibration's world frame (``world_from_internal`` (3, 3) applied, where the
    calibration is not z-up); the poses in the tracker's z-up frame (poses.npz holds the matrix too)."""
    T = res.pose.shape[0]
    frames = np.arange(T)
    extra = {}
    if res.prior_count is not None:
        extra["prior_count"] = np.asarray(res.prior_count)
    if res.taken:                          # frame 0 is given
        extra["earlier_kept"] = np.concatenate([[False], np.asarray(res.taken) > 0.5])
    if res.vetoed:
        extra["hypothesis_vetoed"] = np.isin(frames, res.vetoed)
    Q = np.eye(3) if world_from_internal is None else np.asarray(world_from_internal, dtype=np.float64)
    atomic_save_npz(it_dir / "poses.npz", pose=res.pose.numpy(), param_names=np.array(rig.param_names),
                    fps=np.float64(fps), frames=frames, world_from_internal=Q, **extra)
    atomic_save_npz(it_dir / "markers.npz", markers=res.markers.numpy() @ Q.T,
                    marker_names=np.array(rig.marker_names), frames=frames)
    if res.agreement is not None:
        atomic_save_npz(it_dir / "agreement.npz", agreement=res.agreement, pixels=res.agreement_pixels,
                        link_names=np.array(res.link_names), frames=frames)


def load_pass(it_dir: Path, rig, gt_markers: Optional[torch.Tensor] = None, stop: Optional[int] = None
              ) -> PassResult:
    """A finished pass from its poses.npz (e.g. a shared initial step), cut to its first ``stop`` frames (tracking
    is causal: they saw only frames < stop) and scored like a fresh one against ``gt_markers`` (stop, 15, 3)."""
    from torchtrack.core import InputError

    path = Path(it_dir) / "poses.npz"
    if not path.is_file():
        raise InputError(str(path), None, "not found (the initial step to reuse)")
    with np.load(path) as z:
        if list(z["param_names"]) != list(rig.param_names):
            raise InputError(str(path), "param_names", "do not match the rig's")
        pose = torch.as_tensor(z["pose"], dtype=torch.float64)
        count = np.asarray(z["prior_count"]) if "prior_count" in z else np.zeros(len(pose), dtype=np.int64)
        kept = np.asarray(z["earlier_kept"], dtype=np.float64) if "earlier_kept" in z else None
        vetoed = np.flatnonzero(z["hypothesis_vetoed"]) if "hypothesis_vetoed" in z else np.zeros(0, dtype=np.int64)
    if stop is not None:
        if pose.shape[0] < stop:
            raise InputError(str(path), "pose", f"has {pose.shape[0]} frames, need {stop}")
        pose, count = pose[:stop], count[:stop]
        kept = None if kept is None else kept[:stop]
        vetoed = vetoed[vetoed < stop]
    markers = rig.markers(pose.float()).double()
    err = None if gt_markers is None else per_frame_error_mm(markers, gt_markers)
    res = PassResult(pose=pose, markers=markers, error_mm=err, prior_count=count,
                     taken=[] if kept is None else kept[1:].tolist(), vetoed=vetoed.tolist())
    if (Path(it_dir) / "agreement.npz").is_file():
        with np.load(Path(it_dir) / "agreement.npz") as z:
            res.agreement, res.agreement_pixels = z["agreement"][:stop], z["pixels"][:stop]
            res.link_names = [str(n) for n in z["link_names"]]
    return res


def check_same_pass_config(path: Path, track_cfg: dict, prior_cfg: dict, iteration: int, threads: int = 1) -> None:
    """Raise an InputError unless the run whose metrics.json is ``path`` tracked its iterations 1..``iteration``
    with this tracker configuration, these priors/loop settings (``[loop] earlier_passes`` may differ where it
    offers the same passes up to that iteration: min(iteration, N) equal; ``image_margin`` and ``prior_slack``
    where their values of iterations 1..``iteration`` are equal) and as many torch threads (another
    count changes the order of floating-point sums, which a re-track amplifies). ``[confidence]`` and
    ``[export]`` of configs/track.toml (reporting and the exported files only) and ``[allocation]`` /
    ``[confidence]`` of configs/priors.toml may differ: the latter act only through the priors, which
    ``check_same_priors`` compares."""
    import json

    from torchtrack.core import InputError

    if not path.is_file():
        raise InputError(str(path), None, "not found (the run whose iterations are reused)")
    doc = json.loads(path.read_text())
    cfg = doc.get("config", {})
    theirs_threads = doc.get("timing", {}).get("threads")
    if theirs_threads != threads:
        raise InputError(str(path), "timing.threads", f"that run tracked with {theirs_threads} threads, this one "
                                                      f"with {threads}: its passes would not be this run's")

    def passes(c):
        return min(iteration, int(c.get("loop", {}).get("earlier_passes", 1)))

    def tracked(c):             # configs/track.toml without [confidence] and [export] (not the passes)
        return {k: v for k, v in c.items() if k not in ("confidence", "export")}

    def rest(c):                # configs/priors.toml without [allocation], [confidence] and the per-iteration keys
        c = copy.deepcopy({k: v for k, v in c.items() if k not in ("allocation", "confidence")})
        for key in ("earlier_passes", "image_margin", "prior_slack"):
            c.get("loop", {}).pop(key, None)
        if not c.get("loop", {}).get("hypothesis_veto", False):
            c.get("loop", {}).pop("hypothesis_veto", None)       # off: as in runs from before the key
        return c

    def margins(c):             # the image margins and prior slacks of iterations 1..iteration
        m, s = _image_margins(c.get("loop", {})), _prior_slacks(c.get("loop", {}))
        return [(image_margin_at(m, k), image_margin_at(s, k)) for k in range(1, iteration + 1)]

    if tracked(cfg.get("track", {})) != tracked(track_cfg):
        raise InputError(str(path), "config.track", "differs from this run's: its passes cannot be reused")
    theirs = cfg.get("priors", {})
    if rest(theirs) != rest(prior_cfg) or passes(theirs) != passes(prior_cfg) or margins(theirs) != margins(prior_cfg):
        raise InputError(str(path), "config.priors", f"differs from this run's for iteration {iteration}: that "
                                                     "pass cannot be reused")


def check_same_priors(specs, path: Path, iteration: int) -> None:
    """Raise an InputError unless the priors saved at ``path`` (an earlier run's iteration) equal ``specs``."""
    from torchtrack.core import InputError
    from torchtrack.priors import PriorSpec, load_priors

    if not path.is_file():
        raise InputError(str(path), None, "not found (the iteration to reuse)")
    theirs, _ = load_priors(path)
    # a fresh spec rounds as it is written; its round trip through the file is what the other run wrote
    if [s.to_dict() for s in theirs] != [PriorSpec.from_dict(s.to_dict()).to_dict() for s in specs]:
        raise InputError(str(path), None, f"differs from the priors this run allocates for iteration {iteration} "
                                          "(another configuration?): that pass cannot be reused")


def allocate_for_iteration(it_dir: Path, rig, previous: torch.Tensor, fps: float, database, tau: float,
                           prior_cfg: dict, iteration: int,
                           matching: TrackedMatching = TrackedMatching()) -> tuple[list, Classification, dict]:
    """Classify the previous pass (``classify_poses`` as ``matching`` says) and allocate its
    priors; writes classification.json/.npz and priors.json. Returns (specs, classification, timing in ms)."""
    t0 = time.perf_counter()
    cls = classify_poses(rig, previous, fps, database, tau, matching)
    t1 = time.perf_counter()
    specs = allocate_priors(cls, database, fps, previous, prior_cfg, param_names=rig.param_names)
    t2 = time.perf_counter()
    write_classification(it_dir / "classification", cls, {"iteration": iteration, "source": "previous pass",
                                                          **matching.to_dict()},
                         transfer_all_priors(cls.hits, database.templates))
    save_priors(it_dir / "priors.json", specs, {"fps": fps, "tau": tau, "iteration": iteration})
    return specs, cls, {"classify_ms": 1000 * (t1 - t0), "allocate_ms": 1000 * (t2 - t1)}


def run_pipeline(dataset_dir: str | Path, out: str | Path, *, iterations: int, track_cfg: dict,
                 retrieval_cfg: dict, prior_cfg: dict, frames: Optional[tuple[int, int]] = None,
                 progress: bool = True, tensorboard: bool = True, threads: int = 1, templates=None,
                 initial: Optional[str | Path] = None, initial_upto: int = 0,
                 recording_cfg: Optional[dict] = None, tb_image_every: int = 25) -> dict:
    """Iteration 0 (the initial step) and ``iterations`` prior-stabilised iterations on a data set.

    Writes ``RUN/iter<k>/`` for every pass and rewrites ``RUN/metrics.json`` after each pass (atomically), so a
    crash or Ctrl-C keeps the finished iterations. Tracking always runs from frame 0 (the given pose) to
    ``frames[1]``; ``frames[0]`` only limits what is scored. ``initial``: a run folder whose iteration 0 is
    reused instead of tracking it again (ablations of the priors share one initial step); ``initial_upto`` = n
    also reuses its iterations 1..n (a variant that changes only later iterations), after checking that the
    priors this run allocates for each of them equal the ones that run tracked with (n = ``iterations`` tracks
    nothing: it checks that another classification or allocation setting gives that run's priors). Returns the
    metrics document.
    """
    from torchtrack.core import InputError, atomic_write_json
    from torchtrack.data import GROUNDTRUTH_FILE, load_groundtruth
    from torchtrack.export import export_smoothing
    from torchtrack.report.metrics import error_by_segment, summarize
    from torchtrack.report.tb import TrackingBoard
    from torchtrack.retrieval.database import load_database
    from torchtrack.tracking.tracker import config_from_dict

    if iterations < 0:
        raise InputError("--iterations", str(iterations), "must be 0 or more")
    if initial_upto and (initial is None or not 0 <= initial_upto <= iterations):
        raise InputError("--initial-upto", str(initial_upto),
                         f"needs --initial and 0 <= N <= --iterations ({iterations})")
    try:
        configs = config_from_dict(track_cfg, "configs/track.toml")
    except InputError:
        raise
    except (ValueError, TypeError) as e:
        raise InputError("configs/track.toml", None, str(e)) from None
    smooth_s = export_smoothing(track_cfg)
    try:
        conf_cfg = ConfidenceConfig(**track_cfg.get("confidence", {}))
    except TypeError as e:
        raise InputError("configs/track.toml", "confidence", str(e)) from None
    torch.set_num_threads(threads)
    out = Path(out)
    ds, rig = open_input(dataset_dir, recording_cfg)
    try:
        surface = subject_surface(ds, rig, track_cfg, configs)
    except BaseException:
        ds.close()
        raise
    rig = rig.with_surface_offset(surface.offset)
    if getattr(ds, "floor_height", None) is not None:       # the floor of a user's recording, not z = 0
        prior_cfg = copy.deepcopy(prior_cfg)
        prior_cfg["modalities"]["foot_on_ground"]["ground"] = float(ds.floor_height)
    first, stop = frames if frames is not None else (0, ds.n_frames)
    gt_markers, labels = None, None
    if (Path(dataset_dir) / GROUNDTRUTH_FILE).is_file():  # for scoring only: never reaches the tracker
        gt = load_groundtruth(dataset_dir)
        names = list(gt.marker_names)
        gt_markers = gt.markers[:stop, [names.index(n) for n in rig.marker_names]]
        labels = list(gt.labels)[:stop]
    view = _FirstFrames(ds, stop)
    keypoints = keypoint_modalities(ds, (recording_cfg or {}).get("recording", {}))
    database = load_database(templates) if iterations else None
    tau = float(retrieval_cfg["classify"]["tau"])
    matching = tracked_matching(retrieval_cfg)
    doc = {"dataset": str(Path(dataset_dir).resolve()), "iterations": [],
           "timing": {"threads": threads, "iterations": []},
           "config": {"track": track_cfg, "retrieval": retrieval_cfg, "priors": prior_cfg},
           "surface": surface.to_dict()}
    keep_earlier, earlier_at_priors, margins, earlier_passes = _loop_options(prior_cfg)
    slacks = _prior_slacks(prior_cfg.get("loop", {}))
    veto = bool(prior_cfg.get("loop", {}).get("hypothesis_veto", False))
    pose_model = pose_model_modality(prior_cfg, rig)
    if initial_upto:
        check_same_pass_config(Path(initial) / "metrics.json", track_cfg, prior_cfg, initial_upto, threads)
    previous, history = None, []          # history: the poses of every pass so far, oldest first
    passes: dict = {}                     # specs signature -> (iteration, PassResult) of the passes tracked so far
    t_all = time.perf_counter()
    try:
        for k in range(iterations + 1):
            it_dir = out / f"iter{k}"
            it_dir.mkdir(parents=True, exist_ok=True)
            timing = {"iteration": k}
            specs = None
            if k > 0:
                specs, cls, tm = allocate_for_iteration(it_dir, rig, previous.pose, ds.fps, database, tau,
                                                        prior_cfg, k, matching)
                timing.update(tm, hits=len(cls.hits), priors=len(specs))
            t0 = time.perf_counter()
            earlier = None
            if k > 0 and keep_earlier:            # (K, T, P): the last earlier_passes passes, newest first
                earlier = torch.stack(history[::-1][:earlier_passes])
            earlier_margin = image_margin_at(margins, k) if k > 0 else None
            earlier_slack = image_margin_at(slacks, k) if k > 0 else 0.0
            sig = specs_signature(specs, earlier, earlier_at_priors, earlier_margin, earlier_slack, veto)
            if 0 < k <= initial_upto:
                src = Path(initial) / f"iter{k}"
                try:
                    check_same_priors(specs, src / "priors.json", k)
                except InputError:
                    shutil.rmtree(it_dir)            # only this iteration's classification and priors
                    raise
                res = load_pass(src, rig, gt_markers, stop)
                timing["reused_from"] = str(Path(initial).resolve())
            elif k > 0 and sig in passes:
                # the same priors as an earlier iteration (e.g. none at all: the initial step again)
                j, res = passes[sig]
                timing["reused_pass_of_iteration"] = j
                print(f"iteration {k}: the same priors as iteration {j} ({len(specs)}); its pass is reused "
                      f"(tracking is deterministic)")
            elif k == 0 and initial is not None:
                res = load_pass(Path(initial) / "iter0", rig, gt_markers, stop)
                timing["reused_from"] = str(Path(initial).resolve())
            else:
                board = TrackingBoard(out / "tb" / f"iter{k}", enabled=tensorboard, image_every=tb_image_every)
                try:
                    res = track_pass(view, rig, configs, specs=specs, prior_cfg=prior_cfg, gt_markers=gt_markers,
                                     board=board, progress=progress, desc=f"iter {k}", earlier=earlier,
                                     earlier_at_priors=earlier_at_priors, earlier_margin=earlier_margin,
                                     earlier_slack=earlier_slack, hypothesis_veto=veto, keypoints=keypoints,
                                     pose_model=pose_model)
                finally:
                    board.close()
            passes.setdefault(sig, (k, res))
            timing["track_s"] = time.perf_counter() - t0
            timing["track_ms_per_frame"] = float(np.mean(res.ms)) if res.ms else None
            timing["track_ms_per_frame_median"] = float(np.median(res.ms)) if res.ms else None
            if earlier is not None:
                timing["earlier_pose_kept_frames"] = int(round(sum(res.taken)))
            if veto and k > 0:
                timing["hypothesis_vetoed_frames"] = list(res.vetoed)
            timing["lm_iterations_per_frame"] = float(np.mean(res.lm_iterations)) if res.lm_iterations else None
            save_pass(it_dir, rig, res, ds.fps, getattr(ds, "world_from_internal", None))
            if res.agreement is not None:
                conf = {"iteration": k, **summarize_confidence(res.agreement, res.agreement_pixels, res.link_names,
                                                                conf_cfg)}
                doc.setdefault("confidence", []).append(conf)
                _warn_lost(k, conf, first, stop)
            if res.error_mm is not None:
                row = {"iteration": k, **summarize(res.error_mm[first:stop]), "frames": [first, stop],
                       "by_segment": error_by_segment(res.error_mm[first:stop], labels[first:stop])}
                doc["iterations"].append(row)
                print(f"iteration {k}: mean {row['mean_mm']:.1f} mm, std {row['std_mm']:.1f} mm, "
                      f"max {row['max_mm']:.1f} mm over frames {first}..{stop - 1}")
            doc["timing"]["iterations"].append(timing)
            doc["timing"]["track_ms_per_frame"] = doc["timing"]["iterations"][0]["track_ms_per_frame"]
            doc["timing"]["total_s"] = time.perf_counter() - t_all
            atomic_write_json(out / "metrics.json", doc)
            if tensorboard:
                _log_iteration(out / "tb", k, doc["iterations"][-1] if res.error_mm is not None else None,
                               cls if k > 0 else None)
            previous = res
            history.append(res.pose)
        if iterations > 0:
            # the classification *after* the last iteration (the paper's check that the hits cover walking and
            # jogging and none lie in the balancing): RUN/final/classification.json (+ .npz)
            t0 = time.perf_counter()
            cls = classify_poses(rig, previous.pose, ds.fps, database, tau, matching)
            write_classification(out / "final" / "classification", cls,
                                 {"iteration": iterations, "source": f"poses of iteration {iterations}",
                                  **matching.to_dict()},
                                 transfer_all_priors(cls.hits, database.templates))
            doc["timing"]["final_classify_ms"] = 1000 * (time.perf_counter() - t0)
            doc["final_hits"] = [h.to_dict() for h in cls.hits]
            doc["timing"]["total_s"] = time.perf_counter() - t_all
            atomic_write_json(out / "metrics.json", doc)
        if smooth_s > 0:
            sm = doc["smoothed"] = smoothing_summary(rig, previous.pose, ds.fps, smooth_s, iterations, gt_markers,
                                                     labels, first, stop)
            atomic_write_json(out / "metrics.json", doc)
            scored = (f"; mean {sm['mean_mm']:.1f} mm, std {sm['std_mm']:.1f} mm, max {sm['max_mm']:.1f} mm"
                      if "mean_mm" in sm else "")
            print(f"iteration {iterations} smoothed (sigma {1000 * smooth_s:.0f} ms, as exported): marker jitter "
                  f"{sm['jitter_mm']['tracked']:.1f} -> {sm['jitter_mm']['smoothed']:.1f} mm per frame^2{scored}")
    finally:
        ds.close()
    return doc


def smoothing_summary(rig, pose: torch.Tensor, fps: float, smooth_s: float, iteration: int,
                      gt_markers: Optional[torch.Tensor], labels: Optional[list], first: int, stop: int) -> dict:
    """metrics.json's ``"smoothed"``: what the export's smoothing (``[export] smooth_s``,
    ``motion.smoothing.smooth_poses``) does to the last iteration's poses (T, P): the markers' jitter
    (``jitter_mm``) before and after, and with ground truth the error as for an iteration (frames first..stop-1)."""
    from torchtrack.motion.smoothing import jitter_mm, smooth_poses
    from torchtrack.report.metrics import error_by_segment, summarize

    smooth = smooth_poses(pose, fps, smooth_s, rig.lower, rig.upper)
    raw_m, smooth_m = rig.markers(pose.float()).double(), rig.markers(smooth.float()).double()
    row = {"iteration": iteration, "sigma_s": smooth_s, "frames": [first, stop],
           "jitter_mm": {"tracked": jitter_mm(raw_m[first:stop]), "smoothed": jitter_mm(smooth_m[first:stop])}}
    if gt_markers is not None:
        err = per_frame_error_mm(smooth_m, gt_markers)[first:stop]
        row.update(summarize(err), by_segment=error_by_segment(err, labels[first:stop]))
    return row


def _warn_lost(k: int, conf: dict, first: int, stop: int) -> None:
    """Print a warning for each likely lost stretch of iteration ``k`` (``tracking/confidence.py``)."""
    lost = [x for x in conf["lost"] if x["frames"][1] >= first and x["frames"][0] < stop]
    if not lost:
        return
    spans = ", ".join(f"{a}-{b} ({', '.join(x['weakest_links'][:2])})" for x in lost[:6] for a, b in [x["frames"]])
    more = f" and {len(lost) - 6} more" if len(lost) > 6 else ""
    print(f"iteration {k}: warning: the track is likely lost in {conf['lost_frames']} frames "
          f"({100 * conf['lost_share']:.0f} %, confidence < {conf['threshold']}): frames {spans}{more}")


def _loop_options(prior_cfg: dict) -> tuple[bool, bool, tuple, int]:
    """(keep_better_earlier, earlier_at_prior_frames, image margins, earlier_passes) of configs/priors.toml's
    ``[loop]`` (a missing key is off, a negative margin too, earlier_passes defaults to 1; an unknown key is an
    error). The margins are one per loop iteration 1, 2, … (``image_margin_at``): a number for all of them, or a
    list whose last entry repeats; None where off."""
    from torchtrack.core import InputError, known_keys

    keys = ("keep_better_earlier", "earlier_at_prior_frames", "image_margin", "earlier_passes", "prior_slack",
            "hypothesis_veto")
    loop = known_keys(prior_cfg.get("loop", {}), keys, "configs/priors.toml", "loop")
    _prior_slacks(loop)
    if not isinstance(loop.get("hypothesis_veto", False), bool):
        raise InputError("configs/priors.toml", "loop.hypothesis_veto",
                         f"expected true or false, got {loop['hypothesis_veto']!r}")
    margins = _image_margins(loop)
    n = loop.get("earlier_passes", 1)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError("configs/priors.toml", "loop.earlier_passes", f"expected an integer >= 1, got {n!r}")
    return bool(loop.get(keys[0], False)), bool(loop.get(keys[1], False)), margins, n


def _per_iteration(loop: dict, key: str, default: float, lowest: float = -math.inf) -> tuple:
    """``[loop] key`` (a number, or a non-empty list with one per loop iteration from 1 on, the last repeating) as a
    tuple of floats; InputError unless every entry is a number (not NaN) ≥ ``lowest``."""
    from torchtrack.core import InputError

    v = loop.get(key, default)
    vs = v if isinstance(v, list) else [v]
    if not vs or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not x >= lowest for x in vs):
        low = "" if lowest == -math.inf else f" >= {lowest:g}"
        raise InputError("configs/priors.toml", f"loop.{key}", f"expected a number{low} or a non-empty list of "
                                                              f"them (one per loop iteration), got {v!r}")
    return tuple(float(x) for x in vs)


def _image_margins(loop: dict) -> tuple:
    """``[loop] image_margin`` as a tuple of margins (float, or None where negative: off), one per loop iteration
    from 1 on, the last repeating."""
    return tuple(m if m >= 0 else None for m in _per_iteration(loop, "image_margin", -1.0))


def _prior_slacks(loop: dict) -> tuple:
    """``[loop] prior_slack`` as a tuple of slacks ≥ 0, one per loop iteration from 1 on, the last repeating
    (a missing key, as in runs from before it: 0, every increase of a prior's cost blocks the earlier pose)."""
    return _per_iteration(loop, "prior_slack", 0.0, lowest=0.0)


def image_margin_at(margins: tuple, k: int) -> Optional[float]:
    """The entry of loop iteration ``k`` ≥ 1 of a per-iteration tuple (``_image_margins``, ``_prior_slacks``: the
    last entry repeats)."""
    return margins[min(k, len(margins)) - 1]


class _FirstFrames:
    """The first ``n`` frames of a data set (tracking always starts at the given frame 0)."""

    def __init__(self, ds, n: int):
        self.ds, self.n_frames = ds, n
        self.cameras, self.fps, self.init_pose = ds.cameras, ds.fps, ds.init_pose

    def frames(self, t: int):
        return self.ds.frames(t)


def _log_iteration(tb_dir: Path, k: int, row: Optional[dict], cls: Optional[Classification]) -> None:
    """Per-iteration TensorBoard scalars (mean/σ/max error) and the hits of the classification as text."""
    from torch.utils.tensorboard import SummaryWriter

    w = SummaryWriter(log_dir=str(tb_dir / "summary"))
    try:
        if row is not None:
            for key in ("mean_mm", "std_mm", "max_mm"):
                w.add_scalar(f"iteration/{key}", row[key], k)
        if cls is not None:
            lines = [f"| {h.class_name} | {h.start} | {h.end} | {h.cost:.3f} |" for h in cls.hits]
            w.add_text("classification/hits", "| class | start | end | cost |\n|---|---|---|---|\n" + "\n".join(lines), k)
            w.add_scalar("iteration/hits", len(cls.hits), k)
    finally:
        w.close()

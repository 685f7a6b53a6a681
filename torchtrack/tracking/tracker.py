"""The per-frame tracker (Baak et al. 2009, Sect. 2 "initial step"; M3T's tracker schedule).

Per frame t, for B independent problems at once:

1. Prediction: constant velocity from the previous two estimates, χ̂_t = χ_{t−1} + v·(χ_{t−1} − χ_{t−2})
   (v = ``velocity``; only χ_{t−1} at the second frame), clamped into the joint limits.
2. K correspondence iterations (coarse to fine: each modality with a ``set_iteration`` hook picks its line
   scale), each: every modality re-establishes its correspondences at the current pose (the region modality
   re-renders), then ``update_iters`` Levenberg–Marquardt steps of the shared solver over *all* modalities
   (Eq. 4 summed over views, plus whatever priors were added as further modalities), with the rig's joint
   limits and a Tikhonov term on the update (M3T regularises its Newton step the same way). With
   ``temporal_sigma_deg`` > 0 a temporal modality (``modalities/temporal.py``) pulls the pose toward the
   prediction of step 1 with σ degrees per joint angle: the dynamic model of a Kalman-style tracker, which
   holds a limb whose contours carry no information instead of letting it slide onto background edges.
   Every ``leg_hypothesis_every`` frames the leg hypotheses (``hypotheses.py``) are tracked too and the one that
   explains the images best is kept (``hypothesis_start = "prediction"``: spread over the frames, each started
   from the prediction and solved in the hypothesis process while this process tracks the frame).
3. The colour models are updated from the tracked pose (temporal learning rate; ``colour.py``). Given the next
   frame's images, a second thread computes the silhouette agreement meanwhile and then quantises the next
   frame around its prediction (``step``'s ``next_images``).

The tracker never sees ground truth; the first frame's pose is given (HumanEva's protocol allows it).
"""

from __future__ import annotations

import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import torch

from torchtrack.core.checks import known_keys
from torchtrack.core.threads import lower_priority
from torchtrack.tracking.colour import ColourConfig
from torchtrack.tracking.hypotheses import mirrored_leg, model_leg, uncrossed_legs
from torchtrack.tracking.modalities.region import RegionConfig, RegionModality
from torchtrack.tracking.modalities.temporal import temporal_modality
from torchtrack.tracking.modality import Modality
from torchtrack.tracking.parallel import HypothesisProcess, copy_modalities, frame_state, load_modalities, load_state
from torchtrack.tracking.solver import evaluate_modalities, levenberg_marquardt, modality_weight, robust_cost


LEG_HYPOTHESES = ("uncrossed", "mirror_left", "mirror_right", "model_left", "model_right")
PARALLEL = ("process", "thread")
HYPOTHESIS_START = ("tracked", "prediction")


@dataclass
class TrackerConfig:
    """Schedule and solver settings (``[tracker]`` in configs/track.toml).

    Attributes:
        correspondence_iters: K re-renders per frame.
        update_iters: LM iterations per correspondence iteration.
        velocity: factor of the constant-velocity prediction (0 = start from the previous pose).
        damping_init: LM λ at the start of every frame (then warm-started across its correspondence iterations).
        tikhonov_rot, tikhonov_trans: diagonal on the update per radian² (angles) / per metre² (root
            translation), in cost units.
        step_tol, cost_tol: LM tolerances.
        temporal_sigma_deg: σ of the temporal term toward the prediction, degrees per joint angle (0 = no such
            term; the root translation is left free).
        leg_hypothesis_every: every this many frames also track the leg hypotheses and keep the one with the
            best region energy (``hypotheses.py``); 0 = never.
        leg_hypotheses: which: "uncrossed" (knees and ankles swapped), "mirror_left" / "mirror_right" (that leg
            restarted from the mirror image of the other), "model_left" / "model_right" (that leg restarted from
            the pose model's mean given the rest of the body; needs ``Tracker.pose_model``).
        hypothesis_margin: a leg hypothesis replaces the tracked pose only where its region energy is higher by
            more than this fraction of the tracked pose's, s_h − s_p > margin·|s_p| (0 = wherever it is higher).
            Where the energies differ by little more than their noise, a switch crosses the legs about as often
            as it uncrosses them (docs/results.md, "Leg hypotheses that win by a margin").
        uncrossed_margin: the same for the "uncrossed" hypothesis, in place of ``hypothesis_margin``: crossed and
            uncrossed legs have nearly the same silhouettes, so that switch's energy gain is small either way.
        workers: solvers of the leg hypotheses side by side, the calling thread one of them, each other one with
            its own GL context (1 = one after another in the calling thread). Used where no LM callback is set
            (``_HypothesisWorkers.can_share``); the result does not depend on it: every solver of a hypothesis
            works on copies of the frame's modalities (``parallel.copy_modalities``).
        parallel: what the other solvers are: "process" (each a Python process of its own,
            ``parallel.HypothesisProcess``) or "thread" (threads of this process, ``_HypothesisWorkers``, which
            share its interpreter).
        hypothesis_start: where the leg hypotheses start. "tracked": every ``leg_hypothesis_every`` frames all of
            them, from the frame's tracked pose, after it is tracked. "prediction": each of them once per
            ``leg_hypothesis_every`` frames, spread over the frames (hypothesis j on the frames t with
            t ≡ j mod ``leg_hypothesis_every``: one per frame for five hypotheses every 5), from the frame's
            prediction, the tracked pose's own start; with ``parallel = "process"`` the hypothesis processes solve
            them while this process tracks the frame (else they are solved after it: the same result).
    """

    correspondence_iters: int = 4
    update_iters: int = 2
    velocity: float = 0.5
    damping_init: float = 1e-3
    tikhonov_rot: float = 100.0
    tikhonov_trans: float = 1000.0
    step_tol: float = 1e-5
    cost_tol: float = 1e-6
    temporal_sigma_deg: float = 0.0
    leg_hypothesis_every: int = 0
    leg_hypotheses: Sequence[str] = ("uncrossed",)
    hypothesis_margin: float = 0.0
    uncrossed_margin: float = 0.0
    workers: int = 1
    parallel: str = "process"
    hypothesis_start: str = "tracked"

    def __post_init__(self):
        bad = [h for h in self.leg_hypotheses if h not in LEG_HYPOTHESES]
        if bad:
            raise ValueError(f"tracker.leg_hypotheses: unknown {bad}; expected some of {LEG_HYPOTHESES}")
        for key in ("hypothesis_margin", "uncrossed_margin"):
            if not float(getattr(self, key)) >= 0.0:
                raise ValueError(f"tracker.{key}: expected a fraction ≥ 0, got {getattr(self, key)}")
        if int(self.workers) < 1:
            raise ValueError(f"tracker.workers: expected at least 1, got {self.workers}")
        if self.parallel not in PARALLEL:
            raise ValueError(f"tracker.parallel: expected one of {PARALLEL}, got {self.parallel!r}")
        if self.hypothesis_start not in HYPOTHESIS_START:
            raise ValueError(f"tracker.hypothesis_start: expected one of {HYPOTHESIS_START}, "
                             f"got {self.hypothesis_start!r}")


@dataclass
class FrameInfo:
    """What one ``Tracker.step`` did, per problem (tensors with B first).

    Attributes:
        lm_iterations: (B,) LM iterations summed over the correspondence iterations.
        cost: (B,) final cost of the last LM run; initial_cost: (B,) cost of the first run at the prediction.
        lines: (B,) correspondence lines in the last update; abs_mu_px: (B,) their mean |μ| (pixels).
        ms: wall-clock milliseconds of the step (all problems together).
        timing: dict stage → milliseconds (render+correspondences, solve, leg hypothesis, colour update).
        agreement: (B, L) per body link, the mean posterior of its silhouette pixels in all views at the tracked
            pose under the colour models before this frame's update (``RegionModality.link_agreement``), or None;
            pixels: (B, L) their pixel counts. ``tracking/confidence.py`` turns them into a confidence.
        hypotheses: on a leg-hypothesis frame, the ``HypothesisChoice`` made (None on other frames).
    """

    lm_iterations: torch.Tensor
    cost: torch.Tensor
    initial_cost: torch.Tensor
    lines: torch.Tensor
    abs_mu_px: torch.Tensor
    ms: float
    timing: dict = field(default_factory=dict)
    agreement: Optional[torch.Tensor] = None
    pixels: Optional[torch.Tensor] = None
    hypotheses: Optional["HypothesisChoice"] = None


@dataclass
class HypothesisChoice:
    """What ``Tracker.choose_leg_hypothesis`` did, per problem.

    Attributes:
        pose: (B, P) the pose kept.  kinds: the N hypotheses tried (of ``TrackerConfig.leg_hypotheses``).
        score: (B,) the tracked pose's ``RegionModality.image_score``; scores: (N, B) each refined hypothesis's.
        kept: (B,) long, the index into ``kinds`` of the hypothesis kept, −1 where the tracked pose was.
        which: (N,) the positions of ``kinds`` in ``TrackerConfig.leg_hypotheses`` (default 0..N−1: all of them).
        vetoed: (N, B) bool, where a hypothesis that the images preferred was refused because a vetoing prior
            costs more at it (``Tracker.step``'s ``veto``); None where no veto was asked for, or no hypothesis
            beat the tracked pose on the images.
    """

    pose: torch.Tensor
    kinds: tuple
    score: torch.Tensor
    scores: torch.Tensor
    kept: torch.Tensor
    which: Optional[tuple] = None
    vetoed: Optional[torch.Tensor] = None

    @property
    def kept_kind(self) -> torch.Tensor:
        """(B,) long, the position in ``TrackerConfig.leg_hypotheses`` of the hypothesis kept (−1: none)."""
        which = torch.tensor(self.which if self.which is not None else range(len(self.kinds)), dtype=torch.long)
        return torch.where(self.kept >= 0, which[self.kept.clamp_min(0)], -1)

    @property
    def switched(self) -> float:
        """The fraction of problems that took a hypothesis."""
        return float((self.kept >= 0).float().mean())

    @property
    def gain(self) -> torch.Tensor:
        """(B,) the best hypothesis's relative gain in region energy, (s_h − s_p) / |s_p|."""
        return (self.scores.max(0).values - self.score) / self.score.abs().clamp_min(1e-12)


def config_from_dict(cfg: dict, source: Optional[str] = None) -> tuple[TrackerConfig, RegionConfig, ColourConfig]:
    """Build the three configs from a parsed configs/track.toml (sections tracker, region, colour); ``source``:
    the file named by an unknown key's error."""
    def pick(cls, sec):
        return cls(**known_keys(cfg.get(sec, {}), cls.__dataclass_fields__, source, sec))

    return pick(TrackerConfig, "tracker"), pick(RegionConfig, "region"), pick(ColourConfig, "colour")


class Tracker:
    """Track B problems frame by frame with a region modality and any further modalities.

    Args:
        rig: ``torchtrack.rig.Rig``.
        cameras: the C cameras (shared by the B problems).
        cfg, region, colour: configs (defaults if None).
        modalities: extra modalities (priors, soft constraints) added to the energy; the region modality
            comes first.
        renderer: optional shared ``Renderer``.
        callback: optional LM callback (``solver.LMIterate``), e.g. for TensorBoard.
        free_mask: optional (P,) bool, parameters to estimate (default all); e.g. the root only for a rigid body.
    """

    def __init__(self, rig, cameras, cfg: Optional[TrackerConfig] = None, region: Optional[RegionConfig] = None,
                 colour: Optional[ColourConfig] = None, modalities: Sequence[Modality] = (), renderer=None,
                 callback: Optional[Callable] = None, free_mask: Optional[torch.Tensor] = None):
        self.rig = rig
        self.cfg = cfg or TrackerConfig()
        self.region = RegionModality(rig, cameras, region, colour, renderer=renderer)
        self.temporal = None
        if self.cfg.temporal_sigma_deg > 0:
            self.temporal = temporal_modality(rig.param_names, self.cfg.temporal_sigma_deg)
        own = [self.temporal] if self.temporal is not None else []
        self.modalities: list[Modality] = [self.region, *own, *modalities]
        self.callback = callback
        self.free_mask = free_mask
        P = rig.n_params
        rot = torch.tensor([not n.startswith("root_t") for n in rig.param_names])
        self.tikhonov = torch.where(rot, torch.full((P,), self.cfg.tikhonov_rot),
                                    torch.full((P,), self.cfg.tikhonov_trans)).double()
        self.lower, self.upper = rig.lower.float(), rig.upper.float()
        self.history: list[torch.Tensor] = []
        self.agreement0: Optional[torch.Tensor] = None
        self.pixels0: Optional[torch.Tensor] = None
        self.frame = 0                      # frames tracked since ``start``
        self.switches = 0.0                 # problems (summed over frames) that took a leg hypothesis
        self.pose_model = None              # motion.posemodel.PoseGMM for the "model_*" leg hypotheses
        self._workers: Optional[_HypothesisWorkers] = None      # parallel = "thread"
        self._processes: list[HypothesisProcess] = []            # parallel = "process"
        self._tail: Optional[ThreadPoolExecutor] = None          # overlaps a frame's tail (``step``)
        self._ahead: Optional[tuple] = None                       # (next images, prediction, future of its cells)

    def clamp(self, pose: torch.Tensor) -> torch.Tensor:
        return torch.minimum(torch.maximum(pose, self.lower), self.upper)

    def start(self, pose0: torch.Tensor, images: torch.Tensor, next_images: Optional[torch.Tensor] = None
              ) -> torch.Tensor:
        """Begin at frame 0 with the given pose (B, P) and images (B, C, H, W, 3) uint8: the colour models are
        initialised from the split at ``pose0``. ``next_images``: as in ``step``. Returns the (clamped) pose."""
        pose0 = self.clamp(pose0.float())
        self._ahead = None
        self.region.set_images(images)
        self.region.update_colours(pose0, reset=True)
        self.agreement0, self.pixels0 = self.agreement(pose0)     # the reference of ``confidence.py``
        self.history = [pose0]
        self.frame = 0
        self.switches = 0.0
        self._prepare(next_images)
        return pose0

    def agreement(self, pose: torch.Tensor, hist: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Per body link the silhouette agreement (B, L) at ``pose`` (B, P) over all views, pixel-weighted, under the
        colour models ``hist`` (default the current ones), and its pixel counts (B, L)
        (``RegionModality.link_agreement``)."""
        a, n = self.region.link_agreement(pose, hist)
        count = n.sum(1)
        return (a * n).sum(1) / count.clamp_min(1), count

    def leg_hypothesis(self, kind: str, pose: torch.Tensor) -> torch.Tensor:
        """The starting pose (B, P) of leg hypothesis ``kind`` (``TrackerConfig.leg_hypotheses``) from ``pose``."""
        if kind == "uncrossed":
            return uncrossed_legs(self.rig, pose, self.lower, self.upper)
        if kind.startswith("model_"):
            self._check_pose_model(kind)
            return model_leg(self.rig, pose, kind.split("_")[1], self.pose_model, self.lower, self.upper)
        return mirrored_leg(self.rig, pose, kind.split("_")[1], self.lower, self.upper)

    def _check_pose_model(self, kind: str) -> None:
        """ValueError where hypothesis ``kind`` starts from the pose model and the tracker has none."""
        if kind.startswith("model_") and self.pose_model is None:
            raise ValueError(f"tracker.leg_hypotheses: {kind!r} needs the pose model (Tracker.pose_model)")

    def try_leg_hypotheses(self, pose: torch.Tensor) -> tuple[torch.Tensor, float]:
        """``choose_leg_hypothesis``'s pose (B, P) and the fraction of problems that switched (``pose`` and 0
        where no hypothesis is configured)."""
        if not self.cfg.leg_hypotheses:
            return pose, 0.0
        choice = self.choose_leg_hypothesis(pose)
        return choice.pose, choice.switched

    def hypotheses_due(self, frame: int) -> tuple:
        """The positions in ``leg_hypotheses`` of the hypotheses tried on frame ``frame`` (1 = the first frame
        after ``start``): all of them every ``leg_hypothesis_every`` frames, or with ``hypothesis_start =
        "prediction"`` hypothesis j on the frames t ≡ j (mod ``leg_hypothesis_every``)."""
        every, n = self.cfg.leg_hypothesis_every, len(self.cfg.leg_hypotheses)
        if every <= 0 or n == 0:
            return ()
        if self.cfg.hypothesis_start == "tracked":
            return tuple(range(n)) if frame % every == 0 else ()
        return tuple(j for j in range(n) if j % every == frame % every)

    def choose_leg_hypothesis(self, pose: torch.Tensor, which: Optional[Sequence[int]] = None,
                              veto: Optional[dict] = None) -> HypothesisChoice:
        """Track the configured leg hypotheses of ``pose`` (B, P) (those at positions ``which`` of
        ``leg_hypotheses``, default all) on the current images and keep, per problem, the one whose
        ``RegionModality.image_score`` beats ``pose``'s by the most beyond its margin (``hypothesis_margin``, or
        ``uncrossed_margin`` for "uncrossed", times |``pose``'s score|; the first of equals), where it does.

        ``veto`` (optional, modality name → slack): a hypothesis is refused where one of the frame's modalities of
        these names (the loop's template priors) costs more at it than at ``pose``, by more than its slack in its
        own units (``costlier_modalities``; ``[loop] hypothesis_veto``).

        With ``workers`` > 1 the hypotheses are solved side by side (``_HypothesisWorkers``); the result is the
        same. Needs at least one hypothesis in ``leg_hypotheses``."""
        which = self._which(which)
        starts = [self.leg_hypothesis(self.cfg.leg_hypotheses[j], pose) for j in which]
        return self._choose(pose, which, self._solve_starts(starts), veto=veto)

    def _which(self, which: Optional[Sequence[int]]) -> tuple:
        n = len(self.cfg.leg_hypotheses)
        if n == 0:
            raise ValueError("choose_leg_hypothesis: tracker.leg_hypotheses is empty")
        which = tuple(range(n)) if which is None else tuple(int(j) for j in which)
        if not which or not all(0 <= j < n for j in which):
            raise ValueError(f"choose_leg_hypothesis: positions {which} are not of the {n} leg_hypotheses")
        return which

    def _solve_starts(self, starts: list) -> list:
        """``solve_and_score`` of every start pose, in order: side by side where ``workers`` > 1 (and no LM callback
        is set), else in this thread (``_solve_here``)."""
        if self.cfg.workers > 1 and len(starts) > 1 and _HypothesisWorkers.can_share(self):
            return self._side_by_side(starts)
        return self._solve_here(starts)

    def _solve_here(self, starts: list, modalities: Optional[list] = None) -> list:
        """``solve_and_score`` of every start pose in this thread, on copies of the frame's modalities
        (``modalities``, or ``parallel.copy_modalities`` made now), so that the hypotheses leave the frame's own
        modalities in the state its solve left them, as when a hypothesis process or thread solves them (the
        loop's ``keep_better`` then weighs the priors at the frame's own correspondences). When the copies are
        made does not matter: a solve updates every modality's correspondences before it evaluates any."""
        own = self.modalities
        self.modalities = copy_modalities(self) if modalities is None else modalities
        try:
            return [self.solve_and_score(p) for p in starts]
        finally:
            self.modalities = own

    def _choose(self, pose: torch.Tensor, which: tuple, solved: list,
                score: Optional[torch.Tensor] = None, veto: Optional[dict] = None) -> HypothesisChoice:
        """The ``HypothesisChoice`` between the tracked ``pose`` (B, P) and the refined hypotheses ``solved``
        ((pose, score) of each of the positions ``which``); ``score``: ``pose``'s image score (B,) if known;
        ``veto`` as in ``choose_leg_hypothesis``."""
        kinds = tuple(self.cfg.leg_hypotheses[j] for j in which)
        score = self.region.image_score(pose) if score is None else score
        alts, scores = (torch.stack(x) for x in zip(*solved))                      # (N, B, P), (N, B)
        margin = torch.tensor([self.cfg.uncrossed_margin if k == "uncrossed" else self.cfg.hypothesis_margin
                               for k in kinds], dtype=scores.dtype)
        excess = scores - score - margin[:, None] * score.abs()                    # (N, B) gain beyond the margin
        vetoed = None
        names = set(veto or ()) & {m.name for m in self.modalities if m is not self.region}
        if names and bool((excess > 0).any()):
            vetoed = torch.zeros_like(excess, dtype=torch.bool)
            for n in range(len(kinds)):
                if bool((excess[n] > 0).any()):
                    costlier = self.costlier_modalities(pose, self.clamp(alts[n].to(pose.dtype)), veto)
                    for name in names:
                        vetoed[n] |= costlier[name]
            vetoed &= excess > 0
            excess = excess.masked_fill(vetoed, -math.inf)
        top = excess.argmax(0)                                                     # (B,) first of the highest
        b = torch.arange(pose.shape[0])
        better = excess[top, b] > 0
        best = torch.where(better[:, None], alts[top, b], pose)
        return HypothesisChoice(best, kinds, score, scores, torch.where(better, top, -1), which, vetoed)

    def begin_leg_hypotheses(self, which: Sequence[int], start: torch.Tensor) -> tuple:
        """Start the hypotheses at positions ``which`` of ``leg_hypotheses`` from ``start`` (B, P), the frame's
        prediction (``hypothesis_start = "prediction"``): with ``parallel = "process"`` the hypothesis processes
        take them now and solve them while this process tracks the frame from the same ``start``. Returns the job
        for ``end_leg_hypotheses``."""
        which = self._which(which)
        kinds = [self.cfg.leg_hypotheses[j] for j in which]
        if not self._in_processes():
            return which, [self.leg_hypothesis(kind, start) for kind in kinds], []
        for kind in kinds:                      # its error here rather than from the process
            self._check_pose_model(kind)
        self._start_processes()
        self.region.prepare_cells(start)        # the cells the frame's first render (at ``start``) would make
        procs = self._processes[:min(self.cfg.workers - 1, len(kinds))]
        for k, proc in enumerate(procs):        # each process makes its start poses (leg_hypothesis) itself
            mine = kinds[k::len(procs)]
            proc.submit(self, [start] * len(mine), mine)
        return which, None, procs

    def end_leg_hypotheses(self, job: tuple, pose: torch.Tensor, veto: Optional[dict] = None) -> HypothesisChoice:
        """``begin_leg_hypotheses``' hypotheses refined (or their results collected) and the choice between them
        and the tracked ``pose`` (B, P), as ``choose_leg_hypothesis`` makes it (with its ``veto``)."""
        which, starts, procs = job
        if not procs:
            return self._choose(pose, which, self._solve_starts(starts), veto=veto)
        score = self.region.image_score(pose)        # while the processes finish theirs
        shares = [proc.results() for proc in procs]
        n = len(procs)
        return self._choose(pose, which, [shares[i % n][i // n] for i in range(len(which))], score, veto)

    def _side_by_side(self, starts: list) -> list:
        """``solve_and_score`` of every start, in order, on ``workers`` solvers: start i on solver i mod workers,
        the last of them the calling thread."""
        if self.cfg.parallel == "thread":
            if self._workers is None:
                self._workers = _HypothesisWorkers(self, self.cfg.workers - 1)
            return self._workers.map(self, starts)
        self._start_processes()
        procs = self._processes[:self.cfg.workers - 1]
        n = len(procs)
        for k, proc in enumerate(procs):
            proc.submit(self, starts[k::n + 1])
        mine = self._solve_here(starts[n::n + 1])
        shares = [proc.results() for proc in procs] + [mine]
        return [shares[i % (n + 1)][i // (n + 1)] for i in range(len(starts))]

    def _in_processes(self) -> bool:
        """Whether hypotheses go to hypothesis processes: ``workers`` > 1, ``parallel = "process"`` and no LM
        callback."""
        return self.cfg.workers > 1 and self.cfg.parallel == "process" and _HypothesisWorkers.can_share(self)

    def _start_processes(self) -> None:
        """Start the ``workers`` − 1 hypothesis processes (``parallel = "process"``) if they are not running."""
        while len(self._processes) < self.cfg.workers - 1:
            self._processes.append(HypothesisProcess(self))

    def solve_and_score(self, start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``solve`` from ``start`` (B, P); returns the pose and its ``RegionModality.image_score`` (B,)."""
        alt, _ = self.solve(start)
        return alt, self.region.image_score(alt)

    def predict(self) -> torch.Tensor:
        """Constant-velocity prediction (B, P) from the last two poses."""
        if not self.history:
            raise RuntimeError("Tracker.start before predict")
        x1 = self.history[-1]
        if len(self.history) < 2 or self.cfg.velocity == 0:
            return x1
        return self.clamp(x1 + self.cfg.velocity * (x1 - self.history[-2]))

    def keep_better(self, pose: torch.Tensor, candidates: torch.Tensor, margin: Optional[float] = None,
                    dominance: bool = True, slack: float | dict = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Per problem, the candidate (B, P) instead of the tracked ``pose`` (B, P) where it explains the current
        images better (``RegionModality.image_score``) *and* no other modality of the tracker (the priors
        active at this frame, a temporal term) costs more at it: the candidate is at least as good on
        every term of the energy, so no weighting between the image and the priors is needed.

        ``margin`` (optional, ≥ 0): the candidate is also taken where it explains the images better by more
        than this fraction of its image energy, s_c − s_p > margin·|s_c|, whatever the other modalities say: a
        prior may decide where the images are ambiguous, not overrule them by that much (``[loop]
        image_margin``). ``dominance`` False: only that rule (where other modalities are present). ``slack`` ≥ 0:
        in the dominance test a modality counts as costing more only where it does by more than ``slack`` times
        its weight, i.e. by more than ``slack`` in its own units (½ (r/σ)² summed over rows for a squared loss;
        ``[loop] prior_slack``); a number for every other modality, or a dict name → slack (the rest 0).
        Candidates are scored as they are, not refined. Returns the pose (B, P) and (B,) bool, True where the
        candidate was taken."""
        cand = self.clamp(candidates.to(pose.dtype))
        s_c, s_p = self.region.image_score(cand), self.region.image_score(pose)
        better = s_c > s_p
        if any(m is not self.region for m in self.modalities) and bool(better.any()):
            ok = torch.full_like(better, bool(dominance))
            if dominance:
                for costlier in self.costlier_modalities(pose, cand, slack).values():
                    ok &= ~costlier
            if margin is not None:
                ok |= (s_c - s_p) > float(margin) * s_c.abs()
            better &= ok
        return torch.where(better[:, None], cand, pose), better

    def other_modality_costs(self, pose: torch.Tensor) -> dict:
        """Per modality name other than the region one (the active priors, a temporal term): its weighted robust
        cost (B,) float64 at ``pose`` (B, P), the solver's units (``solver.robust_cost``); {} where there are
        none."""
        others = [m for m in self.modalities if m is not self.region]
        if not others:
            return {}
        return robust_cost(evaluate_modalities(others, pose.double(), with_jacobian=False), others)[1]

    def costlier_modalities(self, pose: torch.Tensor, other: torch.Tensor, slack: float | dict = 0.0) -> dict:
        """Per modality name other than the region one: (B,) bool, True where its robust cost at ``other`` (B, P)
        exceeds that at ``pose`` (B, P) beyond rounding, and by more than its slack times its weight (the weights
        of the modalities of that name summed; ``slack`` as in ``keep_better``; its dominance test)."""
        at_pose = self.other_modality_costs(pose)
        at_other = self.other_modality_costs(other) if at_pose else {}
        allow = {name: 0.0 for name in at_pose}
        per_name = slack if isinstance(slack, dict) else {name: slack for name in at_pose}
        B = pose.shape[0]
        for m in self.modalities:
            s = float(per_name.get(m.name, 0.0)) if m is not self.region else 0.0
            if s:
                allow[m.name] = allow[m.name] + s * modality_weight(m, B, at_pose[m.name])
        return {name: ~(c <= at_pose[name] * (1 + 1e-9) + 1e-12 + allow[name]) for name, c in at_other.items()}

    def step(self, images: torch.Tensor, candidates: Optional[torch.Tensor] = None,
             margin: Optional[float] = None, dominance: bool = True, next_images: Optional[torch.Tensor] = None,
             slack: float | dict = 0.0, veto: Optional[dict] = None) -> tuple[torch.Tensor, FrameInfo]:
        """Track the next frame from its images (B, C, H, W, 3) uint8; returns the pose (B, P) and a FrameInfo.

        ``candidates`` (B, P) or (K, B, P), optional: poses of this frame from elsewhere (the loop passes the
        earlier iterations' poses, ``pipeline.track_pass``); each replaces the tracked pose where it is better on
        the images and no worse on every other modality (``dominance``), or better on the images by more than
        ``margin`` (``keep_better``, with its ``slack``; FrameInfo.timing["candidate_taken"]). K candidates are
        offered in turn, each against the pose the ones before it left.

        ``veto`` (optional, modality name → slack): the frame's leg hypotheses are refused where a modality of
        these names costs more at them (``choose_leg_hypothesis``; the loop's ``[loop] hypothesis_veto``).

        ``next_images`` (B, C, H, W, 3), optional: the frame that the next ``step`` will be given. Its colour cells
        are then quantised in a second thread while this frame's agreement and colour update run, and the next
        ``step`` uses them where it gets the same tensor; the poses are the same as without it."""
        t0 = time.perf_counter()
        if self.cfg.leg_hypothesis_every > 0 and self.cfg.leg_hypotheses and self._in_processes():
            self._start_processes()          # they start up (a few seconds) while the first frames are tracked
        self._set_images(images)
        pose = self.predict()
        if self.temporal is not None:
            self.temporal.set_target(pose)
        due = self.hypotheses_due(self.frame + 1)
        tb = time.perf_counter()
        early = self.begin_leg_hypotheses(due, pose) if due and self.cfg.hypothesis_start == "prediction" else None
        t_begin = time.perf_counter() - tb
        pose, info = self.solve(pose)
        self.frame += 1
        th = time.perf_counter()
        if due:
            info.hypotheses = self.choose_leg_hypothesis(pose, due, veto) if early is None \
                else self.end_leg_hypotheses(early, pose, veto)
            pose = info.hypotheses.pose
            self.switches += info.hypotheses.switched
        info.timing["hypothesis_ms"] = 1000 * (time.perf_counter() - th + t_begin)
        if candidates is not None:
            tc = time.perf_counter()
            stack = candidates if candidates.dim() == 3 else candidates[None]
            taken = torch.zeros(pose.shape[0], dtype=torch.bool)
            for cand in stack:
                pose, took = self.keep_better(pose, cand, margin, dominance, slack)
                taken |= took
            info.timing["candidate_ms"] = 1000 * (time.perf_counter() - tc)
            info.timing["candidate_taken"] = float(taken.float().mean())
        self.history = [self.history[-1], pose]
        # The frame's tail: the agreement (under the colour models before this frame's update) in a second
        # thread while the colour models are updated here, and the next frame's colour cells after it. Both read
        # the one render of the tracked pose, made here first (a GL context belongs to one thread).
        ta = time.perf_counter()
        self.region.render_split(pose)
        agreement = self._thread().submit(self.agreement, pose, self.region.colour.hist)
        self._prepare(next_images)
        t1 = time.perf_counter()
        self.region.update_colours(pose)
        t2 = time.perf_counter()
        info.agreement, info.pixels = agreement.result()
        t3 = time.perf_counter()
        info.timing["colour_ms"] = 1000 * (t2 - t1)
        info.timing["agreement_ms"] = 1000 * ((t1 - ta) + (t3 - t2))   # the render, and the wait for the thread
        info.ms = 1000 * (t3 - t0)
        return pose, info

    def close(self) -> None:
        """Stop the tracker's threads (the tail's and the hypothesis workers') and its hypothesis processes; it can
        still track after, starting them again."""
        if self._tail is not None:
            self._tail.shutdown(wait=True)
            self._tail, self._ahead = None, None
        if self._workers is not None:
            self._workers.close()
            self._workers = None
        for proc in self._processes:
            proc.close()
        self._processes = []

    def _thread(self) -> ThreadPoolExecutor:
        """The one thread that overlaps a frame's tail (``step``)."""
        if self._tail is None:
            self._tail = ThreadPoolExecutor(max_workers=1, thread_name_prefix="torchtrack-tail",
                                            initializer=lower_priority)
        return self._tail

    def _prepare(self, next_images: Optional[torch.Tensor]) -> None:
        """Start quantising ``next_images`` (or nothing, if None) at the next frame's prediction in the tail thread."""
        self._ahead = None
        if next_images is not None:
            pred = self.predict()
            self._ahead = (next_images, pred, self._thread().submit(self.region.quantised_cells, next_images, pred))

    def _set_images(self, images: torch.Tensor) -> None:
        """``region.set_images``, with the cells ``_prepare`` made where they are of these images and of the pose
        the frame starts from."""
        ahead, self._ahead = self._ahead, None
        cells = None
        if ahead is not None:
            cells = ahead[2].result()
            if ahead[0] is not images or not torch.equal(ahead[1], self.predict()):
                cells = None
        self.region.set_images(images, cells)

    def solve(self, pose: torch.Tensor) -> tuple[torch.Tensor, FrameInfo]:
        """K correspondence iterations × ``update_iters`` LM steps from ``pose`` (B, P) on the current images."""
        cfg = self.cfg
        B = pose.shape[0]
        lam = torch.full((B,), cfg.damping_init, dtype=torch.float64)
        iters = torch.zeros(B, dtype=torch.long)
        t_corr = t_solve = 0.0
        initial_cost = None
        for k in range(cfg.correspondence_iters):
            ta = time.perf_counter()
            for m in self.modalities:
                if hasattr(m, "set_iteration"):
                    m.set_iteration(k)
                m.update_correspondences(pose)
            tb = time.perf_counter()
            pose, lm = levenberg_marquardt(pose, self.modalities, cfg.update_iters, damping_init=lam,
                                           tikhonov=self.tikhonov, lower=self.lower, upper=self.upper,
                                           step_tol=cfg.step_tol, cost_tol=cfg.cost_tol, free_mask=self.free_mask,
                                           callback=self.callback)
            t_solve += time.perf_counter() - tb
            t_corr += tb - ta
            lam = lm.damping
            iters += lm.iterations
            if initial_cost is None:
                initial_cost = lm.initial_cost
        st = self.region.stats
        info = FrameInfo(lm_iterations=iters, cost=lm.final_cost, initial_cost=initial_cost,
                         lines=st.get("lines", torch.zeros(B)), abs_mu_px=st.get("abs_mu_px", torch.zeros(B)),
                         ms=0.0, timing={"correspondence_ms": 1000 * t_corr, "solve_ms": 1000 * t_solve})
        return pose, info


class _HypothesisWorkers:
    """Threads that solve leg hypotheses next to the calling thread (``TrackerConfig.workers``).

    Each thread keeps a shadow ``Tracker`` of the same rig, cameras and configs, with its own ``Renderer`` (a GL
    context is current in one thread only), created on its first job. A job copies in the frame's state — the
    images, their colour cells, the colour histograms (all read-only while hypotheses are solved) and the
    frame's other modalities, with the tracker's solver settings — and runs ``Tracker.solve_and_score``. The
    torch kernels release the GIL, but much of a solve is Python between them, so the threads wait for each other
    much of the time (``parallel.HypothesisProcess`` does not). Jobs are spread over the
    threads and the calling thread in turn, and their results come back in the hypotheses' order, so the choice
    is the same as one after another.
    """

    def __init__(self, tracker: Tracker, n: int):
        self.n = int(n)
        self.pool = ThreadPoolExecutor(max_workers=self.n, thread_name_prefix="torchtrack-hypotheses")
        self.local = threading.local()
        r = tracker.region
        self.args = (tracker.rig, r.cams, tracker.cfg, r.cfg, r.colour.cfg)

    @staticmethod
    def can_share(tracker: Tracker) -> bool:
        """True where no LM callback is set (it would be called from two threads); the modalities always can be:
        each worker solves on copies of them (``parallel.frame_state``), and the calling thread too
        (``Tracker._solve_here``)."""
        return tracker.callback is None

    def _shadow(self, state: dict) -> Tracker:
        shadow = getattr(self.local, "tracker", None)
        if shadow is None:
            shadow = self.local.tracker = Tracker(*self.args)
        return load_state(shadow, state)

    def close(self) -> None:
        """Release every thread's renderer (in the thread whose GL context it is) and stop the threads."""
        barrier = threading.Barrier(self.n)

        def release():
            barrier.wait(timeout=60)                       # so that each thread takes one of these jobs
            shadow = getattr(self.local, "tracker", None)
            if shadow is not None:
                shadow.region.renderer.release()
                self.local.tracker = None

        for job in [self.pool.submit(release) for _ in range(self.n)]:
            job.result()
        self.pool.shutdown(wait=True)

    def _job(self, state: dict, start: torch.Tensor):
        return self._shadow(state).solve_and_score(start)

    def map(self, tracker: Tracker, starts: list) -> list:
        """``tracker.solve_and_score(p)`` for every start pose p, in order; every (n + 1)-th in this thread. The
        frame's state is taken once, before this thread starts on its own share (which swaps ``tracker.modalities``
        for copies while it runs)."""
        step = self.n + 1
        state = frame_state(tracker)
        futures = {i: self.pool.submit(self._job, state, p) for i, p in enumerate(starts) if i % step}
        mine = tracker._solve_here(starts[::step], load_modalities(tracker, state["modalities"]))
        mine = dict(zip(range(0, len(starts), step), mine))
        return [mine[i] if i in mine else futures[i].result() for i in range(len(starts))]

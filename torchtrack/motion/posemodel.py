"""A class-agnostic model of plausible poses: a Gaussian mixture over the rig's joint angles, learned from all
the motion of the database (DeepMimic clips, mirrored too), not only from the classes the motion templates
know. Beyond Baak et al. 2009, whose priors need a matching class: the tracker uses it where no template
fires (``tracking/modalities/posemodel.py``), in the spirit of the GMM pose prior of SMPLify (Bogo et al. 2016).

    p(θ) = Σ_k π_k N(θ; μ_k, Σ_k),    θ = the J joint angles of the pose vector (the root is left out),

fitted by EM (Dempster et al. 1977) from a k-means++ start (Arthur & Vassilvitskii 2007) with a fixed seed,
each covariance regularised by ``reg_deg``² on its diagonal. Everything runs in float64 and is deterministic
for a configuration, so the model is rebuilt rather than stored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Sequence

import torch

from torchtrack.core import InputError
from torchtrack.motion.deepmimic import frames_to_pose, list_clips, read_frames, resolve_clip
from torchtrack.motion.motion import mirror_pose
from torchtrack.rig import PARAM_NAMES

# S4-synth's own motion (its walking and jogging clips); the model is learned from the other clips
BENCHMARK_CLIPS = ("humanoid3d_run", "walker/turn_left0", "walker/turn_left1")


@dataclass(frozen=True)
class PoseModelConfig:
    """``[pose_model]`` of configs/priors.toml (the training part).

    Attributes:
        clips: DeepMimic clip names to learn from; empty = every bundled clip except ``exclude``.
        exclude: clips left out (default: S4-synth's own walking and jogging clips).
        components: K Gaussians.
        iterations: EM iterations.
        reg_deg: added to every covariance's diagonal, degrees (a floor on each joint's spread).
        mirror: also learn from every pose's left/right mirror image.
        seed: of the k-means++ start.
    """

    clips: tuple = ()
    exclude: tuple = BENCHMARK_CLIPS
    components: int = 12
    iterations: int = 60
    reg_deg: float = 3.0
    mirror: bool = True
    seed: int = 0

    def __post_init__(self):
        if int(self.components) < 1 or int(self.iterations) < 1 or not float(self.reg_deg) > 0:
            raise InputError("configs/priors.toml", "pose_model", "components and iterations must be ≥ 1 and "
                                                                  f"reg_deg > 0, got {self}")


@dataclass
class PoseGMM:
    """A Gaussian mixture over the joint angles ``joint_idx`` of the pose vector.

    Attributes:
        joint_idx: (J,) long indices into the pose vector.
        means: (K, J); whiten: (K, J, J) L_k⁻¹ with Σ_k = L_k L_kᵀ (so ‖L_k⁻¹(θ − μ_k)‖² is the Mahalanobis
            distance); log_norm: (K,) log π_k − ½ log|Σ_k| − ½ J log 2π. All float64.
        clips: the clips it was learned from; n_poses: how many poses.
    """

    joint_idx: torch.Tensor
    means: torch.Tensor
    whiten: torch.Tensor
    log_norm: torch.Tensor
    clips: tuple = ()
    n_poses: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def n_components(self) -> int:
        return self.means.shape[0]

    def whitened(self, theta: torch.Tensor) -> torch.Tensor:
        """L_k⁻¹(θ − μ_k) for every component: (B, J) -> (B, K, J)."""
        d = theta.to(self.means.dtype)[:, None, :] - self.means[None]                # (B, K, J)
        return torch.einsum("kij,bkj->bki", self.whiten, d)

    def log_components(self, theta: torch.Tensor) -> torch.Tensor:
        """log π_k N(θ; μ_k, Σ_k): (B, J) -> (B, K)."""
        return self.log_norm[None] - 0.5 * self.whitened(theta).pow(2).sum(-1)

    def log_likelihood(self, theta: torch.Tensor) -> torch.Tensor:
        """log p(θ): (B, J) -> (B,)."""
        return torch.logsumexp(self.log_components(theta), dim=1)

    def responsible(self, theta: torch.Tensor) -> torch.Tensor:
        """The component of highest responsibility for each pose: (B, J) -> (B,) long."""
        return self.log_components(theta).argmax(1)

    def conditional_mean(self, theta: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
        """The joint angles ``free`` (J,) bool (a) replaced by their mean given the others (b), under the
        component k most likely for θ_b alone (its marginal π_k N(θ_b; μ_b, Σ_bb)):

            E[θ_a | θ_b] = μ_a − Λ_aa⁻¹ Λ_ab (θ_b − μ_b),    Λ = Σ_k⁻¹ = L_k⁻ᵀ L_k⁻¹.

        (B, J) -> (B, J) float64."""
        free = torch.as_tensor(free, dtype=torch.bool)
        a, b = free.nonzero()[:, 0], (~free).nonzero()[:, 0]
        x = theta.to(self.means.dtype)
        lam = self.whiten.transpose(1, 2) @ self.whiten                                 # (K, J, J)
        cov_bb = torch.linalg.inv(lam)[:, b][:, :, b]                                   # (K, b, b)
        log_pi = self.log_norm - torch.logdet(lam) / 2 + 0.5 * self.means.shape[1] * math.log(2 * math.pi)
        db = x[:, None, b] - self.means[None, :, b]                                     # (B, K, b)
        maha = torch.einsum("bki,kij,bkj->bk", db, torch.linalg.inv(cov_bb), db)        # (B, K)
        k = (log_pi - 0.5 * torch.logdet(cov_bb) - 0.5 * maha).argmax(1)                # (B,)
        lam_k = lam[k]
        rhs = lam_k[:, a][:, :, b] @ db[torch.arange(len(k)), k][..., None]              # Λ_ab (θ_b − μ_b)
        shift = torch.linalg.solve(lam_k[:, a][:, :, a], rhs)
        out = x.clone()
        out[:, a] = self.means[k][:, a] - shift[..., 0]
        return out


def joint_indices(param_names: Sequence[str] = PARAM_NAMES) -> torch.Tensor:
    """(J,) the joint angles of the pose vector (everything but the root's six parameters)."""
    return torch.tensor([i for i, n in enumerate(param_names) if not n.startswith("root_")], dtype=torch.long)


def training_poses(clips: Sequence[str], mirror: bool = True) -> torch.Tensor:
    """Every frame of the clips as rig poses (N, P) float64 (and their mirror images)."""
    poses = []
    for name in clips:
        frames, _ = read_frames(resolve_clip(name))
        poses.append(frames_to_pose(frames))
    x = torch.cat(poses)
    return torch.cat([x, mirror_pose(x)]) if mirror else x


def kmeans_pp(x: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
    """k-means++ seeding (Arthur & Vassilvitskii 2007): (N, J) -> (k, J) centres, deterministic for ``gen``."""
    centres = [x[torch.randint(x.shape[0], (1,), generator=gen)]]
    d2 = (x - centres[0]).pow(2).sum(-1)
    for _ in range(1, k):
        i = torch.multinomial(d2 / d2.sum(), 1, generator=gen)
        centres.append(x[i])
        d2 = torch.minimum(d2, (x - x[i]).pow(2).sum(-1))
    return torch.cat(centres)


def fit_gmm(x: torch.Tensor, k: int, iterations: int, reg: float, seed: int = 0) -> tuple:
    """EM for a full-covariance Gaussian mixture on x (N, J) float64 with ``reg`` added to each covariance's
    diagonal. Returns (means (k, J), covariances (k, J, J), weights (k,), log-likelihood per EM iteration)."""
    x = x.to(torch.float64)
    N, J = x.shape
    gen = torch.Generator().manual_seed(int(seed))
    mu = kmeans_pp(x, k, gen)
    resp = torch.nn.functional.one_hot(torch.cdist(x, mu).argmin(1), k).double()    # hard start
    eye = torch.eye(J, dtype=torch.float64)
    history = []
    for _ in range(iterations):
        # M step
        nk = resp.sum(0) + 1e-9
        w = nk / N
        mu = (resp.T @ x) / nk[:, None]
        d = x[None] - mu[:, None]                                                    # (k, N, J)
        cov = (d * resp.T[:, :, None]).transpose(1, 2) @ d / nk[:, None, None] + reg * eye
        # E step
        L = torch.linalg.cholesky(cov)
        z = torch.linalg.solve_triangular(L, d.transpose(1, 2), upper=False)         # (k, J, N)
        logp = (torch.log(w)[:, None] - torch.log(torch.diagonal(L, dim1=1, dim2=2)).sum(1)[:, None]
                - 0.5 * J * math.log(2 * math.pi) - 0.5 * z.pow(2).sum(1))           # (k, N)
        total = torch.logsumexp(logp, 0)
        history.append(float(total.mean()))
        resp = torch.exp(logp - total[None]).T                                       # (N, k)
    return mu, cov, w, history


def gmm_from(mu: torch.Tensor, cov: torch.Tensor, w: torch.Tensor, joint_idx: torch.Tensor, **meta) -> PoseGMM:
    L = torch.linalg.cholesky(cov)
    J = mu.shape[1]
    whiten = torch.linalg.solve_triangular(L, torch.eye(J, dtype=L.dtype).expand_as(L), upper=False)
    log_norm = torch.log(w) - torch.log(torch.diagonal(L, dim1=1, dim2=2)).sum(1) - 0.5 * J * math.log(2 * math.pi)
    return PoseGMM(joint_idx=joint_idx, means=mu, whiten=whiten, log_norm=log_norm, **meta)


def clips_of(cfg: PoseModelConfig) -> tuple:
    """The clips the model learns from (``PoseModelConfig.clips`` or all bundled ones but ``exclude``)."""
    known = list_clips()
    clips = tuple(cfg.clips) if cfg.clips else tuple(c for c in known if c not in set(cfg.exclude))
    for c in clips:
        if c not in known:
            raise InputError("configs/priors.toml", "pose_model.clips", f"unknown clip {c!r}; expected some of {known}")
    if not clips:
        raise InputError("configs/priors.toml", "pose_model.clips", "no clip left to learn from")
    return clips


@lru_cache(maxsize=4)
def build_pose_model(cfg: PoseModelConfig = PoseModelConfig()) -> PoseGMM:
    """The pose model of a configuration (learned on first use, then cached)."""
    clips = clips_of(cfg)
    idx = joint_indices()
    x = training_poses(clips, cfg.mirror)[:, idx]
    mu, cov, w, hist = fit_gmm(x, int(cfg.components), int(cfg.iterations), math.radians(cfg.reg_deg) ** 2,
                               int(cfg.seed))
    return gmm_from(mu, cov, w, idx, clips=clips, n_poses=x.shape[0], extra={"log_likelihood": hist})


def pose_model_config(section: dict) -> PoseModelConfig:
    """``PoseModelConfig`` from the ``[pose_model]`` table (the keys it knows; the modality's are read elsewhere)."""
    keys = {k: section[k] for k in PoseModelConfig.__dataclass_fields__ if k in section}
    for k in ("clips", "exclude"):
        if k in keys:
            keys[k] = tuple(keys[k])
    return PoseModelConfig(**keys)

"""Region-based contour correspondences (Schmaltz, Rosenhahn, Brox et al. 2007) on correspondence lines
(SRT3D / M3T, Stoiber et al.), fed to the pose estimation of Baak et al. 2009, Eqs. 1–4.

One correspondence update (``update_correspondences``) at the current pose χ, for B problems × C views:

1. Render triangle ids and depth; map triangles to body links (label image) and appearance groups.
2. Contour pixels of link k (after M3T's per-link region and depth test): a pixel of k with a 4-neighbour not
   of k; kept when that neighbour is background or a clearly farther link (depth + ``depth_margin``) of another
   appearance group, dropped when any neighbour of another link is nearer or ambiguous (that edge belongs to the
   occluder).
   At most ``lines_per_link`` per link and view (a deterministic pseudo-random pick), giving a fixed slot
   layout (C, L, lines_per_link) shared by the batch, so that ``rig.jacobian`` runs once for all problems.
3. Normal n (outward, unit) = −∇(G_σ ∗ 1[label = k]) at the pixel: the gradient of the smoothed own-link mask,
   evaluated only at the chosen pixels (a Gaussian-weighted sum over a window of the label image).
4. X = the front surface point behind the pixel centre (``render.surface_points``), in its link's frame
   (barycentric combination of the hit triangle's link-local vertices).
5. Along the line c + t n, pixel posteriors p_f = h_k / (h_k + h_out) (``colour.ColourModel``; h_out is the
   background next to the line's link (``colour.local_bg``), or the farther link's appearance for an inner
   contour) are combined per segment of s pixels
   (product of pixel likelihoods, i.e. summed log-odds), and the contour's displacement d along the line gets
   the discrete distribution (SRT3D)

       p(d | line) ∝ Π_i [ h(x_i − d) p_i + (1 − h(x_i − d)) (1 − p_i) ],  h(x) = ½ − α tanh(x / 2ς),

   over segment boundaries d; its mean μ and variance σ_d² (in pixels) give the target q = c + μ n (the
   seed tracker's force, estimated by a search along the normal rather than by a single log-ratio).
6. q → Plücker line L = (n_q, m_q) through the camera centre C (Eq. 2); the pose must bring X onto it:
   X × n_q − m_q = 0 (Eq. 3).

Residuals (``residuals``), summed over all lines and views as in Eq. 4, with weight w = 1/(σ_d² + σ_it²)
(σ_it the per-iteration uncertainty of SRT3D; similar colours flatten the distribution and so down-weight
the line) and a robust loss on r·√w:

- ``residual = "normal"`` (default): the across-contour component of the incidence residual in pixels,
      r = s · ⟨a, X × n_q − m_q⟩,  a = e × n_q,
  with e the unit world direction ⊥ n_q that projects onto the image normal at q and s = f / depth the
  pixel scale. Since ‖X × n − m‖ is the point-to-line distance and n × (X × n − m) is the offset vector, this
  is the offset along e: the part of Eq. 3 that the contour observes (the tangential part slides with the
  contour generator and is unobservable). One row per line.
- ``residual = "full"``: the incidence vector itself, s · (X × n_q − m_q), three rows per line (robust unit
  = the point-to-line distance), exactly Eqs. 3–4.

The Jacobian chains through ``rig.jacobian``: ∂r/∂χ = s · aᵀ (∂X/∂χ × n_q) = s · eᵀ ∂X/∂χ.

Coarse to fine: the line scale s (pixels per segment) and σ_it follow ``scales`` / ``sigmas`` over the
correspondence iterations of a frame (``set_iteration``); links named in ``link_scale`` use a multiple of
it (thinner lines for forearms and hands).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Optional, Sequence

import torch
import torch.nn.functional as F

from torchtrack.camera import CameraSet
from torchtrack.core import index_dtype, small_sum
from torchtrack.core.kernels import kernel
from torchtrack.render import Renderer, surface_points
from torchtrack.rig.mesh import MESH_DETAILS
from torchtrack.tracking.colour import ColourConfig, ColourModel, quantise_images
from torchtrack.tracking.modality import Modality, Residuals

INNER_CONTOURS = ("none", "other_group", "all")
RESIDUALS = ("normal", "full")
_RENDERS_KEPT = 4       # renders of one frame kept for reuse (``RegionModality.render``)
_LINE_SAMPLES = 1 << 17   # line samples per ``line_distribution`` call (its arrays ~0.5 MB: in the cache)


@dataclass
class RegionConfig:
    """Parameters of ``RegionModality`` (``[region]`` in configs/track.toml; pixel values at full resolution).

    Attributes:
        lines_per_link: most correspondence lines per link and view.
        segments: segments on each side of the contour along a line (the search range is ± segments·s px).
        scales: pixels per segment over the correspondence iterations of a frame (last repeated).
        sigmas: per-iteration uncertainty σ_it in pixels (last repeated).
        link_scale: link name → multiplier of the scale (e.g. forearms and hands 0.5).
        step_amplitude, step_slope: α and ς (in segments) of the smoothed step h.
        normal_radius, normal_sigma: window half size and Gaussian σ (pixels) of the mask-gradient normal.
        depth_margin: metres by which a neighbouring link must be farther for an inner contour to count.
        inner_contours: "none" (silhouette only), "other_group" (also against farther links of another
            appearance group) or "all".
        posterior_clip: pixel posteriors are clipped to [ε, 1 − ε] before combining.
        roi_margin: pixels around the silhouette at the frame's first render in which the image is quantised
            (must exceed the line reach, segments · max scale, plus the motion within a frame, and the
            background band of the colour model).
        residual: "normal" or "full" (module docstring).
        loss, loss_scale: robust loss on the whitened residual r/σ (``robust.LOSSES``).
        rerender: per correspondence iteration, whether it renders and extracts the contour anew (empty: every
            one does; iterations past its end do too). One that does not moves the last extracted contour points
            and their normals with the pose instead (``update_correspondences``); iteration 0 always renders.
        mesh: the resolution of the rig's surface that is rendered and fitted (``rig.mesh.MESH_DETAILS``:
            "fine", the rig's ``mesh``, or "coarse", the same shapes in fewer triangles).
        compile: run the line distributions, their targets and the contour residuals as compiled kernels
            (``torchtrack.core.kernels``: the same results up to rounding; the first frames of each process
            compile them).
    """

    lines_per_link: int = 24
    segments: int = 8
    scales: Sequence[float] = (6, 4, 2, 1)
    sigmas: Sequence[float] = (15.0, 5.0, 3.5, 1.5)
    link_scale: dict = field(default_factory=dict)
    step_amplitude: float = 0.43
    step_slope: float = 0.5
    normal_radius: int = 3
    normal_sigma: float = 1.5
    depth_margin: float = 0.03
    inner_contours: str = "other_group"
    posterior_clip: float = 0.02
    roi_margin: int = 120
    residual: str = "normal"
    loss: str = "huber"
    loss_scale: float = 2.0
    rerender: Sequence[bool] = ()
    mesh: str = "fine"
    compile: bool = False

    def __post_init__(self):
        if self.mesh not in MESH_DETAILS:
            raise ValueError(f"region.mesh must be one of {sorted(MESH_DETAILS)}, got {self.mesh!r}")
        if self.inner_contours not in INNER_CONTOURS:
            raise ValueError(f"region.inner_contours must be one of {INNER_CONTOURS}, got {self.inner_contours!r}")
        if self.residual not in RESIDUALS:
            raise ValueError(f"region.residual must be one of {RESIDUALS}, got {self.residual!r}")
        if not self.scales or not self.sigmas or min(self.scales) <= 0:
            raise ValueError("region.scales and region.sigmas must be non-empty and positive")
        if self.lines_per_link < 1 or self.segments < 2:
            raise ValueError("region.lines_per_link must be ≥ 1 and region.segments ≥ 2")


@dataclass
class Correspondences:
    """The lines of one update, in the fixed slot layout (N = C · L · lines_per_link slots).

    Attributes:
        local: (B, N, 3) model points in link coordinates (0 in empty slots).
        n, m: (B, N, 3) Plücker lines through the targets q (Eq. 2).
        e: (B, N, 3) unit world direction ⊥ n that projects onto the image normal (the observed direction).
        scale: (B, N) pixels per metre at X (f / depth).
        weight: (B, N) 1/(σ_d² + σ_it²) (0 in empty slots).
        mu: (B, N) contour displacement μ in pixels; sigma: (B, N) σ_d in pixels.
        uv: (B, N, 2) contour pixel c; normal: (B, N, 2) image normal.
        valid: (B, N) bool.
    """

    local: torch.Tensor
    n: torch.Tensor
    m: torch.Tensor
    e: torch.Tensor
    scale: torch.Tensor
    weight: torch.Tensor
    mu: torch.Tensor
    sigma: torch.Tensor
    uv: torch.Tensor
    normal: torch.Tensor
    valid: torch.Tensor


class ContourLines(NamedTuple):
    """The M contour lines of one extraction (``RegionModality.update_correspondences``, steps 1–4).

    Attributes:
        b_idx, c_idx, bc, lab: (M,) long problem, camera, problem·C + camera, body link (compact).
        in_model, out_model: (M,) long inner and outer colour model.  slot: (M,) long slot within its problem.
        local: (M, 3) surface point in link coordinates.  uv: (M, 2) contour pixel.  nrm: (M, 2) outward normal.
        ok: (M,) bool usable.  X0: (M, 3) surface point in the world.
        label, group_img: (BC, h, w) rendered link and group crops with origins y0, x0 (BC,).
    """

    b_idx: torch.Tensor
    c_idx: torch.Tensor
    bc: torch.Tensor
    lab: torch.Tensor
    in_model: torch.Tensor
    out_model: torch.Tensor
    slot: torch.Tensor
    local: torch.Tensor
    uv: torch.Tensor
    nrm: torch.Tensor
    ok: torch.Tensor
    X0: torch.Tensor
    label: torch.Tensor
    group_img: torch.Tensor
    y0: torch.Tensor
    x0: torch.Tensor


_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1))


def contour_pixels(label: torch.Tensor, group: torch.Tensor, depth: torch.Tensor, n_groups: int,
                   depth_margin: float, inner: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Visible contour pixels of each link and the colour model on their outer side.

    Args:
        label: (N, H, W) integer body link of the visible surface, −1 on background.
        group: (N, H, W) integer appearance group of the visible surface (a link may carry several), −1 on
            background.
        depth: (N, H, W) z_cam (+inf on background).
        n_groups: G; model G is the background.
        depth_margin: metres a neighbouring link must be farther for an inner contour.
        inner: ``RegionConfig.inner_contours``.
    Returns:
        is_contour (N, H, W) bool, outside_model (N, H, W) of label's dtype (G = background, else the group of
        the farther neighbouring link; meaningful where is_contour).
    """
    N, H, W = label.shape
    fg = label >= 0
    # one padded copy each (outside the image: background); a pixel's 4-neighbours lie at fixed offsets of its
    # flat index into the padded copy
    lp = F.pad(label, (1, 1, 1, 1), value=-1)
    dp = F.pad(depth, (1, 1, 1, 1), value=math.inf)
    gp = F.pad(group, (1, 1, 1, 1), value=-1)
    Wp = W + 2
    offsets = [dv * Wp + du for dv, du in _NEIGHBOURS]
    # candidates: foreground pixels with a 4-neighbour of another link (a few % of the window); the depth and
    # group tests below run on those only
    cand = torch.zeros_like(fg)
    for dv, du in _NEIGHBOURS:
        cand |= lp[:, 1 + dv:1 + dv + H, 1 + du:1 + du + W] != label
    flat = (cand & fg).reshape(-1).nonzero().squeeze(1)                            # (M,) into (N, H, W)
    pix = flat.to(index_dtype(lp.numel()))                                          # int32 where it fits (``_take``)
    n, rem = pix // (H * W), pix % (H * W)
    at = (n * (H + 2) + rem // W + 1) * Wp + rem % W + 1                            # ... into the padded copies
    lab, dep, grp = _take(lp, at), _take(dp, at), _take(gp, at)
    M = lab.shape[0]
    any_bg = torch.zeros(M, dtype=torch.bool)
    any_far = torch.zeros(M, dtype=torch.bool)
    any_near = torch.zeros(M, dtype=torch.bool)
    far_group = torch.full((M,), n_groups, dtype=label.dtype)
    for off in offsets:
        nb = at + off
        nl, nd, ng = _take(lp, nb), _take(dp, nb), _take(gp, nb)
        other = nl != lab
        bg = other & (nl < 0)
        link = other & (nl >= 0)
        far = link & (nd > dep + depth_margin)
        if inner == "other_group":
            usable = far & (ng != grp)
        elif inner == "all":
            usable = far
        else:
            usable = torch.zeros_like(far)
        any_bg |= bg
        any_near |= link & ~far
        far_group = torch.where(usable & ~any_far, ng, far_group)
        any_far |= usable
    is_contour = torch.zeros_like(fg)
    is_contour.view(-1)[flat] = (any_bg | any_far) & ~any_near
    outside = torch.full_like(label, n_groups)
    outside.view(-1)[flat] = torch.where(any_bg, torch.full_like(far_group, n_groups), far_group)
    return is_contour, outside


def line_distribution(b_idx, c_idx, bc, lab, in_model, out_model, bg_row, uv, nrm, s_line, label, group_img, y0,
                      x0, cells, hist, n_samples: int, n_groups: int, segments: int, step_amplitude: float,
                      step_slope: float, posterior_clip: float):
    """Mean and variance (pixels, pixels²) of the contour displacement on M lines (module docstring, 5).

    A sample says nothing about this contour — and counts as p = ½ — where the render at the current pose
    explains it by another part of the body: on the inner side, a pixel not of the line's own link (the
    far side of a thin limb, an occluder); on the outer side, a pixel of another link unless it is the
    farther link whose appearance is the line's outer model.

    Args: b_idx, c_idx, bc, lab, in_model, out_model: (M,) long problem, camera, problem·C + camera, link,
        inner and outer colour model (G = ``n_groups``: the background); bg_row (M,) long the background row of
        each line's link (``ColourModel.bg_row``), used where the outer model is G; uv (M, 2) contour pixel; nrm
        (M, 2) outward normal; s_line (M,) pixels per segment; label, group_img (BC, h, w) rendered link and group
        crops with origins y0, x0 (BC,); cells (B, C, H, W) colour cells (−1 outside the quantised window); hist
        (B, C, R, K) colour models (``ColourModel.hist``); n_samples: P samples per segment (at least max
        s_line), each standing for s_line / P pixels; segments, step_amplitude, step_slope, posterior_clip:
        ``RegionConfig``'s.
    Returns: mu, var (M,).
    """
    M = uv.shape[0]
    n_seg = int(segments)
    P = int(n_samples)                                                              # samples per segment
    C, H, W = cells.shape[1:]
    h, w = label.shape[1:]
    Kc, G1 = hist.shape[-1], hist.shape[2]
    it = index_dtype(cells.numel(), label.numel(), hist.numel())                    # pixel and histogram indices
    i = torch.arange(2 * n_seg, dtype=torch.float32)
    p = (torch.arange(P, dtype=torch.float32) + 0.5) / P
    t_unit = (i[:, None] - n_seg + p[None, :]).reshape(-1)                          # (S,) segments from the boundary
    t = 0.5 + t_unit[None, :] * s_line[:, None]                                     # (M, S) px from the pixel centre
    ui = (uv[:, 0:1] + t * nrm[:, 0:1]).round().to(it)                              # (M, S) sample pixels
    vi = (uv[:, 1:2] + t * nrm[:, 1:2]).round().to(it)
    uk, vk = ui.clamp(0, W - 1), vi.clamp(0, H - 1)
    in_img = (uk == ui) & (vk == vi)
    cell = _take(cells, (((b_idx * C + c_idx) * H).to(it)[:, None] + vk) * W + uk)   # (M, S), −1 outside the ROI
    in_img &= cell >= 0
    cell = cell.clamp_min(0).to(it)
    # rendered link / group at the samples (outside the crop: background)
    uc, vc = ui - x0[bc].to(it)[:, None], vi - y0[bc].to(it)[:, None]
    uk, vk = uc.clamp(0, w - 1), vc.clamp(0, h - 1)
    in_crop = (uk == uc) & (vk == vc)
    cidx = ((bc * h).to(it)[:, None] + vk) * w + uk
    r_lab = torch.where(in_crop, _take(label, cidx), -1)
    r_grp = torch.where(in_crop, _take(group_img, cidx), -1)
    own = r_lab == lab[:, None]
    outer = t_unit[None, :] > 0
    ok_out = own | (r_lab < 0) | (r_grp == out_model[:, None])
    usable = in_img & torch.where(outer, ok_out, own)
    # posterior of the inner model against the outer model, looked up per problem and view
    base = (b_idx * C + c_idx) * G1
    hf = _take(hist, ((base + in_model) * Kc).to(it)[:, None] + cell)
    out_row = torch.where(out_model == n_groups, bg_row, out_model)
    hb = _take(hist, ((base + out_row) * Kc).to(it)[:, None] + cell)
    pf = (hf / (hf + hb)).clamp(posterior_clip, 1 - posterior_clip)
    logit = torch.where(usable, torch.log(pf) - torch.log1p(-pf), torch.zeros_like(pf))
    # segment log-odds: product of the s pixel likelihoods (P samples stand for s pixels)
    seg = small_sum(logit.reshape(M, 2 * n_seg, P)) * (s_line[:, None] / P)         # (M, 2n)
    pseg = torch.sigmoid(seg)
    x = i - n_seg + 0.5                                                             # segment centres
    d = torch.arange(-(n_seg - 1), n_seg, dtype=torch.float32)                      # candidate boundaries
    hstep = 0.5 - step_amplitude * torch.tanh((x[None, :] - d[:, None]) / (2 * step_slope))  # (D, 2n)
    like = hstep[None] * pseg[:, None, :] + (1 - hstep[None]) * (1 - pseg[:, None, :])  # (M, D, 2n)
    logp = torch.log(like).sum(-1)                                                  # (M, D)
    prob = torch.softmax(logp, dim=1)
    mu_seg = (prob * d).sum(1)
    var_seg = (prob * (d[None] - mu_seg[:, None]) ** 2).sum(1)
    mu = mu_seg * s_line
    var = (var_seg + 1.0 / 12.0) * s_line ** 2                                      # + discretisation
    return mu, var


def line_targets(uv, nrm, mu, var, ok, X0, cam, Kinv, Rt, centers, focal, sigma_it: float):
    """Step 6 of ``RegionModality.update_correspondences`` for M lines: the target q = c + μ·n̂ (pixels), its
    Plücker line (n_q, m_q) (Eq. 2), the observed direction e (a unit world vector ⊥ n_q that projects onto the
    image normal), the pixels per metre at the model point, and the weight 1 / (σ_d² + σ_it²) (0 where not ok).

    Args: uv, nrm (M, 2) contour pixel and unit image normal; mu, var (M,) the line distribution's mean and
        variance (``line_distribution``); ok (M,) bool; X0 (M, 3) model points (world); cam (M,) long camera;
        Kinv, Rt (C, 3, 3) inverse intrinsics and camera-to-world rotations; centers (C, 3); focal (C,) mean
        focal length in pixels; sigma_it: the iteration's uncertainty in pixels.
    Returns: n_q, m_q, e (M, 3), scale (M,), weight (M,).
    """
    q = uv + mu[:, None] * nrm                                                      # (M, 2)
    Ki, R, Cc = Kinv[cam], Rt[cam], centers[cam]

    def ray(px):
        d = (R @ (Ki @ torch.cat([px, torch.ones_like(px[:, :1])], 1)[..., None]))[..., 0]
        return d / d.norm(dim=1, keepdim=True)

    n_q = ray(q)
    e = ray(q + nrm) - n_q
    e = e - small_sum(e * n_q, 1, keepdim=True) * n_q
    e = e / e.norm(dim=1, keepdim=True).clamp_min(1e-12)
    m_q = torch.linalg.cross(Cc, n_q, dim=1)
    scale = focal[cam] / small_sum((X0 - Cc) * n_q, 1).clamp_min(1e-3)
    weight = torch.where(ok, 1.0 / (var + sigma_it ** 2), torch.zeros_like(var))
    return n_q, m_q, e, scale, weight


def _take(table: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``torch.take(table, idx)`` for int32 or int64 indices idx (any shape): one ``index_select`` of the flattened
    table (``torch.take`` needs int64 indices; int32 ones halve the memory traffic of the index arithmetic,
    ``core.index_dtype``)."""
    return table.reshape(-1).index_select(0, idx.reshape(-1)).reshape(idx.shape)


def _per_pixel(table: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """``table[tri + 1]`` for a render's triangle ids tri (any shape, int32, −1 = background) and a per-triangle
    table whose first entry is the background's."""
    return _take(table, tri + 1)


def _crops(x: torch.Tensor, x0: torch.Tensor, y0: torch.Tensor, w: int, h: int) -> torch.Tensor:
    """The windows of size h × w at origins (x0, y0) (N,) of images x (N, H, W, ...): (N, h, w, ...)."""
    return torch.stack([x[i, y:y + h, u:u + w] for i, (y, u) in enumerate(zip(y0.tolist(), x0.tolist()))])


def _hash(x: torch.Tensor) -> torch.Tensor:
    """Deterministic pseudo-random 31-bit integers from int64 keys (an integer hash; batch-independent)."""
    x = (x * 2654435761 + 0x9E3779B9) % 2147483647
    x = (x ^ (x >> 13)) * 1274126177 % 2147483647
    return x


class RegionModality(Modality):
    """Region-based contour residuals for B problems seen by C calibrated views (module docstring).

    Args:
        rig: ``torchtrack.rig.Rig`` (surface_mesh, bound_points, jacobian).
        cameras: the C cameras (one image size).
        cfg: ``RegionConfig``; colour: ``ColourConfig``.
        renderer: a ``Renderer`` of the cameras' image size (created if None).
        (name, weight): see ``Modality``; loss and scale come from ``cfg``.

    Use: ``set_images(images)`` each frame, ``update_colours(pose, reset=True)`` at the first frame (and
    without reset after each tracked frame), then the solver loop of the tracker: ``set_iteration(k)``,
    ``update_correspondences(pose)``, LM steps that call ``residuals``.
    """

    def __init__(self, rig, cameras, cfg: Optional[RegionConfig] = None, colour: Optional[ColourConfig] = None,
                 renderer: Optional[Renderer] = None, name: str = "region", weight: float | torch.Tensor = 1.0):
        cfg = cfg or RegionConfig()
        super().__init__(name, weight, cfg.loss, cfg.loss_scale)
        self.cfg = cfg
        self.rig = rig
        self.cams = CameraSet.of(cameras)
        self.W, self.H = self.cams.image_size
        self.renderer = renderer if renderer is not None else Renderer(self.W, self.H)
        self.mesh = mesh = rig.surface_mesh(cfg.mesh)                           # what is rendered and fitted
        self.faces = mesh.faces
        # body links (those carrying surface), compact index l ∈ [0, L) <-> rig link index
        self.body_links = torch.unique(mesh.vertex_link)                            # (L,) rig link indices
        compact = torch.full((len(rig.link_names),), -1, dtype=torch.long)
        compact[self.body_links] = torch.arange(len(self.body_links))
        fv = mesh.faces[:, 0]
        self.face_link = compact[mesh.vertex_link[fv]]                              # (F,) compact link
        self.face_group = mesh.vertex_group[fv]                                     # (F,)
        # the same with a first entry, −1, for the background (id −1 + 1): label images by one gather of the
        # render's int32 ids (``_per_pixel``), in the narrowest integer type (the contour tests run over whole
        # windows of them)
        small = torch.int8 if max(len(self.body_links), len(mesh.group_names)) < 127 else torch.int32
        self._face_link_bg = torch.cat([self.face_link.new_tensor([-1]), self.face_link]).to(small)
        self._face_group_bg = torch.cat([torch.tensor([-1]), self.face_group.long()]).to(small)
        self.n_groups = len(mesh.group_names)
        L = len(self.body_links)
        self.link_names = [rig.link_names[i] for i in self.body_links.tolist()]
        mult = torch.ones(L)
        for nm, f in dict(cfg.link_scale).items():
            if nm not in self.link_names:
                raise ValueError(f"region.link_scale: unknown body link {nm!r}; expected one of {self.link_names}")
            mult[self.link_names.index(nm)] = float(f)
        self.link_mult = mult
        self.colour = ColourModel(self.n_groups, colour, n_links=L)
        # slot layout: (C, L, K) -> slot index; the rig link of every slot
        C, K = len(self.cams), cfg.lines_per_link
        self.n_slots = C * L * K
        self.slot_cam = torch.arange(C).repeat_interleave(L * K)                   # (N,)
        self.slot_link = torch.arange(L).repeat_interleave(K).repeat(C)             # (N,) compact
        self.slot_rig_link = self.body_links[self.slot_link]                        # (N,) rig link index
        K64, R64 = self.cams._K64, self.cams._R64
        self._Kinv = self.cams._Kinv64.float()                                      # (C, 3, 3)
        self._Rt = R64.transpose(1, 2).float()                                      # (C, 3, 3) camera -> world
        self._centers = self.cams.centers.float()                                   # (C, 3)
        self._focal = ((K64[:, 0, 0] + K64[:, 1, 1]) / 2).float()                   # (C,)
        self.images: Optional[torch.Tensor] = None
        self.cells: Optional[torch.Tensor] = None
        self.corr: Optional[Correspondences] = None
        self.iteration = 0
        self.stats: dict = {}
        self._renders: list = []              # the last few (pose, margin, render) of this frame (``render``)
        self._contour: Optional[tuple] = None  # (ContourLines, second points) of this frame (``rerender``)

    def mesh_vertices(self, pose: torch.Tensor) -> torch.Tensor:
        """The vertices of the rendered surface (``self.mesh``) at ``pose`` (B, P): (B, V, 3) world."""
        return self.rig.bound_points(pose, self.mesh.vertex_link, self.mesh.vertices)

    # ------------------------------------------------------------------ per frame
    def set_images(self, images: torch.Tensor, cells: Optional[torch.Tensor] = None) -> None:
        """Images of the current frame, (B, C, H, W, 3) uint8, quantised to colour cells around the silhouettes at
        the frame's first render, or given as ``cells`` (``quantised_cells`` of these images at the pose that
        will be rendered first)."""
        if images.dim() != 5 or tuple(images.shape[1:]) != (len(self.cams), self.H, self.W, 3) \
                or images.dtype != torch.uint8:
            raise ValueError(f"{self.name}: images must be uint8 (B, C={len(self.cams)}, H={self.H}, W={self.W}, 3),"
                             f" got {images.dtype} {tuple(images.shape)}")
        if cells is not None and tuple(cells.shape) != tuple(images.shape[:4]):
            raise ValueError(f"{self.name}: cells must be (B, C, H, W) = {tuple(images.shape[:4])}, "
                             f"got {tuple(cells.shape)}")
        self.images = images
        self.cells = cells                    # None: quantised lazily (``_ensure_cells``)
        self._renders = []
        self._contour = None                  # the last extracted contour of this frame (``rerender``)

    def _windows(self, verts: torch.Tensor, margin: int) -> tuple[torch.Tensor, torch.Tensor, int, int]:
        """One window size (h, w) for all B·C views that holds each view's projected mesh plus ``margin`` pixels.

        Args: verts (B, V, 3) world vertices. Returns x0, y0 (B·C,) long window origins (problem-major) and w, h.
        The projected vertices bound the rendered silhouette, so nothing rendered falls outside its window."""
        H, W = self.H, self.W
        uv, z = self.cams.project_points(verts.float())                            # (B, V, C, 2), (B, V, C)
        lo, hi = uv.amin(1), uv.amax(1)                                             # (B, C, 2) over the vertices
        behind = (z <= 1e-3).any(1)                                                 # (B, C): whole image
        x_lo = torch.where(behind, 0, lo[..., 0].floor().long() - margin).clamp(0, W - 1).reshape(-1)
        x_hi = torch.where(behind, W - 1, hi[..., 0].ceil().long() + margin).clamp(0, W - 1).reshape(-1)
        y_lo = torch.where(behind, 0, lo[..., 1].floor().long() - margin).clamp(0, H - 1).reshape(-1)
        y_hi = torch.where(behind, H - 1, hi[..., 1].ceil().long() + margin).clamp(0, H - 1).reshape(-1)
        w = int((x_hi - x_lo).clamp_min(0).max()) + 1
        h = int((y_hi - y_lo).clamp_min(0).max()) + 1
        return x_lo.clamp(max=W - w), y_lo.clamp(max=H - h), w, h

    def prepare_cells(self, pose: torch.Tensor) -> None:
        """Quantise the current images as the frame's first render at ``pose`` (B, P) would, unless that is done
        (so that the frame's state can be handed to a hypothesis process before the first render)."""
        self._ensure_cells(self.mesh_vertices(pose.detach().float()))

    def _ensure_cells(self, verts: torch.Tensor) -> None:
        """Quantise the current images around the projected mesh at ``verts`` (B, V, 3) (the frame's first render)
        unless that is done (``_cells``)."""
        if self.cells is None:
            self.cells = self._cells(self.images, verts)

    def _cells(self, images: torch.Tensor, verts: torch.Tensor) -> torch.Tensor:
        """Colour cells (B, C, H, W) of ``images`` (int16; int32 past 2¹⁵ cells), −1 outside a window of
        ``roi_margin`` pixels around the projected mesh at ``verts`` (B, V, 3): blurring and quantising only there
        is several times cheaper than the whole image, and no line or histogram reaches farther within one frame."""
        B, C, H, W = images.shape[:4]
        x0, y0, w, h = self._windows(verts, int(self.cfg.roi_margin))
        crop = _crops(images.reshape(B * C, H, W, 3), x0, y0, w, h)
        # the narrowest signed type that holds every cell: the lines gather from this frame-sized table
        small = torch.int16 if self.colour.n_cells < (1 << 15) else torch.int32
        q = quantise_images(crop, self.colour.cfg, small)                            # (BC, h, w)
        cells = torch.full((B * C, H, W), -1, dtype=small)
        for i, (y, x) in enumerate(zip(y0.tolist(), x0.tolist())):
            cells[i, y:y + h, x:x + w] = q[i]
        return cells.reshape(B, C, H, W)

    def quantised_cells(self, images: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """The colour cells (B, C, H, W) that ``set_images(images)`` and a first render at ``pose`` (B, P) would
        make; no GL and no state, so a thread can prepare the next frame's (``set_images(images, cells)``)."""
        return self._cells(images, self.mesh_vertices(pose.detach().float()))

    def render(self, pose: torch.Tensor, margin: int = 0, depth: bool = True):
        """Render every problem into windows around its projected mesh (``_windows`` with ``margin`` pixels),
        and quantise the frame's images on the first call.

        Returns tri_id (B·C, h, w) int32 (−1 background), depth (B·C, h, w) (None without ``depth``: one
        read-back fewer, the same triangle ids), the window origins y0, x0 (B·C,), and the world vertices
        (B, V, 3); treat them as read-only: the last few renders of a frame are kept and returned again for the
        same pose and margin (the tracked pose is scored, checked for agreement and split for the colour
        update, all from one render)."""
        pose = pose.detach().float()
        for p, m, out in self._renders:
            if m == margin and (out[1] is not None or not depth) and p.shape == pose.shape \
                    and torch.equal(p, pose):
                return out
        verts = self.mesh_vertices(pose)                                            # (B, V, 3)
        self._ensure_cells(verts)
        C = len(self.cams)
        x0, y0, w, h = self._windows(verts, margin)
        outputs = ("depth", "tri_id") if depth else ("tri_id",)
        tris, depths = [], []
        for b in range(pose.shape[0]):
            win = (x0[b * C:(b + 1) * C], y0[b * C:(b + 1) * C], w, h)
            out = self.renderer.render(verts[b], self.faces, self.cams, outputs=outputs, window=win,
                                       cull_back_faces=True)       # the rig mesh is closed and outward
            tris.append(out["tri_id"])
            depths.append(out.get("depth"))
        one = len(tris) == 1                                                        # B = 1: no copy
        depth_out = None if not depth else depths[0] if one else torch.cat(depths)
        out = (tris[0] if one else torch.cat(tris), depth_out, y0, x0, verts)
        self._renders = [*self._renders[-(_RENDERS_KEPT - 1):], (pose.clone(), margin, out)]
        return out

    def render_split(self, pose: torch.Tensor):
        """``render`` at ``pose`` (B, P) in the windows that score, check and split it for the colour update
        (their margin is the colour model's background band; ``image_score``, ``link_agreement`` and
        ``update_colours`` share this render, and none reads depth)."""
        return self.render(pose, self.colour.cfg.bg_band_px + 2, depth=False)

    def silhouette_posteriors(self, pose: torch.Tensor, hist: Optional[torch.Tensor] = None
                              ) -> tuple[torch.Tensor, ...]:
        """Every rendered silhouette pixel at ``pose`` (B, P) inside the quantised window: its problem b, camera c,
        body link (compact index) and p_f, its group's posterior against the background next to its link,
        clipped like the line posteriors, under the colour models ``hist`` (default the current ones). Returns
        four (M,) tensors (b, c, link int32, or int64 for tables past 2³¹ entries; p_f float32)."""
        tri, _, y0, x0, _ = self.render_split(pose)
        C, H, W = len(self.cams), self.H, self.W
        h, w = tri.shape[1:]
        hist = self.colour.hist if hist is None else hist                          # (B, C, R, K)
        R, K = hist.shape[2:]
        it = index_dtype(self.cells.numel(), tri.numel(), hist.numel())             # int32 where it fits (``_take``)
        flat = (tri >= 0).reshape(-1).nonzero().squeeze(1).to(it)                  # row-major, as nonzero()
        bc, pix = flat // (h * w), flat % (h * w)
        v, u = pix // w + y0.to(it)[bc], pix % w + x0.to(it)[bc]
        t = _take(tri, flat)
        cell = _take(self.cells, (bc * H + v) * W + u)
        keep = (cell >= 0).nonzero().squeeze(1)                                     # inside the quantised window
        bc, t, cell = bc.index_select(0, keep), t.index_select(0, keep), cell.index_select(0, keep).to(it)
        link = self.face_link.index_select(0, t).to(it)
        hf = _take(hist, (bc * R + self.face_group.index_select(0, t).to(it)) * K + cell)
        hb = _take(hist, (bc * R + self.colour.bg_row(link)) * K + cell)
        b, c = bc // C, bc % C
        eps = self.cfg.posterior_clip
        return b, c, link, (hf / (hf + hb)).clamp(eps, 1 - eps)

    def image_score(self, pose: torch.Tensor) -> torch.Tensor:
        """Region energy of the split at ``pose`` (B, P), higher = better: Σ over the projected silhouettes of
        log p_f / (1 − p_f) (the seed tracker's −E up to a pose-independent constant; Schmaltz et al. 2007;
        ``silhouette_posteriors``). Pixels outside the quantised window count 0. Returns (B,) float64."""
        b, _, _, pf = self.silhouette_posteriors(pose)
        pf = pf.double()
        return torch.zeros(pose.shape[0], dtype=torch.float64).index_add_(0, b, torch.log(pf) - torch.log1p(-pf))

    def link_agreement(self, pose: torch.Tensor, hist: Optional[torch.Tensor] = None
                       ) -> tuple[torch.Tensor, torch.Tensor]:
        """How well each link's projected silhouette at ``pose`` (B, P) is explained by the colour models ``hist``
        (default the current ones): the mean over its pixels of p_f (``silhouette_posteriors``). A limb that slid
        onto the background covers pixels of background colour and scores low. Returns the means (B, C, L) (0 where a link has no pixel in
        a view) and the pixel counts (B, C, L) float; L = the body links (``self.link_names``)."""
        B, C, L = pose.shape[0], len(self.cams), len(self.link_names)
        b, c, link, pf = self.silhouette_posteriors(pose, hist)
        key = (b * C + c) * L + link
        total = torch.zeros(B * C * L).index_add_(0, key, pf.float())
        count = torch.zeros(B * C * L).index_add_(0, key, torch.ones_like(pf, dtype=torch.float32))
        return (total / count.clamp_min(1)).reshape(B, C, L), count.reshape(B, C, L)

    def update_colours(self, pose: torch.Tensor, reset: bool = False) -> None:
        """Re-estimate the colour models from the split at ``pose`` (B, P) in the current images (α = 1 with
        ``reset``, i.e. the initialisation at frame 0 from the given initial pose)."""
        if self.images is None:
            raise RuntimeError(f"{self.name}: set_images before update_colours")
        # the split only needs the silhouettes and their background band: render windows around them
        tri_c, _, y0, x0, _ = self.render_split(pose)
        B, C, H, W = self.cells.shape
        h, w = tri_c.shape[1:]
        cells = _crops(self.cells.reshape(B * C, H, W), x0, y0, w, h)
        groups = _per_pixel(self._face_group_bg, tri_c)                             # −1 on background
        links = _per_pixel(self._face_link_bg, tri_c)
        self.colour.update(cells.reshape(B, C, h, w), groups.reshape(B, C, h, w), reset=reset,
                           links=links.reshape(B, C, h, w))

    def set_iteration(self, k: int) -> None:
        """Select the line scale and uncertainty of correspondence iteration ``k`` (0-based) of a frame."""
        self.iteration = int(k)

    def _schedule(self) -> tuple[float, float]:
        s = self.cfg.scales[min(self.iteration, len(self.cfg.scales) - 1)]
        sig = self.cfg.sigmas[min(self.iteration, len(self.cfg.sigmas) - 1)]
        return float(s), float(sig)

    # ------------------------------------------------------------------ correspondences
    def update_correspondences(self, pose: torch.Tensor) -> None:
        """Render at ``pose`` (B, P), pick contour lines, estimate the contour displacements (module docstring,
        steps 1–6) and store them as ``self.corr``."""
        if (self.images is None and self.cells is None) or self.colour.hist is None:
            raise RuntimeError(f"{self.name}: set_images and update_colours before update_correspondences")
        cfg = self.cfg
        B = pose.shape[0]
        C, N = len(self.cams), self.n_slots
        k = self.iteration
        kept = self._contour is not None and self._contour[0].y0.shape[0] == B * C     # of this frame and B
        if 0 < k < len(cfg.rerender) and not cfg.rerender[k] and kept:
            lines = self._moved_contour(pose)
        else:
            lines = self._extracted_contour(pose)
            if not all(cfg.rerender):
                self._keep_contour(pose, lines)
        b_idx, c_idx, bc, lab, in_model, out_model, slot, local, uvf, nrm, ok, X0, label, group_img, y0, x0 = lines

        # 5. contour displacement along the normal line
        s_base, sig_it = self._schedule()
        s_line = (s_base * self.link_mult[lab]).clamp_min(1.0)                      # (M',) px per segment
        # samples per segment: enough for the widest line any link can have at this scale, so that a problem's
        # lines do not depend on which links the other problems of the batch show
        n_samples = int(math.ceil(max(s_base * float(self.link_mult.max()), 1.0)))
        mu, var = self._line_distribution(b_idx, c_idx, bc, lab, in_model, out_model, uvf, nrm, s_line,
                                          label, group_img, y0, x0, n_samples)

        # 6. targets, Plücker lines, observed direction, pixel scale
        n_q, m_q, e, scale, weight = kernel(line_targets, cfg.compile)(
            uvf, nrm, mu, var, ok, X0, c_idx, self._Kinv, self._Rt, self._centers, self._focal, float(sig_it))

        def scatter(x, fill=0.0):
            out = torch.full((B * N,) + x.shape[1:], fill, dtype=x.dtype)
            out[b_idx * N + slot] = x
            return out.reshape(B, N, *x.shape[1:])

        unit = torch.zeros(1, 3)
        unit[0, 2] = 1.0
        self.corr = Correspondences(
            local=scatter(local), n=torch.where(scatter(ok)[..., None], scatter(n_q), unit),
            m=scatter(m_q), e=scatter(e), scale=scatter(scale), weight=scatter(weight), mu=scatter(mu),
            sigma=scatter(var.sqrt()), uv=scatter(uvf), normal=scatter(nrm), valid=scatter(ok))
        nv = self.corr.valid.sum(1).float()
        self.stats = {"lines": nv, "abs_mu_px": (self.corr.mu.abs() * self.corr.valid).sum(1) / nv.clamp_min(1),
                      "scale_px": s_base}

    def _extracted_contour(self, pose: torch.Tensor) -> ContourLines:
        """Steps 1–4 of ``update_correspondences``: render at ``pose`` (B, P) and extract its contour lines."""
        cfg = self.cfg
        B = pose.shape[0]
        C = len(self.cams)
        L, K = len(self.body_links), cfg.lines_per_link
        # 1. everything below runs on per-view windows around the silhouettes (rendered so)
        tri, depth, y0, x0, verts = self.render(pose, cfg.normal_radius + 1)
        h, w = tri.shape[1:]
        label = _per_pixel(self._face_link_bg, tri)                                 # (BC, h, w), −1 = bg
        group_img = _per_pixel(self._face_group_bg, tri)

        # 2. contour pixels and their slots
        is_c, outside = contour_pixels(label, group_img, depth, self.n_groups, cfg.depth_margin,
                                       cfg.inner_contours)
        flat = is_c.reshape(-1).nonzero().squeeze(1)                                # (M,) into (BC, h, w)
        pix = flat % (h * w)
        bc = flat // (h * w)
        lab = torch.take(label, flat).long()
        v, u = pix // w + y0[bc], pix % w + x0[bc]                                  # full-image pixel
        group = bc * L + lab                                                        # (b, c, l) key
        key = group * (1 << 31) + _hash(v * self.W + u)
        order = torch.argsort(key)
        flat, pix, bc, lab, group, u, v = (x[order] for x in (flat, pix, bc, lab, group, u, v))
        counts = torch.bincount(group, minlength=B * C * L)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.arange(flat.shape[0]) - starts[group]
        keep = rank < K
        flat, pix, bc, lab, rank, u, v = (x[keep] for x in (flat, pix, bc, lab, rank, u, v))
        b_idx, c_idx = bc // C, bc % C
        slot = (c_idx * L + lab) * K + rank                                         # (M',) slot within problem
        in_model = torch.take(group_img, flat).long()
        out_model = torch.take(outside, flat).long()

        # 3. normals: −∇(G_σ ∗ 1[label = own link]) at the pixel (window inside the crop, whose border is bg)
        r = cfg.normal_radius
        off = torch.arange(-r, r + 1)
        dv, du = torch.meshgrid(off, off, indexing="ij")
        dv, du = dv.reshape(-1), du.reshape(-1)
        gw = torch.exp(-(dv ** 2 + du ** 2).float() / (2 * cfg.normal_sigma ** 2))
        vc, uc = pix // w, pix % w
        vv = (vc[:, None] + dv).clamp(0, h - 1)
        uu = (uc[:, None] + du).clamp(0, w - 1)
        inside = (torch.take(label, (bc * (h * w))[:, None] + vv * w + uu) == lab[:, None]).float()
        g = torch.stack([(inside * gw * du).sum(1), (inside * gw * dv).sum(1)], 1)  # (M', 2) in (u, v)
        gn = g.norm(dim=1, keepdim=True)
        ok = gn[:, 0] > 1e-3
        nrm = -g / gn.clamp_min(1e-6)

        # 4. surface points behind the contour pixels, in link coordinates
        uvf = torch.stack([u, v], 1).float()
        tri_sel = torch.take(tri, flat)
        mesh_v = self.mesh.vertices.float()
        # all problems in one call: problem b's triangles index its own copy of the vertices
        Fc, V = self.faces.shape[0], verts.shape[1]
        faces_b = (self.faces[None] + V * torch.arange(B)[:, None, None]).reshape(-1, 3)
        tri_b = torch.where(tri_sel >= 0, tri_sel + Fc * b_idx.to(tri_sel.dtype), tri_sel)
        sp = surface_points(self.cams, c_idx, uvf, tri_b, verts.reshape(-1, 3), faces_b)
        X0 = sp.X
        local = small_sum(sp.bary[:, :, None] * mesh_v[self.faces[tri_sel]], 1)
        ok &= sp.valid
        return ContourLines(b_idx, c_idx, bc, lab, in_model, out_model, slot, local, uvf, nrm, ok, X0, label,
                            group_img, y0, x0)

    def _keep_contour(self, pose: torch.Tensor, lines: ContourLines) -> None:
        """Keep an extracted contour for the iterations that do not render (``RegionConfig.rerender``), with a
        second link-bound point per line, at the contour point's depth one pixel along its image normal, whose
        projection gives the normal at another pose."""
        c_idx, uvf, nrm, X0 = lines.c_idx, lines.uv, lines.nrm, lines.X0
        Kinv, Rt, Cc = self._Kinv[c_idx], self._Rt[c_idx], self._centers[c_idx]
        z = small_sum((X0 - Cc) * Rt[:, :, 2], 1, keepdim=True)                     # camera depth of X0
        px = torch.cat([uvf + nrm, torch.ones_like(uvf[:, :1])], 1)
        X1 = Cc + (Rt @ (Kinv @ px[..., None]))[..., 0] * z
        T = self.rig.link_transforms(pose.detach().float())[lines.b_idx, self.body_links[lines.lab]]   # (M, 4, 4)
        local1 = (T[:, :3, :3].transpose(1, 2) @ (X1 - T[:, :3, 3])[..., None])[..., 0]
        self._contour = (lines, local1)

    def _moved_contour(self, pose: torch.Tensor) -> ContourLines:
        """The kept contour's lines at ``pose``: their points and normals moved with their links and projected
        again; the render's link and group crops (for the samples' usability) stay those of the extraction."""
        lines, local1 = self._contour
        T = self.rig.link_transforms(pose.detach().float())[lines.b_idx, self.body_links[lines.lab]]   # (M, 4, 4)
        R, t = T[:, :3, :3], T[:, :3, 3]
        X0 = (R @ lines.local[..., None])[..., 0] + t
        X1 = (R @ local1[..., None])[..., 0] + t
        c_idx = lines.c_idx
        K, Rc, Cc = self.cams._K64.float()[c_idx], self.cams._R64.float()[c_idx], self._centers[c_idx]

        def project(X):   # into each line's own camera, the depth kept off zero (behind: not ok below)
            x = (Rc @ (X - Cc)[..., None])[..., 0]
            z = x[:, 2:3]
            return (K[:, :2, :2] @ (x[:, :2] / z.clamp_min(1e-6))[..., None])[..., 0] + K[:, :2, 2], z[:, 0]

        uv0, z0 = project(X0)
        uv1, _ = project(X1)
        d = uv1 - uv0
        dn = d.norm(dim=1, keepdim=True)
        ok = lines.ok & (z0 > 1e-3) & (dn[:, 0] > 1e-6)
        return lines._replace(uv=uv0, nrm=d / dn.clamp_min(1e-6), ok=ok, X0=X0)

    def _line_distribution(self, b_idx, c_idx, bc, lab, in_model, out_model, uv, nrm, s_line, label, group_img,
                           y0, x0, n_samples: int):
        """``line_distribution`` of these lines under the current cells and colour models (compiled if
        ``cfg.compile``; ``torchtrack.core.kernels``), ``_LINE_SAMPLES`` samples at a time: each line's
        distribution is its own, and arrays of that size stay in the cache (2x faster at B = 8, where the lines
        of a coarse iteration hold a million samples)."""
        cfg = self.cfg
        fn = kernel(line_distribution, cfg.compile)
        per_line = (b_idx, c_idx, bc, lab, in_model, out_model, self.colour.bg_row(lab), uv, nrm, s_line)
        rows = max(1, _LINE_SAMPLES // (2 * int(cfg.segments) * int(n_samples)))
        parts = [fn(*(x[a:a + rows] for x in per_line), label, group_img, y0, x0, self.cells, self.colour.hist,
                    int(n_samples), self.n_groups, cfg.segments, float(cfg.step_amplitude), float(cfg.step_slope),
                    float(cfg.posterior_clip))
                 for a in range(0, max(1, b_idx.shape[0]), rows)]
        if len(parts) == 1:
            return parts[0]
        return torch.cat([mu for mu, _ in parts]), torch.cat([var for _, var in parts])

    # ------------------------------------------------------------------ residuals (Eqs. 3–4)
    def residuals(self, pose: torch.Tensor, with_jacobian: bool = True) -> Residuals:
        if self.corr is None:
            raise RuntimeError(f"{self.name}: update_correspondences before residuals")
        c = self.corr
        B = pose.shape[0]
        if c.local.shape[0] != B:
            raise ValueError(f"{self.name}: correspondences for B={c.local.shape[0]} problems, pose has B={B}")
        normal = self.cfg.residual == "normal"
        r, J = kernel(contour_residuals, self.cfg.compile)(self.rig, pose, self.slot_rig_link, c.local, c.n, c.m,
                                                            c.e, c.scale, bool(with_jacobian), normal)
        w = c.weight.to(pose.dtype)
        if normal:
            return Residuals(r=r, J=J, w=w, name=self.name, group=1)
        return Residuals(r=r, J=J, w=w.repeat_interleave(3, dim=1), name=self.name, group=3)


def contour_residuals(rig, pose: torch.Tensor, link: torch.Tensor, local: torch.Tensor, n: torch.Tensor,
                      m: torch.Tensor, e: torch.Tensor, scale: torch.Tensor, with_jacobian: bool, normal: bool
                      ) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
    """The contour residuals of ``RegionModality.residuals`` (Eqs. 3–4) and their Jacobian, in pose's dtype.

    Args: rig; pose (B, P); link (N,) rig link of each slot; local (B, N, 3) link-frame points; (n, m) (B, N, 3)
        Plücker lines of the targets; e (B, N, 3) observed directions; scale (B, N) pixels per metre;
        normal: the residual along e (``RegionConfig.residual`` "normal") or the whole moment (3 rows a slot).
    Returns: r (B, N) or (B, 3N) in pixels, J (B, N|3N, P) or None without ``with_jacobian``.
    """
    B, dt = pose.shape[0], pose.dtype
    local, n, m, e, s = local.to(dt), n.to(dt), m.to(dt), e.to(dt), scale.to(dt)
    JX = Je = None
    if with_jacobian and normal:
        X, Je = rig.directional_jacobian(pose, link, local, e)                     # (B,N,3), (B,N,P) = eᵀ∂X
    elif with_jacobian:
        X, JX = rig.jacobian(pose, link, local)                                     # (B,N,3), (B,N,3,P)
    else:
        X = rig.bound_points(pose, link, local)
    rvec = torch.linalg.cross(X, n, dim=-1) - m                                     # Eq. 3, (B, N, 3)
    if normal:
        a = torch.linalg.cross(e, n, dim=-1)
        r = s * small_sum(a * rvec)                                                 # (B, N)
        return r, (None if Je is None else s[..., None] * Je)
    r = (s[..., None] * rvec).reshape(B, -1)
    J = None
    if JX is not None:
        J = (s[..., None, None] * torch.linalg.cross(JX, n[..., None].expand_as(JX), dim=2)).reshape(B, -1, JX.shape[-1])
    return r, J

"""Colour models of the region modality: per-camera foreground densities per appearance group and one
background density, estimated from inside / outside the projected mesh and kept over time.

This is the p1 / p2 of the seed tracker's region energy (Schmaltz, Rosenhahn, Brox et al. 2007)
in the form SRT3D / M3T (Stoiber et al.) use it: joint colour histograms (``bins`` per channel, so
``bins³`` cells), updated with a temporal learning rate

    h_t = (1 − α) h_{t−1} + α ĥ_t,                 α = 1 at the first frame (initialisation),

where ĥ_t is the normalised histogram of the current split (the mesh projected at the tracked pose), and
the pixel posterior of a model k against the background

    p_f(y) = h_k(y) / (h_k(y) + h_b(y)).

The models of one problem are a table (C, G + 1 + L, bins³): G foreground groups (the rig mesh's appearance
groups: skin, shirt, trousers, shoes — links that look alike share one model, as in M3T), the band-wide
background in row G and, with ``n_links`` = L > 0, the local background of link l in row G + 1 + l. Foreground pixels are taken from the interior of each group's projection (its own
one-pixel border dropped: it mixes colours); background pixels from a band of ``bg_band_px`` pixels around
the silhouette (RBOT's observation that local statistics beat global ones), never from background images.

Local background models (``local_bg``; RBOT's temporally consistent local histograms (Tjaden et al. 2018), in
the per-part form M3T's multi-body setting suggests): besides the band-wide background row, every body link l
gets a background row of its own, estimated from the band pixels whose nearest link (Chebyshev distance at
8×8-block resolution) is l. The floor's blue/black checker then dominates the background next to the legs,
the walls the background next to the arms, instead of both being diluted in one band-wide model. A link's
local estimate is regularised towards the band-wide one with a pseudo-count n₀ (``local_prior_px``):

    ĥ_l = (n_l ĥ_l^local + n₀ ĥ_band) / (n_l + n₀),

and then updated over time with the background learning rate like every other row.

The first frame's appearance (``first_frame_fg`` = β > 0): the foreground models the tracker uses keep a share
β of the first frame's histograms (split at the given initial pose),

    h_k = (1 − β) h_{k,t} + β h_{k,0},

while h_{k,t} follows the recursion above. A subject's clothing does not change over a recording, and a
foreground model that has followed a track sliding onto the background cannot become the background entirely.

Images are low-pass filtered before quantisation (``blur_sigma``, kornia); this matters for the noise variant
(i.i.d. σ = 40 noise makes single-pixel colours nearly uninformative at 16 bins per channel).

Shapes: B problems, C cameras, images (B, C, H, W, 3) uint8, labels (B, C, H, W) long group id or −1.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import kornia
import torch
import torch.nn.functional as F

from torchtrack.core import index_dtype

COLOUR_SPACES = ("rgb", "lab")


@dataclass
class ColourConfig:
    """Parameters of ``ColourModel`` (``[colour]`` in configs/track.toml).

    Attributes:
        space: "rgb" or "lab" (CIELAB via kornia, as the seed paper uses).
        bins: cells per channel (16–32).
        blur_sigma: Gaussian pre-filter of the images in pixels (0 = none).
        learn_fg, learn_bg: temporal learning rates α of the foreground / background models.
        bg_band_px: width of the background band around the silhouette, pixels.
        smooth_sigma: Gaussian smoothing of the 3-D histograms, in cells (0 = none).
        prior: uniform mass mixed into each normalised histogram (keeps unseen colours from p = 0).
        local_bg: per-link local background rows (module docstring; used when the model has links).
        local_prior_px: pseudo-count n₀ of the band-wide background in each local estimate (pixels).
        first_frame_fg: share β of the first frame's histograms in each foreground model (module docstring;
            0 = none).
    """

    space: str = "rgb"
    bins: int = 16
    blur_sigma: float = 1.0
    learn_fg: float = 0.2
    learn_bg: float = 0.2
    bg_band_px: int = 40
    smooth_sigma: float = 0.5
    prior: float = 1e-3
    local_bg: bool = True
    local_prior_px: float = 400.0
    first_frame_fg: float = 0.0

    def __post_init__(self):
        if not 0.0 <= float(self.first_frame_fg) <= 1.0:
            raise ValueError(f"colour.first_frame_fg must lie in [0, 1], got {self.first_frame_fg}")
        if self.space not in COLOUR_SPACES:
            raise ValueError(f"colour.space must be one of {COLOUR_SPACES}, got {self.space!r}")
        if not 2 <= int(self.bins) <= 64:
            raise ValueError(f"colour.bins must lie in [2, 64], got {self.bins}")
        for k in ("learn_fg", "learn_bg"):
            if not 0.0 < float(getattr(self, k)) <= 1.0:
                raise ValueError(f"colour.{k} must lie in (0, 1], got {getattr(self, k)}")


_BAND_FLOATS = 1 << 20   # floats of one band of the blur (4 MB): it stays in the CPU's cache through the taps
_QUANTISE_BAND_FLOATS = 1 << 19   # floats of one band of ``quantise_images`` (2 MB; it holds a few such arrays)
_SMOOTH_FLOATS = 1 << 18   # floats of the histograms ``_smooth3d`` smooths at a time (1 MB)
# kornia's Gaussian module, for its test of when its blur takes its CPU path (``kornia.filters.gaussian`` is also a
# function's name, so the module is looked up by name)
_KORNIA_GAUSSIAN = importlib.import_module("kornia.filters.gaussian")


def _blur_bands(N: int, C: int, H: int, W: int, r: int, band_floats: int):
    """The bands of the banded blur of (N, C, H, W) images with y-halo r: (i, j, a, b, lo, hi) for images
    [i, j) and rows [a, b), whose y-taps need rows [lo, hi) (at least 32 rows of each image per band)."""
    n = max(1, min(N, band_floats // (C * (W + 2 * r) * 32)))                    # images per band
    rows = max(1, band_floats // (n * C * (W + 2 * r)))                            # rows per band
    for i in range(0, N, n):
        for a in range(0, H, rows):
            b = min(H, a + rows)
            yield i, min(N, i + n), a, b, max(0, a - r), min(H, b + r)


def _blur_band(x: torch.Tensor, taps: list, a: int, b: int, lo: int, hi: int) -> torch.Tensor:
    """Rows [a, b) of the blur of images whose rows [lo, hi) are x (n, C, hi − lo, W) (``_blur_bands``), with
    kornia's replicate border at both ends of every row and at the image's first and last rows (where the band's
    halo is cut short, a − lo < r or hi − b < r): (n, C, b − a, W)."""
    k, r, W = len(taps), len(taps) // 2, x.shape[-1]

    def weighted(src, axis, size):       # Σ_i taps[i] · src shifted by i along axis, as kornia adds them
        acc = src.narrow(axis, 0, size) * taps[0]
        for i in range(1, k):
            acc.addcmul_(src.narrow(axis, i, size), taps[i])
        return acc

    xs = weighted(F.pad(x, [r, r, 0, 0], mode="replicate"), -1, W)                 # the x-taps of rows lo..hi
    # the y-taps' padding: rows of the neighbouring bands, the image's edge rows where there are none
    ys = torch.cat([xs[:, :, :1].expand(-1, -1, r - (a - lo), -1), xs,
                    xs[:, :, -1:].expand(-1, -1, r - (hi - b), -1)], 2)             # (n, C, b − a + 2r, W)
    return weighted(ys, -2, b - a)


def _gaussian_taps(k: int, sigma: float, dtype: torch.dtype) -> list:
    """kornia's 1-D Gaussian kernel of size k as k (1, 1, 1, 1) taps (broadcast over (N, C, H, W))."""
    kernel = kornia.filters.get_gaussian_kernel1d(k, torch.tensor([[float(sigma)]], dtype=dtype))      # (1, k)
    return [kernel[:, i, None, None, None] for i in range(k)]


def gaussian_blur(x: torch.Tensor, k: int, sigma: float) -> torch.Tensor:
    """``kornia.filters.gaussian_blur2d(x, (k, k), (σ, σ), border_type="replicate")`` of x (N, C, H, W) float.

    Where kornia takes its CPU path for large images (weighted slices of the padded image, the k x-taps and then
    the k y-taps, each a pass over all N images), the same taps in the same order, band by band: a few images and
    rows at a time, with the y-taps' halo of k // 2 rows, small enough to stay in the cache through the taps. The
    same values to the bit (``tests/test_region.py``), without kornia's passes over all the images waiting on
    memory. Elsewhere kornia itself."""
    if not _KORNIA_GAUSSIAN._gaussian_blur2d_cpu_eligible(x):
        return kornia.filters.gaussian_blur2d(x, (k, k), (sigma, sigma), border_type="replicate")
    taps = _gaussian_taps(k, sigma, x.dtype)
    N, C, H, W = x.shape
    out = torch.empty_like(x)
    for i, j, a, b, lo, hi in _blur_bands(N, C, H, W, k // 2, _BAND_FLOATS):
        out[i:j, :, a:b] = _blur_band(x[i:j, :, lo:hi], taps, a, b, lo, hi)
    return out


def quantise_images(images: torch.Tensor, cfg: ColourConfig, dtype: torch.dtype = torch.long) -> torch.Tensor:
    """Histogram cell of every pixel.

    Args:
        images: (..., H, W, 3) uint8 RGB.
        dtype: integer type of the result (any that holds bins³ − 1; the tracker uses int16).
    Returns:
        (..., H, W) in [0, bins³): cell index (c0·bins + c1)·bins + c2 of the (blurred) colour.

    In RGB with a blur on kornia's CPU path (``gaussian_blur``), every step from the uint8 pixels to their cells
    runs band by band (``_blur_bands``): the conversion to float, the blur and the quantisation of a few images
    and rows at a time, in the cache, instead of a pass over all images for each (the same cells to the bit;
    ``tests/test_region.py``).
    """
    lead, (H, W) = images.shape[:-3], images.shape[-3:-1]
    images = images.reshape(-1, H, W, 3)
    N = images.shape[0]
    k = 2 * int(round(2.5 * cfg.blur_sigma)) + 1
    if cfg.blur_sigma > 0 and cfg.space == "rgb" \
            and _KORNIA_GAUSSIAN._gaussian_blur2d_cpu_eligible(torch.empty(N, 3, H, W)):   # (not filled)
        taps = _gaussian_taps(k, cfg.blur_sigma, torch.float32)
        cell = torch.empty((N, H, W), dtype=dtype)
        for i, j, a, b, lo, hi in _blur_bands(N, 3, H, W, k // 2, _QUANTISE_BAND_FLOATS):
            x = images[i:j, lo:hi].permute(0, 3, 1, 2).contiguous().float() / 255.0      # (n, 3, hi − lo, W)
            cell[i:j, a:b] = _cells_of(_blur_band(x, taps, a, b, lo, hi), cfg.bins, dtype)
        return cell.reshape(*lead, H, W)
    # channels first in memory: the blur's padding and the channel arithmetic below are several times slower
    # on the channels-last strides a bare permute leaves (the values are the same)
    x = images.permute(0, 3, 1, 2).contiguous().float() / 255.0                     # (N, 3, H, W)
    if cfg.blur_sigma > 0:
        x = gaussian_blur(x, k, cfg.blur_sigma)
    if cfg.space == "lab":
        lab = kornia.color.rgb_to_lab(x.clamp(0, 1))                                 # L ∈ [0,100], a,b ≈ ±128
        x = torch.stack([lab[:, 0] / 100.0, (lab[:, 1] + 128.0) / 256.0, (lab[:, 2] + 128.0) / 256.0], 1)
    return _cells_of(x, cfg.bins, dtype).reshape(*lead, H, W)


def _cells_of(x: torch.Tensor, bins: int, dtype: torch.dtype) -> torch.Tensor:
    """The cells (N, H, W) of colours x (N, 3, H, W) in [0, 1] (outside: the edge bins)."""
    q = (x * bins).to(dtype).clamp_(0, bins - 1)                                    # (N, 3, H, W)
    return (q[:, 0] * bins + q[:, 1]) * bins + q[:, 2]


def _smooth3d(h: torch.Tensor, bins: int, sigma: float) -> torch.Tensor:
    """Separable Gaussian smoothing of histograms (N, bins³) viewed as (N, bins, bins, bins), replicate border.
    A 3-tap kernel (σ < 0.75, the default 0.5) runs as a weighted sum of shifted copies (4x cheaper than conv3d
    here), a few histograms at a time (``_SMOOTH_FLOATS``: in the cache through the three axes), longer kernels
    as conv3d."""
    if sigma <= 0:
        return h
    r = max(1, int(round(2 * sigma)))
    t = torch.arange(-r, r + 1, dtype=h.dtype)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    if r == 1:
        x = h.reshape(-1, bins, bins, bins)
        k0, k1, k2 = k.tolist()
        out = torch.empty_like(x)
        n = max(1, _SMOOTH_FLOATS // bins ** 3)                                    # histograms at a time
        for a in range(0, x.shape[0], n):
            y = x[a:a + n]
            for axis in (1, 2, 3):
                yp = torch.cat([y.narrow(axis, 0, 1), y, y.narrow(axis, bins - 1, 1)], axis)
                y = (k0 * yp.narrow(axis, 0, bins)).add_(yp.narrow(axis, 1, bins), alpha=k1) \
                    .add_(yp.narrow(axis, 2, bins), alpha=k2)
            out[a:a + n] = y
        return out.reshape(h.shape)
    x = h.reshape(-1, 1, bins, bins, bins)
    for shape in ((-1, 1, 1), (1, -1, 1), (1, 1, -1)):
        pad = [0, 0, 0, 0, 0, 0]
        axis = (shape.index(-1))
        pad[2 * (2 - axis)] = pad[2 * (2 - axis) + 1] = r
        x = F.conv3d(F.pad(x, pad, mode="replicate"), k.reshape(1, 1, *[2 * r + 1 if s == -1 else 1 for s in shape]))
    return x.reshape(h.shape)


def dilate3(mask: torch.Tensor) -> torch.Tensor:
    """3×3 binary dilation of (N, H, W) bool masks (outside the image counts as False), as two separable
    passes of shifted ORs: the same as a 3×3 max filter, several times cheaper than ``max_pool2d`` on floats."""
    p = F.pad(mask, (1, 1, 0, 0))
    rows = p[:, :, :-2] | p[:, :, 1:-1] | p[:, :, 2:]
    p = F.pad(rows, (0, 0, 1, 1))
    return p[:, :-2] | p[:, 1:-1] | p[:, 2:]


def split_pixels(labels: torch.Tensor, n_groups: int, bg_band_px: int) -> torch.Tensor:
    """Which model each pixel feeds: group g (interior of its projection), G (background band) or −1 (none).

    Args:
        labels: (N, H, W) signed integer appearance group of the visible surface, −1 on background (the
            narrowest type that holds G is the cheapest).
    Returns:
        (N, H, W) in {−1, 0..G}, of labels' dtype.
    """
    fg = labels >= 0
    # interior: all 4-neighbours carry the same label (the border pixel mixes two colours; outside the image a
    # pixel's neighbour is itself). Each equality of vertical / horizontal neighbours serves both pixels.
    same = fg.clone()
    eq = labels[:, 1:] == labels[:, :-1]                                             # (N, H-1, W)
    same[:, 1:] &= eq
    same[:, :-1] &= eq
    eq = labels[:, :, 1:] == labels[:, :, :-1]                                       # (N, H, W-1)
    same[:, :, 1:] &= eq
    same[:, :, :-1] &= eq
    out = torch.where(same, labels, torch.full_like(labels, -1))
    # background band: within bg_band_px of the silhouette but outside it (and one pixel off it). The dilation
    # runs on 8×8 blocks (a 2·band+1 max filter at full resolution is far slower), so the band is exact to
    # within one block.
    N, H, W = labels.shape
    blk = 8
    hb, wb = -(-H // blk), -(-W // blk)
    coarse = F.pad(fg, (0, wb * blk - W, 0, hb * blk - H)).reshape(N, hb, blk, wb, blk).any(4).any(2)
    r = -(-bg_band_px // blk)                                                       # (2r + 1)² blocks, separably
    coarse = F.max_pool2d(F.max_pool2d(coarse[:, None].float(), (2 * r + 1, 1), 1, (r, 0)), (1, 2 * r + 1), 1, (0, r))
    near = _blocks_to_pixels(coarse[:, 0] > 0, blk, H, W)
    off = ~dilate3(fg)
    return torch.where(near & off, torch.full_like(labels, n_groups), out)


def nearest_link(links: torch.Tensor, n_links: int, radius_px: int, blk: int = 8) -> torch.Tensor:
    """Nearest body link of every pixel, at block resolution (Chebyshev distance between ``blk``×``blk``
    blocks, ties to the lower link index), −1 farther than ``radius_px`` from every link.

    Args:
        links: (N, H, W) signed integer link id in [0, n_links) of the visible surface, −1 on background.
    Returns:
        (N, H, W) nearest link, of links' dtype (a pixel on a link is its own nearest).
    """
    N, H, W = links.shape
    hb, wb = -(-H // blk), -(-W // blk)
    fgp = (links >= 0).nonzero()                                                   # (M, 3): n, v, u
    occ = torch.zeros(N, n_links, hb * wb, dtype=torch.bool)
    occ[fgp[:, 0], links[fgp[:, 0], fgp[:, 1], fgp[:, 2]].long(), (fgp[:, 1] // blk) * wb + fgp[:, 2] // blk] = True
    occ = occ.reshape(N * n_links, hb, wb)
    big = 1 << 20
    dist = torch.where(occ, 0, big)
    for r in range(1, -(-radius_px // blk) + 1):
        occ = dilate3(occ)
        dist = torch.where(occ & (dist == big), r, dist)
    dist = dist.reshape(N, n_links, hb, wb)
    dmin, near = dist.min(1)                                                       # (N, hb, wb)
    near = torch.where(dmin < big, near, torch.full_like(near, -1)).to(links.dtype)
    return _blocks_to_pixels(near, blk, H, W)


def _blocks_to_pixels(x: torch.Tensor, blk: int, H: int, W: int) -> torch.Tensor:
    """Every pixel of (N, H, W) images given the value of its ``blk``×``blk`` block, x (N, ⌈H/blk⌉, ⌈W/blk⌉)."""
    N, hb, wb = x.shape
    return x[:, :, None, :, None].expand(N, hb, blk, wb, blk).reshape(N, hb * blk, wb * blk)[:, :H, :W]


class ColourModel:
    """Temporally updated colour histograms of B problems × C cameras × (G foreground groups + background).

    Args:
        n_groups: G, appearance groups of the mesh.
        cfg: ``ColourConfig``.
        n_links: L body links for the local background rows (0, or ``cfg.local_bg`` false: none).
    Attributes:
        hist: (B, C, G + 1 + L, bins³) float32 normalised densities (row G = band-wide background, G + 1 + l =
            background near link l), None before ``update``.
    """

    def __init__(self, n_groups: int, cfg: ColourConfig | None = None, n_links: int = 0):
        self.cfg = cfg or ColourConfig()
        self.n_groups = int(n_groups)
        self.n_links = int(n_links) if self.cfg.local_bg else 0
        self.hist: torch.Tensor | None = None
        self._running: torch.Tensor | None = None     # h_t of the recursion, where it differs from ``hist``
        self._first: torch.Tensor | None = None       # the first frame's foreground rows (``first_frame_fg``)

    def bg_row(self, link: torch.Tensor) -> torch.Tensor:
        """Background row for lines of compact link ``link`` (any shape, long): local if the model has them."""
        if self.n_links:
            return self.n_groups + 1 + link
        return torch.full_like(link, self.n_groups)

    @property
    def n_cells(self) -> int:
        return self.cfg.bins ** 3

    def estimate(self, cells: torch.Tensor, labels: torch.Tensor, links: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised, smoothed histograms of the current split, and the pixel count behind each.

        Args:
            cells: (B, C, H, W) integer colour cell of every pixel (``quantise_images``; −1 = unknown, skipped).
            labels: (B, C, H, W) signed integer appearance group of the rendered mesh, −1 on background.
            links: (B, C, H, W) signed integer body link of the rendered mesh, −1 on background (needed with
                local rows).
        Returns:
            hist (B, C, R, bins³) float32 (rows summing to 1), count (B, C, R) float32, R = G + 1 + L.
        """
        B, C, H, W = cells.shape
        G, L, K = self.n_groups, self.n_links, self.n_cells
        R = G + 1 + L
        model = split_pixels(labels.reshape(B * C, H, W), G, self.cfg.bg_band_px).reshape(B, C, H * W)
        cl = cells.reshape(B, C, H * W)
        use = (model >= 0) & (cl >= 0)                                              # cells < 0: not quantised
        unused = B * C * R * K
        itype = index_dtype(unused + 1)                                             # histogram indices
        row = model.to(itype)
        if L:
            if links is None:
                raise ValueError("ColourModel.estimate: links are needed for the local background rows")
            near = nearest_link(links.reshape(B * C, H, W), L, self.cfg.bg_band_px).reshape(B, C, H * W)
            # a band pixel near link l is counted in l's local row, row G (band-wide) then gets the sum of the
            # local rows: one histogram index per pixel
            row = torch.where((model == G) & (near >= 0), near.to(itype) + (G + 1), row)
        # every pixel is counted, the unused ones in one extra bin that is dropped (cheaper than selecting)
        base = torch.arange(0, unused, R * K, dtype=itype).reshape(B, C, 1)
        idx = torch.where(use, base + row * K + cl, unused).reshape(-1)
        counts = torch.bincount(idx, minlength=unused + 1)[:unused].reshape(B * C, R, K)
        if L:
            counts[:, G] += counts[:, G + 1:].sum(1)                                 # integers: exact
        counts = counts.float()
        n = counts.sum(-1)
        h = _smooth3d(counts.reshape(-1, K), self.cfg.bins, self.cfg.smooth_sigma).reshape(B * C, R, K)
        h = h / h.sum(-1, keepdim=True).clamp_min(1e-12)
        if L:                                                                       # shrink towards the band
            n0 = float(self.cfg.local_prior_px)
            nl = n[:, G + 1:, None]
            h[:, G + 1:] = (nl * h[:, G + 1:] + n0 * h[:, G:G + 1]) / (nl + n0)
            n[:, G + 1:] = torch.where(n[:, G:G + 1] > 0, nl[..., 0] + n0, nl[..., 0])
        h = (1 - self.cfg.prior) * h + self.cfg.prior / K
        return h.reshape(B, C, R, K), n.reshape(B, C, R)

    def update(self, cells: torch.Tensor, labels: torch.Tensor, reset: bool = False,
               links: torch.Tensor | None = None) -> None:
        """h ← (1 − α) h + α ĥ per model (α = 1 where ``reset`` or no model yet; models with no pixels in this
        split keep their previous histogram); with ``first_frame_fg`` = β, ``hist``'s foreground rows are then
        (1 − β) h + β h_0 (module docstring). ``links`` as in ``estimate``."""
        h_new, n = self.estimate(cells, labels, links)
        G, beta = self.n_groups, float(self.cfg.first_frame_fg)
        if self.hist is None or reset:
            running = h_new
            self._first = h_new[:, :, :G].clone() if beta > 0 else None
        else:
            alpha = torch.full(n.shape, self.cfg.learn_fg)
            alpha[..., G:] = self.cfg.learn_bg
            alpha = torch.where(n > 0, alpha, torch.zeros_like(alpha))[..., None]
            previous = self.hist if self._running is None else self._running
            running = (1 - alpha) * previous + alpha * h_new
        if self._first is None:
            self.hist, self._running = running, None
            return
        self._running = running
        self.hist = running.clone()
        self.hist[:, :, :G] = (1 - beta) * running[:, :, :G] + beta * self._first

    def posterior(self, cells: torch.Tensor, cam: torch.Tensor, fg_model: torch.Tensor, bg_model: torch.Tensor
                  ) -> torch.Tensor:
        """p_f = h_fg(y) / (h_fg(y) + h_bg(y)) for samples of problem b.

        Args:
            cells: (B, N, S) long colour cells of S samples along each of N lines.
            cam: (N,) long camera of each line.  fg_model, bg_model: (B, N) long model rows (0..G + L).
        Returns:
            (B, N, S) float32 posterior of the foreground model (rows 0..G + L; see ``bg_row``).
        """
        if self.hist is None:
            raise RuntimeError("ColourModel.posterior before the first update")
        B, N, S = cells.shape
        K = self.n_cells
        G1 = self.hist.shape[2]
        flat = self.hist.reshape(-1)
        base = (torch.arange(B)[:, None] * cells.new_tensor(self.hist.shape[1]) + cam[None]) * G1   # (B, N)
        hf = flat[((base + fg_model) * K)[..., None] + cells]
        hb = flat[((base + bg_model) * K)[..., None] + cells]
        return hf / (hf + hb)

    def state_dict(self) -> dict:
        keep = lambda x: None if x is None else x.clone()  # noqa: E731
        return {"hist": keep(self.hist), "running": keep(self._running), "first": keep(self._first)}

    def load_state_dict(self, state: dict) -> None:
        keep = lambda x: None if x is None else x.clone()  # noqa: E731
        self.hist = keep(state["hist"])
        self._running, self._first = keep(state.get("running")), keep(state.get("first"))

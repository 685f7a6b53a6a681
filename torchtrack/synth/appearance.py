"""Appearance of the S4-synth scene: procedural textured backgrounds, clothing colours, image noise, and the
clothing-like surface displacement of the rendered subject (benchmark.md, "Appearance", "Model mismatch")."""

from __future__ import annotations

import numpy as np
import torch


def value_noise(h: int, w: int, octaves: int, rng: np.random.Generator, base_cells: int = 3) -> np.ndarray:
    """Multi-octave value noise in [0, 1], shape (h, w): bilinear upsampling of random grids, amplitude halving
    per octave (a plain fractal texture; no external noise library)."""
    out = np.zeros((h, w))
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = base_cells * 2**o
        gh, gw = cells + 1, int(np.ceil(cells * w / h)) + 1
        grid = rng.random((gh, gw))
        ys = np.linspace(0, cells, h)
        xs = np.linspace(0, cells * w / h, w)
        y0 = np.floor(ys).astype(int).clip(0, gh - 2)
        x0 = np.floor(xs).astype(int).clip(0, gw - 2)
        fy = (ys - y0)[:, None]
        fx = (xs - x0)[None, :]
        fy, fx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)  # smoothstep
        g00 = grid[y0][:, x0]
        g01 = grid[y0][:, x0 + 1]
        g10 = grid[y0 + 1][:, x0]
        g11 = grid[y0 + 1][:, x0 + 1]
        out += amp * ((g00 * (1 - fx) + g01 * fx) * (1 - fy) + (g10 * (1 - fx) + g11 * fx) * fy)
        total += amp
        amp *= 0.5
    return out / total


def make_background(h: int, w: int, palette: np.ndarray, weights: np.ndarray, octaves: int, floor_rows: float,
                    rng: np.random.Generator) -> np.ndarray:
    """A textured background image (h, w, 3) uint8.

    The image is split into soft regions by competing noise fields; each region takes one palette colour
    (chosen with probability ``weights``) modulated by fine texture. The lower ``floor_rows`` of the image get
    a floor-like tiled pattern of the same palette, so that the subject's feet stand on texture too.
    """
    k = len(palette)
    n_regions = 14
    fields = np.stack([value_noise(h, w, 3, rng, base_cells=2) for _ in range(n_regions)])
    region = fields.argmax(0)
    colour_of_region = rng.choice(k, size=n_regions, p=weights / weights.sum())
    img = palette[colour_of_region[region]]
    detail = value_noise(h, w, octaves, rng, base_cells=6)[..., None]
    img = img * (0.75 + 0.5 * detail)
    fr = int(round(floor_rows * h))
    if fr > 0:
        yy, xx = np.mgrid[0:fr, 0:w]
        # perspective-like tiles: rows get wider towards the bottom of the image
        depth = (yy + 8.0) / (fr + 8.0)
        tile = ((np.floor(xx / (18 + 50 * depth)) + np.floor(np.sqrt(yy + 1) * 1.6)) % 2)[..., None]
        c0, c1 = palette[rng.choice(k, p=weights / weights.sum())], palette[rng.choice(k, p=weights / weights.sum())]
        floor = np.where(tile > 0, c0, c1) * (0.8 + 0.3 * value_noise(fr, w, octaves, rng, base_cells=8)[..., None])
        img[h - fr:] = floor
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


def subject_colors(vertex_group: torch.Tensor, group_names: list[str], colors: dict[str, list[float]],
                   texture_amp: float, vertices_local: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """Per-vertex RGB in [0, 1], (V, 3): the group's clothing colour with a smooth texture-like variation."""
    base = torch.tensor([colors[g] for g in group_names], dtype=torch.float32)[vertex_group]
    # smooth variation: a few random plane waves over the link-local vertex coordinates
    k = torch.from_numpy(rng.normal(size=(6, 3)) * 25.0).float()
    ph = torch.from_numpy(rng.uniform(0, 2 * np.pi, 6)).float()
    var = torch.sin(vertices_local.float() @ k.T + ph).mean(-1, keepdim=True)
    return (base * (1 + texture_amp * 2 * var)).clamp(0, 1)


def cloth_displacement(vertices_local: torch.Tensor, vertex_link: torch.Tensor, lo_m: float, hi_m: float,
                       freq: float, rng: np.random.Generator) -> torch.Tensor:
    """A smooth, clothing-like outward displacement per vertex (V,), in metres, within [lo_m, hi_m].

    Sum of random plane waves over link-local coordinates (a different phase per link), mapped to the range.
    Applied along the vertex normal it inflates the subject like loose clothing — part of the model mismatch.
    """
    n_waves = 8
    k = torch.from_numpy(rng.normal(size=(n_waves, 3)) * 2 * np.pi * freq).float()
    phase = torch.from_numpy(rng.uniform(0, 2 * np.pi, size=(int(vertex_link.max()) + 1, n_waves))).float()
    s = torch.sin(vertices_local.float() @ k.T + phase[vertex_link]).mean(-1)
    s = (s - s.min()) / (s.max() - s.min()).clamp_min(1e-9)
    return lo_m + (hi_m - lo_m) * s


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted vertex normals, (..., V, 3) for vertices (..., V, 3) and faces (F, 3)."""
    v0, v1, v2 = (vertices[..., faces[:, i], :] for i in range(3))
    fn = torch.cross(v1 - v0, v2 - v0, dim=-1)
    n = torch.zeros_like(vertices)
    for i in range(3):
        n.index_add_(-2, faces[:, i], fn)
    return torch.nn.functional.normalize(n, dim=-1)


def add_noise(img: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """I.i.d. Gaussian noise of std ``sigma`` on 0-255 intensities, clipped, uint8 (benchmark.md noise variant)."""
    if sigma <= 0:
        return img
    return np.clip(img.astype(np.float32) + rng.normal(0, sigma, img.shape).astype(np.float32), 0, 255).round().astype(np.uint8)

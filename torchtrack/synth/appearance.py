"""Appearance of the S4-synth scene: the procedural textured room behind the subject, clothing colours, image noise, and the
clothing-like surface displacement of the rendered subject (docs/benchmark.md §2: "Room", "Subject and model
mismatch", "Noise variant")."""

from __future__ import annotations

import numpy as np
import torch


class LatticeNoise:
    """Seeded multi-octave value noise evaluated at arbitrary 2D coordinates (metres), values in [0, 1]."""

    def __init__(self, rng: np.random.Generator, size: int = 256):
        self.table = rng.random((size, size))
        self.size = size

    def __call__(self, x: np.ndarray, y: np.ndarray, freq: float, octaves: int = 1) -> np.ndarray:
        out, amp, total = np.zeros_like(x, dtype=np.float64), 1.0, 0.0
        for o in range(octaves):
            f = freq * 2**o
            xs, ys = x * f + 17.3 * o, y * f + 5.1 * o
            x0, y0 = np.floor(xs), np.floor(ys)
            fx, fy = xs - x0, ys - y0
            fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
            i0, j0 = x0.astype(np.int64) % self.size, y0.astype(np.int64) % self.size
            i1, j1 = (i0 + 1) % self.size, (j0 + 1) % self.size
            t = self.table
            out += amp * ((t[j0, i0] * (1 - fx) + t[j0, i1] * fx) * (1 - fy) + (t[j1, i0] * (1 - fx) + t[j1, i1] * fx) * fy)
            total += amp
            amp *= 0.5
        return out / total


def _region_colours(noise_fields: list, palette: np.ndarray, choice: np.ndarray, x: np.ndarray, y: np.ndarray,
                    freq: float) -> np.ndarray:
    """Soft regions (argmax of competing noise fields) each painted with one palette colour, (..., 3)."""
    region = np.stack([f(x, y, freq, 2) for f in noise_fields]).argmax(0)
    return palette[choice[region]]


def make_room_background(camera, palette: np.ndarray, weights: np.ndarray, octaves: int, room: tuple[float, float],
                         rng: np.random.Generator, stride: int = 1) -> np.ndarray:
    """The empty capture room seen by ``camera``: a tiled, textured floor (z = 0) and textured walls of a box
    room (half-sizes ``room`` in x and y), ray-cast per pixel, (H, W, 3) uint8.

    Colours come from ``palette`` (chosen with probability ``weights``); the same seeded room is seen
    consistently by every camera when they share ``rng`` state at the call (pass a fresh generator per scene).
    ``stride`` > 1 ray-casts only every stride-th pixel in each direction (the same room, the same pixel values
    at those pixels; an (ceil(H / stride), ceil(W / stride), 3) image): a cheap sample of the room's colours.
    """
    grid = camera.pixel_grid(dtype=torch.float64)[::stride, ::stride]
    H, W = grid.shape[:2]
    uv = grid.reshape(-1, 2)
    origin, d = camera.pixel_rays(uv)
    o, d = origin.numpy(), d.numpy()
    hx, hy = room
    # distance to the floor and to each wall along the ray
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d[:, 2] < -1e-9, -o[2] / d[:, 2], np.inf)
        tx = np.where(d[:, 0] > 0, (hx - o[0]) / d[:, 0], np.where(d[:, 0] < 0, (-hx - o[0]) / d[:, 0], np.inf))
        ty = np.where(d[:, 1] > 0, (hy - o[1]) / d[:, 1], np.where(d[:, 1] < 0, (-hy - o[1]) / d[:, 1], np.inf))
    t_wall = np.minimum(tx, ty)
    floor = t_floor < t_wall
    t = np.where(floor, t_floor, t_wall)
    p = o[None] + t[:, None] * d
    k = len(palette)
    p_norm = weights / weights.sum()
    fields = [LatticeNoise(rng) for _ in range(10)]
    detail = LatticeNoise(rng)
    choice_wall = rng.choice(k, size=len(fields), p=p_norm)
    c_tiles = palette[rng.choice(k, size=2, p=p_norm, replace=False)]
    img = np.zeros((H * W, 3))
    # walls: coordinate along the wall (perimeter) and height
    wx = np.where(tx <= ty, p[:, 1] + 3 * np.sign(p[:, 0]) * hy, p[:, 0] + 7 * np.sign(p[:, 1]) * hx)
    wz = p[:, 2]
    wall_col = _region_colours(fields, palette, choice_wall, wx, wz, 0.45)
    img[~floor] = wall_col[~floor] * (0.75 + 0.5 * detail(wx, wz, 3.0, octaves)[~floor, None])
    # floor: 0.5 m tiles of two palette colours with a fine texture
    tile = ((np.floor(p[:, 0] / 0.5) + np.floor(p[:, 1] / 0.5)) % 2)[:, None]
    floor_col = np.where(tile > 0, c_tiles[0], c_tiles[1]) * (0.8 + 0.35 * detail(p[:, 0], p[:, 1], 2.0, octaves)[:, None])
    img[floor] = floor_col[floor]
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8).reshape(H, W, 3)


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


def add_noise(img: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """I.i.d. Gaussian noise of std ``sigma`` on 0-255 intensities, clipped, uint8 (docs/benchmark.md §2, noise
    variant)."""
    if sigma <= 0:
        return img
    return np.clip(img.astype(np.float32) + rng.normal(0, sigma, img.shape).astype(np.float32), 0, 255).round().astype(np.uint8)

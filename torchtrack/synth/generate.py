"""Generate an S4-synth data set (benchmark.md): render the mismatched subject driven by the S4 motion from
four calibrated cameras over textured backgrounds, and write images, calibration, ground truth, the
first-frame pose and the scene description (with its measured difficulty figures)."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from torchtrack.camera import Camera, look_at, save_cameras
from torchtrack.core import InputError, atomic_dir, atomic_save_npz, atomic_write_json
from torchtrack.data import save_init_pose, write_frame_png
from torchtrack.render import Renderer
from torchtrack.rig import Rig
from torchtrack.synth import appearance as app
from torchtrack.synth import metrics
from torchtrack.synth.sequence import build_s4_motion, parse_segments


@dataclass
class Subject:
    """The rendered subject: a rig with perturbed proportions, its mesh inflated by clothing, colours."""

    rig: Rig
    displacement: torch.Tensor  # (V,) metres along the vertex normal
    colors: torch.Tensor  # (V, 3) in [0, 1]
    scales: dict[str, float]

    def surface(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World vertices (V, 3) and normals (V, 3) of the clothed subject at one pose (P,)."""
        v = self.rig.mesh_vertices(pose)
        n = self.rig.mesh_normals(pose)
        return v + self.displacement[:, None] * n, n


SCALED_LINKS = ["right_hip", "right_knee", "left_hip", "left_knee", "right_shoulder", "right_elbow",
                "left_shoulder", "left_elbow", "chest", "neck", "root"]


def make_subject(nominal: Rig, cfg: dict, rng: np.random.Generator) -> Subject:
    """The model mismatch of benchmark.md: limb proportions within ±proportion_pct and a 1–2 cm clothing
    displacement. Left and right limbs are scaled independently, as a real actor's differ from a scan."""
    pct = cfg["mismatch"]["proportion_pct"] / 100.0
    scales = {name: float(1.0 + rng.uniform(-pct, pct)) for name in SCALED_LINKS}
    rig = nominal.with_proportions(scales)
    mesh = rig.mesh
    lo, hi = (x / 1000.0 for x in cfg["mismatch"]["cloth_mm"])
    disp = app.cloth_displacement(mesh.vertices, mesh.vertex_link, lo, hi, cfg["mismatch"]["cloth_freq"], rng)
    colors = app.subject_colors(mesh.vertex_group, mesh.group_names, cfg["appearance"],
                                cfg["appearance"]["texture_amp"], mesh.vertices, rng)
    return Subject(rig=rig, displacement=disp, colors=colors, scales=scales)


def make_cameras(cfg: dict, rng: np.random.Generator) -> list[Camera]:
    """Cameras at the corners of the capture volume, about 2-2.5 m high, looking at its centre (benchmark.md)."""
    c = cfg["cameras"]
    n = int(c["count"])
    if n < 1:
        raise InputError("config", "cameras.count", "must be at least 1")
    W, H, f = int(c["width"]), int(c["height"]), float(c["focal_px"])
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    heights = list(c["height_m"])
    target = torch.tensor(c["target"], dtype=torch.float64)
    cams = []
    for i in range(n):
        ang = np.pi / 4 + 2 * np.pi * i / n  # corners for n = 4, evenly around for other counts
        eye = torch.tensor([c["corner_x"] * np.sqrt(2) * np.cos(ang), c["corner_y"] * np.sqrt(2) * np.sin(ang),
                            heights[i % len(heights)]], dtype=torch.float64)
        tgt = target + torch.from_numpy(rng.normal(0.0, c["target_jitter_m"], 3))
        cams.append(look_at(eye, tgt, up=(0.0, 0.0, 1.0), K=K, width=W, height=H, name=f"C{i + 1}"))
    return cams


def make_backgrounds(cfg: dict, cams: list[Camera], rng: np.random.Generator) -> np.ndarray:
    """One textured background per camera, (C, H, W, 3) uint8, whose palette mixes the clothing colours."""
    b, a = cfg["background"], cfg["appearance"]
    scene = np.asarray(b["palette"], dtype=np.float64)
    cloth = np.asarray([a["shirt"], a["trousers"], a["skin"], a["shoes"]], dtype=np.float64)
    share = float(b["clothing_share"])
    palette = np.concatenate([scene, cloth])
    weights = np.concatenate([np.full(len(scene), (1 - share) / len(scene)), np.full(len(cloth), share / len(cloth))])
    room = (float(b["room_half_x"]), float(b["room_half_y"]))
    room_seed = int(rng.integers(2**31))  # one room, seen consistently by every camera
    return np.stack([app.make_room_background(c, palette, weights, int(b["octaves"]), room,
                                              np.random.default_rng(room_seed)) for c in cams])


def synthesize(out: str | Path, cfg: dict, progress: bool = True, overwrite: bool = False) -> dict:
    """Write an S4-synth data set to ``out`` (atomically: a temporary folder renamed at the end).

    Returns the scene description that is also written to ``scene.json``.
    """
    out = Path(out)
    seed = int(cfg["seed"])
    rng = np.random.default_rng(seed)
    segments = parse_segments(cfg["segments"])
    nominal = Rig.load()
    subject = make_subject(nominal, cfg, rng)
    motion, labels = build_s4_motion(cfg, subject.rig, np.random.default_rng(seed + 1))
    cams = make_cameras(cfg, rng)
    backgrounds = make_backgrounds(cfg, cams, rng)
    sigma = float(cfg["noise"]["sigma"])
    T = motion.pose.shape[0]
    pose = motion.pose.to(torch.float32)
    markers = subject.rig.markers(pose)  # (T, 15, 3): the true body of the rendered subject

    renderer = Renderer(cams[0].width, cams[0].height)
    faces = subject.rig.mesh.faces
    every = max(1, int(cfg["checks"]["measure_every"]))
    bins = 16
    h_fg = torch.zeros(len(cams), bins**3, dtype=torch.float64)
    h_bg = torch.zeros_like(h_fg)
    spans, occl = [], []
    centers = torch.stack([c.center for c in cams]).float()
    with atomic_dir(out, overwrite=overwrite) as tmp, ThreadPoolExecutor(max_workers=2) as pool:
        for cam in cams:
            (tmp / "images" / cam.name).mkdir(parents=True)
        pending = []
        for t in tqdm(range(T), desc="synth", unit="frame", disable=not progress):
            verts, normals = subject.surface(pose[t])
            outputs = ("rgb", "mask", "depth") if t % every == 0 else ("rgb",)
            r = renderer.render(verts, faces, cams, colors=subject.colors, normals=normals,
                                background=torch.from_numpy(backgrounds), outputs=outputs)
            rgb = r["rgb"].numpy()
            if t % every == 0:
                _measure(r, rgb, verts, normals, cams, centers, h_fg, h_bg, spans, occl, bins)
            for ci, cam in enumerate(cams):
                img = app.add_noise(rgb[ci], sigma, np.random.default_rng([seed, t, ci]))
                pending.append(pool.submit(write_frame_png, tmp / "images" / cam.name / f"{t:06d}.png", img))
            if len(pending) > 64:
                for p in pending:
                    p.result()
                pending = []
        for p in pending:
            p.result()

        save_cameras(tmp / "cameras.json", cams, float(cfg["fps"]))
        atomic_save_npz(tmp / "groundtruth.npz", markers=markers.numpy(), marker_names=np.array(nominal.marker_names),
                        pose=motion.pose.numpy(), param_names=np.array(nominal.param_names),
                        labels=np.array(labels), fps=np.float64(cfg["fps"]))
        save_init_pose(tmp / "init_pose.json", motion.pose[0], nominal.param_names)
        bc = [metrics.bhattacharyya(h_fg[i], h_bg[i]) for i in range(len(cams))]
        occl_t = torch.stack(occl)  # (frames measured, C)
        difficulty = {
            "bhattacharyya_rgb16": dict(zip([c.name for c in cams], bc)),
            "height_span_median": float(torch.stack(spans).median()),
            "height_span_range": [float(torch.stack(spans).min()), float(torch.stack(spans).max())],
            "selfocclusion_max_over_cameras_min_over_frames": float(occl_t.max(1).values.min()),
            "selfocclusion_mean": float(occl_t.mean()),
            "measured_every_k_frames": every,
        }
        scene = {"config": cfg, "seed": seed, "n_frames": T, "segments": segments,
                 "subject_scales": subject.scales, "difficulty": difficulty,
                 "label_counts": {k: int((np.array(labels) == k).sum()) for k in sorted(set(labels))}}
        _check_difficulty(cfg, difficulty)
        atomic_write_json(tmp / "scene.json", scene)
    return scene


def _measure(r, rgb, verts, normals, cams, centers, h_fg, h_bg, spans, occl, bins):
    mask = r["mask"]
    for ci in range(len(cams)):
        px = torch.from_numpy(rgb[ci]).reshape(-1, 3)
        m = mask[ci].reshape(-1)
        h_fg[ci] += metrics.rgb_histogram(px[m], bins)
        h_bg[ci] += metrics.rgb_histogram(px[~m], bins)
    spans.append(metrics.height_span(mask))
    uv, depth = zip(*(c.project(verts.double()) for c in cams))
    uv, depth = torch.stack(uv).float(), torch.stack(depth).float()
    view = torch.nn.functional.normalize(verts.unsqueeze(0) - centers[:, None], dim=-1)
    occl.append(metrics.self_occlusion(uv, depth, normals, view, r["depth"]))


def _check_difficulty(cfg: dict, d: dict) -> None:
    ck = cfg["checks"]
    lo, hi = ck["bhattacharyya"]
    bad = [f"{k}={v:.3f}" for k, v in d["bhattacharyya_rgb16"].items() if not lo <= v <= hi]
    if bad:
        raise InputError("config", "background.clothing_share",
                         f"colour overlap outside the pinned range [{lo}, {hi}]: {', '.join(bad)}")
    lo, hi = ck["height_span"]
    if not lo <= d["height_span_median"] <= hi:
        raise InputError("config", "cameras.focal_px",
                         f"median subject height span {d['height_span_median']:.2f} outside [{lo}, {hi}]")
    if d["selfocclusion_max_over_cameras_min_over_frames"] < ck["min_selfocclusion"]:
        raise InputError("config", "cameras", "some frame has no camera with the subject partly self-occluded")


def load_scene(dir: str | Path) -> dict:
    return json.loads((Path(dir) / "scene.json").read_text())

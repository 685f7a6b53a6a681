"""Generate an S4-synth data set (docs/benchmark.md): render the mismatched subject driven by the S4 motion from
four calibrated cameras over textured backgrounds, and write images, calibration, ground truth, the
first-frame pose and the scene description (with its difficulty figures: planned before rendering so that they
lie in docs/benchmark.md §4's ranges, ``plan_scene``, and measured after it)."""

from __future__ import annotations

import copy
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
        """World vertices (..., V, 3) and normals (..., V, 3) of the clothed subject at poses (..., P)."""
        v = self.rig.mesh_vertices(pose)
        n = self.rig.mesh_normals(pose)
        return v + self.displacement[:, None] * n, n


SCALED_LINKS = ["right_hip", "right_knee", "left_hip", "left_knee", "right_shoulder", "right_elbow",
                "left_shoulder", "left_elbow", "chest", "neck", "root"]


def make_subject(nominal: Rig, cfg: dict, rng: np.random.Generator) -> Subject:
    """The model mismatch of docs/benchmark.md §2: limb proportions within ±proportion_pct and a 1–2 cm clothing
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
    """Cameras at the corners of the capture volume, about 2-2.5 m high, looking at its centre (docs/benchmark.md
    §2)."""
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


def make_backgrounds(cfg: dict, cams: list[Camera], room_seed: int, stride: int = 1) -> np.ndarray:
    """One textured background per camera, (C, H, W, 3) uint8, whose palette mixes the clothing colours: the
    room drawn from ``room_seed`` (one room, seen consistently by every camera). ``stride`` > 1: only every
    stride-th pixel in each direction (a cheap sample of the room's colours, for the pre-render plan)."""
    b, a = cfg["background"], cfg["appearance"]
    scene = np.asarray(b["palette"], dtype=np.float64)
    cloth = np.asarray([a["shirt"], a["trousers"], a["skin"], a["shoes"]], dtype=np.float64)
    share = float(b["clothing_share"])
    palette = np.concatenate([scene, cloth])
    weights = np.concatenate([np.full(len(scene), (1 - share) / len(scene)), np.full(len(cloth), share / len(cloth))])
    room = (float(b["room_half_x"]), float(b["room_half_y"]))
    return np.stack([app.make_room_background(c, palette, weights, int(b["octaves"]), room,
                                              np.random.default_rng(room_seed), stride) for c in cams])


# The layout that docs/benchmark.md fixes and whose difficulty ranges synth meets by construction: 4 cameras and the
# full 1257-frame sequence. Other layouts (other camera counts, other segments) record and warn.
BENCHMARK_SEGMENTS = "walk:400,walk2jog:30,jog:370,balance:457"
BENCHMARK_CAMERAS = 4
PLAN_FRAMES = 32      # measured frames (evenly spread) of the subject-only pass that predicts the colour overlap
PLAN_STRIDE = 4       # the candidate rooms are ray-cast at every 4th pixel in each direction at 656×490 (finer below)


def is_benchmark_layout(cfg: dict) -> bool:
    """Whether ``cfg`` asks for the benchmark's layout (4 cameras, the full sequence of docs/benchmark.md §3)."""
    return (int(cfg["cameras"]["count"]) == BENCHMARK_CAMERAS
            and parse_segments(cfg["segments"]) == parse_segments(BENCHMARK_SEGMENTS))


def room_draws(room_seed: int, n: int) -> list[int]:
    """The seeded sequence of candidate rooms of a scene: the seed's own draw first (so a seed whose first room
    meets the ranges keeps it), then rooms derived from it deterministically."""
    return [int(room_seed)] + [int(np.random.default_rng([int(room_seed), k]).integers(2**31)) for k in range(1, n)]


def with_focal(cams: list[Camera], focal_px: float) -> list[Camera]:
    """The same cameras (pose, image size, principal point) with another focal length in pixels."""
    out = []
    for c in cams:
        K = c._K64.clone()  # the float64 calibration, so that only the focal length changes
        K[0, 0] = K[1, 1] = float(focal_px)
        out.append(Camera(c.name, K, c._R64, c._t64, c.width, c.height))
    return out


def _median(x: torch.Tensor) -> float:
    return float(x.median())  # torch's median (the lower middle), as the post-render measurement takes it


def plan_scene(cfg: dict, subject: Subject, cams: list[Camera], room_seed: int, renderer: Renderer,
               pose: torch.Tensor, enforce: bool) -> tuple[list[Camera], int, dict, list[str]]:
    """Choose the free parameters of a scene so that its difficulty figures lie in the [checks] ranges, before
    any frame of the data set is rendered (docs/benchmark.md §4 pins colour overlap, subject height, self-occlusion).

    ``pose`` (T, P) is the sequence the figures are planned on (the benchmark's), measured at every
    ``checks.measure_every``-th frame as the post-render measurement does.

    - Subject height: the clothed subject's vertices at those frames are projected into the cameras
      (``metrics.projected_height_spans``); if the median span lies outside the height range shrunk by
      ``checks.prediction_margin``, the focal length (which docs/benchmark.md leaves free) is scaled to bring it to
      the nearest end of that shrunk range; otherwise the cameras are kept as drawn.
    - Colour overlap: the subject's colour histograms come from a subject-only pass of the renderer at
      ``PLAN_FRAMES`` of those frames (no background, nothing written; it also gives the self-occlusion at those
      frames); the room's from each candidate room (``room_draws``: the seed's own room first) ray-cast at every
      ``PLAN_STRIDE``-th pixel (656×490; every pixel at 164×123), each weighted by how often the subject leaves
      it uncovered. The first
      candidate whose predicted overlap lies in the shrunk range in every camera is taken.

    Returns (cameras, room seed, the plan record for scene.json, warnings). Where no candidate (or no focal
    length) meets a range: with ``enforce`` (the benchmark's layout) an InputError before rendering; without,
    the seed's own room and the drawn cameras, and a warning.
    """
    ck = cfg["checks"]
    margin = float(ck.get("prediction_margin", 0.01))
    every = max(1, int(ck["measure_every"]))
    frames = list(range(0, pose.shape[0], every))
    warnings: list[str] = []
    focal0 = float(cams[0].K[0, 0])

    def refuse_or_warn(field: str, msg: str) -> None:
        if enforce:
            raise InputError("config", field, msg + " (checked before rendering; nothing was written)")
        warnings.append(msg)

    # subject height: project the rig at the sequence's poses
    verts = torch.cat([subject.surface(pose[frames[i:i + 64]])[0] for i in range(0, len(frames), 64)])
    lo, hi = (float(x) for x in ck["height_span"])
    want = (lo + margin, hi - margin) if hi - lo > 2 * margin else ((lo + hi) / 2,) * 2
    planned = cams
    median = _median(metrics.projected_height_spans(verts, planned))
    median0, focal = median, focal0
    if not want[0] <= median <= want[1]:
        for _ in range(6):  # the span scales with the focal length until the subject leaves the image
            if median <= 0:
                break
            focal *= min(max(median, want[0]), want[1]) / median
            planned = with_focal(cams, focal)
            median = _median(metrics.projected_height_spans(verts, planned))
            if want[0] <= median <= want[1]:
                break
        if not want[0] <= median <= want[1]:
            refuse_or_warn("cameras.focal_px", f"no focal length brings the median subject height span "
                                               f"(predicted {median0:.3f}) into [{lo}, {hi}]")
            planned, focal, median = cams, focal0, median0
    cams = planned

    # colour overlap: the subject's colours from a subject-only pass, the room's from each candidate room
    bins = 16
    sample = [frames[i] for i in np.unique(np.linspace(0, len(frames) - 1, min(PLAN_FRAMES, len(frames))).round()
                                           .astype(int))]
    h_fg = torch.zeros(len(cams), bins**3, dtype=torch.float64)
    cover = torch.zeros(len(cams), cams[0].height, cams[0].width, dtype=torch.float64)
    occl = []
    centers = torch.stack([c.center for c in cams]).float()
    sv, sn = subject.surface(pose[sample])
    for v, n in zip(sv, sn):
        r = renderer.render(v, subject.rig.mesh.faces, cams, colors=subject.colors, normals=n,
                            outputs=("rgb", "mask", "depth"))
        _measure_subject(r, r["rgb"].numpy(), v, n, cams, centers, h_fg, occl, bins)
        cover += r["mask"].double()
    stride = max(1, min(PLAN_STRIDE, cams[0].width // 164))  # about 164×123 samples of each room per camera
    uncovered = (1 - cover / len(sample))[:, ::stride, ::stride].reshape(len(cams), -1)
    lo_bc, hi_bc = (float(x) for x in ck["bhattacharyya"])
    want_bc = (lo_bc + margin, hi_bc - margin) if hi_bc - lo_bc > 2 * margin else ((lo_bc + hi_bc) / 2,) * 2
    n_draws = max(1, int(ck.get("room_draws", 64)))
    candidates = room_draws(room_seed, n_draws)
    chosen, tried = None, []
    for k, rs in enumerate(candidates):
        bg = make_backgrounds(cfg, cams, rs, stride).reshape(len(cams), -1, 3)
        bc = [metrics.bhattacharyya(h_fg[i], metrics.weighted_rgb_histogram(torch.from_numpy(bg[i]), uncovered[i],
                                                                             bins)) for i in range(len(cams))]
        tried.append(bc)
        if all(want_bc[0] <= x <= want_bc[1] for x in bc):
            chosen = k
            break
    if chosen is None:
        refuse_or_warn("background.clothing_share",
                       f"none of the seed's {n_draws} candidate rooms has a predicted colour overlap in "
                       f"[{want_bc[0]:.2f}, {want_bc[1]:.2f}] (the range [{lo_bc}, {hi_bc}] less the prediction "
                       f"margin) in every camera; the seed's own room predicts "
                       + ", ".join(f"{c.name} {x:.2f}" for c, x in zip(cams, tried[0])))
        chosen = 0
    occl_t = torch.stack(occl)
    predicted = {
        "bhattacharyya_rgb16": {c.name: x for c, x in zip(cams, tried[chosen])},
        "height_span_median": median,
        "selfocclusion_max_over_cameras_min_over_frames": float(occl_t.max(1).values.min()),
        "frames_projected": len(frames),
        "frames_rendered_subject_only": len(sample),
        "room_pixel_stride": stride,
    }
    if predicted["selfocclusion_max_over_cameras_min_over_frames"] < float(ck["min_selfocclusion"]):
        # at the sampled frames already: the measurement (over more frames) can only be lower
        refuse_or_warn("cameras", "some frame has no camera with the subject partly self-occluded "
                                  f"(predicted at {len(sample)} frames)")
    record = {
        "enforced": enforce,
        "room_draw": chosen,
        "room_seed": candidates[chosen],
        "room_draws_tried": len(tried),
        "candidates": [{"room_seed": rs, "bhattacharyya_rgb16": [round(x, 4) for x in bc]}
                       for rs, bc in zip(candidates, tried)],   # the predicted overlap of each room tried
        "focal_px": float(cams[0].K[0, 0]),
        "focal_px_config": focal0,
        "height_span_median_at_config_focal": median0,
        "prediction_margin": margin,
        "predicted": predicted,
    }
    return cams, candidates[chosen], record, warnings


@dataclass
class PreparedScene:
    """Everything of a data set but its images: drawn from the seed and planned (``prepare_scene``)."""

    seed: int
    segments: list[tuple[str, int]]
    nominal: Rig
    subject: Subject
    motion: object  # torchtrack.motion.Motion
    labels: list[str]
    cameras: list[Camera]
    room_seed: int
    renderer: Renderer
    benchmark: bool
    plan: dict
    warnings: list[str]


_PLANS: dict[tuple, tuple] = {}  # prepare_scene's plans of this process, by config


def prepare_scene(cfg: dict) -> PreparedScene:
    """Draw the scene of ``cfg["seed"]`` (subject, motion, cameras, the seed's own room) and plan its free
    parameters (``plan_scene``) without rendering the data set: a few seconds. With the benchmark's 4 cameras
    the plan is made on the benchmark's sequence, whatever the segments (a shorter set of a seed shows the room
    and cameras of that seed's benchmark); other camera counts keep the seed's own room and the configured
    focal length, unplanned. An InputError here (the benchmark's layout only) means no choice meets a range."""
    seed = int(cfg["seed"])
    rng = np.random.default_rng(seed)
    segments = parse_segments(cfg["segments"])
    nominal = Rig.load()
    subject = make_subject(nominal, cfg, rng)
    motion, labels = build_s4_motion(cfg, subject.rig, np.random.default_rng(seed + 1))
    cams = make_cameras(cfg, rng)
    room_seed = int(rng.integers(2**31))  # the seed's own room (the first candidate of plan_scene)
    renderer = Renderer(cams[0].width, cams[0].height)
    benchmark = is_benchmark_layout(cfg)
    if len(cams) == BENCHMARK_CAMERAS:
        # the plan depends on everything but the segments and the image noise: kept for the process's later
        # sets of the same scene (shorter sets of a seed in scripts and tests)
        key = (benchmark, json.dumps({k: v for k, v in cfg.items() if k not in ("segments", "noise")},
                                     sort_keys=True, default=str))
        if key not in _PLANS:
            plan_pose = motion.pose if benchmark else build_s4_motion(
                {**cfg, "segments": BENCHMARK_SEGMENTS}, subject.rig, np.random.default_rng(seed + 1))[0].pose
            planned = plan_scene(cfg, subject, cams, room_seed, renderer, plan_pose.to(torch.float32),
                                 enforce=benchmark)
            planned[2]["layout"] = "benchmark" if benchmark else ("benchmark cameras, other segments: planned on "
                                                                  "the seed's benchmark sequence, ranges not enforced")
            if len(_PLANS) >= 16:
                _PLANS.pop(next(iter(_PLANS)))
            _PLANS[key] = planned
        cams, room_seed, plan, warnings = copy.deepcopy(_PLANS[key])
    else:
        plan = {"layout": f"{len(cams)} cameras, not the benchmark's {BENCHMARK_CAMERAS}: the seed's own room and "
                          "the configured focal length, ranges not enforced",
                "enforced": False, "room_draw": 0, "room_seed": room_seed, "focal_px": float(cams[0].K[0, 0]),
                "predicted": None}
        warnings = []
    return PreparedScene(seed=seed, segments=segments, nominal=nominal, subject=subject, motion=motion,
                         labels=labels, cameras=cams, room_seed=room_seed, renderer=renderer, benchmark=benchmark,
                         plan=plan, warnings=warnings)


def synthesize(out: str | Path, cfg: dict, progress: bool = True, overwrite: bool = False) -> dict:
    """Write an S4-synth data set to ``out`` (atomically: a temporary folder renamed at the end).

    The difficulty figures of docs/benchmark.md §4 are met by construction: ``prepare_scene`` plans the room and the
    focal length before any frame is rendered (and refuses then, on the benchmark's layout only, a config for
    which no choice meets the ranges). After rendering the figures are measured and recorded in scene.json
    ("difficulty", beside the plan's "predicted"); one outside its range is a warning (``scene["warnings"]``),
    never a refusal.

    Returns the scene description that is also written to ``scene.json``.
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: already exists (pass overwrite to replace it)")
    sc = prepare_scene(cfg)
    seed, subject, motion, labels, cams, renderer = sc.seed, sc.subject, sc.motion, sc.labels, sc.cameras, sc.renderer
    segments, nominal, plan, warnings, benchmark = sc.segments, sc.nominal, sc.plan, list(sc.warnings), sc.benchmark
    backgrounds = make_backgrounds(cfg, cams, sc.room_seed)
    sigma = float(cfg["noise"]["sigma"])
    T = motion.pose.shape[0]
    pose = motion.pose.to(torch.float32)
    markers = subject.rig.markers(pose)  # (T, 15, 3): the true body of the rendered subject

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
            "height_span_median": _median(torch.stack(spans)),
            "height_span_range": [float(torch.stack(spans).min()), float(torch.stack(spans).max())],
            "selfocclusion_max_over_cameras_min_over_frames": float(occl_t.max(1).values.min()),
            "selfocclusion_mean": float(occl_t.mean()),
            "measured_every_k_frames": every,
        }
        warnings += difficulty_warnings(cfg, difficulty, benchmark)
        scene = {"config": cfg, "seed": seed, "n_frames": T, "segments": segments,
                 "subject_scales": subject.scales, "difficulty": difficulty, "plan": plan, "warnings": warnings,
                 "label_counts": {k: int((np.array(labels) == k).sum()) for k in sorted(set(labels))}}
        atomic_write_json(tmp / "scene.json", scene)
    return scene


def _measure_subject(r, rgb, verts, normals, cams, centers, h_fg, occl, bins):
    """The subject's colour histograms (added to h_fg) and self-occlusion (appended to occl) of one frame."""
    mask = r["mask"]
    for ci in range(len(cams)):
        px = torch.from_numpy(rgb[ci]).reshape(-1, 3)
        h_fg[ci] += metrics.rgb_histogram(px[mask[ci].reshape(-1)], bins)
    uv, depth = zip(*(c.project(verts.double()) for c in cams))
    uv, depth = torch.stack(uv).float(), torch.stack(depth).float()
    view = torch.nn.functional.normalize(verts.unsqueeze(0) - centers[:, None], dim=-1)
    occl.append(metrics.self_occlusion(uv, depth, normals, view, r["depth"]))


def _measure(r, rgb, verts, normals, cams, centers, h_fg, h_bg, spans, occl, bins):
    mask = r["mask"]
    for ci in range(len(cams)):
        px = torch.from_numpy(rgb[ci]).reshape(-1, 3)
        h_bg[ci] += metrics.rgb_histogram(px[~mask[ci].reshape(-1)], bins)
    spans.append(metrics.height_span(mask))
    _measure_subject(r, rgb, verts, normals, cams, centers, h_fg, occl, bins)


def difficulty_warnings(cfg: dict, d: dict, benchmark: bool) -> list[str]:
    """One line per measured difficulty figure outside its [checks] range (docs/benchmark.md §4)."""
    ck = cfg["checks"]
    where = "" if benchmark else " (not the benchmark's layout: recorded, not enforced)"
    out = []
    lo, hi = ck["bhattacharyya"]
    bad = [f"{k}={v:.3f}" for k, v in d["bhattacharyya_rgb16"].items() if not lo <= v <= hi]
    if bad:
        out.append(f"measured colour overlap outside the range [{lo}, {hi}]: {', '.join(bad)}{where}")
    lo, hi = ck["height_span"]
    if not lo <= d["height_span_median"] <= hi:
        out.append(f"measured median subject height span {d['height_span_median']:.2f} outside [{lo}, {hi}]{where}")
    if d["selfocclusion_max_over_cameras_min_over_frames"] < ck["min_selfocclusion"]:
        out.append(f"some measured frame has no camera with the subject partly self-occluded{where}")
    return out


def load_scene(dir: str | Path) -> dict:
    return json.loads((Path(dir) / "scene.json").read_text())

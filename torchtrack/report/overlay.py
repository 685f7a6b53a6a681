"""The track on the footage: per camera an H.264 video of the working images with the tracked mesh's outline
(yellow) and the skeleton of the 15 markers drawn (left side blue, right side red, the trunk and head green,
joints as dots), and a contact-sheet PNG of a few frames of every view with the same drawing.

Drawing is plain numpy and PIL (``draw_frame``), so a frame costs about a millisecond besides rendering the
outline; the outline is the one ``report.sheet.mesh_outlines`` gives (the pixels just outside the rendered
silhouette), rendered per frame with one ``Renderer`` for the whole video. A video's frames are the working
images (``dataset.frames(t)``, the images the tracker saw), padded by one black column / row on the right /
bottom where the width / height is odd (yuv420p needs even sizes), one video frame per tracked frame, at the
data set's rate. Files are written to a temporary name beside the target and renamed when complete.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from fractions import Fraction
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np

from torchtrack.core import InputError, atomic_write_bytes
from torchtrack.core.io import FILE_MODE
from torchtrack.report.sheet import BONES

OUTLINE_COLOUR = (255, 255, 0)         # yellow
LEFT_COLOUR = (40, 140, 255)           # blue
RIGHT_COLOUR = (255, 50, 50)           # red
CENTRE_COLOUR = (0, 220, 90)           # green: pelvis, thorax, head and the bones between them
SIDE_COLOURS = {"left": LEFT_COLOUR, "right": RIGHT_COLOUR, "centre": CENTRE_COLOUR}
TITLE_PX = 16                          # height of the title strip above each tile of ``overlay_sheet``
LEGEND_PX = 18                         # height of the legend strip below the tiles
_LIMBS = ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")
_FAR = 1e5                             # projected coordinates beyond this (px) are not drawn (near the camera plane)


def marker_side(name: str) -> str:
    """'left', 'right' or 'centre' of a HumanEva marker name (``lshoulder`` -> left, ``pelvis`` -> centre)."""
    if name[1:] in _LIMBS and name[0] in "lr":
        return "left" if name[0] == "l" else "right"
    return "centre"


def bone_side(a: str, b: str) -> str:
    """The side of a bone: that of its limb end (thorax–lshoulder is left), centre when both ends are."""
    sa, sb = marker_side(a), marker_side(b)
    return sa if sa != "centre" else sb


def line_width(width: int, height: int) -> int:
    """Bone width in pixels for an image size (3 px up to ~600 px, then growing with the image; thinner lines
    lose their colour to the video's halved chroma resolution)."""
    return max(3, int(round(min(width, height) / 200)))


def draw_frame(image, outline, uv_markers, marker_names: Sequence[str]) -> np.ndarray:
    """One view with the mesh outline and the skeleton drawn.

    Args:
        image: (H, W, 3) uint8 (array or tensor; not modified).
        outline: (H, W) bool, e.g. one view of ``mesh_outlines``: these pixels become ``OUTLINE_COLOUR``; None =
            no outline.
        uv_markers: (15, 2) pixel coordinates of the markers in ``marker_names`` order; NaN (e.g. a marker behind
            the camera) = not drawn, nor its bones.
        marker_names: the 15 names (``BONES`` pairs them); names not in ``BONES`` are drawn as dots only.
    Returns: (H, W, 3) uint8: the image, the outline on it, the bones over the outline (left ``LEFT_COLOUR``,
    right ``RIGHT_COLOUR``, the trunk ``CENTRE_COLOUR``) and the joints as dots of their side's colour.
    """
    from PIL import Image, ImageDraw

    img = np.array(image.numpy() if hasattr(image, "numpy") else image, dtype=np.uint8, copy=True)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(None, "image", f"expected an (H, W, 3) uint8 image, got shape {img.shape}")
    H, W = img.shape[:2]
    if outline is not None:
        mask = np.asarray(outline.numpy() if hasattr(outline, "numpy") else outline, dtype=bool)
        if mask.shape != (H, W):
            raise InputError(None, "outline", f"expected shape {(H, W)}, got {mask.shape}")
        img[mask] = OUTLINE_COLOUR
    uv = np.asarray(uv_markers.numpy() if hasattr(uv_markers, "numpy") else uv_markers, dtype=np.float64)
    names = list(marker_names)
    if uv.shape != (len(names), 2):
        raise InputError(None, "uv_markers", f"expected shape ({len(names)}, 2), got {uv.shape}")
    ok = np.isfinite(uv).all(1) & (np.abs(uv) < _FAR).all(1)
    if not ok.any():
        return img
    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    lw = line_width(W, H)
    idx = {n: i for i, n in enumerate(names)}
    for a, b in BONES:
        if a in idx and b in idx and ok[idx[a]] and ok[idx[b]]:
            (x0, y0), (x1, y1) = uv[idx[a]], uv[idx[b]]
            draw.line([(x0, y0), (x1, y1)], fill=SIDE_COLOURS[bone_side(a, b)], width=lw)
    r = lw
    for i, n in enumerate(names):
        if ok[i]:
            x, y = uv[i]
            draw.ellipse([x - r, y - r, x + r, y + r], fill=SIDE_COLOURS[marker_side(n)], outline=(0, 0, 0))
    return np.asarray(pil).copy()


def outline_of(mask: np.ndarray) -> np.ndarray:
    """(..., H, W) bool: the pixels outside ``mask`` (..., H, W) bool with a mask pixel among their 8 neighbours,
    which is ``mesh_outlines``'s 3×3 max-pool minus the mask, in a fraction of its time."""
    grown = mask.copy()
    grown[..., 1:, :] |= mask[..., :-1, :]
    grown[..., :-1, :] |= mask[..., 1:, :]
    rows = grown.copy()
    grown[..., :, 1:] |= rows[..., :, :-1]
    grown[..., :, :-1] |= rows[..., :, 1:]
    return grown & ~mask


class FrameDrawer:
    """Draws every view of a frame for a pose, with one ``Renderer`` for all frames."""

    def __init__(self, dataset, rig):
        from torchtrack.render import Renderer

        self.dataset, self.rig, self.cameras = dataset, rig, dataset.cameras
        self.W, self.H = self.cameras.image_size
        self.names = list(rig.marker_names)
        self.renderer = Renderer(self.W, self.H)

    def outlines(self, pose) -> np.ndarray:
        """(C, H, W) bool: the mesh outline at ``pose`` (P,) in every view, exactly as ``mesh_outlines``."""
        import torch

        pose = torch.as_tensor(pose, dtype=torch.float32)
        V = self.rig.mesh_vertices(pose[None])[0]
        tri = self.renderer.render(V, self.rig.mesh.faces, self.cameras, outputs=("tri_id",))["tri_id"]
        return outline_of(tri.numpy() >= 0)

    def marker_uv(self, pose) -> np.ndarray:
        """(C, 15, 2) projected markers at ``pose``, NaN where a marker is behind a camera."""
        import torch

        X = self.rig.markers(torch.as_tensor(pose, dtype=torch.float32)[None])[0].double()
        uv, depth = self.cameras.project_points(X)                  # (15, C, 2), (15, C)
        uv = uv.numpy().copy()
        uv[depth.numpy() <= 0] = np.nan
        return uv.transpose(1, 0, 2)

    def draw(self, t: int, pose) -> list[np.ndarray]:
        """The C drawn views (H, W, 3) uint8 of frame ``t`` at ``pose``."""
        images = self.dataset.frames(t)
        images = images.numpy() if hasattr(images, "numpy") else np.asarray(images)
        outlines, uv = self.outlines(pose), self.marker_uv(pose)
        return [draw_frame(images[c], outlines[c], uv[c], self.names) for c in range(len(self.cameras))]

    def close(self) -> None:
        self.renderer.release()


def _check_poses(dataset, rig, poses, frames: Optional[Iterable[int]]) -> tuple[np.ndarray, list[int]]:
    """(poses (T, P) float64, the frames to draw); InputError when a frame lies outside the poses or the data set."""
    poses = np.asarray(poses.detach().numpy() if hasattr(poses, "detach") else poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != len(rig.param_names):
        raise InputError(None, "poses", f"expected shape (T, {len(rig.param_names)}), got {poses.shape}")
    frames = list(range(len(poses))) if frames is None else [int(t) for t in frames]
    if not frames:
        raise InputError(None, "frames", "no frames to draw")
    bad = [t for t in frames if not 0 <= t < min(len(poses), dataset.n_frames)]
    if bad:
        raise InputError(None, "frames", f"frames {bad[:5]} outside the {len(poses)} poses / the data set's "
                                         f"{dataset.n_frames} frames")
    return poses, frames


def _video_names(cameras) -> list[str]:
    """A file name per camera (``<camera>.mp4``; '/' replaced, duplicates numbered)."""
    names, seen = [], set()
    for c, cam in enumerate(cameras):
        base = str(cam.name).replace("/", "_").replace(os.sep, "_").strip(". ") or f"camera{c}"
        name = base if base not in seen else f"{base}_{c}"
        seen.add(name)
        names.append(f"{name}.mp4")
    return names


def write_overlay_videos(dataset, rig, poses, out_dir, fps: float, frames: Optional[Iterable[int]] = None,
                         progress: bool = True, crf: int = 18, preset: str = "veryfast", sheet_png=None,
                         sheet_frames: Optional[Sequence[int]] = None) -> list[Path]:
    """Per camera one H.264 mp4 (yuv420p) ``out_dir/<camera>.mp4`` of the working images with the mesh outline
    and the skeleton at ``poses`` drawn (``draw_frame``), one video frame per entry of ``frames``.

    Args:
        dataset: a ``torchtrack.data.Dataset`` (or a recording): ``cameras``, ``n_frames``, ``frames(t)``.
        rig: the rig the poses are of.  poses: (T, P), pose t at frame t, in the frame of ``dataset.cameras``.
        fps: the videos' frame rate (the data set's, for real time).
        frames: the frames to draw, in order (default: 0..T−1).
        crf, preset: x264's quality (lower = better, 18 ≈ visually lossless) and speed preset.
        sheet_png, sheet_frames: also write ``overlay_sheet``'s contact sheet of these frames (each one of
            ``frames``) to ``sheet_png``, from the views drawn for the videos (no second read of the footage).
    Returns: the C video paths in camera order. The size is the working images', padded to even width and height
    (one black column / row on the right / bottom). Each file is written to a temporary name in ``out_dir`` and
    renamed when all videos are complete; on an error none is left behind.
    """
    import av
    from tqdm import tqdm

    poses, frames = _check_poses(dataset, rig, poses, frames)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not np.isfinite(fps) or fps <= 0:
        raise InputError(None, "fps", f"expected a positive frame rate, got {fps!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cams = dataset.cameras
    targets = [out_dir / n for n in _video_names(cams)]
    keep = {} if sheet_png is None else {int(t): None for t in sheet_frames or ()}
    if sheet_png is not None and (not keep or set(keep) - set(frames)):
        raise InputError(None, "sheet_frames", f"expected some of the frames drawn, got {sheet_frames!r}")
    W, H = cams.image_size
    We, He = W + W % 2, H + H % 2
    rate = Fraction(float(fps)).limit_denominator(1001)
    drawer = FrameDrawer(dataset, rig)
    temps: list[str] = []
    outs, streams = [], []
    bar = tqdm(total=len(frames), desc="overlay", unit="frame", disable=not progress)
    try:
        for target in targets:
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp.mp4", dir=out_dir)
            os.close(fd)
            temps.append(tmp)
            out = av.open(tmp, mode="w", format="mp4", options={"movflags": "+faststart"})
            outs.append(out)
            s = out.add_stream("libx264", rate=rate, options={"crf": str(int(crf)), "preset": preset})
            s.width, s.height, s.pix_fmt = We, He, "yuv420p"
            streams.append(s)
        canvas = np.zeros((He, We, 3), dtype=np.uint8)
        for i, t in enumerate(frames):
            views = drawer.draw(t, poses[t])
            if t in keep:
                keep[t] = views
            for c, view in enumerate(views):
                canvas[:H, :W] = view
                frame = av.VideoFrame.from_ndarray(canvas, format="rgb24")
                frame.pts = i
                for packet in streams[c].encode(frame):
                    outs[c].mux(packet)
            bar.update(1)
        for out, s in zip(outs, streams):
            for packet in s.encode():
                out.mux(packet)
        while outs:
            outs.pop(0).close()
        if sheet_png is not None:
            _compose_sheet(cams, [(t, keep[t]) for t in sheet_frames], sheet_png)
        for tmp, target in zip(temps, targets):
            os.chmod(tmp, FILE_MODE)
            os.replace(tmp, target)
        temps = []
    finally:
        bar.close()
        for out in outs:
            with contextlib.suppress(Exception):
                out.close()
        for tmp in temps:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        drawer.close()
    return targets


def sheet_frames(first: int, stop: int, n: int = 5) -> list[int]:
    """``n`` evenly spaced frames of first..stop−1 (fewer where the range is shorter), first and last included."""
    if stop - first <= n:
        return list(range(first, stop))
    return sorted({first + int(round(k * (stop - 1 - first) / (n - 1))) for k in range(n)})


def overlay_sheet(dataset, rig, poses, frames: Sequence[int], out_png, scale: float = 1.0) -> Path:
    """A contact-sheet PNG: one row per frame of ``frames``, one column per camera, each tile ``draw_frame``'s
    drawing of that view at ``poses[t]`` under a title strip (camera, frame), and a legend strip at the bottom.

    Layout (scale 1): tile (row r, column c) is the W × H image at x = c·W, y = r·(H + TITLE_PX) + TITLE_PX; the
    legend is the last ``LEGEND_PX`` rows. ``scale`` resizes the tiles (the strips stay). Written atomically.
    """
    poses, frames = _check_poses(dataset, rig, poses, frames)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale <= 4:
        raise InputError(None, "scale", f"expected a number in (0, 4], got {scale!r}")
    drawer = FrameDrawer(dataset, rig)
    try:
        rows = [(t, drawer.draw(t, poses[t])) for t in frames]
    finally:
        drawer.close()
    return _compose_sheet(dataset.cameras, rows, out_png, scale)


def _compose_sheet(cams, rows: Sequence[tuple[int, list[np.ndarray]]], out_png, scale: float = 1.0) -> Path:
    """The sheet of ``overlay_sheet`` from drawn views: rows [(frame, C views (H, W, 3)), ...]."""
    from PIL import Image, ImageDraw, ImageFont

    W, H = cams.image_size
    w, h = max(1, int(round(W * scale))), max(1, int(round(H * scale)))
    C, R = len(cams), len(rows)
    sheet = Image.new("RGB", (C * w, R * (h + TITLE_PX) + LEGEND_PX), (0, 0, 0))
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default()
    for r, (t, views) in enumerate(rows):
        y = r * (h + TITLE_PX)
        for c, view in enumerate(views):
            tile = Image.fromarray(view)
            if (w, h) != (W, H):
                tile = tile.resize((w, h), Image.BILINEAR)
            sheet.paste(tile, (c * w, y + TITLE_PX))
            draw.text((c * w + 3, y + 2), f"{cams[c].name}  frame {t}", fill=(255, 255, 255), font=font)
    x, y = 4, sheet.height - LEGEND_PX + 3
    for label, colour in (("mesh outline", OUTLINE_COLOUR), ("left", LEFT_COLOUR), ("right", RIGHT_COLOUR),
                          ("trunk", CENTRE_COLOUR)):
        draw.text((x, y), label, fill=colour, font=font)
        x += int(draw.textlength(label, font=font)) + 14
    buf = io.BytesIO()
    sheet.save(buf, format="PNG", compress_level=3)
    return atomic_write_bytes(out_png, buf.getvalue())

"""Contact sheet of a data set: all views of a few frames (from each labelled segment), with the
ground-truth markers and the skeleton drawn, as one PNG a person can look at."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from torchtrack.core import atomic_write_bytes

# Marker pairs drawn as bones (HumanEva 15-marker names).
BONES = [("pelvis", "thorax"), ("thorax", "head"), ("thorax", "lshoulder"), ("lshoulder", "lelbow"),
         ("lelbow", "lwrist"), ("thorax", "rshoulder"), ("rshoulder", "relbow"), ("relbow", "rwrist"),
         ("pelvis", "lhip"), ("lhip", "lknee"), ("lknee", "lankle"), ("pelvis", "rhip"), ("rhip", "rknee"),
         ("rknee", "rankle")]


def pick_frames(labels: np.ndarray, per_segment: int = 2) -> list[int]:
    """Evenly spaced frames inside each run of equal labels (``per_segment`` from each)."""
    frames, start = [], 0
    for t in range(1, len(labels) + 1):
        if t == len(labels) or labels[t] != labels[start]:
            n = t - start
            frames += [start + int(round((k + 1) * n / (per_segment + 1))) for k in range(per_segment)]
            start = t
    return sorted(set(min(f, len(labels) - 1) for f in frames))


def mesh_outlines(rig, poses, cameras) -> np.ndarray:
    """(T, C, H, W) bool: the outline of the rig's mesh at each pose (T, P) in every camera (rendered)."""
    import torch
    import torch.nn.functional as F

    from torchtrack.render import Renderer

    W, H = cameras.image_size
    renderer = Renderer(W, H)
    out = []
    for pose in torch.as_tensor(poses, dtype=torch.float32):
        V = rig.mesh_vertices(pose[None])[0]
        m = (renderer.render(V, rig.mesh.faces, cameras, outputs=("tri_id",))["tri_id"] >= 0).float()[:, None]
        out.append(((F.max_pool2d(m, 3, 1, 1) - m)[:, 0] > 0).numpy())
    return np.stack(out)


def contact_sheet(dataset, markers: np.ndarray | None, marker_names: list[str], labels, frames: list[int],
                  out: str | Path, scale: float = 0.5, overlay: dict[str, np.ndarray] | None = None,
                  outlines: np.ndarray | None = None) -> Path:
    """Write a PNG grid: one row per frame, one column per camera; ground-truth markers (None: none, e.g. a
    user's recording), optionally other marker sets in ``overlay`` (name -> (T, 15, 3)) and mesh outlines
    (``outlines`` (len(frames), C, H, W) bool, e.g. ``mesh_outlines``) drawn.

    Args: dataset: a ``torchtrack.data.Dataset``; markers (T, 15, 3) metres; labels (T,) or None.
    """
    import io

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    cams = dataset.cameras
    C, R = len(cams), len(frames)
    W, H = cams[0].width, cams[0].height
    # a panel title that would run into the next one (about 7 px per character at 8 pt) takes two lines
    longest = max(len(cam.name) for cam in cams) + len("  frame ") + len(str(max(frames)))
    if labels is not None:
        longest += 4 + max(len(str(labels[t])) for t in frames)
    two_lines = longest * 7 > W * scale
    title_in = 0.45 if two_lines else 0.3
    fig, axes = plt.subplots(R, C, figsize=(C * W * scale / 100, R * (H * scale / 100 + title_in)), dpi=100,
                             squeeze=False)
    idx = {n: i for i, n in enumerate(marker_names)}
    sets = {} if markers is None else {"ground truth": (markers, "#00ff66")}
    for k, (name, m) in enumerate((overlay or {}).items()):
        sets[name] = (m, ["#ff3366", "#33ccff", "#ffcc00"][k % 3])
    for r, t in enumerate(frames):
        for c, cam in enumerate(cams):
            ax = axes[r][c]
            img = dataset.image(c, t).numpy()
            if outlines is not None:
                img = img.copy()
                img[outlines[r, c]] = (255, 255, 0)
            ax.imshow(img)
            for name, (m, colour) in sets.items():
                uv, _ = cam.project(torch.as_tensor(m[t], dtype=torch.float64))
                uv = uv.numpy()
                for a, b in BONES:
                    ax.plot(uv[[idx[a], idx[b]], 0], uv[[idx[a], idx[b]], 1], "-", color=colour, lw=1.2)
                ax.plot(uv[:, 0], uv[:, 1], "o", color=colour, ms=2.5)
            ax.set_xlim(0, W - 1)
            ax.set_ylim(H - 1, 0)
            ax.set_xticks([])
            ax.set_yticks([])
            label = f"  [{labels[t]}]" if labels is not None else ""
            ax.set_title(f"{cam.name}{chr(10) if two_lines else '  '}frame {t}{label}", fontsize=8)
    if len(sets) > 1 or (sets and outlines is not None):
        handles = [plt.Line2D([], [], color=col, lw=2, label=n) for n, (_, col) in sets.items()]
        fig.legend(handles=handles, loc="lower center", ncol=len(sets), fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(out, buf.getvalue())

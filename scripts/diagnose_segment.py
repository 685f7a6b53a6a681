"""Where and why a tracked run goes wrong in one labelled segment of an S4-synth data set: the error per marker
and frame, whether the legs are swapped or lost, the lifted against the standing foot, how well each body part's
colours separate from the background next to it, and pictures of the worst frames (truth outline green,
tracked red).

    .venv/bin/python scripts/diagnose_segment.py RUN DATA --segment balance --out DIR [--iteration 0]

RUN is ``torchtrack track DATA --out RUN``; DATA has ground truth (``torchtrack synth``). Writes DIR/diagnosis.json,
DIR/error_per_marker.png and DIR/worst_frames.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

PARTS = {  # body part -> (appearance group, body link whose local background it is judged against)
    "thigh (trousers)": ("trousers", "left_hip"), "shin (trousers)": ("trousers", "left_knee"),
    "foot (shoes)": ("shoes", "left_ankle"), "upper arm (shirt)": ("shirt", "left_shoulder"),
    "forearm (skin)": ("skin", "left_wrist"), "trunk (shirt)": ("shirt", "chest"), "head (skin)": ("skin", "neck"),
}


def bhattacharyya(p: np.ndarray, q: np.ndarray) -> float:
    """Σ √(p q) of two normalised histograms: 1 = the same colours, 0 = disjoint."""
    return float(np.sqrt(np.clip(p, 0, None) * np.clip(q, 0, None)).sum())


def separability(data, rig, poses_true, frames) -> dict:
    """Per body part the mean Bhattacharyya coefficient between its group's colours and the background next to
    its link (the region modality's own histograms, fitted at the true pose of each frame)."""
    import torch

    from torchtrack.tracking.modalities.region import RegionModality

    mod = RegionModality(rig, data.cameras)
    groups = list(rig.mesh.group_names)
    out = {k: [] for k in PARTS}
    for t in frames:
        mod.set_images(data.frames(t)[None])
        mod.update_colours(torch.as_tensor(poses_true[t], dtype=torch.float32)[None], reset=True)
        h = mod.colour.hist[0].numpy()                                                # (C, R, K)
        for part, (group, link) in PARTS.items():
            g = groups.index(group)
            row = int(mod.colour.bg_row(torch.tensor(mod.link_names.index(link))))
            out[part].append(np.mean([bhattacharyya(h[c, g], h[c, row]) for c in range(h.shape[0])]))
    return {k: float(np.mean(v)) for k, v in out.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("data")
    ap.add_argument("--segment", default="balance")
    ap.add_argument("--iteration", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--worst", type=int, default=2, help="frames to draw")
    ap.add_argument("--colour-frames", type=int, default=8, help="frames of the segment for the colour test")
    args = ap.parse_args()

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchtrack.data import load_dataset
    from torchtrack.report.overlay import FrameDrawer
    from torchtrack.rig import Rig

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rig = Rig.load()
    data = load_dataset(args.data, param_names=rig.param_names)
    gt = np.load(Path(args.data) / "groundtruth.npz")
    est = np.load(Path(args.run) / f"iter{args.iteration}" / "markers.npz")["markers"]
    poses = np.load(Path(args.run) / f"iter{args.iteration}" / "poses.npz")["pose"]
    names = [str(x) for x in gt["marker_names"]]
    sel = np.nonzero(gt["labels"] == args.segment)[0]
    if sel.size == 0:
        print(f"no frame is labelled {args.segment!r}", file=sys.stderr)
        return 2
    err = np.linalg.norm(est[sel] - gt["markers"][sel], axis=-1) * 1000               # (T, 15) mm
    la, ra = names.index("lankle"), names.index("rankle")
    swap = (np.linalg.norm(est[sel, la] - gt["markers"][sel, ra], axis=-1)
            + np.linalg.norm(est[sel, ra] - gt["markers"][sel, la], axis=-1)) / 2 * 1000
    same = (err[:, la] + err[:, ra]) / 2
    lifted_left = gt["markers"][sel, la, 2] > gt["markers"][sel, ra, 2]
    feet = {}
    for side, i, lifted in (("left", la, lifted_left), ("right", ra, ~lifted_left)):
        dz = (est[sel, i, 2] - gt["markers"][sel, i, 2]) * 1000
        feet[side] = {"lifted_frames": int(lifted.sum()),
                      "lifted_error_mm": float(err[lifted, i].mean()) if lifted.any() else None,
                      "lifted_height_error_mm": float(dz[lifted].mean()) if lifted.any() else None,
                      "standing_error_mm": float(err[~lifted, i].mean()) if (~lifted).any() else None,
                      "standing_height_error_mm": float(dz[~lifted].mean()) if (~lifted).any() else None}
    order = np.argsort(-err.mean(0))
    colour_frames = sel[np.linspace(0, len(sel) - 1, min(args.colour_frames, len(sel))).round().astype(int)]
    gt_pose = gt["pose"]
    report = {"run": str(Path(args.run).resolve()), "segment": args.segment, "frames": [int(sel[0]), int(sel[-1])],
              "mean_error_mm": float(err.mean()),
              "per_marker_mm": {names[i]: float(err[:, i].mean()) for i in order},
              "ankles_same_mm": float(same.mean()), "ankles_swapped_mm": float(swap.mean()),
              "frames_where_swapped_fits_better": float((swap < same).mean()), "feet": feet,
              "colour_overlap_with_local_background": separability(data, rig, gt_pose, colour_frames)}

    fig, ax = plt.subplots(figsize=(10, 4))
    for i in order[:6]:
        ax.plot(sel, err[:, i], label=names[i], lw=1)
    ax.plot(sel, err.mean(1), "k", lw=2, label="mean of 15")
    ax.set_xlabel("frame")
    ax.set_ylabel("error (mm)")
    ax.set_title(f"{args.segment}: error per marker (the six worst)")
    ax.legend(ncol=4, fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "error_per_marker.png", dpi=110)
    plt.close(fig)

    drawer = FrameDrawer(data, rig)
    worst = sel[np.argsort(-err.mean(1))[:args.worst]]
    C = len(data.cameras)
    fig, axes = plt.subplots(len(worst), C, figsize=(3.2 * C, 3.4 * len(worst)), squeeze=False)
    for r, t in enumerate(worst):
        img = data.frames(int(t)).numpy().copy()
        o_t, o_e = drawer.outlines(gt_pose[t]), drawer.outlines(poses[t])
        for c in range(C):
            im = img[c]
            im[o_t[c]] = (0, 255, 0)
            im[o_e[c]] = (255, 0, 0)
            vv, uu = np.nonzero(o_t[c] | o_e[c])
            pad = 30
            crop = im[max(vv.min() - pad, 0):vv.max() + pad, max(uu.min() - pad, 0):uu.max() + pad]
            axes[r, c].imshow(crop)
            axes[r, c].set_title(f"frame {t}, {data.cameras[c].name}: {err[sel == t].mean():.0f} mm", fontsize=8)
            axes[r, c].axis("off")
    fig.tight_layout()
    fig.savefig(out / "worst_frames.png", dpi=110)
    plt.close(fig)
    drawer.close()
    report["worst_frames"] = [int(t) for t in worst]
    (out / "diagnosis.json").write_text(json.dumps(report, indent=2))
    print(json.dumps({k: v for k, v in report.items() if k not in ("run",)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

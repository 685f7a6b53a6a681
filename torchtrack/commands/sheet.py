"""Write a contact-sheet PNG of a data set: all views of a few frames from each labelled segment, with the
ground-truth markers and skeleton drawn."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", help="data-set folder (with groundtruth.npz)")
    p.add_argument("--out", default=None, help="PNG path (default: DATASET/contact_sheet.png)")
    p.add_argument("--frames", default=None, help="comma-separated frames (default: 2 from each segment)")
    p.add_argument("--per-segment", type=int, default=2, help="frames per segment when --frames is not given")
    p.add_argument("--scale", type=float, default=0.5, help="image scale in the sheet")


def run(args: argparse.Namespace) -> int:
    from torchtrack.data import load_dataset, load_groundtruth
    from torchtrack.report.sheet import contact_sheet, pick_frames

    ds = load_dataset(args.dataset)
    gt = load_groundtruth(args.dataset)
    labels = gt["labels"]
    frames = [int(f) for f in args.frames.split(",")] if args.frames else pick_frames(labels, args.per_segment)
    out = Path(args.out) if args.out else Path(args.dataset) / "contact_sheet.png"
    contact_sheet(ds, gt["markers"], list(gt["marker_names"]), labels, frames, out, scale=args.scale)
    print(f"wrote {out} ({len(frames)} frames x {len(ds.cameras)} views)")
    return 0

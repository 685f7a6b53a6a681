"""Fit the first pose and the subject's body of a recording to the 2D keypoints of its first frames in all views
(``torchtrack.initialise``). Reads REC/calibration/, REC/videos/ (or images/) and REC/pose/<camera>_json/;
writes REC/init_pose.json and REC/body.json. ``torchtrack track REC`` runs this itself when REC has no
init_pose.json."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", metavar="REC", help="recording folder (calibration/, videos/ or images/, pose/)")
    p.add_argument("--config", default=None, help="TOML (default: configs/recording.toml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. init.sigma_px=8 or recording.up_axis=y")


def run(args: argparse.Namespace) -> int:
    from torchtrack.core import apply_overrides, load_config
    from torchtrack.initialise import initialise

    cfg = apply_overrides(load_config(args.config, "recording.toml"), args.set)
    initialise(args.recording, cfg)
    return 0

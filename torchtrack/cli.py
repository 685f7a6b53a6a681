"""The ``torchtrack`` console script: entry points only. Each subcommand lives in
``torchtrack/commands/<name>.py`` with ``add_arguments(parser)`` and ``run(args) -> int``."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from torchtrack.core.checks import InputError

# name -> one-line help. Order is the order shown by --help.
SUBCOMMANDS = {
    "synth": "generate the S4-synth benchmark data set (images, calibration, ground truth)",
    "init": "fit the first pose and the subject's body of a recording to the first frames' 2D keypoints",
    "track": "track a data set or a recording (initial step and, with --iterations, the prior-stabilised iterations)",
    "evaluate": "score a tracking run against a data set's ground truth (HumanEva protocol, mm)",
    "templates": "build or inspect the motion-template database",
    "classify": "classify a motion (ground truth or tracked poses) with the motion templates",
    "report": "print Table 1 and write the figures of one or two runs",
    "export": "export a run for Blender (BVH), OpenSim/Pose2Sim (TRC), lab software (C3D) or spreadsheets (CSV)",
    "overlay": "write videos of a run's tracked mesh outline and skeleton drawn on every view, and a contact sheet",
    "sheet": "write a contact-sheet PNG of a data set (all views of a few frames, markers drawn)",
}


DESCRIPTION = ("Markerless multi-view human motion capture stabilised by retrieved motion priors (Baak et al., "
               "ICCV 2009, in PyTorch): synthesize the S4-synth benchmark, track a data set or a recording, score, "
               "classify, report and export the result.")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchtrack", description=DESCRIPTION,
                                     epilog="`torchtrack COMMAND --help` describes each command.")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in SUBCOMMANDS.items():
        modname = f"torchtrack.commands.{name}"
        if importlib.util.find_spec(modname) is None:
            continue
        mod = importlib.import_module(modname)
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip())
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from torchtrack import __version__
        print(__version__)
        return 0
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except InputError as e:
        print(f"torchtrack {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"torchtrack {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

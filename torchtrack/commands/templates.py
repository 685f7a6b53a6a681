"""Build or inspect the motion-template database (docs/benchmark.md §8, "template database"; docs/retrieval.md
§4, §6).

``templates build --out FILE`` generates varied training clips from the DeepMimic training cycles only
(humanoid3d_walk, humanoid3d_run slowed to jogging), cuts two-step units at the foot lifts, learns one MT per
gait class (walk2StepsL/R, jog2StepsL/R, walk2jogL/R) and one per action class (``[database] actions``: a further
DeepMimic clip each, e.g. kickR/kickL, jump), marks its MT priors, learns its pose table (the units' joint
angles per template column, the database pose priors' targets) and writes a JSON database; deterministic
for a config and seed. The shipped default is assets/templates.json, made with the defaults of
configs/retrieval.toml: ``torchtrack templates build --out assets/templates.json``.
``templates show [FILE]`` prints a database's classes, lengths and priors."""

from __future__ import annotations

import argparse
import time

from torchtrack.core import apply_overrides, load_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    b = sub.add_parser("build", help="build a template database")
    b.add_argument("--out", required=True, help="output JSON file")
    b.add_argument("--seed", type=int, default=None, help="random seed (default: the config's)")
    b.add_argument("--units", type=int, default=None, help="training units per class (default: the config's)")
    b.add_argument("--config", default=None, help="TOML config (default: configs/retrieval.toml)")
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    s = sub.add_parser("show", help="print a database's classes and priors")
    s.add_argument("file", nargs="?", default=None, help="database JSON (default: assets/templates.json)")


def database_config(cfg: dict) -> dict:
    """The [database] and [templates] sections merged: what ``build_database`` takes."""
    return {**cfg["database"], **cfg["templates"]}


def run(args: argparse.Namespace) -> int:
    from torchtrack.retrieval.database import build_database, load_database, parse_actions

    if args.action == "show":
        db = load_database(args.file)
        for t in db.templates:
            pri = ", ".join(f"{p.kind}/{p.side} {p.start}-{p.end}" for p in t.priors)
            table = "pose table" if t.poses is not None else "no pose table"
            print(f"{t.name:15s} {t.n_columns:3d} columns (weight {float(t.weights.sum()):.1f}), "
                  f"{t.info.get('n_training', '?')} units, {table}; priors: {pri}")
        return 0
    from torchtrack.core import InputError

    if args.units is not None and args.units < 1:
        raise InputError("--units", str(args.units), "must be at least 1 (training units per class)")
    if args.seed is not None and args.seed < 0:
        raise InputError("--seed", str(args.seed), "must be 0 or more")
    cfg = apply_overrides(load_config(args.config, "retrieval.toml"), args.set)
    if args.seed is not None:
        cfg["database"]["seed"] = args.seed
    if args.units is not None:
        cfg["database"]["units_per_class"] = args.units

    def source(key: str) -> str:
        given = any(item.split("=", 1)[0].strip() == f"database.{key}" for item in args.set)
        return "--set" if given else (args.config or "configs/retrieval.toml")

    for key, least in (("units_per_class", 1), ("seed", 0), ("units_per_clip", 1), ("max_clips_per_kind", 1),
                       ("units_per_action", 1)):
        v = cfg["database"].get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < least:
            raise InputError(source(key), f"database.{key}", f"expected an integer >= {least}, got {v!r}")
    v = cfg["database"].get("action_cadence")
    if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                        for x in v) and 0 < v[0] <= v[1]):
        raise InputError(source("action_cadence"), "database.action_cadence",
                         f"expected [low, high] with 0 < low <= high, got {v!r}")
    v = cfg["database"].get("action_contact_height")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
        raise InputError(source("action_contact_height"), "database.action_contact_height",
                         f"expected a height in metres > 0, got {v!r}")
    parse_actions(cfg["database"].get("actions", []), source("actions"))
    t0 = time.perf_counter()
    db = build_database(database_config(cfg), log=lambda m: print("  " + m))
    path = db.save(args.out)
    print(f"wrote {path}: {len(db.templates)} templates in {time.perf_counter() - t0:.0f} s")
    return 0

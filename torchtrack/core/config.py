"""Configuration: TOML files under ``configs/`` with documented defaults, overridable from the command line
as ``--set section.key=value`` (value parsed as TOML, falling back to a plain string)."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

from torchtrack.core.checks import InputError

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


def load_config(path: str | Path | None, default_name: str) -> dict:
    """Read a TOML config; ``None`` reads ``configs/<default_name>`` (the documented defaults)."""
    path = Path(path) if path is not None else CONFIG_DIR / default_name
    if not path.is_file():
        raise InputError(str(path), None, "config file not found")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise InputError(str(path), None, f"not valid TOML: {e}") from None


def apply_overrides(cfg: dict, overrides: list[str] | None) -> dict:
    """Return a copy of ``cfg`` with ``key.sub=value`` overrides applied (keys must already exist)."""
    cfg = copy.deepcopy(cfg)
    for item in overrides or []:
        if "=" not in item:
            raise InputError("--set", item, "expected KEY=VALUE")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node = cfg
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise InputError("--set", key, f"unknown config section {p!r}")
            node = node[p]
        if parts[-1] not in node:
            raise InputError("--set", key, f"unknown config key {parts[-1]!r}")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        node[parts[-1]] = value
    return cfg


def merge_config(cfg: dict, updates: dict, source: str) -> dict:
    """A copy of ``cfg`` with the nested ``updates`` ({section: {key: value}}) applied; every key must exist
    in ``cfg`` (an InputError naming ``source`` otherwise)."""
    cfg = copy.deepcopy(cfg)
    for section, values in updates.items():
        if not isinstance(values, dict) or not isinstance(cfg.get(section), dict):
            raise InputError(source, section, f"unknown config section {section!r}")
        for key, value in values.items():
            if key not in cfg[section]:
                raise InputError(source, f"{section}.{key}", f"unknown config key {key!r}")
            cfg[section][key] = value
    return cfg

"""Configuration: TOML files under ``configs/`` with documented defaults, overridable from the command line
as ``--set section.key=value`` (the value checked against the type of the default: ``apply_overrides``)."""

from __future__ import annotations

import copy
import re
import tomllib
from importlib.resources import files
from pathlib import Path

from torchtrack.core.checks import InputError

CONFIG_DIR = Path(str(files("torchtrack") / "configs"))  # package data; the top-level configs/ links here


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


# Keys whose value is a string or a number, whatever their default (``recording.floor_height = "auto"`` or
# metres): ``--set`` gives a number where the value reads as one, else the string.
STRING_OR_NUMBER = frozenset({"recording.floor_height", "surface.offset"})
# Keys whose value is a number or a list of numbers, whatever their default (``loop.image_margin``: one margin,
# or one per loop iteration): ``--set`` gives a number where the value reads as one, else a list of numbers.
NUMBER_OR_LIST = frozenset({"loop.image_margin", "loop.prior_slack"})

_TRUE, _FALSE = {"true", "yes", "on", "1"}, {"false", "no", "off", "0"}
_INT = re.compile(r"[+-]?[0-9]+")


class _Mismatch(Exception):
    """A value without its default's type (internal: turned into an InputError naming the key)."""


def expected_type(default) -> str:
    """What a key whose default is ``default`` accepts, in words (for the error messages)."""
    if isinstance(default, bool):
        return "true or false (or yes/no, on/off, 1/0)"
    if isinstance(default, int):
        return "an integer"
    if isinstance(default, float):
        return "a number"
    if isinstance(default, str):
        return "a string"
    if isinstance(default, list):
        if not default:
            return "a list (a TOML array such as [1, 2], or a,b)"
        kind, example = {bool: ("true/false values", "[true, false] or true,false"),
                         int: ("integers", "[4, 2] or 4,2"), float: ("numbers", "[0.5, 1.0] or 0.5,1.0"),
                         str: ("strings", '["a", "b"] or a,b'), list: ("lists", "[[1, 2], [3, 4]]"),
                         dict: ("tables", "[{...}]")}.get(_kind(default[0]), ("values", "[...]"))
        return f"a list of {kind} (a TOML array such as {example})"
    if isinstance(default, dict):
        return "a config section"
    return "a TOML value"


def _kind(value) -> type:
    for t in (bool, int, float, str, list, dict):
        if isinstance(value, t):
            return t
    return type(value)


def _toml(text: str):
    """(True, value) where ``text`` is one TOML value, else (False, None)."""
    try:
        doc = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        return False, None
    return (True, doc["v"]) if len(doc) == 1 else (False, None)


def _typed(value, default):
    """``value`` (as TOML or JSON gives it) checked against the type of ``default``: bool, int (no floats), float
    (ints converted), str, list (each element against the default's first), None = anything."""
    if default is None:
        return value
    t = _kind(default)
    if t is bool and isinstance(value, bool):
        return value
    if t is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if t is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if t is str and isinstance(value, str):
        return value
    if t is list and isinstance(value, list):
        return [_typed(v, default[0] if default else None) for v in value]
    if t not in (bool, int, float, str, list, dict):
        return value                                   # a TOML date or time: not checked
    raise _Mismatch()


def _from_text(text: str, default):
    """The value of ``--set KEY=text`` for a key whose default is ``default`` (see ``apply_overrides``)."""
    text = text.strip()
    ok, parsed = _toml(text)
    if default is None:
        return parsed if ok else text
    t = _kind(default)
    if t is dict:
        raise _Mismatch()
    if t is str:
        return parsed if ok and isinstance(parsed, str) else text
    if ok and not isinstance(parsed, str):
        try:
            return _typed(parsed, default)
        except _Mismatch:
            if isinstance(parsed, list):
                raise
    word = parsed if ok and isinstance(parsed, str) else text     # a quoted TOML string's content, or the text
    if t is list:
        inner = word.strip()
        if inner.startswith("[") and inner.endswith("]"):      # [a, b] with bare words (not TOML)
            inner = inner[1:-1]
        elif "," not in inner:
            raise _Mismatch()
        parts = [p.strip() for p in inner.split(",")]
        if len(parts) > 1 and not parts[-1]:                   # a trailing comma: a,
            parts = parts[:-1]
        if parts == [""]:
            return []
        if not all(parts):
            raise _Mismatch()
        return [_from_text(p, default[0] if default else None) for p in parts]
    if t is bool:
        if word.lower() in _TRUE:
            return True
        if word.lower() in _FALSE:
            return False
    elif t is int:
        if _INT.fullmatch(word):
            return int(word)
    elif t is float:
        try:
            return float(word)                     # also .5, 5., -.5 (not TOML)
        except ValueError:
            pass
    raise _Mismatch()


def _value_for(key: str, default, convert):
    """``convert(default)``, or for the keys of ``STRING_OR_NUMBER`` (``NUMBER_OR_LIST``) a number where it reads
    as one, else a string (a list of numbers)."""
    if key in STRING_OR_NUMBER or key in NUMBER_OR_LIST:
        try:
            return convert(0.0)
        except _Mismatch:
            return convert("" if key in STRING_OR_NUMBER else [0.0])
    return convert(default)


def apply_overrides(cfg: dict, overrides: list[str] | None) -> dict:
    """Return a copy of ``cfg`` with ``key.sub=value`` overrides applied (keys must already exist).

    Each value is checked against the type of the key's default before any work, else an InputError("--set",
    key, ...) names the expected type and the value: a bool takes TOML true/false or (any case) True/False,
    yes/no, on/off, 1/0; an int integers only; a float ints and floats (also ``.5``, ``5.``, ``-.5``, ``1e-3``);
    a string any text (a bare word or a quoted TOML string); a list a TOML array or a bare comma-separated list
    ``a,b,c`` (elements of the type of the default's first element, when it has one); a section (table) cannot
    be set as a value. A key without a default type (None) takes the TOML value, or the text."""
    cfg = copy.deepcopy(cfg)
    for item in overrides or []:
        if "=" not in item:
            raise InputError("--set", item, "expected KEY=VALUE")
        key, raw = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        node = cfg
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise InputError("--set", key, f"unknown config section {p!r}")
            node = node[p]
        if parts[-1] not in node:
            raise InputError("--set", key, f"unknown config key {parts[-1]!r}")
        default = node[parts[-1]]
        if isinstance(default, dict):
            raise InputError("--set", key, f"is a config section, not a value: set one of its keys "
                                           f"({key}.KEY=VALUE)")
        try:
            node[parts[-1]] = _value_for(key, default, lambda d: _from_text(raw, d))
        except _Mismatch:
            raise InputError("--set", key, f"expected {expected_type(default)}, got {raw.strip()!r}") from None
    return cfg


def merge_config(cfg: dict, updates: dict, source: str) -> dict:
    """A copy of ``cfg`` with the nested ``updates`` ({section: {key: value}}, tables within a section merged key
    by key) applied; every key must exist in ``cfg`` and every value have its default's type (as
    ``apply_overrides`` checks a TOML value: ints for a float are converted), an InputError naming ``source``
    and ``section.key`` otherwise."""
    cfg = copy.deepcopy(cfg)
    for section, values in updates.items():
        if not isinstance(values, dict) or not isinstance(cfg.get(section), dict):
            raise InputError(source, section, f"unknown config section {section!r}")
        _merge_into(cfg[section], values, source, section)
    return cfg


def _merge_into(node: dict, values: dict, source: str, prefix: str) -> None:
    for key, value in values.items():
        where = f"{prefix}.{key}"
        if key not in node:
            raise InputError(source, where, f"unknown config key {key!r}")
        default = node[key]
        if isinstance(default, dict):
            if not isinstance(value, dict):
                raise InputError(source, where, f"is a config section: expected a table of its keys, got {value!r}")
            _merge_into(default, value, source, where)
            continue
        try:
            node[key] = _value_for(where, default, lambda d: _typed(value, d))
        except _Mismatch:
            raise InputError(source, where, f"expected {expected_type(default)}, got {value!r}") from None

import json

import numpy as np
import pytest
import torch

from torchtrack.core import (InputError, apply_overrides, atomic_dir, atomic_write_json, check_finite, check_shape,
                             known_keys)


def test_check_shape_accepts_and_rejects():
    check_shape(torch.zeros(2, 3, 3), (None, 3, 3), "K")
    check_shape(torch.zeros(5, 2, 3), (..., 3), "x")
    with pytest.raises(InputError, match=r"cams.json: K: expected shape \(3, 3\)"):
        check_shape(np.zeros((3, 4)), (3, 3), "K", "cams.json")


def test_check_finite():
    with pytest.raises(InputError, match="pose: contains NaN"):
        check_finite(torch.tensor([0.0, float("nan")]), "pose")


def test_known_keys_names_the_file_and_table_of_an_unknown_key():
    sec = {"offset": 0.0, "grid": [0.0]}
    out = known_keys(sec, ("offset", "grid", "blur"), "configs/track.toml", "surface")
    assert out == sec and out is not sec                                # a copy: the caller may fill defaults in
    with pytest.raises(InputError) as e:
        known_keys({**sec, "ofset": 0.01}, ("offset", "grid", "blur"), "configs/track.toml", "surface")
    assert (e.value.source, e.value.field) == ("configs/track.toml", "surface.ofset")
    assert "['ofset']" in str(e.value) and "['blur', 'grid', 'offset']" in str(e.value)
    with pytest.raises(InputError) as e:
        known_keys({"b": 1, "a": 2}, ("c",), "x.toml", "t")
    assert e.value.field == "t.a" and "unknown keys ['a', 'b']" in str(e.value)
    # the tracker's, the allocation's, the pose model's and init's tables go through it too, naming file and key
    from torchtrack.initialise import _fit_config
    from torchtrack.pipeline import pose_model_modality
    from torchtrack.priors import merged_config
    from torchtrack.rig import Rig
    from torchtrack.tracking.tracker import config_from_dict
    with pytest.raises(InputError, match=r"^my\.toml: region\.line_per_link: unknown key \['line_per_link'\]"):
        config_from_dict({"region": {"line_per_link": 3}}, "my.toml")
    with pytest.raises(InputError, match=r"^configs/priors\.toml: allocation\.nope: unknown key"):
        merged_config({"allocation": {"nope": 1}})
    with pytest.raises(InputError, match=r"^configs/priors\.toml: pose_model\.wieght: unknown key"):
        pose_model_modality({"pose_model": {"enabled": True, "wieght": 3}}, Rig.load())
    with pytest.raises(InputError, match=r"^configs/recording\.toml: init\.stpes: unknown key"):
        _fit_config({"stpes": 3})


def test_atomic_dir_removes_partial_output(tmp_path):
    target = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with atomic_dir(target) as tmp:
            (tmp / "a.txt").write_text("x")
            raise RuntimeError("boom")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with atomic_dir(target) as tmp:
        atomic_write_json(tmp / "a.json", {"x": np.float32(1.5)})
    assert json.loads((target / "a.json").read_text()) == {"x": 1.5}


def test_overrides():
    cfg = {"a": {"b": 1, "c": "x", "d": 0.5}}
    out = apply_overrides(cfg, ["a.b=2", "a.c=hello", "a.d=2.5"])
    assert out == {"a": {"b": 2, "c": "hello", "d": 2.5}} and cfg["a"]["b"] == 1
    with pytest.raises(InputError, match="unknown config key"):
        apply_overrides(cfg, ["a.zz=1"])
    with pytest.raises(InputError, match="unknown config section 'q'"):
        apply_overrides(cfg, ["q.b=1"])
    with pytest.raises(InputError, match="expected KEY=VALUE"):
        apply_overrides(cfg, ["a.b"])


def _set(cfg, item):
    """The value ``--set item`` gives its key."""
    node = apply_overrides(cfg, [item])
    for part in item.split("=", 1)[0].strip().split("."):
        node = node[part]
    return node


def _refused(cfg, item, *words):
    with pytest.raises(InputError) as ei:
        apply_overrides(cfg, [item])
    e = ei.value
    assert e.source == "--set" and e.field == item.split("=", 1)[0], str(e)
    for w in words:
        assert w in e.problem, str(e)
    return e


TYPED = {"s": {"enabled": True, "velocity": 0.5, "update_iters": 4, "scales": [6, 4, 2], "sigmas": [1.5, 3.0],
               "names": ["a", "b"], "free": [], "space": "rgb", "nested": {"k": 1.0}, "any": None,
               "grid": [[1.0, 2.0]]}}


@pytest.mark.parametrize("item, value", [
    ("s.enabled=False", False), ("s.enabled=false", False), ("s.enabled=TRUE", True), ("s.enabled=yes", True),
    ("s.enabled=No", False), ("s.enabled=on", True), ("s.enabled=OFF", False), ("s.enabled=1", True),
    ("s.enabled=0", False), ("s.enabled= true ", True),
    ("s.velocity=.5", 0.5), ("s.velocity=5.", 5.0), ("s.velocity=-.5", -0.5), ("s.velocity=1e-3", 0.001),
    ("s.velocity=2", 2.0), ("s.velocity=-3", -3.0), ("s.velocity=0.25", 0.25), ("s.velocity=inf", float("inf")),
    ("s.update_iters=2", 2), ("s.update_iters=-7", -7), ('s.update_iters="2"', 2), ("s.update_iters=+3", 3),
    ("s.scales=[4, 2]", [4, 2]), ("s.scales=4,2,1", [4, 2, 1]), ("s.scales=4,", [4]), ("s.scales=[]", []),
    ("s.sigmas=[1, 2.5]", [1.0, 2.5]), ("s.sigmas=.5,2", [0.5, 2.0]),
    ("s.names=x,y", ["x", "y"]), ('s.names=["x"]', ["x"]), ("s.names=[x, y]", ["x", "y"]),
    ("s.free=a,b", ["a", "b"]), ("s.free=[1, 2]", [1, 2]),
    ("s.space=lab", "lab"), ("s.space='lab'", "lab"), ('s.space="two words"', "two words"), ("s.space=5", "5"),
    ("s.space=true", "true"), ("s.nested.k=3", 3.0), ("s.any=[1, 2]", [1, 2]), ("s.any=word", "word"),
    ("s.grid=[[1, 2], [3.5, 4]]", [[1.0, 2.0], [3.5, 4.0]]),
])
def test_overrides_take_the_type_of_the_default(item, value):
    got = _set(TYPED, item)
    assert got == value and type(got) is type(value)
    if isinstance(value, list):
        assert [type(v) for v in got] == [type(v) for v in value]


@pytest.mark.parametrize("item, words", [
    ("s.enabled=maybe", ("true or false", "'maybe'")), ("s.enabled=2", ("true or false", "'2'")),
    ("s.enabled=[true]", ("true or false",)),
    ("s.velocity=abc", ("a number", "'abc'")), ("s.velocity=true", ("a number", "'true'")),
    ("s.velocity=[1]", ("a number",)), ("s.velocity=", ("a number", "''")),
    ("s.update_iters=2.5", ("an integer", "'2.5'")), ("s.update_iters=2.0", ("an integer",)),
    ("s.update_iters=True", ("an integer", "'True'")), ("s.update_iters=1e3", ("an integer",)),
    ("s.scales=abc", ("a list of integers", "'abc'")), ("s.scales=4", ("a list of integers", "'4'")),
    ("s.scales=[4.5, 2]", ("a list of integers",)), ("s.scales=4,x", ("a list of integers", "'4,x'")),
    ("s.scales=4,,2", ("a list of integers",)), ("s.sigmas=abc", ("a list of numbers",)),
    ("s.names=[1, 2]", ("a list of strings",)), ("s.names=word", ("a list of strings",)),
    ("s.grid=1,2", ("a list of lists",)),
    ("s.nested=1", ("section",)), ("s.nested={k = 2.0}", ("section",)), ("s=1", ("section",)),
])
def test_overrides_of_another_type_are_one_clear_error(item, words):
    _refused(TYPED, item, *words)


def _toml_text(v) -> str:
    """A value as TOML writes it (what a user copies from a config file)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        return repr(v) if v == v and abs(v) != float("inf") else str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_text(x) for x in v) + "]"
    return str(v)


def _leaves(node, prefix=()):
    for k, v in node.items():
        if isinstance(v, dict):
            yield from _leaves(v, prefix + (k,))
        else:
            yield ".".join(prefix + (k,)), v


def test_every_shipped_default_round_trips():
    """``--set KEY=<its own value>`` gives the default back (same value, same types) for every key of every
    config, written as TOML, as Python writes it, and (strings, flat lists) bare."""
    from torchtrack.core import load_config
    from torchtrack.core.config import CONFIG_DIR

    files = sorted(CONFIG_DIR.glob("*.toml"))
    assert {f.name for f in files} >= {"track.toml", "priors.toml", "retrieval.toml", "recording.toml",
                                       "s4_synth.toml"}
    n = 0
    for f in files:
        cfg = load_config(f, f.name)
        for key, v in _leaves(cfg):
            forms = [_toml_text(v)]
            if isinstance(v, (bool, int, float)):
                forms.append(str(v))                                     # True, 4, 0.5
            if isinstance(v, str) and v == v.strip():
                forms.append(v)                                          # a bare word
            if isinstance(v, list) and v and not any(isinstance(x, (list, dict)) for x in v):
                forms.append(",".join(x if isinstance(x, str) else _toml_text(x) for x in v) + ("," * (len(v) == 1)))
            for text in forms:
                got = _set(cfg, f"{key}={text}")
                assert got == v and type(got) is type(v), (f.name, key, text, got)
                if isinstance(v, list):
                    assert [type(x) for x in got] == [type(x) for x in v], (f.name, key, text)
                n += 1
    assert n > 300


def test_recording_floor_height_takes_auto_or_metres():
    from torchtrack.core import load_config

    cfg = load_config(None, "recording.toml")
    assert _set(cfg, "recording.floor_height=auto") == "auto"
    assert _set(cfg, "recording.floor_height=0.0") == 0.0 and _set(cfg, "recording.floor_height=-.1") == -0.1
    assert _set(cfg, "recording.up_axis=-y") == "-y"
    track = load_config(None, "track.toml")
    assert _set(track, "surface.offset=auto") == "auto" and _set(track, "surface.offset=0.015") == 0.015
    assert _set(track, "surface.offset=0") == 0.0 and type(_set(track, "surface.offset=0")) is float


def test_merge_config_checks_types_and_names_the_file():
    from torchtrack.core import load_config, merge_config

    track = load_config(None, "track.toml")
    src = "configs/recording.toml [track]"
    out = merge_config(track, {"tracker": {"velocity": 1, "update_iters": 3},
                               "region": {"link_scale": {"left_wrist": 1}}}, src)
    assert out["tracker"]["velocity"] == 1.0 and type(out["tracker"]["velocity"]) is float
    assert out["tracker"]["update_iters"] == 3
    assert out["region"]["link_scale"] == {**track["region"]["link_scale"], "left_wrist": 1.0}   # merged, not replaced
    assert track["tracker"]["velocity"] == 0.5                                                  # a copy
    for upd, field, words in (({"tracker": {"update_iters": 2.5}}, "tracker.update_iters", ("an integer", "2.5")),
                              ({"tracker": {"velocity": "fast"}}, "tracker.velocity", ("a number", "'fast'")),
                              ({"colour": {"local_bg": 1}}, "colour.local_bg", ("true or false",)),
                              ({"region": {"scales": [4.5]}}, "region.scales", ("a list of integers",)),
                              ({"region": {"link_scale": 2.0}}, "region.link_scale", ("section",)),
                              ({"tracker": {"nope": 1}}, "tracker.nope", ("unknown config key",)),
                              ({"nope": {"a": 1}}, "nope", ("unknown config section",))):
        with pytest.raises(InputError) as ei:
            merge_config(track, upd, src)
        assert ei.value.source == src and ei.value.field == field, str(ei.value)
        assert all(w in ei.value.problem for w in words), str(ei.value)
    # the shipped recording settings over the shipped tracker settings, as `track REC` and `init` merge them
    rec = load_config(None, "recording.toml")
    merged = merge_config(track, rec["track"], src)
    assert merged["tracker"]["temporal_sigma_deg"] == rec["track"]["tracker"]["temporal_sigma_deg"]


def test_atomic_writes_get_ordinary_permissions(tmp_path):
    """Outputs are written through a private temporary file but end with the mode a plain open() gives."""
    import os

    from torchtrack.core import atomic_write_bytes

    mask = os.umask(0)
    os.umask(mask)
    path = atomic_write_bytes(tmp_path / "out.bin", b"x")
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask


def test_true_runs():
    from torchtrack.core import true_runs

    flags = [1, 1, 0, 1, 1, 1, 0, 0, 1]
    assert true_runs(flags) == [(0, 1), (3, 5), (8, 8)]
    assert true_runs(flags, 2) == [(0, 1), (3, 5)] and true_runs(flags, 3) == [(3, 5)]
    assert true_runs([]) == [] and true_runs([False, False]) == [] and true_runs([True] * 4, 5) == []

import json

import numpy as np
import pytest
import torch

from torchtrack.core import InputError, apply_overrides, atomic_dir, atomic_write_json, check_finite, check_shape


def test_check_shape_accepts_and_rejects():
    check_shape(torch.zeros(2, 3, 3), (None, 3, 3), "K")
    check_shape(torch.zeros(5, 2, 3), (..., 3), "x")
    with pytest.raises(InputError, match=r"cams.json: K: expected shape \(3, 3\)"):
        check_shape(np.zeros((3, 4)), (3, 3), "K", "cams.json")


def test_check_finite():
    with pytest.raises(InputError, match="pose: contains NaN"):
        check_finite(torch.tensor([0.0, float("nan")]), "pose")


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
    cfg = {"a": {"b": 1, "c": "x"}}
    out = apply_overrides(cfg, ["a.b=2.5", "a.c=hello"])
    assert out == {"a": {"b": 2.5, "c": "hello"}} and cfg["a"]["b"] == 1
    with pytest.raises(InputError, match="unknown config key"):
        apply_overrides(cfg, ["a.zz=1"])


def test_atomic_writes_get_ordinary_permissions(tmp_path):
    """Outputs are written through a private temporary file but end with the mode a plain open() gives."""
    import os

    from torchtrack.core import atomic_write_bytes

    mask = os.umask(0)
    os.umask(mask)
    path = atomic_write_bytes(tmp_path / "out.bin", b"x")
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask

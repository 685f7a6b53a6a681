"""The installable package: ``pip install .`` (not editable) ships the default configs and the assets inside
``torchtrack/`` and the code finds them there (importlib.resources), with the repository nowhere on the path.

The wheel is built from a copy of the source (pyproject.toml, README.md, torchtrack/) so that the build's
``build/`` and ``*.egg-info`` stay out of the working tree; about 5 s in all."""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import torchtrack

REPO = Path(__file__).resolve().parents[1]
DATA_DIRS = ("configs", "assets")


def _cannot_build_wheels() -> str | None:
    """Why this interpreter cannot build a wheel without network or build isolation (None: it can)."""
    if importlib.util.find_spec("pip") is None:
        return "pip is not installed"
    if importlib.util.find_spec("setuptools") is None:
        return "setuptools is not installed"
    found = importlib.metadata.version("setuptools")     # not imported here: it would fight an imported distutils
    version = tuple(int(x) for x in re.findall(r"\d+", found)[:2])
    if version < (70, 1) and importlib.util.find_spec("wheel") is None:   # bdist_wheel moved into setuptools 70.1
        return f"setuptools {found} needs the 'wheel' package to build wheels"
    return None


def _data_files() -> list[str]:
    """The package-data files of the source tree, as wheel paths (``torchtrack/configs/track.toml``...)."""
    pkg = REPO / "torchtrack"
    files = [p for d in DATA_DIRS for p in (pkg / d).rglob("*")
             if p.is_file() and "__pycache__" not in p.parts and not p.name.startswith(".")]
    return sorted(p.relative_to(REPO).as_posix() for p in files)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    why = _cannot_build_wheels()
    if why:
        pytest.skip(f"cannot build a wheel here: {why}")
    tmp = tmp_path_factory.mktemp("packaging")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    shutil.copytree(REPO / "torchtrack", src / "torchtrack", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    out = tmp / "wheels"
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                          "--disable-pip-version-check", "-q", "-w", str(out), str(src)],
                         capture_output=True, text=True, cwd=tmp, timeout=180)
    assert res.returncode == 0, res.stdout + res.stderr
    wheels = sorted(out.glob("torchtrack-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def test_source_tree_has_the_data():
    """The configs and assets live in the package; the top-level names of a clone link to them."""
    names = _data_files()
    for want in ("torchtrack/configs/track.toml", "torchtrack/configs/retrieval.toml",
                 "torchtrack/configs/priors.toml", "torchtrack/configs/recording.toml",
                 "torchtrack/configs/s4_synth.toml", "torchtrack/assets/humanoid.urdf",
                 "torchtrack/assets/humanoid.rig.json", "torchtrack/assets/templates.json"):
        assert want in names
    for d in DATA_DIRS:
        link = REPO / d
        if link.exists():     # a clone (an sdist or an installed tree has no top-level links)
            assert link.resolve() == (REPO / "torchtrack" / d).resolve(), f"{d}/ should link to torchtrack/{d}"


def test_paths_are_inside_the_imported_package():
    from torchtrack.core.config import CONFIG_DIR
    from torchtrack.retrieval.database import DEFAULT_PATH
    from torchtrack.rig.rig import ASSETS, DEFAULT_URDF
    pkg = Path(torchtrack.__file__).resolve().parent
    assert CONFIG_DIR.resolve() == pkg / "configs"
    assert ASSETS.resolve() == pkg / "assets"
    assert DEFAULT_URDF.resolve().parent == pkg / "assets" and DEFAULT_PATH.resolve().parent == pkg / "assets"


def test_wheel_ships_every_config_and_asset(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        missing = [f for f in _data_files() if f not in names]
        assert not missing, f"not in {wheel.name}: {missing}"
        for f in _data_files():
            assert z.read(f) == (REPO / f).read_bytes(), f
        assert "torchtrack/cli.py" in names


PROBE = """
import json, torchtrack
from pathlib import Path
from torchtrack.core.config import CONFIG_DIR, load_config
from torchtrack.retrieval.database import DEFAULT_PATH, load_database
from torchtrack.rig import Rig
from torchtrack.rig.rig import ASSETS, DEFAULT_URDF
cfg = load_config(None, "track.toml")
rig = Rig.load()
db = load_database(None)
print(json.dumps({"pkg": str(Path(torchtrack.__file__).resolve().parent), "configs": str(CONFIG_DIR.resolve()),
                  "assets": str(ASSETS.resolve()), "urdf": str(DEFAULT_URDF.resolve()),
                  "templates": str(DEFAULT_PATH.resolve()), "sections": sorted(cfg), "n_params": len(rig.param_names),
                  "n_templates": len(db.templates)}))
"""


def test_installed_wheel_finds_its_data(wheel, tmp_path):
    """The wheel unpacked alone on the path (an install of it), run outside the repository: the default configs,
    the rig and the template database load from the installed package."""
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["PYTHONPATH"] = str(site)       # ahead of the dev environment's (editable) torchtrack
    res = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, cwd=tmp_path,
                         timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    got = json.loads(res.stdout.strip().splitlines()[-1])
    pkg = (site / "torchtrack").resolve()
    assert got["pkg"] == str(pkg), "torchtrack was not imported from the installed wheel"
    assert got["configs"] == str(pkg / "configs") and got["assets"] == str(pkg / "assets")
    assert got["urdf"] == str(pkg / "assets" / "humanoid.urdf")
    assert got["templates"] == str(pkg / "assets" / "templates.json")
    assert "tracker" in got["sections"]
    assert got["n_params"] == 34 and got["n_templates"] == 22

"""Compiled kernels (``torchtrack.core.kernels``): the switch, the fall-back to eager code, and the region
modality's compiled line distributions, line targets and residuals against the eager ones on a rendered scene."""

import warnings

import pytest
import torch

from torchtrack.core import kernels
from torchtrack.tracking.colour import ColourConfig
from torchtrack.tracking.modalities.region import RegionModality, contour_residuals, line_distribution, line_targets

from scenes import make_scene
from test_region import small_region_config


@pytest.fixture(scope="module")
def scene():
    return make_scene()


def _plain(x, y):
    return x * 2 + y


def test_kernel_is_the_function_itself_when_off(monkeypatch):
    assert kernels.kernel(_plain, enabled=False) is _plain
    monkeypatch.setenv("TORCHTRACK_COMPILE", "0")
    assert kernels.kernel(_plain) is _plain and not kernels.compile_enabled()
    monkeypatch.setenv("TORCHTRACK_COMPILE", "1")
    assert kernels.compile_enabled() and not kernels.compile_enabled(False)


class _FakeInductorError(Exception):
    """Stands for an error of inductor's code generation (its class lives in torch._inductor)."""


_FakeInductorError.__module__ = "torch._inductor.exc"


def test_a_kernel_whose_compilation_fails_warns_once_and_runs_eagerly(monkeypatch):
    monkeypatch.setenv("TORCHTRACK_COMPILE", "1")
    calls = []

    def broken_compile(fn, **kw):
        def run(*a):
            calls.append(a)
            raise _FakeInductorError("C++ compile error")
        return run

    def add(x, y):
        return x + y

    monkeypatch.setattr(kernels.torch, "compile", broken_compile)
    k = kernels.kernel(add)
    x = torch.arange(3.0)
    with pytest.warns(RuntimeWarning, match="compiling add failed .*eagerly"):
        assert torch.equal(k(x, x), 2 * x)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert torch.equal(k(x, 1.0), x + 1)                       # eager now, no second warning
        assert kernels.kernel(add) is add
    assert len(calls) == 1


def test_an_error_of_the_inputs_raises_as_without_compilation(monkeypatch):
    monkeypatch.setenv("TORCHTRACK_COMPILE", "1")

    def fails_in_tracing(fn, **kw):
        def run(*a):
            raise _FakeInductorError("shape mismatch while tracing")
        return run

    def mul(x, y):
        return x * y

    monkeypatch.setattr(kernels.torch, "compile", fails_in_tracing)
    k = kernels.kernel(mul)
    with pytest.raises(RuntimeError, match="size of tensor"):
        k(torch.ones(3), torch.ones(4))
    assert mul not in kernels._FAILED, "an input error does not switch compilation off"


def test_compiled_line_distributions_and_residuals_equal_the_eager_ones(scene, monkeypatch):
    """The modality's compiled kernels (``compile=True``) against the same functions run eagerly, on the lines
    (their distributions and targets) and residuals of a perturbed pose, at a coarse scale (several samples per
    segment) and at the finest (one)."""
    monkeypatch.setenv("TORCHTRACK_COMPILE", "1")
    rig, cams, renderer, bg, pose, img = scene
    mod = RegionModality(rig, cams, small_region_config(scales=(4, 1), lines_per_link=12, compile=True),
                         ColourConfig(bg_band_px=12), renderer=renderer)
    mod.set_images(img[None])
    mod.update_colours(pose[None], reset=True)
    p = pose.clone()
    p[[0, 3, 15, 22]] += torch.tensor([0.02, 0.05, -0.1, 0.1])
    seen = []
    real = kernels.kernel

    def spy(fn, enabled=True):
        k = real(fn, enabled)
        assert k is not fn, f"{fn.__name__} runs eagerly"

        def call(*a):
            out = k(*a)
            seen.append((fn, a, out))
            return out
        return call

    monkeypatch.setattr("torchtrack.tracking.modalities.region.kernel", spy)
    for it in (0, 1):
        mod.set_iteration(it)
        mod.update_correspondences(p[None])
        p64 = p.double()[None]
        mod.residuals(p64)
        mod.residuals(p64, with_jacobian=False)
    assert [fn for fn, _, _ in seen] == [line_distribution, line_targets, contour_residuals, contour_residuals] * 2
    assert {a[16] for fn, a, _ in seen if fn is line_distribution} == {4, 1}, "samples per segment"
    for fn, args, out in seen:
        ref = fn(*args)
        for got, want in zip(out, ref):
            if want is None:
                assert got is None
                continue
            assert got.dtype == want.dtype and got.shape == want.shape
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5 * (1 + want.abs().max().item()))

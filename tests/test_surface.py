"""tracking/surface.py: the parabola's peak, and the surface offset found from a first frame rendered with a known
one (``Rig.with_surface_offset``)."""

import pytest
import torch

from torchtrack.rig import Rig
from torchtrack.tracking.surface import estimate_surface_offset, parabola_peak

from scenes import base_pose, make_backgrounds, make_cameras, render_subject
from test_tracker import small_configs


def test_parabola_peak_recovers_the_vertex_and_keeps_the_ends():
    x = (0.0, 0.5, 1.5, 2.0)
    y = tuple(-(v - 1.2) ** 2 + 3 for v in x)
    assert parabola_peak(x, y) == pytest.approx(1.2, abs=1e-12)     # unequal spacing around the best point
    assert parabola_peak((0.0, 1.0, 2.0), (5.0, 4.0, 1.0)) == 0.0   # best at an end: the grid point itself
    assert parabola_peak((0.0, 1.0, 2.0), (1.0, 2.0, 2.0)) == pytest.approx(1.5)
    assert parabola_peak((0.0, 1.0, 2.0), (0.0, 1.0, 9.0)) == 2.0
    with pytest.raises(ValueError):
        parabola_peak((0.0, 1.0), (1.0,))


@pytest.fixture(scope="module")
def scene400():
    """A 400×300 four-view scene (about 1.2 px per cm on the subject, as S4-synth's 656×490)."""
    from torchtrack.render import Renderer

    torch.set_num_threads(1)
    cams = make_cameras(400, 300)
    rig = Rig.load()
    return rig, cams, Renderer(400, 300), make_backgrounds(cams), base_pose(rig)


@pytest.mark.parametrize("true_offset", [0.0, 0.02])
def test_the_offset_of_the_rendered_subject_is_found(scene400, true_offset):
    rig, cams, renderer, bg, pose = scene400
    images = render_subject(rig.with_surface_offset(true_offset), cams, pose, bg, renderer)
    grid = [-0.01, 0.0, 0.01, 0.02, 0.03, 0.04]
    fit = estimate_surface_offset(rig, cams, images[None], pose[None], small_configs(4), grid)
    assert fit.grid == tuple(grid) and len(fit.scores) == len(grid)
    assert fit.offset == pytest.approx(true_offset, abs=0.006)
    assert fit.to_dict()["offset_m"] == fit.offset


@pytest.mark.parametrize("true_offset", [0.0, 0.02])
def test_without_the_colour_blur_the_offset_is_found_at_low_resolution(true_offset):
    """At 200×150 (0.65 px per cm) the pre-filter's blur moves the estimate outward by about a pixel; on the raw
    images ([surface] blur = false) it is found."""
    import dataclasses

    from torchtrack.render import Renderer

    torch.set_num_threads(1)
    cams, rig = make_cameras(200, 150), Rig.load()
    pose = base_pose(rig)
    with Renderer(200, 150) as renderer:
        images = render_subject(rig.with_surface_offset(true_offset), cams, pose, make_backgrounds(cams), renderer)
    tc, rc, cc = small_configs(4)
    grid = [-0.01, 0.0, 0.01, 0.02, 0.03, 0.04]
    raw = estimate_surface_offset(rig, cams, images[None], pose[None], (tc, rc, dataclasses.replace(cc, blur_sigma=0.0)),
                                  grid)
    assert raw.offset == pytest.approx(true_offset, abs=0.003)
    blurred = estimate_surface_offset(rig, cams, images[None], pose[None], (tc, rc, cc), grid)
    assert blurred.offset > raw.offset + 0.002                      # the bias the blur brings


def test_the_grid_must_increase(scene400):
    rig, cams, renderer, bg, pose = scene400
    with pytest.raises(ValueError, match="increasing"):
        estimate_surface_offset(rig, cams, torch.zeros(1, 4, 300, 400, 3, dtype=torch.uint8), pose[None],
                                small_configs(4), [0.01, 0.0])

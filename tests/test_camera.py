import copy
import json
import math

import pytest
import torch

from torchtrack.camera import (Camera, CameraSet, incidence_residual, load_cameras, look_at, plucker_lines,
                               save_cameras)
from torchtrack.core import InputError


def make_cams():
    K = [[610.0, 0.3, 320.7], [0.0, 605.0, 241.2], [0.0, 0.0, 1.0]]
    a = look_at((3.0, 2.5, 2.2), (0.0, 0.0, 1.0), K=K, width=656, height=490, name="c0")
    b = look_at((-2.8, 3.1, 2.4), (0.2, 0.1, 0.9), fov=math.radians(60), width=656, height=490, name="c1")
    return [a, b]


def test_look_at_orientation_and_centre():
    cam = look_at((3.0, 0.0, 1.0), (0.0, 0.0, 1.0), fov=math.radians(90), width=101, height=81, name="c")
    assert torch.allclose(cam.center, torch.tensor([3.0, 0.0, 1.0]), atol=1e-6)
    # The target projects onto the principal point, a higher point above it (v smaller); looking along −x
    # with z up, world +y is on the right (u larger).
    uv, d = cam.project(torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 1.0, 1.0]]))
    assert torch.allclose(uv[0], torch.tensor([50.0, 40.0]), atol=1e-4) and abs(d[0].item() - 3.0) < 1e-6
    assert uv[1, 1] < 40.0 and abs(uv[1, 0].item() - 50.0) < 1e-4
    assert uv[2, 0] > 50.0
    # fov: a point at the horizontal field edge lands half a pixel outside the outermost pixel centre.
    uv_edge, _ = cam.project(torch.tensor([[0.0, -3.0, 1.0]]))
    assert abs(uv_edge[0, 0].item() - (-0.5)) < 1e-3


def test_point_on_ray_has_zero_incidence_residual():
    torch.manual_seed(0)
    for cam in make_cams():
        uv = torch.rand(200, 2, dtype=torch.float64) * torch.tensor([656.0, 490.0], dtype=torch.float64)
        n, m = plucker_lines(cam, uv)
        origin, d = cam.pixel_rays(uv)
        assert torch.allclose(n.norm(dim=-1), torch.ones(200, dtype=torch.float64))
        lam = torch.rand(200, 1, dtype=torch.float64) * 10 + 0.1
        X = origin + lam * d
        assert incidence_residual(X, n, m).norm(dim=-1).max() < 1e-9
        # and the points on the ray project back onto the pixel
        uv2, depth = cam.project(X)
        assert torch.allclose(uv2, uv, atol=1e-7) and (depth > 0).all()


def test_incidence_residual_norm_is_distance_to_ray():
    torch.manual_seed(1)
    cam = make_cams()[0]
    uv = torch.rand(500, 2) * torch.tensor([656.0, 490.0])
    n, m = plucker_lines(cam, uv)
    X = torch.randn(500, 3) * 2.0
    # Independent: distance from X to the line through the centre and a second point of the ray (unproject).
    C = cam.center
    P = cam.unproject(uv, torch.full((500,), 2.0))
    foot_param = ((X - C) * (P - C)).sum(-1) / ((P - C) ** 2).sum(-1)
    foot = C + foot_param[:, None] * (P - C)
    dist = (X - foot).norm(dim=-1)
    r = incidence_residual(X, n, m)
    assert r.shape == (500, 3)
    assert torch.allclose(r.norm(dim=-1), dist, atol=1e-4, rtol=1e-4)


def test_project_unproject_round_trip_and_camera_set():
    torch.manual_seed(2)
    cams = make_cams()
    X = torch.randn(3, 7, 3) * 0.5 + torch.tensor([0.0, 0.0, 1.0])
    for cam in cams:
        uv, depth = cam.project(X)
        assert uv.shape == (3, 7, 2) and depth.shape == (3, 7)
        assert torch.allclose(cam.unproject(uv, depth), X, atol=1e-5)
    cs = CameraSet(cams)
    assert cs.K.shape == (2, 3, 3) and cs.R.shape == (2, 3, 3) and cs.t.shape == (2, 3)
    uv_all = cs.project(X)
    assert uv_all.shape == (3, 7, 2, 2)
    uv_all, d_all = cs.project_points(X)
    for c, cam in enumerate(cams):
        uv, depth = cam.project(X)
        assert torch.allclose(uv_all[..., c, :], uv, atol=1e-3)
        assert torch.allclose(d_all[..., c], depth, atol=1e-5)
    assert cs.image_size == (656, 490) and len(cs) == 2 and cs[1].name == "c1"


def test_save_load_round_trip(tmp_path):
    cams = make_cams()
    p = save_cameras(tmp_path / "cameras.json", cams, fps=60)
    loaded, fps = load_cameras(p)
    assert fps == 60.0 and [c.name for c in loaded] == ["c0", "c1"]
    for a, b in zip(cams, loaded):
        assert torch.equal(a._K64, b._K64) and torch.equal(a._R64, b._R64) and torch.equal(a._t64, b._t64)
        assert (a.width, a.height) == (b.width, b.height)


def _write_bad(tmp_path, mutate):
    doc = {"fps": 60.0, "cameras": [c.to_dict() for c in make_cams()] + [make_cams()[0].to_dict()]}
    doc["cameras"][2]["name"] = "c2"
    doc = copy.deepcopy(doc)
    mutate(doc)
    p = tmp_path / "cameras.json"
    p.write_text(json.dumps(doc) if not isinstance(doc, str) else doc)
    return p


@pytest.mark.parametrize("mutate, field, message", [
    (lambda d: d["cameras"][2].pop("K"), "cameras[2].K", "missing field"),
    (lambda d: d["cameras"][2].update(K=[[1, 0, 0], [0, 1, 0]]), "cameras[2].K", "3×3"),
    (lambda d: d["cameras"][2].update(K="abc"), "cameras[2].K", "array of numbers"),
    (lambda d: d["cameras"][2]["K"][0].__setitem__(0, -5.0), "cameras[2].K", "focal lengths must be positive"),
    (lambda d: d["cameras"][2]["K"][2].__setitem__(2, 2.0), "cameras[2].K", "bottom row"),
    (lambda d: d["cameras"][2]["R"][0].__setitem__(0, 1.1), "cameras[2].R", "not a rotation"),
    (lambda d: d["cameras"][2].update(R=[[-1, 0, 0], [0, 1, 0], [0, 0, 1]]), "cameras[2].R", "det"),
    (lambda d: d["cameras"][2].update(t=[0.0, 1.0]), "cameras[2].t", "length-3"),
    (lambda d: d["cameras"][2]["t"].__setitem__(1, float("nan")), "cameras[2].t", "NaN"),
    (lambda d: d["cameras"][2].update(width=656.5), "cameras[2].width", "positive integer"),
    (lambda d: d["cameras"][2].update(height=0), "cameras[2].height", "positive integer"),
    (lambda d: d["cameras"][2].update(name="c0"), "cameras[2].name", "duplicate"),
    (lambda d: d.pop("fps"), "fps", "missing field"),
    (lambda d: d.update(fps=-1), "fps", "positive number"),
    (lambda d: d.update(cameras=[]), "cameras", "non-empty"),
])
def test_load_cameras_validation(tmp_path, mutate, field, message):
    p = _write_bad(tmp_path, mutate)
    with pytest.raises(InputError) as ei:
        load_cameras(p)
    assert ei.value.source == str(p) and ei.value.field == field
    assert message in str(ei.value) and str(p) in str(ei.value)


def test_load_cameras_unreadable_json(tmp_path):
    p = tmp_path / "cameras.json"
    p.write_text('{"fps": 60, "cameras": [')
    with pytest.raises(InputError, match="not readable JSON") as ei:
        load_cameras(p)
    assert ei.value.source == str(p)
    with pytest.raises(InputError, match="file not found"):
        load_cameras(tmp_path / "nope.json")


def test_camera_constructor_validates():
    with pytest.raises(InputError, match="not a rotation"):
        Camera("x", torch.eye(3), torch.eye(3) * 2, torch.zeros(3), 10, 10)
    with pytest.raises(InputError, match="shape"):
        make_cams()[0].project(torch.zeros(4, 2))
    with pytest.raises(InputError, match="duplicate"):
        CameraSet([make_cams()[0], make_cams()[0]])

import math

import numpy as np
import pytest
import torch
import trimesh

from torchtrack.camera import Camera, look_at
from torchtrack.core import InputError
from torchtrack.render import Renderer, surface_points

W, H = 160, 120


@pytest.fixture(scope="module")
def renderer():
    try:
        r = Renderer(W, H)
    except RuntimeError as e:  # pragma: no cover - only where EGL is truly missing
        pytest.skip(f"no headless EGL context: {e}")
    yield r
    r.release()


@pytest.fixture(scope="module")
def figure():
    """A crude figure of overlapping capsules and spheres (≈3k triangles), so that there are self-occlusions."""
    parts = []
    def capsule(a, b, r):
        a, b = np.asarray(a, float), np.asarray(b, float)
        cap = trimesh.creation.capsule(height=np.linalg.norm(b - a), radius=r, count=[12, 12])
        T = trimesh.geometry.align_vectors([0, 0, 1], (b - a) / np.linalg.norm(b - a))
        T[:3, 3] = (a + b) / 2
        cap.apply_transform(T)
        parts.append(cap)
    capsule([0, 0, 0.9], [0, 0, 1.4], 0.15)                          # torso
    capsule([0.1, -0.1, 0.9], [0.15, -0.1, 0.1], 0.07)               # legs
    capsule([-0.1, 0.1, 0.9], [-0.05, 0.1, 0.1], 0.07)
    capsule([0, -0.2, 1.35], [0.35, -0.35, 1.0], 0.05)               # arms, one in front of the torso
    capsule([0, 0.2, 1.35], [0.3, 0.05, 1.1], 0.05)
    head = trimesh.creation.icosphere(subdivisions=2, radius=0.11)
    head.apply_translation([0, 0, 1.65])
    parts.append(head)
    mesh = trimesh.util.concatenate(parts)
    return mesh, torch.tensor(mesh.vertices, dtype=torch.float32), torch.tensor(mesh.faces, dtype=torch.long)


def cameras():
    K = [[150.0, 0.0, 83.3], [0.0, 148.0, 57.6], [0.0, 0.0, 1.0]]   # off-centre principal point, fx ≠ fy
    return [look_at((2.2, 1.4, 1.5), (0.0, 0.0, 0.85), K=K, width=W, height=H, name="a"),
            look_at((-1.0, -2.3, 1.2), (0.05, 0.0, 0.9), fov=math.radians(55), width=W, height=H, name="b")]


def ray_cast(mesh, cam):
    """Independent reference: trimesh ray casting of every pixel-centre ray → (hit (H,W), tri (H,W), z (H,W))."""
    v, u = np.mgrid[0:H, 0:W]
    uv = torch.tensor(np.stack([u, v], -1).reshape(-1, 2), dtype=torch.float64)
    K, R, t = cam._K64.numpy(), cam._R64.numpy(), cam._t64.numpy()
    d_cam = np.linalg.solve(K, np.concatenate([uv.numpy(), np.ones((len(uv), 1))], 1).T).T
    d = d_cam @ R                                    # Rᵀ d_cam per row
    origin = -R.T @ t
    tri, ray, loc = mesh.ray.intersects_id(np.repeat(origin[None], len(d), 0), d, multiple_hits=True,
                                            return_locations=True)
    z = (loc - origin) @ R[2]                        # z_cam of each hit (R's third row is the optical axis)
    best_z = np.full(len(d), np.inf)
    best_tri = np.full(len(d), -1)
    order = np.argsort(-z)                           # write far to near: the nearest hit wins
    best_z[ray[order]] = z[order]
    best_tri[ray[order]] = tri[order]
    return (best_tri >= 0).reshape(H, W), best_tri.reshape(H, W), best_z.reshape(H, W)


def erode(mask, k=1):
    m = torch.as_tensor(mask)
    out = m.clone()
    for dv in range(-k, k + 1):
        for du in range(-k, k + 1):
            out &= torch.roll(m, (dv, du), (0, 1))
    out[:k] = out[-k:] = False
    out[:, :k] = out[:, -k:] = False
    return out


@pytest.fixture(scope="module")
def reference(figure, renderer):
    mesh, verts, faces = figure
    cams = cameras()
    out = renderer.render(verts, faces, cams)
    return cams, out, [ray_cast(mesh, cam) for cam in cams]


def test_silhouette_depth_and_tri_id_match_ray_casting(reference):
    cams, out, refs = reference
    for c, (hit, tri, z) in enumerate(refs):
        mask = out["mask"][c]
        hit = torch.from_numpy(hit)
        assert 1500 < hit.sum() < 0.7 * W * H          # the figure fills a good part of the view
        iou = (mask & hit).sum().item() / (mask | hit).sum().item()
        assert iou >= 0.99, f"view {c}: IoU {iou:.4f}"
        inner = erode(mask) & erode(hit)
        depth = out["depth"][c]
        err = (depth[inner] - torch.from_numpy(z).float()[inner]).abs()
        assert err.max() < 2e-3, f"view {c}: depth error {err.max():.2e} m"
        same_tri = (out["tri_id"][c][inner] == torch.from_numpy(tri)[inner]).float().mean().item()
        assert same_tri >= 0.98, f"view {c}: tri_id agreement {same_tri:.4f}"
        assert torch.isinf(depth[~mask]).all() and (out["tri_id"][c][~mask] == -1).all()
        assert (out["tri_id"][c][mask] >= 0).all()


def test_surface_points_are_the_ray_hits(reference, figure):
    _, verts, faces = figure
    cams, out, refs = reference
    for c in range(len(cams)):
        rows, cols = torch.nonzero(erode(out["mask"][c]), as_tuple=True)
        uv = torch.stack([cols, rows], 1).float()
        tri = out["tri_id"][c][rows, cols]
        sp = surface_points(cams, torch.full_like(rows, c), uv, tri, verts, faces)
        assert sp.valid.all()
        # on the pixel's ray, on the rendered depth, inside its triangle
        uv2, depth = cams[c].project(sp.X)
        assert (uv2 - uv).abs().max() < 1e-3
        assert (depth - out["depth"][c][rows, cols]).abs().max() < 2e-3
        assert (sp.depth - depth).abs().max() < 1e-4
        assert sp.bary.min() > -1e-3 and torch.allclose(sp.bary.sum(1), torch.ones(len(rows)))
        X_b = (sp.bary[:, :, None] * verts[faces[tri]]).sum(1)
        assert (X_b - sp.X).abs().max() < 1e-4
    sp = surface_points(cams, torch.tensor([0]), torch.tensor([[0.0, 0.0]]), torch.tensor([-1]), verts, faces)
    assert not sp.valid.any()


def test_projection_is_pixel_exact(renderer):
    """A screen-parallel quad whose corners project to non-integer pixel bounds covers exactly the pixel
    centres inside them: checks K (skew-free, principal point, fx ≠ fy), v down and pixel centres."""
    K = torch.tensor([[140.0, 0.0, 77.25], [0.0, 133.0, 61.75], [0.0, 0.0, 1.0]])
    cam = Camera("q", K, torch.eye(3), torch.tensor([0.1, -0.2, 0.3]), W, H)
    u0, u1, v0, v1, Z = 10.3, 31.7, 5.6, 20.2, 2.5
    corners = torch.tensor([[u0, v0], [u1, v0], [u1, v1], [u0, v1]], dtype=torch.float64)
    X = cam.unproject(corners, torch.full((4,), Z, dtype=torch.float64)).float()
    out = renderer.render(X, torch.tensor([[0, 1, 2], [0, 2, 3]]), [cam], colors=torch.ones(4, 3))
    expect = torch.zeros(H, W, dtype=torch.bool)
    expect[6:21, 11:32] = True                       # rows v = 6..20, columns u = 11..31
    assert torch.equal(out["mask"][0], expect)
    assert torch.allclose(out["depth"][0][expect], torch.tensor(Z), atol=1e-5)
    # headlight Lambert shading: 255·(ambient + (1 − ambient)·cos), cos = angle between the quad's normal
    # (the optical axis) and the ray to the pixel
    rows, cols = torch.nonzero(expect, as_tuple=True)
    _, d = cam.pixel_rays(torch.stack([cols, rows], 1).double())
    shade = 255 * (renderer.ambient + (1 - renderer.ambient) * d[:, 2])
    got = out["rgb"][0][rows, cols].double()
    assert (got - shade[:, None]).abs().max() <= 1.5 and out["rgb"][0][~expect].max() == 0
    # and every mesh vertex of the quad lands where Camera.project says
    uv, _ = cam.project(X.double())
    assert torch.allclose(uv, corners, atol=1e-4)


def test_rgb_background_and_output_subsets(renderer, figure):
    _, verts, faces = figure
    cams = cameras()
    torch.manual_seed(0)
    bg = torch.randint(0, 256, (2, H, W, 3), dtype=torch.uint8)
    colors = torch.zeros(len(verts), 3)
    colors[:, 0] = 0.8
    full = renderer.render(verts, faces, cams, colors=colors, background=bg)
    m = full["mask"]
    assert torch.equal(full["rgb"][~m], bg[~m])
    assert (full["rgb"][m][:, 1:] == 0).all() and full["rgb"][m][:, 0].float().mean() > 60
    for outputs in [("mask",), ("depth",), ("tri_id",), ("rgb",), ("mask", "depth")]:
        part = renderer.render(verts, faces, cams, colors=colors, background=bg, outputs=outputs)
        assert set(part) == set(outputs)
        for k in outputs:
            assert torch.equal(part[k], full[k]), k
    # one view per framebuffer pass gives the same images as all views at once
    renderer.max_views, saved = 1, renderer.max_views
    try:
        single = renderer.render(verts, faces, cams, colors=colors, background=bg)
    finally:
        renderer.max_views = saved
    for k in ("mask", "tri_id", "rgb"):
        assert torch.equal(single[k], full[k]), k
    assert torch.allclose(single["depth"][m], full["depth"][m], atol=1e-5)


def test_window_equals_crop_of_full_render(renderer, figure):
    _, verts, faces = figure
    cams = cameras()
    full = renderer.render(verts, faces, cams, outputs=("depth", "tri_id", "rgb"))
    x0, y0, w, h = torch.tensor([37, 0]), torch.tensor([11, 60]), 90, 60       # one window touches the border
    part = renderer.render(verts, faces, cams, outputs=("depth", "tri_id", "rgb"), window=(x0, y0, w, h))
    for k in ("depth", "tri_id", "rgb"):
        assert part[k].shape[:3] == (2, h, w), k
        for c in range(2):
            crop = full[k][c, y0[c]:y0[c] + h, x0[c]:x0[c] + w]
            if k == "depth":   # interpolated in another window position: equal to float rounding
                assert torch.equal(crop.isinf(), part[k][c].isinf())
                fin = ~crop.isinf()
                assert torch.allclose(part[k][c][fin], crop[fin], atol=1e-5, rtol=0), (k, c)
            else:
                assert torch.equal(part[k][c], crop), (k, c)
    assert (part["tri_id"] >= 0).any()
    # and the render after a windowed one is whole again (the viewport and scissor are reset)
    again = renderer.render(verts, faces, cams, outputs=("tri_id",))
    assert torch.equal(again["tri_id"], full["tri_id"])
    with pytest.raises(InputError, match="window"):
        renderer.render(verts, faces, cams, window=(x0, y0, W, h))                # reaches past the border
    with pytest.raises(InputError, match="window"):
        renderer.render(verts, faces, cams, window=(x0[:1], y0, w, h))


def test_render_validation(renderer, figure):
    _, verts, faces = figure
    cams = cameras()
    with pytest.raises(InputError, match="differs from the renderer"):
        renderer.render(verts, faces, [look_at((3, 0, 1), (0, 0, 1), fov=1.0, width=W + 1, height=H)])
    with pytest.raises(InputError, match="faces"):
        renderer.render(verts, faces + len(verts), cams)
    with pytest.raises(InputError, match="outputs"):
        renderer.render(verts, faces, cams, outputs=("normals",))
    with pytest.raises(InputError, match="colors"):
        renderer.render(verts, faces, cams, colors=torch.full((len(verts), 3), 2.0))
    with pytest.raises(InputError, match="background"):
        renderer.render(verts, faces, cams, background=torch.zeros(1, H, W, 3, dtype=torch.uint8))
    with pytest.raises(InputError, match="vertices"):
        renderer.render(verts * float("nan"), faces, cams)


def test_back_face_culling_keeps_every_visible_triangle(figure, renderer):
    """On a closed, outward mesh seen from outside, drawing only the camera-facing triangles gives the same
    silhouette, depth and triangle ids (as the mesh's own indices), windowed too; an inward-wound copy of the
    same mesh loses its visible faces, which shows that the culling acts."""
    _, verts, faces = figure
    cams = cameras()
    full = renderer.render(verts, faces, cams, outputs=("depth", "tri_id"))
    culled = renderer.render(verts, faces, cams, outputs=("depth", "tri_id"), cull_back_faces=True)
    same = (full["tri_id"] == culled["tri_id"]).float().mean().item()
    assert same > 0.999, same                        # a few edge-on triangles at silhouette ties may differ
    fg = full["tri_id"] >= 0
    assert torch.equal(fg, culled["tri_id"] >= 0) or (fg != (culled["tri_id"] >= 0)).float().mean() < 1e-3
    assert torch.allclose(full["depth"][fg & (culled["tri_id"] == full["tri_id"])],
                          culled["depth"][fg & (culled["tri_id"] == full["tri_id"])])
    window = (torch.tensor([30, 20]), torch.tensor([10, 25]), 100, 80)
    win = renderer.render(verts, faces, cams, outputs=("tri_id",), window=window, cull_back_faces=True)["tri_id"]
    for c in range(2):
        x0, y0 = int(window[0][c]), int(window[1][c])
        crop = culled["tri_id"][c, y0:y0 + 80, x0:x0 + 100]
        assert (win[c] == crop).float().mean() > 0.999
    inward = renderer.render(verts, faces[:, [0, 2, 1]], cams, outputs=("tri_id",), cull_back_faces=True)
    seen = inward["tri_id"][fg]
    assert (seen < 0).float().mean() < 0.5 and (seen != full["tri_id"][fg]).float().mean() > 0.9


def test_renderers_of_one_thread_each_draw_into_their_own_context(renderer, figure):
    """A renderer created after another one, and another released, in the same thread: each still renders its
    own image (its context is made current for its GL calls)."""
    _, verts, faces = figure
    cams = cameras()
    before = renderer.render(verts, faces, cams, outputs=("depth", "tri_id"))
    other = Renderer(W, H)
    moved = verts + torch.tensor([0.3, 0.0, 0.0])
    other_first = other.render(moved, faces, cams, outputs=("tri_id",))["tri_id"]
    after = renderer.render(verts, faces, cams, outputs=("depth", "tri_id"))
    assert torch.equal(after["tri_id"], before["tri_id"]) and torch.equal(after["depth"], before["depth"])
    assert torch.equal(other.render(moved, faces, cams, outputs=("tri_id",))["tri_id"], other_first)
    assert not torch.equal(other_first, before["tri_id"])
    other.release()
    assert torch.equal(renderer.render(verts, faces, cams, outputs=("tri_id",))["tri_id"], before["tri_id"])

"""Region modality and colour models: contour selection, line distributions, residuals and their Jacobian,
on the rig mesh rendered over a textured background (small images)."""

import math

import pytest
import torch
import torch.nn.functional as F

from torchtrack.tracking.colour import (ColourConfig, ColourModel, dilate3, nearest_link, quantise_images,
                                       split_pixels)
from torchtrack.tracking.modalities.region import RegionConfig, RegionModality, contour_pixels

from scenes import W, make_scene

def small_region_config(**kw):
    s = W / 656
    base = dict(lines_per_link=24, segments=8, scales=(4, 2, 1, 1), sigmas=tuple(x * s for x in (15, 5, 3.5, 1.5)))
    base.update(kw)
    return RegionConfig(**base)


@pytest.fixture(scope="module")
def scene():
    return make_scene()


# ---------------------------------------------------------------------------------------------- contours
def test_contour_pixels_drop_edges_of_the_occluder():
    # link 0 (group 0, far) is a 6×6 square; link 1 (group 1, near) overlaps its right part; link 2 (group 0,
    # farther) touches link 0 on the left
    label = torch.full((1, 12, 16), -1)
    depth = torch.full((1, 12, 16), math.inf)
    label[0, 3:9, 4:10], depth[0, 3:9, 4:10] = 0, 2.0
    label[0, 3:9, 8:12], depth[0, 3:9, 8:12] = 1, 1.0
    label[0, 3:9, 1:4], depth[0, 3:9, 1:4] = 2, 3.0
    group = torch.tensor([0, 1, 0])[label.clamp_min(0)].masked_fill(label < 0, -1)
    is_c, outside = contour_pixels(label, group, depth, n_groups=2, depth_margin=0.1, inner="other_group")
    c = is_c[0]
    assert not c[5, 7], "link 0 pixel next to the nearer link 1 belongs to the occluder's edge"
    assert c[5, 8] and outside[0, 5, 8] == 0, "link 1's edge over the farther link 0 (other group) is a contour"
    assert not c[5, 4], "link 0 against the farther link 2 of the same group is no usable contour"
    assert c[3, 5] and outside[0, 3, 5] == 2, "silhouette edge: outer model = background (G = 2)"
    assert not c[5, 5], "interior pixel"
    is_c2, _ = contour_pixels(label, group, depth, n_groups=2, depth_margin=0.1, inner="none")
    assert not is_c2[0, 5, 8] and is_c2[0, 3, 9]


# ---------------------------------------------------------------------------------------------- colour
def test_colour_model_posterior_and_learning_rate():
    cfg = ColourConfig(bins=8, blur_sigma=0.0, smooth_sigma=0.0, bg_band_px=3, learn_fg=0.25, learn_bg=0.5)
    img = torch.zeros(1, 1, 20, 20, 3, dtype=torch.uint8)
    img[..., 0] = 200                                          # background red
    img[0, 0, 5:15, 5:15] = torch.tensor([20, 200, 20], dtype=torch.uint8)   # green square
    labels = torch.full((1, 1, 20, 20), -1)
    labels[0, 0, 5:15, 5:15] = 0
    cells = quantise_images(img, cfg)
    model = ColourModel(1, cfg)
    model.update(cells, labels, reset=True)
    pf = model.posterior(cells.reshape(1, 1, -1), torch.zeros(1, dtype=torch.long),
                         torch.zeros(1, 1, dtype=torch.long), torch.ones(1, 1, dtype=torch.long))[0, 0]
    pf = pf.reshape(20, 20)
    assert pf[10, 10] > 0.99 and pf[0, 0] < 0.01
    h0 = model.hist.clone()
    img2 = img.clone()
    img2[0, 0, 5:15, 5:15] = torch.tensor([20, 20, 200], dtype=torch.uint8)  # the square turns blue
    h_new, _ = model.estimate(quantise_images(img2, cfg), labels)
    model.update(quantise_images(img2, cfg), labels)
    torch.testing.assert_close(model.hist[0, 0, 0], 0.75 * h0[0, 0, 0] + 0.25 * h_new[0, 0, 0])
    torch.testing.assert_close(model.hist[0, 0, 1], 0.5 * h0[0, 0, 1] + 0.5 * h_new[0, 0, 1])


def test_foreground_models_keep_a_share_of_the_first_frame():
    """``first_frame_fg`` = β: the foreground rows used are (1 − β) h_t + β h_0, where h_t follows the recursion of
    the model without β; the background rows are untouched, and β = 0 is the model without it."""
    base = dict(bins=8, blur_sigma=0.0, smooth_sigma=0.0, bg_band_px=3, learn_fg=0.25, learn_bg=0.5)
    img = torch.zeros(1, 1, 20, 20, 3, dtype=torch.uint8)
    img[..., 0] = 200
    img[0, 0, 5:15, 5:15] = torch.tensor([20, 200, 20], dtype=torch.uint8)
    labels = torch.full((1, 1, 20, 20), -1)
    labels[0, 0, 5:15, 5:15] = 0
    frames = [quantise_images(img, ColourConfig(**base))]
    for colour in ([20, 20, 200], [200, 20, 200]):            # the square changes colour twice
        img2 = img.clone()
        img2[0, 0, 5:15, 5:15] = torch.tensor(colour, dtype=torch.uint8)
        frames.append(quantise_images(img2, ColourConfig(**base)))
    plain, kept = ColourModel(1, ColourConfig(**base)), ColourModel(1, ColourConfig(**base, first_frame_fg=0.3))
    for t, cells in enumerate(frames):
        plain.update(cells, labels, reset=t == 0)
        kept.update(cells, labels, reset=t == 0)
        if t == 0:
            h0 = plain.hist.clone()
            torch.testing.assert_close(kept.hist, h0)
    torch.testing.assert_close(kept.hist[0, 0, 0], 0.7 * plain.hist[0, 0, 0] + 0.3 * h0[0, 0, 0])
    torch.testing.assert_close(kept.hist[0, 0, 1], plain.hist[0, 0, 1])
    assert kept.hist[0, 0, 0].sum().item() == pytest.approx(1.0)
    zero = ColourModel(1, ColourConfig(**base, first_frame_fg=0.0))
    for t, cells in enumerate(frames):
        zero.update(cells, labels, reset=t == 0)
    assert torch.equal(zero.hist, plain.hist)
    with pytest.raises(ValueError, match="first_frame_fg"):
        ColourConfig(first_frame_fg=1.5)


@pytest.mark.parametrize("sigma", [0.5, 1.0])
def test_histogram_smoothing_is_a_separable_gaussian_with_replicate_border(sigma):

    from torchtrack.tracking.colour import _smooth3d

    bins = 6
    h = torch.rand(3, bins ** 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    r = max(1, int(round(2 * sigma)))
    k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=torch.float64) / sigma) ** 2)
    k = k / k.sum()
    ref = F.pad(h.reshape(3, 1, bins, bins, bins), (r,) * 6, mode="replicate")
    kernel = k[:, None, None] * k[None, :, None] * k[None, None, :]                 # the 3-D product kernel
    ref = F.conv3d(ref, kernel[None, None]).reshape(3, -1)
    torch.testing.assert_close(_smooth3d(h, bins, sigma), ref)


def test_histogram_smoothing_a_few_histograms_at_a_time_is_the_same_to_the_bit(monkeypatch):
    """``_smooth3d`` smooths the rows in chunks (here 64 of 16³ cells: four chunks, the last one short); all rows
    at once give the same values."""
    from torchtrack.tracking import colour

    h = torch.randint(0, 50, (200, 16 ** 3), generator=torch.Generator().manual_seed(2)).float()
    got = colour._smooth3d(h, 16, 0.5)
    monkeypatch.setattr(colour, "_SMOOTH_FLOATS", 1 << 30)
    assert torch.equal(got, colour._smooth3d(h, 16, 0.5))
    monkeypatch.setattr(colour, "_SMOOTH_FLOATS", 1)                # one row at a time
    assert torch.equal(got, colour._smooth3d(h, 16, 0.5))


def test_nearest_link_at_block_resolution():
    links = torch.full((1, 32, 64), -1)
    links[0, 8:16, 0:8] = 0
    links[0, 8:16, 56:64] = 1
    near = nearest_link(links, 2, radius_px=16)
    assert near[0, 12, 10] == 0 and near[0, 12, 53] == 1        # next to each link
    assert near[0, 12, 32] == -1                                  # farther than 16 px (2 blocks) from both
    assert (near[links >= 0] == links[links >= 0]).all()


def test_split_pixels_interior_and_band_by_their_definitions():
    """Interior: a foreground pixel whose four neighbours (itself beyond the image edge) carry its label; band: a
    background pixel off the silhouette's 3x3 dilation and within the band (8-px blocks); the rest -1."""
    g = torch.Generator().manual_seed(3)
    labels = torch.full((2, 45, 70), -1)
    labels[:, 10:30, 20:40] = torch.randint(0, 3, (2, 20, 20), generator=g)
    labels[:, 12:28, 22:38] = 1
    labels[1, 0:6, 0:9] = 2                                        # touches the image's edges
    out = split_pixels(labels, 3, 16)
    p = F.pad(labels[:, None].float(), (1, 1, 1, 1), mode="replicate")[:, 0]
    same = ((p[:, :-2, 1:-1] == labels) & (p[:, 2:, 1:-1] == labels) & (p[:, 1:-1, :-2] == labels)
            & (p[:, 1:-1, 2:] == labels))
    fg = labels >= 0
    torch.testing.assert_close(out[fg], torch.where(same, labels, -1)[fg])
    assert out[1, 0, 0] == 2 and out[1, 5, 8] == -1                # the edge counts as the same label
    band = out == 3
    assert band.any() and not (band & dilate3(fg)).any()
    assert band[0, 20, 45] and not band[0, 20, 60] and (out[~fg & ~band] == -1).all()


@pytest.mark.parametrize("narrow", [False, True])
def test_colour_counts_are_those_of_the_split(narrow):
    """The estimate's histograms count each used pixel once in its model's row and, with local rows, each band
    pixel also in the row of its nearest link (no smoothing, no prior, no pull towards the band: each row its
    own normalised counts), for every problem and view; int8 labels and int16 cells (the modality's) alike."""
    cfg = ColourConfig(bins=4, blur_sigma=0.0, smooth_sigma=0.0, prior=0.0, bg_band_px=8, local_prior_px=0.0)
    g = torch.Generator().manual_seed(1)
    B, C, H, W, G, L = 2, 2, 30, 56, 2, 3
    cells = torch.randint(-1, 64, (B, C, H, W), generator=g)
    groups = torch.full((B, C, H, W), -1)
    links = torch.full((B, C, H, W), -1)
    for b in range(B):
        for c in range(C):                                        # stripes of links 0, 1, 2, moved per view
            y, x = 6 + 2 * b + c, 9 + 3 * c
            links[b, c, y:y + 12, x:x + 30] = (torch.arange(30) // 10)[None].expand(12, 30)
    links[1, 1, 2:6, 48:54] = 2
    groups[links >= 0] = links[links >= 0] % G
    if narrow:
        cells, groups, links = cells.short(), groups.to(torch.int8), links.to(torch.int8)
    for n_links in (0, L):
        local = ColourConfig(**{**cfg.__dict__, "local_bg": n_links > 0})
        hist, n = ColourModel(G, local, n_links=n_links).estimate(cells, groups, links)
        assert hist.shape == (B, C, G + 1 + n_links, 64)
        for b in range(B):
            for c in range(C):
                model = split_pixels(groups[b, c][None].long(), G, 8)[0]
                near = nearest_link(links[b, c][None].long(), L, 8)[0]
                rows = [model == r for r in range(G + 1)] + [(model == G) & (near == l) for l in range(n_links)]
                for r, sel in enumerate(rows):
                    sel = sel & (cells[b, c] >= 0)
                    counts = torch.bincount(cells[b, c][sel].long(), minlength=64).float()
                    assert counts.sum() > 0 and n[b, c, r] == counts.sum()
                    torch.testing.assert_close(hist[b, c, r], counts / counts.sum())


def test_local_background_separates_what_a_band_wide_model_mixes():
    """Two links of one group over two backgrounds: left link over red, right link over blue. The band-wide
    background holds both colours; each local row holds (mostly) its own, so the colour of the *other*
    background is far less likely near a link than under the band-wide model."""
    cfg = ColourConfig(bins=8, blur_sigma=0.0, smooth_sigma=0.0, bg_band_px=8, local_prior_px=10.0)
    img = torch.zeros(1, 1, 40, 80, 3, dtype=torch.uint8)
    img[0, 0, :, :40] = torch.tensor([200, 20, 20], dtype=torch.uint8)
    img[0, 0, :, 40:] = torch.tensor([20, 20, 200], dtype=torch.uint8)
    groups = torch.full((1, 1, 40, 80), -1)
    links = torch.full((1, 1, 40, 80), -1)
    for l, (a, b) in enumerate(((8, 16), (64, 72))):
        groups[0, 0, 16:24, a:b] = 0
        links[0, 0, 16:24, a:b] = l
    img[groups >= 0] = torch.tensor([20, 200, 20], dtype=torch.uint8)
    cells = quantise_images(img, cfg)
    model = ColourModel(1, cfg, n_links=2)
    model.update(cells, groups, reset=True, links=links)
    assert model.hist.shape == (1, 1, 1 + 1 + 2, 8 ** 3)
    narrow = ColourModel(1, cfg, n_links=2)                       # the modality's int8 label crops: the same
    narrow.update(cells.short(), groups.to(torch.int8), reset=True, links=links.to(torch.int8))
    assert torch.equal(narrow.hist, model.hist)
    red, blue = int(cells[0, 0, 0, 0]), int(cells[0, 0, 0, 79])
    band, left, right = model.hist[0, 0, 1], model.hist[0, 0, 2], model.hist[0, 0, 3]
    assert band[red] > 0.2 and band[blue] > 0.2
    assert left[red] > 0.8 and left[blue] < 0.05 and right[blue] > 0.8 and right[red] < 0.05
    torch.testing.assert_close(model.bg_row(torch.tensor([0, 1])), torch.tensor([2, 3]))
    with pytest.raises(ValueError):
        model.estimate(cells, groups)                             # the local rows need the link labels
    off = ColourModel(1, ColourConfig(bins=8, local_bg=False), n_links=2)
    assert off.n_links == 0 and int(off.bg_row(torch.tensor(1))) == 1


# ---------------------------------------------------------------------------------------------- lines
def test_lines_find_the_contour_at_the_true_pose_and_point_to_a_shift(scene):
    rig, cams, renderer, bg, pose, img = scene
    mod = RegionModality(rig, cams, small_region_config(scales=(1,), sigmas=(0.5,)),
                         ColourConfig(bg_band_px=12, blur_sigma=0.0),
                         renderer=renderer)
    mod.set_images(img[None])
    mod.update_colours(pose[None], reset=True)
    mod.update_correspondences(pose[None])
    c = mod.corr
    v = c.valid[0]
    assert v.sum() > 600, "lines on every link in four views"
    assert c.mu[0][v].abs().median() <= 0.5, "at the true pose the contour is where the model is"
    # model moved by 4 cm along world x: image displacement of the true contour along each normal is known
    shifted = pose.clone()
    shifted[0] += 0.04
    mod.update_correspondences(shifted[None])
    c = mod.corr
    v = c.valid[0]
    cam = mod.slot_cam[v]
    X = rig.bound_points(shifted, mod.slot_rig_link[v], c.local[0][v])
    uv_model = torch.stack([cams[k].project(X[i])[0] for i, k in enumerate(cam.tolist())])
    uv_true = torch.stack([cams[k].project(X[i] - torch.tensor([0.04, 0, 0]))[0] for i, k in enumerate(cam.tolist())])
    expected = ((uv_true - uv_model) * c.normal[0][v]).sum(-1)
    mu = c.mu[0][v]
    strong = expected.abs() > 1.0
    agree = (torch.sign(mu[strong]) == torch.sign(expected[strong])).float().mean()
    assert agree > 0.75, f"only {agree:.2f} of the lines move towards the true contour"


def test_lines_in_chunks_are_the_lines_of_one_call(scene, monkeypatch):
    """The line distributions are computed a bounded number of samples at a time (``_LINE_SAMPLES``); in one
    call (the whole frame's lines) or a few lines per call, every line's mean and spread are the same, here for
    two problems (one shifted) and a coarse and a fine scale."""
    from torchtrack.tracking.modalities import region as region_mod

    rig, cams, renderer, bg, pose, img = scene
    shifted = pose.clone()
    shifted[0] += 0.03
    poses = torch.stack([pose, shifted])
    runs = []
    for samples in (1 << 30, 16 * 4 * 7):                           # one call; 7 lines per call at scale 4
        monkeypatch.setattr(region_mod, "_LINE_SAMPLES", samples)
        mod = RegionModality(rig, cams, small_region_config(), ColourConfig(bg_band_px=12), renderer=renderer)
        mod.set_images(img[None].expand(2, *img.shape))
        mod.update_colours(poses, reset=True)
        out = []
        for k in (0, 2):
            mod.set_iteration(k)
            mod.update_correspondences(poses)
            out.append((mod.corr.mu, mod.corr.sigma, mod.corr.valid))
        runs.append(out)
    assert runs[0][0][2].sum() > 1000
    for a, b in zip(*runs):
        for x, y in zip(a, b):
            assert torch.equal(x, y)


def test_the_coarse_mesh_finds_the_contour_of_the_fine_one(scene):
    """``mesh = "coarse"`` renders and fits the rig's shapes in fewer triangles: on images of the fine mesh its
    lines still find the contour where the model is at the true pose."""
    rig, cams, renderer, bg, pose, img = scene
    mod = RegionModality(rig, cams, small_region_config(scales=(1,), sigmas=(0.5,), mesh="coarse"),
                         ColourConfig(bg_band_px=12, blur_sigma=0.0), renderer=renderer)
    assert mod.mesh is rig.surface_mesh("coarse") and mod.faces.shape[0] < rig.mesh.faces.shape[0] / 2
    mod.set_images(img[None])
    mod.update_colours(pose[None], reset=True)
    mod.update_correspondences(pose[None])
    c = mod.corr
    v = c.valid[0]
    assert v.sum() > 600
    assert c.mu[0][v].abs().median() <= 0.5
    tri, _, _, _, verts = mod.render(pose[None])
    assert int(tri.max()) < mod.faces.shape[0] and verts.shape[1] == mod.mesh.vertices.shape[0]
    with pytest.raises(ValueError, match="region.mesh"):
        small_region_config(mesh="medium")


def test_an_iteration_without_render_moves_the_extracted_contour_with_the_pose(scene):
    """``rerender`` False for iteration 1: its lines are the extracted contour points of iteration 0, moved with
    their links; at the extraction's pose they are where they were, and at another pose at the projection of the
    same link-bound points, along the projected normal."""
    rig, cams, renderer, bg, pose, img = scene
    mod = RegionModality(rig, cams, small_region_config(rerender=(True, False)), ColourConfig(bg_band_px=12),
                         renderer=renderer)
    mod.set_images(img[None])
    mod.update_colours(pose[None], reset=True)
    mod.set_iteration(0)
    mod.update_correspondences(pose[None])
    first = mod.corr
    mod.set_iteration(1)
    mod.update_correspondences(pose[None])
    same = mod.corr
    v = first.valid[0]
    assert v.sum() > 600 and torch.equal(same.valid[0], v) and torch.equal(same.local, first.local)
    torch.testing.assert_close(same.uv[0][v], first.uv[0][v], atol=1e-3, rtol=0)
    torch.testing.assert_close(same.normal[0][v], first.normal[0][v], atol=1e-3, rtol=0)
    moved = pose.clone()
    moved[0] += 0.04
    moved[list(rig.param_names).index("left_knee")] -= 0.2
    mod.update_correspondences(moved[None])
    c = mod.corr
    v = c.valid[0]
    X = rig.bound_points(moved, mod.slot_rig_link[v], c.local[0][v])
    uv = torch.stack([cams[k].project(X[i])[0] for i, k in enumerate(mod.slot_cam[v].tolist())])
    torch.testing.assert_close(c.uv[0][v], uv.float(), atol=1e-3, rtol=0)
    assert (c.uv[0][v] - first.uv[0][v]).norm(dim=1).median() > 1.5, "the contour moved with the pose"
    torch.testing.assert_close(c.normal[0][v].norm(dim=1), torch.ones(int(v.sum())), atol=1e-5, rtol=0)
    # a new frame renders again at iteration 1 (no contour kept from the frame before)
    mod.set_images(img[None])
    mod.update_correspondences(moved[None])
    assert not torch.equal(mod.corr.uv[0][mod.corr.valid[0]][:50], c.uv[0][v][:50])


@pytest.mark.parametrize("kind", ["normal", "full"])
def test_residual_jacobian_matches_finite_differences(scene, kind):
    rig, cams, renderer, bg, pose, img = scene
    mod = RegionModality(rig, cams, small_region_config(residual=kind, lines_per_link=6), ColourConfig(bg_band_px=12),
                         renderer=renderer)
    mod.set_images(img[None])
    mod.update_colours(pose[None], reset=True)
    p = pose.clone()
    p[[0, 3, 15, 22]] += torch.tensor([0.02, 0.05, -0.1, 0.1])
    mod.update_correspondences(p[None])
    p64 = p.double()[None]
    res = mod.residuals(p64)
    assert res.group == (1 if kind == "normal" else 3)
    eps = 1e-6
    for j in (0, 2, 3, 5, 6, 12, 15, 22, 30):
        d = torch.zeros_like(p64)
        d[0, j] = eps
        fd = (mod.residuals(p64 + d, with_jacobian=False).r - mod.residuals(p64 - d, with_jacobian=False).r) / (2 * eps)
        torch.testing.assert_close(res.J[0, :, j], fd[0], atol=1e-5 * (1 + fd.abs().max().item()), rtol=1e-4)


def test_full_residual_norm_is_scaled_point_to_line_distance(scene):
    rig, cams, renderer, bg, pose, img = scene
    mod = RegionModality(rig, cams, small_region_config(residual="full", lines_per_link=6), ColourConfig(bg_band_px=12),
                         renderer=renderer)
    mod.set_images(img[None])
    mod.update_colours(pose[None], reset=True)
    mod.update_correspondences(pose[None])
    c = mod.corr
    v = c.valid[0]
    res = mod.residuals(pose[None]).r.reshape(1, -1, 3)[0][v]
    X = rig.bound_points(pose, mod.slot_rig_link[v], c.local[0][v])
    C = mod.cams.centers[mod.slot_cam[v]]
    n = c.n[0][v]
    d = (X - C) - ((X - C) * n).sum(-1, keepdim=True) * n          # perpendicular offset from the line
    torch.testing.assert_close(res.norm(dim=-1), c.scale[0][v] * d.norm(dim=-1), atol=1e-3, rtol=1e-3)
    # with the normal residual: the signed offset along the observed direction e, |r| ≤ the full distance
    mod.cfg.residual = "normal"
    r1 = mod.residuals(pose[None]).r[0][v]
    torch.testing.assert_close(r1, c.scale[0][v] * (d * c.e[0][v]).sum(-1), atol=1e-3, rtol=1e-3)


def test_dilate3_is_a_3x3_max_filter():
    gen = torch.Generator().manual_seed(0)
    m = torch.rand(3, 23, 31, generator=gen) > 0.95
    m[0, 0, 0] = m[1, -1, -1] = True                               # corners: outside counts as False
    ref = torch.nn.functional.max_pool2d(m[:, None].float(), 3, 1, 1)[:, 0] > 0
    assert torch.equal(dilate3(m), ref)


@pytest.mark.parametrize("shape", [(4, 3, 300, 260), (12, 3, 290, 270), (2, 3, 100, 90)])
@pytest.mark.parametrize("sigma", [1.0, 2.0])
def test_the_banded_blur_is_kornias_to_the_bit(shape, sigma):
    """The images' blur runs band by band (several bands of rows and of images here, with the y-taps' halo
    between them); kornia's blur gives the same values, also for an image small enough for kornia's own
    convolution path."""
    import kornia

    from torchtrack.tracking.colour import gaussian_blur

    g = torch.Generator().manual_seed(int(sigma) + shape[0])
    x = torch.randint(0, 256, shape, generator=g).float() / 255.0
    k = 2 * int(round(2.5 * sigma)) + 1
    want = kornia.filters.gaussian_blur2d(x, (k, k), (sigma, sigma), border_type="replicate")
    assert torch.equal(gaussian_blur(x, k, sigma), want)


@pytest.mark.parametrize("shape", [(40, 260, 270), (3, 300, 250), (2, 100, 90)])
@pytest.mark.parametrize("sigma,space", [(1.0, "rgb"), (2.0, "rgb"), (0.0, "rgb"), (1.0, "lab")])
def test_the_banded_quantisation_is_the_whole_images_to_the_bit(shape, sigma, space):
    """``quantise_images`` converts, blurs and quantises band by band (here several bands of images and of rows
    for the first shape, of rows for the second; the third is small enough for kornia's convolution path); done
    on the whole images in one pass each, with kornia's blur, the cells are the same."""
    import kornia

    g = torch.Generator().manual_seed(shape[0] + int(10 * sigma))
    img = torch.randint(0, 256, (*shape, 3), generator=g, dtype=torch.uint8)
    img[0, :40] = 255                                               # bins at both ends, and flat regions
    img[-1, :, :30] = 0
    cfg = ColourConfig(blur_sigma=sigma, space=space)
    x = img.permute(0, 3, 1, 2).contiguous().float() / 255.0
    if sigma > 0:
        k = 2 * int(round(2.5 * sigma)) + 1
        x = kornia.filters.gaussian_blur2d(x, (k, k), (sigma, sigma), border_type="replicate")
    if space == "lab":
        lab = kornia.color.rgb_to_lab(x.clamp(0, 1))
        x = torch.stack([lab[:, 0] / 100.0, (lab[:, 1] + 128.0) / 256.0, (lab[:, 2] + 128.0) / 256.0], 1)
    q = (x * cfg.bins).to(torch.int16).clamp_(0, cfg.bins - 1)
    want = (q[:, 0] * cfg.bins + q[:, 1]) * cfg.bins + q[:, 2]
    got = quantise_images(img, cfg, torch.int16)
    assert got.dtype == torch.int16 and torch.equal(got, want)
    assert torch.equal(quantise_images(img.reshape(1, *img.shape), cfg, torch.int16)[0], want)   # leading dims


def test_renders_of_a_frame_are_reused_for_the_same_pose_and_margin(scene):
    """The tracked pose is scored, checked and split for the colours from one render: a second ``render`` at
    the same pose and margin returns the kept one, another pose or margin renders anew, and new images drop
    what was kept."""
    rig, cams, renderer, bg, pose, img = scene
    mod = RegionModality(rig, cams, small_region_config(), ColourConfig(bg_band_px=12), renderer=renderer)
    mod.set_images(img[None])
    a = mod.render(pose[None], 5)
    assert mod.render(pose[None].clone(), 5) is a
    moved = pose.clone()
    moved[0] += 0.01
    b = mod.render(moved[None], 5)
    assert b is not a and mod.render(pose[None], 7) is not a
    assert mod.render(pose[None], 5) is a                          # still kept after two other renders
    fresh = RegionModality(rig, cams, small_region_config(), ColourConfig(bg_band_px=12), renderer=renderer)
    fresh.set_images(img[None])
    for x, y in zip(a[:4], fresh.render(pose[None], 5)[:4]):
        assert torch.equal(x, y)
    mod.set_images(img[None])
    assert mod.render(pose[None], 5) is not a


def test_a_render_without_depth_has_the_same_triangles_and_is_not_reused_for_depth(scene):
    """The split's render reads no depth (one read-back fewer): the same triangle ids and windows as a render
    with it; a kept render with depth serves one without, not the other way round."""
    rig, cams, renderer, bg, pose, img = scene
    mod = RegionModality(rig, cams, small_region_config(), ColourConfig(bg_band_px=12), renderer=renderer)
    mod.set_images(img[None])
    bare = mod.render(pose[None], 5, depth=False)
    assert bare[1] is None
    full = mod.render(pose[None], 5)
    assert full is not bare and full[1] is not None and full[1].shape == full[0].shape
    for x, y in zip(bare[2:4], full[2:4]):
        assert torch.equal(x, y)
    assert torch.equal(bare[0], full[0]) and bool((full[0] >= 0).any())
    mod.set_images(img[None])
    full = mod.render(pose[None], 5)
    assert mod.render(pose[None], 5, depth=False) is full
    assert mod.render_split(pose[None])[1] is None

"""Shared synthetic test scenes: the rig mesh in clothing colours, four cameras around it, blocky textured
backgrounds whose palette overlaps the clothing (small images)."""

import math

import torch

from torchtrack.camera import look_at

COLOURS = {"skin": [0.80, 0.62, 0.50], "shirt": [0.55, 0.25, 0.20], "trousers": [0.22, 0.26, 0.38],
           "shoes": [0.15, 0.13, 0.12]}
W, H = 200, 150


def make_cameras(width=W, height=H, n=4):
    f = 860.0 * width / 656
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    cams = []
    for i in range(n):
        a = math.pi / 4 + 2 * math.pi * i / n
        eye = torch.tensor([3.9 * math.cos(a), 3.3 * math.sin(a), 2.0], dtype=torch.float64)
        cams.append(look_at(eye, torch.tensor([0.0, 0.0, 0.85], dtype=torch.float64), K=K, width=width,
                            height=height, name=f"C{i + 1}"))
    return cams


def make_backgrounds(cams, seed=0):
    """Blocky textured backgrounds whose palette includes a shirt-like colour (colours overlap)."""
    g = torch.Generator().manual_seed(seed)
    C, h, w = len(cams), cams[0].height, cams[0].width
    pal = torch.tensor([[0.55, 0.52, 0.48], [0.35, 0.40, 0.30], [0.65, 0.60, 0.50], [0.30, 0.30, 0.33],
                        [0.70, 0.70, 0.72], [0.50, 0.30, 0.25]])
    idx = torch.randint(0, len(pal), (C, h // 8 + 1, w // 8 + 1), generator=g)
    img = pal[idx].repeat_interleave(8, 1).repeat_interleave(8, 2)[:, :h, :w]
    img = img + 0.05 * torch.randn(C, h, w, 3, generator=g)
    return (img.clamp(0, 1) * 255).round().to(torch.uint8)


def base_pose(rig):
    p = torch.zeros(rig.n_params)
    names = list(rig.param_names)
    for n, v in (("root_tz", 0.9), ("root_rz", 0.3), ("left_shoulder_x", 0.5), ("right_shoulder_x", -0.5),
                 ("left_hip_z", 0.3), ("right_knee", -0.4), ("left_elbow", 0.5), ("right_elbow", 0.3)):
        p[names.index(n)] = v
    return p


def render_subject(rig, cams, pose, bg, renderer):
    m = rig.mesh
    cols = torch.tensor([COLOURS[g] for g in m.group_names])[m.vertex_group]
    return renderer.render(rig.mesh_vertices(pose), m.faces, cams, colors=cols, background=bg, outputs=("rgb",))["rgb"]


def make_scene():
    """(rig, cameras, renderer, backgrounds, pose, images) of the base pose rendered in every view."""
    from torchtrack.render import Renderer
    from torchtrack.rig import Rig

    torch.set_num_threads(1)
    rig = Rig.load()
    cams = make_cameras()
    renderer = Renderer(W, H)
    bg = make_backgrounds(cams)
    pose = base_pose(rig)
    return rig, cams, renderer, bg, pose, render_subject(rig, cams, pose, bg, renderer)

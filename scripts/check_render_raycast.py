"""Full-resolution check of the renderer against trimesh ray casting (an independent method) on the bundled
rig's mesh: silhouette IoU, interior depth error and triangle-id agreement for one 656×490 view.

Usage: .venv/bin/python scripts/check_render_raycast.py [--out check_render_raycast.json]
(trimesh without embree: about 30 s for the 321k pixel rays.)
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch
import trimesh

from torchtrack.camera import Camera, look_at
from torchtrack.core import atomic_write_json
from torchtrack.render import Renderer
from torchtrack.rig import Rig


def ray_cast(mesh: trimesh.Trimesh, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of every pixel-centre ray → (triangle (H, W), −1 = miss; z_cam (H, W), +inf = miss)."""
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1).astype(np.float64)
    K, R, t = cam._K64.numpy(), cam._R64.numpy(), cam._t64.numpy()
    d = np.linalg.solve(K, pix.T).T @ R
    origin = -R.T @ t
    tri, ray, loc = mesh.ray.intersects_id(np.repeat(origin[None], len(d), 0), d, multiple_hits=True,
                                            return_locations=True)
    z = (loc - origin) @ R[2]
    best_tri, best_z = np.full(len(d), -1), np.full(len(d), np.inf)
    order = np.argsort(-z)                      # far to near: the nearest hit is written last
    best_tri[ray[order]], best_z[ray[order]] = tri[order], z[order]
    return best_tri.reshape(cam.height, cam.width), best_z.reshape(cam.height, cam.width)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="check_render_raycast.json")
    args = ap.parse_args()
    rig = Rig.load()
    verts = rig.mesh_vertices(torch.zeros(len(rig.param_names))).float()
    verts = verts - torch.tensor([0.0, 0.0, verts[:, 2].min().item()])   # feet on the ground
    faces = rig.mesh.faces
    cam = look_at((2.6, 1.9, 2.2), (0.0, 0.0, 0.85), fov=math.radians(50), width=656, height=490, name="c")
    out = Renderer(656, 490).render(verts, faces, [cam])
    t0 = time.perf_counter()
    tri, z = ray_cast(trimesh.Trimesh(verts.double().numpy(), faces.numpy(), process=False), cam)
    t_cast = time.perf_counter() - t0
    hit, mask = torch.from_numpy(tri >= 0), out["mask"][0]
    pad = lambda m: torch.nn.functional.pad(m[None, None].float(), (1, 1, 1, 1))
    interior = lambda m: (-torch.nn.functional.max_pool2d(-pad(m), 3, 1))[0, 0] > 0.5   # 3×3 erosion
    inner = interior(mask) & interior(hit)
    record = {"triangles": len(faces), "width": 656, "height": 490, "silhouette_pixels": int(hit.sum()),
              "iou": (mask & hit).sum().item() / (mask | hit).sum().item(), "pixels_differing": int((mask ^ hit).sum()),
              "interior_max_abs_depth_error_m": (out["depth"][0][inner] - torch.from_numpy(z).float()[inner]).abs()
              .max().item(),
              "interior_tri_id_agreement": (out["tri_id"][0][inner] == torch.from_numpy(tri)[inner]).float().mean()
              .item(),
              "ray_cast_s": round(t_cast, 1)}
    atomic_write_json(args.out, record)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()

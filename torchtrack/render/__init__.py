"""Headless moderngl/EGL renderer: shaded RGB, silhouette, depth, triangle ids; pixel → surface points."""

from torchtrack.render.renderer import OUTPUTS, Renderer, gl_projection, vertex_normals
from torchtrack.render.surface import SurfacePoints, intersect_rays_triangles, surface_points

__all__ = ["OUTPUTS", "Renderer", "gl_projection", "vertex_normals",
           "SurfacePoints", "intersect_rays_triangles", "surface_points"]

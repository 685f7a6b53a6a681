"""Surface mesh of the rig, built with trimesh from per-link primitive shapes.

Each shape is bound to one link and one appearance group; its vertices are stored in that link's frame, so
posing the mesh is one batched transform of all vertices by their link's T_world_link.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh


@dataclass(frozen=True)
class MeshDetail:
    """Resolution of the primitives of a rig's surface.

    Attributes:
        sphere_subdiv: icosphere subdivisions of spheres under 8 cm radius (2: 162 vertices, 320 triangles).
        big_sphere_subdiv: ... of larger spheres and of ellipsoids (torso, head; 3: 642 vertices, 1280 triangles).
        capsule_count: trimesh's capsule ``count``, (segments around, segments along).
    """

    sphere_subdiv: int
    big_sphere_subdiv: int
    capsule_count: tuple[int, int]


# "fine": the bundled rig's 8832 triangles, what S4-synth renders. "coarse": 3648 triangles, for the tracker's
# renders at under two thirds of the cost; a capsule's cross-section is a 12-gon instead of a 16-gon, within
# 3.4 % of its radius of the circle (1.9 % for the 16-gon), a fraction of a pixel at S4-synth's scale.
MESH_DETAILS = {"fine": MeshDetail(2, 3, (16, 12)), "coarse": MeshDetail(2, 2, (12, 8))}


@dataclass
class RigMesh:
    """Rest-pose surface in link-local coordinates.

    Attributes:
        vertices: (V, 3) link-local coordinates (metres).
        normals: (V, 3) unit vertex normals in the link frame.
        faces: (F, 3) long, counter-clockwise seen from outside.
        vertex_link: (V,) long, index into ``Rig.link_names``.
        vertex_group: (V,) long, index into ``group_names``.
        group_names: appearance groups, e.g. ("skin", "shirt", "trousers", "shoes").
    """

    vertices: torch.Tensor
    normals: torch.Tensor
    faces: torch.Tensor
    vertex_link: torch.Tensor
    vertex_group: torch.Tensor
    group_names: tuple[str, ...]

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])


def _segment_transform(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """4x4 transform taking a z-aligned primitive centred at the origin onto the segment a-b."""
    d = b - a
    length = np.linalg.norm(d)
    T = trimesh.geometry.align_vectors([0, 0, 1], d / length) if length > 0 else np.eye(4)
    T = np.array(T, dtype=np.float64)
    T[:3, 3] = (a + b) / 2
    return T


def shape_to_trimesh(shape: dict, detail: MeshDetail = MESH_DETAILS["fine"]) -> trimesh.Trimesh:
    """One shape record of ``humanoid.rig.json`` -> a closed trimesh in its link's frame, at ``detail``.

    Kinds: ``sphere`` (center, radius), ``ellipsoid`` (center, radii), ``capsule`` (a, b, radius, optional
    per-axis ``scale`` applied about the capsule centre in the link frame), ``box`` (center, size).
    """
    kind = shape["type"]
    if kind == "sphere":
        subdiv = detail.big_sphere_subdiv if shape["radius"] >= 0.08 else detail.sphere_subdiv
        m = trimesh.creation.icosphere(subdivisions=subdiv, radius=shape["radius"])
        m.apply_translation(shape["center"])
    elif kind == "ellipsoid":
        m = trimesh.creation.icosphere(subdivisions=detail.big_sphere_subdiv, radius=1.0)
        m.apply_scale(shape["radii"])
        m.apply_translation(shape["center"])
    elif kind == "capsule":
        a, b = np.asarray(shape["a"], float), np.asarray(shape["b"], float)
        m = trimesh.creation.capsule(height=float(np.linalg.norm(b - a)), radius=shape["radius"],
                                     count=list(detail.capsule_count))
        m.apply_transform(_segment_transform(a, b))
        if "scale" in shape:
            c = (a + b) / 2
            m.apply_translation(-c)
            m.apply_transform(np.diag([*shape["scale"], 1.0]))
            m.apply_translation(c)
    elif kind == "box":
        m = trimesh.creation.box(extents=shape["size"])
        # subdivide so that a box deforms/renders like the other parts (edges ~ 2 cm)
        for _ in range(2):
            m = m.subdivide()
        m.apply_translation(shape["center"])
    else:
        raise ValueError(f"unknown shape type {kind!r}")
    return m


def build_mesh(shapes: list[dict], link_index: dict[str, int], group_names: list[str],
               link_scale: dict[str, float] | None = None, detail: str = "fine") -> RigMesh:
    """Concatenate the shapes into one mesh at ``detail`` (a key of ``MESH_DETAILS``); ``link_scale`` scales a
    link's shapes about its origin."""
    if detail not in MESH_DETAILS:
        raise ValueError(f"mesh detail must be one of {sorted(MESH_DETAILS)}, got {detail!r}")
    verts, norms, faces, vlink, vgroup = [], [], [], [], []
    offset = 0
    for shape in shapes:
        m = shape_to_trimesh(shape, MESH_DETAILS[detail])
        s = (link_scale or {}).get(shape["link"], 1.0)
        v = np.asarray(m.vertices) * s
        n = np.asarray(m.vertex_normals)
        f = np.asarray(m.faces)
        verts.append(v)
        norms.append(n)
        faces.append(f + offset)
        vlink.append(np.full(len(v), link_index[shape["link"]]))
        vgroup.append(np.full(len(v), group_names.index(shape["group"])))
        offset += len(v)
    return RigMesh(
        vertices=torch.from_numpy(np.concatenate(verts)),
        normals=torch.from_numpy(np.concatenate(norms)),
        faces=torch.from_numpy(np.concatenate(faces)).long(),
        vertex_link=torch.from_numpy(np.concatenate(vlink)).long(),
        vertex_group=torch.from_numpy(np.concatenate(vgroup)).long(),
        group_names=tuple(group_names),
    )

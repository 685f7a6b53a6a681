"""A subject's body: segment lengths and limb thickness of the rig, and the derivative of rig points by them.

The bundled rig (``assets/humanoid.urdf``) has one fixed body. A ``Body`` scales it per *segment*, left and
right alike, by factors relative to the bundled rig (1 = nominal):

=================  ==========================================================================================
length segment      what it scales
=================  ==========================================================================================
``pelvis_width``    the hip joints' lateral offset from the pelvis (and the pelvis' lateral radius)
``trunk``           pelvis → chest → neck and the shoulders' height on the chest (torso shapes along the spine)
``shoulder_width``  the shoulder joints' lateral offset (and the chest's lateral radius)
``thigh``           hip → knee          ``shank``     knee → ankle        ``foot``  the foot (toes, heel, sole)
``upper_arm``       shoulder → elbow    ``forearm``   elbow → wrist (and the hand)
``head``            the head (its points and shapes, about the neck joint)
=================  ==========================================================================================

Thickness groups (``torso``, ``legs``, ``arms``, ``head``) scale the radii of the surface shapes across their
bone; the head's size is its thickness (the ``head`` length places the face and the head on the neck).

Link frames are DeepMimic's: a limb's bone runs along the link's y axis, so a length scales the y component of
joint offsets, points and shapes on the link; ``foot`` and ``head`` scale their link's geometry uniformly.

``point_scale_jacobian`` gives ∂X/∂s of rig-bound points for the length factors s: the offset of URDF joint j
(parent link p) enters every point below it as a translation R_world_p · d_j, so ∂X/∂s_k = Σ_j R_p (m_jk ∘ d⁰_j)
over the joints on the point's path whose components m_jk belong to segment k, plus the point's own offset
R_world_l (m_lk ∘ o⁰) when its link's geometry belongs to k.
"""

from __future__ import annotations

import copy
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchtrack.core import InputError, atomic_write_json, read_json_object

LENGTH_SEGMENTS: tuple[str, ...] = ("pelvis_width", "trunk", "shoulder_width", "thigh", "shank", "foot",
                                    "upper_arm", "forearm", "head")
THICKNESS_GROUPS: tuple[str, ...] = ("torso", "legs", "arms", "head")
BODY_FORMAT = "torchtrack-body"

_SIDES = ("right", "left")
# URDF joint -> [(component of its origin xyz (0, 1, 2), length segment)]
JOINT_SEGMENTS: dict[str, list[tuple[int, str]]] = {
    "chest_z": [(1, "trunk")],
    "neck_z": [(1, "trunk")],
    **{f"{s}_hip_z": [(2, "pelvis_width")] for s in _SIDES},
    **{f"{s}_knee": [(1, "thigh")] for s in _SIDES},
    **{f"{s}_ankle_z": [(1, "shank")] for s in _SIDES},
    **{f"{s}_shoulder_z": [(0, "trunk"), (1, "trunk"), (2, "shoulder_width")] for s in _SIDES},
    **{f"{s}_elbow": [(1, "upper_arm")] for s in _SIDES},
    **{f"{s}_wrist": [(1, "forearm")] for s in _SIDES},
}
# body link -> (length segment of its geometry along y, or of all of it when uniform; uniform?; thickness group;
#               segment of the lateral (z) extent of its shapes, if any)
LINK_GEOMETRY: dict[str, tuple[str, bool, str | None, str | None]] = {
    "root": ("trunk", False, "torso", "pelvis_width"),
    "chest": ("trunk", False, "torso", "shoulder_width"),
    "neck": ("head", True, "head", None),
    **{f"{s}_hip": ("thigh", False, "legs", None) for s in _SIDES},
    **{f"{s}_knee": ("shank", False, "legs", None) for s in _SIDES},
    **{f"{s}_ankle": ("foot", True, None, None) for s in _SIDES},
    **{f"{s}_shoulder": ("upper_arm", False, "arms", None) for s in _SIDES},
    **{f"{s}_elbow": ("forearm", False, "arms", None) for s in _SIDES},
    **{f"{s}_wrist": ("forearm", False, "arms", None) for s in _SIDES},
}
# the segment lengths reported in body.json: segment -> (from point, to point) of the bundled rig's table
SEGMENT_ENDPOINTS = {"pelvis_width": ("lhip", "rhip"), "shoulder_width": ("lshoulder", "rshoulder"),
                     "trunk": ("root", "neck"), "thigh": ("rhip", "rknee"), "shank": ("rknee", "rankle"),
                     "foot": ("rankle", "rtoes"), "upper_arm": ("rshoulder", "relbow"),
                     "forearm": ("relbow", "rwrist"), "head": ("neck", "headtop")}
SCALE_RANGE = (0.5, 2.0)


@dataclass
class Body:
    """Scale factors of a subject's body relative to the bundled rig (see the module docstring).

    Attributes:
        lengths: segment → factor (``LENGTH_SEGMENTS``; missing = 1).
        thickness: group → factor (``THICKNESS_GROUPS``; missing = 1).
        info: free-form provenance (fit residuals, source), written to body.json.
    """

    lengths: dict[str, float] = field(default_factory=dict)
    thickness: dict[str, float] = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        for kind, names, values in (("lengths", LENGTH_SEGMENTS, self.lengths),
                                    ("thickness", THICKNESS_GROUPS, self.thickness)):
            for k, v in values.items():
                if k not in names:
                    raise InputError(None, f"{kind}.{k}", f"unknown; expected some of {list(names)}")
                lo, hi = SCALE_RANGE
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
                    raise InputError(None, f"{kind}.{k}", f"expected a factor in [{lo}, {hi}], got {v!r}")
        self.lengths = {k: float(self.lengths.get(k, 1.0)) for k in LENGTH_SEGMENTS}
        self.thickness = {k: float(self.thickness.get(k, 1.0)) for k in THICKNESS_GROUPS}

    def length_vector(self) -> torch.Tensor:
        """(S,) float64 length factors in ``LENGTH_SEGMENTS`` order."""
        return torch.tensor([self.lengths[k] for k in LENGTH_SEGMENTS], dtype=torch.float64)

    @staticmethod
    def from_vector(lengths: torch.Tensor, thickness: dict[str, float] | None = None, info: dict | None = None
                    ) -> "Body":
        lo, hi = SCALE_RANGE
        vals = lengths.detach().double().clamp(lo, hi).tolist()
        return Body(dict(zip(LENGTH_SEGMENTS, vals)), dict(thickness or {}), dict(info or {}))


# ----------------------------------------------------------------------------------------------------- rig text
def _joint_records(urdf_text: str) -> list[dict]:
    robot = ET.fromstring(urdf_text)
    out = []
    for j in robot.findall("joint"):
        origin = j.find("origin")
        xyz = [float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split()]
        out.append({"name": j.get("name"), "parent": j.find("parent").get("link"),
                    "child": j.find("child").get("link"), "xyz": xyz})
    return out


def _factor3(lengths: dict, thickness: dict | None, link: str) -> tuple[list[float], float]:
    """Per-axis factors of positions on ``link`` and the radius factor of its shapes."""
    seg, uniform, thick, lateral = LINK_GEOMETRY.get(link, (None, False, None, None))
    if seg is None:
        return [1.0, 1.0, 1.0], 1.0
    s = lengths[seg]
    pos = [s, s, s] if uniform else [1.0, s, 1.0]
    return pos, (thickness or {}).get(thick, 1.0) if thick else 1.0


def body_urdf(urdf_text: str, body: Body) -> str:
    """The URDF with the joint origins scaled per ``JOINT_SEGMENTS``."""
    robot = ET.fromstring(urdf_text)
    for joint in robot.findall("joint"):
        parts = JOINT_SEGMENTS.get(joint.get("name"))
        origin = joint.find("origin")
        if not parts or origin is None:
            continue
        xyz = [float(v) for v in origin.get("xyz", "0 0 0").split()]
        for comp, seg in parts:
            xyz[comp] *= body.lengths[seg]
        origin.set("xyz", " ".join(f"{v:.12g}" for v in xyz))
    return ET.tostring(robot, encoding="unicode")


def body_table(table: dict, body: Body) -> dict:
    """The point/shape table with the points, sole points and shapes of every link scaled (module docstring)."""
    tab = copy.deepcopy(table)
    L, Th = body.lengths, body.thickness

    def scale(v, f):
        return [float(x) * k for x, k in zip(v, f)]

    for rec in tab["points"].values():
        rec["offset"] = scale(rec["offset"], _factor3(L, Th, rec["link"])[0])
    for side in ("left", "right"):
        rec = tab["sole"][side]
        f = _factor3(L, Th, rec["link"])[0]
        rec["points"] = [scale(p, f) for p in rec["points"]]
    for s in tab["shapes"]:
        f, r = _factor3(L, Th, s["link"])
        lateral = LINK_GEOMETRY.get(s["link"], (None, False, None, None))[3]
        lat = L[lateral] if lateral else 1.0
        kind = s["type"]
        if kind in ("sphere", "ellipsoid", "box"):
            s["center"] = scale(s["center"], f)
        if kind == "capsule":
            s["a"], s["b"] = scale(s["a"], f), scale(s["b"], f)
            s["radius"] = s["radius"] * r
            if lat != 1.0:
                s["scale"] = scale(s.get("scale", [1.0, 1.0, 1.0]), [1.0, 1.0, lat])
        elif kind == "ellipsoid":
            s["radii"] = scale(s["radii"], [f[0] * r, f[1], f[2] * r * lat])
        elif kind == "sphere":
            s["radius"] = s["radius"] * r
        elif kind == "box":
            s["size"] = scale(s["size"], f)
    return tab


# ------------------------------------------------------------------------------------------------ derivatives
class BodyDerivative:
    """∂X/∂s of rig-bound points for the length factors s of the body (module docstring).

    Built once for the bundled rig's URDF and a fixed set of points (link indices into ``rig.link_names`` and
    *nominal* offsets, i.e. those of the bundled rig); evaluated at any body rig's link transforms.
    """

    def __init__(self, rig, link_idx: torch.Tensor, local_nominal: torch.Tensor):
        joints = _joint_records(rig.nominal_urdf_text)
        by_child = {j["child"]: j for j in joints}
        S = len(LENGTH_SEGMENTS)
        names = rig.link_names
        link_index = {n: i for i, n in enumerate(names)}
        # terms: (point n, frame index whose rotation applies, 3-vector in that frame, segment k)
        pts, frames, vecs, segs = [], [], [], []
        for n, (li, o) in enumerate(zip(link_idx.tolist(), local_nominal.double())):
            link = names[li]
            seg, uniform, _, _ = LINK_GEOMETRY.get(link, (None, False, None, None))
            if seg is not None:
                v = o.clone() if uniform else torch.tensor([0.0, float(o[1]), 0.0], dtype=torch.float64)
                if v.abs().max() > 0:
                    pts.append(n), frames.append(li), vecs.append(v), segs.append(LENGTH_SEGMENTS.index(seg))
            cur = link
            while cur in by_child:
                j = by_child[cur]
                for comp, sg in JOINT_SEGMENTS.get(j["name"], []):
                    if j["xyz"][comp] != 0.0:
                        v = torch.zeros(3, dtype=torch.float64)
                        v[comp] = j["xyz"][comp]
                        pts.append(n), frames.append(link_index[j["parent"]]), vecs.append(v)
                        segs.append(LENGTH_SEGMENTS.index(sg))
                cur = j["parent"]
        self.n_points, self.n_segments = int(link_idx.shape[0]), S
        self._pt = torch.tensor(pts, dtype=torch.long)
        self._frame = torch.tensor(frames, dtype=torch.long)
        self._vec = torch.stack(vecs) if vecs else torch.zeros(0, 3, dtype=torch.float64)
        self._seg = torch.tensor(segs, dtype=torch.long)

    def __call__(self, link_transforms: torch.Tensor) -> torch.Tensor:
        """(B, L, 4, 4) link transforms of the body rig → ∂X/∂s (B, N, 3, S)."""
        B = link_transforms.shape[0]
        R = link_transforms[:, self._frame, :3, :3]                               # (B, Q, 3, 3)
        d = (R @ self._vec.to(R.dtype)[None, :, :, None]).squeeze(-1)             # (B, Q, 3)
        J = link_transforms.new_zeros(B, self.n_points * self.n_segments, 3)
        J.index_add_(1, self._pt * self.n_segments + self._seg, d)
        return J.view(B, self.n_points, self.n_segments, 3).transpose(2, 3)


# ------------------------------------------------------------------------------------------------------ files
def segment_lengths_m(rig) -> dict[str, float]:
    """The body rig's segment lengths in metres (``SEGMENT_ENDPOINTS``, in the zero pose)."""
    X = rig.points(torch.zeros(1, rig.n_params, dtype=torch.float64),
                   sorted({p for ab in SEGMENT_ENDPOINTS.values() for p in ab}))[0]
    names = sorted({p for ab in SEGMENT_ENDPOINTS.values() for p in ab})
    idx = {n: i for i, n in enumerate(names)}
    return {k: float((X[idx[a]] - X[idx[b]]).norm()) for k, (a, b) in SEGMENT_ENDPOINTS.items()}


def save_body(path: str | os.PathLike, body: Body, rig=None) -> Path:
    """Write ``body.json`` atomically: the factors, the resulting segment lengths (m) and ``body.info``."""
    doc = {"format": BODY_FORMAT, "version": 1, "base_urdf": "humanoid.urdf (bundled)",
           "length_scales": body.lengths, "thickness_scales": body.thickness}
    if rig is not None:
        doc["segment_lengths_m"] = segment_lengths_m(rig)
    doc["info"] = body.info
    return atomic_write_json(path, doc)


def load_body(path: str | os.PathLike) -> Body:
    """Read a ``body.json`` (``save_body``); InputError naming the file and field on any problem."""
    src = str(path)
    doc = read_json_object(Path(path), "a torchtrack body (format, length_scales, thickness_scales)")
    if doc.get("format") != BODY_FORMAT:
        raise InputError(src, "format", f"expected {BODY_FORMAT!r}, got {doc.get('format')!r}")
    for key in ("length_scales", "thickness_scales"):
        if not isinstance(doc.get(key), dict):
            raise InputError(src, key, "missing or not an object")
    try:
        return Body(doc["length_scales"], doc["thickness_scales"], doc.get("info") or {})
    except InputError as e:      # Body names its own attributes (lengths.x): name the file's keys instead
        kind, _, key = (e.field or "").partition(".")
        kind = {"lengths": "length_scales", "thickness": "thickness_scales"}.get(kind, kind)
        raise InputError(src, (f"{kind}.{key}" if key else kind) or None, e.problem) from None


def site_factors(body: Body, links: list[str]) -> torch.Tensor:
    """(N, 3) factors that scale offsets on ``links`` (nominal → this body), as ``body_table`` scales points."""
    return torch.tensor([_factor3(body.lengths, body.thickness, link)[0] for link in links], dtype=torch.float64)

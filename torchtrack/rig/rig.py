"""The humanoid rig: URDF -> pytorch-kinematics chain, the pose vector, named points, the tree Jacobian of any
rig-bound points, and the surface mesh.

Pose vector (P = 34, ``Rig.param_names``): root translation (x, y, z, world axes, metres), root rotation
``root_rz, root_ry, root_rx`` (R_root = Rz·Ry·Rx), then per spherical joint ``<joint>_{z,x,y}`` (R = Rz·Rx·Ry in
the joint's DeepMimic y-up frame) and one angle per knee/elbow. Link frames below ``root`` are DeepMimic's
(y along the spine / towards the parent for limbs, x forward); world is z-up.

A point is bound to one link by a local offset: X = R_world_link · local + t_world_link.
"""

from __future__ import annotations

import copy
import math
import xml.etree.ElementTree as ET
from importlib.resources import files
from pathlib import Path

import torch
import pytorch_kinematics as pk

from torchtrack.core import InputError, check_shape, read_json_object, small_sum
from torchtrack.rig.mesh import RigMesh, build_mesh

ASSETS = Path(str(files("torchtrack") / "assets"))  # package data; the top-level assets/ links here
DEFAULT_URDF = ASSETS / "humanoid.urdf"

SPHERICAL = ("chest", "neck", "right_hip", "right_ankle", "right_shoulder", "left_hip", "left_ankle",
             "left_shoulder")

PARAM_NAMES: tuple[str, ...] = (
    "root_tx", "root_ty", "root_tz", "root_rz", "root_ry", "root_rx",
    "chest_z", "chest_x", "chest_y", "neck_z", "neck_x", "neck_y",
    "right_hip_z", "right_hip_x", "right_hip_y", "right_knee", "right_ankle_z", "right_ankle_x", "right_ankle_y",
    "right_shoulder_z", "right_shoulder_x", "right_shoulder_y", "right_elbow",
    "left_hip_z", "left_hip_x", "left_hip_y", "left_knee", "left_ankle_z", "left_ankle_x", "left_ankle_y",
    "left_shoulder_z", "left_shoulder_x", "left_shoulder_y", "left_elbow",
)

FEATURE_POINT_NAMES: tuple[str, ...] = (
    "root", "lhip", "lknee", "lankle", "ltoes", "rhip", "rknee", "rankle", "rtoes", "belly", "chest", "neck",
    "head", "headtop", "lshoulder", "lelbow", "lwrist", "lfingers", "rshoulder", "relbow", "rwrist", "rfingers",
    "lclavicle", "rclavicle",
)

MARKER_NAMES: tuple[str, ...] = (
    "pelvis", "thorax", "lshoulder", "lelbow", "lwrist", "rshoulder", "relbow", "rwrist",
    "lhip", "lknee", "lankle", "rhip", "rknee", "rankle", "head",
)

BODY_LINKS: tuple[str, ...] = (
    "root", "chest", "neck", "right_hip", "right_knee", "right_ankle", "right_shoulder", "right_elbow",
    "right_wrist", "left_hip", "left_knee", "left_ankle", "left_shoulder", "left_elbow", "left_wrist",
)


def table_path_for(urdf_path: Path) -> Path:
    """The point/shape table next to a URDF: ``humanoid.urdf`` -> ``humanoid.rig.json``."""
    return urdf_path.with_name(urdf_path.stem + ".rig.json")


def _transform_points(T: torch.Tensor, link_idx: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
    """X = R[link] · local + t[link].  T: (..., L, 4, 4), link_idx: (N,), local: (N, 3) or (..., N, 3)
    -> (..., N, 3). Written as broadcast products (tiny batched matmuls are slow on the CPU)."""
    T = T[..., link_idx, :3, :]                               # (..., N, 3, 4)
    local = local.to(T.dtype)
    return small_sum(T[..., :3] * local.unsqueeze(-2)) + T[..., 3]


class _TreeKinematics:
    """Forward kinematics of a pytorch-kinematics chain by pointer jumping: every frame's transform relative
    to an ancestor is composed with that ancestor's, which doubles the covered path length per step, so a
    tree of depth D takes ⌈log₂ D⌉ batched 4×4 products over all frames (4 for the humanoid's 16 levels)
    instead of one Python step per level. Same result as ``Chain.forward_kinematics_tensor``, several times
    faster on the CPU for the small batches of the tracker.

    Call with th (B, n_joints) in the chain's joint order; returns T_world_frame (B, F, 4, 4) in its frame
    order, differentiable by autograd."""

    def __init__(self, chain: pk.Chain):
        self.static = chain._static_offsets.to(torch.float64).clone()                 # (F, 4, 4)
        F_ = self.static.shape[0]
        self.joint = chain._joint_indices_clamped.clone()                              # (F,) joint of frame
        kind = chain.joint_type_indices
        self.revolute, self.prismatic = kind == 1, kind == 2                           # (F,) bool
        self.axis = chain.axes.to(torch.float64)[self.joint]                          # (F, 3)
        self.axis = torch.where((self.revolute | self.prismatic)[:, None], self.axis, torch.zeros_like(self.axis))
        parent = chain._direct_parent_idx.clone()
        jump = torch.where(parent < 0, torch.full_like(parent, F_), parent)
        jump = torch.cat([jump, torch.tensor([F_])])                                   # frame F: the identity
        self.jumps = []
        while bool((jump[:F_] != F_).any()):
            self.jumps.append(jump)
            jump = jump[jump]
        ax = self.axis
        zero = torch.zeros(F_, dtype=torch.float64)
        self.cross = torch.stack([torch.stack([zero, -ax[:, 2], ax[:, 1]], -1),        # [a]x  (F, 3, 3)
                                  torch.stack([ax[:, 2], zero, -ax[:, 0]], -1),
                                  torch.stack([-ax[:, 1], ax[:, 0], zero], -1)], -2)
        self.outer = ax[:, :, None] * ax[:, None, :]                                   # a aᵀ  (F, 3, 3)
        self._cast: dict = {}

    def _constants(self, dtype):
        """The frames' constants in ``dtype``: static (F, 4, 4), axis (F, 3), [a]x, a aᵀ − I (F, 3, 3), I₃, the
        transforms' last row (1, 1, 1, 4) and the identity (1, 1, 4, 4) (made once: a few ATen calls fewer per
        call)."""
        if dtype not in self._cast:
            static, axis, cross, outer = (x.to(dtype) for x in (self.static, self.axis, self.cross, self.outer))
            eye = torch.eye(3, dtype=dtype)
            last = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype).reshape(1, 1, 1, 4)
            self._cast[dtype] = (static, axis, cross, outer - eye, eye, last, torch.eye(4, dtype=dtype)[None, None])
        return self._cast[dtype]

    def __call__(self, th: torch.Tensor) -> torch.Tensor:
        static, axis, cross, outer_eye, eye, last, eye4 = self._constants(th.dtype)
        B, F_ = th.shape[0], static.shape[0]
        q = th[:, self.joint]                                                          # (B, F)
        angle = torch.where(self.revolute, q, 0.0)[..., None, None]
        # Rodrigues: R = I + sin θ [a]x + (1 − cos θ)([a]x)² , ([a]x)² = a aᵀ − I  (identity for fixed frames)
        R = eye + torch.sin(angle) * cross + (1 - torch.cos(angle)) * outer_eye
        t = torch.where(self.prismatic, q, 0.0)[..., None] * axis                      # (B, F, 3)
        J = torch.cat([torch.cat([R, t[..., None]], -1), last.expand(B, F_, 1, 4)], -2)   # [R t; 0 1]
        A = torch.cat([static @ J, eye4.expand(B, 1, 4, 4)], 1)                        # local, (B, F + 1, 4, 4)
        for jump in self.jumps:
            A = A[:, jump] @ A
        return A[:, :F_]


def is_surface_offset(d) -> bool:
    """Whether ``d`` is a surface offset ``Rig.with_surface_offset`` takes: a number of metres in [−0.05, 0.1]."""
    return not isinstance(d, bool) and isinstance(d, (int, float)) and -0.05 <= float(d) <= 0.1


class Rig:
    """Kinematic humanoid; see the module docstring for the pose vector.

    Attributes:
        param_names: (P,) names of the pose vector entries.
        lower, upper: (P,) joint limits (±inf for the root).
        link_names: (L,) every frame of the chain (including the root's and spherical joints' intermediate
            links); ``link_transforms`` returns them in this order.
        feature_point_names: the 24 points of docs/retrieval.md §1.  marker_names: the 15 HumanEva markers.
        point_names: every named point (feature points and markers).
        urdf_path, table_path: where the rig was loaded from.
    """

    def __init__(self, urdf_text: str, table: dict, *, urdf_path: Path, table_path: Path,
                 dtype: torch.dtype = torch.float32, scales: dict[str, float] | None = None,
                 body=None, nominal: tuple[str, dict] | None = None, surface_offset: float = 0.0):
        self.urdf_path, self.table_path = Path(urdf_path), Path(table_path)
        self.surface_offset = float(surface_offset)     # metres along the vertex normals (``with_surface_offset``)
        self.dtype = dtype
        self._urdf_text, self._table = urdf_text, table
        # the rig as loaded, before ``with_body``: a body always applies to it, never on top of another body
        self.nominal_urdf_text, self._nominal_table = nominal if nominal is not None else (urdf_text, table)
        self.body = body
        self._scales = dict(scales or {})
        src = str(self.urdf_path)

        try:
            chain = pk.build_chain_from_urdf(urdf_text)
        except Exception as e:  # the parser raises assorted errors on broken XML
            raise InputError(src, None, f"not a URDF pytorch-kinematics can load: {e}") from None
        self.chain = chain.to(dtype=torch.float64)    # pytorch-kinematics' chain: structure, limits, reference FK

        # --- pose vector <-> chain joint order, by name ----------------------------------------------------
        pk_names = chain.get_joint_parameter_names()
        for name in PARAM_NAMES:
            if name not in pk_names:
                raise InputError(src, f"joint {name}", "missing (needed for the pose vector)")
        extra = sorted(set(pk_names) - set(PARAM_NAMES))
        if extra:
            raise InputError(src, f"joint {extra[0]}", "movable joint not in the rig's pose vector")
        self.param_names: tuple[str, ...] = PARAM_NAMES
        self.n_params = len(PARAM_NAMES)
        # th_chain = pose[..., self._to_chain]
        self._to_chain = torch.tensor([PARAM_NAMES.index(n) for n in pk_names], dtype=torch.long)

        self.link_names: tuple[str, ...] = tuple(chain.idx_to_frame[i] for i in range(len(chain.idx_to_frame)))
        self._link_index = {n: i for i, n in enumerate(self.link_names)}
        for name in BODY_LINKS:
            if name not in self._link_index:
                raise InputError(src, f"link {name}", "missing")

        lo, hi = chain.get_joint_limits()
        lower = torch.full((self.n_params,), -math.inf, dtype=torch.float64)
        upper = torch.full((self.n_params,), math.inf, dtype=torch.float64)
        for k, n in enumerate(pk_names):
            if not n.startswith("root_"):
                lower[PARAM_NAMES.index(n)], upper[PARAM_NAMES.index(n)] = lo[k], hi[k]
        self.lower, self.upper = lower.to(dtype), upper.to(dtype)

        # --- per-parameter joint data for the Jacobian ------------------------------------------------------
        pk_of_param = torch.tensor([pk_names.index(n) for n in PARAM_NAMES], dtype=torch.long)
        self._joint_frame = chain._dof_frame_indices[pk_of_param].clone()          # (P,) frame the joint moves
        self._joint_axis = chain.axes[pk_of_param].to(torch.float64).clone()        # (P, 3) in that frame
        self._joint_prismatic = ~chain._dof_is_revolute[pk_of_param].clone()        # (P,)
        # ancestor mask (L, P): parameter p moves link l
        mask = torch.zeros(len(self.link_names), self.n_params, dtype=torch.bool)
        frame_to_param = {int(f): p for p, f in enumerate(self._joint_frame.tolist())}
        for l, path in enumerate(chain.parents_indices):
            for f in path.tolist():
                if f in frame_to_param:
                    mask[l, frame_to_param[f]] = True
        self._ancestor_mask = mask
        self._fk = _TreeKinematics(chain)

        self._read_table(table)
        self._meshes: dict[str, RigMesh] = {}         # detail -> surface (``surface_mesh``)

    # ------------------------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path | None = None, dtype: torch.dtype = torch.float32,
             table: str | Path | None = None) -> "Rig":
        """Load a rig URDF (default: the bundled ``assets/humanoid.urdf``) and its point/shape table
        (default: ``<stem>.rig.json`` beside it), or a subject's ``body.json`` (``torchtrack.rig.body``: the
        bundled rig with that body). Any missing file, link, joint or point is an InputError naming the file
        and the field."""
        if path is not None and Path(path).suffix == ".json":
            from torchtrack.rig.body import load_body
            return cls.load(dtype=dtype).with_body(load_body(path))
        urdf_path = Path(path) if path is not None else DEFAULT_URDF
        table_path = Path(table) if table is not None else table_path_for(urdf_path)
        if not urdf_path.is_file():
            raise InputError(str(urdf_path), None, "URDF file not found")
        text = urdf_path.read_bytes().rstrip(b"\0").decode("utf-8", errors="replace")
        tab = read_json_object(table_path, "the rig's points, markers and shapes")
        return cls(text, tab, urdf_path=urdf_path, table_path=table_path, dtype=dtype)

    def _read_table(self, tab: dict) -> None:
        src, urdf = str(self.table_path), str(self.urdf_path)
        if not isinstance(tab, dict):
            raise InputError(src, None, "expected a JSON object")
        for key in ("points", "shapes", "sole", "group_names"):
            if key not in tab:
                raise InputError(src, key, "missing")

        def need_link(name: str, who: str) -> int:
            if name not in self._link_index:
                raise InputError(urdf, f"link {name}", f"missing (needed by {who} in {self.table_path.name})")
            return self._link_index[name]

        def vec3(v, field: str) -> list[float]:
            if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) for x in v)):
                raise InputError(src, field, f"expected 3 numbers, got {v!r}")
            return [float(x) for x in v]

        scale = self._scales
        points = tab["points"]
        names, links, offsets = [], [], []
        for name in FEATURE_POINT_NAMES:
            if name not in points:
                raise InputError(src, f"points.{name}", "missing")
        for name, rec in points.items():
            if not isinstance(rec, dict) or "link" not in rec or "offset" not in rec:
                raise InputError(src, f"points.{name}", "expected {\"link\": ..., \"offset\": [x, y, z]}")
            links.append(need_link(rec["link"], f"point {name}"))
            offsets.append([x * scale.get(rec["link"], 1.0) for x in vec3(rec["offset"], f"points.{name}.offset")])
            names.append(name)
        markers = tab.get("markers", {})
        for m in MARKER_NAMES:
            if m not in markers:
                raise InputError(src, f"markers.{m}", "missing")
            if markers[m] not in points:
                raise InputError(src, f"markers.{m}", f"refers to unknown point {markers[m]!r}")
        index = {n: i for i, n in enumerate(names)}
        # marker names that are not themselves point names become aliases (pelvis -> root, thorax -> neck);
        # 'head' the marker is the head top, while 'head' the feature point is the head centre
        self._point_index = dict(index)
        self._marker_index = [index[markers[m]] for m in MARKER_NAMES]
        for m in MARKER_NAMES:
            self._point_index.setdefault(m, index[markers[m]])
        self._point_link = torch.tensor(links, dtype=torch.long)
        self._point_local = torch.tensor(offsets, dtype=torch.float64)
        self.feature_point_names: tuple[str, ...] = FEATURE_POINT_NAMES
        self.marker_names: tuple[str, ...] = MARKER_NAMES
        self.point_names: tuple[str, ...] = tuple(self._point_index)

        self.group_names: tuple[str, ...] = tuple(tab["group_names"])
        for k, s in enumerate(tab["shapes"]):
            if "link" not in s or "type" not in s or "group" not in s:
                raise InputError(src, f"shapes[{k}]", "needs link, type and group")
            need_link(s["link"], f"shapes[{k}]")
            if s["group"] not in self.group_names:
                raise InputError(src, f"shapes[{k}].group", f"{s['group']!r} not in group_names")
        self._shapes = tab["shapes"]
        self._sole = {}
        for side in ("left", "right"):
            rec = tab["sole"].get(side)
            if not isinstance(rec, dict) or "link" not in rec or not rec.get("points"):
                raise InputError(src, f"sole.{side}", "missing or empty")
            li = need_link(rec["link"], f"sole.{side}")
            s = scale.get(rec["link"], 1.0)
            pts = [[x * s for x in vec3(p, f"sole.{side}.points[{k}]")] for k, p in enumerate(rec["points"])]
            self._sole[side] = (torch.full((len(pts),), li, dtype=torch.long), torch.tensor(pts, dtype=torch.float64))

    # --- kinematics --------------------------------------------------------------------------------------
    def _check_pose(self, pose: torch.Tensor) -> torch.Tensor:
        if not isinstance(pose, torch.Tensor):
            pose = torch.as_tensor(pose, dtype=self.dtype)
        if not pose.is_floating_point():
            pose = pose.to(self.dtype)
        check_shape(pose, (..., self.n_params), "pose")
        return pose

    def link_transforms(self, pose: torch.Tensor) -> torch.Tensor:
        """World transforms of every link.

        Args:
            pose: (..., P).
        Returns:
            T_world_link: (..., L, 4, 4), in the order of ``link_names``; differentiable (first order).
        """
        pose = self._check_pose(pose)
        batch = pose.shape[:-1]
        T = self._fk(pose.reshape(-1, self.n_params)[:, self._to_chain])              # (B, L, 4, 4)
        return T.reshape(*batch, len(self.link_names), 4, 4)

    def link_index(self, names: str | list[str]) -> torch.Tensor:
        """(N,) long indices into ``link_names``."""
        names = [names] if isinstance(names, str) else list(names)
        for n in names:
            if n not in self._link_index:
                raise InputError(str(self.urdf_path), "link", f"unknown link {n!r}")
        return torch.tensor([self._link_index[n] for n in names], dtype=torch.long)

    def moved_links(self, links: list[str] | tuple[str, ...]) -> torch.Tensor:
        """(P, N) bool: pose parameter p moves link ``links[n]`` (p is on the link's path from the root)."""
        return self._ancestor_mask[self.link_index(list(links))].T.clone()

    def link_parents(self, links: list[str] | tuple[str, ...]) -> list[int]:
        """For each of ``links``, the position in ``links`` of its nearest ancestor among them (−1 for none)."""
        idx = self.link_index(list(links)).tolist()
        pos = {f: n for n, f in enumerate(idx)}
        out = []
        for f in idx:
            path = [int(x) for x in self.chain.parents_indices[f].tolist()][:-1]     # root .. parent frame
            out.append(next((pos[a] for a in reversed(path) if a in pos), -1))
        return out

    def point_binding(self, names: list[str] | tuple[str, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        """Named points -> (link_idx (N,) long, local (N, 3) float64 offsets in the link frame)."""
        if isinstance(names, str):
            names = [names]
        idx = []
        for n in names:
            if n not in self._point_index:
                raise InputError(str(self.table_path), "points", f"unknown point name {n!r}")
            idx.append(self._point_index[n])
        idx = torch.tensor(idx, dtype=torch.long)
        return self._point_link[idx], self._point_local[idx]

    def bound_points(self, pose: torch.Tensor, link_idx: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
        """World positions of link-bound points.

        Args:
            pose: (..., P).  link_idx: (N,) long.  local: (N, 3) or (..., N, 3) link-frame offsets.
        Returns:
            X: (..., N, 3).
        """
        return _transform_points(self.link_transforms(pose), link_idx, local)

    def points(self, pose: torch.Tensor, names: list[str] | tuple[str, ...] | None = None) -> torch.Tensor:
        """World positions of named points (``point_names``; default the 24 feature points).

        Args:
            pose: (..., P).
        Returns:
            (..., N, 3).
        """
        link_idx, local = self.point_binding(self.feature_point_names if names is None else names)
        return self.bound_points(pose, link_idx, local)

    def markers(self, pose: torch.Tensor) -> torch.Tensor:
        """The 15 HumanEva markers (``marker_names``): (..., P) -> (..., 15, 3).

        Marker ``head`` is the head top (the feature point ``head`` is the head centre), ``pelvis`` the root
        joint centre, ``thorax`` the neck joint."""
        return self.bound_points(pose, *self.marker_binding())

    def marker_binding(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(link_idx (15,), local (15, 3)) of the markers, in ``marker_names`` order."""
        idx = torch.tensor(self._marker_index, dtype=torch.long)
        return self._point_link[idx], self._point_local[idx]

    def jacobian(self, pose: torch.Tensor, link_idx: torch.Tensor,
                 local: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Analytic Jacobian of link-bound points with respect to the pose vector.

        Column p of point X: prismatic joint -> its world axis a_p; revolute joint -> a_p × (X − o_p), with
        o_p the joint's world origin; zero unless joint p is an ancestor of the point's link.

        Args:
            pose: (B, P).  link_idx: (N,) long.  local: (B, N, 3) or (1, N, 3) or (N, 3).
        Returns:
            X: (B, N, 3), J: (B, N, 3, P) = dX/dpose.
        """
        X, M = self._points_and_columns(pose, link_idx, local)
        B, N = X.shape[:2]
        # revolute: a × (X − o) = −[X]× a + o × a;  prismatic: a.  Per point, all P columns at once:
        # J_n (3, P) = [−[X_n]× | I] (3, 6) @ [A_rev; C] (6, P) -- one batched matmul writes J once.
        S = X.new_zeros(B, N, 3, 6)
        x, y, z = X.unbind(-1)                                # (B, N)
        S[..., 0, 1], S[..., 0, 2] = z, -y
        S[..., 1, 0], S[..., 1, 2] = -z, x
        S[..., 2, 0], S[..., 2, 1] = y, -x
        S[..., 0, 3] = S[..., 1, 4] = S[..., 2, 5] = 1.0
        J = torch.bmm(S.view(B, N * 3, 6), M).view(B, N, 3, self.n_params)
        J.mul_(self._ancestor_mask[link_idx].to(J.dtype).unsqueeze(1))  # ancestors only
        return X, J

    def directional_jacobian(self, pose: torch.Tensor, link_idx: torch.Tensor, local: torch.Tensor,
                             direction: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The Jacobian of link-bound points along a direction per point, eᵀ ∂X/∂pose, without forming
        ∂X/∂pose: for a revolute column eᵀ(a × (X − o)) = (X × e)·a + e·(o × a), so the row is
        [X × e, e] (1, 6) @ [A_rev; C] (6, P) (``jacobian``'s factorisation), a third of its work.

        Args:
            pose: (B, P).  link_idx: (N,) long.  local: (B|1, N, 3) or (N, 3).  direction: (B, N, 3).
        Returns:
            X: (B, N, 3), J: (B, N, P) = eᵀ dX/dpose.
        """
        X, M = self._points_and_columns(pose, link_idx, local)
        e = direction.to(X.dtype)
        row = torch.cat([torch.linalg.cross(X, e, dim=-1), e], -1)                   # (B, N, 6)
        J = torch.bmm(row, M)
        J.mul_(self._ancestor_mask[link_idx].to(J.dtype))
        return X, J

    def _points_and_columns(self, pose: torch.Tensor, link_idx: torch.Tensor, local: torch.Tensor
                            ) -> tuple[torch.Tensor, torch.Tensor]:
        """The points X (B, N, 3) and the joint columns [A_rev; C] (B, 6, P) of ``jacobian``."""
        pose = self._check_pose(pose)
        check_shape(pose, (None, self.n_params), "pose")
        if local.dim() == 2:
            local = local.unsqueeze(0)
        check_shape(local, (None, link_idx.shape[0], 3), "local")
        T = self.link_transforms(pose).detach()              # (B, L, 4, 4)
        X = _transform_points(T, link_idx, local)             # (B, N, 3)
        Tj = T[:, self._joint_frame]                          # (B, P, 4, 4)
        A = (Tj[..., :3, :3] @ self._joint_axis.to(T.dtype).unsqueeze(-1)).squeeze(-1)  # (B, P, 3) world axes
        o = Tj[..., :3, 3]                                    # (B, P, 3) joint origins
        prism = self._joint_prismatic.view(1, -1, 1)
        C = torch.where(prism, A, torch.linalg.cross(o, A))   # (B, P, 3)
        Ar = torch.where(prism, torch.zeros_like(A), A)      # (B, P, 3)
        return X, torch.cat([Ar, C], dim=2).transpose(1, 2)  # (B, 6, P)

    # --- surface ------------------------------------------------------------------------------------------
    @property
    def mesh(self) -> RigMesh:
        """The rest-pose surface (built on first use; tensors in ``self.dtype``)."""
        return self.surface_mesh("fine")

    def surface_mesh(self, detail: str = "fine") -> RigMesh:
        """The rest-pose surface at a resolution of ``rig.mesh.MESH_DETAILS`` ("fine" is ``mesh``; "coarse" the
        same shapes with fewer triangles), built on first use and kept."""
        if detail not in self._meshes:
            m = build_mesh(self._shapes, self._link_index, list(self.group_names), self._scales, detail)
            if self.surface_offset:
                m.vertices = m.vertices + self.surface_offset * m.normals
            m.vertices, m.normals = m.vertices.to(self.dtype), m.normals.to(self.dtype)
            self._meshes[detail] = m
        return self._meshes[detail]

    @property
    def vertex_normals(self) -> torch.Tensor:
        """(V, 3) unit vertex normals in their link's frame."""
        return self.mesh.normals

    def mesh_vertices(self, pose: torch.Tensor) -> torch.Tensor:
        """Posed mesh vertices: (..., P) -> (..., V, 3) world."""
        return self.bound_points(pose, self.mesh.vertex_link, self.mesh.vertices)

    def mesh_normals(self, pose: torch.Tensor) -> torch.Tensor:
        """Posed vertex normals: (..., P) -> (..., V, 3) world (unit)."""
        R = self.link_transforms(pose)[..., self.mesh.vertex_link, :3, :3]
        return (R @ self.mesh.normals.to(R.dtype).unsqueeze(-1)).squeeze(-1)

    def sole_points(self, side: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Grid on the bottom face of a foot box: (link_idx (S,), local (S, 3) float64); side 'left'|'right'."""
        if side not in self._sole:
            raise InputError(None, "side", f"expected 'left' or 'right', got {side!r}")
        return self._sole[side]

    # --- variants -----------------------------------------------------------------------------------------
    def with_proportions(self, scales: dict[str, float]) -> "Rig":
        """A new rig whose geometry below the named links is scaled: every child joint offset of link
        ``name`` (the bone from that link to its children), the points bound to it, its sole points and its
        surface shapes (scaled about the link origin) are multiplied by ``scales[name]``.
        Links are the body links (``root``, ``chest``, ``right_hip`` ...). Scales compose with this rig's."""
        src = str(self.urdf_path)
        for name, s in scales.items():
            if name not in BODY_LINKS:
                raise InputError(src, f"link {name}", f"not a body link; expected one of {BODY_LINKS}")
            if not (isinstance(s, (int, float)) and 0 < s < 10):
                raise InputError(None, f"scales.{name}", f"expected a positive factor, got {s!r}")
        robot = ET.fromstring(self._urdf_text)
        for joint in robot.findall("joint"):
            parent = joint.find("parent").get("link")
            if parent in scales:
                origin = joint.find("origin")
                xyz = [float(v) * scales[parent] for v in origin.get("xyz", "0 0 0").split()]
                origin.set("xyz", " ".join(f"{v:.12g}" for v in xyz))
        combined = dict(self._scales)
        for name, s in scales.items():
            combined[name] = combined.get(name, 1.0) * s
        return Rig(ET.tostring(robot, encoding="unicode"), self._table, urdf_path=self.urdf_path,
                   table_path=self.table_path, dtype=self.dtype, scales=combined, surface_offset=self.surface_offset)

    def with_groups(self, groups: dict[str, str]) -> "Rig":
        """A rig whose surface shapes on the named links carry other appearance groups (``groups``: link →
        group name; links not named keep theirs). The colour models of the region modality are per group, so
        this says which body parts look alike — e.g. every link its own group for a subject whose clothing is
        unknown. Geometry, points and body are unchanged."""
        src = str(self.table_path)
        for link in groups:
            if link not in BODY_LINKS:
                raise InputError(src, f"groups.{link}", f"not a body link; expected one of {BODY_LINKS}")
        tab = copy.deepcopy(self._table)
        for shape in tab["shapes"]:
            shape["group"] = groups.get(shape["link"], shape["group"])
        tab["group_names"] = list(dict.fromkeys(s["group"] for s in tab["shapes"]))
        rig = Rig(self._urdf_text, tab, urdf_path=self.urdf_path, table_path=self.table_path, dtype=self.dtype,
                  scales=self._scales, body=self.body, nominal=(self.nominal_urdf_text, self._nominal_table),
                  surface_offset=self.surface_offset)
        return rig

    def with_surface_offset(self, offset: float) -> "Rig":
        """This rig with its surface ``offset`` metres outside the rest surface along the vertex normals (each
        surface shape grown, or shrunk where negative): a subject whose clothing lies some distance over the
        rig's body (``tracking/surface.py`` estimates it from the first frame). Joints, points and markers are
        unchanged; the offset replaces an earlier one."""
        if not is_surface_offset(offset):
            raise InputError(None, "surface_offset", f"expected metres in [-0.05, 0.1], got {offset!r}")
        if float(offset) == self.surface_offset:
            return self
        return Rig(self._urdf_text, self._table, urdf_path=self.urdf_path, table_path=self.table_path,
                   dtype=self.dtype, scales=self._scales, body=self.body,
                   nominal=(self.nominal_urdf_text, self._nominal_table), surface_offset=float(offset))

    def with_body(self, body) -> "Rig":
        """The rig of a subject's ``torchtrack.rig.body.Body`` (segment lengths and limb thickness), applied to
        the rig as loaded (a body replaces an earlier one, it does not compose)."""
        from torchtrack.rig.body import body_table, body_urdf

        return Rig(body_urdf(self.nominal_urdf_text, body), body_table(self._nominal_table, body),
                   urdf_path=self.urdf_path, table_path=self.table_path, dtype=self.dtype, body=body,
                   nominal=(self.nominal_urdf_text, self._nominal_table), surface_offset=self.surface_offset)

    def __repr__(self) -> str:
        return (f"Rig({self.urdf_path.name}, P={self.n_params}, L={len(self.link_names)}, "
                f"points={len(self.point_names)}, scales={self._scales or None}"
                + (f", surface_offset={self.surface_offset:g})" if self.surface_offset else ")"))

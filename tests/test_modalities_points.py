"""Point-to-line incidence modality: geometry, Jacobian, rigid and articulated recovery, robustness, batching.

The kinematic tests run on a small synthetic tree (``ToyChain``, written here with the rig's conventions and
its ``jacobian`` signature) and on the real 34-DoF humanoid (a rig that fails to load fails those tests).
"""

import math

import pytest
import torch

from torchtrack.tracking.modalities import (
    PointToLineModality, incidence_residual, pixel_scale_from_depth, plucker_through,
)
from torchtrack.tracking.solver import levenberg_marquardt

DT = torch.float64


def _hat(a):
    z = torch.zeros_like(a[..., 0])
    return torch.stack([torch.stack([z, -a[..., 2], a[..., 1]], -1),
                        torch.stack([a[..., 2], z, -a[..., 0]], -1),
                        torch.stack([-a[..., 1], a[..., 0], z], -1)], -2)


def _rot(axis, theta):
    """Rodrigues: rotation by theta (B,) about the unit axis (3,) -> (B, 3, 3)."""
    K = _hat(axis.to(theta.dtype)).expand(theta.shape[0], 3, 3)
    s, c = torch.sin(theta)[:, None, None], torch.cos(theta)[:, None, None]
    return torch.eye(3, dtype=theta.dtype) + s * K + (1 - c) * (K @ K)


E = torch.eye(3, dtype=DT)


class ToyChain:
    """A kinematic tree with the rig's conventions: root = translation (x, y, z) then rotation Rz·Ry·Rx, then
    one revolute joint per extra link (axis in the parent frame, joint at ``offset`` from the parent origin).

    ``jacobian(pose (B, P), link_idx (N,), local (B|1, N, 3)) -> (X (B, N, 3), J (B, N, 3, P))`` as the rig's.
    """

    def __init__(self, joints):
        self.joints = joints  # [(parent_link, axis (3,), offset (3,))]; joint j creates link j + 1
        self.n_links = len(joints) + 1
        self.n_params = 6 + len(joints)
        anc = torch.zeros(self.n_links, self.n_params, dtype=torch.bool)
        anc[:, :6] = True
        for j, (parent, _, _) in enumerate(joints):
            anc[j + 1] = anc[parent]
            anc[j + 1, 6 + j] = True
        self.ancestors = anc

    def frames(self, pose):
        """Link rotations (B, L, 3, 3), origins (B, L, 3); joint world axes (B, P, 3) and origins (B, P, 3)."""
        B = pose.shape[0]
        t = pose[:, :3]
        Rz, Ry, Rx = _rot(E[2], pose[:, 3]), _rot(E[1], pose[:, 4]), _rot(E[0], pose[:, 5])
        R, o = [Rz @ Ry @ Rx], [t]
        axes = [E[0].expand(B, 3), E[1].expand(B, 3), E[2].expand(B, 3),
                E[2].expand(B, 3), Rz @ E[1], Rz @ Ry @ E[0]]
        origins = [t] * 6
        for j, (parent, axis, offset) in enumerate(self.joints):
            Rp, op = R[parent], o[parent]
            oj = op + Rp @ offset.to(DT)
            axes.append(Rp @ axis.to(DT))
            origins.append(oj)
            R.append(Rp @ _rot(axis, pose[:, 6 + j]))
            o.append(oj)
        return torch.stack(R, 1), torch.stack(o, 1), torch.stack(axes, 1), torch.stack(origins, 1)

    def bound_points(self, pose, link_idx, local):
        R, o, _, _ = self.frames(pose)
        return (R[:, link_idx] @ local[..., None]).squeeze(-1) + o[:, link_idx]

    def jacobian(self, pose, link_idx, local):
        B, N = pose.shape[0], link_idx.shape[0]
        R, o, a, c = self.frames(pose)
        X = (R[:, link_idx] @ local.expand(B, N, 3)[..., None]).squeeze(-1) + o[:, link_idx]
        aa = a[:, None].expand(B, N, self.n_params, 3)
        col = torch.linalg.cross(aa, X[:, :, None] - c[:, None], dim=-1)
        col[:, :, :3] = aa[:, :, :3]
        col = col * self.ancestors[link_idx][None, :, :, None]
        return X, col.transpose(-1, -2)


def _toy_body():
    """Pelvis + spine (spherical) + two legs (hip spherical, knee) + one arm: P = 6 + 14 = 20."""
    v = lambda *x: torch.tensor(x, dtype=DT)  # noqa: E731
    ex, ey, ez = v(1, 0, 0), v(0, 1, 0), v(0, 0, 1)
    z0 = v(0, 0, 0)
    joints = [
        (0, ez, v(0, 0, 0.1)), (1, ex, z0), (2, ey, z0),                 # spine z, x, y   -> links 1..3
        (0, ez, v(0, -0.1, 0)), (4, ex, z0), (5, ey, z0),                # right hip       -> links 4..6
        (6, ey, v(0, 0, -0.45)),                                         # right knee      -> link 7
        (0, ez, v(0, 0.1, 0)), (8, ex, z0), (9, ey, z0),                 # left hip        -> links 8..10
        (10, ey, v(0, 0, -0.45)),                                        # left knee       -> link 11
        (3, ex, v(0, 0.2, 0.45)), (12, ey, z0),                          # left shoulder   -> links 12, 13
        (13, ey, v(0, 0, -0.3)),                                         # left elbow      -> link 14
    ]
    return ToyChain(joints)


# Links that carry surface points (the intermediate links of spherical joints carry none, as on the rig).
_BODY_LINKS = [0, 3, 6, 7, 10, 11, 13, 14]
_LINK_CENTRE = {0: (0, 0, 0), 3: (0, 0, 0.25), 6: (0, 0, -0.22), 7: (0, 0, -0.22), 10: (0, 0, -0.22),
                11: (0, 0, -0.22), 13: (0, 0, -0.15), 14: (0, 0, -0.15)}


def _points_on_links(n_per_link, seed=0):
    g = torch.Generator().manual_seed(seed)
    link_idx = torch.tensor([k for k in _BODY_LINKS for _ in range(n_per_link)])
    centre = torch.tensor([_LINK_CENTRE[k] for k in link_idx.tolist()], dtype=DT)
    local = centre + 0.06 * torch.randn(len(link_idx), 3, generator=g, dtype=DT)
    return link_idx, local[None]


def _cameras(n_views=4, radius=4.0, height=1.2):
    ang = torch.arange(n_views, dtype=DT) * (2 * math.pi / n_views) + 0.3
    return torch.stack([radius * torch.cos(ang), radius * torch.sin(ang), torch.full_like(ang, height)], -1)


def _lines_to(X, centers):
    """Each point i seen by camera i % C: the Plücker line from that centre through X (B, N, 3)."""
    C = centers[torch.arange(X.shape[1]) % centers.shape[0]].expand_as(X)
    n, m = plucker_through(C, X)
    return n, m, C


def _base_pose(B, P, seed=1):
    g = torch.Generator().manual_seed(seed)
    pose = 0.2 * torch.randn(B, P, generator=g, dtype=DT)
    pose[:, :3] = torch.tensor([0.3, -0.2, 1.0], dtype=DT) + 0.1 * torch.randn(B, 3, generator=g, dtype=DT)
    return pose


def _deg(x):
    return math.degrees(float(x))


def test_incidence_residual_norm_is_point_to_line_distance():
    g = torch.Generator().manual_seed(0)
    X, C, Y = (torch.randn(100, 3, generator=g, dtype=DT) for _ in range(3))
    n, m = plucker_through(C, Y)
    d = X - C
    dist = (d - (d * n).sum(-1, keepdim=True) * n).norm(dim=-1)
    assert torch.allclose(incidence_residual(X, n, m).norm(dim=-1), dist, atol=1e-12)
    assert torch.allclose(incidence_residual(Y, n, m), torch.zeros_like(Y), atol=1e-12)   # on the line
    # The residual does not depend on which point of the line defines it (m = C × n = (C + a n) × n).
    n2, m2 = plucker_through(C + 0.4 * (Y - C), Y)
    assert torch.allclose(incidence_residual(X, n2, m2), incidence_residual(X, n, m), atol=1e-12)


def test_toy_chain_jacobian_matches_finite_differences():
    chain = _toy_body()
    link_idx, local = _points_on_links(3)
    pose = _base_pose(2, chain.n_params)
    _, J = chain.jacobian(pose, link_idx, local)
    f = lambda p: chain.bound_points(p, link_idx, local.expand(p.shape[0], -1, -1))  # noqa: E731
    Jn = torch.autograd.functional.jacobian(lambda p: f(p[None])[0], pose[0])    # (N, 3, P)
    assert torch.allclose(J[0], Jn, atol=1e-10)


@pytest.mark.parametrize("scaled", [False, True])
def test_modality_jacobian_matches_finite_differences(scaled):
    chain = _toy_body()
    link_idx, local = _points_on_links(4)
    B, P = 3, chain.n_params
    pose = _base_pose(B, P)
    X = chain.bound_points(pose + 0.05, link_idx, local.expand(B, -1, -1))        # lines off the current pose
    n, m, C = _lines_to(X, _cameras())
    kw = dict(centers=C, focal=800.0, pose=pose) if scaled else {}
    mod = PointToLineModality(chain, link_idx, local, n, m, **kw)
    res = mod.residuals(pose)
    assert res.r.shape == (B, 3 * len(link_idx)) and res.J.shape == (B, 3 * len(link_idx), P) and res.group == 3
    eps = 1e-6
    Jn = torch.stack([(mod.residuals(pose + eps * E_p, False).r - mod.residuals(pose - eps * E_p, False).r)
                      / (2 * eps) for E_p in torch.eye(P, dtype=DT)], -1)
    assert torch.allclose(res.J, Jn, atol=1e-7 * (800 if scaled else 1))
    assert torch.allclose(mod.residuals(pose, False).r, res.r)


def test_pixel_scale_is_focal_over_depth_and_equalises_views():
    chain = ToyChain([])
    link_idx = torch.zeros(2, dtype=torch.long)
    local = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]], dtype=DT)
    pose = torch.zeros(1, 6, dtype=DT)
    # Two cameras on the x axis, at 2 m and 8 m; both lines pass 1 cm beside the origin (⊥ to the ray).
    C = torch.tensor([[[2.0, 0, 0], [8.0, 0, 0]]], dtype=DT)
    n, m = plucker_through(C, torch.tensor([[[0, 0.01, 0], [0, 0.01, 0]]], dtype=DT))
    mod = PointToLineModality(chain, link_idx, local, n, m, centers=C, focal=500.0, pose=pose)
    d_px = mod.residuals(pose).r.reshape(2, 3).norm(dim=-1)
    assert torch.allclose(mod.pixel_scale, 500.0 / torch.tensor([[2.0, 8.0]], dtype=DT), rtol=1e-4)
    # The true image offset of the point from the line's pixel: f · 0.01 / depth.
    assert torch.allclose(d_px, 500 * 0.01 / torch.tensor([2.0, 8.0], dtype=DT), rtol=1e-3)
    assert torch.allclose(pixel_scale_from_depth(local[0], C[0], n[0], 500.0), mod.pixel_scale[0])


def test_rigid_body_recovers_6dof_offset_from_exact_correspondences():
    chain = _toy_body()
    link_idx, local = _points_on_links(6)
    B, P = 4, chain.n_params
    truth = _base_pose(B, P)
    X = chain.bound_points(truth, link_idx, local.expand(B, -1, -1))
    n, m, C = _lines_to(X, _cameras())
    offset = torch.tensor([0.08, -0.05, 0.06, math.radians(15), math.radians(-10), math.radians(8)], dtype=DT)
    start = truth.clone()
    start[:, :6] += offset * torch.tensor([1.0, -1.0, 0.5, 1.0])[:, None]
    free = torch.zeros(P, dtype=torch.bool)
    free[:6] = True
    mod = PointToLineModality(chain, link_idx, local, n, m, centers=C, focal=1000.0, pose=start)
    pose, info = levenberg_marquardt(start, [mod], 30, free_mask=free)
    assert info.converged.all(), info.status
    assert torch.equal(pose[:, 6:], start[:, 6:])
    assert (pose - truth).abs().max() < 1e-8, (pose - truth).abs().max()
    assert (info.final_cost < 1e-14 * info.initial_cost).all()


def _perturbed_joints(truth, gen, joints, deg=10.0):
    start = truth.clone()
    sign = torch.where(torch.rand(truth.shape[0], len(joints), generator=gen) < 0.5, -1.0, 1.0).to(DT)
    start[:, joints] += math.radians(deg) * sign
    return start


def test_articulated_recovery_of_10_degree_perturbations():
    chain = _toy_body()
    link_idx, local = _points_on_links(8)
    B, P = 3, chain.n_params
    truth = _base_pose(B, P, seed=4)
    X = chain.bound_points(truth, link_idx, local.expand(B, -1, -1))
    n, m, C = _lines_to(X, _cameras())
    g = torch.Generator().manual_seed(5)
    joints = [6, 7, 10, 11, 12, 13, 16, 17, 18, 19]                      # spine, both legs, shoulder, elbow
    start = _perturbed_joints(truth, g, joints)
    start[:, :3] += 0.03
    mod = PointToLineModality(chain, link_idx, local, n, m, centers=C, focal=1000.0, pose=start)
    pose, info = levenberg_marquardt(start, [mod], 50)
    assert info.converged.all(), info.status
    err = (pose - truth).abs()
    assert err[:, :3].max() < 1e-7 and _deg(err[:, 3:].max()) < 1e-5, err.max()


@pytest.mark.parametrize("loss,k,max_deg", [("huber", 0.5, 1.0), ("cauchy", 2.0, 0.5), ("tukey", 3.0, 1e-4)])
def test_robust_loss_survives_20_percent_gross_outliers(loss, k, max_deg):
    """20% of the lines pass 15–40 cm beside their point. Huber (convex) keeps a small bias from the constant
    pull of each outlier; Cauchy less; Tukey (redescending) ignores them and recovers the pose exactly."""
    chain = _toy_body()
    link_idx, local = _points_on_links(20)
    B, P = 2, chain.n_params
    truth = _base_pose(B, P, seed=7)
    X = chain.bound_points(truth, link_idx, local.expand(B, -1, -1))
    g = torch.Generator().manual_seed(8)
    bad = torch.rand(B, X.shape[1], generator=g) < 0.2
    wrong = X + (0.15 + 0.25 * torch.rand(B, X.shape[1], 1, generator=g, dtype=DT)) * torch.nn.functional.normalize(
        torch.randn(B, X.shape[1], 3, generator=g, dtype=DT), dim=-1)
    n, m, C = _lines_to(torch.where(bad[..., None], wrong, X), _cameras())
    start = _perturbed_joints(truth, g, [6, 10, 12, 16, 17, 18], deg=8.0)
    kw = dict(centers=C, focal=1000.0, pose=start)
    errs = {}
    for name, (lo, kk) in {"l2": ("l2", 1.0), loss: (loss, k)}.items():
        mod = PointToLineModality(chain, link_idx, local, n, m, loss=lo, loss_scale=kk, **kw)
        pose, _ = levenberg_marquardt(start, [mod], 60)
        errs[name] = ((pose - truth)[:, :3].abs().max().item(), _deg((pose - truth)[:, 3:].abs().max()))
    assert errs["l2"][0] > 0.01 or errs["l2"][1] > 3.0, errs                     # least squares is dragged off
    assert errs[loss][0] < 0.005 and errs[loss][1] < max_deg, errs              # robust stays within 5 mm


def test_batch_equals_separate_runs_with_point_lines():
    chain = _toy_body()
    link_idx, local = _points_on_links(5)
    B, P = 4, chain.n_params
    truth = _base_pose(B, P, seed=9)
    X = chain.bound_points(truth, link_idx, local.expand(B, -1, -1))
    g = torch.Generator().manual_seed(10)
    n, m, C = _lines_to(X + 0.005 * torch.randn(X.shape, generator=g, dtype=DT), _cameras())
    w = torch.rand(B, X.shape[1], generator=g, dtype=DT) + 0.5
    start = _perturbed_joints(truth, g, [6, 10, 13, 17, 19]) + 0.02 * torch.randn(B, P, generator=g, dtype=DT)
    args = dict(loss="huber", loss_scale=3.0, focal=900.0)
    mod = PointToLineModality(chain, link_idx, local, n, m, w, centers=C, pose=start, **args)
    pb, ib = levenberg_marquardt(start, [mod], 40)
    for i in range(B):
        s = slice(i, i + 1)
        mi = PointToLineModality(chain, link_idx, local, n[s], m[s], w[s], centers=C[s], pose=start[s], **args)
        pi, ii = levenberg_marquardt(start[s], [mi], 40)
        assert torch.allclose(pb[i], pi[0], atol=1e-10, rtol=0)
        assert ii.iterations.item() == ib.iterations[i].item()


def test_shapes_are_checked():
    chain = _toy_body()
    link_idx, local = _points_on_links(2)
    n = torch.zeros(1, len(link_idx), 3, dtype=DT)
    with pytest.raises(ValueError, match="n must be"):
        PointToLineModality(chain, link_idx, local, n[:, :-1], n)
    with pytest.raises(ValueError, match="point_weight"):
        PointToLineModality(chain, link_idx, local, n, n, torch.ones(1, 3, dtype=DT))
    with pytest.raises(ValueError, match="both centers and focal"):
        PointToLineModality(chain, link_idx, local, n, n, focal=500.0)


# --- the real rig -------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def real_rig():
    """The shipped rig; a rig that does not load is an error of these tests, never a skip."""
    from torchtrack.rig import Rig
    return Rig.load(dtype=DT)


def _rig_surface_points(rig, per_link=12, seed=0):
    """Points scattered around the rig's mesh vertices, per link (mesh-bound, as the region modality binds)."""
    g = torch.Generator().manual_seed(seed)
    mesh = rig.mesh
    idx = []
    for k in torch.unique(mesh.vertex_link).tolist():
        v = torch.nonzero(mesh.vertex_link == k).squeeze(-1)
        idx.append(v[torch.randperm(len(v), generator=g)[:per_link]])
    idx = torch.cat(idx)
    return mesh.vertex_link[idx], mesh.vertices[idx].to(DT)[None]


def test_real_rig_articulated_recovery_from_exact_correspondences(real_rig):
    rig = real_rig
    P = len(rig.param_names)
    link_idx, local = _rig_surface_points(rig)
    names = list(rig.param_names)
    B = 2
    truth = torch.zeros(B, P, dtype=DT)
    for j, v in {"right_knee": -0.6, "left_elbow": 0.8, "right_shoulder_x": 0.3, "left_hip_z": 0.2}.items():
        truth[:, names.index(j)] = v
    truth[:, :6] = torch.tensor([[0.1, 0.2, 0.9, 0.3, 0.0, 0.0], [-0.2, 0.1, 0.95, -1.0, 0.05, 0.0]], dtype=DT)
    lo, hi = rig.lower.to(DT), rig.upper.to(DT)
    truth = torch.minimum(torch.maximum(truth, lo + 0.05), hi - 0.05)      # inside the limits (±inf for the root)
    X = rig.bound_points(truth, link_idx, local.expand(B, -1, -1))
    n, m, C = _lines_to(X, _cameras())
    g = torch.Generator().manual_seed(3)
    perturbed = [names.index(j) for j in ("chest_x", "right_hip_x", "right_knee", "left_hip_z", "left_knee",
                                          "right_shoulder_z", "left_elbow", "neck_y")]
    start = _perturbed_joints(truth, g, perturbed)
    start = torch.minimum(torch.maximum(start, lo), hi)
    mod = PointToLineModality(rig, link_idx, local, n, m, centers=C, focal=1000.0, pose=start)
    pose, info = levenberg_marquardt(start, [mod], 60, lower=lo, upper=hi)
    err = (pose - truth).abs()
    assert err[:, :3].max() < 1e-5 and _deg(err[:, 3:].max()) < 1e-3, (info.status, err.max())


def _rig_truth_pose(rig, B):
    names = list(rig.param_names)
    truth = torch.zeros(B, len(names), dtype=DT)
    truth[:, :6] = torch.tensor([[0.1, 0.2, 0.9, 0.3, 0.05, -0.03], [-0.2, 0.1, 0.95, -1.0, 0.0, 0.04]],
                                dtype=DT)[:B]
    for j, v in {"right_knee": -0.6, "left_elbow": 0.8, "right_shoulder_x": 0.3, "left_hip_z": 0.2}.items():
        truth[:, names.index(j)] = v
    lo, hi = rig.lower.to(DT), rig.upper.to(DT)
    return torch.minimum(torch.maximum(truth, lo + 0.05), hi - 0.05)


def test_real_rig_modality_jacobian_matches_finite_differences(real_rig):
    rig = real_rig
    link_idx, local = _rig_surface_points(rig, per_link=3)
    pose = _rig_truth_pose(rig, 2)
    P = pose.shape[1]
    X = rig.bound_points(pose + 0.03, link_idx, local.expand(2, -1, -1))
    n, m, C = _lines_to(X, _cameras())
    mod = PointToLineModality(rig, link_idx, local, n, m, centers=C, focal=1000.0, pose=pose)
    J = mod.residuals(pose).J
    eps = 1e-6
    Jn = torch.stack([(mod.residuals(pose + eps * e, False).r - mod.residuals(pose - eps * e, False).r) / (2 * eps)
                      for e in torch.eye(P, dtype=DT)], -1)
    assert torch.allclose(J, Jn, atol=1e-5 * J.abs().max())


def test_real_rig_rigid_body_recovers_6dof_offset(real_rig):
    rig = real_rig
    link_idx, local = _rig_surface_points(rig, per_link=6)
    truth = _rig_truth_pose(rig, 2)
    P = truth.shape[1]
    X = rig.bound_points(truth, link_idx, local.expand(2, -1, -1))
    n, m, C = _lines_to(X, _cameras())
    start = truth.clone()
    start[:, :6] += torch.tensor([0.1, -0.07, 0.05, math.radians(20), math.radians(-8), math.radians(10)], dtype=DT)
    free = torch.zeros(P, dtype=torch.bool)
    free[:6] = True
    mod = PointToLineModality(rig, link_idx, local, n, m, centers=C, focal=1000.0, pose=start)
    pose, info = levenberg_marquardt(start, [mod], 30, free_mask=free)
    assert info.converged.all() and torch.equal(pose[:, 6:], start[:, 6:])
    assert (pose - truth).abs().max() < 1e-8


def test_real_rig_float32_with_camera_plucker_lines(real_rig):
    """The tracker's setting: float32 pose, lines from pixels through ``camera.plucker_lines``, 4 views."""
    from torchtrack.camera import look_at, plucker_lines

    rig = real_rig
    link_idx, local = _rig_surface_points(rig, per_link=10)
    B = 2
    truth = _rig_truth_pose(rig, B)
    X = rig.bound_points(truth, link_idx, local.expand(B, -1, -1))
    cams = [look_at(c, (0.0, 0.0, 0.9), fov=math.radians(50), width=656, height=490, name=f"c{i}")
            for i, c in enumerate(_cameras().tolist())]
    N = X.shape[1]
    view = torch.arange(N) % len(cams)
    n = torch.empty_like(X)
    m = torch.empty_like(X)
    C = torch.empty_like(X)
    for k, cam in enumerate(cams):
        sel = view == k
        uv, _ = cam.project(X[:, sel])
        nk, mk = plucker_lines(cam, uv)
        n[:, sel], m[:, sel], C[:, sel] = nk.to(DT), mk.to(DT), cam.center.to(DT)
    focal = float(cams[0].K[0, 0])
    names = list(rig.param_names)
    g = torch.Generator().manual_seed(2)
    start = _perturbed_joints(truth, g, [names.index(j) for j in ("right_hip_x", "left_knee", "right_elbow",
                                                                    "chest_y", "left_shoulder_z")])
    start[:, :3] += 0.03
    lo, hi = rig.lower.to(DT), rig.upper.to(DT)
    start = torch.minimum(torch.maximum(start, lo), hi)
    f32 = torch.float32
    mod = PointToLineModality(rig, link_idx, local.to(f32), n.to(f32), m.to(f32), centers=C.to(f32), focal=focal,
                              pose=start.to(f32), loss="huber", loss_scale=1.0)
    pose, info = levenberg_marquardt(start.to(f32), [mod], 40, lower=lo.to(f32), upper=hi.to(f32))
    assert pose.dtype == f32
    err = (pose.double() - truth).abs()
    Xe = rig.bound_points(pose.double(), link_idx, local.expand(B, -1, -1)) - X
    assert Xe.norm(dim=-1).max() < 2e-3, (info.status, Xe.norm(dim=-1).max())     # < 2 mm on every point
    assert _deg(err[:, 3:].max()) < 0.5, err.max()

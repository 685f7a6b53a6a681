"""Rig: FK against pybullet's own, Jacobian against autograd, points/markers/mesh shapes, limits, validation."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch

from torchtrack.core import InputError
from torchtrack.rig import BODY_LINKS, FEATURE_POINT_NAMES, MARKER_NAMES, PARAM_NAMES, Rig
from torchtrack.motion.deepmimic import (_LAYOUT, C_YUP_TO_ZUP, frames_to_pose, list_clips, read_frames,
                                         resolve_clip)

USED_CLIPS = ["humanoid3d_walk", "humanoid3d_run", "walker/0walk_forward", "walker/turn_left0",
              "walker/turn_left1", "walker/turn_right0", "walker/turn_right1"]


@pytest.fixture(scope="module")
def rig64():
    return Rig.load(dtype=torch.float64)


@pytest.fixture(scope="module")
def rig():
    return Rig.load()


def random_pose(rig, B, gen):
    """Poses inside the limits (root translation within 2 m, root angles within ±π)."""
    lo = torch.where(torch.isfinite(rig.lower), rig.lower, torch.tensor(-math.pi, dtype=rig.lower.dtype))
    hi = torch.where(torch.isfinite(rig.upper), rig.upper, torch.tensor(math.pi, dtype=rig.upper.dtype))
    u = torch.rand(B, rig.n_params, generator=gen, dtype=lo.dtype)
    pose = lo + (hi - lo) * u
    pose[:, :3] = (u[:, :3] - 0.5) * 4
    return pose


def test_param_names_and_limits(rig):
    assert rig.param_names == PARAM_NAMES and len(rig.param_names) == 34
    assert torch.isinf(rig.lower[:6]).all() and torch.isinf(rig.upper[:6]).all()
    assert torch.isfinite(rig.lower[6:]).all() and (rig.lower[6:] < rig.upper[6:]).all()
    for side in ("left", "right"):
        k, e = PARAM_NAMES.index(f"{side}_knee"), PARAM_NAMES.index(f"{side}_elbow")
        assert rig.lower[k].item() == pytest.approx(-math.pi) and rig.upper[k].item() == 0.0
        assert rig.lower[e].item() == 0.0 and rig.upper[e].item() == pytest.approx(math.pi)
    assert set(BODY_LINKS) <= set(rig.link_names)
    assert len(rig.feature_point_names) == 24 and rig.marker_names == MARKER_NAMES


def test_used_clips_within_limits(rig64):
    for clip in USED_CLIPS:
        pose = frames_to_pose(read_frames(resolve_clip(clip))[0])
        inside = (pose >= rig64.lower) & (pose <= rig64.upper)
        bad = [(PARAM_NAMES[p], float(pose[t, p])) for t, p in (~inside).nonzero().tolist()[:3]]
        assert inside.all(), f"{clip}: outside the joint limits: {bad}"


@pytest.fixture(scope="module")
def pybullet_humanoid():
    """DeepMimic's humanoid in one pybullet session for the module: (pybullet, client, body, joint index by name)."""
    pb = pytest.importorskip("pybullet")
    import pybullet_data
    cid = pb.connect(pb.DIRECT)
    try:
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        h = pb.loadURDF("humanoid/humanoid.urdf", [0, 0, 0], globalScaling=0.25, physicsClientId=cid,
                        flags=pb.URDF_MAINTAIN_LINK_ORDER)
        index = {pb.getJointInfo(h, j, physicsClientId=cid)[12].decode(): j
                 for j in range(pb.getNumJoints(h, physicsClientId=cid))}
        yield pb, cid, h, index
    finally:
        pb.disconnect(cid)


def _pybullet_link_positions(humanoid, frames, link_names):
    """pybullet's own FK: the URDF link frame origins (getLinkStates [4]) for every frame (T, 44), z-up (T, L, 3).
    Per frame one reset of the base, one of all joints and one FK query for all links."""
    pb, cid, h, index = humanoid
    joints = [index[joint] for joint, _, _ in _LAYOUT]
    links = [index[n] for n in link_names]
    out = np.empty((len(frames), len(links), 3))
    for t, f in enumerate(frames):
        # as DeepMimic's humanoid_stable_pd applies a frame (quaternions stored w-first)
        pb.resetBasePositionAndOrientation(h, f[1:4], [f[5], f[6], f[7], f[4]], physicsClientId=cid)
        q = [[f[col + 1], f[col + 2], f[col + 3], f[col]] if kind == "q" else [f[col]] for _, col, kind in _LAYOUT]
        pb.resetJointStatesMultiDof(h, joints, q, physicsClientId=cid)
        out[t] = [s[4] for s in pb.getLinkStates(h, links, computeForwardKinematics=True, physicsClientId=cid)]
    return out @ C_YUP_TO_ZUP.T


@pytest.mark.parametrize("clip", list_clips())
def test_fk_matches_pybullet(rig64, pybullet_humanoid, clip):
    """Every frame of every shipped clip: our batched FK (one call for the whole clip) against pybullet's."""
    frames, _ = read_frames(resolve_clip(clip))
    want = _pybullet_link_positions(pybullet_humanoid, frames, BODY_LINKS)
    got = rig64.link_transforms(frames_to_pose(frames))[:, rig64.link_index(BODY_LINKS), :3, 3].numpy()
    assert got.shape == want.shape == (len(frames), len(BODY_LINKS), 3)
    err = np.abs(got - want).max(axis=(1, 2))
    assert err.max() < 1e-5, f"{clip}: frame {int(err.argmax())} off by {err.max():.2e} m"


def test_points_batch_shapes(rig):
    names = list(FEATURE_POINT_NAMES) + list(MARKER_NAMES)
    for shape in [(), (5,), (2, 3)]:
        pose = torch.zeros(*shape, 34)
        assert rig.points(pose, names).shape == (*shape, len(names), 3)
        assert rig.markers(pose).shape == (*shape, 15, 3)
        assert rig.link_transforms(pose).shape == (*shape, len(rig.link_names), 4, 4)
    with pytest.raises(InputError):
        rig.points(torch.zeros(33), ["root"])
    with pytest.raises(InputError):
        rig.points(torch.zeros(34), ["nose"])


def test_rest_pose_geometry(rig64):
    """Rest pose: upright, facing +x, left side at +y; named points where the docs say."""
    p = dict(zip(rig64.point_names, rig64.points(torch.zeros(34), rig64.point_names)))
    assert p["lhip"][1] > 0 and p["rhip"][1] < 0 and p["lshoulder"][1] > 0
    assert p["headtop"][2] > p["head"][2] > p["neck"][2] > p["chest"][2] > p["belly"][2] > p["root"][2]
    assert p["ltoes"][0] > p["lankle"][0] + 0.1 and p["ltoes"][2] < p["lankle"][2]
    assert torch.allclose(p["lclavicle"], p["neck"]) and torch.allclose(p["rclavicle"], p["neck"])
    assert (p["lwrist"] - p["lfingers"]).norm().item() == pytest.approx(0.10)
    assert torch.allclose(p["pelvis"], p["root"]) and torch.allclose(p["thorax"], p["neck"])
    m = dict(zip(rig64.marker_names, rig64.markers(torch.zeros(34))))
    assert torch.allclose(m["head"], p["headtop"])
    # bone lengths of pybullet's humanoid x 0.25
    assert (p["lknee"] - p["lhip"]).norm().item() == pytest.approx(1.686184 * 0.25)
    assert (p["lelbow"] - p["lshoulder"]).norm().item() == pytest.approx(1.099152 * 0.25)
    # soles flat at the bottom of the feet
    for side in ("left", "right"):
        li, loc = rig64.sole_points(side)
        X = rig64.bound_points(torch.zeros(34), li, loc)
        assert 4 <= len(li) <= 8 and torch.allclose(X[:, 2], X[0, 2].expand(len(li)))
        assert X[:, 2].max() < p["ltoes"][2]


def test_jacobian_matches_autograd(rig64):
    gen = torch.Generator().manual_seed(0)
    pose = random_pose(rig64, 3, gen)
    names = list(rig64.point_names)
    li, loc = rig64.point_binding(names)
    loc = loc + 0.05 * torch.randn(3, len(names), 3, generator=gen, dtype=torch.float64)  # off-origin points
    X, J = rig64.jacobian(pose, li, loc)
    assert X.shape == (3, len(names), 3) and J.shape == (3, len(names), 3, 34)
    for b in range(3):
        f = lambda q: rig64.bound_points(q, li, loc[b])  # noqa: E731
        J_ad = torch.autograd.functional.jacobian(f, pose[b], vectorize=False)  # (N, 3, P)
        assert torch.allclose(J[b], J_ad, atol=1e-9), (J[b] - J_ad).abs().max()
    # central finite differences as an independent check
    eps = 1e-6
    for p in (0, 4, 7, 15, 30):
        d = torch.zeros(34, dtype=torch.float64)
        d[p] = eps
        fd = (rig64.bound_points(pose + d, li, loc) - rig64.bound_points(pose - d, li, loc)) / (2 * eps)
        assert torch.allclose(J[..., p], fd, atol=1e-7)
    # a point on the left forearm does not depend on right-leg joints
    lw = names.index("lwrist")
    assert (J[:, lw, :, PARAM_NAMES.index("right_knee")] == 0).all()


def test_forward_kinematics_matches_pytorch_kinematics(rig64, rig):
    """``link_transforms`` (pointer jumping over the tree) against pytorch-kinematics' level-by-level FK."""
    gen = torch.Generator().manual_seed(3)
    for r, tol in ((rig64, 1e-12), (rig, 2e-6)):
        pose = random_pose(r, 4, gen)
        ref = r.chain.forward_kinematics_tensor(pose.double()[:, r._to_chain]).transpose(0, 1)
        T = r.link_transforms(pose)
        assert T.shape == (4, len(r.link_names), 4, 4) and T.dtype == pose.dtype
        assert (T.double() - ref).abs().max() < tol
        assert torch.allclose(r.link_transforms(pose[1]), T[1])                      # unbatched
    pose = random_pose(rig64, 1, gen).requires_grad_(True)
    rig64.link_transforms(pose)[0, -1, :3, 3].sum().backward()                        # differentiable
    assert pose.grad is not None and torch.isfinite(pose.grad).all() and pose.grad.abs().sum() > 0


def test_directional_jacobian_is_the_projected_jacobian(rig64):
    gen = torch.Generator().manual_seed(4)
    pose = random_pose(rig64, 2, gen)
    li, loc = rig64.point_binding(list(rig64.point_names))
    e = torch.randn(2, li.shape[0], 3, generator=gen, dtype=torch.float64)
    X, J = rig64.jacobian(pose, li, loc)
    X2, Je = rig64.directional_jacobian(pose, li, loc, e)
    assert Je.shape == (2, li.shape[0], 34)
    assert torch.equal(X, X2)
    assert torch.allclose(Je, torch.einsum("bnk,bnkp->bnp", e, J), atol=1e-12)


def test_mesh(rig):
    m = rig.mesh
    V = m.vertices.shape[0]
    assert 2000 <= V <= 6000 and m.faces.shape[1] == 3 and int(m.faces.max()) < V
    assert m.vertex_link.shape == (V,) and m.vertex_group.shape == (V,)
    assert set(m.vertex_link.unique().tolist()) <= set(rig.link_index(list(BODY_LINKS)).tolist())
    assert set(m.vertex_group.unique().tolist()) == set(range(len(m.group_names)))
    assert torch.allclose(m.normals.norm(dim=-1), torch.ones(V))
    pose = torch.zeros(2, 3, 34)
    pose[..., 2] = 1.0
    Xv = rig.mesh_vertices(pose)
    assert Xv.shape == (2, 3, V, 3)
    # rest pose stands on the soles: the lowest vertex is the sole plane
    sole_z = rig.bound_points(pose[0, 0], *rig.sole_points("left"))[0, 2]
    assert Xv[0, 0, :, 2].min().item() == pytest.approx(sole_z.item(), abs=1e-4)
    assert rig.mesh_normals(pose).shape == (2, 3, V, 3)


def test_the_coarse_surface_is_the_same_shapes_in_fewer_triangles(rig64):
    fine, coarse = rig64.mesh, rig64.surface_mesh("coarse")
    assert rig64.surface_mesh("fine") is fine and rig64.surface_mesh("coarse") is coarse      # built once
    assert coarse.faces.shape[0] < 0.5 * fine.faces.shape[0]
    assert int(coarse.faces.max()) < coarse.vertices.shape[0]
    assert coarse.group_names == fine.group_names
    assert set(coarse.vertex_link.unique().tolist()) == set(fine.vertex_link.unique().tolist())
    assert torch.allclose(coarse.normals.norm(dim=-1), torch.ones(coarse.vertices.shape[0], dtype=torch.float64))
    for link in fine.vertex_link.unique().tolist():
        vf, vc = fine.vertices[fine.vertex_link == link], coarse.vertices[coarse.vertex_link == link]
        # the same shapes: each link's extent agrees to within the polygons' sag (3.4 % of a ~5 cm capsule radius),
        # and the coarse vertices lie on the shapes, no farther from the link's centre than the fine ones reach
        assert (vc.amin(0) - vf.amin(0)).abs().max() < 0.004 and (vc.amax(0) - vf.amax(0)).abs().max() < 0.004
        centre = vf.mean(0)
        assert (vc - centre).norm(dim=1).max() <= (vf - centre).norm(dim=1).max() + 1e-9
    grown = rig64.with_surface_offset(0.01).surface_mesh("coarse")
    assert torch.allclose(grown.vertices, coarse.vertices + 0.01 * coarse.normals)
    with pytest.raises(ValueError, match="mesh detail"):
        rig64.surface_mesh("medium")


def test_with_proportions(rig64):
    big = rig64.with_proportions({"left_hip": 1.03, "left_knee": 1.03})
    z = torch.zeros(34)
    base = dict(zip(rig64.point_names, rig64.points(z, rig64.point_names)))
    scaled = dict(zip(big.point_names, big.points(z, big.point_names)))
    thigh = lambda p: (p["lknee"] - p["lhip"]).norm()  # noqa: E731
    shin = lambda p: (p["lankle"] - p["lknee"]).norm()  # noqa: E731
    assert thigh(scaled) / thigh(base) == pytest.approx(1.03)
    assert shin(scaled) / shin(base) == pytest.approx(1.03)
    assert torch.allclose(scaled["rankle"], base["rankle"])
    # the thigh surface follows
    li = rig64.link_index(["left_hip"])[0]
    sel = rig64.mesh.vertex_link == li
    ext = lambda r: r.mesh.vertices[sel][:, 1].min()  # noqa: E731
    assert ext(big) / ext(rig64) == pytest.approx(1.03)
    with pytest.raises(InputError):
        rig64.with_proportions({"tail": 1.1})


def test_with_surface_offset_grows_the_surface_along_its_normals(rig64):
    grown = rig64.with_surface_offset(0.015)
    m0, m1 = rig64.mesh, grown.mesh
    assert torch.allclose(m1.vertices, m0.vertices + 0.015 * m0.normals)
    assert torch.equal(m1.faces, m0.faces) and torch.equal(m1.normals, m0.normals)
    pose = torch.zeros(34)
    pose[2], pose[10] = 1.0, 0.4
    assert torch.equal(grown.markers(pose), rig64.markers(pose))          # joints and markers unchanged
    # it is kept by the other variants, and replaced (not added) by another offset
    assert grown.with_proportions({"left_hip": 1.03}).surface_offset == 0.015
    assert grown.with_groups({"chest": "skin"}).surface_offset == 0.015
    assert torch.allclose(grown.with_surface_offset(-0.01).mesh.vertices, m0.vertices - 0.01 * m0.normals)
    assert rig64.surface_offset == 0.0 and "surface_offset=0.015" in repr(grown)
    for bad in (0.2, -0.1, float("nan"), True, "1cm"):
        with pytest.raises(InputError, match="surface_offset"):
            rig64.with_surface_offset(bad)


def test_urdf_validation(tmp_path, rig):
    src = rig.urdf_path.read_text()
    table = json.loads(rig.table_path.read_text())

    def write(urdf_text, tab):
        (tmp_path / "h.urdf").write_text(urdf_text)
        (tmp_path / "h.rig.json").write_text(json.dumps(tab))
        return tmp_path / "h.urdf"

    with pytest.raises(InputError, match="not found"):
        Rig.load(tmp_path / "missing.urdf")
    # a link that a point needs is gone (left_wrist and its joint removed)
    import xml.etree.ElementTree as ET
    robot = ET.fromstring(src)
    for el in list(robot):
        if el.get("name") == "left_wrist":
            robot.remove(el)
    with pytest.raises(InputError, match=r"h\.urdf: link left_wrist"):
        Rig.load(write(ET.tostring(robot, encoding="unicode"), table))
    # a point is missing from the table
    tab = json.loads(json.dumps(table))
    del tab["points"]["ltoes"]
    with pytest.raises(InputError, match=r"h\.rig\.json: points\.ltoes"):
        Rig.load(write(src, tab))
    # a joint of the pose vector is missing
    with pytest.raises(InputError, match="joint neck_y"):
        Rig.load(write(src.replace('name="neck_y"', 'name="neck_twist"'), table))
    shutil.copy(rig.table_path, tmp_path / "h.rig.json")
    (tmp_path / "h.urdf").write_text("<robot")
    with pytest.raises(InputError, match="h.urdf"):
        Rig.load(tmp_path / "h.urdf")


def test_moved_links_and_link_parents_follow_the_chain():
    rig = Rig.load()
    links = ["root", "chest", "left_hip", "left_knee", "left_ankle", "right_wrist"]
    assert rig.link_parents(links) == [-1, 0, 0, 2, 3, 1]          # the wrist's nearest listed ancestor: chest
    moved = rig.moved_links(links)
    assert moved.shape == (rig.n_params, len(links))
    names = list(rig.param_names)
    assert moved[names.index("left_knee")].tolist() == [False, False, False, True, True, False]
    assert moved[names.index("chest_z")].tolist() == [False, True, False, False, False, True]
    assert moved[names.index("root_tx")].all()

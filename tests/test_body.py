"""A subject's body (torchtrack.rig.body): the derivative of rig points by the segment-length factors, the neutral
body, the segment lengths, and body.json."""

import json

import pytest
import torch

from torchtrack.core import InputError
from torchtrack.data.keypoints import KEYPOINT_SITES
from torchtrack.rig import Rig
from torchtrack.rig.body import (LENGTH_SEGMENTS, SCALE_RANGE, THICKNESS_GROUPS, Body, BodyDerivative, load_body,
                                 save_body, segment_lengths_m)
from torchtrack.tracking.modalities.keypoints import site_binding
from inputs import assert_input_error

EPS = 1e-3          # pytorch-kinematics parses the URDF's offsets in float32: a smaller step measures that noise
FD_RTOL = 1e-4      # measured: ≤ 2.5e-5 of the largest derivative of each segment


@pytest.fixture(scope="module")
def rig():
    return Rig.load(dtype=torch.float64)


def random_poses(rig, n, seed):
    """(n, P) float64 poses within the joint limits, the root anywhere near the capture volume."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = rig.lower.clone(), rig.upper.clone()
    lo[:6] = torch.tensor([-1.0, -1.0, 0.5, -3.1, -0.5, -0.5], dtype=torch.float64)
    hi[:6] = torch.tensor([1.0, 1.0, 1.5, 3.1, 0.5, 0.5], dtype=torch.float64)
    return lo + (hi - lo) * torch.rand(n, rig.n_params, generator=g, dtype=torch.float64)


# ------------------------------------------------------------------------------------------- the derivative
@pytest.mark.parametrize("seed", [0, 1])
def test_body_derivative_matches_finite_differences(rig, seed):
    """∂X/∂s of every named rig point, every keypoint site and the sole points, for all 9 segments, at random
    poses and a random (non-neutral) body, against central differences of ``Rig.with_body``."""
    names = list(rig.point_names)
    sites = list(KEYPOINT_SITES)
    site_links = [KEYPOINT_SITES[s][0] for s in sites]
    sole = [rig.sole_points(side) for side in ("left", "right")]
    link_idx = torch.cat([rig.point_binding(names)[0], site_binding(rig, sites, KEYPOINT_SITES, nominal=True)[0],
                          *(li for li, _ in sole)])
    local = torch.cat([rig.point_binding(names)[1], site_binding(rig, sites, KEYPOINT_SITES, nominal=True)[1],
                       *(lo for _, lo in sole)])
    deriv = BodyDerivative(rig, link_idx, local)

    def points(s: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        r = rig.with_body(Body.from_vector(s))
        _, site_local = site_binding(r, sites, KEYPOINT_SITES)          # offsets scaled to r's body
        assert site_local.shape == (len(sites), 3) and r.link_index(site_links).tolist() == \
            link_idx[len(names):len(names) + len(sites)].tolist()
        return torch.cat([r.points(pose, names), r.bound_points(pose, r.link_index(site_links), site_local),
                          *(r.bound_points(pose, *r.sole_points(side)) for side in ("left", "right"))], dim=1)

    g = torch.Generator().manual_seed(100 + seed)
    s = 0.85 + 0.3 * torch.rand(len(LENGTH_SEGMENTS), generator=g, dtype=torch.float64)
    pose = random_poses(rig, 3, seed)
    J = deriv(rig.with_body(Body.from_vector(s)).link_transforms(pose))
    assert J.shape == (3, len(link_idx), 3, len(LENGTH_SEGMENTS)) and J.dtype == torch.float64
    for k, seg in enumerate(LENGTH_SEGMENTS):
        sp, sm = s.clone(), s.clone()
        sp[k] += EPS
        sm[k] -= EPS
        fd = (points(sp, pose) - points(sm, pose)) / (2 * EPS)
        scale = fd.abs().max()
        assert scale > 0.05, (seg, scale)                               # every segment moves some point
        err = (J[..., k] - fd).abs().max()
        assert err <= FD_RTOL * scale, (seg, float(err), float(scale))


def test_body_derivative_is_zero_where_a_segment_does_not_reach(rig):
    """The root's point moves with no segment; a wrist with the arm segments and the trunk/shoulders only."""
    li, lo = rig.point_binding(["root", "rwrist", "lankle"])
    J = BodyDerivative(rig, li, lo)(rig.link_transforms(random_poses(rig, 2, 5)))
    idx = {s: k for k, s in enumerate(LENGTH_SEGMENTS)}
    assert J[:, 0].abs().max() == 0
    for seg in ("pelvis_width", "thigh", "shank", "foot", "head"):
        assert J[:, 1, :, idx[seg]].abs().max() == 0, seg
    for seg in ("trunk", "shoulder_width", "upper_arm", "forearm", "head"):
        assert J[:, 2, :, idx[seg]].abs().max() == 0, seg
    for seg in ("trunk", "shoulder_width", "upper_arm", "forearm"):
        assert J[:, 1, :, idx[seg]].abs().max() > 0.05, seg


# ------------------------------------------------------------------------------------------- the neutral body
def test_neutral_body_is_the_bundled_rig(rig):
    neutral = rig.with_body(Body())
    pose = random_poses(rig, 4, 7)
    assert neutral.body.lengths == {k: 1.0 for k in LENGTH_SEGMENTS}
    assert neutral.point_names == rig.point_names and neutral.link_names == rig.link_names
    assert (neutral.points(pose, list(rig.point_names)) - rig.points(pose, list(rig.point_names))).abs().max() < 1e-12
    assert neutral.mesh.vertices.shape == rig.mesh.vertices.shape
    assert torch.equal(neutral.mesh.vertex_link, rig.mesh.vertex_link)
    assert (neutral.mesh_vertices(pose) - rig.mesh_vertices(pose)).abs().max() < 1e-12
    for side in ("left", "right"):
        assert torch.equal(neutral.sole_points(side)[1], rig.sole_points(side)[1])
    assert torch.equal(neutral.lower, rig.lower) and torch.equal(neutral.upper, rig.upper)
    assert segment_lengths_m(neutral) == pytest.approx(segment_lengths_m(rig), abs=1e-12)


def test_a_body_replaces_an_earlier_one(rig):
    """with_body applies to the rig as loaded: a body on a body rig is that body, not the product."""
    a = rig.with_body(Body({"thigh": 1.2}))
    b = a.with_body(Body({"shank": 0.9}))
    ref = rig.with_body(Body({"shank": 0.9}))
    pose = random_poses(rig, 2, 8)
    assert (b.points(pose, list(rig.point_names)) - ref.points(pose, list(rig.point_names))).abs().max() < 1e-12


def test_segment_lengths_reflect_the_factors(rig):
    nominal = segment_lengths_m(rig)
    assert list(nominal) == ["pelvis_width", "shoulder_width", "trunk", "thigh", "shank", "foot", "upper_arm",
                             "forearm", "head"]
    assert all(0.05 < v < 0.6 for v in nominal.values()), nominal
    for seg in LENGTH_SEGMENTS:
        got = segment_lengths_m(rig.with_body(Body({seg: 1.1})))
        for k, v in got.items():
            want = nominal[k] * (1.1 if k == seg else 1.0)
            assert v == pytest.approx(want, abs=1e-6), (seg, k, v, want)
    several = segment_lengths_m(rig.with_body(Body({"thigh": 1.08, "forearm": 0.93, "trunk": 1.05})))
    assert several["thigh"] == pytest.approx(nominal["thigh"] * 1.08, abs=1e-6)
    assert several["forearm"] == pytest.approx(nominal["forearm"] * 0.93, abs=1e-6)
    assert several["trunk"] == pytest.approx(nominal["trunk"] * 1.05, abs=1e-6)


def test_thickness_scales_the_surface_not_the_skeleton(rig):
    thick = rig.with_body(Body(thickness={"legs": 1.3}))
    pose = random_poses(rig, 1, 9)
    assert (thick.points(pose, list(rig.point_names)) - rig.points(pose, list(rig.point_names))).abs().max() < 1e-12
    assert (thick.mesh_vertices(pose) - rig.mesh_vertices(pose)).abs().max() > 0.005


# ------------------------------------------------------------------------------------------- body.json
def test_body_json_round_trip(rig, tmp_path):
    body = Body({"thigh": 1.08, "shank": 0.94, "upper_arm": 1.1, "head": 1.02}, {"arms": 0.9},
                info={"fitted_by": "test", "lm_cost": [1.0, 0.5]})
    body_rig = rig.with_body(body)
    path = save_body(tmp_path / "body.json", body, body_rig)
    assert path == tmp_path / "body.json" and [p.name for p in tmp_path.iterdir()] == ["body.json"]   # no temp left
    doc = json.loads(path.read_text())
    assert doc["format"] == "torchtrack-body" and doc["version"] == 1
    assert doc["segment_lengths_m"] == pytest.approx(segment_lengths_m(body_rig), abs=1e-12)
    back = load_body(path)
    assert back.lengths == body.lengths and back.thickness == body.thickness and back.info == body.info
    loaded = Rig.load(path)                                              # float32 like Rig.load() itself
    assert loaded.dtype == torch.float32 and loaded.body.lengths == body.lengths
    loaded64 = Rig.load(path, dtype=torch.float64)
    pose = random_poses(rig, 3, 10)
    names = list(rig.point_names)
    assert (loaded64.points(pose, names) - body_rig.points(pose, names)).abs().max() < 1e-12
    assert (loaded64.mesh_vertices(pose) - body_rig.mesh_vertices(pose)).abs().max() < 1e-12
    assert (loaded.points(pose.float(), names).double() - body_rig.points(pose, names)).abs().max() < 1e-5
    # without a rig: no segment lengths, the factors still round-trip; missing factors are 1
    (tmp_path / "b2.json").write_text(json.dumps({"format": "torchtrack-body", "length_scales": {"foot": 0.9},
                                                  "thickness_scales": {}}))
    b2 = load_body(tmp_path / "b2.json")
    assert b2.lengths["foot"] == 0.9 and all(b2.lengths[k] == 1.0 for k in LENGTH_SEGMENTS if k != "foot")
    assert b2.thickness == {k: 1.0 for k in THICKNESS_GROUPS}


def test_a_written_body_json_loads_with_its_segment_lengths(tmp_path):
    """body.json as ``init`` writes it (factors and the resulting segment lengths) loads as that body's rig."""
    body = Body({"thigh": 0.97, "trunk": 1.11, "foot": 1.3}, {"torso": 1.25, "legs": 1.12})
    path = save_body(tmp_path / "body.json", body, Rig.load(dtype=torch.float64).with_body(body))
    r = Rig.load(path, dtype=torch.float64)
    assert r.body.lengths == load_body(path).lengths == body.lengths
    assert r.body.thickness == body.thickness
    doc = json.loads(path.read_text())
    assert segment_lengths_m(r) == pytest.approx(doc["segment_lengths_m"], abs=1e-6)


def good_doc():
    return {"format": "torchtrack-body", "version": 1, "length_scales": {k: 1.0 for k in LENGTH_SEGMENTS},
            "thickness_scales": {k: 1.0 for k in THICKNESS_GROUPS}, "info": {}}


@pytest.mark.parametrize("change,field,words", [
    (lambda d: d.update(format="torchtrack-rig"), "format", ["'torchtrack-body'", "'torchtrack-rig'"]),
    (lambda d: d.pop("format"), "format", ["None"]),
    (lambda d: d.pop("length_scales"), "length_scales", ["missing"]),
    (lambda d: d.update(thickness_scales=[1.0, 1.0, 1.0]), "thickness_scales", ["not an object"]),
    (lambda d: d["length_scales"].update(thigh=2.5), "length_scales.thigh", ["[0.5, 2.0]", "2.5"]),
    (lambda d: d["length_scales"].update(shank=0.3), "length_scales.shank", ["[0.5, 2.0]"]),
    (lambda d: d["length_scales"].update(shank=0), "length_scales.shank", ["[0.5, 2.0]"]),
    (lambda d: d["length_scales"].update(forearm="1.1"), "length_scales.forearm", ["'1.1'"]),
    (lambda d: d["length_scales"].update(forearm=True), "length_scales.forearm", ["True"]),
    (lambda d: d["length_scales"].update(forearm=None), "length_scales.forearm", ["None"]),
    (lambda d: d["length_scales"].update(calf=1.0), "length_scales.calf", ["unknown", "thigh"]),
    (lambda d: d["thickness_scales"].update(hands=1.0), "thickness_scales.hands", ["unknown", "arms"]),
    (lambda d: d["thickness_scales"].update(arms=-1.0), "thickness_scales.arms", ["[0.5, 2.0]"]),
])
def test_bad_body_files(tmp_path, change, field, words):
    doc = good_doc()
    change(doc)
    path = tmp_path / "body.json"
    path.write_text(json.dumps(doc))
    assert SCALE_RANGE == (0.5, 2.0)
    assert_input_error(lambda: load_body(path), path, field, *words)
    assert_input_error(lambda: Rig.load(path), path, field, *words)


def test_body_file_not_json(tmp_path):
    path = tmp_path / "body.json"
    path.write_text('{"format": "torchtrack-body", "length_scales": {"thigh": NaN}, "thickness_scales": {}}')
    assert_input_error(lambda: load_body(path), path, "length_scales.thigh", "got nan")
    path.write_text('{"format": "torchtrack-body", ')
    assert_input_error(lambda: load_body(path), path, None, "not readable JSON")
    path.write_text("[1, 2]")
    assert_input_error(lambda: load_body(path), path, None, "JSON object")
    assert_input_error(lambda: Rig.load(tmp_path / "none.json"), tmp_path / "none.json", None, "not found")


def test_body_in_code_names_the_field():
    with pytest.raises(InputError) as e:
        Body({"thigh": 3.0})
    assert e.value.field == "lengths.thigh" and e.value.source is None
    assert Body.from_vector(torch.full((len(LENGTH_SEGMENTS),), 3.0)).lengths["thigh"] == SCALE_RANGE[1]

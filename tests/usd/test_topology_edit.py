"""A topology-changing edit (selected faces split 1->3) writes a layer with nothing stale."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from magicclay.usd.commit import commit_edit
from magicclay.usd.read import read_edit_input
from magicclay.usd.selection import faces_in_sphere
from magicclay.usd.skin import skinned_points
from magicclay.usd.validate import check_mesh, validation_errors
from tests.conftest import shared_data
from tests.usd.helpers import CESIUM_MAN, commit_split, quad_stage, split_selected

SKIN_TIMES = (1.0, 24.0, 48.0)
TORSO_CENTRE = np.array([0.0, 0.0, 1.0])
TORSO_RADIUS = 0.25


@pytest.fixture(scope="module")
def cesium_split(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cesium")
    source = shared_data(*CESIUM_MAN)
    edit_input = read_edit_input(source, require_selection=False)
    torso = faces_in_sphere(edit_input.points, edit_input.counts, edit_input.indices, TORSO_CENTRE, TORSO_RADIUS)
    edit_input.selected_faces[:] = False
    edit_input.selected_faces[torso] = True
    edited = split_selected(edit_input.surface_mesh(), edit_input.selected_triangles)
    committed = commit_edit(source, edit_input, edited, {"guidance": "none"}, "split", output=folder / "shot.usda")
    return source, edit_input, edited, committed


def test_split_edit_sizes_validation_and_skinning(cesium_split):
    source, edit_input, edited, committed = cesium_split
    stage = Usd.Stage.Open(str(committed.root_path))
    assert edit_input.selected_faces.sum() > 50
    assert check_mesh(stage, edit_input.prim_path, baseline_errors=validation_errors(Usd.Stage.Open(str(source)))) == []
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(edit_input.prim_path))
    assert len(mesh.GetFaceVertexCountsAttr().Get()) == len(edit_input.counts) + 2 * edit_input.selected_faces.sum()
    assert committed.summary.new_points == edit_input.selected_faces.sum()
    weights = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("skel:jointWeights").Get()).reshape(-1, 4)
    indices = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("skel:jointIndices").Get())
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)
    assert indices.min() >= 0 and indices.max() < len(edit_input.skin.joints)


def test_split_edit_keeps_frozen_points_bit_identical(cesium_split):
    source, edit_input, _, committed = cesium_split
    before, after = Usd.Stage.Open(str(source)), Usd.Stage.Open(str(committed.root_path))
    frozen = edit_input.frozen_welded()[edit_input.point_to_welded]
    old = np.asarray(UsdGeom.Mesh(before.GetPrimAtPath(edit_input.prim_path)).GetPointsAttr().Get())
    new = np.asarray(UsdGeom.Mesh(after.GetPrimAtPath(edit_input.prim_path)).GetPointsAttr().Get())
    assert old[frozen].tobytes() == new[: len(old)][frozen].tobytes()
    for name in ("primvars:st", "primvars:normals"):
        a = np.asarray(before.GetPrimAtPath(edit_input.prim_path).GetAttribute(name).Get())
        b = np.asarray(after.GetPrimAtPath(edit_input.prim_path).GetAttribute(name).Get())
        assert a[frozen].tobytes() == b[: len(a)][frozen].tobytes(), name
    for a, b in zip(skinned_points(before, edit_input.prim_path, SKIN_TIMES), skinned_points(after, edit_input.prim_path, SKIN_TIMES)):
        assert a[frozen].tobytes() == b[: len(a)][frozen].tobytes()


def test_quads_outside_selection_stay_quads(tmp_path):
    stage_path, prim = quad_stage(tmp_path)
    edit_input, committed = commit_split(stage_path, prim, [5, 6])
    stage = Usd.Stage.Open(str(committed.root_path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
    assert (counts == 4).sum() == 14 and (counts == 3).sum() == 2 * 2 * 3
    face_id = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("faceId").Get())
    assert sorted(set(face_id[counts == 3])) == [5, 6]
    assert list(face_id[counts == 4]) == [i for i in range(16) if i not in (5, 6)]
    heat = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("heat").Get())
    assert heat.shape == (len(mesh.GetPointsAttr().Get()),)
    np.testing.assert_array_equal(heat[:25], np.asarray(edit_input.primvars["heat"].values))
    left = UsdGeom.Subset(stage.GetPrimAtPath(f"{prim}/left"))
    assert list(face_id[np.asarray(left.GetIndicesAttr().Get())]) == [0, 4, 8, 12]
    assert check_mesh(stage, prim) == []


def test_new_points_take_a_parent_point_s_id_not_an_average(tmp_path):
    """An integer per-point primvar holds identities: a new point takes its nearest parent's."""
    from pxr import Sdf

    stage_path, prim = quad_stage(tmp_path)
    asset = Usd.Stage.Open(str(stage_path.with_name("grid.asset.usdc")))
    ids = UsdGeom.PrimvarsAPI(asset.GetPrimAtPath(prim)).CreatePrimvar("partId", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex)
    ids.Set(list(range(0, 7 * 25, 7)))
    asset.GetRootLayer().Save()
    edit_input, committed = commit_split(stage_path, prim, [5, 6])
    stage = Usd.Stage.Open(str(committed.root_path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    written = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("partId").Get())
    counts, indices = np.asarray(mesh.GetFaceVertexCountsAttr().Get()), np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    triangles = np.stack([indices[starts[counts == 3] + k] for k in range(3)], axis=1)
    assert len(written) == 25 + 4 and list(written[:25]) == list(range(0, 7 * 25, 7))
    for point in range(25, len(written)):
        around = set(triangles[(triangles == point).any(axis=1)].ravel().tolist()) - {point}
        assert written[point] in {7 * p for p in around}, "the id of a point of its parent triangle"
    assert check_mesh(stage, prim) == []


def test_a_left_handed_mesh_keeps_its_winding_and_its_outward_normals(tmp_path):
    """orientation = leftHanded: the polygons wind clockwise seen from outside. The edit works on
    outward triangles and writes its new ones in the mesh's own winding."""
    from pxr import Vt

    stage_path, prim = quad_stage(tmp_path)
    asset = Usd.Stage.Open(str(stage_path.with_name("grid.asset.usdc")))
    grid = UsdGeom.Mesh(asset.GetPrimAtPath(prim))
    quads = np.asarray(grid.GetFaceVertexIndicesAttr().Get()).reshape(-1, 4)
    grid.GetFaceVertexIndicesAttr().Set(Vt.IntArray(quads[:, ::-1].ravel().tolist()))
    grid.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    grid.CreateNormalsAttr(Vt.Vec3fArray([(0.0, 0.0, 1.0)] * 25))
    grid.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    asset.GetRootLayer().Save()
    edit_input, committed = commit_split(stage_path, prim, [5, 6], offset=0.0)
    corners = edit_input.points[edit_input.triangles]
    assert (np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])[:, 2] > 0).all(), "outward triangles"
    stage = Usd.Stage.Open(str(committed.root_path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    points, normals = np.asarray(mesh.GetPointsAttr().Get()), np.asarray(mesh.GetNormalsAttr().Get())
    counts, indices = np.asarray(mesh.GetFaceVertexCountsAttr().Get()), np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    new = points[np.stack([indices[starts[counts == 3] + k] for k in range(3)], axis=1)]
    assert (np.cross(new[:, 1] - new[:, 0], new[:, 2] - new[:, 0])[:, 2] < 0).all(), "new triangles wind as the kept quads do"
    np.testing.assert_allclose(normals[25:], [[0.0, 0.0, 1.0]] * 4, atol=1e-6)
    assert check_mesh(stage, prim) == []


def test_uniform_normals_are_kept_on_kept_faces_and_made_for_new_ones(tmp_path):
    from pxr import Vt

    stage_path, prim = quad_stage(tmp_path)
    asset = Usd.Stage.Open(str(stage_path.with_name("grid.asset.usdc")))
    grid = UsdGeom.Mesh(asset.GetPrimAtPath(prim))
    authored = np.tile([[0.0, 0.6, 0.8]], (16, 1)).astype(np.float32)  # tilted, to tell kept from made
    grid.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(authored))
    grid.SetNormalsInterpolation(UsdGeom.Tokens.uniform)
    asset.GetRootLayer().Save()
    edit_input, committed = commit_split(stage_path, prim, [5, 6], offset=0.0)
    stage = Usd.Stage.Open(str(committed.root_path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    counts, normals = np.asarray(mesh.GetFaceVertexCountsAttr().Get()), np.asarray(mesh.GetNormalsAttr().Get())
    assert len(normals) == len(counts) == 14 + 12
    np.testing.assert_array_equal(normals[counts == 4], authored[:14])
    np.testing.assert_allclose(normals[counts == 3], [[0.0, 0.0, 1.0]] * 12, atol=1e-6)
    assert check_mesh(stage, prim) == []


def test_triangle_ids_agree_with_and_without_flat_keys(monkeypatch):
    """Both ways of matching triangles (flat int64 keys, sorted rows for huge meshes) pair the
    same triangles: equal corners in the same cyclic order, in either list."""
    from magicclay.usd import transfer

    rng = np.random.default_rng(0)
    first = np.stack([rng.choice(30, 3, replace=False) for _ in range(400)])
    second = np.concatenate([np.roll(first[:200], 1, axis=1), first[200:, ::-1], first[:50] + 30])

    def pairs(ids):
        a, b = ids
        return a[:, None] == b[None, :]

    flat = pairs(transfer._triangle_ids(first, second, 60))
    monkeypatch.setattr(transfer, "MAX_FLAT_KEY_POINTS", 0)
    assert np.array_equal(flat, pairs(transfer._triangle_ids(first, second, 60)))
    assert flat[np.arange(200), np.arange(200)].all()


def _tangent_grid(tmp_path, left_handed: bool = False):
    """The quad grid with a bent st, a per-corner `tangents` float4 and a per-point `bitangents`
    (arbitrary values: the kept ones must come back as they were), and vertex normals."""
    from pxr import Sdf, Vt

    stage_path, prim = quad_stage(tmp_path)
    asset = Usd.Stage.Open(str(stage_path.with_name("grid.asset.usdc")))
    grid = UsdGeom.Mesh(asset.GetPrimAtPath(prim))
    points = np.asarray(grid.GetPointsAttr().Get())
    indices = np.asarray(grid.GetFaceVertexIndicesAttr().Get())
    if left_handed:
        grid.GetFaceVertexIndicesAttr().Set(Vt.IntArray(indices.reshape(-1, 4)[:, ::-1].ravel().tolist()))
        grid.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
        indices = indices.reshape(-1, 4)[:, ::-1].ravel()
    corner = points[indices]
    st = np.stack([corner[:, 0] / 4 + 0.05 * corner[:, 1] ** 2, corner[:, 1] / 4], axis=1).astype(np.float32)
    api = UsdGeom.PrimvarsAPI(grid)
    api.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying).Set(Vt.Vec2fArray.FromNumpy(st))
    rng = np.random.default_rng(0)
    api.CreatePrimvar("tangents", Sdf.ValueTypeNames.Float4Array, UsdGeom.Tokens.faceVarying).Set(
        Vt.Vec4fArray.FromNumpy(rng.standard_normal((len(indices), 4)).astype(np.float32)))
    api.CreatePrimvar("bitangents", Sdf.ValueTypeNames.Float3Array, UsdGeom.Tokens.vertex).Set(
        Vt.Vec3fArray.FromNumpy(rng.standard_normal((len(points), 3)).astype(np.float32)))
    grid.CreateNormalsAttr(Vt.Vec3fArray([(0.0, 0.0, 1.0)] * len(points)))
    grid.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    asset.GetRootLayer().Save()
    source = Usd.Stage.Open(str(stage_path))
    api = UsdGeom.PrimvarsAPI(source.GetPrimAtPath(prim))
    authored = {name: np.asarray(api.GetPrimvar(name).Get()) for name in ("tangents", "bitangents")}
    return stage_path, prim, authored


@pytest.mark.parametrize("left_handed", [False, True])
def test_tangent_frames_are_rebuilt_on_new_faces_and_kept_on_the_rest(tmp_path, left_handed):
    """New corners' tangents are MikkTSpace's on the written points, st and normals, and new
    points' bitangents unit and normal to the surface (blended, they were averages of whatever
    the parents held); kept corners' and frozen points' values are bit-identical."""
    from magicclay.mesh.tangents import corner_tangents
    from magicclay.usd.read import OTHER_WINDING, triangulate

    stage_path, prim, authored = _tangent_grid(tmp_path, left_handed)
    edit_input, committed = commit_split(stage_path, prim, [5, 6])
    stage = Usd.Stage.Open(str(committed.root_path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    api = UsdGeom.PrimvarsAPI(mesh)
    points = np.asarray(mesh.GetPointsAttr().Get())
    counts, indices = np.asarray(mesh.GetFaceVertexCountsAttr().Get()), np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
    st = np.asarray(api.GetPrimvar("st").ComputeFlattened())
    normals = np.asarray(mesh.GetNormalsAttr().Get())[indices]
    triangles, _, tri_corner = triangulate(counts, indices)
    if left_handed:
        triangles, tri_corner = triangles[:, OTHER_WINDING], tri_corner[:, OTHER_WINDING]
    expected, signs = corner_tangents(points, triangles, tri_corner, st, normals)
    tangents = np.asarray(api.GetPrimvar("tangents").ComputeFlattened())
    fresh = np.repeat(counts == 3, counts)
    kept_quads = np.delete(authored["tangents"].reshape(16, 4, 4), [5, 6], axis=0).reshape(-1, 4)
    assert np.array_equal(tangents[~fresh], kept_quads), "kept quads, in their order, keep their corners' tangents"
    np.testing.assert_allclose(tangents[fresh, :3], expected[fresh], atol=1e-5)
    np.testing.assert_array_equal(tangents[fresh, 3], signs[fresh])
    bitangents = np.asarray(api.GetPrimvar("bitangents").ComputeFlattened())
    frozen = edit_input.frozen_welded()[edit_input.point_to_welded]
    assert np.array_equal(bitangents[: len(frozen)][frozen], authored["bitangents"][frozen])
    rebuilt = np.ones(len(points), dtype=bool)
    rebuilt[: len(frozen)] = ~frozen
    point_normals = np.asarray(mesh.GetNormalsAttr().Get())[rebuilt]
    np.testing.assert_allclose(np.linalg.norm(bitangents[rebuilt], axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose((bitangents[rebuilt] * point_normals).sum(1), 0.0, atol=1e-6)
    assert check_mesh(stage, prim) == []

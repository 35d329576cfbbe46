"""Baked appearance through an edit: UDIM tiles on Spot, new materials, displayColor, skinning, blend shapes."""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest
import torch
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt

from magicclay.mesh.charts import uv_stretch
from magicclay.render.raster import texture
from magicclay.usd.assets import build_stage, load_obj
from magicclay.usd.bake import NEUTRAL_TEXELS, UNTEXTURED_GREY, Appearance, bake_texels, dilate, texel_density, unwrap
from magicclay.usd.commit import commit_edit
from magicclay.usd.images import asset_bytes, read_texels
from magicclay.usd.read import read_edit_input
from magicclay.usd.selection import faces_in_sphere
from magicclay.usd.shading import frozen_texture, read_textured_input
from magicclay.usd.skin import skinned_points
from magicclay.usd.validate import check_mesh, validation_errors
from tests.conftest import shared_data
from tests.usd.helpers import (BLEND_MOVED_POINTS, BLEND_SELECTED_FACES, CESIUM_MAN, blend_shape_stage, commit_split, indexed_skin_stage,
                               quad_stage, rigid_stage, spot_stage, split_selected)

TILE_RESOLUTION = 256
SMALL_TILE = 64
SAMPLES_PER_FACE = 16
MIN_FIELD_PSNR_DB = 30.0
# A field with another phase must score far below the bar, or the PSNR test proves nothing.
MAX_WRONG_FIELD_PSNR_DB = 20.0
SPOT_REGION_RADIUS = 0.2
# A point on Spot's snout, and how near a transferred flat colour comes back (8-bit tiles).
SPOT_NOSE = np.array([0.0, 0.3, 0.6])
RED_TOLERANCE = 0.05
FIELD_FREQUENCY = 3.0
FIELD_PHASE = (0.0, 1.0, 2.0)
SKIN_TIMES = (1.0, 24.0, 48.0)
TORSO_CENTRE = np.array([0.0, 0.0, 1.0])
TORSO_RADIUS = 0.15
WEIGHT_SUM_TOLERANCE = 1e-5


def color_field(points: torch.Tensor, phase: tuple[float, ...] = FIELD_PHASE) -> torch.Tensor:
    """A smooth colour field of position, inside [0.1, 0.9]."""
    return 0.5 + 0.4 * torch.sin(FIELD_FREQUENCY * points + torch.tensor(phase, device=points.device))


def select(edit_input, centre, radius):
    chosen = faces_in_sphere(edit_input.points, edit_input.counts, edit_input.indices, centre, radius)
    edit_input.selected_faces[:] = False
    edit_input.selected_faces[chosen] = True
    return edit_input


def linear_texels(path) -> tuple[np.ndarray, oiio.ImageSpec]:
    """Texels decoded to linear (row 0 at v = 0) and the file's spec, as OpenImageIO reads them."""
    spec = oiio.ImageBuf(str(path)).spec()
    # Convert a float copy: colorconvert keeps the buffer's pixel type, so 8-bit would requantize.
    buffer = oiio.ImageBuf(oiio.ImageBuf(str(path)).get_pixels(oiio.FLOAT))
    if oiio.ColorConfig().equivalent(spec.get_string_attribute("oiio:ColorSpace"), "srgb_rec709_scene"):
        buffer = oiio.ImageBufAlgo.colorconvert(buffer, "srgb_rec709_scene", "lin_rec709_scene")
    return np.ascontiguousarray(buffer.get_pixels(oiio.FLOAT)[::-1]), spec


def sample(texels: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookups of (N, 2) uv in [0, 1]² (USD st convention)."""
    tex = torch.from_numpy(texels[..., :3])[None]
    return texture(tex, torch.from_numpy(uv.astype(np.float32))[None, None], boundary_mode="clamp")[0, 0].numpy()


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10.0 * np.log10(1.0 / np.mean((a - b) ** 2)))


def random_barycentrics(count: int, generator: np.random.Generator) -> np.ndarray:
    """(count, SAMPLES_PER_FACE, 3) uniform points in a triangle."""
    r = generator.random((count, SAMPLES_PER_FACE, 2))
    flip = r.sum(-1) > 1.0
    r[flip] = 1.0 - r[flip]
    return np.concatenate([1.0 - r.sum(-1, keepdims=True), r], axis=-1)


def texcoords(stage: Usd.Stage, mesh_path: str, name: str = "st"):
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(mesh_path))
    primvar = UsdGeom.PrimvarsAPI(mesh).GetPrimvar(name)
    return mesh, np.asarray(primvar.Get()), np.asarray(primvar.GetIndices()), primvar


def tile_paths(stage: Usd.Stage, shader_path: str) -> dict[str, str]:
    attr = stage.GetPrimAtPath(shader_path).GetAttribute("inputs:file")
    layer = attr.GetPropertyStack(Usd.TimeCode.Default())[0].layer
    authored = attr.Get().path
    return {tile: path for path, tile in UsdShade.UdimUtils.ResolveUdimTilePaths(authored, layer)} or {"": layer.ComputeAbsolutePath(authored)}


def field_psnr_on_faces(stage, mesh_path, faces_mask, texels, uv_offset, phase=FIELD_PHASE, name="st") -> float:
    """PSNR of the texture sampled at random points of the masked triangles vs the field there."""
    mesh, values, indices, _ = texcoords(stage, mesh_path, name)
    points = np.asarray(mesh.GetPointsAttr().Get())
    corners = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)[faces_mask]
    uv_corners = values[indices.reshape(-1, 3)[faces_mask]] - np.asarray(uv_offset, dtype=np.float32)
    weights = random_barycentrics(len(corners), np.random.default_rng(0))
    positions = np.einsum("fsk,fkc->fsc", weights, points[corners]).reshape(-1, 3)
    uv = np.einsum("fsk,fkc->fsc", weights, uv_corners).reshape(-1, 2)
    expected = color_field(torch.from_numpy(positions.astype(np.float32)), phase).numpy()
    return psnr(sample(texels, uv), expected)


@pytest.fixture(scope="module")
def spot_baked(tmp_path_factory):
    folder = tmp_path_factory.mktemp("spot-bake")
    stage_path, prim = spot_stage(folder)
    edit_input = read_edit_input(stage_path, prim, require_selection=False)
    select(edit_input, edit_input.points[0], SPOT_REGION_RADIUS)
    original = Usd.Stage.Open(str(stage_path))
    before = {"st": texcoords(original, prim)[1:3], "errors": validation_errors(original)}
    edited = split_selected(edit_input.surface_mesh(), edit_input.selected_triangles)
    committed = commit_edit(stage_path, edit_input, edited, {"guidance": "none"}, "bake", appearance=Appearance(color_field))
    return edit_input, committed, before, Usd.Stage.Open(str(committed.root_path))


def test_new_faces_sample_the_field_from_tile_1002(spot_baked):
    edit_input, committed, before, stage = spot_baked
    _, values, indices, _ = texcoords(stage, edit_input.prim_path)
    new_faces = (indices.reshape(-1, 3) >= len(before["st"][0])).all(axis=1)
    assert new_faces.sum() == committed.summary.new_faces == 3 * edit_input.selected_faces.sum()
    new_uv = values[indices.reshape(-1, 3)[new_faces]]
    assert new_uv[..., 0].min() >= 1.0 and new_uv[..., 0].max() < 2.0 and new_uv[..., 1].min() >= 0.0
    tiles = tile_paths(stage, "/Spot/Materials/Surface/DiffuseTexture")
    texels, _ = linear_texels(tiles["1002"])
    assert field_psnr_on_faces(stage, edit_input.prim_path, new_faces, texels, (1.0, 0.0)) >= MIN_FIELD_PSNR_DB
    wrong_phase = (2.0, 0.0, 1.0)
    assert field_psnr_on_faces(stage, edit_input.prim_path, new_faces, texels, (1.0, 0.0), wrong_phase) < MAX_WRONG_FIELD_PSNR_DB


def test_frozen_faces_keep_st_bits_and_original_texels(spot_baked):
    edit_input, committed, before, stage = spot_baked
    old_values, old_indices = before["st"]
    _, values, indices, primvar = texcoords(stage, edit_input.prim_path)
    assert primvar.GetInterpolation() == UsdGeom.Tokens.faceVarying
    assert values[: len(old_values)].tobytes() == old_values.tobytes()
    kept_corners = np.repeat(~edit_input.selected_faces, edit_input.counts)
    kept_output = indices < len(old_values)
    assert indices[kept_output].tobytes() == old_indices[kept_corners].astype(indices.dtype).tobytes()
    tiles = tile_paths(stage, "/Spot/Materials/Surface/DiffuseTexture")
    original = shared_data("spot", "spot_texture.png")
    assert open(tiles["1001"], "rb").read() == original.read_bytes()
    uv = values[indices[kept_output]]
    np.testing.assert_array_equal(sample(linear_texels(tiles["1001"])[0], uv), sample(linear_texels(original)[0], uv))


def test_textures_and_material_validate(spot_baked):
    edit_input, committed, before, stage = spot_baked
    tiles = tile_paths(stage, "/Spot/Materials/Surface/DiffuseTexture")
    assert sorted(tiles) == ["1001", "1002"]
    for path in tiles.values():
        spec = linear_texels(path)[1]
        assert str(spec.format) == "uint8" and spec.get_string_attribute("oiio:ColorSpace") == "srgb_rec709_scene"
    shader = UsdShade.Shader(stage.GetPrimAtPath("/Spot/Materials/Surface/DiffuseTexture"))
    assert shader.GetInput("file").Get().path == f"./{committed.edit_id}.<UDIM>.png"
    assert shader.GetInput("sourceColorSpace").Get() == "sRGB"
    varname = UsdShade.Shader(stage.GetPrimAtPath("/Spot/Materials/Surface/StReader")).GetInput("varname")
    assert varname.GetTypeName() == Sdf.ValueTypeNames.String and varname.Get() == "st"
    assert check_mesh(stage, edit_input.prim_path, baseline_errors=before["errors"]) == []


def test_untextured_mesh_gets_a_baked_exr_material(tmp_path):
    points, faces, _ = load_obj(shared_data("spot", "spot_triangulated.obj"))
    stage_path, prim = build_stage(tmp_path / "plain.usda", points, faces, name="Plain")
    edit_input = select(read_edit_input(stage_path, prim, require_selection=False), points[0], SPOT_REGION_RADIUS)
    edited = split_selected(edit_input.surface_mesh(), edit_input.selected_triangles)
    appearance = Appearance(color_field, texture_format="exr", texture_resolution=TILE_RESOLUTION)
    committed = commit_edit(stage_path, edit_input, edited, {}, "bake", appearance=appearance)
    stage = Usd.Stage.Open(str(committed.root_path))
    material, _ = UsdShade.MaterialBindingAPI(stage.GetPrimAtPath(prim)).ComputeBoundMaterial()
    texture_path = f"{material.GetPath()}/DiffuseTexture"
    assert UsdShade.Shader(stage.GetPrimAtPath(texture_path)).GetInput("sourceColorSpace").Get() == "raw"
    (path,) = tile_paths(stage, texture_path).values()
    texels, spec = linear_texels(path)
    assert str(spec.format) == "half" and spec.get_string_attribute("oiio:ColorSpace") == "lin_rec709_scene"
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    values, corner_ids = np.asarray(st.Get()), np.asarray(st.GetIndices()).reshape(-1, 3)
    kept = (corner_ids == len(values) - 1).all(axis=1)
    assert kept.any() and not kept.all()
    assert field_psnr_on_faces(stage, prim, ~kept, texels, (0.0, 0.0)) >= MIN_FIELD_PSNR_DB
    assert values[-1][0] > 1.0 - NEUTRAL_TEXELS / texels.shape[1]
    np.testing.assert_allclose(texels[:, -NEUTRAL_TEXELS:], UNTEXTURED_GREY, atol=1e-3)
    assert check_mesh(stage, prim) == []


def test_displaycolor_on_quads(tmp_path):
    stage_path, prim = quad_stage(tmp_path)
    edit_input = read_edit_input(stage_path, prim, require_selection=False)
    edit_input.selected_faces[:] = False
    edit_input.selected_faces[[5, 6]] = True
    edited = split_selected(edit_input.surface_mesh(), edit_input.selected_triangles)
    committed = commit_edit(stage_path, edit_input, edited, {}, "paint", appearance=Appearance(color_field, colors="displaycolor"))
    stage = Usd.Stage.Open(str(committed.root_path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    display = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("displayColor")
    assert display.GetInterpolation() == UsdGeom.Tokens.vertex
    points = torch.from_numpy(np.array(mesh.GetPointsAttr().Get()))
    np.testing.assert_allclose(np.asarray(display.Get()), color_field(points).numpy(), atol=1e-6)
    assert committed.summary.bake.textures == [] and check_mesh(stage, prim) == []


def test_unwrap_keeps_faces_and_corners():
    points = np.random.default_rng(0).random((40, 3)).astype(np.float32)
    triangles = np.random.default_rng(1).integers(0, 40, (30, 3))
    triangles = triangles[(triangles[:, 0] != triangles[:, 1]) & (triangles[:, 1] != triangles[:, 2]) & (triangles[:, 0] != triangles[:, 2])]
    charts = unwrap(points, np.full(len(triangles), 3), triangles.ravel(), TILE_RESOLUTION)
    np.testing.assert_array_equal(charts.point[charts.indices], triangles)
    np.testing.assert_array_equal(charts.corner_ids, charts.indices.ravel())
    assert charts.values.min() >= 0.0 and charts.values.max() <= 1.0


def test_unwrap_keeps_polygons_whole():
    """A quad cage's polygons are unwrapped whole: every corner has one uv, shared by the
    polygon's fan triangles, even where a quad bends past the crease angle or the patch is split."""
    from tests.usd.helpers import quad_sphere

    points, quads, _ = quad_sphere(3)
    bent = points.copy()
    bent[quads[0, 2]] *= 1.8  # folds quad 0 along its fan diagonal
    charts = unwrap(bent, np.full(len(quads), 4), quads.ravel(), resolution=256)
    np.testing.assert_array_equal(charts.point[charts.corner_ids], quads.ravel())
    fan = charts.indices.reshape(len(quads), 2, 3)
    corner = charts.corner_ids.reshape(-1, 4)
    np.testing.assert_array_equal(fan[:, 0], corner[:, [0, 1, 2]])
    np.testing.assert_array_equal(fan[:, 1], corner[:, [0, 2, 3]])
    assert charts.faces == len(quads)


def test_unwrap_keeps_the_sides_of_a_seam_apart():
    from tests.mesh.test_charts import open_cone

    points, triangles = open_cone()
    charts = unwrap(points.astype(np.float32), np.full(len(triangles), 3), triangles.ravel(), resolution=256)
    uv = charts.values[charts.indices] * np.array(charts.size)
    assert charts.figures(points)["uv_charts"] == 1
    assert uv_stretch(points[triangles], uv, percentile=100) < 1.05, "each side of the seam kept its own uv"


def test_dilate_grows_rings_and_fills_background():
    texels = torch.zeros(9, 9, 3)
    filled = torch.zeros(9, 9, dtype=torch.bool)
    texels[4, 4], filled[4, 4] = torch.tensor([1.0, 0.5, 0.25]), True
    texels[0, 0], filled[0, 0] = torch.tensor([0.0, 0.0, 0.0]), True
    out = dilate(texels, filled, steps=1)
    torch.testing.assert_close(out[3:6, 3:6], texels[4, 4].expand(3, 3, 3))
    torch.testing.assert_close(out[1, 1], texels[0, 0])
    # Background takes the mean over filled texels: 9 grown around the centre, 4 around the corner.
    torch.testing.assert_close(out[8, 8], texels[4, 4] * 9 / 13)


@pytest.fixture(scope="module")
def cesium_baked(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cesium-bake")
    source = shared_data(*CESIUM_MAN)
    edit_input = select(read_edit_input(source, require_selection=False), TORSO_CENTRE, TORSO_RADIUS)
    edited = split_selected(edit_input.surface_mesh(), edit_input.selected_triangles)
    appearance = Appearance(color_field, texture_resolution=TILE_RESOLUTION)
    committed = commit_edit(source, edit_input, edited, {}, "torso", output=folder / "shot.usda", appearance=appearance)
    return source, edit_input, committed


def test_cesium_torso_bake_keeps_skinning(cesium_baked):
    source, edit_input, committed = cesium_baked
    before, after = Usd.Stage.Open(str(source)), Usd.Stage.Open(str(committed.root_path))
    frozen = edit_input.frozen_welded()[edit_input.point_to_welded]
    assert frozen.sum() < len(frozen)
    for a, b in zip(skinned_points(before, edit_input.prim_path, SKIN_TIMES), skinned_points(after, edit_input.prim_path, SKIN_TIMES)):
        assert a[frozen].tobytes() == b[: len(a)][frozen].tobytes()
    binding = UsdSkel.BindingAPI(after.GetPrimAtPath(edit_input.prim_path))
    k = edit_input.skin.influences
    weights = np.asarray(binding.GetJointWeightsPrimvar().Get()).reshape(-1, k)
    indices = np.asarray(binding.GetJointIndicesPrimvar().Get())
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=WEIGHT_SUM_TOLERANCE)
    assert indices.min() >= 0 and indices.max() < len(edit_input.skin.joints)
    assert check_mesh(after, edit_input.prim_path, baseline_errors=validation_errors(before)) == []


def test_cesium_vertex_st_becomes_indexed_facevarying(cesium_baked, tmp_path):
    source, edit_input, committed = cesium_baked
    after = Usd.Stage.Open(str(committed.root_path))
    _, values, indices, primvar = texcoords(after, edit_input.prim_path)
    old = edit_input.primvars["st"].values
    assert primvar.GetInterpolation() == UsdGeom.Tokens.faceVarying
    kept = np.repeat(~edit_input.selected_faces, edit_input.counts)
    kept_output = indices < len(old)
    assert values[: len(old)].tobytes() == old.tobytes()
    np.testing.assert_array_equal(indices[kept_output], edit_input.indices[kept])
    shader = _diffuse_shader(after, edit_input.material_binding)
    tiles = tile_paths(after, shader)
    assert sorted(tiles) == ["1001", "1002"]
    jpeg = tmp_path / "original.jpg"
    original_stage = Usd.Stage.Open(str(source))
    jpeg.write_bytes(asset_bytes(original_stage.GetPrimAtPath(shader).GetAttribute("inputs:file").Get().resolvedPath))
    converted, spec = read_texels(tiles["1001"])
    assert str(spec.format) == "uint8"
    np.testing.assert_array_equal(converted, read_texels(jpeg)[0])


def _diffuse_shader(stage, material_path):
    surface = UsdShade.Material(stage.GetPrimAtPath(material_path)).ComputeSurfaceSource()[0]
    sources, _ = surface.GetInput("diffuseColor").GetConnectedSources()
    return str(sources[0].source.GetPrim().GetPath())


def dense_offsets(stage: Usd.Stage, shape_path: str, num_points: int) -> np.ndarray:
    shape = UsdSkel.BlendShape(stage.GetPrimAtPath(shape_path))
    dense = np.zeros((num_points, 3), dtype=np.float32)
    dense[np.asarray(shape.GetPointIndicesAttr().Get())] = np.asarray(shape.GetOffsetsAttr().Get())
    return dense


def test_blend_shape_follows_the_split(tmp_path):
    stage_path, prim, shape_path = blend_shape_stage(tmp_path)
    source = Usd.Stage.Open(str(stage_path))
    before = dense_offsets(source, shape_path, len(UsdGeom.Mesh(source.GetPrimAtPath(prim)).GetPointsAttr().Get()))
    edit_input, committed = commit_split(stage_path, prim, BLEND_SELECTED_FACES)
    stage = Usd.Stage.Open(str(committed.root_path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    num_points = len(mesh.GetPointsAttr().Get())
    shape = UsdSkel.BlendShape(stage.GetPrimAtPath(shape_path))
    point_indices = np.asarray(shape.GetPointIndicesAttr().Get())
    assert UsdSkel.BlendShape.ValidatePointIndices(Vt.IntArray(point_indices.tolist()), num_points)[0]
    assert len(np.unique(point_indices)) == len(point_indices) == len(shape.GetOffsetsAttr().Get())
    after = dense_offsets(stage, shape_path, num_points)
    assert after[: len(before)].tobytes() == before.tobytes()
    # Each new point is the centroid of a split triangle: its offset is the mean of the parent's.
    triangles = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    centre = triangles.max(axis=1)
    around = triangles[centre >= len(before)]
    parents_sum = np.zeros((num_points, 3))
    np.add.at(parents_sum, around.max(axis=1), before[np.sort(around, axis=1)[:, :2]].sum(axis=1))
    new = np.arange(len(before), num_points)
    assert len(new) == len(BLEND_SELECTED_FACES) and np.abs(parents_sum[new]).max() > 0
    np.testing.assert_allclose(after[new], parents_sum[new] / 6.0, atol=1e-6)
    assert check_mesh(stage, prim) == []


def test_inbetweens_follow_their_shape_s_points(tmp_path):
    """Inbetween offsets run over the shape's pointIndices: re-sparsified with them, and new points get theirs."""
    stage_path, prim, shape_path = blend_shape_stage(tmp_path)
    asset = Usd.Stage.Open(str(stage_path.with_name("face.asset.usdc")))
    shape = UsdSkel.BlendShape(asset.GetPrimAtPath(shape_path))
    shape.CreateInbetween("half").SetOffsets(Vt.Vec3fArray.FromNumpy(0.5 * np.asarray(shape.GetOffsetsAttr().Get())))
    asset.GetRootLayer().Save()
    edit_input, committed = commit_split(stage_path, prim, BLEND_SELECTED_FACES)
    stage = Usd.Stage.Open(str(committed.root_path))
    shape = UsdSkel.BlendShape(stage.GetPrimAtPath(shape_path))
    point_indices = np.asarray(shape.GetPointIndicesAttr().Get())
    half = np.asarray(shape.GetInbetween("half").GetOffsets())
    assert len(half) == len(point_indices) > len(BLEND_MOVED_POINTS), "the new points move too"
    np.testing.assert_allclose(half, 0.5 * np.asarray(shape.GetOffsetsAttr().Get()), atol=1e-6)
    assert check_mesh(stage, prim) == []


def test_rigid_binding_stays_constant_through_a_split(tmp_path):
    """Constant joint influences (every point on one joint) cover the new points too."""
    stage_path, prim = rigid_stage(tmp_path)
    edit_input, committed = commit_split(stage_path, prim, BLEND_SELECTED_FACES)
    stage = Usd.Stage.Open(str(committed.root_path))
    binding = UsdSkel.BindingAPI(stage.GetPrimAtPath(prim))
    for primvar in (binding.GetJointIndicesPrimvar(), binding.GetJointWeightsPrimvar()):
        assert primvar.GetInterpolation() == UsdGeom.Tokens.constant and primvar.GetElementSize() == 1
    assert list(binding.GetJointIndicesPrimvar().Get()) == [0] and list(binding.GetJointWeightsPrimvar().Get()) == [1.0]
    points = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr().Get())
    assert len(points) == len(edit_input.points) + len(BLEND_SELECTED_FACES)
    np.testing.assert_allclose(skinned_points(stage, prim, [0.0])[0], points, atol=1e-6)
    assert check_mesh(stage, prim) == []


def test_indexed_influences_are_flattened_with_their_indices_blocked(tmp_path):
    """The edit authors the influences flattened: the input's indices must not apply to them."""
    stage_path, prim = indexed_skin_stage(tmp_path)
    source = Usd.Stage.Open(str(stage_path))
    before = np.asarray(UsdSkel.BindingAPI(source.GetPrimAtPath(prim)).GetJointIndicesPrimvar().ComputeFlattened())
    edit_input, committed = commit_split(stage_path, prim, BLEND_SELECTED_FACES)
    stage = Usd.Stage.Open(str(committed.root_path))
    binding = UsdSkel.BindingAPI(stage.GetPrimAtPath(prim))
    after = np.asarray(binding.GetJointIndicesPrimvar().ComputeFlattened())
    assert set(before.tolist()) == {0, 1} and np.array_equal(after[: len(before)], before)
    assert np.asarray(binding.GetJointWeightsPrimvar().ComputeFlattened()).tolist() == [1.0] * len(after)
    assert check_mesh(stage, prim) == []


def test_indexed_primvars_of_two_values_an_element_are_carried(tmp_path):
    """USD's indexed primvar with elementSize n has one index per element, picking n values: a
    vertex and a faceVarying pair, and a two-influence skin binding stored that way, go through an
    edit valid and with every kept element's values as they were."""
    from pxr import Sdf, UsdGeom

    from magicclay.usd.transfer import layout_output
    from tests.usd.helpers import quad_stage

    stage_path, prim = quad_stage(tmp_path)
    asset = Usd.Stage.Open(str(stage_path.with_name("grid.asset.usdc")))
    mesh = UsdGeom.Mesh(asset.GetPrimAtPath(prim))
    rest = np.asarray(mesh.GetPointsAttr().Get())
    points, corners = len(rest), sum(mesh.GetFaceVertexCountsAttr().Get())
    api = UsdGeom.PrimvarsAPI(mesh)
    pair = api.CreatePrimvar("pair", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex, 2)
    pair.Set(Vt.FloatArray([0.0, 1.0, 10.0, 11.0, 20.0, 21.0]))
    pair.SetIndices(Vt.IntArray([i % 3 for i in range(points)]))
    corner_pair = api.CreatePrimvar("cornerPair", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.faceVarying, 2)
    corner_pair.Set(Vt.FloatArray([5.0, 6.0, 7.0, 8.0]))
    corner_pair.SetIndices(Vt.IntArray([i % 2 for i in range(corners)]))
    asset.DefinePrim("/Grid", "SkelRoot")
    skeleton = UsdSkel.Skeleton.Define(asset, "/Grid/Skel")
    skeleton.CreateJointsAttr(["root", "root/tip"])
    skeleton.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)] * 2))
    skeleton.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)] * 2))
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().AddTarget(skeleton.GetPath())
    joints = binding.CreateJointIndicesPrimvar(constant=False, elementSize=2)
    joints.Set(Vt.IntArray([0, 1, 1, 0]))
    joints.SetIndices(Vt.IntArray([i % 2 for i in range(points)]))
    weights = binding.CreateJointWeightsPrimvar(constant=False, elementSize=2)
    weights.Set(Vt.FloatArray([0.75, 0.25]))
    weights.SetIndices(Vt.IntArray([0] * points))
    asset.GetRootLayer().Save()
    source = Usd.Stage.Open(str(stage_path))
    flat = {name: np.asarray(UsdGeom.PrimvarsAPI(source.GetPrimAtPath(prim)).GetPrimvar(name).ComputeFlattened())
            for name in ("pair", "cornerPair")}
    edit_input = read_edit_input(stage_path, prim, require_selection=False)
    assert not [p for pv in edit_input.primvars.values() for p in pv.check(edit_input.sizes)]
    edit_input.selected_faces[:] = False
    edit_input.selected_faces[[0, 5]] = True
    edited = split_selected(edit_input.surface_mesh(), edit_input.selected_triangles)
    committed = commit_edit(stage_path, edit_input, edited, {}, "split")
    stage = Usd.Stage.Open(str(committed.root_path))
    api = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(prim))
    after = np.asarray(api.GetPrimvar("pair").ComputeFlattened())
    assert np.array_equal(after[: len(flat["pair"])], flat["pair"]), "every surviving point keeps its pair"
    corner_source = layout_output(edit_input, edited).corner_source
    kept = corner_source >= 0
    corners_after = np.asarray(api.GetPrimvar("cornerPair").ComputeFlattened()).reshape(-1, 2)
    assert np.array_equal(corners_after[kept], flat["cornerPair"].reshape(-1, 2)[corner_source[kept]])
    assert check_mesh(stage, prim) == []
    np.testing.assert_allclose(skinned_points(stage, prim, [0.0])[0][:points], rest, atol=1e-6)


def test_udim_tiles_run_ten_to_a_row():
    from magicclay.usd.shading import udim_offset

    assert [udim_offset(t) for t in (1001, 1002, 1010, 1011, 1022)] == [(0, 0), (1, 0), (9, 0), (0, 1), (1, 2)]


def test_texel_density_of_a_unit_square():
    # A unit square mapped onto a whole 512² texture: 512² texels per unit area.
    square = np.array([[[0, 0, 0], [1, 0, 0], [1, 1, 0]], [[0, 0, 0], [1, 1, 0], [0, 1, 0]]], dtype=np.float32)
    assert np.isclose(texel_density(square[..., :2], square, (512, 512)), 512.0**2)
    assert np.isclose(texel_density(square[..., :2], square * 2, (512, 256)), 512.0 * 256 / 4)


def test_new_tile_matches_the_original_density_with_few_charts(spot_baked):
    _, committed, _, _ = spot_baked
    figures = committed.summary.bake.figures
    assert 0.95 < figures["texel_density_ratio"] < 1.05
    assert figures["uv_charts"] >= 1 and figures["charts_per_1000_faces"] == 1000 * figures["uv_charts"] / committed.summary.new_faces
    assert 1.0 <= figures["uv_stretch_p95"] < 1.5
    assert committed.quality == figures, "the texture figures reach the provenance"


def test_new_faces_on_the_old_surface_keep_the_input_texture(tmp_path):
    """Split faces lie on the input surface: with the transfer on, tile 1002 shows the input's
    texels there; with it off, the field's flat grey."""
    stage_path, prim = spot_stage(tmp_path)
    edit_input = read_edit_input(stage_path, prim, require_selection=False)
    select(edit_input, edit_input.points[0], SPOT_REGION_RADIUS)
    texture = frozen_texture(Usd.Stage.Open(str(stage_path)), edit_input)
    edited = split_selected(edit_input.surface_mesh(), edit_input.selected_triangles)
    grey = lambda points: torch.full((len(points), 3), 0.5)  # noqa: E731
    scores = {}
    for transfer in (True, False):
        appearance = Appearance(grey, transfer_from=texture if transfer else None)
        committed = commit_edit(stage_path, edit_input, edited, {}, "keep", output=tmp_path / f"shot-{transfer}.usda",
                                appearance=appearance)
        stage = Usd.Stage.Open(str(committed.root_path))
        texels, _ = linear_texels(tile_paths(stage, "/Spot/Materials/Surface/DiffuseTexture")["1002"])
        scores[transfer] = input_texture_psnr(stage, prim, edit_input, texture, texels)
    assert scores[True] >= MIN_FIELD_PSNR_DB and scores[False] < MAX_WRONG_FIELD_PSNR_DB


def test_a_stacked_edit_transfers_from_the_earlier_edit_s_tile(tmp_path):
    """The second edit's faces lie on the first edit's, textured by its tile 1002 (a flat red
    here): tile 1003 takes that red from tile 1002, not the field's grey."""
    stage_path, prim = spot_stage(tmp_path)
    first = select(read_edit_input(stage_path, prim, require_selection=False), SPOT_NOSE, SPOT_REGION_RADIUS)
    red = lambda points: torch.tensor([[0.9, 0.1, 0.1]]).expand(len(points), 3)  # noqa: E731
    commit_edit(stage_path, first, split_selected(first.surface_mesh(), first.selected_triangles), {}, "red",
                appearance=Appearance(red))
    second = read_textured_input(stage_path, prim, require_selection=False)
    _, values, indices, _ = texcoords(Usd.Stage.Open(str(stage_path)), prim)
    corner_u = values[indices][:, 0]
    second.selected_faces[:] = np.minimum.reduceat(corner_u, np.cumsum(second.counts) - second.counts) >= 1.0
    assert second.texture.usable[second.selected_triangles].all(), "the first edit's faces address its tile"
    grey = lambda points: torch.full((len(points), 3), 0.5)  # noqa: E731
    committed = commit_edit(stage_path, second, split_selected(second.surface_mesh(), second.selected_triangles), {}, "grey",
                            appearance=Appearance(grey, transfer_from=second.texture))
    stage = Usd.Stage.Open(str(committed.root_path))
    texels, _ = linear_texels(tile_paths(stage, "/Spot/Materials/Surface/DiffuseTexture")["1003"])
    mesh, values, indices, _ = texcoords(stage, prim)
    uv_corners = values[indices.reshape(-1, 3)]
    new_faces = uv_corners[..., 0].min(axis=1) >= 2.0
    weights = random_barycentrics(int(new_faces.sum()), np.random.default_rng(0))
    uv = np.einsum("fsk,fkc->fsc", weights, uv_corners[new_faces] - np.array([2.0, 0.0], dtype=np.float32)).reshape(-1, 2)
    assert np.abs(sample(texels, uv) - [0.9, 0.1, 0.1]).max(axis=1).mean() < RED_TOLERANCE


def input_texture_psnr(stage, prim, edit_input, texture, texels) -> float:
    """PSNR of tile 1002 at random points of the new faces against the input texture at the same
    points, looked up on the selected input triangle that contains each point."""
    mesh, values, indices, _ = texcoords(stage, prim)
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    corners = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    uv_corners = values[indices.reshape(-1, 3)]
    new_faces = uv_corners[..., 0].min(axis=1) >= 1.0
    weights = random_barycentrics(int(new_faces.sum()), np.random.default_rng(0))
    positions = np.einsum("fsk,fkc->fsc", weights, points[corners[new_faces]]).reshape(-1, 3)
    uv = np.einsum("fsk,fkc->fsc", weights, uv_corners[new_faces] - np.array([1.0, 0.0], dtype=np.float32)).reshape(-1, 2)
    parents = np.nonzero(edit_input.selected_triangles)[0]
    parent_corners = edit_input.points[edit_input.triangles[parents]].astype(np.float64)
    bary = _barycentrics(positions, parent_corners)
    inside = (bary > -1e-4).all(axis=2).argmax(axis=1)
    rows = np.arange(len(positions))
    expected_uv = np.einsum("nk,nkc->nc", bary[rows, inside], texture.uv[parents[inside]])
    expected = sample(np.ascontiguousarray(texture.image[::-1]), expected_uv)
    return psnr(sample(texels, uv), expected)


def _barycentrics(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(N, T, 3) barycentrics of every point (N, 3) in the plane of every triangle (T, 3, 3)."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    v0, v1, v2 = b - a, c - a, points[:, None] - a[None]
    d00, d01, d11 = (v0 * v0).sum(-1), (v0 * v1).sum(-1), (v1 * v1).sum(-1)
    d20, d21 = (v2 * v0).sum(-1), (v2 * v1).sum(-1)
    denominator = d00 * d11 - d01 * d01
    v = (d11 * d20 - d01 * d21) / denominator
    w = (d00 * d21 - d01 * d20) / denominator
    return np.stack([1.0 - v - w, v, w], axis=-1)


def _small_charts():
    points, faces, _ = load_obj(shared_data("spot", "spot_triangulated.obj"))
    charts = unwrap(points, np.full(CUDA_FACES, 3), faces[:CUDA_FACES].ravel(), TILE_RESOLUTION)
    return torch.from_numpy(points[charts.point]), torch.from_numpy(charts.values), torch.from_numpy(charts.indices)


CUDA_FACES = 200


@pytest.mark.cuda
def test_bake_texels_on_cuda_matches_cpu():
    points, uv, triangles = _small_charts()
    cpu = bake_texels(color_field, points, uv, triangles, TILE_RESOLUTION)
    cuda = bake_texels(color_field, points.cuda(), uv.cuda(), triangles.cuda(), TILE_RESOLUTION)
    assert cuda.device.type == "cuda"
    # Texels on chart borders may differ where the two rasterizers break coverage ties differently.
    close = (cuda.cpu() - cpu).abs().amax(dim=-1) < 1e-4
    assert close.float().mean() > 0.99


# Half floats keep 11 significant bits: relative error below 2^-11 on decoded texels.
HALF_RELATIVE_ERROR = 2.0**-11


def test_exr_over_an_srgb_texture_converts_tile_1001_texel_for_texel(tmp_path):
    stage_path, prim = spot_stage(tmp_path)
    edit_input = select(read_edit_input(stage_path, prim, require_selection=False), np.zeros(3), SPOT_REGION_RADIUS)
    edited = split_selected(edit_input.surface_mesh(), edit_input.selected_triangles)
    appearance = Appearance(color_field, texture_format="exr", texture_resolution=SMALL_TILE)
    committed = commit_edit(stage_path, edit_input, edited, {}, "exr", appearance=appearance)
    assert any("converted texel for texel" in w for w in committed.summary.warnings)
    stage = Usd.Stage.Open(str(committed.root_path))
    shader = UsdShade.Shader(stage.GetPrimAtPath("/Spot/Materials/Surface/DiffuseTexture"))
    assert shader.GetInput("sourceColorSpace").Get() == "raw"
    tiles = tile_paths(stage, str(shader.GetPath()))
    converted, spec = linear_texels(tiles["1001"])
    original, original_spec = linear_texels(shared_data("spot", "spot_texture.png"))
    assert str(spec.format) == "half" and (spec.width, spec.height) == (original_spec.width, original_spec.height)
    np.testing.assert_allclose(converted, original[..., :3], rtol=HALF_RELATIVE_ERROR, atol=1e-7)


def test_frozen_texture_of_spot_is_its_linear_texture_on_every_triangle(tmp_path):
    from magicclay.render.mesh_renderer import MeshTexture, texture_colors

    stage_path, prim = spot_stage(tmp_path)
    stage = Usd.Stage.Open(str(stage_path))
    edit_input = read_edit_input(stage, prim, require_selection=False)
    look = frozen_texture(stage, edit_input)
    stored, _ = read_texels(shared_data("spot", "spot_texture.png"))
    assert look.uv.shape == (len(edit_input.triangles), 3, 2) and look.usable.all()
    assert look.image.shape == stored[..., :3].shape and look.image.dtype == np.float32
    # sRGB decoded to linear: darker on average, same extremes, rows flipped to row 0 = top.
    srgb = stored[::-1, :, :3]
    linear = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(look.image, linear, atol=2e-3)
    # The renderer's texture lookup at a triangle's centroid reads the texel under its st.
    triangle = 100
    centre = torch.tensor([[1 / 3, 1 / 3]])
    mesh_texture = MeshTexture(torch.from_numpy(look.uv), torch.from_numpy(look.image), torch.ones(len(look.uv), dtype=torch.bool))
    colour = texture_colors(mesh_texture, torch.tensor([triangle]), centre)[0].numpy()
    u, v = look.uv[triangle].mean(axis=0)
    height, width = look.image.shape[:2]
    texel = look.image[int((1 - v) * height), int(u * width)]
    np.testing.assert_allclose(colour, texel, atol=0.05)


def test_untextured_input_has_no_frozen_texture(tmp_path):
    stage_path, prim = quad_stage(tmp_path)
    stage = Usd.Stage.Open(str(stage_path))
    assert frozen_texture(stage, read_edit_input(stage, prim, require_selection=False)) is None

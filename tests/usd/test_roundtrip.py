"""Writing back an unchanged mesh as an edit layer composes to exactly the input."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Usd

from magicclay.usd.commit import commit_edit
from magicclay.usd.read import read_edit_input
from magicclay.usd.skin import skinned_points
from tests.conftest import shared_data
from tests.usd.helpers import CESIUM_MAN, RIGGED_SIMPLE, spot_stage

GEOMETRY = ("points", "faceVertexCounts", "faceVertexIndices", "normals")
SKIN_TIMES = (1.0, 24.0, 48.0)


def _select_first_faces(edit_input, count=40):
    edit_input.selected_faces[:] = False
    edit_input.selected_faces[:count] = True


def _composed_values(stage: Usd.Stage, prim_path: str, time=Usd.TimeCode.Default()) -> dict:
    prim = stage.GetPrimAtPath(prim_path)
    names = [n for n in GEOMETRY if prim.GetAttribute(n).HasValue()]
    names += [a.GetName() for a in prim.GetAttributes() if a.GetName().startswith("primvars:") and a.HasValue()]
    return {name: np.asarray(prim.GetAttribute(name).Get(time)) for name in names}


def _assert_same(before: dict, after: dict) -> None:
    assert before.keys() == after.keys()
    for name, value in before.items():
        assert value.shape == after[name].shape, name
        assert value.tobytes() == after[name].tobytes(), name


@pytest.mark.parametrize("asset", [CESIUM_MAN, RIGGED_SIMPLE], ids=["CesiumMan", "RiggedSimple"])
def test_unchanged_skinned_asset_round_trips(tmp_path, asset):
    source = shared_data(*asset)
    edit_input = read_edit_input(source, require_selection=False)
    _select_first_faces(edit_input)
    committed = commit_edit(source, edit_input, edit_input.surface_mesh(), {"guidance": "none"}, "roundtrip", output=tmp_path / "shot.usda")
    before, after = Usd.Stage.Open(str(source)), Usd.Stage.Open(str(committed.root_path))
    _assert_same(_composed_values(before, edit_input.prim_path), _composed_values(after, edit_input.prim_path))
    for expected, got in zip(skinned_points(before, edit_input.prim_path, SKIN_TIMES), skinned_points(after, edit_input.prim_path, SKIN_TIMES)):
        assert expected.tobytes() == got.tobytes()


def test_unchanged_spot_round_trips_in_place(tmp_path):
    stage_path, prim = spot_stage(tmp_path)
    before = _composed_values(Usd.Stage.Open(str(stage_path)), prim)
    edit_input = read_edit_input(stage_path, prim, require_selection=False)
    _select_first_faces(edit_input)
    committed = commit_edit(stage_path, edit_input, edit_input.surface_mesh(), {"guidance": "none"}, "roundtrip")
    assert committed.root_path == stage_path
    _assert_same(before, _composed_values(Usd.Stage.Open(str(stage_path)), prim))


def test_a_static_mesh_written_as_one_time_sample_round_trips(tmp_path):
    """Some exporters write a static mesh as one time sample: its points, topology and UVs are
    read there, not at the default time, which has none of them."""
    stage_path, prim = spot_stage(tmp_path)
    asset = Usd.Stage.Open(str(stage_path.with_name("spot.asset.usdc")))
    for attribute in asset.GetPrimAtPath(prim).GetAttributes():
        if attribute.HasAuthoredValue():
            value = attribute.Get()
            attribute.Clear()
            attribute.Set(value, 1.0)
    asset.GetRootLayer().Save()
    before = _composed_values(Usd.Stage.Open(str(stage_path)), prim, Usd.TimeCode.EarliestTime())
    assert "primvars:st" in before and asset.GetPrimAtPath(prim).GetAttribute("points").GetNumTimeSamples() == 1
    edit_input = read_edit_input(stage_path, prim, require_selection=False)
    _select_first_faces(edit_input)
    commit_edit(stage_path, edit_input, edit_input.surface_mesh(), {"guidance": "none"}, "roundtrip")
    _assert_same(before, _composed_values(Usd.Stage.Open(str(stage_path)), prim, Usd.TimeCode.EarliestTime()))


def test_cesium_man_welds_seams_with_exact_map_back():
    edit_input = read_edit_input(shared_data(*CESIUM_MAN), require_selection=False)
    assert len(edit_input.points) == 3273 and len(edit_input.welded_points) == 2338
    assert edit_input.welded_points[edit_input.point_to_welded].tobytes() == edit_input.points.tobytes()


def test_a_usd_reference_is_placed_in_the_edited_stage_s_units_and_up_axis(tmp_path):
    """A reference authored in centimetres with Z up, for a stage in metres with Y up."""
    from pxr import UsdGeom

    from magicclay.usd.assets import build_stage
    from magicclay.usd.read import read_reference_mesh

    stage_path, prim = spot_stage(tmp_path)
    quad = np.array([[0, 0, 0], [100, 0, 0], [100, 0, 100], [0, 0, 100]], dtype=np.float32)
    reference, _ = build_stage(tmp_path / "ref" / "quad.usda", quad, np.array([[0, 1, 2], [0, 2, 3]]), up_axis=UsdGeom.Tokens.z)
    shot = Usd.Stage.Open(str(reference))
    UsdGeom.SetStageMetersPerUnit(shot, UsdGeom.LinearUnits.centimeters)
    shot.GetRootLayer().Save()
    points, _ = read_reference_mesh(reference).placed(read_edit_input(stage_path, prim, require_selection=False))
    np.testing.assert_allclose(points.max(axis=0), [1.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(points.min(axis=0), [0.0, 0.0, 0.0], atol=1e-6)


def test_cameras_stand_on_the_local_axis_the_transform_turns_up():
    """A Z-up asset turned a quarter about X into a Y-up shot is Z up in its own points."""
    from pxr import Gf

    from magicclay.usd.read import EditInput

    def local_up(stage_up, matrix):
        edit_input = EditInput.__new__(EditInput)
        edit_input.up_axis, edit_input.local_to_world = stage_up, matrix
        return edit_input.local_up_axis

    quarter = Gf.Matrix4d().SetRotate(Gf.Rotation(Gf.Vec3d(1, 0, 0), -90))
    assert local_up("Y", Gf.Matrix4d(1.0)) == "Y" and local_up("Z", Gf.Matrix4d(1.0)) == "Z"
    assert local_up("Y", quarter) == "Z" and local_up("Z", quarter.GetInverse()) == "Y"
    assert local_up("Y", Gf.Matrix4d().SetRotate(Gf.Rotation(Gf.Vec3d(0, 1, 0), 40)) * Gf.Matrix4d().SetScale(3.0)) == "Y"
    assert local_up("Y", Gf.Matrix4d().SetRotate(Gf.Rotation(Gf.Vec3d(0, 0, 1), 90))) == "Y", "X up: the stage's"
    half = Gf.Matrix4d().SetRotate(Gf.Rotation(Gf.Vec3d(1, 0, 0), 180))
    assert local_up("Y", half) == "-Y" and local_up("Z", half) == "-Z", "upside down: its own axis, negative"
    assert local_up("Y", quarter.GetInverse()) == "-Z"


def test_cameras_stand_upside_down_on_a_negative_up_axis():
    """Cameras of a prim turned upside down have the world's up: along its own negative axis."""
    import math

    import torch

    from magicclay.render.camera import cameras_along, orbit_cameras

    for axis, up in (("-Y", (0.0, -1.0, 0.0)), ("-Z", (0.0, 0.0, -1.0)), ("Z", (0.0, 0.0, 1.0))):
        camera = orbit_cameras(torch.tensor([0.0]), torch.tensor([0.0]), 2.0, math.radians(50.0), up_axis=axis)
        view_up = camera.world_to_cam[0, 1, :3]  # the camera's up row, in world coordinates
        assert torch.allclose(view_up, torch.tensor(up), atol=1e-6), (axis, view_up)
        eye = camera.eye[0] / camera.eye[0].norm()
        again = cameras_along(eye[None], 2.0, math.radians(50.0), up_axis=axis)
        assert torch.allclose(again.world_to_cam, camera.world_to_cam, atol=1e-5)

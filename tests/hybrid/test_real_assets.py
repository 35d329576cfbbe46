"""The quality gate on assets unlike Spot, at its defaults: an edit that makes nothing worse lands
(low-poly skinned game assets edited twice, an open face whose lips touch sculpted toward a
smile), a damaging one is refused, naming the figure, its values and the polygons."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from magicclay.cli import main
from magicclay.errors import EXIT_OK, QualityGateError
from magicclay.hybrid.config import QualityConfig
from magicclay.mesh.quality import measure_quality
from magicclay.usd.assets import build_stage
from magicclay.usd.commit import commit_edit
from magicclay.usd.read import read_edit_input
from tests.conftest import shared_data
from tests.hybrid.helpers import TINY_SETTINGS, settings_toml
from tests.interop.test_blender_import import RIGGED_PRIM, RIGGED_TOP, shot_over
from magicclay.bench.reach import SMILE, lips_mesh
from tests.usd.helpers import CESIUM_MAN, RIGGED_SIMPLE, quad_sphere

CESIUM_PRIM = "/CesiumMan/Geom/Z_UP/Armature/Skeleton_torso_joint_1_3/Cesium_Man_2"
# CesiumMan's head, in the mesh's local space (Z up, about 1.5 tall).
CESIUM_HEAD = "0,0,1.35,0.22"
# The mouth of `lips_mesh`, and beyond it the cheeks around it.
MOUTH = "0,-0.3,0.45,0.5"


@pytest.fixture(scope="module")
def tiny_toml(tmp_path_factory):
    path = tmp_path_factory.mktemp("settings") / "tiny.toml"
    path.write_text(settings_toml(TINY_SETTINGS, skip=("iterations",)))
    return path


def edit(stage, reference, settings, report, iterations: int = 8) -> dict:
    assert main(["edit", str(stage), "--reference", str(reference), "--config", str(settings), "--iterations", str(iterations),
                 "--json", str(report)]) == EXIT_OK, report.read_text() if report.exists() else ""
    return json.loads(report.read_text())


@pytest.mark.parametrize("asset, prim, region", [(RIGGED_SIMPLE, RIGGED_PRIM, RIGGED_TOP), (CESIUM_MAN, CESIUM_PRIM, CESIUM_HEAD)],
                         ids=["RiggedSimple", "CesiumMan"])
def test_low_poly_skinned_assets_take_two_edits(tmp_path, tiny_toml, asset, prim, region):
    source = shared_data(*asset)
    stage = shot_over(source, tmp_path / "shot.usda")
    assert main(["select", str(stage), "--prim", prim, "--sphere", region]) == EXIT_OK
    first = edit(stage, source, tiny_toml, tmp_path / "first.json")
    second = edit(stage, source, tiny_toml, tmp_path / "second.json")
    assert second["layer"] != first["layer"]
    if asset == RIGGED_SIMPLE:
        # A coarse input (median region edge 0.68 of the frame): what the identity edit leaves
        # alone keeps its faces, where ROAR rounds used to round the facets off.
        assert first["faces_after"] == first["faces_before"] == second["faces_after"]
    for report in (first, second):
        assert "input_uv_charts" in report["quality"] and "input_slivers" in report["quality"]


def test_touching_lips_take_a_smile(tmp_path, tiny_toml):
    points, triangles = lips_mesh()
    stage, _ = build_stage(tmp_path / "face.usda", points, triangles, name="Face")
    target, _ = build_stage(tmp_path / "smile.usda", lips_mesh(SMILE)[0], triangles, name="Smile")
    assert main(["select", str(stage), "--sphere", MOUTH]) == EXIT_OK
    quality = edit(stage, target, tiny_toml, tmp_path / "report.json", iterations=10)["quality"]
    assert quality["input_self_intersecting"] > 0 and quality["target_self_intersecting"] > 0


def _sphere_stage(folder):
    points, quads, _ = quad_sphere(6)
    triangles = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    stage, prim = build_stage(folder / "ball.usda", points, triangles, name="Ball")
    edit_input = read_edit_input(stage, prim, require_selection=False)
    edit_input.selected_faces[:] = points[triangles].mean(axis=1)[:, 1] > 0.3
    return stage, edit_input


def _gate(stage, edit_input, points: np.ndarray):
    """Commit the input's surface with `points` through the default gate."""
    mesh = edit_input.surface_mesh()
    mesh = mesh.with_vertices(torch.from_numpy(points))
    measured = measure_quality(mesh, edit_input.surface_mesh())
    return commit_edit(stage, edit_input, mesh, {}, "damage", quality=measured.to_dict(), gate=QualityConfig().judge,
                       quality_faces=measured.faces)


def test_a_cap_pushed_through_the_body_is_refused(tmp_path):
    """A region torn into a sheet that crosses the rest of the asset: nothing excuses it."""
    stage, edit_input = _sphere_stage(tmp_path)
    points = edit_input.welded_points.copy()
    editable = ~edit_input.frozen_welded()
    points[editable, 1] = 0.3 - 6.0 * (points[editable, 1] - 0.3)  # mirrored down, out through the ball's bottom
    with pytest.raises(QualityGateError) as refused:
        _gate(stage, edit_input, points)
    assert "self_intersecting_kept" in str(refused.value) and "faces" in str(refused.value)
    assert set(refused.value.faces["self_intersecting_kept"]) <= set(np.flatnonzero(edit_input.selected_faces))


def test_a_collapsed_sliver_fan_is_refused(tmp_path):
    stage, edit_input = _sphere_stage(tmp_path)
    points = edit_input.welded_points.copy()
    editable = ~edit_input.frozen_welded()
    points[editable, 0] *= 0.02  # the region squashed onto a thin band
    with pytest.raises(QualityGateError) as refused:
        _gate(stage, edit_input, points)
    message = str(refused.value)
    assert "slivers" in message and "(input 0)" in message, message
    assert refused.value.faces["slivers"]

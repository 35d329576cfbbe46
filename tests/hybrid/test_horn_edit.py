"""Issue acceptance: Spot's head sculpted toward Spot-with-a-horn by reference guidance.

The run uses the demo's CPU-sized settings at 64²; it is the suite's longest test (minutes).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from pxr import Usd, UsdGeom

from magicclay.cli import main
from magicclay.demo import HORN_AXIS, HORN_BASE, horn_region_chamfer
from magicclay.usd.read import triangulate
from magicclay.usd.validate import check_mesh
from tests.hybrid.helpers import settings_toml

ITERATIONS = 200  # the demo's own length
RESOLUTION = 64
HORN_TIP_FRACTION = 0.25  # points this far along the horn axis count as "on the horn"


def _composed_triangles(stage_path, prim):
    stage = Usd.Stage.Open(str(stage_path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    points = np.asarray(mesh.GetPointsAttr().Get())
    triangles, _, _ = triangulate(np.asarray(mesh.GetFaceVertexCountsAttr().Get()), np.asarray(mesh.GetFaceVertexIndicesAttr().Get()))
    return points, triangles


def _faces_on_horn(points: np.ndarray, triangles: np.ndarray) -> int:
    axis = torch.tensor(HORN_AXIS / np.linalg.norm(HORN_AXIS), dtype=torch.float32)
    along = (torch.from_numpy(points[triangles].mean(axis=1)).float() - torch.tensor(HORN_BASE, dtype=torch.float32)) @ axis
    return int((along > HORN_TIP_FRACTION * 0.35).sum())


@pytest.mark.slow
def test_reference_edit_grows_the_horn(tmp_path):
    from magicclay.demo import DEMO_SETTINGS, build_demo_stage, write_target

    stage, prim, _ = build_demo_stage(tmp_path / "shot")
    target = write_target(tmp_path / "spot_with_horn.obj")
    config = tmp_path / "demo.toml"
    config.write_text(settings_toml(DEMO_SETTINGS))
    report_path = tmp_path / "report.json"
    before_points, before_triangles = _composed_triangles(stage, prim)
    assert main(["edit", str(stage), "--reference", str(target), "--config", str(config), "--iterations", str(ITERATIONS),
                 "--resolution", str(RESOLUTION), "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["frozen_max_abs_change"] == 0.0 and report["non_manifold_edges"] == 0
    assert check_mesh(Usd.Stage.Open(str(stage)), prim) == []
    after_points, after_triangles = _composed_triangles(stage, prim)
    before = horn_region_chamfer(before_points, before_triangles)
    after = horn_region_chamfer(after_points, after_triangles)
    print(f"head-region Chamfer to the target: {before:.5f} -> {after:.5f} ({1 - after / before:.0%} lower)")
    assert after <= 0.5 * before
    assert _faces_on_horn(after_points, after_triangles) > _faces_on_horn(before_points, before_triangles)

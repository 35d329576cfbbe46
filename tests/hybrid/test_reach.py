"""How close an edit came to its reference: known answers of the reach figures."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from magicclay.bench.reach import SMILE, lips_mesh, measure_reach
from magicclay.hybrid.region import plan_edit
from magicclay.mesh.metrics import surface_agreement
from magicclay.mesh.surface import SurfaceMesh, frozen_from_selection
from tests.hybrid.helpers import tiny_config


def face(points: np.ndarray, triangles: np.ndarray) -> SurfaceMesh:
    vertices, faces = torch.from_numpy(points), torch.from_numpy(triangles)
    selected = (vertices[faces].mean(dim=1)[:, 1] - (-0.3)).abs() < 0.3
    return SurfaceMesh(vertices, faces, frozen_from_selection(faces, selected, len(vertices)),
                       {"source_index": torch.arange(len(vertices))}, {"source_triangle": torch.arange(len(faces))})


def test_a_surface_agrees_with_itself_and_a_moved_one_less():
    points, triangles = lips_mesh()
    vertices, faces = torch.from_numpy(points), torch.from_numpy(triangles)
    same = surface_agreement(vertices, faces, vertices, faces)
    assert same["chamfer"] == pytest.approx(0.0, abs=1e-6) and same["normal_angle_deg"] == pytest.approx(0.0, abs=1e-5)
    moved = surface_agreement(vertices + torch.tensor([0.0, 0.0, 0.05]), faces, vertices, faces)
    assert moved["chamfer_to_target"] == pytest.approx(moved["chamfer_from_target"], rel=1e-3)
    assert moved["chamfer"] > 0.01


def test_the_edit_s_views_tell_the_target_from_the_input():
    points, triangles = lips_mesh()
    original, target = face(points, triangles), torch.from_numpy(lips_mesh(SMILE)[0])
    config = tiny_config()
    plan = plan_edit(original, config)
    smiling = original.with_vertices(target)
    figures = measure_reach(smiling, original, (target, original.faces), plan, config, "Y", views=2)
    assert figures["result_chamfer"] == pytest.approx(0.0, abs=1e-6)
    assert figures["result_view_normal_angle_deg"] == pytest.approx(0.0, abs=0.05)  # float32 renders
    assert figures["result_view_silhouette_iou"] == 1.0
    assert figures["input_chamfer"] > 0.001 and figures["input_view_normal_angle_deg"] > 1.0

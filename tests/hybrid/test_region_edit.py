"""A small selection on a large asset, end to end on the CLI: Spot subdivided to 93,696 faces,
a ball of about 300 faces on its cheek selected, reference guidance toward a bump there. The
edit is framed on the region (its crop, context and cameras), resolves the bump and keeps
the quality gate's bounds (the gate is on: a failing edit would exit 3)."""

from __future__ import annotations

import json

import pytest

from magicclay.cli import main
from magicclay.bench.region_cases import build_cheek_case, region_chamfer
from magicclay.usd.read import read_edit_input, triangulate
from magicclay.usd.validate import check_mesh

pytestmark = pytest.mark.slow

MIN_FACES = 90_000
SELECTED = 300
MIN_CHAMFER_REDUCTION = 0.5


def _composed(stage, prim):
    mesh = read_edit_input(stage, prim, require_selection=False)
    return mesh.points, triangulate(mesh.counts, mesh.indices)[0]


def test_a_cheek_bump_on_a_dense_spot_is_resolved_cleanly(tmp_path):
    from pxr import Usd

    case = build_cheek_case(tmp_path, MIN_FACES, SELECTED)
    assert case.faces >= MIN_FACES and abs(case.selected - SELECTED) < 10
    before = region_chamfer(*_composed(case.stage, case.prim), case.target, case.centre, case.radius)
    report = tmp_path / "report.json"
    assert main(["edit", str(case.stage), "--reference", str(case.target), "--preset", "draft", "--device", "cpu",
                 "--json", str(report)]) == 0
    result = json.loads(report.read_text())
    assert result["framing"] == "region"
    assert result["working_faces"] < 10 * SELECTED
    assert result["frozen_max_abs_change"] == 0.0 and result["non_manifold_edges"] == 0
    after = region_chamfer(*_composed(case.stage, case.prim), case.target, case.centre, case.radius)
    assert 1.0 - after / before >= MIN_CHAMFER_REDUCTION
    assert result["quality"]["self_intersecting"] == 0.0
    assert check_mesh(Usd.Stage.Open(str(case.stage)), case.prim) == []

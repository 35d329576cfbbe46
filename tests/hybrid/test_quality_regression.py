"""Clean results and accuracy, CI-sized: the demo edit (Spot's head toward the concept model with
a horn, the demo's settings at its 64²) at the demo's own 200 iterations meets the quality bounds
and grows the horn, and the same edit run four times longer is no worse on any of the judged mesh
and chart figures, within what they resolve. These are the suite's longest runs (minutes)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from pxr import Usd, UsdGeom

from magicclay.cli import main
from magicclay.demo import DEMO_ITERATIONS, HORN_AXIS, HORN_BASE, HORN_HEIGHT, horn_region_chamfer
from magicclay.hybrid.config import QualityConfig
from magicclay.usd.read import triangulate
from magicclay.usd.validate import check_mesh
from tests.hybrid.helpers import settings_toml

pytestmark = pytest.mark.slow

SHORT_ITERATIONS = DEMO_ITERATIONS
LONG_ITERATIONS = 4 * SHORT_ITERATIONS
RESOLUTION = 64
# Two of Spot's edges (its median edge is 0.048).
NEIGHBOURHOOD_MARGIN = 0.1
HORN_TIP_FRACTION = 0.25  # faces whose centroid is this far up the horn's height count as "on the horn"
# "No worse" within what the figures resolve on a region of 300-450 faces: one folded edge or
# sliver in 400 (the region grows with the horn, so a count that stays put can read as a
# larger fraction), one chart more while within the bound, one degree of seam ridge.
FRACTION_RESOLUTION = 1 / 400
SEAM_RESOLUTION_DEG = 1.0
EXTRA_CHARTS = 1


@pytest.fixture(scope="module")
def edits(tmp_path_factory):
    from magicclay.demo import DEMO_SETTINGS, build_demo_stage, write_target

    folder = tmp_path_factory.mktemp("quality")
    config = folder / "settings.toml"
    config.write_text(settings_toml({**DEMO_SETTINGS, "device": "cpu"}))
    target = write_target(folder / "target.obj")
    edits = {}
    for iterations in (SHORT_ITERATIONS, LONG_ITERATIONS):
        stage, prim, _ = build_demo_stage(folder / f"shot-{iterations}")
        before = _composed_triangles(stage, prim)
        report = folder / f"report-{iterations}.json"
        assert main(["edit", str(stage), "--reference", str(target), "--config", str(config), "--iterations", str(iterations),
                     "--resolution", str(RESOLUTION), "--json", str(report)]) == 0
        edits[iterations] = {"report": json.loads(report.read_text()), "stage": stage, "prim": prim, "before": before}
    return edits


def _composed_triangles(stage_path, prim):
    stage = Usd.Stage.Open(str(stage_path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    triangles, _, _ = triangulate(np.asarray(mesh.GetFaceVertexCountsAttr().Get()), np.asarray(mesh.GetFaceVertexIndicesAttr().Get()))
    return points, triangles


def _faces_on_horn(points: np.ndarray, triangles: np.ndarray) -> int:
    axis = torch.tensor(HORN_AXIS / np.linalg.norm(HORN_AXIS), dtype=torch.float32)
    along = (torch.from_numpy(points[triangles].mean(axis=1)).float() - torch.tensor(HORN_BASE, dtype=torch.float32)) @ axis
    return int((along > HORN_TIP_FRACTION * HORN_HEIGHT).sum())


def test_short_edit_meets_the_bounds(edits):
    figures = edits[SHORT_ITERATIONS]["report"]["quality"]
    assert QualityConfig().failures(figures) == []
    assert figures["self_intersecting"] == 0.0 and figures["texel_density_ratio"] == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("iterations", [SHORT_ITERATIONS, LONG_ITERATIONS])
def test_the_edit_grows_the_horn(edits, iterations):
    """Issue acceptance: the head-region Chamfer distance to the concept model at least halves."""
    edit = edits[iterations]
    report, stage, prim = edit["report"], edit["stage"], edit["prim"]
    assert report["frozen_max_abs_change"] == 0.0 and report["non_manifold_edges"] == 0
    assert check_mesh(Usd.Stage.Open(str(stage)), prim) == []
    after_points, after_triangles = _composed_triangles(stage, prim)
    before = horn_region_chamfer(*edit["before"])
    after = horn_region_chamfer(after_points, after_triangles)
    print(f"{iterations} iterations: head-region Chamfer {before:.5f} -> {after:.5f} ({1 - after / before:.0%} lower)")
    assert after <= 0.5 * before
    assert _faces_on_horn(after_points, after_triangles) > _faces_on_horn(*edit["before"])


def test_four_times_longer_is_no_worse(edits):
    short, long = edits[SHORT_ITERATIONS]["report"]["quality"], edits[LONG_ITERATIONS]["report"]["quality"]
    assert QualityConfig().failures(long) == []
    allowed = {"self_intersecting": short["self_intersecting"],
               "folded_edges": short["folded_edges"] + FRACTION_RESOLUTION,
               "slivers": short["slivers"] + FRACTION_RESOLUTION,
               "seam_ridge_p95_deg": short["seam_ridge_p95_deg"] + SEAM_RESOLUTION_DEG,
               "uv_charts": short["uv_charts"] + EXTRA_CHARTS}
    worse = {name: (short[name], long[name]) for name, bound in allowed.items() if long[name] > bound}
    assert not worse, worse


def test_no_face_leaves_the_selection_and_the_target(edits):
    """Every point the long edit moved or added lies within the head selection's ball or the
    horn's bounding sphere, each grown by a margin of two of Spot's edges: nothing tears off.
    (The region-framed edit's horn tip reaches 1.7 mm past the concept horn's sphere at 800
    iterations.)"""
    from magicclay.demo import HEAD_CENTRE, HEAD_RADIUS, horn_mesh

    points, _ = _composed_triangles(edits[LONG_ITERATIONS]["stage"], edits[LONG_ITERATIONS]["prim"])
    before, _ = edits[LONG_ITERATIONS]["before"]
    changed = np.ones(len(points), dtype=bool)
    changed[: len(before)] = (points[: len(before)] != before).any(axis=1)
    sphere = horn_mesh().bounding_sphere
    near_head = np.linalg.norm(points - HEAD_CENTRE, axis=1) <= HEAD_RADIUS + NEIGHBOURHOOD_MARGIN
    near_horn = np.linalg.norm(points - sphere.center, axis=1) <= sphere.primitive.radius + NEIGHBOURHOOD_MARGIN
    assert changed.any() and (near_head | near_horn)[changed].all()

"""Clean results, CI-sized: a short reference edit of the demo stage meets the quality bounds, and
the same edit run four times longer is no worse on any figure."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from magicclay.cli import main
from magicclay.hybrid.config import QualityConfig
from tests.hybrid.helpers import settings_toml

SHORT_ITERATIONS = 80
LONG_ITERATIONS = 4 * SHORT_ITERATIONS
RESOLUTION = 64
# The demo's settings at the demo's 64²: the short run has 40 guided iterations and two ROAR
# rounds after the demo's 40-iteration warm-up. (A 10-iteration warm-up leaves the SDF too far
# from the input when the mesh starts to follow it: a 15° seam ridge by 160 iterations; at 32²
# a pixel covers three of Spot's edges.)
# Two of Spot's edges (its median edge is 0.048).
NEIGHBOURHOOD_MARGIN = 0.1
JUDGED = ("self_intersecting", "folded_edges", "slivers", "seam_ridge_p95_deg", "charts_per_1000_faces")


@pytest.fixture(scope="module")
def edits(tmp_path_factory):
    from magicclay.demo import build_demo_stage, write_target

    from magicclay.demo import DEMO_SETTINGS

    folder = tmp_path_factory.mktemp("quality")
    config = folder / "settings.toml"
    config.write_text(settings_toml({**DEMO_SETTINGS, "device": "cpu"}))
    target = write_target(folder / "target.obj")
    edits = {}
    for iterations in (SHORT_ITERATIONS, LONG_ITERATIONS):
        stage, prim, _ = build_demo_stage(folder / f"shot-{iterations}")
        report = folder / f"report-{iterations}.json"
        assert main(["edit", str(stage), "--reference", str(target), "--config", str(config), "--iterations", str(iterations),
                     "--resolution", str(RESOLUTION), "--json", str(report)]) == 0
        edits[iterations] = (json.loads(report.read_text())["quality"], stage, prim)
    return edits


def test_short_edit_meets_the_bounds(edits):
    figures, _, _ = edits[SHORT_ITERATIONS]
    assert QualityConfig().failures(figures) == []
    assert figures["self_intersecting"] == 0.0 and figures["texel_density_ratio"] == pytest.approx(1.0, abs=0.05)


def test_four_times_longer_is_no_worse(edits):
    (short, _, _), (long, _, _) = edits[SHORT_ITERATIONS], edits[LONG_ITERATIONS]
    assert QualityConfig().failures(long) == []
    worse = {name: (short[name], long[name]) for name in JUDGED if long[name] > short[name]}
    assert not worse, worse


def test_no_face_leaves_the_selection_and_the_target(edits):
    """Every point the long edit moved or added lies within the head selection's ball (plus a
    margin of two of Spot's edges) or inside the horn's bounding sphere: nothing tears off."""
    from magicclay.demo import HEAD_CENTRE, HEAD_RADIUS, horn_mesh

    _, stage_path, prim = edits[LONG_ITERATIONS]
    stage, asset = Usd.Stage.Open(str(stage_path)), Usd.Stage.Open(str(stage_path.with_name("spot.asset.usdc")))
    points = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr().Get(), dtype=np.float64)
    before = np.asarray(UsdGeom.Mesh(asset.GetPrimAtPath(prim)).GetPointsAttr().Get(), dtype=np.float64)
    changed = np.ones(len(points), dtype=bool)
    changed[: len(before)] = (points[: len(before)] != before).any(axis=1)
    sphere = horn_mesh().bounding_sphere
    near_head = np.linalg.norm(points - HEAD_CENTRE, axis=1) <= HEAD_RADIUS + NEIGHBOURHOOD_MARGIN
    near_horn = np.linalg.norm(points - sphere.center, axis=1) <= sphere.primitive.radius
    assert changed.any() and (near_head | near_horn)[changed].all()

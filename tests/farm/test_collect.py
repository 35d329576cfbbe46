"""`magicclay-usd collect`: three candidates become three variants that each compose to their candidate."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

from magicclay.cli import main
from magicclay.errors import EXIT_BAD_INPUT, EXIT_OK
from magicclay.usd.history import HISTORY_KEY
from magicclay.usd.validate import check_mesh
from magicclay.usd.variants import LABEL_MARGIN, LABEL_PIXELS, PLACEHOLDER_RGB, TILE_PIXELS, VARIANT_SET, contact_sheet_path
from tests.farm.helpers import SQUARE, WIDE, fake_candidates, write_preview
from tests.usd.helpers import folder_digest

SEEDS = (1, 2, 3)
COLOURS = {1: (1.0, 0.0, 0.0), 2: (0.0, 0.0, 1.0)}
BEFORE_RGB = (0.0, 1.0, 0.0)
EIGHT_BIT = 1.0 / 255.0


@pytest.fixture(scope="module")
def wedge(tmp_path_factory):
    """Three candidates; previews: seed 1 a square before.png and a 2:1 after.png, seed 2 a square after.png, seed 3 none."""
    folder = tmp_path_factory.mktemp("wedge")
    stage_path, prim, candidates = fake_candidates(folder, SEEDS)
    write_preview(candidates / "seed-1" / "before.png", BEFORE_RGB, SQUARE)
    write_preview(candidates / "seed-1" / "after.png", COLOURS[1], WIDE)
    write_preview(candidates / "seed-2" / "after.png", COLOURS[2], SQUARE)
    return stage_path, prim, candidates


@pytest.fixture(scope="module")
def collected(wedge, tmp_path_factory):
    _, prim, candidates = wedge
    before = folder_digest(candidates)
    output = tmp_path_factory.mktemp("out") / "collected.usda"
    assert main(["collect", str(output), "--candidates", str(candidates), "--prim", prim]) == EXIT_OK
    assert folder_digest(candidates) == before, "collect modified its inputs"
    return output


def _points(stage, prim):
    return np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr().Get())


def test_each_variant_composes_to_its_candidate(wedge, collected):
    _, prim, candidates = wedge
    stage = Usd.Stage.Open(str(collected))
    variant_set = stage.GetPrimAtPath("/Spot").GetVariantSets().GetVariantSet(VARIANT_SET)
    assert variant_set.GetVariantNames() == [f"seed_{s}" for s in SEEDS]
    assert variant_set.GetVariantSelection() == "seed_1"
    assert stage.GetDefaultPrim().GetPath() == "/Spot"
    stage.SetEditTarget(stage.GetSessionLayer())
    seen = []
    for seed in SEEDS:
        variant_set.SetVariantSelection(f"seed_{seed}")
        assert check_mesh(stage, prim) == []
        candidate = Usd.Stage.Open(str(candidates / f"seed-{seed}.usda"))
        points = _points(stage, prim)
        assert points.tobytes() == _points(candidate, prim).tobytes()
        assert stage.GetPrimAtPath(prim).GetAttribute("magicclay:seed").Get() == seed
        seen.append(points)
    assert all(not np.array_equal(a, b) for i, a in enumerate(seen) for b in seen[i + 1 :])
    assert not stage.GetRootLayer().dirty


def test_collected_layer_records_candidates_relative(wedge, collected):
    candidates = wedge[2]
    record = json.loads(Sdf.Layer.FindOrOpen(str(collected)).customLayerData[HISTORY_KEY])
    layers = [c["layer"] for c in record["candidates"]]
    assert not any(layer.startswith("/") for layer in layers)
    assert [(collected.parent / layer).resolve() for layer in layers] == [(candidates / f"seed-{s}.usda").resolve() for s in SEEDS]
    assert record["contact_sheet"] == contact_sheet_path(collected).name
    assert [c["edit_id"] for c in record["candidates"]] == ["edit-0001-wedge"] * len(SEEDS)


def test_contact_sheet_cells_and_placeholders(collected):
    import OpenImageIO as oiio

    sheet = oiio.ImageBuf(str(contact_sheet_path(collected)))
    # Columns before.png (square: one tile wide) and after.png (its widest preview is 2:1).
    lefts, widths = (0, TILE_PIXELS), (TILE_PIXELS, 2 * TILE_PIXELS)
    assert (sheet.spec().width, sheet.spec().height) == (3 * TILE_PIXELS, len(SEEDS) * TILE_PIXELS)
    pixels = sheet.get_pixels(oiio.FLOAT)  # (height, width, channels)

    def cell(row, column):
        return pixels[row * TILE_PIXELS : (row + 1) * TILE_PIXELS, lefts[column] : lefts[column] + widths[column], :3]

    middle = TILE_PIXELS // 2
    np.testing.assert_allclose(cell(0, 0)[middle, middle], BEFORE_RGB, atol=EIGHT_BIT)
    np.testing.assert_allclose(cell(0, 1)[-1, 1], COLOURS[1], atol=EIGHT_BIT)  # a 2:1 image fills its 2:1 cell
    np.testing.assert_allclose(cell(1, 1)[middle, TILE_PIXELS], COLOURS[2], atol=EIGHT_BIT)
    np.testing.assert_allclose(cell(1, 1)[middle, 1], 0.0, atol=EIGHT_BIT)  # a square one is pillarboxed
    for row, column in ((1, 0), (2, 0), (2, 1)):
        np.testing.assert_allclose(cell(row, column)[middle, middle], PLACEHOLDER_RGB, atol=EIGHT_BIT)
    label_band = cell(1, 1)[: 2 * LABEL_MARGIN + LABEL_PIXELS, : TILE_PIXELS // 2]
    assert label_band.max() > 0.5 and (label_band.max(axis=2) > 0.5).mean() < 0.5


def test_missing_previews_warn(wedge, tmp_path, capsys):
    _, prim, candidates = wedge
    assert main(["collect", str(tmp_path / "c.usda"), "--candidates", str(candidates)]) == EXIT_OK
    err = capsys.readouterr().err
    assert "seed-3: no preview images" in err
    assert "seed-2/before.png: missing" in err


def _wrap(folder, seed, source, body=""):
    """A candidate `seed-N.usda` in `folder` that sublayers `source` (plus opinions in `body`)."""
    folder.mkdir(exist_ok=True)
    text = f'#usda 1.0\n(\n    defaultPrim = "Spot"\n    subLayers = [@{source}@]\n)\n{body}'
    (folder / f"seed-{seed}.usda").write_text(text)


def test_failed_seed_is_skipped_with_a_warning(wedge, tmp_path, capsys):
    _, prim, candidates = wedge
    copy = tmp_path / "candidates"
    for seed in (1, 2):
        _wrap(copy, seed, candidates / f"seed-{seed}.usda")
    (copy / "seed-2.json").write_text(json.dumps({"error": "diverged", "exit_code": 3}))
    assert main(["collect", str(tmp_path / "c.usda"), "--candidates", str(copy)]) == EXIT_OK
    assert "seed-2.usda: the edit failed (exit 3): diverged" in capsys.readouterr().err
    stage = Usd.Stage.Open(str(tmp_path / "c.usda"))
    assert stage.GetPrimAtPath("/Spot").GetVariantSets().GetVariantSet(VARIANT_SET).GetVariantNames() == ["seed_1"]
    assert check_mesh(stage, prim) == []


STALE_TOPOLOGY = 'over "Spot"\n{\n    over "Mesh"\n    {\n        int[] faceVertexCounts = [3]\n    }\n}\n'


@pytest.mark.parametrize("case", ["no candidates", "bad suffix", "disagreeing candidate", "invalid variant"])
def test_bad_input_exits_2_and_writes_nothing(wedge, tmp_path, case):
    _, _, candidates = wedge
    output = tmp_path / "out" / "collected.usda"
    folder = tmp_path / "candidates"
    folder.mkdir()
    if case == "bad suffix":
        output = output.with_suffix(".txt")
        _wrap(folder, 1, candidates / "seed-1.usda")
    elif case == "disagreeing candidate":
        _wrap(folder, 1, candidates / "seed-1.usda")
        (folder / "seed-2.usda").write_text('#usda 1.0\ndef Xform "Cow"\n{\n}\n')
    elif case == "invalid variant":
        _wrap(folder, 1, candidates / "seed-1.usda")
        _wrap(folder, 2, candidates / "seed-2.usda", STALE_TOPOLOGY)
    assert main(["collect", str(output), "--candidates", str(folder)]) == EXIT_BAD_INPUT
    assert not output.exists() and not contact_sheet_path(output).exists()
    assert not output.parent.exists() or not any(output.parent.iterdir()), "a temporary file was left behind"


def test_candidates_are_offered_best_quality_first(tmp_path):
    _, prim, ranked = fake_candidates(tmp_path, SEEDS)
    clean = {"self_intersecting": 0.0, "folded_edges": 0.0, "slivers": 0.0, "seam_ridge_p95_deg": 3.0, "charts_per_1000_faces": 4.0}
    figures = {1: {**clean, "self_intersecting": 0.01}, 2: {**clean, "folded_edges": 0.002}, 3: clean}
    for seed, quality in figures.items():
        path = ranked / f"seed-{seed}.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), "quality": quality}))
    output = tmp_path / "collected.usda"
    assert main(["collect", str(output), "--candidates", str(ranked), "--prim", prim]) == EXIT_OK
    stage = Usd.Stage.Open(str(output))  # prims hold their stage only weakly
    variant_set = stage.GetPrimAtPath("/Spot").GetVariantSets().GetVariantSet(VARIANT_SET)
    assert variant_set.GetVariantSelection() == "seed_3", "the best candidate is the one selected"
    record = json.loads(Sdf.Layer.FindOrOpen(str(output)).customLayerData[HISTORY_KEY])
    assert [c["variant"] for c in record["candidates"]] == ["seed_3", "seed_2", "seed_1"]


def test_candidates_without_figures_come_last():
    from pathlib import Path

    from magicclay.usd.variants import Candidate, rank_by_quality

    scored = Candidate(seed=5, root_layer=Path("seed-5.usda"), report={"quality": {"self_intersecting": 0.0}})
    bare = Candidate(seed=1, root_layer=Path("seed-1.usda"), report={})
    assert [c.seed for c in rank_by_quality([bare, scored])] == [5, 1]

"""select / inspect / demo through the command line on real assets."""

from __future__ import annotations

import json

import pytest
from pxr import Usd, UsdGeom

from magicclay.cli import join_negative_values, main
from magicclay.usd.read import read_edit_input
from magicclay.usd.selection import SELECTION_FAMILY
from tests.conftest import shared_data
from tests.usd.helpers import CESIUM_MAN, spot_stage


def test_select_faces_then_edit_reads_it(tmp_path, capsys):
    stage_path, prim = spot_stage(tmp_path)
    assert main(["select", str(stage_path), "--faces", "1,2,5-9"]) == 0
    assert "selected 7 faces" in capsys.readouterr().out
    edit_input = read_edit_input(stage_path, prim)
    assert sorted(edit_input.selected_faces.nonzero()[0]) == [1, 2, 5, 6, 7, 8, 9]
    stage = Usd.Stage.Open(str(stage_path))
    assert stage.GetRootLayer().GetPrimAtPath(prim) is None, "the shot layer itself stays free of mesh opinions"


def test_select_points_sphere_and_from_subset(tmp_path, capsys):
    stage_path, prim = spot_stage(tmp_path)
    assert main(["select", str(stage_path), "--sphere", "0,0.55,-0.45,0.3"]) == 0
    head = read_edit_input(stage_path, prim).selected_faces.sum()
    assert 50 < head < 1000
    assert main(["select", str(stage_path), "--from-subset", "magicclay_selection", "--layer", str(tmp_path / "copy.usda")]) == 0
    assert read_edit_input(stage_path, prim).selected_faces.sum() == head
    assert main(["select", str(stage_path), "--points", "0-2929"]) == 0
    assert read_edit_input(stage_path, prim).selected_faces.all()


def test_a_sphere_with_negative_coordinates(tmp_path):
    stage_path, prim = spot_stage(tmp_path)
    assert main(["select", str(stage_path), "--sphere", "-0.1,0.55,-0.45,0.3"]) == 0
    assert read_edit_input(stage_path, prim).selected_faces.sum() > 50


def test_only_negative_number_lists_are_joined_to_their_option():
    assert join_negative_values(["select", "s.usda", "--sphere", "-0.1,0.5,-2e-1,.3"]) == ["select", "s.usda", "--sphere=-0.1,0.5,-2e-1,.3"]
    assert join_negative_values(["--faces", "1,2", "--noise", "-0.5"]) == ["--faces", "1,2", "--noise=-0.5"]
    assert join_negative_values(["--sphere=-1,0,0,1", "-h", "--x", "-y"]) == ["--sphere=-1,0,0,1", "-h", "--x", "-y"]


def test_inspect_json_on_cesium_man(capsys):
    assert main(["inspect", str(shared_data(*CESIUM_MAN)), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    (mesh,) = report["meshes"]
    assert mesh["points"] == 3273 and mesh["welded_vertices"] == 2338 and mesh["faces"] == 4672
    assert mesh["skinning"]["joints"] == 19 and mesh["skinning"]["influences"] == 4
    assert mesh["non_manifold_edges"] == 0
    assert {p["name"] for p in mesh["primvars"]} >= {"st", "normals", "skel:jointIndices", "skel:jointWeights"}
    assert report["up_axis"] == "Y"
    assert any("varname" in e for e in report["validation_errors"]), "the asset's own token-typed varname is reported"


def test_a_demo_rerun_starts_over_and_a_foreign_folder_is_refused(tmp_path):
    from magicclay.demo import SUMMARY, start_demo_folder
    from magicclay.errors import InputError

    previous = tmp_path / "demo"
    (previous / "spot.magicclay").mkdir(parents=True)
    (previous / SUMMARY).write_text("{}")
    start_demo_folder(previous)
    assert not previous.exists()
    foreign = tmp_path / "shots"
    foreign.mkdir()
    (foreign / "keep.usda").write_text("#usda 1.0\n")
    with pytest.raises(InputError, match="holds no earlier demo"):
        start_demo_folder(foreign)
    assert (foreign / "keep.usda").exists()


def test_demo_smoke_run(tmp_path, capsys):
    """`demo` end to end, one guided iteration past the demo's warm-up (the real run is `make demo`):
    the reference-guided edit, then the prompt-guided one through the bundled shape prior."""
    from magicclay.demo import DEMO_PROMPT, DEMO_SETTINGS, PROMPT_FOLDER
    from magicclay.guidance.shape_prior import BUNDLED_FOLDER, default_notice

    iterations = DEMO_SETTINGS["schedule"]["warmup_iterations"] + 1
    assert main(["demo", "--out", str(tmp_path / "demo"), "--iterations", str(iterations), "--resolution", "32"]) == 0
    captured = capsys.readouterr()
    assert captured.out.count("frozen max change 0.0") == 2
    assert default_notice() in captured.err
    prompted = json.loads((tmp_path / "demo" / PROMPT_FOLDER / "report.json").read_text())
    assert prompted["guidance"] == "sds" and prompted["prompt"] == DEMO_PROMPT and prompted["model"] == str(BUNDLED_FOLDER)
    assert (tmp_path / "demo" / PROMPT_FOLDER / "previews" / "after.png").exists()
    stage = Usd.Stage.Open(str(tmp_path / "demo" / "spot.usda"))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Spot/Mesh"))
    subsets = [s for s in UsdGeom.Subset.GetAllGeomSubsets(mesh) if s.GetFamilyNameAttr().Get() == SELECTION_FAMILY]
    assert len(subsets) == 1 and len(subsets[0].GetIndicesAttr().Get()) > 50
    report = json.loads((tmp_path / "demo" / "report.json").read_text())
    assert report["frozen_max_abs_change"] == 0.0 and report["iterations"] == iterations
    assert (tmp_path / "demo" / "previews" / "after.png").exists()
    # The colour preview shows Spot's texture: its dark spots and light body both appear.
    from magicclay.usd.images import read_texels

    colour, _ = read_texels(tmp_path / "demo" / "previews" / "after_color.png")
    body = colour[..., :3].mean(axis=-1)
    assert (body < 0.2).mean() > 0.005 and ((body > 0.7) & (body < 0.99)).mean() > 0.05


def test_the_head_figures_of_an_unedited_spot_show_no_change():
    """The figures the prompt experiments read (magicclay.demo.head_change) of the bundled Spot
    itself: nothing outward, curvature and roughness the same before and after."""
    from magicclay.demo import HEAD_RADIUS, bundled_spot, head_change, head_faces
    from magicclay.usd.assets import load_obj

    points, faces, _ = load_obj(bundled_spot()[0])
    assert 0 < len(head_faces(points, faces)) < len(faces)
    figures = head_change(points, faces)
    assert figures["max_outward"] <= 1e-9
    assert figures["mean_curvature_after"] == figures["mean_curvature_before"]
    assert figures["roughness_after"] == figures["roughness_before"]
    assert HEAD_RADIUS <= figures["selection_radius"] <= 1.2 * HEAD_RADIUS

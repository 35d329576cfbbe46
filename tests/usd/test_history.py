"""Two edits stack as sublayers; history lists them strongest first; revert and mute undo them."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from pxr import Usd, UsdGeom

from magicclay.cli import main
from magicclay.usd.commit import commit_edit
from magicclay.usd.history import list_edits, mute_edit
from magicclay.usd.read import read_edit_input
from magicclay.usd.selection import faces_in_sphere
from tests.usd.helpers import spot_stage, split_selected

HEAD = (np.array([0.0, 0.55, -0.45]), 0.3)


def _points(path, prim):
    stage = Usd.Stage.Open(str(path))  # prims only weakly reference their stage: keep it alive
    return np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr().Get())


def _edit(stage_path, prim, label, seed):
    edit_input = read_edit_input(stage_path, prim, require_selection=False)
    faces = faces_in_sphere(edit_input.points, edit_input.counts, edit_input.indices, *HEAD)
    edit_input.selected_faces[:] = False
    edit_input.selected_faces[faces] = True
    edited = split_selected(edit_input.surface_mesh(), edit_input.selected_triangles)
    provenance = {"guidance": "reference", "reference": "target.usda", "seed": seed, "faces_before": len(edit_input.counts)}
    return commit_edit(stage_path, edit_input, edited, provenance, label)


def test_two_edits_history_revert_and_mute(tmp_path, capsys):
    stage_path, prim = spot_stage(tmp_path)
    original = _points(stage_path, prim)
    first = _edit(stage_path, prim, "first horn", 1)
    after_first = _points(stage_path, prim)
    second = _edit(stage_path, prim, "second horn", 2)
    assert len(_points(stage_path, prim)) > len(after_first) > len(original)

    assert main(["history", str(stage_path), "--json"]) == 0
    records = json.loads(capsys.readouterr().out)
    assert [r["number"] for r in records] == [2, 1]
    assert records[0]["edit_id"] == second.edit_id == "edit-0002-second-horn"
    assert records[1]["seed"] == 1 and records[1]["guidance"] == "reference"

    stage = Usd.Stage.Open(str(stage_path))
    assert stage.GetPrimAtPath(prim).HasAPI("MagicClayEditAPI")
    assert stage.GetPrimAtPath(prim).GetAttribute("magicclay:editNumber").Get() == 2
    mute_edit(stage, list_edits(stage.GetRootLayer())[0])
    assert np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr().Get()).tobytes() == after_first.tobytes()

    assert main(["revert", str(stage_path), "--last"]) == 0
    assert [r.number for r in list_edits(Usd.Stage.Open(str(stage_path)).GetRootLayer())] == [1]
    assert _points(stage_path, prim).tobytes() == after_first.tobytes()
    assert second.layer_path.exists()

    first.layer_path.with_suffix(".json").write_text("{}")
    first.layer_path.with_suffix(".1002.png").write_bytes(b"")
    assert main(["revert", str(stage_path), "--to", "0", "--delete"]) == 0
    assert _points(stage_path, prim).tobytes() == original.tobytes()
    assert not list(first.layer_path.parent.glob(f"{first.edit_id}.*")), "its report and tiles go with the layer"
    third = _edit(stage_path, prim, "again", 3)
    assert third.number == 3, "a reverted number is never reused"


def test_revert_in_a_fresh_process(tmp_path):
    """Nothing else holds the stage's layers open there, as in a shell (in-process tests keep
    them alive through their own stages, which once hid an expired root layer)."""
    stage_path, prim = spot_stage(tmp_path)
    original = _points(stage_path, prim)
    _edit(stage_path, prim, "horn", 1)
    done = subprocess.run([sys.executable, "-m", "magicclay.cli", "revert", str(stage_path), "--last"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert _points(stage_path, prim).tobytes() == original.tobytes()


def test_an_unreadable_edit_layer_can_still_be_listed_and_reverted(tmp_path, capsys):
    """revert is how a broken history is mended, so a corrupt edit layer must not stop it."""
    from pxr import Sdf

    stage_path, _ = spot_stage(tmp_path)
    root = Sdf.Layer.FindOrOpen(str(stage_path))
    root.subLayerPaths.insert(0, "spot.magicclay/edit-0001-broken.usdc")
    root.Save()
    (tmp_path / "spot.magicclay").mkdir()
    (tmp_path / "spot.magicclay" / "edit-0001-broken.usdc").write_text("not a layer")
    assert main(["history", str(stage_path)]) == 0
    assert "edit-0001-broken" in capsys.readouterr().out
    assert main(["revert", str(stage_path), "--last"]) == 0
    assert list_edits(Usd.Stage.Open(str(stage_path)).GetRootLayer()) == []


def test_a_root_layer_that_overrides_the_material_sends_the_edit_to_a_shot(tmp_path):
    """The edit retargets the bound texture: under a root layer that holds its own opinion on the
    material the edit would lose there once saved, so it goes to a shot over the stage."""
    from pxr import Sdf

    from magicclay.usd.history import default_shot

    stage_path, prim = spot_stage(tmp_path)
    assert default_shot(Usd.Stage.Open(str(stage_path)), prim) is None
    stage = Usd.Stage.Open(str(stage_path))
    stage.GetPrimAtPath("/Spot/Materials/Surface/DiffuseTexture").GetAttribute("inputs:file").Set(Sdf.AssetPath("./lookdev.png"))
    stage.GetRootLayer().Save()
    shot, reason = default_shot(Usd.Stage.Open(str(stage_path)), prim)
    assert shot == stage_path.with_name("spot.shot.usda") and "/Spot/Materials/Surface" in reason

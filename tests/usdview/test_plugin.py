"""The usdview plug-in, loaded through its plugInfo.json into a stand-in usdview: its menu lists,
mutes and unmutes edits on the open stage (never on disk) and shows their reports."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from magicclay.usd.commit import commit_edit
from magicclay.usd.read import read_edit_input
from magicclay.usd.selection import faces_in_sphere
from tests.conftest import REPO_ROOT
from tests.farm.helpers import HEAD
from tests.usd.helpers import folder_digest, spot_stage, split_selected
from tests.usdview import stand_in

PLUGIN_DIR = REPO_ROOT / "usd_plugins" / "usdview"
MENU_TEXT = ["Show History", "Mute Strongest Edit", "Unmute Next Edit", "Mute/Unmute Edit...", "Open Edit Report..."]
REPORT = {"edit_id": "edit-0002-second", "faces_before": 5856, "seconds": 1.5}


def _edit(stage_path, prim, label, seed):
    edit_input = read_edit_input(stage_path, prim, require_selection=False)
    edit_input.selected_faces[:] = False
    edit_input.selected_faces[faces_in_sphere(edit_input.points, edit_input.counts, edit_input.indices, *HEAD)] = True
    edited = split_selected(edit_input.surface_mesh(), edit_input.selected_triangles)
    return commit_edit(stage_path, edit_input, edited, {"guidance": "reference", "seed": seed}, label)


def _points(stage, prim):
    return np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr().Get())


@pytest.fixture(scope="module")
def history(tmp_path_factory):
    """Spot with two edits; the second has a report beside its layer. Points after 0, 1, 2 edits."""
    stage_path, prim = spot_stage(tmp_path_factory.mktemp("usdview"))
    points = [_points(Usd.Stage.Open(str(stage_path)), prim)]
    for number, label in ((1, "first"), (2, "second")):
        committed = _edit(stage_path, prim, label, seed=number)
        points.append(_points(Usd.Stage.Open(str(stage_path)), prim))
    committed.layer_path.with_suffix(".json").write_text(json.dumps(REPORT))
    return stage_path, prim, points


@pytest.fixture()
def usdview(history):
    """(api, MagicClay menu) for a fresh usdview session on the history stage."""
    stand_in.install()
    stand_in.DIALOGS.shown.clear()
    stand_in.DIALOGS.asked.clear()
    api = stand_in.UsdviewApi(Usd.Stage.Open(str(history[0])))
    registry, builder = stand_in.load_plugins(PLUGIN_DIR, api)
    return api, builder.menus["MagicClay"]


def test_menu_is_registered_through_plug_info(usdview):
    _, menu = usdview
    commands = [i for i in menu.items if i != stand_in.PluginMenu.SEPARATOR]
    assert [c.displayName for c in commands] == MENU_TEXT
    assert all(c.name.startswith("MagicClayPluginContainer.") and c.description for c in commands)


def test_history_lists_strongest_first(usdview):
    _, menu = usdview
    menu.item("Show History").run()
    title, text = stand_in.DIALOGS.shown[-1]
    lines = text.splitlines()
    assert "strongest first" in title
    assert lines[0].startswith("#2 edit-0002-second") and lines[1].startswith("#1 edit-0001-first")
    assert "seed 2" in lines[0] and "[muted]" not in text


def test_mute_steps_back_and_unmute_steps_forward_in_session_only(usdview, history):
    api, menu = usdview
    stage_path, prim, points = history
    on_disk = folder_digest(stage_path.parent)
    mute, unmute = menu.item("Mute Strongest Edit"), menu.item("Unmute Next Edit")
    mute.run()
    assert _points(api.stage, prim).tobytes() == points[1].tobytes()
    mute.run()
    assert _points(api.stage, prim).tobytes() == points[0].tobytes()
    mute.run()
    assert api.statuses[-1].endswith("no active MagicClay edit to mute")
    unmute.run()
    assert _points(api.stage, prim).tobytes() == points[1].tobytes()
    menu.item("Show History").run()
    assert stand_in.DIALOGS.shown[-1][1].splitlines()[0].endswith("[muted]")
    unmute.run()
    assert _points(api.stage, prim).tobytes() == points[2].tobytes()
    assert api.gui_updates == 4 and "muted edit-0001-first" in api.statuses[1]
    assert folder_digest(stage_path.parent) == on_disk


def test_toggle_a_chosen_edit_and_cancel(usdview, history):
    api, menu = usdview
    _, prim, points = history
    toggle = menu.item("Mute/Unmute Edit...")
    stand_in.DIALOGS.answers[:] = [0, None, 0]
    toggle.run()
    assert api.stage.IsLayerMuted(str(history[0].with_name("spot.magicclay") / "edit-0002-second.usdc"))
    assert _points(api.stage, prim).tobytes() == points[1].tobytes()
    toggle.run()
    assert _points(api.stage, prim).tobytes() == points[1].tobytes()
    toggle.run()
    assert _points(api.stage, prim).tobytes() == points[2].tobytes()
    assert stand_in.DIALOGS.asked[0][0].endswith("seed 2") and stand_in.DIALOGS.asked[1][0].endswith("[muted]")


def test_report_beside_the_layer_else_provenance(usdview):
    _, menu = usdview
    stand_in.DIALOGS.answers[:] = [0, 1]
    menu.item("Open Edit Report...").run()
    title, text = stand_in.DIALOGS.shown[-1]
    assert title.endswith("edit-0002-second") and json.loads(text) == REPORT
    menu.item("Open Edit Report...").run()
    title, text = stand_in.DIALOGS.shown[-1]
    assert title.endswith("edit-0001-first") and text.startswith("No report at")
    provenance = json.loads(text.split("\n", 1)[1])
    assert provenance["seed"] == 1 and provenance["guidance"] == "reference" and provenance["number"] == 1


def test_stage_without_edits(tmp_path):
    stand_in.install()
    stage_path, _ = spot_stage(tmp_path)
    api = stand_in.UsdviewApi(Usd.Stage.Open(str(stage_path)))
    menu = stand_in.load_plugins(PLUGIN_DIR, api)[1].menus["MagicClay"]
    asked = len(stand_in.DIALOGS.asked)
    for text in ("Show History", "Open Edit Report..."):
        menu.item(text).run()
        assert stand_in.DIALOGS.shown[-1][1] == "No MagicClay edits in this stage's root layer."
    menu.item("Mute Strongest Edit").run()
    menu.item("Unmute Next Edit").run()
    assert api.statuses == ["MagicClay: no active MagicClay edit to mute", "MagicClay: no muted MagicClay edit"]
    assert len(stand_in.DIALOGS.asked) == asked


def test_plugin_needs_only_pxr():
    """A DCC's usdview Python has pxr but not torch or numpy: the commands must not import them."""
    probe = (
        "import sys; from tests.usdview import stand_in; stand_in.install(); import usd_plugins.usdview.commands; "
        "print(sorted({'torch', 'numpy'} & set(sys.modules)))"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"

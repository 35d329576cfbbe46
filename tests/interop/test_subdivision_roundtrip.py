"""A DCC round trip of a subdivision cage: Blender's Suzanne with a Subdivision Surface modifier,
written by Blender's own USD exporter, edited toward a sculpted copy of herself, and read back by
Blender's importer with its subdivision: the modifier is there and the cage is the cage."""

from __future__ import annotations

import json
import subprocess

import pytest

from magicclay.cli import main
from magicclay.errors import EXIT_OK
from tests.conftest import REPO_ROOT
from tests.hybrid.helpers import TINY_SETTINGS, settings_toml
from tests.interop.test_blender_import import BLENDER_PYTHON, PROBE_TIMEOUT_S, blender_view, composed_counts, only_mesh

pytestmark = pytest.mark.skipif(not BLENDER_PYTHON.exists(), reason=f"no Blender venv at {BLENDER_PYTHON}: `make test` builds it")

SUZANNE = REPO_ROOT / "pipelines" / "blender" / "suzanne_cage.py"
SUZANNE_PRIM = "/root/Suzanne/Suzanne"
# The selection reaches this much past the sculpt's falloff.
SELECTION_MARGIN = 0.1


def test_blender_cage_round_trip(tmp_path):
    made = subprocess.run([str(BLENDER_PYTHON), str(SUZANNE), str(tmp_path), "--sculpt", "nose"], check=True,
                          timeout=PROBE_TIMEOUT_S, capture_output=True, text=True)
    feature = json.loads(made.stdout.strip().splitlines()[-1])
    stage, target = tmp_path / "suzanne.usda", tmp_path / "suzanne-nose.usda"
    before = only_mesh(blender_view(stage, tmp_path, subdivision=2))
    sphere = ",".join(f"{v:g}" for v in [*feature["centre"], feature["radius"] + SELECTION_MARGIN])
    assert main(["select", str(stage), "--sphere", sphere]) == EXIT_OK
    settings = tmp_path / "tiny.toml"
    settings.write_text(settings_toml(TINY_SETTINGS, skip=("iterations",)))
    report = tmp_path / "report.json"
    assert main(["edit", str(stage), "--reference", str(target), "--config", str(settings), "--iterations", "8",
                 "--json", str(report)]) == EXIT_OK
    edited = json.loads(report.read_text())["root_layer"]
    after = only_mesh(blender_view(tmp_path / edited, tmp_path, subdivision=2))
    assert after["modifiers"][0]["type"] == "SUBSURF"
    assert after["face_sizes"] == before["face_sizes"] == {"4": 468, "3": 32}
    assert (after["vertices"], after["faces"]) == composed_counts(tmp_path / edited, SUZANNE_PRIM)

"""Blender as a real client: edited stages imported with Blender's own USD importer (bpy 5.0).

bpy needs numpy < 2 and OpenImageIO needs numpy >= 2, so Blender runs from its own venv
(`make test` builds `.venv-blender`; MAGICCLAY_BLENDER_PYTHON names its interpreter) and
`pipelines/blender/probe.py` reports what Blender made of each stage; the tests compare that
with the composed USD.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdSkel

from magicclay.cli import main
from magicclay.usd.commit import commit_edit
from magicclay.usd.read import read_edit_input
from tests.conftest import REPO_ROOT, shared_data
from tests.hybrid.helpers import TINY_SETTINGS, settings_toml
from tests.usd.helpers import BLEND_SELECTED_FACES, RIGGED_SIMPLE, blend_shape_stage, split_selected

PROBE = REPO_ROOT / "pipelines" / "blender" / "probe.py"
BLENDER_PYTHON = Path(os.environ.get("MAGICCLAY_BLENDER_PYTHON", REPO_ROOT / ".venv-blender" / "bin" / "python"))
PROBE_TIMEOUT_S = 300
# Past the demo's 40-iteration warm-up, so that the head moves and gets a tile of its own.
DEMO_ITERATIONS = 44
DEMO_RESOLUTION = 32
# RiggedSimple's cylinder runs along its local z from -4.6 to 4.6: the top third is edited.
RIGGED_TOP = "0,0,4.6,3.2"
RIGGED_PRIM = "/RiggedSimple/Geom/Z_UP/Armature/Bone_3/Cylinder_2"

pytestmark = pytest.mark.skipif(not BLENDER_PYTHON.exists(), reason=f"no Blender venv at {BLENDER_PYTHON}: `make test` builds it")


def blender_view(stage: Path, folder: Path, subdivision: int | None = None) -> dict:
    """What Blender's USD importer made of `stage`; with `subdivision`, imported with its
    subdivision (Subdivision Surface modifiers at that many levels)."""
    report = folder / f"{stage.stem}.blender.json"
    levels = [] if subdivision is None else ["--subdivision", str(subdivision)]
    subprocess.run([str(BLENDER_PYTHON), str(PROBE), str(stage), str(report), *levels], check=True, timeout=PROBE_TIMEOUT_S,
                   capture_output=True)
    return json.loads(report.read_text())


def only_mesh(view: dict) -> dict:
    assert len(view["meshes"]) == 1, view["meshes"].keys()
    return next(iter(view["meshes"].values()))


def composed_counts(stage_path: Path, prim: str) -> tuple[int, int]:
    stage = Usd.Stage.Open(str(stage_path))  # prims hold their stage only weakly
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    return len(mesh.GetPointsAttr().Get()), len(mesh.GetFaceVertexCountsAttr().Get())


@pytest.fixture(scope="module")
def tiny_toml(tmp_path_factory):
    path = tmp_path_factory.mktemp("settings") / "tiny.toml"
    path.write_text(settings_toml(TINY_SETTINGS, skip=("iterations",)))
    return path


def test_demo_result(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--iterations", str(DEMO_ITERATIONS), "--resolution", str(DEMO_RESOLUTION),
                 "--no-prompt-edit"]) == 0
    stage = out / "spot.usda"
    report = json.loads((out / "report.json").read_text())
    view = only_mesh(blender_view(stage, tmp_path))
    assert (view["vertices"], view["faces"]) == composed_counts(stage, report["prim"])
    assert "st" in view["uv_layers"]
    tiled = [image for image in view["images"] if image["source"] == "TILED"]
    assert tiled and tiled[0]["tiles"] == [1001, 1002]


def shot_over(asset: Path, stage: Path) -> Path:
    """A shot layer that sublayers a read-only asset (a .usdz), as a pipeline would."""
    source = Usd.Stage.Open(str(asset))
    stage.write_text(f'#usda 1.0\n(\n    defaultPrim = "{source.GetDefaultPrim().GetName()}"\n'
                     f'    metersPerUnit = {source.GetMetadata("metersPerUnit")}\n    upAxis = "{source.GetMetadata("upAxis")}"\n'
                     f'    subLayers = [@{asset}@]\n)\n')
    return stage


def test_skinned_edit(tmp_path, tiny_toml):
    source = shared_data(*RIGGED_SIMPLE)
    stage, prim = shot_over(source, tmp_path / "rigged.usda"), RIGGED_PRIM
    assert main(["select", str(stage), "--prim", prim, "--sphere", RIGGED_TOP]) == 0
    # RiggedSimple's side triangles are slivers by design and 4 tiny iterations add a few: the
    # gate would refuse the edit, and this test is about what Blender makes of a skinned one.
    assert main(["edit", str(stage), "--reference", str(source), "--config", str(tiny_toml), "--iterations", "4",
                 "--no-quality-gate"]) == 0
    view = blender_view(stage, tmp_path)
    mesh = only_mesh(view)
    assert (mesh["vertices"], mesh["faces"]) == composed_counts(stage, prim)
    composed = Usd.Stage.Open(str(stage))
    skeleton = UsdSkel.BindingAPI(composed.GetPrimAtPath(prim)).GetInheritedSkeleton()
    joints = [str(joint).split("/")[-1] for joint in skeleton.GetJointsAttr().Get()]
    (armature,) = view["armatures"].values()
    assert sorted(armature["bones"]) == sorted(joints)
    assert mesh["armature"] is not None
    weighted = np.unique(np.asarray(UsdSkel.BindingAPI(composed.GetPrimAtPath(prim)).GetJointIndicesPrimvar().Get()))
    assert {joints[i] for i in weighted} <= set(mesh["vertex_groups"])


def test_blend_shapes(tmp_path):
    stage_path, prim, shape_path = blend_shape_stage(tmp_path)
    edit_input = read_edit_input(stage_path, prim, require_selection=False)
    edit_input.selected_faces[:] = False
    edit_input.selected_faces[BLEND_SELECTED_FACES] = True
    committed = commit_edit(stage_path, edit_input, split_selected(edit_input.surface_mesh(), edit_input.selected_triangles), {}, "split")
    mesh = only_mesh(blender_view(committed.root_path, tmp_path))
    assert (mesh["vertices"], mesh["faces"]) == composed_counts(committed.root_path, prim)
    composed = Usd.Stage.Open(str(committed.root_path))
    shapes = UsdSkel.BindingAPI(composed.GetPrimAtPath(prim)).GetBlendShapesAttr().Get()
    assert [name for name in mesh["shape_keys"] if name != "Basis"] == list(shapes)

"""The library face: `magicclay.edit` from a script that never imports the CLI (the very example of
docs/api.md), a guidance backend a package registers through an entry point, a host's open stage
and a host's cancel request."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd

import magicclay
from magicclay.errors import InputError, Interrupted, OptimizationError
from magicclay.recipes import from_name, reference, registered
from magicclay.usd.history import list_edits
from tests.conftest import REPO_ROOT
from tests.hybrid.helpers import TINY_SETTINGS, CancelAt, settings_toml, tiny_config

STUDIO_SITE = Path(__file__).parent / "studio_site"
EXAMPLE = re.compile(r"<!-- example: edit_head.py -->\n```python\n(.*?)```", re.DOTALL)
# Runs a script as __main__, then fails if anything it did imported the command line.
NO_CLI_RUNNER = ("import runpy, sys; script = sys.argv[1]; sys.argv = sys.argv[1:]; "
                 "runpy.run_path(script, run_name='__main__'); "
                 "assert 'magicclay.cli' not in sys.modules, 'the library imported magicclay.cli'")
CHILD_SECONDS = 300


@pytest.fixture()
def spot(tmp_path):
    from magicclay.demo import build_demo_stage, write_target

    stage, prim, _ = build_demo_stage(tmp_path / "shot")
    tiny = tmp_path / "tiny.toml"
    tiny.write_text(settings_toml(TINY_SETTINGS))
    return stage, write_target(tmp_path / "target.obj"), tiny


def _child(*args: str, pythonpath: list[Path] = (), without: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join(map(str, [*pythonpath, REPO_ROOT, os.environ.get("PYTHONPATH", "")]))}
    env = {name: value for name, value in env.items() if name not in without}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, timeout=CHILD_SECONDS)


def test_the_documented_example_edits_spots_head_without_the_cli(spot, tmp_path):
    stage, target, tiny = spot
    script = tmp_path / "edit_head.py"
    script.write_text(EXAMPLE.search((REPO_ROOT / "docs" / "api.md").read_text()).group(1))
    result = _child("-c", NO_CLI_RUNNER, str(script), str(stage), str(target), str(tiny))
    assert result.returncode == 0, result.stderr[-3000:]
    assert " faces in " in result.stdout and "quality: {" in result.stdout
    opened = Usd.Stage.Open(str(stage))  # layers live as long as a stage holds them
    [record] = list_edits(opened.GetRootLayer())
    assert record.provenance["guidance"] == "reference" and record.provenance["reference"] == str(target.resolve())


def test_a_backend_registered_by_a_package_is_picked_by_name(spot, tmp_path, monkeypatch):
    stage, _, tiny = spot
    calls, report = tmp_path / "calls.txt", tmp_path / "report.json"
    result = _child("-m", "magicclay.cli", "edit", str(stage), "--guidance", "studio-clay", "--guidance-option", "strength=2",
                    "--guidance-option", f"calls={calls}", "--prompt", "soft clay", "--config", str(tiny),
                    "--json", str(report), pythonpath=[STUDIO_SITE])
    assert result.returncode == 0, result.stderr[-3000:]
    written = json.loads(report.read_text())
    assert written["guidance"] == "studio-clay" and written["guidance_settings"] == {"strength": 2.0}
    schedule = TINY_SETTINGS["schedule"]
    steps = {int(line) for line in calls.read_text().split()}
    assert steps == set(range(schedule["warmup_iterations"] + 1, schedule["iterations"] + 1)), "called on every guided step"

    monkeypatch.syspath_prepend(str(STUDIO_SITE))
    assert "studio-clay" in registered() and {"reference", "sds"} <= set(registered())
    assert from_name("studio-clay", strength=3).describe() == {"strength": 3.0}
    with pytest.raises(InputError, match="studio-clay"):
        from_name("studio-clay", colour="red")


def test_a_host_stage_is_edited_in_place_and_a_cancel_keeps_the_checkpoint(spot):
    stage_path, target, _ = spot
    stage = Usd.Stage.Open(str(stage_path))
    config = tiny_config(schedule={"checkpoint_every": 0})
    at = CancelAt(3)
    with pytest.raises(Interrupted) as stopped:
        magicclay.edit(stage, reference(target), config=config, events=[at], cancel=at.cancel)
    assert stopped.value.checkpoint.exists() and not list_edits(stage.GetRootLayer())
    report = magicclay.edit(stage, reference(target), config=config, resume=True)
    assert isinstance(report, magicclay.EditReport) and report.iterations == config.schedule.iterations
    assert not stopped.value.checkpoint.exists(), "a finished edit removes its checkpoint"
    assert [r.edit_id for r in list_edits(stage.GetRootLayer())] == [report.edit_id], "the host's stage sees the edit"
    assert report.to_dict()["edit_id"] == report.edit_id and report.frozen_max_abs_change == 0.0


class Diverging:
    """A ready guidance whose first loss fails, as a diverged run does."""

    name, resolution_hint = "diverging", 32

    def loss(self, renders, cameras, step):
        raise OptimizationError("diverged at iteration 1")

    def describe(self):
        return {}

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


def test_a_failed_generate_leaves_nothing_and_an_interrupted_one_can_be_resumed(spot, tmp_path):
    """No partial output: a generate whose edit fails removes the stage it made; an interrupted
    one keeps it, for `edit --resume`."""
    _, target, _ = spot
    out = tmp_path / "generated"
    out.mkdir()
    (out / "keep.usda").write_text("#usda 1.0\n")
    with pytest.raises(OptimizationError, match="diverged"):
        magicclay.generate(out / "ball.usda", Diverging(), config=tiny_config())
    assert sorted(path.name for path in out.iterdir()) == ["keep.usda"]
    config = tiny_config(schedule={"checkpoint_every": 0})
    at = CancelAt(2)
    with pytest.raises(Interrupted):
        magicclay.generate(out / "ball.usda", reference(target), config=config, events=[at], cancel=at.cancel)
    report = magicclay.edit(out / "ball.usda", reference(target), config=config, resume=True)
    assert report.iterations == config.schedule.iterations


def test_a_host_stage_with_unsaved_changes_is_refused(spot):
    stage_path, target, _ = spot
    stage = Usd.Stage.Open(str(stage_path))
    stage.DefinePrim("/Unsaved")
    before = sorted(p.name for p in stage_path.parent.rglob("*"))
    with pytest.raises(InputError, match="unsaved changes"):
        magicclay.edit(stage, reference(target), config=tiny_config())
    assert sorted(p.name for p in stage_path.parent.rglob("*")) == before
    assert stage.GetPrimAtPath("/Unsaved"), "the host's work is left alone"


def test_an_edit_opens_and_reads_its_stage_once(spot, monkeypatch):
    """One open of the stage, one read of the mesh (texture included) under the lock; the
    written result is checked on the composed stage that is saved."""
    import magicclay.editing

    stage_path, target, _ = spot
    opened, read = [], []
    open_stage = Usd.Stage.Open
    read_textured_input = magicclay.editing.read_textured_input
    # Files only: the edit layer composed over the root in memory is opened from an Sdf.Layer.
    monkeypatch.setattr(Usd.Stage, "Open", lambda *args, **kw: (isinstance(args[0], str) and opened.append(args[0]))
                        or open_stage(*args, **kw))
    monkeypatch.setattr(magicclay.editing, "read_textured_input",
                        lambda *args, **kw: read.append(args[1]) or read_textured_input(*args, **kw))
    texels = _count_calls(monkeypatch, "stored_texels")
    report = magicclay.edit(stage_path, reference(target), config=tiny_config())
    assert opened == [str(stage_path)] and len(read) == 1
    assert len(texels) == 1, "the texture is read once: the optimisation draws it and the bake copies it"
    assert report.frozen_max_abs_change == 0.0


def test_generate_reads_its_reference_once(spot, tmp_path, monkeypatch):
    """A USD reference sizes the primitive and guides the edit from one read."""
    import trimesh

    from magicclay.usd.assets import build_stage

    _, target, _ = spot
    mesh = trimesh.load(str(target), force="mesh")
    reference_stage, _ = build_stage(tmp_path / "ref" / "target.usda", np.asarray(mesh.vertices, dtype=np.float32),
                                     np.asarray(mesh.faces))
    reads = _count_calls(monkeypatch, "read_edit_input")
    magicclay.generate(tmp_path / "out" / "ball.usda", reference(reference_stage), config=tiny_config())
    assert [args[0] for args in reads].count(reference_stage) == 1


def _count_calls(monkeypatch, name: str) -> list[tuple]:
    """The positional arguments of every call of `name`, wherever a magicclay module imported it."""
    import magicclay.usd.bake  # noqa: F401  (the modules that read files, imported before they are patched)
    import magicclay.usd.shading  # noqa: F401

    calls = []
    for module in [m for key, m in sys.modules.items() if key.startswith("magicclay.") and hasattr(m, name)]:
        original = getattr(module, name)
        monkeypatch.setattr(module, name, lambda *args, _original=original, **kw: calls.append(args) or _original(*args, **kw))
    return calls


# A DCC session: USD is in use (its schema registry built) before magicclay is imported.
HOST_FIRST = """
import sys
from pxr import Usd, UsdGeom
stage = Usd.Stage.Open(sys.argv[1])
assert UsdGeom.Mesh(stage.GetPrimAtPath("/Spot/Mesh"))
import magicclay
from magicclay.hybrid.config import load_config
report = magicclay.edit(sys.argv[1], magicclay.recipes.reference(sys.argv[2]), config=load_config(sys.argv[3]))
print(report.edit_id)
"""


def test_an_edit_works_when_the_host_loaded_usd_first(spot):
    """The edit record is authored without the schema registry, which a host built before
    magicclay could register its codeless schema (it failed at the commit, after the whole run)."""
    stage, target, tiny = spot
    # This process registered the schema through the environment; a host's has not.
    result = _child("-c", HOST_FIRST, str(stage), str(target), str(tiny), without=("PXR_PLUGINPATH_NAME",))
    assert result.returncode == 0, result.stderr[-3000:]
    opened = Usd.Stage.Open(str(stage))
    [record] = list_edits(opened.GetRootLayer())
    assert record.edit_id == result.stdout.strip().splitlines()[-1]
    prim = opened.GetPrimAtPath("/Spot/Mesh")
    assert "MagicClayEditAPI" in prim.GetAppliedSchemas() and prim.GetAttribute("magicclay:editId").Get() == record.edit_id


def test_importing_magicclay_stays_light():
    """`import magicclay` loads neither torch nor pxr: a host's start-up and the CLI's --help stay fast."""
    result = _child("-c", "import sys, magicclay; assert magicclay.__version__; "
                          "print(sorted(m for m in ('torch', 'pxr', 'magicclay.api') if m in sys.modules))")
    assert result.returncode == 0 and result.stdout.strip() == "[]", result.stderr[-2000:]


def test_a_checkpoint_belongs_to_one_mesh_wherever_its_stage_lies(tmp_path):
    """The run key holds the mesh's content: another mesh with the same settings must not resume
    this one's checkpoint, and the same stage copied elsewhere (a farm's job attachments) may."""
    import shutil

    from magicclay.editing import _run_key
    from magicclay.usd.read import read_edit_input
    from tests.usd.helpers import spot_stage

    stage_path, prim = spot_stage(tmp_path / "a")
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    from magicclay.demo import write_target

    recipe, config = reference(write_target(tmp_path / "target.obj")), tiny_config()
    keys = [_run_key(read_edit_input(folder / stage_path.name, prim, require_selection=False), None, recipe, config)
            for folder in (tmp_path / "a", tmp_path / "b")]
    moved = read_edit_input(stage_path, prim, require_selection=False)
    moved.points = moved.points + np.float32(1.0)
    assert keys[0] == keys[1] != _run_key(moved, None, recipe, config)

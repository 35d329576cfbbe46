"""Farm safety of `edit`: concurrent edits of one stage, kill -9, SIGTERM then --resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from pxr import Usd, UsdGeom

from magicclay.usd.history import list_edits
from tests.hybrid.helpers import TINY_SETTINGS, settings_toml
from tests.usd.helpers import folder_digest

WAIT_SECONDS = 600
POLL_SECONDS = 0.2
# Long enough that a signal lands mid-optimisation, short enough for the suite.
SLOW_ITERATIONS = 40


def _edit_command(stage, target, config, *extra):
    return [sys.executable, "-m", "magicclay.cli", "edit", str(stage), "--reference", str(target), "--config", str(config), *extra]


def _setup(tmp_path, iterations=None):
    from magicclay.demo import build_demo_stage, write_target

    stage, prim, _ = build_demo_stage(tmp_path / "shot")
    target = write_target(tmp_path / "target.obj")
    settings = {k: dict(v) if isinstance(v, dict) else v for k, v in TINY_SETTINGS.items()}
    settings["schedule"]["checkpoint_every"] = 1
    if iterations:
        settings["schedule"]["iterations"] = iterations
    config = tmp_path / "edit.toml"
    config.write_text(settings_toml(settings))
    return stage, prim, target, config


def _env():
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def _edits(stage_path):
    stage = Usd.Stage.Open(str(stage_path))  # layers live only as long as a stage holds them
    return list_edits(stage.GetRootLayer())


def _points(stage_path, prim):
    stage = Usd.Stage.Open(str(stage_path))
    return UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr().Get()


def _wait_for_progress(process, marker="[guided]"):
    deadline = time.monotonic() + WAIT_SECONDS
    for line in process.stderr:
        if marker in line or time.monotonic() > deadline:
            return


def test_two_concurrent_edits_both_land(tmp_path):
    stage, _, target, config = _setup(tmp_path)
    reports = [tmp_path / f"r{i}.json" for i in range(2)]
    processes = [subprocess.Popen(_edit_command(stage, target, config, "--seed", str(i), "--json", str(reports[i])), env=_env(),
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for i in range(2)]
    codes = [p.wait(WAIT_SECONDS) for p in processes]
    assert codes == [0, 0]
    succeeded = {json.loads(r.read_text())["edit_id"] for r in reports}
    recorded = {r.edit_id for r in _edits(stage)}
    assert len(succeeded) == 2 and succeeded == recorded


def test_kill_9_leaves_the_stage_as_before(tmp_path):
    stage, prim, target, config = _setup(tmp_path, iterations=SLOW_ITERATIONS)
    before = folder_digest(stage.parent)
    points = _points(stage, prim)
    process = subprocess.Popen(_edit_command(stage, target, config), env=_env(), stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
    _wait_for_progress(process)
    process.send_signal(signal.SIGKILL)
    process.wait(WAIT_SECONDS)
    assert _points(stage, prim) == points
    after = folder_digest(stage.parent)
    assert {k: v for k, v in after.items() if "checkpoints" not in k and "lock" not in k} == before


def test_sigterm_then_resume_completes(tmp_path):
    stage, prim, target, config = _setup(tmp_path, iterations=SLOW_ITERATIONS)
    report = tmp_path / "report.json"
    process = subprocess.Popen(_edit_command(stage, target, config, "--json", str(report)), env=_env(),
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _wait_for_progress(process)
    process.send_signal(signal.SIGTERM)
    assert process.wait(WAIT_SECONDS) == 4
    assert json.loads(report.read_text())["exit_code"] == 4
    assert _edits(stage) == []
    resumed = subprocess.run(_edit_command(stage, target, config, "--json", str(report), "--resume"), env=_env(),
                             capture_output=True, text=True, timeout=WAIT_SECONDS)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert json.loads(report.read_text())["iterations"] == SLOW_ITERATIONS
    assert len(_edits(stage)) == 1

"""The Open Job Description wedge template: it validates, maps job parameters onto `edit`/`collect`
arguments exactly (checked with a recording stand-in for magicclay-usd), and, end to end, wedges
three seeds of a small reference edit into a variant set."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from magicclay.cli import build_parser
from magicclay.usd.validate import check_mesh
from magicclay.usd.variants import VARIANT_SET, contact_sheet_path
from tests.conftest import REPO_ROOT

TEMPLATE = REPO_ROOT / "pipelines" / "openjd" / "magicclay-wedge.yaml"
BIN = Path(sys.executable).parent
OPENJD_SECONDS = 120
BALL_SUBDIVISIONS = 2  # 320 faces: the SDF fit's winding numbers stay cheap on a CPU
CAP_HEIGHT = 0.5
CAP_PUSH = 0.3
RECORDER = """#!{python}
import json, sys
with open({log!r}, "a") as log:
    log.write(json.dumps(sys.argv[1:]) + "\\n")
"""


def tricky_prompt(folder: Path) -> str:
    """Shell and template syntax that would create folder/INJECTED if a value were ever spliced into a script."""
    mark = folder / "INJECTED"
    return f'a "horned" cow; $(touch {mark}) `touch {mark}` $HOME \'quoted\' {{{{Param.Prim}}}}'


def openjd(*args: str, timeout: float = OPENJD_SECONDS) -> subprocess.CompletedProcess:
    executable = BIN / "openjd"
    assert executable.exists(), f"{executable} missing: install the test extra (openjd-cli)"
    return subprocess.run([str(executable), *args], capture_output=True, text=True, timeout=timeout)


def job_params(**params) -> list[str]:
    return [arg for name, value in params.items() for arg in ("-p", f"{name}={value}")]


def recorder(tmp_path: Path) -> tuple[Path, Path]:
    """A stand-in magicclay-usd that appends its argv (one JSON list a line) to a log."""
    log = tmp_path / "argv.jsonl"
    script = tmp_path / "fake-magicclay-usd"
    script.write_text(RECORDER.format(python=sys.executable, log=str(log)))
    script.chmod(0o755)
    return script, log


def test_template_passes_openjd_check():
    result = openjd("check", str(TEMPLATE))
    assert result.returncode == 0, result.stdout + result.stderr


def test_job_parameters_become_exact_arguments(tmp_path):
    script, log = recorder(tmp_path)
    out = tmp_path / "out"
    prompt = tricky_prompt(tmp_path)
    params = job_params(
        StagePath=tmp_path / "shot.usda", Prim="/Spot/Mesh", Selection="head", Prompt=prompt,
        ModelDir=tmp_path / "model", Preset="draft", Iterations=7, Resolution=64, Config=tmp_path / "fast.toml", Seeds="2,5", Device="cpu",
        OutputDir=out, MagicClayUsd=script,
    )
    result = openjd("run", str(TEMPLATE), *params)
    assert result.returncode == 0, result.stdout[-4000:]
    assert not (tmp_path / "INJECTED").exists()
    calls = [json.loads(line) for line in log.read_text().splitlines()]
    edits = sorted((c for c in calls if c[0] == "edit"), key=lambda c: int(c[c.index("--seed") + 1]))
    assert [c for c in calls if c[0] == "collect"] == [["collect", f"{out}/collected.usda", "--candidates", f"{out}/candidates", "--prim", "/Spot/Mesh"]]
    assert calls[-1][0] == "collect", "collect must run after every wedge task"
    for seed, call in zip((2, 5), edits):
        assert call == [
            "edit", str(tmp_path / "shot.usda"), "--seed", str(seed), "--device", "cpu",
            "--output", f"{out}/candidates/seed-{seed}.usda", "--json", f"{out}/candidates/seed-{seed}.json",
            "--preview", f"{out}/candidates/seed-{seed}/", "--prompt", prompt, "--model", str(tmp_path / "model"),
            "--prim", "/Spot/Mesh", "--selection", "head", "--preset", "draft", "--iterations", "7", "--resolution", "64",
            "--config", str(tmp_path / "fast.toml"), "--resume",
        ]


def test_defaults_leave_optional_options_to_the_tool(tmp_path):
    script, log = recorder(tmp_path)
    out = tmp_path / "out"
    params = job_params(StagePath=tmp_path / "shot.usda", ReferencePath=tmp_path / "target.usda", OutputDir=out, MagicClayUsd=script)
    assert openjd("run", str(TEMPLATE), *params).returncode == 0
    calls = [json.loads(line) for line in log.read_text().splitlines()]
    assert sorted(int(c[c.index("--seed") + 1]) for c in calls if c[0] == "edit") == [1, 2, 3]
    first = next(c for c in calls if c[0] == "edit")
    assert first[first.index("--device") + 1] == "auto"
    assert first[-3:] == ["--reference", str(tmp_path / "target.usda"), "--resume"]
    assert not {"--prim", "--selection", "--preset", "--iterations", "--resolution", "--config", "--prompt", "--model"} & set(first)
    assert calls[-1] == ["collect", f"{out}/collected.usda", "--candidates", f"{out}/candidates"]


def test_a_registered_guidance_is_picked_by_name(tmp_path):
    script, log = recorder(tmp_path)
    prompt = tricky_prompt(tmp_path)
    params = job_params(StagePath=tmp_path / "shot.usda", OutputDir=tmp_path / "out", MagicClayUsd=script, Seeds="1",
                        Guidance="studio-clay", GuidanceOptions="strength=2;style=soft clay $HOME;", Prompt=prompt)
    assert openjd("run", str(TEMPLATE), *params).returncode == 0
    assert not (tmp_path / "INJECTED").exists()
    edit = next(c for c in map(json.loads, log.read_text().splitlines()) if c[0] == "edit")
    assert edit[edit.index("--guidance") + 1:edit.index("--resume")] == [
        "studio-clay", "--prompt", prompt, "--guidance-option", "strength=2", "--guidance-option", "style=soft clay $HOME"]
    assert "--model" not in edit and "--reference" not in edit


def test_a_prompt_without_a_model_folder_takes_the_bundled_prior(tmp_path):
    script, log = recorder(tmp_path)
    params = job_params(StagePath=tmp_path / "shot.usda", OutputDir=tmp_path / "out", MagicClayUsd=script, Seeds="1",
                        Prompt="a horn on top")
    assert openjd("run", str(TEMPLATE), *params).returncode == 0
    edit = next(c for c in map(json.loads, log.read_text().splitlines()) if c[0] == "edit")
    assert edit[edit.index("--prompt") + 1] == "a horn on top" and "--model" not in edit


@pytest.mark.parametrize(
    ("guidance", "message"),
    [
        ({}, "set Prompt (with ModelDir) or ReferencePath"),
        ({"Guidance": "studio-clay", "ReferencePath": "/tmp/target.usda"}, "Guidance takes no ModelDir or ReferencePath"),
        ({"GuidanceOptions": "strength=2"}, "GuidanceOptions needs Guidance"),
        ({"Prompt": "horns", "ReferencePath": "/tmp/target.usda"}, "set Prompt or ReferencePath, not both"),
        ({"ModelDir": "/tmp/model", "ReferencePath": "/tmp/target.usda"}, "ModelDir needs Prompt"),
    ],
)
def test_unusable_guidance_fails_before_any_edit(tmp_path, guidance, message):
    script, log = recorder(tmp_path)
    params = job_params(StagePath=tmp_path / "shot.usda", OutputDir=tmp_path / "out", MagicClayUsd=script, Seeds="1", **guidance)
    result = openjd("run", str(TEMPLATE), *params)
    assert result.returncode != 0
    assert message in result.stdout
    assert not log.exists()


def tiny_toml() -> str:
    """The hybrid tests' seconds-long settings as an `edit --config` file (device and iterations come from the job)."""
    from tests.hybrid.helpers import TINY_SETTINGS, settings_toml

    return settings_toml(TINY_SETTINGS, skip=("device", "iterations"))


def _has_subcommand(name: str) -> bool:
    try:
        build_parser().parse_args([name, "--help"])
    except SystemExit as exit_:
        return exit_.code == 0
    return True


def _reference_shot(folder: Path) -> tuple[Path, Path, str]:
    """A small ball with its top cap selected, and a target ball whose cap is pushed out."""
    import trimesh

    from magicclay.usd.assets import build_stage
    from magicclay.usd.select_cmd import select_faces

    ball = trimesh.creation.icosphere(subdivisions=BALL_SUBDIVISIONS)
    points, faces = np.asarray(ball.vertices, np.float32), np.asarray(ball.faces, np.int64)
    cap = points[:, 2] > CAP_HEIGHT
    pushed = points.copy()
    pushed[cap, 2] += CAP_PUSH
    target, _ = build_stage(folder / "target" / "target.usda", pushed, faces, name="Ball")
    stage, prim = build_stage(folder / "shot" / "ball.usda", points, faces, name="Ball")
    select_faces(stage, prim, faces=np.flatnonzero(cap[faces].all(axis=1)))
    return stage, target, prim


@pytest.mark.slow
def test_openjd_run_wedges_three_seeds_into_a_variant_set(tmp_path):
    if not _has_subcommand("edit"):
        pytest.fail("magicclay-usd has no `edit` subcommand: the wedge template cannot run (see issue 7)")
    stage, target, prim = _reference_shot(tmp_path)
    config = tmp_path / "tiny.toml"
    config.write_text(tiny_toml())
    out = tmp_path / "out"
    params = job_params(
        StagePath=stage, Prim=prim, ReferencePath=target, Iterations=4, Resolution=32, Config=config, Seeds="1-3",
        Device="cpu", OutputDir=out, MagicClayUsd=BIN / "magicclay-usd",
    )
    result = openjd("run", str(TEMPLATE), *params, timeout=10 * OPENJD_SECONDS)
    assert result.returncode == 0, result.stdout[-6000:]
    collected = Usd.Stage.Open(str(out / "collected.usda"))
    collected.SetEditTarget(collected.GetSessionLayer())
    variant_set = collected.GetPrimAtPath("/Ball").GetVariantSets().GetVariantSet(VARIANT_SET)
    assert variant_set.GetVariantNames() == ["seed_1", "seed_2", "seed_3"]
    geometry = []
    for seed in (1, 2, 3):
        report = json.loads((out / "candidates" / f"seed-{seed}.json").read_text())
        assert "error" not in report and report["seed"] == seed and report["frozen_max_abs_change"] == 0.0
        assert (out / "candidates" / f"seed-{seed}.usda").exists()
        variant_set.SetVariantSelection(f"seed_{seed}")
        assert check_mesh(collected, prim) == []
        geometry.append(np.asarray(UsdGeom.Mesh(collected.GetPrimAtPath(prim)).GetPointsAttr().Get()))
    assert all(not np.array_equal(a, b) for i, a in enumerate(geometry) for b in geometry[i + 1 :])
    assert contact_sheet_path(out / "collected.usda").exists()

"""`magicclay-usd edit` / `generate` end to end through the CLI on real assets (small settings)."""

from __future__ import annotations

import json

import pytest
from pxr import Usd, UsdGeom

from magicclay.cli import main
from magicclay.usd.validate import check_mesh
from tests.hybrid.helpers import TINY_SETTINGS, settings_toml


@pytest.fixture()
def tiny_toml(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(settings_toml(TINY_SETTINGS))
    return path


@pytest.fixture()
def demo_stage(tmp_path):
    from magicclay.demo import build_demo_stage, write_target

    stage, prim, _ = build_demo_stage(tmp_path / "shot")
    return stage, prim, write_target(tmp_path / "target.obj")


def test_reference_edit_writes_valid_layer_and_report(tmp_path, tiny_toml, demo_stage):
    stage, prim, target = demo_stage
    report_path = tmp_path / "report.json"
    argv = ["edit", str(stage), "--reference", str(target), "--config", str(tiny_toml), "--json", str(report_path),
            "--preview", str(tmp_path / "previews"), "--log", str(tmp_path / "losses.jsonl")]
    assert main(argv) == 0
    assert len((tmp_path / "losses.jsonl").read_text().splitlines()) > TINY_SETTINGS["schedule"]["iterations"]
    report = json.loads(report_path.read_text())
    assert report["frozen_max_abs_change"] == 0.0 and report["non_manifold_edges"] == 0
    assert report["guidance"] == "reference" and report["iterations"] == 6
    for key in ("edit_id", "layer", "prim", "seed", "faces_before", "faces_after", "vertices_before", "vertices_after", "frozen_vertices", "seconds", "device"):
        assert key in report, key
    composed = Usd.Stage.Open(str(stage))
    assert check_mesh(composed, prim) == []
    assert (tmp_path / "previews" / "after.png").exists() and (tmp_path / "previews" / "losses.png").exists()
    assert json.loads((tmp_path / "report.json").read_text())["edit_id"] == report["edit_id"]
    assert report["textures"], "the new faces were baked into a texture tile"


def test_second_edit_stacks_a_second_layer(tiny_toml, demo_stage):
    from magicclay.usd.history import list_edits

    stage, prim, target = demo_stage
    for _ in range(2):
        assert main(["edit", str(stage), "--reference", str(target), "--config", str(tiny_toml)]) == 0
    composed = Usd.Stage.Open(str(stage))
    records = list_edits(composed.GetRootLayer())
    assert [r.number for r in records] == [2, 1]
    tiles = sorted(p.name.split(".")[-2] for p in stage.parent.glob(f"spot.magicclay/{records[0].edit_id}.*.png"))
    assert tiles == ["1001", "1002", "1003"], "the second edit keeps the first edit's tiles and adds its own"
    assert check_mesh(composed, prim) == []


def test_bad_guidance_options_fail_before_any_write(tmp_path, demo_stage, capsys):
    stage, _, _ = demo_stage
    before = sorted(p.name for p in stage.parent.rglob("*"))
    assert main(["edit", str(stage), "--model", str(tmp_path / "no-such-model")]) == 2
    assert "--prompt" in capsys.readouterr().err
    assert main(["edit", str(stage), "--prompt", "a horn", "--model", str(tmp_path / "no-such-model")]) == 2
    assert "no-such-model: not a folder" in capsys.readouterr().err
    assert main(["edit", str(stage), "--reference", str(tmp_path / "missing.obj"), "--json", str(tmp_path / "r.json")]) == 2
    assert json.loads((tmp_path / "r.json").read_text())["exit_code"] == 2
    assert sorted(p.name for p in stage.parent.rglob("*")) == before


def test_a_run_that_ends_within_the_warm_up_is_refused(tmp_path, tiny_toml, demo_stage, capsys):
    """The paper's schedule warms up for 300 iterations: --iterations 60 would run without guidance."""
    stage, _, target = demo_stage
    before = sorted(p.name for p in stage.parent.rglob("*"))
    assert main(["edit", str(stage), "--reference", str(target), "--iterations", "60"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "60 iterations (--iterations, [schedule] iterations) end within the 300-iteration warm-up" in err, err
    assert main(["edit", str(stage), "--reference", str(target), "--config", str(tiny_toml), "--iterations", "2"]) == 2
    assert sorted(p.name for p in stage.parent.rglob("*")) == before


def test_time_sampled_points_are_refused_not_lost(tmp_path, tiny_toml, demo_stage, capsys):
    """A point cache on the mesh: one edited pose authored over it would hide the animation."""
    stage_path, prim, target = demo_stage
    stage = Usd.Stage.Open(str(stage_path))
    points = UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr()
    for frame in (1.0, 2.0):
        points.Set(points.Get(), frame)
    stage.GetRootLayer().Save()
    before = sorted((p.name, p.stat().st_mtime_ns) for p in stage_path.parent.rglob("*"))
    assert main(["edit", str(stage_path), "--reference", str(target), "--config", str(tiny_toml)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{prim}.points has 2 time samples" in err, err
    assert sorted((p.name, p.stat().st_mtime_ns) for p in stage_path.parent.rglob("*")) == before


def test_a_flat_stage_is_edited_into_a_shot_beside_it(tmp_path, tiny_toml, demo_stage, capsys):
    """A DCC export defines the mesh in its root layer, where sublayered edits would lose to it:
    the edit goes to `<stem>.shot.usda` beside it, and the next edit of the same stage stacks there."""
    from magicclay.usd.history import list_edits

    stage_path, prim, target = demo_stage
    flat = stage_path.with_name("flat.usda")
    Usd.Stage.Open(str(stage_path)).Flatten().Export(str(flat))
    flat_bytes = flat.read_bytes()
    for _ in range(2):
        assert main(["edit", str(flat), "--reference", str(target), "--config", str(tiny_toml)]) == 0
        assert f"the edit goes to {flat.with_name('flat.shot.usda')}" in capsys.readouterr().err
    assert flat.read_bytes() == flat_bytes
    shot = Usd.Stage.Open(str(flat.with_name("flat.shot.usda")))
    assert [r.number for r in list_edits(shot.GetRootLayer())] == [2, 1]
    assert check_mesh(shot, prim) == []


def test_a_refused_edit_of_a_flat_stage_leaves_no_lock_behind(tmp_path, tiny_toml, demo_stage, capsys):
    """Refused under the lock (the named selection is nowhere): exit 2, and nothing new beside
    the user's file, the shot's lock included."""
    stage_path, prim, target = demo_stage
    flat = stage_path.with_name("flat.usda")
    Usd.Stage.Open(str(stage_path)).Flatten().Export(str(flat))
    before = sorted(p.name for p in flat.parent.iterdir())
    assert main(["edit", str(flat), "--reference", str(target), "--config", str(tiny_toml), "--selection", "nowhere"]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert sorted(p.name for p in flat.parent.iterdir()) == before


def test_output_leaves_the_input_untouched(tmp_path, tiny_toml, demo_stage):
    from tests.usd.helpers import folder_digest

    stage, prim, target = demo_stage
    before = folder_digest(stage.parent)
    shot = tmp_path / "out" / "shot.usda"
    assert main(["edit", str(stage), "--reference", str(target), "--config", str(tiny_toml), "--output", str(shot)]) == 0
    assert folder_digest(stage.parent) == before
    assert check_mesh(Usd.Stage.Open(str(shot)), prim) == []


def test_tiny_sds_edit_through_the_cli(tmp_path, tiny_toml, demo_stage):
    from tests.guidance.tiny_models import write_tiny_stable_diffusion

    stage, prim, _ = demo_stage
    model = write_tiny_stable_diffusion(tmp_path / "tiny-sd")
    report_path = tmp_path / "sds.json"
    assert main(["edit", str(stage), "--prompt", "a cow with a horn", "--model", str(model), "--config", str(tiny_toml),
                 "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["guidance"] == "sds" and report["frozen_max_abs_change"] == 0.0
    assert check_mesh(Usd.Stage.Open(str(stage)), prim) == []


def test_generate_from_a_sphere(tmp_path, tiny_toml, demo_stage):
    _, _, target = demo_stage
    out = tmp_path / "gen" / "generated.usda"
    assert main(["generate", "--reference", str(target), "--output", str(out), "--config", str(tiny_toml)]) == 0
    stage = Usd.Stage.Open(str(out))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Generated/Mesh"))
    assert len(mesh.GetPointsAttr().Get()) > 0 and check_mesh(stage, "/Generated/Mesh") == []
    assert main(["generate", "--reference", str(target), "--output", str(out)]) == 2


@pytest.mark.parametrize("flags, expected", [
    (lambda t: ["--preview", str(t / "a-file")], "--preview folder is not writable"),
    (lambda t: ["--json", str(t / "a-folder")], "--json"),
    (lambda t: ["--log", str(t / "no" / "such" / "a-file") + "/x"], None),
    (lambda t: ["--output", str(t / "out" / "shot.txt")], "must end in .usda, .usdc or .usd"),
    (lambda t: ["--output", str(t / "read-only.usda")], "--output is read-only"),
    (lambda t: ["--resolution", "0"], "--resolution 0: must be at least 8"),
    (lambda t: ["--texture-resolution", "0"], "--texture-resolution 0: must be at least 1"),
], ids=["preview-is-a-file", "json-is-a-folder", "log-in-a-file", "output-suffix", "output-read-only", "resolution",
        "texture-resolution"])
def test_unwritable_outputs_and_bad_sizes_fail_before_any_work(tmp_path, tiny_toml, demo_stage, capsys, flags, expected):
    """Checked up front: found only when writing, they failed after the root layer had taken the edit."""
    stage, _, target = demo_stage
    (tmp_path / "a-file").write_text("")
    (tmp_path / "a-folder").mkdir()
    (tmp_path / "no").write_text("")
    (tmp_path / "read-only.usda").write_text("#usda 1.0\n")
    (tmp_path / "read-only.usda").chmod(0o444)
    before = sorted((str(p), p.stat().st_mtime_ns) for p in tmp_path.rglob("*"))
    assert main(["edit", str(stage), "--reference", str(target), "--config", str(tiny_toml), *flags(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and (expected is None or expected in err), err
    assert sorted((str(p), p.stat().st_mtime_ns) for p in tmp_path.rglob("*")) == before


def test_a_read_only_root_layer_is_refused_not_replaced(tmp_path, tiny_toml, demo_stage, capsys):
    stage, _, target = demo_stage
    stage.chmod(0o444)
    before = sorted((str(p), p.stat().st_mtime_ns) for p in tmp_path.rglob("*"))
    assert main(["edit", str(stage), "--reference", str(target), "--config", str(tiny_toml)]) == 2
    assert "the root layer is read-only; pass --output SHOT.usda" in capsys.readouterr().err
    assert main(["select", str(stage), "--faces", "0-3"]) == 2
    assert sorted((str(p), p.stat().st_mtime_ns) for p in tmp_path.rglob("*")) == before
    assert stage.stat().st_mode & 0o777 == 0o444


def test_a_missing_texture_is_named(tmp_path, tiny_toml, demo_stage, capsys):
    stage, _, target = demo_stage
    (texture,) = stage.parent.glob("*.png")
    texture.unlink()
    assert main(["edit", str(stage), "--reference", str(target), "--config", str(tiny_toml)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{texture.name} does not resolve to a file" in err, err
    texture.write_bytes(b"not an image")
    assert main(["edit", str(stage), "--reference", str(target), "--config", str(tiny_toml)]) == 2
    assert f"{texture.name}: OpenImageIO cannot read it" in capsys.readouterr().err


def test_generate_refuses_a_bad_output_before_writing(tmp_path, tiny_toml, demo_stage, capsys):
    _, _, target = demo_stage
    out = tmp_path / "gen"
    out.mkdir()
    assert main(["generate", "--output", str(out / "g.txt"), "--reference", str(target), "--config", str(tiny_toml)]) == 2
    assert "must end in .usda, .usdc or .usd" in capsys.readouterr().err
    assert list(out.iterdir()) == []



def test_previews_that_cannot_be_written_leave_the_root_layer_alone(tmp_path, tiny_toml, demo_stage, monkeypatch):
    """The previews are rendered before the root layer is written: it is touched last."""
    import magicclay.preview
    from magicclay.usd.history import list_edits

    def fail(*args, **kwargs):
        raise OSError("disk full")

    stage, _, target = demo_stage
    monkeypatch.setattr(magicclay.preview, "write_previews", fail)
    with pytest.raises(OSError, match="disk full"):
        main(["edit", str(stage), "--reference", str(target), "--config", str(tiny_toml), "--preview", str(tmp_path / "previews")])
    assert list_edits(Usd.Stage.Open(str(stage)).GetRootLayer()) == []
    assert not (tmp_path / "previews").exists() and not list(tmp_path.glob(".previews.*"))


def test_a_mesh_of_a_multi_mesh_reference_stage_is_named(tmp_path, tiny_toml, demo_stage, capsys):
    """A reference stage of several meshes: refused with the candidates and the option to name
    one, then edited toward the one named."""
    from magicclay.usd.assets import define_mesh, load_obj

    stage_path, prim, target = demo_stage
    points, faces, _ = load_obj(target)
    kit = Usd.Stage.CreateNew(str(tmp_path / "kit.usda"))
    UsdGeom.SetStageUpAxis(kit, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(kit, 1.0)
    for name in ("Horn", "Spare"):
        define_mesh(kit, f"/Kit/{name}", points, faces, None)
    kit.GetRootLayer().Save()
    edit = ["edit", str(stage_path), "--reference", str(tmp_path / "kit.usda"), "--config", str(tiny_toml)]
    assert main(edit) == 2
    err = capsys.readouterr().err
    assert "2 meshes, pass --reference-prim with one of: /Kit/Horn, /Kit/Spare" in err, err
    report = tmp_path / "report.json"
    assert main(edit + ["--reference-prim", "/Kit/Horn", "--json", str(report)]) == 0
    assert json.loads(report.read_text())["reference_prim"] == "/Kit/Horn"

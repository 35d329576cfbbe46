"""EditConfig defaults are the paper's, and TOML / CLI overrides are typed and checked."""

from __future__ import annotations

import pytest

from magicclay.errors import InputError
from magicclay.hybrid.config import EditConfig, build_config, load_config


def test_defaults_follow_the_design_card():
    config = EditConfig()
    assert config.loss.eikonal == 1000.0
    # The freeze weight is a measured deviation (docs/hyperparameters.md): the authors' 1000 lets
    # a prompt move the SDF off the kept surface.
    assert config.loss.freeze == 1e6 and config.loss.mask_kept_pixels and config.loss.soft_selection == 0.3
    assert config.schedule.warmup_iterations == 300 and config.schedule.roar_every == 100
    assert config.sdf_optim.betas == (0.9, 0.99) and config.sdf_optim.eps == 1e-15
    # The mesh step is the measured deviation (docs/architecture.md): preconditioned, in frame units.
    assert config.mesh_optim.lr == 1e-2 and config.mesh_optim.tail_lr == 5e-3 and config.mesh_optim.smoothing == 5.0
    assert config.render.mesh_resolution == 512 and config.render.sdf_resolution == 128


def test_toml_then_flags(tmp_path):
    path = tmp_path / "edit.toml"
    path.write_text("seed = 3\n[schedule]\niterations = 50\n[cameras]\nfov_deg = [30, 60]\n")
    config = load_config(path, seed=7)
    assert config.seed == 7 and config.schedule.iterations == 50 and config.cameras.fov_deg == (30.0, 60.0)


def test_a_file_s_seed_and_device_hold_unless_a_flag_names_them(tmp_path):
    """The edit's flags left out leave the --config file's seed and device (the CLI passed its
    defaults, 0 and auto, over them)."""
    from magicclay.cli import build_parser

    path = tmp_path / "edit.toml"
    path.write_text('seed = 3\ndevice = "cpu"\n')
    args = build_parser().parse_args(["edit", "shot.usda", "--reference", "t.obj", "--config", str(path)])
    config = build_config(args.config, args.seed, args.device)
    assert config.seed == 3 and config.device == "cpu"
    assert build_config(path, 7, "auto").seed == 7


def test_presets_sit_under_the_file_and_the_flags(tmp_path):
    final, draft = load_config(None, preset="final"), load_config(None, preset="draft")
    assert final == EditConfig()
    assert draft.schedule.iterations == 200 and draft.schedule.warmup_iterations == 40
    assert draft.render.mesh_resolution == 64 and draft.sdf.levels == 12
    path = tmp_path / "edit.toml"
    path.write_text("[schedule]\nwarmup_iterations = 10\n")
    config = load_config(path, preset="draft", seed=5)
    assert config.schedule.warmup_iterations == 10 and config.schedule.roar_every == 20 and config.seed == 5
    with pytest.raises(InputError, match="--preset huge: not one of final, draft"):
        load_config(None, preset="huge")


@pytest.mark.parametrize(
    "text, message",
    [
        ("[schedule]\niterationz = 5\n", "unknown setting 'iterationz'"),
        ("[schedule]\niterations = 2.5\n", "expected a whole number"),
        ("[loss]\neikonal = 'big'\n", "expected a number"),
        ("schedule = 4\n", "expected a [section]"),
        ("[schedule\n", "not valid TOML"),
    ],
)
def test_bad_config_names_the_setting(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=message.replace("[", r"\[")):
        load_config(path)

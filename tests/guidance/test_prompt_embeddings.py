"""Prompts embedded once (`magicclay-usd embed-prompt`) drive SDS exactly as the prompt does,
from a folder that may lack its text encoder; files that do not fit the model are refused."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from magicclay.cli import main
from magicclay.errors import InputError
from magicclay.guidance.score_distillation import (PromptEmbeddings, load_diffusion_model, load_prompt_embeddings,
                                                   save_prompt_embeddings, sds_pair)
from magicclay.recipes import sds
from magicclay.render.camera import orbit_cameras
from magicclay.settings import LOW_RES_SDF

PROMPT = "a cow with a horn"


def _losses(pair):
    rgb = torch.rand(1, 64, 64, 3, generator=torch.Generator().manual_seed(0))
    cameras = orbit_cameras(elevation=torch.zeros(1), azimuth=torch.zeros(1), distance=2.2, fov_y=0.8)
    return [float(g.loss({"rgb": rgb}, cameras, step=0).loss) for g in pair]


def test_embedded_prompts_guide_exactly_as_the_prompt(tiny_sd, tmp_path, capsys):
    embedded = tmp_path / "prompt.safetensors"
    assert main(["embed-prompt", "--model", str(tiny_sd), "--prompt", PROMPT, "--out", str(embedded), "--device", "cpu"]) == 0
    assert PROMPT in capsys.readouterr().out
    lean = shutil.copytree(tiny_sd, tmp_path / "no-text-encoder", ignore=shutil.ignore_patterns("text_encoder", "tokenizer"))
    model = load_diffusion_model(lean, "cpu", LOW_RES_SDF, text_encoder=False)
    assert model.text_encoder is None and model.tokenizer is None
    from_file = sds_pair(model, load_prompt_embeddings(embedded, model), seed=2)
    from_text = sds_pair(load_diffusion_model(tiny_sd, "cpu", LOW_RES_SDF), PROMPT, seed=2)
    assert _losses(from_file) == _losses(from_text)
    recipe = sds(lean, embeddings=embedded)
    assert recipe.prompt == PROMPT and recipe.describe()["prompt_embeddings"] == str(embedded.resolve())
    with pytest.raises(InputError, match="holds 'a cow with a horn', not the prompt"):
        sds(lean, "a spiky ball", embeddings=embedded)


def test_embeddings_that_do_not_fit_the_model_are_refused(tiny_sd, tiny_if, tmp_path):
    model = load_diffusion_model(tiny_sd, "cpu", LOW_RES_SDF, text_encoder=False)
    width = model.unet.config.cross_attention_dim
    wide = PromptEmbeddings(PROMPT, "", torch.zeros(1, 77, width + 1), torch.zeros(1, 77, width + 1), torch.zeros(4, 77, width + 1))
    save_prompt_embeddings(tmp_path / "wide.safetensors", wide, model.backbone)
    with pytest.raises(InputError, match="wide, the model's UNet reads"):
        load_prompt_embeddings(tmp_path / "wide.safetensors", model)
    assert main(["embed-prompt", "--model", str(tiny_if), "--prompt", PROMPT, "--out", str(tmp_path / "if.safetensors")]) == 0
    with pytest.raises(InputError, match="embedded for deepfloyd_if"):
        load_prompt_embeddings(tmp_path / "if.safetensors", model)
    (tmp_path / "junk.safetensors").write_bytes(b"not a tensor file")
    with pytest.raises(InputError, match="unreadable"):
        load_prompt_embeddings(tmp_path / "junk.safetensors", model)


def test_an_edit_from_embedded_prompts_on_the_cli(tiny_sd, tmp_path):
    from magicclay.demo import build_demo_stage
    from tests.hybrid.helpers import TINY_SETTINGS, settings_toml

    stage, _, _ = build_demo_stage(tmp_path / "shot")
    settings = tmp_path / "tiny.toml"
    settings.write_text(settings_toml(TINY_SETTINGS))
    embedded = tmp_path / "prompt.safetensors"
    assert main(["embed-prompt", "--model", str(tiny_sd), "--prompt", PROMPT, "--out", str(embedded)]) == 0
    report = tmp_path / "report.json"
    assert main(["edit", str(stage), "--model", str(tiny_sd), "--prompt-embeddings", str(embedded), "--config", str(settings),
                 "--no-quality-gate", "--json", str(report)]) == 0
    written = json.loads(report.read_text())
    assert written["guidance"] == "sds" and written["prompt"] == PROMPT and written["prompt_embeddings"] == str(embedded.resolve())
    # Without --model the bundled shape prior reads the file: one embedded for SD is refused.
    assert main(["edit", str(stage), "--prompt-embeddings", str(embedded), "--config", str(settings)]) == 2


def test_embedded_prompts_default_to_the_bundled_prior_as_prompts_do(tmp_path):
    from magicclay.demo import build_demo_stage
    from tests.hybrid.helpers import TINY_SETTINGS, settings_toml

    stage, _, _ = build_demo_stage(tmp_path / "shot")
    settings = tmp_path / "tiny.toml"
    settings.write_text(settings_toml(TINY_SETTINGS))
    embedded = tmp_path / "horn.safetensors"
    assert main(["embed-prompt", "--prompt", "a horn on top", "--out", str(embedded)]) == 0
    report = tmp_path / "report.json"
    assert main(["edit", str(stage), "--prompt-embeddings", str(embedded), "--config", str(settings),
                 "--no-quality-gate", "--json", str(report)]) == 0
    written = json.loads(report.read_text())
    assert written["prompt"] == "a horn on top" and written["prompt_embeddings"] == str(embedded.resolve())

"""Every layout the hub serves loads through `load_diffusion_model`, and every broken folder is
refused with one line (exit 2) before any weights reach an optimisation. The folders are the
tiny random Stable Diffusion rewritten into each layout: fp16 variant files only or beside the
plain ones, sharded weights with an index, optional parts listed but absent, v-prediction."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file

from magicclay.errors import InputError
from magicclay.guidance.score_distillation import SDSGuidance, load_diffusion_model
from magicclay.settings import LOW_RES_SDF
from magicclay.render.camera import orbit_cameras
from tests.conftest import REPO_ROOT

PROMPT = "a cow"
WEIGHTED = ("unet", "vae", "text_encoder")


def _weights(folder, component):
    return sorted(p for p in (folder / component).iterdir() if p.name.endswith(".safetensors"))


def _add_half_variants(folder, keep_plain: bool):
    """Each weight file also (or only) as the hub's `.fp16.safetensors` variant, in half precision."""
    for component in WEIGHTED:
        for path in _weights(folder, component):
            tensors = {k: v.half() if v.is_floating_point() else v for k, v in load_file(path).items()}
            save_file(tensors, path.with_name(path.name.replace(".safetensors", ".fp16.safetensors")), metadata={"format": "pt"})
            if not keep_plain:
                path.unlink()


def _loss(folder):
    guidance = SDSGuidance.from_pretrained(folder, PROMPT, seed=3)
    rgb = torch.rand(1, 64, 64, 3, generator=torch.Generator().manual_seed(0))
    return guidance, guidance.loss({"rgb": rgb}, orbit_cameras(elevation=torch.zeros(1), azimuth=torch.zeros(1), distance=2.2, fov_y=0.8), step=0).loss


@pytest.mark.parametrize("keep_plain", [True, False], ids=["plain-and-fp16", "fp16-only"])
def test_half_variant_files_load(tiny_sd, tmp_path, keep_plain):
    folder = shutil.copytree(tiny_sd, tmp_path / "variant")
    _add_half_variants(folder, keep_plain)
    guidance, loss = _loss(folder)
    assert guidance.model.dtype == torch.float32 and torch.isfinite(loss)
    reference = _loss(tiny_sd)[1]
    if keep_plain:  # the plain files win on CPU: the same weights as the original folder
        assert torch.equal(loss, reference)
    else:  # half weights computed in float32: close to the original, not equal
        assert torch.allclose(loss, reference, rtol=1e-2) and not torch.equal(loss, reference)


def test_sharded_weights_with_an_index_load(tiny_sd, tmp_path):
    from diffusers import UNet2DConditionModel

    folder = shutil.copytree(tiny_sd, tmp_path / "sharded")
    unet = UNet2DConditionModel.from_pretrained(tiny_sd, subfolder="unet")
    shutil.rmtree(folder / "unet")
    unet.save_pretrained(folder / "unet", safe_serialization=True, max_shard_size="200KB")
    assert len(_weights(folder, "unet")) > 1 and (folder / "unet" / "diffusion_pytorch_model.safetensors.index.json").exists()
    assert torch.equal(_loss(folder)[1], _loss(tiny_sd)[1])


def test_optional_parts_listed_but_absent_are_ignored(tiny_sd, tmp_path):
    folder = shutil.copytree(tiny_sd, tmp_path / "no-checker")
    index = json.loads((folder / "model_index.json").read_text())
    index.update(safety_checker=["stable_diffusion", "StableDiffusionSafetyChecker"],
                 feature_extractor=["transformers", "CLIPImageProcessor"])
    (folder / "model_index.json").write_text(json.dumps(index))
    assert torch.isfinite(_loss(folder)[1])


def test_a_v_prediction_scheduler_is_read(tiny_sd, tmp_path):
    """The published scheduler of SD 2.1 (768-v) in place of the tiny folder's."""
    folder = shutil.copytree(tiny_sd, tmp_path / "v")
    shutil.copy(REPO_ROOT / "pipelines" / "sds_models" / "configs" / "sd21-v" / "scheduler" / "scheduler_config.json",
                folder / "scheduler" / "scheduler_config.json")
    model = load_diffusion_model(folder, "cpu", LOW_RES_SDF)
    assert model.scheduler.config.prediction_type == "v_prediction"
    assert not torch.equal(_loss(folder)[1], _loss(tiny_sd)[1]), "the UNet output is read as v, not ε"


def _missing_unet(folder):
    shutil.rmtree(folder / "unet")


def _wrong_shapes(folder):
    path = folder / "unet" / "config.json"
    config = json.loads(path.read_text())
    config["block_out_channels"] = [c * 2 for c in config["block_out_channels"]]
    path.write_text(json.dumps(config))


def _truncated(folder):
    path = _weights(folder, "unet")[0]
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _bad_index(folder):
    (folder / "model_index.json").write_text("{not json")


@pytest.mark.parametrize(("damage", "names"), [
    (_missing_unet, "unet/"),
    (_wrong_shapes, "unet/"),
    (_truncated, "unet/"),
    (_bad_index, "model_index.json"),
], ids=["missing-part", "wrong-shapes", "truncated-file", "unreadable-index"])
def test_broken_folders_are_refused_in_one_line(tiny_sd, tmp_path, damage, names):
    folder = shutil.copytree(tiny_sd, tmp_path / "broken")
    damage(folder)
    with pytest.raises(InputError) as refused:
        load_diffusion_model(folder, "cpu", LOW_RES_SDF)
    message = str(refused.value)
    assert names in message and str(folder) in message and "\n" not in message, message


@pytest.mark.parametrize(("files", "half", "chosen"), [
    (["diffusion_pytorch_model.safetensors"], True, None),
    (["diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.fp16.safetensors"], False, None),
    (["diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.fp16.safetensors"], True, "fp16"),
    (["diffusion_pytorch_model.fp16.safetensors"], False, "fp16"),
    (["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors",
      "model.fp16-00001-of-00002.safetensors", "model.fp16-00002-of-00002.safetensors"], True, "fp16"),
    (["model.fp16-00001-of-00002.safetensors", "model.fp16-00002-of-00002.safetensors"], False, "fp16"),
])
def test_half_precision_reads_the_half_files_where_there_are_some(tmp_path, files, half, chosen):
    from magicclay.guidance.score_distillation import _weights_variant

    (tmp_path / "unet").mkdir()
    for name in files:
        (tmp_path / "unet" / name).touch()
    assert _weights_variant(tmp_path, "unet", half=half) == chosen


def test_precision_and_attention_settings(tiny_sd):
    """bfloat16 runs on a CPU (float16 is refused there), sliced attention computes what fused
    attention does, VAE checkpointing gives the gradient it would without, and the VAE keeps
    only its encoder."""
    reference = SDSGuidance.from_pretrained(tiny_sd, PROMPT, seed=3)
    assert reference.model.vae.decoder is None and reference.describe()["dtype"] == "float32"
    rgb = torch.rand(1, 64, 64, 3, generator=torch.Generator().manual_seed(0))
    cameras = orbit_cameras(elevation=torch.zeros(1), azimuth=torch.zeros(1), distance=2.2, fov_y=0.8)
    expected = reference.loss({"rgb": rgb}, cameras, step=0).loss
    sliced = SDSGuidance.from_pretrained(tiny_sd, PROMPT, config={"attention": "sliced"}, seed=3)
    assert torch.allclose(sliced.loss({"rgb": rgb}, cameras, step=0).loss, expected, rtol=1e-4)
    gradients = []
    for checkpointing in (False, True):
        guidance = SDSGuidance.from_pretrained(tiny_sd, PROMPT, config={"vae_checkpointing": checkpointing}, seed=3)
        assert guidance.model.vae.encoder.gradient_checkpointing == checkpointing
        image = rgb.clone().requires_grad_(True)
        guidance.loss({"rgb": image}, cameras, step=0).loss.backward()
        gradients.append(image.grad)
    assert torch.allclose(gradients[0], gradients[1], rtol=1e-5, atol=1e-7), "recomputed activations, the same gradient"
    brain = SDSGuidance.from_pretrained(tiny_sd, PROMPT, config={"dtype": "bfloat16"}, seed=3)
    assert brain.model.unet.dtype == torch.bfloat16
    rgb_grad = rgb.clone().requires_grad_(True)
    loss = brain.loss({"rgb": rgb_grad}, cameras, step=0).loss
    loss.backward()
    assert loss.dtype == torch.float32 and torch.isfinite(rgb_grad.grad).all() and rgb_grad.grad.abs().sum() > 0
    with pytest.raises(InputError, match="float16 needs a CUDA device"):
        SDSGuidance.from_pretrained(tiny_sd, PROMPT, config={"dtype": "float16"})

"""SDS end to end on tiny Stable Diffusion and DeepFloyd IF folders, loaded like real ones."""

import json
from dataclasses import replace
import math
import shutil

import pytest
import torch

from magicclay.errors import InputError
from magicclay.guidance import Guidance, SDSGuidance, sds_pair
from magicclay.guidance.score_distillation import DEEPFLOYD_IF, PICKLE_SUFFIXES, STABLE_DIFFUSION, detect_backbone
from magicclay.recipes import from_name
from magicclay.settings import HIGH_RES, LOW_RES_SDF, SDSConfig
from tests.guidance.tiny_models import write_tiny_deepfloyd_if
from magicclay.render.camera import orbit_cameras

PROMPT = "a cow with a horn"
SCALE = 100.0
LATENT_SIZE = 32  # the tiny VAE halves a 64² render
IF_SIZE = 64


def front_and_back_cameras():
    return orbit_cameras(
        elevation=torch.zeros(2), azimuth=torch.tensor([0.0, math.pi]), distance=2.2, fov_y=0.8
    )


def explicit_embeddings(model, texts):
    """Text states straight from the tokenizer and encoder, padded as both pipelines do."""
    tokens = model.tokenizer(texts, padding="max_length", max_length=77, truncation=True, return_tensors="pt")
    mask = tokens.attention_mask if model.backbone == DEEPFLOYD_IF else None
    with torch.no_grad():
        return model.text_encoder(tokens.input_ids, attention_mask=mask).last_hidden_state


def explicit_sds_gradient(model, x0, timesteps, noise, texts):
    """w(t)(ε̂ − ε) with ε̂ from two separate UNet calls and x_t formed by hand."""
    from diffusers import DDPMScheduler

    alpha = DDPMScheduler.from_pretrained(model.folder, subfolder="scheduler").alphas_cumprod[timesteps]
    alpha = alpha.view(-1, 1, 1, 1)
    noisy = alpha.sqrt() * x0 + (1 - alpha).sqrt() * noise
    channels = x0.shape[1]
    with torch.no_grad():
        uncond = explicit_embeddings(model, [""] * len(texts))
        cond = explicit_embeddings(model, texts)
        eps_uncond = model.unet(noisy, timesteps, encoder_hidden_states=uncond).sample[:, :channels]
        eps_cond = model.unet(noisy, timesteps, encoder_hidden_states=cond).sample[:, :channels]
    assert not torch.allclose(eps_uncond, eps_cond)  # the prompt matters, so CFG is exercised
    eps_hat = eps_uncond + SCALE * (eps_cond - eps_uncond)
    return alpha.sqrt() * (1 - alpha) * (eps_hat - noise)


@pytest.mark.parametrize("backbone", [STABLE_DIFFUSION, DEEPFLOYD_IF])
def test_gradient_reaching_model_input_is_weighted_noise_residual(backbone, sd_model, if_model):
    model = sd_model if backbone == STABLE_DIFFUSION else if_model
    # SD in rgb_as_latents mode: the render *is* x0, so its gradient is the latent gradient.
    config = SDSConfig(latent_mode="rgb_as_latents", guidance_scale=SCALE)
    guidance = SDSGuidance(model, PROMPT, config, seed=3)
    cameras = front_and_back_cameras()
    if backbone == STABLE_DIFFUSION:
        render = torch.randn(2, LATENT_SIZE, LATENT_SIZE, 4, requires_grad=True)
        renders, to_x0, chain = {"latent": render}, (lambda r: r), 1.0
    else:
        render = torch.rand(2, IF_SIZE, IF_SIZE, 3, requires_grad=True)
        renders, to_x0, chain = {"rgb": render}, (lambda r: 2 * r - 1), 2.0  # x0 = 2·rgb − 1
    state = guidance.state_dict()
    guidance.loss(renders, cameras, step=0).loss.backward()

    # Replay the guidance's draws: timesteps in [20, 500], then ε.
    replay = torch.Generator().set_state(state["generator"])
    timesteps = torch.randint(20, 501, (2,), generator=replay)
    x0 = to_x0(render.detach()).permute(0, 3, 1, 2)
    noise = torch.randn(x0.shape, generator=replay)
    texts = [f"{PROMPT}, front view", f"{PROMPT}, back view"]
    expected = explicit_sds_gradient(model, x0, timesteps, noise, texts)
    actual = render.grad.permute(0, 3, 1, 2) / chain * 2  # ∂loss/∂x0 = g / B with B = 2
    assert expected.abs().max() > 0
    torch.testing.assert_close(actual, expected, rtol=1e-3, atol=1e-4 * float(expected.abs().max()))


def test_gradient_reaches_the_image_through_the_vae(tiny_sd):
    guidance = SDSGuidance.from_pretrained(tiny_sd, PROMPT, seed=0)
    assert guidance.resolution_hint == 2 * LATENT_SIZE
    rgb = torch.rand(2, 96, 96, 3, requires_grad=True)  # resized to the 64² encoder input
    output = guidance.loss({"rgb": rgb}, front_and_back_cameras(), step=0)
    output.loss.backward()
    assert output.loss.ndim == 0 and torch.isfinite(output.loss)
    assert torch.isfinite(rgb.grad).all() and rgb.grad.abs().sum() > 0
    assert set(output.terms) == {"sds", "sds_grad_norm", "sds_timestep"}
    assert 20 <= output.terms["sds_timestep"] <= 500
    assert guidance.model.text_encoder is None  # embeddings cached, encoder released


def _loss_and_grad(guidance, rgb, step=0):
    rgb = rgb.clone().requires_grad_(True)
    output = guidance.loss({"rgb": rgb}, front_and_back_cameras()[: len(rgb)], step)
    output.loss.backward()
    return output.loss.detach(), rgb.grad


def test_deterministic_per_seed_and_resumable(sd_model):
    rgb = torch.rand(1, 64, 64, 3)
    first, second, other = (SDSGuidance(sd_model, PROMPT, seed=seed) for seed in (7, 7, 8))
    loss_a, grad_a = _loss_and_grad(first, rgb)
    loss_b, grad_b = _loss_and_grad(second, rgb)
    assert torch.equal(loss_a, loss_b) and torch.equal(grad_a, grad_b)
    assert not torch.equal(_loss_and_grad(other, rgb)[0], loss_a)

    state = first.state_dict()
    continued = _loss_and_grad(first, rgb, step=1)
    first.load_state_dict(state)
    resumed = _loss_and_grad(first, rgb, step=1)
    assert torch.equal(continued[0], resumed[0]) and torch.equal(continued[1], resumed[1])


def test_gradient_clip_bounds_every_entry(sd_model):
    clip = 1e-3
    guidance = SDSGuidance(sd_model, PROMPT, SDSConfig(grad_clip=clip, latent_mode="rgb_as_latents"))
    latent = torch.randn(1, LATENT_SIZE, LATENT_SIZE, 4, requires_grad=True)
    guidance.loss({"latent": latent}, None, step=0).loss.backward()
    # Random UNet: every residual is far above the clip. Target-trick round-off is ~ulp(x0).
    assert float(latent.grad.abs().max()) == pytest.approx(clip, rel=1e-4)


def test_factory_protocol_and_report(tiny_sd):
    guidance = SDSGuidance.from_pretrained(folder=tiny_sd, prompt=PROMPT, seed=1)
    assert isinstance(guidance, Guidance) and guidance.name == "sds"
    report = json.loads(json.dumps(guidance.describe()))
    assert report["backbone"] == STABLE_DIFFUSION and report["prompt"] == PROMPT
    assert report["config"]["guidance_scale"] == SCALE
    with pytest.raises(InputError, match="no such guidance"):
        from_name("vsd")


def test_the_pair_embeds_the_prompt_once(sd_model, monkeypatch):
    """Low- and high-resolution terms share one text-encoder call, and their embeddings."""
    from magicclay.guidance import score_distillation

    calls = []
    encode = score_distillation.encode_prompts
    monkeypatch.setattr(score_distillation, "encode_prompts", lambda model, prompts: calls.append(prompts) or encode(model, prompts))
    low, high = sds_pair(sd_model, PROMPT, LOW_RES_SDF, HIGH_RES, seed=3)
    assert len(calls) == 1 and low.view_embeddings is high.view_embeddings
    assert (low.seed, high.seed) == (3, 4) and low.config.guidance_scale != high.config.guidance_scale
    negative = replace(HIGH_RES, negative_prompt="blurry")
    sds_pair(sd_model, PROMPT, LOW_RES_SDF, negative)
    assert len(calls) == 3, "a different negative prompt needs its own embedding"
    with pytest.raises(InputError, match="negative prompt"):
        SDSGuidance(sd_model, low_embeddings(low), negative)


def low_embeddings(guidance):
    from magicclay.guidance import PromptEmbeddings

    return PromptEmbeddings(guidance.prompt, guidance.config.negative_prompt, guidance.uncond_embedding,
                            guidance.plain_embedding, guidance.view_embeddings)


def test_pickle_only_weights_are_refused(tiny_sd, tmp_path):
    folder = shutil.copytree(tiny_sd, tmp_path / "pickled")
    weights = folder / "unet" / "diffusion_pytorch_model.safetensors"
    weights.rename(weights.with_suffix(".bin"))
    with pytest.raises(InputError) as error:
        SDSGuidance.from_pretrained(folder, PROMPT)
    message = str(error.value)
    assert str(folder) in message and "pickle" in message and "\n" not in message


def test_unusable_folders_are_refused(tiny_sd, tmp_path):
    with pytest.raises(InputError, match="no such model folder"):
        SDSGuidance.from_pretrained(tmp_path / "missing", PROMPT)
    with pytest.raises(InputError, match="model_index.json"):
        SDSGuidance.from_pretrained(tmp_path, PROMPT)
    folder = shutil.copytree(tiny_sd, tmp_path / "upscaler")
    index = json.loads((folder / "model_index.json").read_text())
    index["_class_name"] = "IFSuperResolutionPipeline"
    (folder / "model_index.json").write_text(json.dumps(index))
    with pytest.raises(InputError, match="not supported"):
        SDSGuidance.from_pretrained(folder, PROMPT)
    broken = shutil.copytree(tiny_sd, tmp_path / "broken")
    (broken / "vae" / "config.json").unlink()
    with pytest.raises(InputError, match="cannot load vae/"):
        SDSGuidance.from_pretrained(broken, PROMPT)


def test_deepfloyd_if_runs_in_pixel_space(tiny_if):
    assert detect_backbone(tiny_if) == DEEPFLOYD_IF
    guidance = SDSGuidance.from_pretrained(tiny_if, PROMPT, config={"weighting": "dreamfusion"})
    assert guidance.model.text_encoder is None
    assert guidance.resolution_hint == IF_SIZE and guidance.model.vae is None
    rgb = torch.rand(1, 128, 128, 3, requires_grad=True)
    output = guidance.loss({"rgb": rgb}, front_and_back_cameras()[0], step=0)
    output.loss.backward()
    assert torch.isfinite(rgb.grad).all() and rgb.grad.abs().sum() > 0


@pytest.mark.cuda
@pytest.mark.parametrize("backbone", [STABLE_DIFFUSION, DEEPFLOYD_IF])
def test_half_precision_on_cuda(backbone, tiny_sd, tiny_if):
    folder = tiny_sd if backbone == STABLE_DIFFUSION else tiny_if
    guidance = SDSGuidance.from_pretrained(folder, PROMPT, device="cuda", seed=0)
    assert guidance.model.dtype == torch.float16
    rgb = torch.rand(2, 64, 64, 3, device="cuda", requires_grad=True)
    output = guidance.loss({"rgb": rgb}, front_and_back_cameras().to("cuda"), step=0)
    output.loss.backward()
    assert rgb.grad.dtype == torch.float32 and torch.isfinite(rgb.grad).all() and rgb.grad.abs().sum() > 0
    again = SDSGuidance.from_pretrained(folder, PROMPT, device="cuda", seed=0)
    repeat = again.loss({"rgb": rgb.detach()}, front_and_back_cameras().to("cuda"), step=0)
    assert torch.equal(repeat.loss.detach(), output.loss.detach())


def test_tiny_folders_hold_only_safetensors_and_are_reproducible(tiny_if, tmp_path):
    for path in tiny_if.rglob("*"):
        assert not path.name.endswith(PICKLE_SUFFIXES)
    weights = sorted(p.relative_to(tiny_if) for p in tiny_if.rglob("*.safetensors"))
    assert [str(p.parent) for p in weights] == ["text_encoder", "unet"]
    again = write_tiny_deepfloyd_if(tmp_path / "again")
    for relative in weights:
        assert (again / relative).read_bytes() == (tiny_if / relative).read_bytes()


def _graph_nodes(loss):
    seen, stack = set(), [loss.grad_fn]
    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        stack.extend(next_node for next_node, _ in node.next_functions)
    return {type(node).__name__ for node in seen}


def test_the_vae_graph_is_freed_before_the_loss_returns(tiny_sd):
    """The loss holds no part of the encoder's graph (for SD 1.5 its activations at 512² are
    most of a step's memory, and the loop builds two SDS terms before its backward pass), and its
    gradient at the image is the target trick's through the encoder, as if taken in one pass."""
    from magicclay.guidance.score_distillation import sds_target_loss

    guidance = SDSGuidance.from_pretrained(tiny_sd, PROMPT, seed=0)
    cameras = front_and_back_cameras()
    rgb = torch.rand(2, 64, 64, 3, generator=torch.Generator().manual_seed(4))
    state = guidance.state_dict()
    carried = rgb.clone().requires_grad_()
    output = guidance.loss({"rgb": carried * 1.0}, cameras, step=0)
    assert not any("Convolution" in name for name in _graph_nodes(output.loss))
    output.loss.backward()

    guidance.load_state_dict(state)
    whole = rgb.clone().requires_grad_()
    x0 = guidance.model_input({"rgb": whole}, cameras)
    timesteps = guidance.sample_timesteps(2, 0)
    noise = torch.randn(x0.shape, generator=guidance.generator)
    in_one_pass = sds_target_loss(x0, guidance.sds_gradient(x0, timesteps, noise, guidance.text_embeddings(cameras, 2)))
    assert any("Convolution" in name for name in _graph_nodes(in_one_pass))
    in_one_pass.backward()
    assert float(output.loss.detach()) == pytest.approx(float(in_one_pass.detach()), rel=1e-6)
    torch.testing.assert_close(carried.grad, whole.grad, rtol=1e-5, atol=1e-7 * float(whole.grad.abs().max()))

"""Score Distillation Sampling (DreamFusion) over diffusers text-to-image models.

Backbones: Stable Diffusion 1.5 / 2.x (latent space; the render is VAE-encoded), DeepFloyd IF
stage I (64² pixel space, T5 text encoder) and the bundled shape prior (camera-space normals
and opacity, pixel space, CLIP-shaped text encoder: magicclay.guidance.shape_prior). Weights
come only from a local diffusers-format folder, loaded offline and only from safetensors.

Per call: encode the render to x0 (with gradient), draw t and ε from the guidance's own
generator, run the UNet on x_t = √ᾱ x0 + √(1−ᾱ) ε twice (unconditional and prompted) in
one batch, combine with classifier-free guidance into ε̂ and form
g = w(t)(ε̂ − ε). The loss is built so that its gradient w.r.t. x0 is exactly g / B.
"""

from __future__ import annotations

import importlib.util
import json
import math
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import Tensor

from magicclay.errors import InputError
from magicclay.guidance.protocol import GUIDANCE_MASK, GuidanceOutput
from magicclay.settings import DTYPE_NAMES, HIGH_RES, LOW_RES_SDF, WEIGHTINGS, SDSConfig, sds_config

if TYPE_CHECKING:
    from magicclay.render.camera import Cameras

STABLE_DIFFUSION = "stable_diffusion"
DEEPFLOYD_IF = "deepfloyd_if"
SHAPE_PRIOR = "shape_prior"
# model_index.json `_class_name` → backbone. IF super-resolution stages are not text-to-image.
PIPELINE_CLASSES = {
    "StableDiffusionPipeline": STABLE_DIFFUSION,
    "IFPipeline": DEEPFLOYD_IF,
    "MagicClayShapePrior": SHAPE_PRIOR,
}
WEIGHT_COMPONENTS = {
    STABLE_DIFFUSION: ("unet", "vae", "text_encoder"),
    DEEPFLOYD_IF: ("unet", "text_encoder"),
    SHAPE_PRIOR: ("unet", "text_encoder"),
}
PICKLE_SUFFIXES = (".bin", ".ckpt", ".pt", ".pth", ".pkl")
# Both Stable Diffusion (CLIP's context) and the IF pipeline pad prompts to 77 tokens.
PROMPT_TOKENS = 77
SAFETENSORS_SUFFIX = ".safetensors"
HALF_VARIANT = "fp16"

DTYPES = {name: getattr(torch, name) for name in DTYPE_NAMES}
VIEW_NAMES = ("front", "side", "back", "overhead")
FRONT, SIDE, BACK, OVERHEAD = range(len(VIEW_NAMES))


def max_step_fraction(config: SDSConfig, step: int) -> float:
    """Upper timestep fraction at `step` (linear annealing, constant outside the ramp)."""
    span = max(config.anneal_end_step - config.anneal_start_step, 1)
    progress = min(max((step - config.anneal_start_step) / span, 0.0), 1.0)
    return config.max_step_fraction + progress * (config.max_step_fraction_end - config.max_step_fraction)


def timestep_bounds(config: SDSConfig, step: int, num_train_timesteps: int) -> tuple[int, int]:
    """Inclusive integer timestep range [low, high] at `step`."""
    # round, not int: HIGH_RES at step 500 gives 0.932 * 1000 = 931.9999999999999.
    low = round(config.min_step_fraction * num_train_timesteps)
    high = round(max_step_fraction(config, step) * num_train_timesteps)
    return low, max(low, min(high, num_train_timesteps - 1))


def sds_weight(alphas_cumprod_t: Tensor, weighting: str) -> Tensor:
    """w(t) from ᾱ_t. alphas_cumprod_t: (B,) float → (B,) float, same dtype/device."""
    if weighting in ("sds", "fantasia3d"):
        return alphas_cumprod_t.sqrt() * (1.0 - alphas_cumprod_t)
    if weighting == "dreamfusion":
        return 1.0 - alphas_cumprod_t
    if weighting == "uniform":
        return torch.ones_like(alphas_cumprod_t)
    raise InputError(f"SDS weighting {weighting!r} not in {WEIGHTINGS}")


def classifier_free_guidance(eps_uncond: Tensor, eps_cond: Tensor, scale: float) -> Tensor:
    """ε̂ = ε_u + scale·(ε_c − ε_u). Both (B,C,H,W); returns (B,C,H,W)."""
    return eps_uncond + scale * (eps_cond - eps_uncond)


def epsilon_from_prediction(
    prediction: Tensor, noisy: Tensor, alphas_cumprod_t: Tensor, prediction_type: str
) -> Tensor:
    """Noise estimate from a UNet output. prediction, noisy: (B,C,H,W); alphas_cumprod_t: (B,).

    "epsilon" is returned as is; "v_prediction" (SD 2.x 768-v) uses v = √ᾱ ε − √(1−ᾱ) x0
    and x_t = √ᾱ x0 + √(1−ᾱ) ε, hence ε = √ᾱ v + √(1−ᾱ) x_t.
    """
    if prediction_type == "epsilon":
        return prediction
    if prediction_type == "v_prediction":
        alpha = alphas_cumprod_t.view(-1, 1, 1, 1)
        return alpha.sqrt() * prediction + (1.0 - alpha).sqrt() * noisy
    raise InputError(f"unsupported diffusion prediction_type {prediction_type!r}")


def sds_target_loss(x0: Tensor, gradient: Tensor) -> Tensor:
    """0.5·‖x0 − sg(x0 − g)‖² / B: a scalar whose gradient w.r.t. x0 (B,...) is g / B.

    The value is 0.5·‖g‖²/B, a useful magnitude to log; the gradient never flows through g.
    """
    target = (x0 - gradient).detach()
    return 0.5 * F.mse_loss(x0, target, reduction="sum") / x0.shape[0]


def view_indices(elevation: Tensor, azimuth: Tensor, config: SDSConfig) -> Tensor:
    """Index into VIEW_NAMES per camera. elevation, azimuth: (B,) radians → (B,) int64."""
    offset = azimuth - math.radians(config.front_azimuth_deg)
    wrapped = torch.remainder(offset + math.pi, 2 * math.pi) - math.pi  # in [−π, π)
    distance = wrapped.abs()
    views = torch.full_like(distance, SIDE, dtype=torch.long)
    views[distance <= math.radians(config.front_half_width_deg)] = FRONT
    views[distance >= math.pi - math.radians(config.back_half_width_deg)] = BACK
    views[elevation > math.radians(config.overhead_elevation_deg)] = OVERHEAD
    return views


@dataclass
class DiffusionModel:
    """The loaded pieces of a diffusers text-to-image folder (vae is None for IF; tokenizer and
    text_encoder None when the prompts come embedded; unet and vae None for embedding only)."""

    backbone: str
    folder: Path
    unet: Any
    vae: Any | None
    tokenizer: Any
    text_encoder: Any
    scheduler: Any
    dtype: torch.dtype


def _read_model_index(folder: Path) -> dict:
    index_file = folder / "model_index.json"
    if not index_file.is_file():
        raise InputError(f"{folder}: not a diffusers-format folder (no model_index.json)")
    try:
        return json.loads(index_file.read_text())
    except json.JSONDecodeError as error:
        raise InputError(f"{index_file}: unreadable ({error})") from None


def detect_backbone(folder: str | Path) -> str:
    """STABLE_DIFFUSION or DEEPFLOYD_IF from model_index.json; InputError otherwise."""
    folder = Path(folder)
    pipeline_class = _read_model_index(folder).get("_class_name", "")
    if pipeline_class not in PIPELINE_CLASSES:
        raise InputError(
            f"{folder}: pipeline {pipeline_class!r} is not supported for SDS "
            f"(expected one of {', '.join(PIPELINE_CLASSES)})"
        )
    return PIPELINE_CLASSES[pipeline_class]


def _weights_variant(folder: Path, component: str, half: bool = False) -> str | None:
    """Which safetensors files to read: None for the plain ones, "fp16" for the hub's half
    variant when the model runs in half precision and has one, or when there is nothing else.
    Refuses pickle-only folders. Sharded files (with their index) count as plain or variant by name."""
    directory = folder / component
    files = [p.name for p in directory.iterdir()] if directory.is_dir() else []
    safetensors = [name for name in files if name.endswith(SAFETENSORS_SUFFIX)]
    if not safetensors:
        if any(name.endswith(PICKLE_SUFFIXES) for name in files):
            raise InputError(
                f"{folder}: {component}/ has only pickle weights (.bin/.ckpt/.pt); "
                "refusing to unpickle, convert them to safetensors"
            )
        raise InputError(f"{folder}: {component}/ has no safetensors weights")
    variant = [name for name in safetensors if f".{HALF_VARIANT}." in name or f"{HALF_VARIANT}-0" in name]
    return HALF_VARIANT if variant and (half or len(variant) == len(safetensors)) else None


def _first_line(error: Exception) -> str:
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


def _load_tokenizer(folder: Path):
    from transformers import AutoTokenizer

    try:
        return AutoTokenizer.from_pretrained(folder, subfolder="tokenizer", local_files_only=True)
    except ImportError as error:
        # A sentencepiece-only T5 tokenizer (IF's spiece.model) needs an optional package.
        raise InputError(f"{folder}: cannot load tokenizer/ ({_first_line(error)})") from None


def _model_dtype(device: torch.device, config: SDSConfig) -> torch.dtype:
    if config.dtype == "auto":
        return torch.float16 if device.type == "cuda" else torch.float32
    if config.dtype == "float16" and device.type != "cuda":
        raise InputError("SDS dtype float16 needs a CUDA device; on a CPU use bfloat16 or float32")
    return DTYPES[config.dtype]


def _prepared_unet(unet, config: SDSConfig):
    """The UNet with the attention and compilation the settings ask for ("sdpa" is diffusers'
    default processors, which call torch's scaled_dot_product_attention)."""
    if config.attention == "sliced":
        unet.set_attention_slice("auto")
    return torch.compile(unet) if config.compile_unet else unet


def _encoder_only(vae, config: SDSConfig):
    """SDS only encodes renders: the decoder (about 60% of the VAE's weights) is dropped."""
    vae.decoder = None
    if config.vae_checkpointing:
        vae.enable_gradient_checkpointing()
    return vae


@contextmanager
def _no_progress_bars():
    """transformers draws a progress bar on stderr for every load: noise in a farm log. The
    host's own setting comes back afterwards."""
    from transformers.utils import logging as transformers_logging

    enabled = transformers_logging.is_progress_bar_enabled()
    transformers_logging.disable_progress_bar()
    try:
        yield
    finally:
        if enabled:
            transformers_logging.enable_progress_bar()


def _load_module(cls, folder: Path, name: str, device: torch.device, dtype: torch.dtype, **options):
    """One weighted component, offline and from safetensors only, frozen in eval mode."""
    from safetensors import SafetensorError

    try:
        with _no_progress_bars():
            module = cls.from_pretrained(
                folder,
                subfolder=name,
                local_files_only=True,
                use_safetensors=True,
                variant=_weights_variant(folder, name, half=dtype == torch.float16),
                torch_dtype=dtype,
                **options,
            )
    # OSError: a missing file; ValueError / RuntimeError: weights that do not fit the config's
    # shapes; SafetensorError: a truncated or corrupt file.
    except (OSError, ValueError, RuntimeError, SafetensorError) as error:
        raise InputError(f"{folder}: cannot load {name}/ ({_first_line(error)})") from None
    return module.to(device).eval().requires_grad_(False)


def load_diffusion_model(folder: str | Path, device: str | torch.device, config: SDSConfig,
                         text_encoder: bool = True, denoiser: bool = True) -> DiffusionModel:
    """Load a local diffusers folder offline, safetensors only, frozen and in eval mode.

    In `config.dtype` (float16 on CUDA and float32 on a CPU by default), with its attention and
    compilation; an SD VAE keeps only its encoder. `text_encoder=False` loads neither the
    tokenizer nor the text encoder (the prompts come embedded: `load_prompt_embeddings`), so a
    folder may lack them (IF's T5-XXL is 4.7 billion weights); `denoiser=False` loads only those
    two (`magicclay-usd embed-prompt`). Raises
    InputError for a missing folder, an unsupported pipeline, pickle-only weights or an
    unloadable component, before any weights are read where it can.
    """
    try:
        from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel
        from transformers import CLIPTextModel, T5EncoderModel
    except ImportError as error:
        raise InputError(f"SDS needs diffusers and transformers (pip install 'magicclay-usd[sds]'): {error}") from None

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such model folder (need a local diffusers-format directory)")
    backbone = detect_backbone(folder)
    wanted = [name for name in WEIGHT_COMPONENTS[backbone] if (text_encoder if name == "text_encoder" else denoiser)]
    for name in wanted:
        _weights_variant(folder, name)  # refuse pickle-only folders before loading anything
    device = torch.device(device)
    dtype = _model_dtype(device, config)
    # diffusers warns on every load when asked for accelerate's low-memory path without it.
    lean = {"low_cpu_mem_usage": importlib.util.find_spec("accelerate") is not None}
    encoder_class = T5EncoderModel if backbone == DEEPFLOYD_IF else CLIPTextModel
    with_vae = backbone == STABLE_DIFFUSION and denoiser
    return DiffusionModel(
        backbone=backbone,
        folder=folder,
        unet=_prepared_unet(_load_module(UNet2DConditionModel, folder, "unet", device, dtype, **lean), config) if denoiser else None,
        vae=_encoder_only(_load_module(AutoencoderKL, folder, "vae", device, dtype, **lean), config) if with_vae else None,
        tokenizer=_load_tokenizer(folder) if text_encoder else None,
        text_encoder=_load_module(encoder_class, folder, "text_encoder", device, dtype) if text_encoder else None,
        # Only the noise schedule matters for SDS; every diffusers scheduler config carries it.
        scheduler=DDPMScheduler.from_pretrained(folder, subfolder="scheduler", local_files_only=True),
        dtype=dtype,
    )


@torch.no_grad()
def encode_prompts(model: DiffusionModel, prompts: list[str]) -> Tensor:
    """Text-encoder states for each prompt: (len(prompts), L, D) in the model's dtype."""
    tokens = model.tokenizer(
        prompts,
        padding="max_length",
        max_length=PROMPT_TOKENS,
        truncation=True,
        return_tensors="pt",
    )
    device = model.text_encoder.device
    mask = tokens.attention_mask.to(device) if model.backbone == DEEPFLOYD_IF else None
    return model.text_encoder(tokens.input_ids.to(device), attention_mask=mask).last_hidden_state


@dataclass(frozen=True)
class PromptEmbeddings:
    """Text-encoder states of one prompt, in the model's dtype: the negative prompt's
    `uncond` (1, L, D), the plain prompt's `plain` (1, L, D) and `views` (len(VIEW_NAMES), L, D)
    for the view-dependent prompts. Guidances that share a model share these."""

    prompt: str
    negative_prompt: str
    uncond: Tensor
    plain: Tensor
    views: Tensor


def embed_prompt(model: DiffusionModel, prompt: str, negative_prompt: str = "") -> PromptEmbeddings:
    """One text-encoder call for the negative prompt, the prompt and its view-dependent variants."""
    view_prompts = [f"{prompt}, {view} view" for view in VIEW_NAMES]
    states = encode_prompts(model, [negative_prompt, prompt] + view_prompts)
    return PromptEmbeddings(prompt, negative_prompt, states[:1], states[1:2], states[2:])


EMBEDDINGS_FORMAT = "magicclay-prompt-embeddings/1"


def save_prompt_embeddings(path: str | Path, embeddings: PromptEmbeddings, backbone: str) -> None:
    """`embeddings` as one safetensors file (float32 tensors; prompt, negative prompt and backbone
    in its metadata), written to a temporary name and renamed."""
    from safetensors.torch import save_file

    from magicclay.atomic import replace_file, temporary_path

    tensors = {"uncond": embeddings.uncond, "plain": embeddings.plain, "views": embeddings.views}
    metadata = {"format": EMBEDDINGS_FORMAT, "prompt": embeddings.prompt, "negative_prompt": embeddings.negative_prompt,
                "backbone": backbone, "views": ",".join(VIEW_NAMES)}
    path = Path(path)
    with temporary_path(path) as temp:
        save_file({k: v.detach().float().cpu().contiguous() for k, v in tensors.items()}, str(temp), metadata=metadata)
        replace_file(temp, path)


def read_prompt_embeddings(path: str | Path) -> tuple[dict[str, str], dict[str, Tensor]]:
    """(metadata, tensors "uncond", "plain", "views") of a file `save_prompt_embeddings` wrote;
    InputError for anything else."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
            tensors = {key: handle.get_tensor(key) for key in ("uncond", "plain", "views")}
    except (OSError, SafetensorError, KeyError) as error:
        raise InputError(f"--prompt-embeddings {path}: unreadable ({_first_line(error)})") from None
    if metadata.get("format") != EMBEDDINGS_FORMAT or metadata.get("views") != ",".join(VIEW_NAMES):
        raise InputError(f"--prompt-embeddings {path}: not a {EMBEDDINGS_FORMAT} file")
    return metadata, tensors


def load_prompt_embeddings(path: str | Path, model: DiffusionModel) -> PromptEmbeddings:
    """Embeddings `save_prompt_embeddings` wrote, checked against `model` (backbone and width)
    and moved to its device and dtype."""
    metadata, tensors = read_prompt_embeddings(path)
    if metadata.get("backbone") != model.backbone:
        raise InputError(f"--prompt-embeddings {path}: embedded for {metadata.get('backbone')}, the model is {model.backbone}")
    width = _text_width(model.unet.config)
    if tensors["plain"].shape[-1] != width:
        raise InputError(f"--prompt-embeddings {path}: {tensors['plain'].shape[-1]} wide, the model's UNet reads {width}")
    moved = {key: value.to(model.unet.device, model.dtype) for key, value in tensors.items()}
    return PromptEmbeddings(metadata["prompt"], metadata["negative_prompt"], moved["uncond"], moved["plain"], moved["views"])


def _text_width(unet_config) -> int:
    """The text-state width the UNet reads: IF projects T5 states from `encoder_hid_dim`."""
    return unet_config.encoder_hid_dim or unet_config.cross_attention_dim


def sds_pair(model: DiffusionModel, prompt: "str | PromptEmbeddings", low: SDSConfig = LOW_RES_SDF,
             high: SDSConfig = HIGH_RES, seed: int = 0) -> tuple["SDSGuidance", "SDSGuidance"]:
    """The (low-resolution SDF, high-resolution) guidance pair over one model: the prompt is
    embedded once (twice only when the two settings name different negative prompts), or comes
    embedded; the high-resolution term draws from seed + 1 so the two never share noise."""
    if isinstance(prompt, PromptEmbeddings):
        return SDSGuidance(model, prompt, low, seed), SDSGuidance(model, prompt, high, seed + 1)
    shared = embed_prompt(model, prompt, low.negative_prompt)
    other = shared if high.negative_prompt == low.negative_prompt else embed_prompt(model, prompt, high.negative_prompt)
    return SDSGuidance(model, shared, low, seed), SDSGuidance(model, other, high, seed + 1)


class SDSGuidance:
    """SDS guidance over a loaded DiffusionModel (see `from_pretrained`).

    The prompt embeddings (unconditional + one per view direction) are computed once and
    the guidance keeps no reference to the text encoder, so after `from_pretrained` it is
    freed (IF's T5 is several GB). `prompt` is the text, or the `PromptEmbeddings` several
    guidances over one loaded model share (`sds_pair`: the low-res and high-res terms). Randomness (t, ε, the VAE posterior sample) comes only
    from this object's generator, seeded by `seed`, so a run is reproducible and
    `state_dict()` / `load_state_dict()` resume it exactly.
    """

    name = "sds"

    def __init__(self, model: DiffusionModel, prompt: "str | PromptEmbeddings", config: SDSConfig = LOW_RES_SDF, seed: int = 0):
        embeddings = prompt if isinstance(prompt, PromptEmbeddings) else embed_prompt(model, prompt, config.negative_prompt)
        if embeddings.negative_prompt != config.negative_prompt:
            raise InputError(f"SDS: the prompt was embedded with negative prompt {embeddings.negative_prompt!r}, "
                             f"the settings ask for {config.negative_prompt!r}")
        self.prompt = embeddings.prompt
        self.config = config
        self.seed = seed
        # Keep no reference to the text encoder: the prompts are embedded.
        self.model = replace(model, text_encoder=None)
        self.device = model.unet.device
        self.generator = torch.Generator(self.device).manual_seed(seed)
        self.alphas_cumprod = model.scheduler.alphas_cumprod.to(self.device, torch.float32)
        self.resolution_hint = self._native_resolution()
        self.uncond_embedding, self.plain_embedding = embeddings.uncond, embeddings.plain
        self.view_embeddings = embeddings.views

    @classmethod
    def from_pretrained(
        cls,
        folder: str | Path,
        prompt: str,
        config: SDSConfig | dict | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> "SDSGuidance":
        """Load `folder` (see `load_diffusion_model`) and prepare guidance for `prompt`.
        `config` may be an SDSConfig or a dict of overrides on LOW_RES_SDF."""
        if config is None or isinstance(config, dict):
            config = sds_config(config or {})
        return cls(load_diffusion_model(folder, device, config), prompt, config, seed)

    def _native_resolution(self) -> int:
        sample_size = self.model.unet.config.sample_size
        if self.model.vae is None:
            return sample_size
        return sample_size * self._vae_scale_factor()

    def _vae_scale_factor(self) -> int:
        return 2 ** (len(self.model.vae.config.block_out_channels) - 1)

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.name,
            "backbone": self.model.backbone,
            "model": str(self.model.folder),
            "prompt": self.prompt,
            "seed": self.seed,
            "dtype": str(self.model.dtype).removeprefix("torch."),
            "config": asdict(self.config),
        }

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["generator"])

    def model_input(self, renders: dict[str, Tensor], cameras: Cameras | None = None) -> Tensor:
        """x0 the diffusion model sees, differentiable w.r.t. the renders: (B,C,h,w) float32.

        SD: 4-channel latents scaled by the VAE's scaling_factor; IF: rgb in [−1, 1] at 64²;
        the shape prior: `normal_images` (it needs the `cameras`).
        """
        sample_size = self.model.unet.config.sample_size
        if self.model.backbone == SHAPE_PRIOR:
            if cameras is None:
                raise InputError("the shape prior's guidance needs the cameras of its renders")
            return normal_images(renders, cameras, sample_size)
        if self.model.backbone == DEEPFLOYD_IF:
            return _resize(_render(renders, "rgb"), sample_size) * 2.0 - 1.0
        if self.config.latent_mode == "rgb_as_latents":
            return _resize(_render(renders, "latent"), sample_size)
        resolution = self.config.encode_resolution or self.resolution_hint
        pixels = _resize(_render(renders, "rgb"), resolution) * 2.0 - 1.0
        posterior = self.model.vae.encode(pixels.to(self.model.dtype)).latent_dist
        return posterior.sample(self.generator).float() * self.model.vae.config.scaling_factor

    def text_embeddings(self, cameras: Cameras | None, batch: int) -> Tensor:
        """(2B, L, D): B unconditional states then B prompted (view-dependent) states."""
        if self.config.view_dependent_prompt and cameras is not None:
            views = view_indices(cameras.elevation, cameras.azimuth, self.config)
            cond = self.view_embeddings[views.to(self.device)]
        else:
            cond = self.plain_embedding.expand(batch, -1, -1)
        return torch.cat([self.uncond_embedding.expand(batch, -1, -1), cond]).to(self.device)

    def sample_timesteps(self, batch: int, step: int) -> Tensor:
        """(B,) int64 timesteps drawn from the annealed range at `step`."""
        total = self.model.scheduler.config.num_train_timesteps
        low, high = timestep_bounds(self.config, step, total)
        return torch.randint(low, high + 1, (batch,), generator=self.generator, device=self.device)

    @torch.no_grad()
    def predict_noise(self, noisy: Tensor, timesteps: Tensor, embeddings: Tensor) -> tuple[Tensor, Tensor]:
        """(ε_uncond, ε_cond), each (B,C,h,w) float32, from one UNet call on the doubled batch."""
        unet = self.model.unet
        doubled = torch.cat([noisy, noisy]).to(self.model.dtype)
        prediction = unet(doubled, torch.cat([timesteps, timesteps]), encoder_hidden_states=embeddings).sample
        # IF also predicts a variance in the extra channels; SDS needs only the noise.
        prediction = prediction[:, : unet.config.in_channels].float()
        alphas = self.alphas_cumprod[timesteps].repeat(2)
        prediction_type = self.model.scheduler.config.prediction_type
        eps = epsilon_from_prediction(prediction, torch.cat([noisy, noisy]), alphas, prediction_type)
        return eps.chunk(2)

    def sds_gradient(self, x0: Tensor, timesteps: Tensor, noise: Tensor, embeddings: Tensor) -> Tensor:
        """g = w(t)(ε̂ − ε), clipped and with non-finite entries zeroed: (B,C,h,w) float32."""
        noisy = self.model.scheduler.add_noise(x0.detach(), noise, timesteps)
        eps_uncond, eps_cond = self.predict_noise(noisy, timesteps, embeddings)
        eps_hat = classifier_free_guidance(eps_uncond, eps_cond, self.config.guidance_scale)
        weight = sds_weight(self.alphas_cumprod[timesteps], self.config.weighting).view(-1, 1, 1, 1)
        gradient = torch.nan_to_num(weight * (eps_hat - noise), nan=0.0, posinf=0.0, neginf=0.0)
        if self.config.grad_clip is not None:
            gradient = gradient.clamp(-self.config.grad_clip, self.config.grad_clip)
        return gradient

    def loss(self, renders: dict[str, Tensor], cameras: Cameras, step: int) -> GuidanceOutput:
        """SDS loss on renders["rgb"] (or renders["latent"] in rgb_as_latents mode), (B,H,W,C).

        With renders["guidance_mask"] (B,H,W,1) the gradient is scaled by the mask resized to
        the model's input (latents for SD): the denoiser still sees the whole picture, but
        pixels of the kept surface are not pulled (they are the freeze loss's).

        `cameras` (B views) picks the view-dependent prompts; None uses the plain prompt.
        The loss value is 0.5·‖g‖²/B; its gradient w.r.t. x0 is g/B. That gradient is taken back
        to the renders here, so the model input's graph (for SD the VAE encoder's activations at
        512²) is freed before the caller builds its next term.
        """
        leaves = {k: v.detach().requires_grad_() if v.requires_grad else v for k, v in renders.items()}
        x0 = self.model_input(leaves, cameras)
        batch = x0.shape[0]
        timesteps = self.sample_timesteps(batch, step)
        noise = torch.randn(x0.shape, generator=self.generator, device=self.device)
        gradient = self.sds_gradient(x0, timesteps, noise, self.text_embeddings(cameras, batch))
        if GUIDANCE_MASK in renders:
            gradient = gradient * _resize(renders[GUIDANCE_MASK].to(gradient), gradient.shape[-1])
        loss = sds_target_loss(x0, gradient)
        terms = {
            "sds": float(loss.detach()),
            "sds_grad_norm": float(gradient.norm()),
            "sds_timestep": float(timesteps.float().mean()),
        }
        return GuidanceOutput(loss=_carried_to_renders(loss, renders, leaves), terms=terms)


def _carried_to_renders(loss: Tensor, renders: dict[str, Tensor], leaves: dict[str, Tensor]) -> Tensor:
    """A scalar with `loss`'s value and, w.r.t. `renders`, its gradient, where `loss` was built
    from `leaves` (detached copies of the renders that need a gradient). The backward pass to
    the leaves runs now, which frees everything between them and `loss`."""
    names = [k for k, v in leaves.items() if v.requires_grad]
    if not names or not loss.requires_grad:
        return loss.detach()
    grads = torch.autograd.grad(loss, [leaves[k] for k in names], allow_unused=True)
    used = [(renders[k] * g).sum() for k, g in zip(names, grads) if g is not None]
    if not used:
        return loss.detach()
    surrogate = torch.stack(used).sum()
    return surrogate + (loss.detach() - surrogate.detach())


def normal_images(renders: dict[str, Tensor], cameras: Cameras, size: int) -> Tensor:
    """The shape prior's images: camera-space normals (x right, y up, z towards the eye; zero
    on the background) and opacity mapped to [−1, 1], (B,4,size,size) float32, from
    renders["normal"] (B,H,W,3) world-space and renders["opacity"] (B,H,W,1). Camera space makes
    the picture of a shape independent of where the orbit put the eye."""
    world_normals = _render(renders, "normal")
    normals = torch.einsum("bij,bhwj->bhwi", cameras.world_to_cam[:, :3, :3].to(world_normals), world_normals)
    images = torch.cat([normals, _render(renders, "opacity") * 2.0 - 1.0], dim=-1)
    return _resize(images.float(), size)


def _render(renders: dict[str, Tensor], key: str) -> Tensor:
    if key not in renders:
        raise InputError(f"SDS guidance needs a {key!r} render, got {sorted(renders)}")
    return renders[key]


def _resize(images: Tensor, size: int) -> Tensor:
    """(B,H,W,C) → (B,C,size,size), bilinear (area-weighted when shrinking)."""
    channels_first = images.permute(0, 3, 1, 2)
    if channels_first.shape[-2:] == (size, size):
        return channels_first
    shrinking = channels_first.shape[-1] > size
    return F.interpolate(
        channels_first, (size, size), mode="bilinear", align_corners=False, antialias=shrinking
    )

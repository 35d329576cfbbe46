"""Tiny randomly initialised diffusion models written as ordinary diffusers folders.

Real weights cannot be downloaded here, so the tests build models from config with
the component sizes of diffusers' own `get_dummy_components` tests, a tokenizer made
offline from a hand-written vocabulary, and save them with `save_pretrained(...,
safe_serialization=True)`. `SDSGuidance.from_pretrained` then loads them through exactly
the path it uses for real Stable Diffusion / DeepFloyd IF folders.
"""

from __future__ import annotations

import json
import string
from pathlib import Path

import torch

# Component sizes of diffusers' dummy-component tests: small enough for a CPU forward +
# backward in well under a second, large enough to exercise every code path.
BLOCK_CHANNELS = (32, 64)
TEXT_HIDDEN = 32
TEXT_INTERMEDIATE = 37
TEXT_LAYERS = 2
TEXT_HEADS = 4
T5_KEY_VALUE_DIM = 8
UNET_LAYERS_PER_BLOCK = 1
UNET_HEAD_DIM = 8
LATENT_CHANNELS = 4
RGB_CHANNELS = 3
PROMPT_TOKENS = 77  # CLIP's context length; IF also pads its T5 prompts to 77 tokens
# The tiny VAE downsamples by 2 (two blocks), so a 64² render gives 32² latents.
SD_SAMPLE_SIZE = 32
IF_SAMPLE_SIZE = 64  # DeepFloyd IF stage I works on 64² pixels
DEFAULT_SEED = 0

# Stable Diffusion's noise schedule (scaled-linear betas) and DeepFloyd IF's (cosine).
SD_SCHEDULER = dict(
    num_train_timesteps=1000,
    beta_start=0.00085,
    beta_end=0.012,
    beta_schedule="scaled_linear",
    clip_sample=False,
    set_alpha_to_one=False,
    steps_offset=1,
    prediction_type="epsilon",
)
IF_SCHEDULER = dict(
    num_train_timesteps=1000,
    beta_schedule="squaredcos_cap_v2",
    variance_type="learned_range",
    thresholding=True,
    dynamic_thresholding_ratio=0.95,
    sample_max_value=1.0,
    prediction_type="epsilon",
)

CLIP_START = "<|startoftext|>"
CLIP_END = "<|endoftext|>"
CLIP_WORD_END = "</w>"
# CLIP's BPE file starts with a version line; with no merges each character is a token.
CLIP_MERGES_HEADER = "#version: 0.2\n"
T5_WORD_START = "\u2581"  # sentencepiece's "▁" marks the start of a word
T5_SPECIALS = ("<pad>", "</s>", "<unk>")  # T5 reserves ids 0, 1, 2 for these
T5_PIECE_SCORE = -1.0


def _clip_vocab() -> dict[str, int]:
    """Single characters, each also in its end-of-word form, plus CLIP's two specials."""
    chars = string.ascii_lowercase + string.digits + ",.-'"
    tokens = [CLIP_START, CLIP_END] + list(chars) + [c + CLIP_WORD_END for c in chars]
    return {token: index for index, token in enumerate(tokens)}


def _t5_vocab() -> list[tuple[str, float]]:
    """A Unigram vocabulary of single characters, with and without the word-start marker."""
    chars = string.ascii_lowercase + string.digits + ",.-'"
    pieces = [(s, 0.0) for s in T5_SPECIALS] + [(T5_WORD_START, T5_PIECE_SCORE)]
    pieces += [(c, T5_PIECE_SCORE) for c in chars]
    pieces += [(T5_WORD_START + c, T5_PIECE_SCORE) for c in chars]
    return pieces


def _clip_tokenizer(scratch: Path):
    from transformers import CLIPTokenizer

    vocab_file = scratch / "vocab.json"
    merges_file = scratch / "merges.txt"
    vocab_file.write_text(json.dumps(_clip_vocab()))
    merges_file.write_text(CLIP_MERGES_HEADER)
    return CLIPTokenizer(
        vocab=str(vocab_file), merges=str(merges_file), model_max_length=PROMPT_TOKENS
    )


def _clip_text_encoder(tokenizer):
    from transformers import CLIPTextConfig, CLIPTextModel

    config = CLIPTextConfig(
        vocab_size=len(tokenizer),
        hidden_size=TEXT_HIDDEN,
        intermediate_size=TEXT_INTERMEDIATE,
        num_hidden_layers=TEXT_LAYERS,
        num_attention_heads=TEXT_HEADS,
        max_position_embeddings=PROMPT_TOKENS,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id,
    )
    return CLIPTextModel(config)


def _sd_unet():
    from diffusers import UNet2DConditionModel

    return UNet2DConditionModel(
        sample_size=SD_SAMPLE_SIZE,
        in_channels=LATENT_CHANNELS,
        out_channels=LATENT_CHANNELS,
        block_out_channels=BLOCK_CHANNELS,
        layers_per_block=UNET_LAYERS_PER_BLOCK,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        cross_attention_dim=TEXT_HIDDEN,
        attention_head_dim=UNET_HEAD_DIM,
    )


def _sd_vae():
    from diffusers import AutoencoderKL

    return AutoencoderKL(
        in_channels=RGB_CHANNELS,
        out_channels=RGB_CHANNELS,
        block_out_channels=BLOCK_CHANNELS,
        down_block_types=("DownEncoderBlock2D",) * len(BLOCK_CHANNELS),
        up_block_types=("UpDecoderBlock2D",) * len(BLOCK_CHANNELS),
        latent_channels=LATENT_CHANNELS,
        sample_size=SD_SAMPLE_SIZE * 2,
    )


def write_tiny_stable_diffusion(folder: str | Path, seed: int = DEFAULT_SEED) -> Path:
    """Write a randomly initialised, Stable-Diffusion-shaped diffusers folder.

    The folder holds `model_index.json` (`StableDiffusionPipeline`), `unet/`, `vae/`,
    `text_encoder/` (safetensors), `tokenizer/` (CLIP BPE) and `scheduler/` (DDIM with
    SD's scaled-linear betas). Renders are encoded at 64² into 4×32² latents. The weights
    depend only on `seed`; the global torch RNG is left as it was. Returns the folder.
    """
    from diffusers import DDIMScheduler, StableDiffusionPipeline

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        tokenizer = _clip_tokenizer(folder)
        pipeline = StableDiffusionPipeline(
            vae=_sd_vae(),
            text_encoder=_clip_text_encoder(tokenizer),
            tokenizer=tokenizer,
            unet=_sd_unet(),
            scheduler=DDIMScheduler(**SD_SCHEDULER),
            safety_checker=None,
            feature_extractor=None,
            requires_safety_checker=False,
        )
    pipeline.save_pretrained(folder, safe_serialization=True)
    # The scratch vocabulary was copied into tokenizer/ by save_pretrained.
    (folder / "vocab.json").unlink()
    (folder / "merges.txt").unlink()
    return folder


def _t5_tokenizer():
    from transformers import T5Tokenizer

    return T5Tokenizer(vocab=_t5_vocab(), extra_ids=0, model_max_length=PROMPT_TOKENS)


def _t5_text_encoder(tokenizer):
    from transformers import T5Config, T5EncoderModel

    config = T5Config(
        vocab_size=len(tokenizer),
        d_model=TEXT_HIDDEN,
        d_ff=TEXT_INTERMEDIATE,
        d_kv=T5_KEY_VALUE_DIM,
        num_layers=TEXT_LAYERS,
        num_heads=TEXT_HEADS,
        pad_token_id=tokenizer.pad_token_id,
        eos_token_id=tokenizer.eos_token_id,
    )
    return T5EncoderModel(config)


def _if_unet():
    from diffusers import UNet2DConditionModel

    # IF stage I: pixel-space UNet predicting noise and a learned variance (2×3 channels),
    # conditioned on projected T5 states through added key/value attention.
    return UNet2DConditionModel(
        sample_size=IF_SAMPLE_SIZE,
        in_channels=RGB_CHANNELS,
        out_channels=2 * RGB_CHANNELS,
        block_out_channels=BLOCK_CHANNELS,
        layers_per_block=UNET_LAYERS_PER_BLOCK,
        down_block_types=("ResnetDownsampleBlock2D", "SimpleCrossAttnDownBlock2D"),
        mid_block_type="UNetMidBlock2DSimpleCrossAttn",
        up_block_types=("SimpleCrossAttnUpBlock2D", "ResnetUpsampleBlock2D"),
        cross_attention_dim=TEXT_HIDDEN,
        encoder_hid_dim=TEXT_HIDDEN,
        attention_head_dim=UNET_HEAD_DIM,
        addition_embed_type="text",
        addition_embed_type_num_heads=2,
        cross_attention_norm="group_norm",
        resnet_time_scale_shift="scale_shift",
        act_fn="gelu",
    )


def write_tiny_deepfloyd_if(folder: str | Path, seed: int = DEFAULT_SEED) -> Path:
    """Write a randomly initialised, DeepFloyd-IF-stage-I-shaped diffusers folder.

    The folder holds `model_index.json` (`IFPipeline`), `unet/` (64² pixel space, 6 output
    channels), `text_encoder/` (a tiny T5 encoder, safetensors), `tokenizer/` (a Unigram T5
    tokenizer built offline from single-character pieces) and `scheduler/` (DDPM, cosine
    betas, learned-range variance). Returns the folder.
    """
    from diffusers import DDPMScheduler, IFPipeline

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        tokenizer = _t5_tokenizer()
        pipeline = IFPipeline(
            tokenizer=tokenizer,
            text_encoder=_t5_text_encoder(tokenizer),
            unet=_if_unet(),
            scheduler=DDPMScheduler(**IF_SCHEDULER),
            safety_checker=None,
            feature_extractor=None,
            watermarker=None,
            requires_safety_checker=False,
        )
    pipeline.save_pretrained(folder, safe_serialization=True)
    return folder

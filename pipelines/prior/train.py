"""Train the bundled shape prior: a small text-conditioned pixel-space diffusion model over the
images the SDS path feeds it (camera-space normals and opacity, `normal_images`), rendered here
from procedural shapes (pipelines/prior/shapes.py) with the project's renderer.

    python pipelines/prior/train.py --out magicclay/data/shape_prior

Seeded end to end: the same arguments give the same weights on the same machine and thread
count. docs/shape_prior.md records the run that made the bundled weights.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
import regions  # noqa: E402
import shapes  # noqa: E402

from magicclay.guidance.score_distillation import PROMPT_TOKENS, VIEW_NAMES, normal_images, view_indices  # noqa: E402
from magicclay.hybrid.config import EditConfig, RegionConfig, RenderConfig  # noqa: E402
from magicclay.hybrid.loop import camera_rig  # noqa: E402
from magicclay.hybrid.normalize import NORMALIZED_RADIUS  # noqa: E402
from magicclay.hybrid.region import frame_edit  # noqa: E402
from magicclay.mesh.surface import SurfaceMesh  # noqa: E402
from magicclay.render.camera import CameraRanges, sample_cameras  # noqa: E402
from magicclay.render.mesh_renderer import render_mesh  # noqa: E402
from magicclay.settings import SDSConfig  # noqa: E402

PIPELINE_CLASS = "MagicClayShapePrior"
IMAGE_SIZE = 32  # the model's sample size: renders are area-downsampled to it
RENDER_RESOLUTION = 64
CHANNELS = 4  # camera-space normal (3) and opacity
# The UNet: attention only at the 8² level (at 16² it doubled the step time on this CPU).
BLOCK_CHANNELS = (24, 48, 96)
DOWN_BLOCKS = ("DownBlock2D", "DownBlock2D", "CrossAttnDownBlock2D")
UP_BLOCKS = ("CrossAttnUpBlock2D", "UpBlock2D", "UpBlock2D")
NORM_GROUPS = 8
HEAD_DIM = 8
TEXT_WIDTH = 64
TEXT_LAYERS = 2
TEXT_HEADS = 4
TEXT_INTERMEDIATE = 128
SPECIAL_TOKENS = ("<pad>", "<unk>", ",")
# IF's cosine schedule: at SDS's timesteps (2-98% of the steps) a 32² image keeps some signal.
SCHEDULER = dict(num_train_timesteps=1000, beta_schedule="squaredcos_cap_v2", prediction_type="epsilon",
                 clip_sample=False)
# Share of captions replaced by the empty prompt, so the model also learns the unconditional
# score classifier-free guidance subtracts.
UNCONDITIONAL_FRACTION = 0.15
# Share of captions that get the view suffix the SDS path appends (", front view"): the model
# sees it often enough to ignore it.
VIEW_SUFFIX_FRACTION = 0.5
# Shapes fill 75-100% of the optimisation frame's radius, as an edited asset does.
SCALE_RANGE = (0.75, 1.0)
LEARNING_RATE = 1e-3
WARMUP_STEPS = 100
EMA_DECAY = 0.995
LOG_EVERY = 50
# The region scenes draw from their own stream, so adding them leaves the shapes as they were.
REGION_SEED_OFFSET = 1000


def render_dataset(count: int, views: int, seed: int) -> tuple[torch.Tensor, list[tuple[str, str | None]], torch.Tensor]:
    """(images (count·views, 4, 32², float16), (base, part) per image, view index per image)."""
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    images, labels, view_ids = [], [], []
    for _ in range(count):
        mesh, base, part = shapes.random_shape(rng)
        scale = NORMALIZED_RADIUS * rng.uniform(*SCALE_RANGE)
        vertices = torch.tensor(mesh.vertices * scale, dtype=torch.float32)
        faces = torch.tensor(mesh.faces, dtype=torch.long)
        cameras = sample_cameras(views, generator, CameraRanges())
        with torch.no_grad():
            renders = render_mesh(vertices, faces, cameras, RENDER_RESOLUTION)
            images.append(normal_images(renders, cameras, IMAGE_SIZE).half())
        labels += [(base, part)] * views
        view_ids.append(view_indices(cameras.elevation, cameras.azimuth, SDSConfig()))
    return torch.cat(images), labels, torch.cat(view_ids)


def render_region_dataset(count: int, views: int, seed: int) -> tuple[torch.Tensor, list[tuple[str, str | None]], torch.Tensor]:
    """As render_dataset, for region scenes (pipelines/prior/regions.py) framed and seen by the
    edit's own region framing and camera cone (magicclay.hybrid.region.frame_edit); their
    labels have no base (None)."""
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    images, labels, view_ids = [], [], []
    for _ in range(count):
        scene, carrier, inside, part = regions.random_region_scene(rng)
        before = SurfaceMesh(torch.tensor(carrier.vertices, dtype=torch.float32), torch.tensor(carrier.faces, dtype=torch.long),
                             torch.from_numpy(~inside))
        (scene_images,), cameras = region_views(before, [(scene.vertices, scene.faces)], views, generator)
        images.append(scene_images.half())
        labels += [(None, part)] * views
        view_ids.append(view_indices(cameras.elevation, cameras.azimuth, SDSConfig()))
    return torch.cat(images), labels, torch.cat(view_ids)


def region_frame(before: SurfaceMesh, views: int = 1):
    """(the settings, the frame) of a region-framed edit of `before`'s selection that draws `views` cameras a step."""
    config = EditConfig(region=RegionConfig(framing="region"), render=RenderConfig(batch=views))
    return config, frame_edit(before, config)


def region_views(before: SurfaceMesh, scenes, views: int, generator: torch.Generator):
    """([(views, 4, IMAGE_SIZE, IMAGE_SIZE) per scene], the cameras): each scene ((N, 3) points,
    (F, 3) triangles, in `before`'s coordinates) through one draw of the cameras a region-framed
    edit of `before`'s selection uses, in that edit's frame."""
    config, frame = region_frame(before, views)
    cameras = camera_rig(config, frame, "Y")(0, generator)
    return framed_views(frame, scenes, cameras), cameras


@torch.no_grad()
def framed_views(frame, scenes, cameras) -> list[torch.Tensor]:
    """[(views, 4, IMAGE_SIZE, IMAGE_SIZE) per scene]: each scene ((N, 3) points, (F, 3)
    triangles, input coordinates) through `cameras` in the edit frame `frame`."""
    images = []
    for points, triangles in scenes:
        vertices = frame.normalization.to_frame(torch.as_tensor(points, dtype=torch.float32))
        renders = render_mesh(vertices, torch.as_tensor(triangles, dtype=torch.long), cameras, RENDER_RESOLUTION)
        images.append(normal_images(renders, cameras, IMAGE_SIZE))
    return images


def build_tokenizer(words: list[str]):
    """A word-level tokenizer over the caption vocabulary (lower-cased, split at spaces and
    punctuation); words outside it read as <unk>."""
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {token: index for index, token in enumerate([*SPECIAL_TOKENS, *words])}
    core = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    core.normalizer = normalizers.Lowercase()
    core.pre_tokenizer = pre_tokenizers.Whitespace()
    return PreTrainedTokenizerFast(tokenizer_object=core, pad_token="<pad>", unk_token="<unk>",
                                   model_max_length=PROMPT_TOKENS)


def build_text_encoder(tokenizer):
    from transformers import CLIPTextConfig, CLIPTextModel

    config = CLIPTextConfig(vocab_size=len(tokenizer), hidden_size=TEXT_WIDTH, intermediate_size=TEXT_INTERMEDIATE,
                            num_hidden_layers=TEXT_LAYERS, num_attention_heads=TEXT_HEADS,
                            max_position_embeddings=PROMPT_TOKENS, pad_token_id=tokenizer.pad_token_id,
                            bos_token_id=None, eos_token_id=tokenizer.pad_token_id)
    return CLIPTextModel(config)


def build_unet():
    from diffusers import UNet2DConditionModel

    return UNet2DConditionModel(sample_size=IMAGE_SIZE, in_channels=CHANNELS, out_channels=CHANNELS,
                                block_out_channels=BLOCK_CHANNELS, layers_per_block=1, down_block_types=DOWN_BLOCKS,
                                up_block_types=UP_BLOCKS, cross_attention_dim=TEXT_WIDTH, attention_head_dim=HEAD_DIM,
                                norm_num_groups=NORM_GROUPS)


def sample_captions(labels, views: torch.Tensor, rng: np.random.Generator) -> list[str]:
    """A fresh caption per image per visit: a random form of its label, sometimes with the
    view suffix, sometimes empty."""
    captions = []
    for (base, part), view in zip(labels, views.tolist()):
        if rng.random() < UNCONDITIONAL_FRACTION:
            captions.append("")
            continue
        text = shapes.caption(base, part, rng) if base is not None else regions.caption(part, rng)
        if not text:
            captions.append(text)
            continue
        if rng.random() < VIEW_SUFFIX_FRACTION:
            text = f"{text}, {VIEW_NAMES[view]} view"
        captions.append(text)
    return captions


def _learning_rate(step: int, steps: int, peak: float) -> float:
    """Linear warm-up, then cosine decay to zero."""
    if step < WARMUP_STEPS:
        return peak * (step + 1) / WARMUP_STEPS
    return peak * 0.5 * (1.0 + math.cos(math.pi * (step - WARMUP_STEPS) / max(steps - WARMUP_STEPS, 1)))


def initial_models(tokenizer, init: Path | None):
    """(text encoder, UNet): fresh, or read from the prior folder `init` to train on."""
    if init is None:
        return build_text_encoder(tokenizer), build_unet()
    from diffusers import UNet2DConditionModel
    from transformers import CLIPTextModel

    return (CLIPTextModel.from_pretrained(init / "text_encoder", local_files_only=True),
            UNet2DConditionModel.from_pretrained(init / "unet", local_files_only=True))


def train(images, labels, views, steps: int, batch: int, seed: int, device: str, init: Path | None = None,
          learning_rate: float = LEARNING_RATE) -> tuple[dict, list[float]]:
    """The trained (EMA) models, tokenizer and scheduler, and the loss per step; from the prior
    folder `init` when given."""
    from diffusers import DDPMScheduler

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed + 1)
    tokenizer = build_tokenizer(shapes.vocabulary() + ["view", *VIEW_NAMES])
    text_encoder, unet = (module.to(device) for module in initial_models(tokenizer, init))
    scheduler = DDPMScheduler(**SCHEDULER)
    ema = {name: [p.detach().clone() for p in module.parameters()] for name, module in (("unet", unet), ("text", text_encoder))}
    parameters = [*unet.parameters(), *text_encoder.parameters()]
    optimizer = torch.optim.AdamW(parameters, lr=learning_rate, weight_decay=0.0)
    losses = []
    started = time.time()
    for step in range(steps):
        pick = torch.from_numpy(rng.integers(0, len(images), batch))
        x0 = images[pick].float().to(device)
        tokens = tokenizer(sample_captions([labels[i] for i in pick], views[pick], rng), padding="max_length",
                           max_length=PROMPT_TOKENS, truncation=True, return_tensors="pt")
        states = text_encoder(tokens.input_ids.to(device)).last_hidden_state
        timesteps = torch.randint(0, SCHEDULER["num_train_timesteps"], (batch,), device=device)
        noise = torch.randn_like(x0)
        prediction = unet(scheduler.add_noise(x0, noise, timesteps), timesteps, encoder_hidden_states=states).sample
        loss = F.mse_loss(prediction, noise)
        for group in optimizer.param_groups:
            group["lr"] = _learning_rate(step, steps, learning_rate)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            for name, module in (("unet", unet), ("text", text_encoder)):
                for average, parameter in zip(ema[name], module.parameters()):
                    average.lerp_(parameter, 1.0 - EMA_DECAY)
        losses.append(loss.item())
        if step % LOG_EVERY == 0 or step == steps - 1:
            elapsed = time.time() - started
            recent = float(np.mean(losses[-LOG_EVERY:]))
            eta = elapsed / (step + 1) * (steps - step - 1)
            print(f"step {step + 1}/{steps} loss {recent:.4f} {elapsed:.0f} s, eta {eta:.0f} s", flush=True)
    with torch.no_grad():
        for name, module in (("unet", unet), ("text", text_encoder)):
            for average, parameter in zip(ema[name], module.parameters()):
                parameter.copy_(average)
    return {"unet": unet.cpu(), "text_encoder": text_encoder.cpu(), "tokenizer": tokenizer, "scheduler": scheduler}, losses


def save_prior(folder: Path, parts: dict, record: dict) -> None:
    """A diffusers-format folder the SDS loader reads (`MagicClayShapePrior`), plus prior.json."""
    import diffusers
    import transformers

    folder.mkdir(parents=True, exist_ok=True)
    for name in ("unet", "text_encoder"):
        parts[name].save_pretrained(folder / name, safe_serialization=True)
    parts["tokenizer"].save_pretrained(folder / "tokenizer")
    parts["scheduler"].save_pretrained(folder / "scheduler")
    index = {"_class_name": PIPELINE_CLASS, "_diffusers_version": diffusers.__version__,
             "unet": ["diffusers", "UNet2DConditionModel"], "text_encoder": ["transformers", "CLIPTextModel"],
             "tokenizer": ["transformers", "PreTrainedTokenizerFast"], "scheduler": ["diffusers", "DDPMScheduler"]}
    (folder / "model_index.json").write_text(json.dumps(index, indent=2) + "\n")
    record = {**record, "transformers": transformers.__version__, "diffusers": diffusers.__version__}
    (folder / "prior.json").write_text(json.dumps(record, indent=2) + "\n")


def previous_record(init: Path | None) -> dict | None:
    """The record of the run a training goes on from (nested: each run keeps its own); exits
    when that run's vocabulary is not this script's."""
    if init is None:
        return None
    record = json.loads((init / "prior.json").read_text())
    if sorted(record["vocabulary"]) != shapes.vocabulary():
        raise SystemExit(f"{init}: its vocabulary is not this script's; train it from scratch")
    return record


def concepts() -> list[str]:
    """What the prior is taught, for the CLI's notice and the docs: bases and parts."""
    return [shapes.BASE_NOUNS[b] for b in shapes.BASES] + [shapes.PART_PHRASES[p][1][0] for p in shapes.PARTS]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="the prior's folder (overwritten)")
    parser.add_argument("--shapes", type=int, default=3000)
    parser.add_argument("--region-scenes", type=int, default=0, help="region scenes (pipelines/prior/regions.py) beside the shapes")
    parser.add_argument("--views", type=int, default=4, help="renders per shape")
    parser.add_argument("--init", type=Path, help="a prior folder to go on training (same vocabulary)")
    parser.add_argument("--lr", type=float, default=LEARNING_RATE, help="peak learning rate")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    previous = previous_record(args.init)  # before hours of work: a folder of another vocabulary stops here
    started = time.time()
    images, labels, views = render_dataset(args.shapes, args.views, args.seed)
    if args.region_scenes:
        more = render_region_dataset(args.region_scenes, args.views, args.seed + REGION_SEED_OFFSET)
        images, labels, views = torch.cat([images, more[0]]), labels + more[1], torch.cat([views, more[2]])
    rendered = time.time() - started
    print(f"rendered {len(images)} images of {args.shapes} shapes and {args.region_scenes} region scenes "
          f"in {rendered:.0f} s", flush=True)
    parts, losses = train(images, labels, views, args.steps, args.batch, args.seed, args.device, args.init, args.lr)
    record = {
        "concepts": concepts(), "vocabulary": shapes.vocabulary(), "shapes": args.shapes,
        "region_scenes": args.region_scenes, "views": args.views, "steps": args.steps, "batch": args.batch,
        "learning_rate": args.lr, "seed": args.seed, "device": args.device, "threads": args.threads,
        "init": previous,
        # Region scenes are seen region-framed: edits with this prior take that framing (shape_prior.trained_framing).
        **({"framing": "region"} if args.region_scenes else {}),
        "render_seconds": round(rendered, 1), "train_seconds": round(time.time() - started - rendered, 1),
        "machine": platform.processor() or platform.machine(), "torch": torch.__version__,
        "loss_first_100": float(np.mean(losses[:100])), "loss_last_100": float(np.mean(losses[-100:])),
        "image_size": IMAGE_SIZE, "render_resolution": RENDER_RESOLUTION,
    }
    save_prior(args.out, parts, record)
    (args.out / "losses.json").write_text(json.dumps([round(v, 5) for v in losses]) + "\n")
    print(f"wrote {args.out} ({record['train_seconds']:.0f} s of training)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Diffusers folders shaped like the published Stable Diffusion repositories, with random weights.

    python pipelines/sds_models/real_layouts.py [--cache DIR] [--only NAME ...]

For each model in LAYOUTS it writes `DIR/NAME/` as the hub's main branch serves it (the
published `configs/NAME/` files; unet, vae and text encoder weights as safetensors, plain and
the `fp16` variant), and `DIR/NAME-fp16/` holding only the variant files (hard links), as a
studio that mirrors just the half weights would. Weights are random (seeded per component), so
the folders load and run at real size and cost, and say nothing about images.

What differs from the hub, and why (pipelines/sds_models/README.md): the tokenizer's vocabulary
has the published size (49,408 ids, specials last) but synthetic merged tokens, since the real
vocab.json cannot be downloaded; no pickle (.bin) files and no safety checker weights, which
the loader never reads.

Folders are built once per machine into the cache (default ~/.cache/magicclay/real-layouts,
or $MAGICCLAY_SDS_LAYOUTS), never into the repository; a complete folder is skipped.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import torch

from magicclay.bench.sds import layouts_folder

CONFIGS = Path(__file__).parent / "configs"
# Where `magicclay-usd bench --only sds` looks for them.
DEFAULT_CACHE = layouts_folder()
# name -> the published repository its configs were read from
LAYOUTS = {
    "sd15": "runwayml/stable-diffusion-v1-5",
    "sd21-base": "stabilityai/stable-diffusion-2-1-base",
}
HALF_VARIANT = "fp16"
COMPLETE = ".complete"
WEIGHTED = ("unet", "vae", "text_encoder")
CLIP_VOCAB_SIZE = 49_408
CLIP_SPECIALS = ("<|startoftext|>", "<|endoftext|>")
CLIP_WORD_END = "</w>"
BPE_HEADER = "#version: 0.2\n"
SEED = 0


def build(name: str, cache: Path = DEFAULT_CACHE) -> tuple[Path, Path]:
    """(`cache/name`, `cache/name-fp16`), built unless already complete for these configs."""
    folder, half = cache / name, cache / f"{name}-{HALF_VARIANT}"
    stamp = _stamp(name)
    if all((f / COMPLETE).is_file() and (f / COMPLETE).read_text() == stamp for f in (folder, half)):
        return folder, half
    for path in (folder, half):
        shutil.rmtree(path, ignore_errors=True)
    source = CONFIGS / name
    shutil.copytree(source, folder)
    for offset, component in enumerate(WEIGHTED):
        _write_weights(folder / component, component, SEED + offset)
    _write_tokenizer(folder / "tokenizer")
    _half_only(folder, half)
    for path in (folder, half):
        (path / COMPLETE).write_text(stamp)
    return folder, half


def _stamp(name: str) -> str:
    """Changes when the configs or this builder change, so a stale cache is rebuilt."""
    digest = hashlib.sha256(Path(__file__).read_bytes())
    for path in sorted((CONFIGS / name).rglob("*.json")):
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _write_weights(folder: Path, component: str, seed: int) -> None:
    """Random weights of the published config, as `*.safetensors` and `*.fp16.safetensors`."""
    config = json.loads((folder / "config.json").read_text())
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        module = _module(component, config)
    module.save_pretrained(folder, safe_serialization=True)
    module.half().save_pretrained(folder, safe_serialization=True, variant=HALF_VARIANT)
    # save_pretrained rewrites config.json with its own keys; the published file is what a hub folder holds.
    (folder / "config.json").write_text(json.dumps(config, indent=2) + "\n")


def _module(component: str, config: dict):
    if component == "unet":
        from diffusers import UNet2DConditionModel

        return UNet2DConditionModel.from_config(config)
    if component == "vae":
        from diffusers import AutoencoderKL

        return AutoencoderKL.from_config(config)
    from transformers import CLIPTextConfig, CLIPTextModel

    return CLIPTextModel(CLIPTextConfig(**{k: v for k, v in config.items() if not k.startswith("_")}))


def _write_tokenizer(folder: Path) -> None:
    """vocab.json with CLIP's layout: the 256 byte symbols, the same with the end-of-word mark,
    placeholder merged tokens, and the two specials as the last ids; merges.txt with no merges,
    so every prompt tokenises to byte symbols."""
    from transformers.convert_slow_tokenizer import bytes_to_unicode

    symbols = list(bytes_to_unicode().values())
    tokens = symbols + [s + CLIP_WORD_END for s in symbols]
    fillers = CLIP_VOCAB_SIZE - len(tokens) - len(CLIP_SPECIALS)
    tokens += [f"<|merged-{i}|>" for i in range(fillers)] + list(CLIP_SPECIALS)
    (folder / "vocab.json").write_text(json.dumps({token: i for i, token in enumerate(tokens)}))
    (folder / "merges.txt").write_text(BPE_HEADER)


def _half_only(folder: Path, half: Path) -> None:
    """`half`: `folder` with only the fp16 variant weights, hard-linked (no second copy on disk)."""
    shutil.copytree(folder, half, copy_function=os.link,
                    ignore=lambda _, names: [n for n in names if n.endswith(".safetensors") and f".{HALF_VARIANT}." not in n])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--only", action="append", choices=sorted(LAYOUTS), help="build this layout only; repeatable")
    args = parser.parse_args(argv)
    for name in args.only or LAYOUTS:
        for path in build(name, args.cache):
            size = sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e9
            print(f"{path}  ({LAYOUTS[name]}, {size:.2f} GB counting hard links)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

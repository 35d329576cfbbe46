"""SDS benchmark for `magicclay-usd bench` (suite "sds"): what a prompt edit costs with real-size
diffusion models.

The models are random-weight folders of the published architectures, shaped as the hub serves
them (`pipelines/sds_models/real_layouts.py` builds them once per machine into
$MAGICCLAY_SDS_LAYOUTS, default ~/.cache/magicclay/real-layouts). For each folder found, one
`magicclay-usd edit --prompt` of the bundled Spot's head runs in its own process on one thread:
the draft preset at 64² renders, no warm-up, GUIDED_ITERATIONS guided iterations. Keys, per
layout NAME (sd15, sd15_fp16, sd21, sd21_fp16):

* sds_NAME_step_s: seconds of a guided iteration after the first, which is one SDS evaluation
  of each of the two terms (the SDF render's and the mesh-guided render's), each encoding the
  batch of two renders at the model's 512² through the VAE and running the UNet on four latents
  (classifier-free guidance); the rest of an iteration is well under a second;
* sds_NAME_peak_rss_gb: peak resident memory of the whole edit process (load, fit, loop, bake);
* sds_NAME_edit_s: wall time of that edit, model load included.

Quick mode runs only the first layout found.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from magicclay.errors import InputError

LAYOUTS_VARIABLE = "MAGICCLAY_SDS_LAYOUTS"
DEFAULT_LAYOUTS = Path.home() / ".cache" / "magicclay" / "real-layouts"
# report name -> folder name in the cache
FOLDERS = {"sd15": "sd15", "sd15_fp16": "sd15-fp16", "sd21": "sd21-base", "sd21_fp16": "sd21-base-fp16"}
PROMPT = "a cow with a horn on its head"
# Two: the first guided iteration is timed apart (it also allocates), the second is the figure.
GUIDED_ITERATIONS = 2


def layouts_folder() -> Path:
    return Path(os.environ.get(LAYOUTS_VARIABLE, DEFAULT_LAYOUTS))


def run_benchmarks(quick: bool, device: str) -> dict:
    found = {name: layouts_folder() / folder for name, folder in FOLDERS.items() if (layouts_folder() / folder).is_dir()}
    if not found:
        raise InputError(f"bench --only sds: no model folders in {layouts_folder()}; build them with "
                         "`python pipelines/sds_models/real_layouts.py` (or set MAGICCLAY_SDS_LAYOUTS)")
    if quick:
        found = dict(list(found.items())[:1])
    return time_layouts(found, GUIDED_ITERATIONS, device)


def time_layouts(folders: dict[str, Path], iterations: int, device: str) -> dict:
    """The suite's keys for each named model folder."""
    from magicclay.demo import build_demo_stage
    from magicclay.bench.region import timed_edit

    results: dict = {}
    with tempfile.TemporaryDirectory() as scratch:
        for name, folder in folders.items():
            out = Path(scratch) / name
            stage, prim, _ = build_demo_stage(out / "shot")
            settings = out / "sds.toml"
            settings.write_text(f"[schedule]\nwarmup_iterations = 0\niterations = {iterations}\n")
            report = out / "report.json"
            run = timed_edit([str(stage), "--prompt", PROMPT, "--model", str(folder), "--preset", "draft",
                              "--resolution", "64", "--config", str(settings), "--device", device,
                              "--no-quality-gate", "--json", str(report)], out / "losses.jsonl")
            written = json.loads(report.read_text())
            results.update({
                f"sds_{name}_step_s": run["iteration_s"],
                f"sds_{name}_peak_rss_gb": run["peak_rss_gb"],
                f"sds_{name}_edit_s": run["seconds"],
                f"sds_{name}_backbone": written["guidance_settings"]["low"]["backbone"],
                f"sds_{name}_dtype": written["guidance_settings"]["low"]["dtype"],
            })
    return results

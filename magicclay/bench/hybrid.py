"""Hybrid benchmark for `magicclay-usd bench` (suite "hybrid"): seconds per optimisation iteration on Spot.

The run uses the demo's CPU-sized field and sampling (magicclay.demo.DEMO_SETTINGS) with the
renders at 128² (64² in quick mode), reference guidance toward Spot-with-a-horn, and times
guided iterations after a short warm-up, with the kept faces textured as in `edit`; the SDF
and colour fits are excluded.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import torch

from magicclay.hybrid.config import apply_overrides
from magicclay.hybrid.events import FIT_PHASE, IterationEvent

FULL_RESOLUTION = 128
QUICK_RESOLUTION = 64
TIMED_ITERATIONS = 6
WARMUP_ITERATIONS = 2


def run_benchmarks(quick: bool, device: str) -> dict:
    import magicclay.usd  # noqa: F401  (schema registration before pxr use)
    from magicclay.editing import plan_and_guidance
    from magicclay.demo import DEMO_SETTINGS, build_demo_stage, write_target
    from magicclay.recipes import reference
    from magicclay.hybrid.config import build_config
    from magicclay.hybrid.loop import run
    from magicclay.usd.shading import read_textured_input

    resolution = QUICK_RESOLUTION if quick else FULL_RESOLUTION
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder)
        stage, prim, _ = build_demo_stage(out)
        target = write_target(out / "target.obj")
        config = build_config(None, 0, device, WARMUP_ITERATIONS + TIMED_ITERATIONS, resolution)
        config = apply_overrides(config, DEMO_SETTINGS)
        config = apply_overrides(config, {"schedule": {"warmup_iterations": WARMUP_ITERATIONS, "checkpoint_every": 0},
                                          "render": {"sdf_resolution": min(resolution, config.render.sdf_resolution)}})
        edit_input = read_textured_input(stage, prim)
        plan, guidance = plan_and_guidance(edit_input, reference(target), config, torch.device(device))
        stamps: list[float] = []

        def clock(event: IterationEvent) -> None:
            if event.phase == FIT_PHASE:
                return
            if device == "cuda":
                torch.cuda.synchronize()
            stamps.append(time.perf_counter())

        run(edit_input, guidance, config, [clock], texture=edit_input.texture, plan=plan)
    timed = stamps[WARMUP_ITERATIONS:]
    seconds = (timed[-1] - stamps[WARMUP_ITERATIONS - 1]) / len(timed)
    return {f"hybrid_iter_{resolution}_s": seconds, "hybrid_faces": len(edit_input.counts)}

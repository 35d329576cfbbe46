"""`magicclay-usd bench`: every subsystem contributes named timings to one JSON report.

Each entry in `SUITES` names a module exposing `run_benchmarks(quick: bool, device: str) -> dict`.
Speed targets live here, never in unit tests.
"""

from __future__ import annotations

import importlib
import platform

import torch

SUITES = {
    # Micro-benchmarks of one package's kernels live beside them (`<package>/bench.py`): they time
    # that package's own functions and change with them.
    "mesh": "magicclay.mesh.bench",
    "render": "magicclay.render.bench",
    "field": "magicclay.field.bench",
    # The suites that run whole edits live here: they reach across every stage.
    "hybrid": "magicclay.bench.hybrid",  # the whole optimisation on Spot
    "region": "magicclay.bench.region",  # a small selection on a large asset against the same on a small one
    "sds": "magicclay.bench.sds",  # prompt edits with real-size diffusion models
    "reach": "magicclay.bench.reach",  # how close a draft edit comes to a reference that moves a feature
    "demo": "magicclay.bench.demo",  # make demo's horn edit, on one thread and on two
}
# Suites that run only when named (`--only sds`): they need model folders built beforehand and
# take tens of minutes on a CPU.
OPT_IN = ("sds",)


def machine_info(device: str) -> dict:
    from magicclay.field.hashgrid import select_kernels

    name = torch.cuda.get_device_name(0) if device == "cuda" else platform.processor() or platform.machine()
    return {
        "device": device,
        "device_name": name,
        "cpu_threads": torch.get_num_threads(),
        "hashgrid_kernels": select_kernels(torch.device(device)).name,
        "torch_version": torch.__version__,
        "python_version": platform.python_version(),
    }


def run_all(quick: bool = False, device: str = "cpu", only: tuple[str, ...] = ()) -> dict:
    results = machine_info(device)
    for name, module_name in SUITES.items():
        if (only and name not in only) or (not only and name in OPT_IN):
            continue
        results.update(importlib.import_module(module_name).run_benchmarks(quick=quick, device=device))
    if "demo_edit_s" in results and "hybrid_iter_128_s" in results:
        # The demo edit in units of this machine's hybrid iteration: comparable across machines.
        results["demo_edit_per_iter_128"] = results["demo_edit_s"] / results["hybrid_iter_128_s"]
    return results

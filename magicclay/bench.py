"""`magicclay-usd bench`: every subsystem contributes named timings to one JSON report.

Each entry in `SUITES` is a module exposing `run_benchmarks(quick: bool, device: str) -> dict`.
Speed targets live here, never in unit tests.
"""

from __future__ import annotations

import importlib
import platform

import torch

SUITES = (
    "magicclay.mesh.bench",
    "magicclay.render.bench",
    "magicclay.field.bench",
    "magicclay.hybrid.bench",
)


def machine_info(device: str) -> dict:
    name = torch.cuda.get_device_name(0) if device == "cuda" else platform.processor() or platform.machine()
    return {
        "device": device,
        "device_name": name,
        "cpu_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "python_version": platform.python_version(),
    }


def run_all(quick: bool = False, device: str = "cpu", only: tuple[str, ...] = ()) -> dict:
    results = machine_info(device)
    for module_name in SUITES:
        short = module_name.split(".")[1]
        if only and short not in only:
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue
        results.update(module.run_benchmarks(quick=quick, device=device))
    return results

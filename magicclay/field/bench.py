"""Field and SDF-rendering benchmarks for `magicclay-usd bench`.

Scene: the default field configuration (16 levels, 2^19 table) with an analytic sphere as
its bias, seen by one camera; the mesh-guided render takes the exact ray/sphere hit depth
in place of a mesh render, so only SDF work is timed. Every timing is forward + loss +
backward (the loss includes an Eikonal term, so double backward through the grid is paid).

Memory: `*_saved_mb` and `mesh_guided_peak_mem_ratio` count the bytes of all tensors autograd
saves for backward (via `torch.autograd.graph.saved_tensors_hooks`, deduplicated by storage),
parameters excluded: the memory a training step holds at its peak between forward and
backward. It is exact and the same on cpu and cuda, unlike process RSS on CPU.
"""

from __future__ import annotations

import math
import statistics
import time

import torch
from torch import Tensor

from magicclay.field.hashgrid import HashGrid
from magicclay.field.sdf import FieldConfig, SDFField, SphereSDF
from magicclay.render.camera import orbit_cameras
from magicclay.render.volume import render_mesh_guided, render_volume

RESOLUTION = 128
VOLUME_SAMPLES = 64
SPHERE_RADIUS = 0.6
CAMERA_DISTANCE = 2.0
FOV_DEG = 40.0
BOUND_RADIUS = 1.0
HASHGRID_POINTS = 1 << 16
MEGABYTE = float(1 << 20)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _median_ms(step, device: str, repeats: int, warmup: bool) -> float:
    if warmup:
        step()
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        step()
        _sync(device)
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def saved_tensor_bytes(step) -> int:
    """Bytes of distinct storages autograd saves while running `step()` (which must not backward).

    Parameters saved by reference (leaves that require grad) exist anyway and are not counted.
    """
    storages: dict[tuple, int] = {}

    def pack(tensor: Tensor) -> Tensor:
        if tensor.is_leaf and tensor.requires_grad:
            return tensor
        storage = tensor.untyped_storage()
        storages[(storage.data_ptr(), tensor.device)] = storage.nbytes()
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        step()
    return sum(storages.values())


def _render_loss(images: dict[str, Tensor]) -> Tensor:
    eikonal = (images["sdf_gradient"].norm(dim=-1) - 1.0).square().mean()
    return images["rgb"].mean() + images["opacity"].mean() + images["normal"].mean() + eikonal


def _sphere_hit_depth(cameras) -> tuple[Tensor, Tensor]:
    origins, directions = cameras.rays(RESOLUTION, RESOLUTION)
    b = (origins * directions).sum(-1)
    disc = b.square() - (origins.square().sum(-1) - SPHERE_RADIUS**2)
    mask = disc > 0
    return torch.where(mask, -b - disc.clamp_min(0.0).sqrt(), 0.0), mask


def _render_benchmarks(device: str, repeats: int, quick: bool) -> dict:
    field = SDFField(FieldConfig(), bias=SphereSDF(SPHERE_RADIUS)).to(device)
    cameras = orbit_cameras(0.3, 0.5, CAMERA_DISTANCE, math.radians(FOV_DEG), device=device)
    depth, mask = _sphere_hit_depth(cameras)

    def guided() -> dict[str, Tensor]:
        return render_mesh_guided(field, cameras, depth, mask)

    def volume() -> dict[str, Tensor]:
        return render_volume(field, cameras, RESOLUTION, VOLUME_SAMPLES, bound_radius=BOUND_RADIUS)

    def pruned() -> dict[str, Tensor]:
        return render_volume(field, cameras, RESOLUTION, VOLUME_SAMPLES, bound_radius=BOUND_RADIUS,
                             prune_weight=1e-4)

    # (name, render, costly): quick runs skip the warm-up of costly cases only.
    cases = [("sdf_mesh_guided_128", guided, False), ("sdf_volume_64spp_128", volume, True)]
    if not quick:
        cases.append(("sdf_volume_pruned_64spp_128", pruned, True))
    results = {}
    for name, render, costly in cases:
        warmup = not (quick and costly)
        results[f"{name}_ms"] = _median_ms(lambda: _render_loss(render()).backward(), device, repeats, warmup)
        results[f"{name}_saved_mb"] = saved_tensor_bytes(lambda: _render_loss(render())) / MEGABYTE
        field.zero_grad(set_to_none=True)
    results["mesh_guided_speedup"] = results["sdf_volume_64spp_128_ms"] / results["sdf_mesh_guided_128_ms"]
    results["mesh_guided_peak_mem_ratio"] = (results["sdf_volume_64spp_128_saved_mb"]
                                             / results["sdf_mesh_guided_128_saved_mb"])
    return results


def _hashgrid_benchmarks(device: str, repeats: int, quick: bool) -> dict:
    generator = torch.Generator().manual_seed(0)
    points = (torch.rand(HASHGRID_POINTS, 3, generator=generator) * 4.0 - 2.0).to(device)
    results = {}
    for name, custom in (("custom", True), ("autograd", False)):
        grid = HashGrid(use_custom_backward=custom).to(device)

        def loss(grid: HashGrid = grid) -> Tensor:
            return grid(points).square().sum()

        results[f"hashgrid_{name}_64k_fwd_bwd_ms"] = _median_ms(lambda: loss().backward(), device, repeats, True)
        results[f"hashgrid_{name}_64k_saved_mb"] = saved_tensor_bytes(loss) / MEGABYTE
    return results


def run_benchmarks(quick: bool = False, device: str = "cpu") -> dict:
    """Field/volume timings (ms, median), saved-for-backward memory (MB) and their ratios.

    quick: one timed run per case, no warm-up of the 64 spp render and no pruned-volume case
    (the 64 spp render alone is ~1M field evaluations with double backward: tens of seconds
    on 2 CPU cores).
    """
    repeats = 1 if quick else 3
    return {**_hashgrid_benchmarks(device, repeats, quick), **_render_benchmarks(device, repeats, quick)}

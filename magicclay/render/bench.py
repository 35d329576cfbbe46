"""Render benchmarks for `magicclay-usd bench`: rasterize + interpolate + antialias.

Keys: `raster_100k_{R}_fwd_ms` and `raster_100k_{R}_fwd_bwd_ms` for R in (128, 512): one
view of a closed 100k-face torus filling most of the image (the setting of the design card's
rasterizer estimates: ~27 ms forward and backward at 128², ~140 ms at 512² on two cores),
median of a few runs; the backward pass starts from the vertices.
`quick` runs fewer repeats. Each key has a `_cpu_ms` twin: process CPU time, summed
over threads, which separates compute cost from waiting for cores on a shared machine.
"""

from __future__ import annotations

import math
import time

import torch

from magicclay.render.camera import orbit_cameras, to_clip
from magicclay.render.raster import antialias, antialias_topology, interpolate, rasterize

TORUS_RINGS, TORUS_SIDES = 250, 200  # 2 * 250 * 200 = 100k faces
MAJOR_RADIUS, MINOR_RADIUS = 1.0, 0.45
RESOLUTIONS = (128, 512)
WARMUP, REPEATS, QUICK_REPEATS = 1, 5, 2
CAMERA_DISTANCE, CAMERA_ELEVATION, CAMERA_FOV = 2.5, math.radians(35.0), math.radians(60.0)


def torus(rings: int, sides: int, device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed torus: (rings*sides, 3) float32 vertices, (2*rings*sides, 3) int64 faces (CCW out)."""
    i = torch.arange(rings, device=device)
    j = torch.arange(sides, device=device)
    theta = (i.float() * (2 * math.pi / rings))[:, None]
    phi = (j.float() * (2 * math.pi / sides))[None, :]
    radial = MAJOR_RADIUS + MINOR_RADIUS * torch.cos(phi)
    verts = torch.stack(torch.broadcast_tensors(radial * torch.cos(theta), MINOR_RADIUS * torch.sin(phi),
                                                radial * torch.sin(theta)), dim=-1).reshape(-1, 3)
    a = (i[:, None] * sides + j[None, :]).reshape(-1)
    b = (((i + 1) % rings)[:, None] * sides + j[None, :]).reshape(-1)
    c = (((i + 1) % rings)[:, None] * sides + ((j + 1) % sides)[None, :]).reshape(-1)
    d = (i[:, None] * sides + ((j + 1) % sides)[None, :]).reshape(-1)
    faces = torch.cat([torch.stack([a, c, b], -1), torch.stack([a, d, c], -1)])
    return verts, faces


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def _time_ms(fn, repeats: int, device: str) -> tuple[float, float]:
    """Median wall-clock and process-CPU milliseconds of `fn`. On a shared machine the CPU
    time (summed over threads) tells compute cost apart from waiting for cores."""
    for _ in range(WARMUP):
        fn()
    _sync(device)
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        _sync(device)
        wall.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.process_time() - start_cpu) * 1e3)
    middle = len(wall) // 2
    return float(sorted(wall)[middle]), float(sorted(cpu)[middle])


def run_benchmarks(quick: bool, device: str) -> dict:
    verts, faces = torus(TORUS_RINGS, TORUS_SIDES, device)
    cams = orbit_cameras(CAMERA_ELEVATION, 0.0, CAMERA_DISTANCE, CAMERA_FOV, device=device)
    topology = antialias_topology(faces)
    colors = (verts * 0.5 + 0.5).clamp(0.0, 1.0)
    repeats = QUICK_REPEATS if quick else REPEATS
    results = {"raster_faces": int(faces.shape[0])}
    for res in RESOLUTIONS:
        def forward():
            pos = to_clip(verts_param, cams)
            rast = rasterize(pos, faces, (res, res))
            image = interpolate(colors, rast, faces)
            return antialias(image, rast, pos, faces, topology)

        def forward_backward():
            forward().sum().backward()
            verts_param.grad = None

        verts_param = verts.clone().requires_grad_(True)
        with torch.no_grad():
            fwd_ms, fwd_cpu_ms = _time_ms(forward, repeats, device)
        fwd_bwd_ms, fwd_bwd_cpu_ms = _time_ms(forward_backward, repeats, device)
        results.update({
            f"raster_100k_{res}_fwd_ms": fwd_ms,
            f"raster_100k_{res}_fwd_bwd_ms": fwd_bwd_ms,
            f"raster_100k_{res}_fwd_cpu_ms": fwd_cpu_ms,
            f"raster_100k_{res}_fwd_bwd_cpu_ms": fwd_bwd_cpu_ms,
        })
    return results

"""Mesh benchmarks for `magicclay-usd bench`: one ROAR round on large sphere-like meshes, and a
subdivision cage's limit surface as the loop evaluates it every iteration.

The SDF is an analytic bumpy sphere, so the round has real work to do: the bumps make
faces score above the split threshold while the smooth parts stay put.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch
import trimesh

from magicclay.mesh.roar import RoarConfig, roar_round
from magicclay.mesh.subdivision import SparseStencil, SubdivisionRules, refine
from magicclay.mesh.surface import SurfaceMesh

# A UV sphere with `count` rings and segments has about 4 * count^2 faces.
FULL_SIZES = {"100k": 158, "400k": 316}
QUICK_SIZES = {"10k": 50, "40k": 100}
FULL_REPEATS = 3
QUICK_REPEATS = 1
SPHERE_RADIUS = 1.0
BUMP_AMPLITUDE = 0.02
BUMP_FREQUENCY = 30.0
# Quad spheres (6 n² quads) for the subdivision timings: about 100k and 10k polygons.
CAGE_SIZES = {"100k": 130}
QUICK_CAGE_SIZES = {"10k": 41}
SUBDIVISION_LEVELS = 2


def bumpy_sphere_sdf(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """|p| - R - A sin(kx) sin(ky) sin(kz) and its analytic gradient, points (N, 3)."""
    radius = points.norm(dim=-1, keepdim=True).clamp(min=torch.finfo(points.dtype).tiny)
    s = torch.sin(BUMP_FREQUENCY * points)
    c = torch.cos(BUMP_FREQUENCY * points)
    bump = s.prod(dim=-1)
    bump_grad = BUMP_FREQUENCY * torch.stack(
        (c[:, 0] * s[:, 1] * s[:, 2], s[:, 0] * c[:, 1] * s[:, 2], s[:, 0] * s[:, 1] * c[:, 2]), dim=-1
    )
    sdf = radius.squeeze(-1) - SPHERE_RADIUS - BUMP_AMPLITUDE * bump
    return sdf, points / radius - BUMP_AMPLITUDE * bump_grad


def sphere_mesh(count: int, device: str) -> SurfaceMesh:
    """UV sphere with about 4 count^2 faces, carrying a `source_index` column."""
    mesh = trimesh.creation.uv_sphere(radius=SPHERE_RADIUS, count=[count, count])
    vertices = torch.tensor(np.asarray(mesh.vertices), dtype=torch.float32, device=device)
    faces = torch.tensor(np.asarray(mesh.faces), dtype=torch.int64, device=device)
    num_vertices = vertices.shape[0]
    return SurfaceMesh(
        vertices=vertices,
        faces=faces,
        frozen=torch.zeros(num_vertices, dtype=torch.bool, device=device),
        vertex_attrs={"source_index": torch.arange(num_vertices, device=device)},
    )


def time_round(mesh: SurfaceMesh, device: str, repeats: int) -> tuple[float, dict]:
    """Median seconds of one ROAR round (after one warm-up round) and what it did."""
    config = RoarConfig()
    _, stats = roar_round(mesh, bumpy_sphere_sdf, config)
    seconds = []
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        _, stats = roar_round(mesh, bumpy_sphere_sdf, config)
        if device == "cuda":
            torch.cuda.synchronize()
        seconds.append(time.perf_counter() - start)
    ops = {"faces": stats.faces_before, "splits": stats.splits, "collapses": stats.collapses, "flips": stats.flips}
    return statistics.median(seconds), ops


def quad_cage(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points, counts, indices) of a cube whose faces are n × n quads, on the unit sphere."""
    grid = np.linspace(-1.0, 1.0, n + 1)
    u, v = np.meshgrid(grid, grid, indexing="ij")
    blocks, quads, offset = [], [], 0
    for axis in range(3):
        for sign in (1.0, -1.0):
            face = np.zeros((n + 1, n + 1, 3))
            face[..., axis], face[..., (axis + 1) % 3], face[..., (axis + 2) % 3] = sign, u * sign, v
            blocks.append(face.reshape(-1, 3))
            ids = offset + np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
            quads.append(np.stack([ids[:-1, :-1], ids[1:, :-1], ids[1:, 1:], ids[:-1, 1:]], axis=-1).reshape(-1, 4))
            offset += (n + 1) ** 2
    points, inverse = np.unique(np.round(np.concatenate(blocks), 9), axis=0, return_inverse=True)
    quads = inverse.ravel()[np.concatenate(quads)]
    return points / np.linalg.norm(points, axis=1, keepdims=True), np.full(len(quads), 4), quads.ravel()


def time_subdivision(n: int, device: str, repeats: int) -> tuple[float, float, int]:
    """(seconds to build the level-2 limit stencil, median seconds of the limit surface and its
    backward through the cage as an iteration evaluates them, polygons)."""
    points, counts, indices = quad_cage(n)
    start = time.perf_counter()
    refinement = refine(counts, indices, len(points), SubdivisionRules(), SUBDIVISION_LEVELS)
    stencil = SparseStencil.of(refinement.stencil, torch.float32, device)
    build = time.perf_counter() - start
    cage = torch.tensor(points, dtype=torch.float32, device=device)
    seconds = []
    for _ in range(repeats + 1):
        moved = cage.clone().requires_grad_(True)
        if device == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        stencil(moved).square().sum().backward()
        if device == "cuda":
            torch.cuda.synchronize()
        seconds.append(time.perf_counter() - start)
    return build, statistics.median(seconds[1:]), len(counts)


def run_benchmarks(quick: bool, device: str) -> dict:
    """Keys roar_round_<size>_s (seconds) and roar_round_<size>_ops (mesh size and operation
    counts); full mode uses 100k and 400k faces, quick mode 10k and 40k. subdiv_refine_<size>_s:
    a quad cage's level-2 limit surface and its backward, once per iteration of a cage edit;
    subdiv_stencil_<size>_s: building that stencil, once per edit (100k polygons, quick 10k)."""
    sizes, repeats = (QUICK_SIZES, QUICK_REPEATS) if quick else (FULL_SIZES, FULL_REPEATS)
    results = {}
    for label, count in sizes.items():
        seconds, ops = time_round(sphere_mesh(count, device), device, repeats)
        results[f"roar_round_{label}_s"] = seconds
        results[f"roar_round_{label}_ops"] = ops
    for label, n in (QUICK_CAGE_SIZES if quick else CAGE_SIZES).items():
        build, seconds, polygons = time_subdivision(n, device, repeats)
        results[f"subdiv_stencil_{label}_s"] = build
        results[f"subdiv_refine_{label}_s"] = seconds
        results[f"subdiv_refine_{label}_polygons"] = polygons
    return results

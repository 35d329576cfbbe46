"""The paper's noise-robustness experiment (supplementary): reconstruct Spot from 3×3 views whose
target renders carry Gaussian pixel noise of increasing σ, with a mesh alone, an SDF alone and
the hybrid (the reconstruction loss on both its SDF and mesh renderings, as in the paper; or,
`hybrid_sdf_guided`, on the SDF renderings only, as in the generative setting), and measure
the L2 re-projection error of the (hybrid's) mesh on held-out views.

    python pipelines/experiments/noise_robustness.py --out experiment-noise [--sigmas 0,1,3,5]

Writes results.json, table.md and error.png into --out. All methods start from the same
icosphere, see the same noisy targets (normal + opacity renders, noise fixed per view) and run
the same number of iterations; errors are against clean renders of Spot.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

from magicclay.field.fit import fit_sdf
from magicclay.guidance.target_renders import IMAGE_SUM, ReferenceGuidance
from magicclay.hybrid import losses
from magicclay.hybrid.config import EditConfig, apply_overrides
from magicclay.hybrid.loop import fit_config, run
from magicclay.hybrid.normalize import Normalization
from magicclay.mesh import SurfaceMesh
from magicclay.mesh.adjacency import build_adjacency
from magicclay.mesh.optim import MeshAdamConfig, adam_step, init_state
from magicclay.render.camera import Cameras, orbit_cameras
from magicclay.render.mesh_renderer import render_mesh
from magicclay.render.volume import render_volume
from magicclay.usd.assets import bundled_spot, load_obj

TRAIN_ELEVATIONS_DEG = (0.0, 30.0, 60.0)
TRAIN_AZIMUTHS_DEG = (0.0, 120.0, 240.0)
HELD_OUT_ELEVATIONS_DEG = (15.0, 45.0)
HELD_OUT_AZIMUTHS_DEG = (60.0, 180.0, 300.0)
CAMERA_DISTANCE = 2.0
CAMERA_FOV_DEG = 45.0
VIEWS_PER_STEP = 2
CHANNELS = ("normal", "opacity")
SPHERE_SUBDIVISIONS = 3
SPHERE_RADIUS = 0.5
LAPLACIAN_WEIGHT = 1.0
EIKONAL_WEIGHT = 0.1
# hybrid: the paper's setup for this experiment, the reconstruction loss on both the SDF and
# the mesh renderings; hybrid_sdf_guided: the generative setting, guidance on the SDF only.
METHODS = ("mesh", "sdf", "hybrid", "hybrid_sdf_guided")
CPU_SETTINGS = {
    "schedule": {"warmup_iterations": 0, "roar_every": 25, "checkpoint_every": 0, "lr_tail_iterations": 0},
    "sdf": {"levels": 12, "log2_table_size": 16, "fit_steps": 150, "fit_batch": 4096, "fit_pool": 1 << 15},
    "render": {"volume_samples": 32},
}


def grid_cameras(elevations, azimuths) -> Cameras:
    el, az = np.meshgrid(np.radians(elevations), np.radians(azimuths), indexing="ij")
    return orbit_cameras(
        elevation=torch.tensor(el.ravel(), dtype=torch.float32),
        azimuth=torch.tensor(az.ravel(), dtype=torch.float32),
        distance=CAMERA_DISTANCE,
        fov_y=math.radians(CAMERA_FOV_DEG),
    )


@dataclass
class SphereInput:
    """Duck-typed edit input: an icosphere, every vertex editable (reconstruction from scratch)."""

    vertices: torch.Tensor
    faces: torch.Tensor
    up_axis: str = "Y"

    def surface_mesh(self, device="cpu") -> SurfaceMesh:
        return SurfaceMesh(
            vertices=self.vertices.clone().to(device), faces=self.faces.to(device),
            frozen=torch.zeros(len(self.vertices), dtype=torch.bool, device=device),
            vertex_attrs={"source_index": torch.arange(len(self.vertices), device=device)},
            face_attrs={"source_triangle": torch.arange(len(self.faces), device=device)},
        )


def sphere_input() -> SphereInput:
    sphere = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=SPHERE_RADIUS)
    return SphereInput(torch.tensor(np.asarray(sphere.vertices), dtype=torch.float32), torch.tensor(np.asarray(sphere.faces)))


def spot_in_frame() -> tuple[torch.Tensor, torch.Tensor]:
    obj, _ = bundled_spot()
    points, faces, _ = load_obj(obj)
    vertices = torch.from_numpy(points)
    return Normalization.fit(vertices).to_frame(vertices), torch.from_numpy(faces)


def target_fn(vertices, faces):
    def render(cameras: Cameras, resolution: int) -> dict:
        return render_mesh(vertices, faces, cameras, resolution)

    return render


def view_batches(train: Cameras):
    """Two of the nine training views per step, drawn with the run's generator."""

    def pick(iteration: int, generator: torch.Generator) -> Cameras:
        index = torch.randperm(len(train), generator=generator)[:VIEWS_PER_STEP]
        return train[index]

    return pick


def image_error(renders: dict, clean: dict) -> float:
    return float(sum(((renders[k] - clean[k]) ** 2).mean() for k in CHANNELS) / len(CHANNELS))


def run_mesh_only(guidance, train, config: EditConfig) -> SurfaceMesh:
    mesh = init_state(sphere_input().surface_mesh())
    generator = torch.Generator().manual_seed(config.seed)
    pick = view_batches(train)
    for iteration in range(1, config.schedule.iterations + 1):
        cameras = pick(iteration, generator)
        vertices = mesh.vertices.detach().requires_grad_(True)
        renders = render_mesh(vertices, mesh.faces, cameras, config.render.mesh_resolution)
        edges = build_adjacency(mesh.faces, mesh.num_vertices).edges
        loss = guidance.loss(renders, cameras, iteration).loss + LAPLACIAN_WEIGHT * losses.laplacian(vertices, edges, ~mesh.frozen)
        loss.backward()
        mesh = adam_step(mesh, vertices.grad, iteration, MeshAdamConfig())
    return mesh


def run_sdf_only(guidance, train, config: EditConfig):
    start = sphere_input()
    generator = torch.Generator().manual_seed(config.seed)
    field = fit_sdf(start.vertices, start.faces, fit_config(config), generator)
    groups = field.param_groups(config.sdf_optim.grid_lr, config.sdf_optim.mlp_lr, config.sdf_optim.variance_lr)
    optimizer = torch.optim.Adam(groups, betas=config.sdf_optim.betas, eps=config.sdf_optim.eps)
    pick = view_batches(train)
    for iteration in range(1, config.schedule.iterations + 1):
        cameras = pick(iteration, generator)
        renders = render_volume(field, cameras, config.render.sdf_resolution, samples_per_ray=config.render.volume_samples,
                                bound_radius=config.render.volume_bound_radius, prune_weight=1e-4)
        loss = guidance.loss(renders, cameras, iteration).loss + EIKONAL_WEIGHT * losses.eikonal(renders["sdf_gradient"])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return field


def run_experiment(out: Path, sigmas: list[float], iterations: int, resolution: int, seed: int,
                   methods: tuple[str, ...] = METHODS) -> dict:
    spot_vertices, spot_faces = spot_in_frame()
    train = grid_cameras(TRAIN_ELEVATIONS_DEG, TRAIN_AZIMUTHS_DEG)
    held_out = grid_cameras(HELD_OUT_ELEVATIONS_DEG, HELD_OUT_AZIMUTHS_DEG)
    with torch.no_grad():
        clean = render_mesh(spot_vertices, spot_faces, held_out, resolution)
    config = apply_overrides(EditConfig(seed=seed, device="cpu"), CPU_SETTINGS)
    config = apply_overrides(config, {"schedule": {"iterations": iterations},
                                      "render": {"mesh_resolution": resolution, "sdf_resolution": resolution}})
    results = {"sigmas": sigmas, "iterations": iterations, "resolution": resolution, "seed": seed, "errors": {m: [] for m in methods}, "seconds": {m: [] for m in methods}}
    for sigma in sigmas:
        guidance = ReferenceGuidance(target_fn(spot_vertices, spot_faces), weights={k: 1.0 for k in CHANNELS},
                                     noise_sigma=sigma, seed=seed, reduction=IMAGE_SUM)
        for method in methods:
            started = time.monotonic()
            if method == "mesh":
                mesh = run_mesh_only(guidance, train, config)
                renders = render_mesh(mesh.vertices.detach(), mesh.faces, held_out, resolution)
            elif method == "sdf":
                field = run_sdf_only(guidance, train, config)
                renders = render_volume(field, held_out, resolution, samples_per_ray=config.render.volume_samples,
                                        bound_radius=config.render.volume_bound_radius)
            else:
                mesh_weight = 1.0 if method == "hybrid" else 0.0
                hybrid_config = apply_overrides(config, {"loss": {"guidance_mesh": mesh_weight}})
                result = run(sphere_input(), guidance, hybrid_config, camera_fn=view_batches(train))
                frame = Normalization.fit(sphere_input().vertices)
                renders = render_mesh(frame.to_frame(result.mesh.vertices), result.mesh.faces, held_out, resolution)
            results["errors"][method].append(image_error({k: v.detach() for k, v in renders.items()}, clean))
            results["seconds"][method].append(round(time.monotonic() - started, 1))
            print(f"sigma {sigma}: {method} error {results['errors'][method][-1]:.5f} ({results['seconds'][method][-1]} s)", flush=True)
    write_outputs(out, results)
    return results


def write_outputs(out: Path, results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    methods = list(results["errors"])
    header = "| σ | " + " | ".join(f"{m} error" for m in methods) + " |\n|---|" + "---|" * len(methods) + "\n"
    rows = "".join(
        f"| {sigma} | " + " | ".join(f"{results['errors'][m][i]:.5f}" for m in methods) + " |\n"
        for i, sigma in enumerate(results["sigmas"])
    )
    (out / "table.md").write_text(header + rows)
    figure, axis = plt.subplots(figsize=(5, 3.5))
    for method in methods:
        axis.plot(results["sigmas"], results["errors"][method], marker="o", label=method)
    axis.set_xlabel("pixel noise σ on the target renders")
    axis.set_ylabel("held-out L2 re-projection error")
    axis.legend()
    figure.tight_layout()
    figure.savefig(out / "error.png", dpi=110)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("experiment-noise"))
    parser.add_argument("--sigmas", default="0,0.1,0.3")
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--resolution", type=int, default=48)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--methods", default=",".join(METHODS))
    args = parser.parse_args()
    methods = tuple(args.methods.split(","))
    run_experiment(args.out, [float(s) for s in args.sigmas.split(",")], args.iterations, args.resolution, args.seed, methods)


if __name__ == "__main__":
    main()

"""Per-vertex Adam mesh step in the style of Continuous Remeshing, with remeshing-proof state.

The moments live in the mesh's vertex attribute table (float columns), so ROAR carries them
through every split, collapse and flip like any other attribute: a new vertex starts from
the blend of its parents' moments instead of from zero. Steps are scaled by each vertex's
local edge length, so a fine region moves by finer steps than a coarse one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from magicclay.mesh.adjacency import build_adjacency
from magicclay.mesh.geometry import vertex_edge_length
from magicclay.mesh.surface import SurfaceMesh

FIRST_MOMENT = "_adam_first_moment"
SECOND_MOMENT = "_adam_second_moment"
STATE_COLUMNS = (FIRST_MOMENT, SECOND_MOMENT)


@dataclass(frozen=True)
class MeshAdamConfig:
    """lr: step in units of the local edge length (paper: 0.1, 0.05 for the last 500 steps).
    betas: decay of the first and second moments (authors: 0.8, 0.8).
    eps: added to the root second moment; small next to any real gradient."""

    lr: float = 0.1
    betas: tuple[float, float] = (0.8, 0.8)
    eps: float = 1e-12


def init_state(mesh: SurfaceMesh) -> SurfaceMesh:
    """Mesh with zero moment columns added: first (V, 3), second (V, 1), vertices' dtype."""
    attrs = dict(mesh.vertex_attrs)
    attrs[FIRST_MOMENT] = torch.zeros_like(mesh.vertices)
    attrs[SECOND_MOMENT] = mesh.vertices.new_zeros(mesh.num_vertices, 1)
    return replace(mesh, vertex_attrs=attrs)


def strip_state(mesh: SurfaceMesh) -> SurfaceMesh:
    """Mesh without the optimizer columns (e.g. before writing USD)."""
    attrs = {name: column for name, column in mesh.vertex_attrs.items() if name not in STATE_COLUMNS}
    return replace(mesh, vertex_attrs=attrs)


def has_state(mesh: SurfaceMesh) -> bool:
    return all(name in mesh.vertex_attrs for name in STATE_COLUMNS)


def adam_step(mesh: SurfaceMesh, grad: torch.Tensor, step: int, config: MeshAdamConfig = MeshAdamConfig()) -> SurfaceMesh:
    """One Adam update of the editable vertices.

    mesh: `SurfaceMesh` (state columns are added when missing); grad: (V, 3) float loss
    gradient w.r.t. mesh.vertices; step: 1-based iteration count for bias correction.
    The second moment is one scalar per vertex (mean over x, y, z) so that a step keeps the
    gradient's direction. Frozen vertices keep their positions and moment rows bit for bit.
    Returns a new mesh; no autograd graph is kept.
    """
    if not has_state(mesh):
        mesh = init_state(mesh)
    beta1, beta2 = config.betas
    with torch.no_grad():
        grad = grad.to(mesh.vertices.dtype)
        first = mesh.vertex_attrs[FIRST_MOMENT]
        second = mesh.vertex_attrs[SECOND_MOMENT]
        new_first = beta1 * first + (1.0 - beta1) * grad
        new_second = beta2 * second + (1.0 - beta2) * grad.square().mean(dim=1, keepdim=True)
        corrected_first = new_first / (1.0 - beta1**step)
        corrected_second = new_second / (1.0 - beta2**step)
        edges = build_adjacency(mesh.faces, mesh.num_vertices).edges
        scale = config.lr * vertex_edge_length(mesh.vertices, edges)[:, None]
        update = scale * corrected_first / (corrected_second.sqrt() + config.eps)
        frozen = mesh.frozen[:, None]
        vertices = torch.where(frozen, mesh.vertices, mesh.vertices - update)
        attrs = dict(mesh.vertex_attrs)
        attrs[FIRST_MOMENT] = torch.where(frozen, first, new_first)
        attrs[SECOND_MOMENT] = torch.where(frozen, second, new_second)
    return replace(mesh, vertices=vertices, vertex_attrs=attrs)

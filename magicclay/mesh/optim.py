"""The mesh step: Laplacian-preconditioned uniform Adam ("large steps", Nicolet et al. 2021)
with the frozen vertices as a fixed boundary.

Gradients and updates pass through (I + λL)⁻¹ restricted to the editable vertices, where L is
the combinatorial Laplacian; frozen neighbours enter as Dirichlet data, so they never move and
the region stays attached to them smoothly. The preconditioner damps the high-frequency part of
a gradient by up to 1 / (1 + λ·12) while leaving smooth motion almost untouched: noisy
per-vertex gradients (pixel-sized render differences, a face too small to be seen) no longer
become spikes and folds. The second moment is normalised by its maximum (uniform Adam), since a
per-vertex normalisation would undo the smoothing.

The moments live in the mesh's vertex attribute table (float columns), so ROAR carries them
through every split, collapse and flip like any other attribute.

largesteps (the authors' package) builds its matrix on CUDA only and has no fixed boundary, so
the reduced system is built here and factorised with its solver, cholespy.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from cholespy import CholeskySolverF, MatrixType
from scipy.sparse import coo_matrix, diags, identity

from magicclay.mesh.adjacency import build_adjacency
from magicclay.mesh.surface import SurfaceMesh

FIRST_MOMENT = "_adam_first_moment"
SECOND_MOMENT = "_adam_second_moment"
STATE_COLUMNS = (FIRST_MOMENT, SECOND_MOMENT)


@dataclass(frozen=True)
class MeshAdamConfig:
    """lr: the largest step of a vertex per iteration, in the mesh's units.
    smoothing: λ of the preconditioner (I + λLᵏ); 0 is plain uniform Adam.
    order: k, 1 (Nicolet et al.) or 2 (bi-Laplacian: updates leave the frozen border smoothly).
    betas: decay of the first and second moments.
    eps: added to the root of the largest second moment."""

    lr: float = 1e-2
    smoothing: float = 5.0
    order: int = 1
    betas: tuple[float, float] = (0.9, 0.99)
    eps: float = 1e-12


class SmoothingSystem:
    """(I + λLᵏ) over the editable vertices of one topology, factorised once (k = `order`).

    faces (F, 3) int64 (the topology it belongs to); frozen (V,) bool; edges (E, 2) the graph of
    L, by default the faces' edges (a subdivision cage passes its polygons' edges, without the
    diagonals of their triangles). L is the combinatorial Laplacian of the whole mesh, so
    for k = 2 the frozen ring and the ring beyond it both hold the update at zero: it leaves the
    border with zero slope (no crease along the selection), where k = 1 only keeps it continuous.
    `solve(b)` takes (E, 3) rows in the order of `editable` (the editable vertex ids) and returns
    the system's inverse applied to b, on b's device.
    """

    def __init__(self, faces: torch.Tensor, frozen: torch.Tensor, smoothing: float, order: int = 1,
                 edges: torch.Tensor | None = None):
        self.faces = faces
        self.editable = torch.nonzero(~frozen).squeeze(1)
        num, total = self.editable.numel(), frozen.numel()
        edges = (build_adjacency(faces, total).edges if edges is None else edges).cpu().numpy()
        adjacency = coo_matrix((np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])),
                               shape=(total, total)).tocsr()
        laplacian = diags(np.asarray(adjacency.sum(axis=1)).ravel()) - adjacency
        columns = laplacian[:, self.editable.cpu().numpy()]
        power = columns[self.editable.cpu().numpy()] if order == 1 else (columns.T @ columns)
        system = (identity(num) + smoothing * power).tocoo()
        rows, cols, values = (torch.as_tensor(array, dtype=dtype, device=faces.device).contiguous()
                              for array, dtype in ((system.row, torch.int32), (system.col, torch.int32), (system.data, torch.float64)))
        self._solver = CholeskySolverF(num, rows, cols, values, MatrixType.COO) if num else None

    def solve(self, b: torch.Tensor) -> torch.Tensor:
        rhs = b.to(torch.float32).contiguous()
        out = torch.zeros_like(rhs)
        if self._solver is not None:
            self._solver.solve(rhs, out)
        return out.to(b.dtype)


def init_state(mesh: SurfaceMesh) -> SurfaceMesh:
    """Mesh with zero moment columns added: first and second (V, 3), vertices' dtype."""
    attrs = dict(mesh.vertex_attrs)
    attrs[FIRST_MOMENT] = torch.zeros_like(mesh.vertices)
    attrs[SECOND_MOMENT] = torch.zeros_like(mesh.vertices)
    return replace(mesh, vertex_attrs=attrs)


def strip_state(mesh: SurfaceMesh) -> SurfaceMesh:
    """Mesh without the optimizer columns (e.g. before writing USD)."""
    attrs = {name: column for name, column in mesh.vertex_attrs.items() if name not in STATE_COLUMNS}
    return replace(mesh, vertex_attrs=attrs)


def has_state(mesh: SurfaceMesh) -> bool:
    return all(name in mesh.vertex_attrs for name in STATE_COLUMNS)


def smoothing_system(mesh: SurfaceMesh, config: MeshAdamConfig) -> SmoothingSystem:
    return SmoothingSystem(mesh.faces, mesh.frozen, config.smoothing, config.order)


def adam_step(mesh: SurfaceMesh, grad: torch.Tensor, step: int, config: MeshAdamConfig = MeshAdamConfig(),
              system: SmoothingSystem | None = None) -> SurfaceMesh:
    """One preconditioned uniform-Adam update of the editable vertices.

    mesh: `SurfaceMesh` (state columns are added when missing); grad: (V, 3) float loss
    gradient w.r.t. mesh.vertices; step: 1-based iteration count for bias correction;
    system: `smoothing_system(mesh, config)` when the caller keeps one per topology.
    Frozen vertices keep their positions and moment rows bit for bit. Returns a new mesh; no
    autograd graph is kept.
    """
    if not has_state(mesh):
        mesh = init_state(mesh)
    system = smoothing_system(mesh, config) if system is None or system.faces is not mesh.faces else system
    beta1, beta2 = config.betas
    editable = system.editable
    with torch.no_grad():
        if not editable.numel():
            return mesh
        smooth_grad = system.solve(grad.to(mesh.vertices.dtype)[editable])
        first = beta1 * mesh.vertex_attrs[FIRST_MOMENT][editable] + (1.0 - beta1) * smooth_grad
        second = beta2 * mesh.vertex_attrs[SECOND_MOMENT][editable] + (1.0 - beta2) * smooth_grad.square()
        corrected_first = first / (1.0 - beta1**step)
        largest = (second.max() / (1.0 - beta2**step)).sqrt()
        update = system.solve(config.lr * corrected_first / (largest + config.eps))
        vertices = mesh.vertices.index_put((editable,), mesh.vertices[editable] - update)
        attrs = dict(mesh.vertex_attrs)
        attrs[FIRST_MOMENT] = attrs[FIRST_MOMENT].index_put((editable,), first)
        attrs[SECOND_MOMENT] = attrs[SECOND_MOMENT].index_put((editable,), second)
    return replace(mesh, vertices=vertices, vertex_attrs=attrs)

"""A subdivision surface's cage in the loop: the points the edit moves, and the limit surface the
loop renders as a sparse linear map of them.

The working mesh of a cage edit is the limit surface (or its crop), whose vertices are fixed
linear combinations of cage points (`magicclay.mesh.subdivision`). Each step renders
base + S · (cage − cage₀) over the editable cage points, so gradients reach the cage through
Sᵀ, the mesh step moves the cage (Laplacian-preconditioned on the cage's own polygon edges), and
surface vertices no editable point reaches keep the input's bits. The topology never changes: no
ROAR round, no flip clean-up; what comes back is the cage with its polygons as authored.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from magicclay.hybrid.normalize import Normalization
from magicclay.mesh.optim import MeshAdamConfig, SmoothingSystem, adam_step, init_state, strip_state
from magicclay.mesh.subdivision import SparseStencil, SubdivisionCage
from magicclay.mesh.surface import SurfaceMesh

SOURCE_INDEX = "source_index"


@dataclass
class CageState:
    """The cage during a run, in the edit's frame.

    mesh: the cage (vertices (N, 3), its frozen mask, the mesh step's moments in its attribute
    table); start (N, 3) its points at iteration 0; edges (E, 2) its polygon edges; editable (M,)
    its editable point ids; base (W, 3) the working mesh's vertices at iteration 0; matrix (W, M)
    stencil: the working rows of the cage's stencil over the editable points."""

    mesh: SurfaceMesh
    start: torch.Tensor
    edges: torch.Tensor
    editable: torch.Tensor
    base: torch.Tensor
    stencil: SparseStencil
    system: SmoothingSystem | None = None

    @classmethod
    def of(cls, cage: SubdivisionCage, working: SurfaceMesh, normalization: Normalization) -> "CageState":
        """The cage of `working` (the framed limit surface or its crop, whose SOURCE_INDEX column
        names its rows of `cage.stencil`), moved into the frame."""
        device = working.device
        mesh = replace(cage.mesh, vertices=normalization.to_frame(cage.mesh.vertices.to(device)))
        editable = torch.nonzero(~mesh.frozen).squeeze(1)
        rows = working.vertex_attrs[SOURCE_INDEX].cpu().numpy()
        block = cage.stencil[rows][:, editable.cpu().numpy()]
        return cls(init_state(mesh), mesh.vertices.clone(), torch.from_numpy(cage.edges).to(device), editable,
                   working.vertices.clone(), SparseStencil.of(block, working.vertices.dtype, device))

    def surface(self, vertices: torch.Tensor) -> torch.Tensor:
        """(W, 3) the working mesh's vertices for cage `vertices` (N, 3): rows no editable point
        reaches are the base's bits."""
        delta = vertices[self.editable] - self.start[self.editable]
        return self.base + self.stencil(delta)

    def step(self, grad: torch.Tensor, step: int, config: MeshAdamConfig) -> None:
        """One preconditioned Adam step of the editable cage points along the loss gradient (N, 3)."""
        if self.system is None:
            self.system = SmoothingSystem(self.mesh.faces, self.mesh.frozen, config.smoothing, config.order, self.edges)
        self.mesh = adam_step(self.mesh, grad, step, config, self.system)

    def finished(self, normalization: Normalization, original: SurfaceMesh) -> SurfaceMesh:
        """The cage in input coordinates without the optimiser's columns: frozen points, and
        editable ones that never moved, carry the input's bits (`original`, the input cage)."""
        local = normalization.to_local(self.mesh.vertices)
        kept = self.mesh.frozen | (self.mesh.vertices == self.start).all(dim=1)
        local[kept] = original.vertices.to(local)[kept]
        return strip_state(replace(self.mesh, vertices=local))


def limit_surface(cage: SubdivisionCage, edited: SurfaceMesh, surface: SurfaceMesh) -> SurfaceMesh:
    """The limit surface of the `edited` cage (input coordinates) as `surface` (the input's,
    whole) with its vertices moved: float64 sums over the moved points, added to the input's
    float32 vertices, so every vertex no moved point reaches keeps its bits."""
    moved = torch.nonzero((edited.vertices != cage.mesh.vertices.to(edited.vertices)).any(dim=1)).squeeze(1).cpu().numpy()
    delta = (edited.vertices.double() - cage.mesh.vertices.to(edited.vertices).double()).cpu().numpy()[moved]
    columns = cage.stencil[:, moved].tocsr()
    reached = torch.from_numpy(np.flatnonzero(np.diff(columns.indptr))).to(surface.device)
    vertices = surface.vertices.clone()
    vertices[reached] += torch.from_numpy(columns @ delta).to(vertices)[reached]
    return surface.with_vertices(vertices)

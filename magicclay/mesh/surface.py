"""`SurfaceMesh`: the explicit half of the hybrid, as flat tensors plus attribute tables."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch


@dataclass
class SurfaceMesh:
    """A triangle mesh with per-vertex and per-face attribute tables.

    vertices: (V, 3) float, faces: (F, 3) int64, counter-clockwise = outward.
    frozen: (V,) bool; frozen vertices never move and their attribute rows never change.
    vertex_attrs / face_attrs: named columns with leading dimension V / F.
      Floating columns are interpolated (barycentric average on split, survivor on collapse).
      Integer and bool columns are identities: new vertices get -1 (False), survivors keep theirs.
      Face columns are inherited from the parent face.
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    frozen: torch.Tensor
    vertex_attrs: dict[str, torch.Tensor] = field(default_factory=dict)
    face_attrs: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def device(self) -> torch.device:
        return self.vertices.device

    def with_vertices(self, vertices: torch.Tensor) -> "SurfaceMesh":
        return replace(self, vertices=vertices)

    def check_tables(self) -> None:
        """Raise ValueError when a table's length disagrees with the mesh."""
        if self.frozen.shape != (self.num_vertices,):
            raise ValueError(f"frozen mask has shape {tuple(self.frozen.shape)}, mesh has {self.num_vertices} vertices")
        for name, column in self.vertex_attrs.items():
            if column.shape[0] != self.num_vertices:
                raise ValueError(f"vertex attribute {name!r} has {column.shape[0]} rows, mesh has {self.num_vertices} vertices")
        for name, column in self.face_attrs.items():
            if column.shape[0] != self.num_faces:
                raise ValueError(f"face attribute {name!r} has {column.shape[0]} rows, mesh has {self.num_faces} faces")

    def fully_frozen_faces(self) -> torch.Tensor:
        """(F,) bool: faces whose three vertices are frozen; topology updates never touch them."""
        return self.frozen[self.faces].all(dim=1)


def frozen_from_selection(faces: torch.Tensor, selected: torch.Tensor, num_vertices: int) -> torch.Tensor:
    """(V,) bool frozen mask from an editable face selection.

    faces: (F, 3) int64; selected: (F,) bool, True on faces the user may edit. Every vertex
    touching an unselected face is frozen, so the unselected faces can never change.
    """
    frozen = torch.zeros(num_vertices, dtype=torch.bool, device=faces.device)
    frozen[faces[~selected].reshape(-1)] = True
    return frozen


def compact_faces(faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The vertex ids (U,) that `faces` (F, 3) use, ascending, and the faces renumbered into them."""
    used, compact = torch.unique(faces, return_inverse=True)
    return used, compact.reshape(faces.shape)


def sub_mesh(mesh: SurfaceMesh, keep: torch.Tensor) -> SurfaceMesh:
    """The faces `keep` (F,) of `mesh` with their vertices, compacted, attribute rows kept."""
    used, faces = compact_faces(mesh.faces[keep])
    return SurfaceMesh(
        vertices=mesh.vertices[used],
        faces=faces,
        frozen=mesh.frozen[used],
        vertex_attrs={k: v[used] for k, v in mesh.vertex_attrs.items()},
        face_attrs={k: v[keep] for k, v in mesh.face_attrs.items()},
    )

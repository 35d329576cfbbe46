"""Edge tables, valence, boundary flags and the uniform Laplacian, all in O(V + F) memory.

Every table is built from one `unique` over the 3F sorted face edges; nothing here
allocates a V x V or E x E structure.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

# Face corner k owns the edge from corner k to corner k + 1 (mod 3).
NEXT_CORNER = (1, 2, 0)
NO_FACE = -1
MAX_FACES_PER_MANIFOLD_EDGE = 2


@dataclass(frozen=True)
class MeshAdjacency:
    """Connectivity of a triangle mesh.

    edges: (E, 2) int64, each row sorted ascending, rows unique.
    face_edges: (F, 3) int64, face_edges[f, k] is the edge from faces[f, k] to faces[f, (k+1)%3].
    edge_faces: (E, 2) int64, the faces holding each edge; column 1 is -1 on boundary edges.
    edge_corner: (E, 2) int64, the corner k (0..2) of that face owning the edge; -1 where no face.
    boundary_edge: (E,) bool, edges in exactly one face.
    boundary_vertex: (V,) bool, vertices on a boundary edge.
    valence: (V,) int64, number of distinct edges at each vertex.
    """

    edges: torch.Tensor
    face_edges: torch.Tensor
    edge_faces: torch.Tensor
    edge_corner: torch.Tensor
    boundary_edge: torch.Tensor
    boundary_vertex: torch.Tensor
    valence: torch.Tensor

    @property
    def num_edges(self) -> int:
        return int(self.edges.shape[0])

    def opposite_vertices(self, faces: torch.Tensor) -> torch.Tensor:
        """(E, 2) int64: the vertex facing each edge in edge_faces[:, i]; -1 where no face."""
        corner = (self.edge_corner + 2) % 3
        face = self.edge_faces.clamp(min=0)
        opposite = faces[face, corner]
        return torch.where(self.edge_faces >= 0, opposite, torch.full_like(opposite, NO_FACE))


def half_edges(faces: torch.Tensor) -> torch.Tensor:
    """(F, 3, 2) int64: the directed edge (faces[f, k], faces[f, k+1]) of every corner."""
    return torch.stack((faces, faces[:, list(NEXT_CORNER)]), dim=-1)


def edge_keys(edges: torch.Tensor, num_vertices: int) -> torch.Tensor:
    """(...,) int64 key min * V + max of (..., 2) vertex pairs, equal for both directions."""
    low = torch.minimum(edges[..., 0], edges[..., 1])
    high = torch.maximum(edges[..., 0], edges[..., 1])
    return low * num_vertices + high


def build_adjacency(faces: torch.Tensor, num_vertices: int) -> MeshAdjacency:
    """Edge tables of a manifold triangle mesh (faces (F, 3) int64, any device).

    Raises ValueError on an edge shared by more than two faces.
    """
    device = faces.device
    num_faces = faces.shape[0]
    keys = edge_keys(half_edges(faces).reshape(-1, 2), num_vertices)
    unique_keys, inverse, counts = torch.unique(keys, return_inverse=True, return_counts=True)
    if counts.numel() and int(counts.max()) > MAX_FACES_PER_MANIFOLD_EDGE:
        raise ValueError("non-manifold mesh: an edge is shared by more than two faces")
    edges = torch.stack((unique_keys // num_vertices, unique_keys % num_vertices), dim=1)
    face_edges = inverse.reshape(num_faces, 3)

    # Group half-edges by edge: the first of each group goes to column 0, the second to column 1.
    order = torch.sort(inverse, stable=True).indices
    starts = torch.cumsum(counts, 0) - counts
    first = order[starts]
    second = order[(starts + 1).clamp(max=order.numel() - 1)]
    has_second = counts == MAX_FACES_PER_MANIFOLD_EDGE
    no_face = torch.full_like(first, NO_FACE)
    half_edge_ids = torch.stack((first, torch.where(has_second, second, no_face)), dim=1)
    edge_faces = torch.where(half_edge_ids >= 0, half_edge_ids // 3, half_edge_ids)
    edge_corner = torch.where(half_edge_ids >= 0, half_edge_ids % 3, half_edge_ids)

    boundary_edge = ~has_second
    boundary_vertex = torch.zeros(num_vertices, dtype=torch.bool, device=device)
    boundary_vertex[edges[boundary_edge].reshape(-1)] = True
    valence = torch.bincount(edges.reshape(-1), minlength=num_vertices)
    return MeshAdjacency(edges, face_edges, edge_faces, edge_corner, boundary_edge, boundary_vertex, valence)


def uniform_laplacian(vertices: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Umbrella operator: (V, C) mean of each vertex's neighbours minus the vertex.

    vertices: (V, C) float (positions or any per-vertex signal); edges: (E, 2) int64 unique
    undirected edges. Isolated vertices get 0. Differentiable in `vertices`.
    """
    num_vertices = vertices.shape[0]
    src = torch.cat((edges[:, 0], edges[:, 1]))
    dst = torch.cat((edges[:, 1], edges[:, 0]))
    neighbour_sum = torch.zeros_like(vertices).index_add(0, src, vertices[dst])
    degree = torch.bincount(src, minlength=num_vertices).to(vertices.dtype).clamp(min=1)
    mean = neighbour_sum / degree[:, None]
    isolated = torch.bincount(src, minlength=num_vertices) == 0
    return torch.where(isolated[:, None], torch.zeros_like(vertices), mean - vertices)


def ring_distance(edges: torch.Tensor, sources: torch.Tensor, rings: int) -> torch.Tensor:
    """(V,) int64 edge hops from the `sources` (V,) bool vertices along (E, 2) edges, capped at
    rings + 1 (farther vertices and vertices not connected to a source)."""
    hops = torch.where(sources, 0, rings + 1).to(torch.int64)
    for _ in range(rings):
        hops = hops.scatter_reduce(0, edges[:, 0], hops[edges[:, 1]] + 1, "amin")
        hops = hops.scatter_reduce(0, edges[:, 1], hops[edges[:, 0]] + 1, "amin")
    return hops

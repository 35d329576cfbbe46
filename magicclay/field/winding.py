"""Generalized winding numbers and unsigned point-to-mesh distance in torch, cpu and cuda.

Generalized winding numbers (Jacobson et al. 2013) give a robust inside/outside for open,
non-manifold or self-intersecting meshes: ≈1 inside, ≈0 outside, ≈0.5 on the plane of a
hole. Welded glTF meshes are ordinary triangle lists here and unwelded seams do not change
the sum, so both work without special handling.

A brute-force O(P·F) sum is far too slow on CPU (Spot, 20k points: ~1e8 point-triangle
pairs). Faces are grouped into spatially coherent clusters of about `cluster_size` faces (a
balanced kd-tree on the centroids); a point interacts with a cluster
- for winding numbers: exactly (solid angles of its faces) when it is within `beta` cluster
  radii of the cluster's centre, else through the cluster's dipole term (Barill et al. 2018,
  "Fast winding numbers", first order). `beta=math.inf` makes every pair exact.
- for distances: exactly whenever the cluster's bounding sphere could hold a point closer
  than an upper bound (the nearest cluster anchor vertex); the pruning is conservative, so
  the result is the exact distance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

FACES_PER_CLUSTER = 16
# Far-field threshold in cluster radii; the first neglected term is O(r/d) of the dipole term.
DEFAULT_BETA = 3.0
# Upper bound on (point, face) elements of one batch of temporaries (~tens of MB).
PAIR_BUDGET = 1 << 20
FOUR_PI = 4.0 * math.pi
# cdist without the |x|²-2x·y+|y|² expansion, whose cancellation would loosen the pruning bounds.
EXACT_CDIST = "donot_use_mm_for_euclid_dist"


@dataclass(frozen=True)
class FaceClusters:
    """Faces grouped into K clusters of G faces (the last one padded by repetition).

    triangles (K,G,3,3) corner positions; valid (K,G) bool (False on padding);
    centre (K,3) area-weighted centroid; radius (K,) bounding radius about the centre;
    area_normal (K,3) sum of face area vectors (the dipole moment); anchor (K,3) a mesh vertex.
    """

    triangles: Tensor
    valid: Tensor
    centre: Tensor
    radius: Tensor
    area_normal: Tensor
    anchor: Tensor


def _median_split_order(centroids: Tensor, levels: int) -> Tensor:
    """Order (N,) of the N centroids (N divisible by 2**levels) into 2**levels compact groups.

    A balanced kd-tree built level by level: every group is sorted along its own longest
    axis and halved, all groups of a level at once.
    """
    order = torch.arange(centroids.shape[0], device=centroids.device)
    for level in range(levels):
        grouped = centroids[order].reshape(1 << level, -1, 3)
        axis = (grouped.amax(1) - grouped.amin(1)).argmax(-1)
        key = grouped.gather(2, axis[:, None, None].expand(-1, grouped.shape[1], 1)).squeeze(-1)
        order = order.reshape(1 << level, -1).gather(1, key.argsort(1)).reshape(-1)
    return order


def cluster_faces(vertices: Tensor, faces: Tensor, cluster_size: int = FACES_PER_CLUSTER) -> FaceClusters:
    """Group faces (F,3) int of vertices (V,3) float into compact clusters of about cluster_size."""
    triangles = vertices[faces.long()]
    num_faces = faces.shape[0]
    levels = max(0, round(math.log2(max(num_faces / cluster_size, 1.0))))
    size = -(-num_faces // (1 << levels))
    slots = torch.arange(size << levels, device=vertices.device)
    # Padding repeats the last face: harmless for a min, masked out of sums.
    padded = slots.clamp_max(num_faces - 1)
    order = _median_split_order(triangles.mean(1)[padded], levels)
    members = padded[order].reshape(1 << levels, size)
    valid = (slots[order] < num_faces).reshape(1 << levels, size)
    clustered = triangles[members]
    area_vector = 0.5 * torch.linalg.cross(clustered[:, :, 1] - clustered[:, :, 0],
                                           clustered[:, :, 2] - clustered[:, :, 0], dim=-1)
    area_vector = area_vector * valid[..., None]
    area = area_vector.norm(dim=-1)
    # Clusters of zero area (all padding or degenerate) fall back to unweighted centroids.
    weight = torch.where(area.sum(1, keepdim=True) > 0, area, torch.ones_like(area))
    centre = (weight[..., None] * clustered.mean(2)).sum(1) / weight.sum(1, keepdim=True)
    radius = (clustered - centre[:, None, None]).norm(dim=-1).flatten(1).amax(1)
    return FaceClusters(clustered, valid, centre, radius, area_vector.sum(1), clustered[:, 0, 0])


def _pair_batches(near: Tensor, cluster_size: int):
    """Yield (point index, cluster index) batches of the True entries of near (P,K)."""
    point_index, cluster_index = near.nonzero(as_tuple=True)
    step = max(1, PAIR_BUDGET // cluster_size)
    yield from zip(point_index.split(step), cluster_index.split(step))


def _point_chunks(points: Tensor, num_clusters: int):
    step = max(1, PAIR_BUDGET // max(num_clusters, 1))
    for start in range(0, points.shape[0], step):
        yield start, points[start:start + step]


def _solid_angles(query: Tensor, triangles: Tensor) -> Tensor:
    """Signed solid angles (M,G) of triangles (M,G,3,3) seen from query (M,3) (Van Oosterom-Strackee)."""
    a, b, c = (triangles[:, :, corner] - query[:, None] for corner in range(3))
    la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
    det = (torch.linalg.cross(a, b, dim=-1) * c).sum(-1)
    denominator = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
    return 2.0 * torch.atan2(det, denominator)


def winding_number(points: Tensor, vertices: Tensor, faces: Tensor, beta: float = DEFAULT_BETA,
                   clusters: FaceClusters | None = None) -> Tensor:
    """Generalized winding number (P,) of points (P,3) w.r.t. the mesh vertices (V,3), faces (F,3).

    Faces wind counter-clockwise seen from outside (outward normals): ≈1 inside, ≈0 outside.
    `beta`: clusters farther than beta·radius use the dipole approximation (inf = exact sum).
    `clusters`: reuse `cluster_faces(vertices, faces)` across calls. Output dtype = points'.
    """
    clusters = clusters or cluster_faces(vertices.to(points.dtype), faces)
    total = points.new_zeros(points.shape[0])
    for start, query in _point_chunks(points, clusters.centre.shape[0]):
        offset = clusters.centre[None] - query[:, None]
        distance = offset.norm(dim=-1)
        near = distance <= beta * clusters.radius[None]
        dipole = (offset * clusters.area_normal[None]).sum(-1) / distance.clamp_min(torch.finfo(points.dtype).tiny) ** 3
        total[start:start + query.shape[0]] += torch.where(near, 0.0, dipole).sum(1)
        for point_index, cluster_index in _pair_batches(near, clusters.valid.shape[1]):
            angles = _solid_angles(query[point_index], clusters.triangles[cluster_index])
            angles = torch.where(clusters.valid[cluster_index], angles, 0.0).sum(1)
            total.index_add_(0, point_index + start, angles)
    return total / FOUR_PI


def _segment_distance_sq(relative: Tensor, edge: Tensor) -> Tensor:
    """Squared distance (M,G) from points at `relative` (M,G,3) to segments 0 + t·edge, t ∈ [0,1]."""
    length_sq = edge.square().sum(-1).clamp_min(torch.finfo(edge.dtype).tiny)
    t = ((relative * edge).sum(-1) / length_sq).clamp(0.0, 1.0)
    return (relative - t[..., None] * edge).square().sum(-1)


def _triangle_distance_sq(query: Tensor, triangles: Tensor) -> Tensor:
    """Squared distance (M,G) from query (M,3) to the triangles (M,G,3,3)."""
    corners = [triangles[:, :, corner] for corner in range(3)]
    edges = [corners[(i + 1) % 3] - corners[i] for i in range(3)]
    relative = [query[:, None] - corner for corner in corners]
    normal = torch.linalg.cross(edges[0], edges[1], dim=-1)
    normal_sq = normal.square().sum(-1)
    # The projection falls inside iff the point is on the inner side (n × e) of every edge.
    inside = normal_sq > 0
    for rel, edge in zip(relative, edges):
        inside = inside & ((rel * torch.linalg.cross(normal, edge, dim=-1)).sum(-1) >= 0)
    plane_sq = (relative[0] * normal).sum(-1).square() / normal_sq.clamp_min(torch.finfo(normal.dtype).tiny)
    edge_sq = torch.stack([_segment_distance_sq(rel, edge) for rel, edge in zip(relative, edges)]).amin(0)
    return torch.where(inside, plane_sq, edge_sq)


def unsigned_distance(points: Tensor, vertices: Tensor, faces: Tensor,
                      clusters: FaceClusters | None = None) -> Tensor:
    """Exact Euclidean distance (P,) from points (P,3) to the mesh vertices (V,3), faces (F,3)."""
    clusters = clusters or cluster_faces(vertices.to(points.dtype), faces)
    best_sq = points.new_empty(points.shape[0])
    for start, query in _point_chunks(points, clusters.centre.shape[0]):
        upper = torch.cdist(query, clusters.anchor, compute_mode=EXACT_CDIST).amin(1)
        lower = (torch.cdist(query, clusters.centre, compute_mode=EXACT_CDIST) - clusters.radius[None]).clamp_min(0.0)
        candidates = lower <= upper[:, None]
        chunk_best = upper.square()
        for point_index, cluster_index in _pair_batches(candidates, clusters.valid.shape[1]):
            pair_sq = _triangle_distance_sq(query[point_index], clusters.triangles[cluster_index]).amin(1)
            chunk_best.scatter_reduce_(0, point_index, pair_sq, reduce="amin")
        best_sq[start:start + query.shape[0]] = chunk_best
    return best_sq.sqrt()


def signed_distance(points: Tensor, vertices: Tensor, faces: Tensor, beta: float = DEFAULT_BETA) -> Tensor:
    """Signed distance (P,) to the mesh, negative where the winding number exceeds 1/2."""
    clusters = cluster_faces(vertices.to(points.dtype), faces)
    inside = winding_number(points, vertices, faces, beta, clusters) > 0.5
    distance = unsigned_distance(points, vertices, faces, clusters)
    return torch.where(inside, -distance, distance)

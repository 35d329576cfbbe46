"""ROAR: adaptive remeshing of a `SurfaceMesh` toward the zero set of an SDF.

One round (`roar_round`):
  1. supersample every face on a barycentric sub-grid and project the sub-points onto the
     SDF zero set (Newton steps p <- p - s(p) grad / |grad|^2);
  2. score each face by how folded its projected patch is: 1 - mean dot of the sub-triangle
     normals with the patch's mean normal, using only successfully projected points;
  3. collapse low-cost edges (area-normalised QSlim quadric cost, target = one endpoint)
     in batches of vertex-independent edges, vetoing collapses that break the link condition,
     flip or sliver a face, create a fully frozen face or an edge above the length limit;
     the vertices of faces that want a split stay;
  4. split, longest first, the longest edge of every high-scoring face still above the
     length floor, every sharp edge above it, and every edge above the length limit (2 faces
     -> 4 at the midpoint, optionally moved a bounded distance toward the zero set);
  5. flip edges that bring valences closer to 6 (4 on boundaries) across near-planar pairs;
  6. relax vertices tangentially so triangles even out.
`cleanup_flipped_faces` collapses away faces folded over by a mesh step; call it every step.

The authors split faces 1 -> 3 at their centroid projected onto the zero set. Measured on the
demo edit, that placement folds 12% of the region's edges past 60 degrees in the first round
(the mesh lags behind the SDF, so projected vertices stand up as tents) and 1 -> 3 children
are slivers; edge bisection at the midpoint, the length floor (no refinement below what the
renders resolve) and the relaxation keep the region clean (docs/architecture.md).

Frozen rules: frozen vertices never move and keep their attribute rows; a face with three
frozen vertices is never split, flipped or collapsed, and no operation creates a new one;
an edge collapses onto a frozen endpoint only, never between two frozen endpoints; a flip
needs both endpoints or one opposite vertex editable; an edge of a fully frozen face never
splits. Boundary edges never split, collapse or flip, and boundary vertices never move (a
collapse may only end on them).

Every selection is a batch of independent operations chosen by comparing unique priorities
over vertex neighbourhoods, so one round costs a handful of O(V + F) tensor passes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable


import torch

from magicclay.mesh.adjacency import MeshAdjacency, build_adjacency, edge_keys, ring_distance
from magicclay.mesh.attributes import blend_rows, concat_rows, select_rows
from magicclay.mesh.geometry import (NORMAL_EPS, face_area_normals, face_areas, face_normals, normalize, sliver_ratio,
                                     triangle_corners, vertex_normals)
from magicclay.mesh.surface import SurfaceMesh

SdfFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]

# Floor of |grad|^2 in a Newton step: a vanishing gradient throws its point far away, where
# the distance test rejects it.
MIN_GRADIENT_SQ = 1e-12
# Floor of the QSlim normaliser (area x length^2) on degenerate edges.
MIN_COST_NORM = 1e-20
# Valence an interior / boundary vertex has in a regular triangulation.
INTERIOR_TARGET_VALENCE = 6
BOUNDARY_TARGET_VALENCE = 4
# Below these valences the opposite vertex of a collapsed edge would lose its last fan.
MIN_INTERIOR_OPPOSITE_VALENCE = 4
MIN_BOUNDARY_OPPOSITE_VALENCE = 3
# Both opposite vertices of an interior edge are its only common neighbours (link condition).
LINK_COMMON_NEIGHBOURS = 2
# An interior flip endpoint keeps at least three edges.
MIN_INTERIOR_FLIP_VALENCE = 4
UNSELECTED = torch.iinfo(torch.int64).max
# Luby-style sweeps of independent-set selection; each sweep is O(V + E) and a handful
# already reach a maximal set on meshes.
MAX_SELECTION_SWEEPS = 8
# The vertex column that carries a held round's own frozen mask (`roar_round`'s `hold`).
FROZEN_COLUMN = "_roar_frozen"


@dataclass(frozen=True)
class RoarConfig:
    """Parameters of one ROAR round; scores and costs are dimensionless.

    subdivisions: sub-grid resolution R; a face becomes R^2 sub-triangles on
        (R + 1)(R + 2) / 2 sub-points.
    projection_steps: Newton steps projecting sub-points onto the zero set.
    projection_tolerance: a projected point succeeds when |sdf| <= this x the face's mean
        edge length ...
    max_projection_distance: ... and it moved at most this x the face's mean edge length.
    min_valid_fraction: faces with fewer valid sub-triangles than this fraction score 0
        (too little of the patch was found to judge its curvature).
    split_threshold: faces scoring above it have their longest edge split (a face of a
        smooth surface with edges a sixth of its radius of curvature scores about 0.015: 0.05
        refines detail, not the curvature of a round head) ...
    seam_split_rings: ... unless a vertex of the face is this few rings from a frozen vertex ...
    split_dihedral_deg: edges whose faces meet at more than this split while above the floor.
    min_edge_length: ... while that edge is longer than this (the optimisation loop sets it
        to `min_edge_pixels` times the mesh render's pixel footprint: finer detail is not seen).
    max_edge_length: edges longer than this split whatever their score, and no collapse
        creates one (the loop sets it to `max_edge_growth` times the region's median edge).
    split_max_offset: a split vertex moves from the edge midpoint toward the zero set by at
        most this x the edge length (0: it stays on the mesh and the mesh step carries it; an
        SDF that is off by its fit error near the selection border otherwise leaves bumps
        there, 20-28 degree ridges on the demo edit) ...
    max_split_tilt_deg: ... and only when no child face tilts more than this from its parent.
    collapse_threshold: edges whose QSlim cost (mean squared sine between the edge and the
        planes around it) is below it may collapse ...
    collapse_max_face_score: ... when both faces at the edge also score below this, so a
        collapse never undoes a split of the same round.
    max_faces: face budget; None means the current face count plus `extra_faces`
        (use `RoarConfig.for_input` to pin it to the input mesh for a whole run).
    extra_faces: faces allowed above the input count (the authors use 5000).
    max_splits: most edges split in one round (each adds two faces).
    max_sliver_ratio: circumradius / (2 inradius) above which a collapse or flip is refused.
    min_normal_dot: a collapse or flip must keep every changed face within this cosine of
        its old normal (0.2 is about 78 degrees).
    max_flip_dihedral_deg: a flip needs its two faces within this angle of each other (a flip
        across a crease would carve a zigzag into it).
    relax_iterations / relax_weight: tangential relaxation steps at the end of a round and
        the fraction of the way to the one-ring centroid each moves.
    collapse_passes / split_passes / flip_passes: independent batches per round.
    still_pixels / still_rings / still_min_edge: the editing loop holds out of a round
        (`roar_round`'s `hold`) every input vertex that is within `still_length` of where it
        started (the loop sets it to `still_pixels` of the mesh render's pixel footprint) and
        more than `still_rings` rings from one that is not or that the edit added: a round then
        remeshes what the edit moved, and a coarse input the edit left alone keeps its faces (a
        smooth SDF would otherwise round off its facets). The loop does so only on a coarse
        input, whose editable region's median edge is `still_min_edge` or more in the
        optimisation frame (the shape fits a sphere of radius 0.7; the demo's head has 0.031,
        RiggedSimple's cylinder 0.68): on a finer one, holds and the input's own Laplacian as
        the Laplacian term's target creased the demo's long runs.
    """

    subdivisions: int = 3
    projection_steps: int = 3
    projection_tolerance: float = 0.05
    max_projection_distance: float = 1.0
    min_valid_fraction: float = 0.5
    split_threshold: float = 0.05
    seam_split_rings: int = 2
    split_dihedral_deg: float = 40.0
    min_edge_length: float = 0.0
    max_edge_length: float = math.inf
    min_edge_pixels: float = 1.0
    max_edge_growth: float = 1.5
    split_max_offset: float = 0.0
    max_split_tilt_deg: float = 20.0
    collapse_threshold: float = 0.002
    collapse_max_face_score: float = 0.0025
    max_faces: int | None = None
    extra_faces: int = 5000
    max_splits: int = 4000
    max_sliver_ratio: float = 5.0
    min_normal_dot: float = 0.2
    max_flip_dihedral_deg: float = 20.0
    relax_iterations: int = 3
    relax_weight: float = 0.5
    collapse_passes: int = 1
    split_passes: int = 3
    flip_passes: int = 1
    still_pixels: float = 0.5
    still_length: float = 0.0
    still_rings: int = 3
    still_min_edge: float = 0.1

    @classmethod
    def for_input(cls, num_input_faces: int, **overrides) -> "RoarConfig":
        """Config whose face budget is the input face count plus `extra_faces`."""
        config = cls(**overrides)
        return replace(config, max_faces=num_input_faces + config.extra_faces)

    def face_budget(self, num_faces: int) -> int:
        return self.max_faces if self.max_faces is not None else num_faces + self.extra_faces


@dataclass(frozen=True)
class RoarStats:
    """What one round did. Scores are of the input faces."""

    faces_before: int
    faces_after: int
    splits: int
    collapses: int
    flips: int
    max_score: float
    mean_score: float
    projected_fraction: float


# --------------------------------------------------------------------------- scoring


def subgrid(resolution: int, device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Barycentric sub-grid of a triangle.

    Returns weights (P, 3) float with P = (R+1)(R+2)/2 (weights of corners 0, 1, 2) and
    sub-triangles (R^2, 3) int64 into the P points, oriented like the parent face.
    """
    i, j = torch.meshgrid(torch.arange(resolution + 1), torch.arange(resolution + 1), indexing="ij")
    inside = (i + j) <= resolution
    i, j = i[inside], j[inside]
    weights = torch.stack((resolution - i - j, i, j), dim=1).to(dtype) / resolution
    lookup = torch.full((resolution + 2, resolution + 2), -1, dtype=torch.int64)
    lookup[i, j] = torch.arange(i.numel())
    up = (i + j) < resolution
    down = (i + j) < resolution - 1
    iu, ju, idn, jdn = i[up], j[up], i[down], j[down]
    upward = torch.stack((lookup[iu, ju], lookup[iu + 1, ju], lookup[iu, ju + 1]), dim=1)
    downward = torch.stack((lookup[idn + 1, jdn], lookup[idn + 1, jdn + 1], lookup[idn, jdn + 1]), dim=1)
    return weights.to(device), torch.cat((upward, downward)).to(device)


def project_to_zero_set(points: torch.Tensor, sdf_fn: SdfFn, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Newton-project (N, 3) points onto the zero set of `sdf_fn`.

    Returns the projected points (N, 3) and the SDF at them (N,). A vanishing gradient
    sends its point far away and a non-finite value gives sdf = inf, so the distance and
    tolerance tests of `projection_succeeded` reject both without extra masking here.
    """
    for _ in range(steps):
        sdf, grad = sdf_fn(points)
        step = sdf / grad.square().sum(dim=-1).clamp(min=MIN_GRADIENT_SQ)
        points = points - step[:, None] * grad
    sdf, _ = sdf_fn(points)
    finite = torch.isfinite(sdf) & torch.isfinite(points).all(dim=-1)
    return points, torch.where(finite, sdf, torch.full_like(sdf, float("inf")))


def face_edge_lengths(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(F, 3) float length of every face's edges, edge k from corner k to corner k + 1."""
    p0, p1, p2 = triangle_corners(vertices, faces)
    return torch.stack(((p1 - p0).norm(dim=-1), (p2 - p1).norm(dim=-1), (p0 - p2).norm(dim=-1)), dim=1)


def face_edge_length(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(F,) float mean edge length of every face."""
    return face_edge_lengths(vertices, faces).mean(dim=1)


def projection_succeeded(
    start: torch.Tensor, end: torch.Tensor, sdf: torch.Tensor, scale: torch.Tensor, config: RoarConfig
) -> torch.Tensor:
    """(...,) bool: the point reached the zero set without jumping to another part of it.

    start, end: (..., 3) float; sdf: (...,) float at `end`; scale: (...,) float length unit.
    """
    on_surface = sdf.abs() <= config.projection_tolerance * scale
    nearby = (end - start).norm(dim=-1) <= config.max_projection_distance * scale
    return on_surface & nearby


def shared_point_ids(faces: torch.Tensor, adj: MeshAdjacency, num_vertices: int, resolution: int) -> tuple[torch.Tensor, int]:
    """Global ids (F, P) int64 of every face's sub-grid points, and the id count.

    Points on a mesh vertex or edge get one id shared by every face around it (so the SDF
    is evaluated once per point, not once per face): vertices keep their index, the R - 1
    inner points of edge e get V + e (R - 1) + step (counted from edges[e, 0]), and the
    interior points of face f follow after all edge points.
    """
    weights, _ = subgrid(resolution, faces.device, torch.float64)
    steps = torch.round(weights * resolution).to(torch.int64)
    num_faces, num_edges = faces.shape[0], adj.num_edges
    ids = torch.empty((num_faces, steps.shape[0]), dtype=torch.int64, device=faces.device)
    for k in range(3):
        nxt, opposite = (k + 1) % 3, (k + 2) % 3
        ids[:, steps[:, k] == resolution] = faces[:, k : k + 1]
        on_edge = (steps[:, opposite] == 0) & (steps[:, k] > 0) & (steps[:, nxt] > 0)
        from_corner = steps[on_edge, nxt][None, :]
        edge = adj.face_edges[:, k]
        forward = (faces[:, k] == adj.edges[edge, 0])[:, None]
        along = torch.where(forward, from_corner, resolution - from_corner)
        ids[:, on_edge] = num_vertices + edge[:, None] * (resolution - 1) + along - 1
    interior = (steps > 0).all(dim=1)
    per_face = int(interior.sum())
    first_interior = num_vertices + num_edges * (resolution - 1)
    face_index = torch.arange(num_faces, device=faces.device)[:, None]
    ids[:, interior] = first_interior + face_index * per_face + torch.arange(per_face, device=faces.device)[None, :]
    return ids, first_interior + num_faces * per_face


def project_subpoints(
    vertices: torch.Tensor, faces: torch.Tensor, sdf_fn: SdfFn, config: RoarConfig, adj: MeshAdjacency | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project every face's sub-grid onto the zero set, each shared point once.

    adj: the mesh's adjacency when already built. Returns projected points (F, P, 3) float
    and success flags (F, P) bool.
    """
    weights, _ = subgrid(config.subdivisions, vertices.device, vertices.dtype)
    adj = build_adjacency(faces, vertices.shape[0]) if adj is None else adj
    ids, num_ids = shared_point_ids(faces, adj, vertices.shape[0], config.subdivisions)
    start = torch.einsum("pk,fkc->fpc", weights, vertices[faces]).reshape(-1, 3)
    flat_ids = ids.reshape(-1)
    # One representative (the first occurrence) per shared point keeps the result deterministic.
    occurrences = flat_ids.numel()
    first = torch.full((num_ids,), occurrences, dtype=torch.int64, device=vertices.device)
    first = first.scatter_reduce(0, flat_ids, torch.arange(occurrences, device=vertices.device), "amin")
    used = first < occurrences
    representative = first[used]
    compact = torch.cumsum(used, 0) - 1
    end, sdf = project_to_zero_set(start[representative], sdf_fn, config.projection_steps)
    scale = face_edge_length(vertices, faces).repeat_interleave(weights.shape[0])[representative]
    ok = projection_succeeded(start[representative], end, sdf, scale, config)
    point = compact[ids]
    return end[point], ok[point]


def face_scores(
    vertices: torch.Tensor, faces: torch.Tensor, sdf_fn: SdfFn, config: RoarConfig, adj: MeshAdjacency | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Curvature score of the SDF patch under each face.

    vertices (V, 3) float, faces (F, 3) int64 (a manifold mesh), adj its adjacency when
    already built. Returns scores (F,) float
    in [0, 2] (1 - mean dot of the valid projected sub-triangle normals with their mean
    normal; 0 for a flat patch and for faces with too few valid sub-triangles) and the
    fraction (F,) float of sub-points that projected successfully. The reference is the
    patch's own mean normal, not the mesh's vertex normals, so the score measures detail in
    the SDF rather than how far the current mesh is from it.
    """
    _, subtris = subgrid(config.subdivisions, vertices.device, vertices.dtype)
    end, ok = project_subpoints(vertices, faces, sdf_fn, config, adj)
    q0, q1, q2 = end[:, subtris[:, 0]], end[:, subtris[:, 1]], end[:, subtris[:, 2]]
    area_normals = torch.linalg.cross(q1 - q0, q2 - q0)
    lengths = area_normals.norm(dim=-1)
    valid = ok[:, subtris].all(dim=-1) & (lengths > 0)
    area_normals = area_normals * valid[..., None]
    mean_normal = normalize(area_normals.sum(dim=1))
    cosines = (area_normals * mean_normal[:, None]).sum(dim=-1) / lengths.clamp(min=NORMAL_EPS)
    num_valid = valid.sum(dim=1)
    mean_cos = cosines.sum(dim=1) / num_valid.clamp(min=1)
    enough = num_valid >= config.min_valid_fraction * subtris.shape[0]
    scores = torch.where(enough, 1.0 - mean_cos, torch.zeros_like(mean_cos))
    return scores, ok.to(vertices.dtype).mean(dim=1)


def collapse_costs(vertices: torch.Tensor, faces: torch.Tensor, adj: MeshAdjacency) -> torch.Tensor:
    """(E, 2) float QSlim cost of collapsing each edge by removing endpoint i onto the other.

    The cost (Q_u + Q_v)(target) with area-weighted face plane quadrics, divided by the
    endpoints' total face area times the squared edge length, i.e. the area-weighted mean
    squared sine between the edge and the planes around it: dimensionless, 0 on a plane.
    """
    area_normals = face_area_normals(vertices, faces)
    double_area = area_normals.norm(dim=-1)
    normals = normalize(area_normals)
    planes = torch.cat((normals, -(normals * vertices[faces[:, 0]]).sum(dim=-1, keepdim=True)), dim=1)
    face_quadric = 0.5 * double_area[:, None, None] * planes[:, :, None] * planes[:, None, :]
    num_vertices = vertices.shape[0]
    quadric = vertices.new_zeros(num_vertices, 4, 4).index_add(0, faces.reshape(-1), face_quadric.repeat_interleave(3, dim=0))
    area = vertices.new_zeros(num_vertices).index_add(0, faces.reshape(-1), 0.5 * double_area.repeat_interleave(3))

    a, b = adj.edges[:, 0], adj.edges[:, 1]
    edge_quadric = quadric[a] + quadric[b]
    length_sq = (vertices[a] - vertices[b]).square().sum(dim=-1)
    norm = ((area[a] + area[b]) * length_sq).clamp(min=MIN_COST_NORM)
    costs = []
    for target in (b, a):
        homogeneous = torch.cat((vertices[target], vertices.new_ones(target.shape[0], 1)), dim=1)[:, :, None]
        quadratic = torch.bmm(homogeneous.transpose(1, 2), torch.bmm(edge_quadric, homogeneous))
        costs.append(quadratic.reshape(-1) / norm)
    return torch.stack(costs, dim=1)


# --------------------------------------------------------------------------- selection


def unique_priority(keys: torch.Tensor) -> torch.Tensor:
    """(C,) int64 distinct priorities, lower = first, ordering `keys` ((C,) float) ascending."""
    order = torch.argsort(keys, stable=True)
    priority = torch.empty_like(order)
    priority[order] = torch.arange(order.numel(), device=keys.device)
    return priority


def neighbourhood_minimum(values: torch.Tensor, members: torch.Tensor, num_vertices: int) -> torch.Tensor:
    """(V,) int64 minimum of candidate `values` (C,) over the candidates touching each vertex.

    members: (C, M) int64 vertices of each candidate. Untouched vertices get UNSELECTED.
    """
    best = torch.full((num_vertices,), UNSELECTED, dtype=torch.int64, device=values.device)
    return best.scatter_reduce(0, members.reshape(-1), values.repeat_interleave(members.shape[1]), "amin")


def spread_minimum(best: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """(V,) int64 minimum of `best` (V,) over each vertex's closed one-ring."""
    spread = best.scatter_reduce(0, edges[:, 0], best[edges[:, 1]], "amin")
    return spread.scatter_reduce(0, edges[:, 1], best[edges[:, 0]], "amin")


def select_independent(priority: torch.Tensor, members: torch.Tensor, num_vertices: int, edges: torch.Tensor | None) -> torch.Tensor:
    """(C,) bool: a maximal set of non-conflicting candidates, favouring low priority.

    priority (C,) int64 distinct; members (C, M) int64 ids below `num_vertices` (vertices, or
    any other elements, e.g. faces, with `edges` None). With `edges` (E, 2) two candidates
    conflict when a vertex of one is in the closed one-ring of a vertex of the other, so
    winners' one-rings share no face; without, when they share a vertex. Each sweep keeps
    the candidates that win every vertex they touch (Luby-style) and drops their rivals.
    """
    selected = torch.zeros(priority.shape[0], dtype=torch.bool, device=priority.device)
    alive = torch.ones_like(selected)
    for _ in range(MAX_SELECTION_SWEEPS):
        live_priority = torch.where(alive, priority, torch.full_like(priority, UNSELECTED))
        best = neighbourhood_minimum(live_priority, members, num_vertices)
        if edges is not None:
            best = spread_minimum(best, edges)
        winners = alive & (best[members] == priority[:, None]).all(dim=1)
        selected |= winners
        claimed = torch.zeros(num_vertices, dtype=torch.bool, device=priority.device)
        claimed[members[winners].reshape(-1)] = True
        if edges is not None:
            claimed = spread_claim(claimed, edges)
        alive &= ~winners & ~claimed[members].any(dim=1)
        if not bool(alive.any()):
            break
    return selected


def spread_claim(claimed: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """(V,) bool: `claimed` grown by one ring along (E, 2) edges."""
    grown = claimed.clone()
    grown[edges[claimed[edges[:, 0]], 1]] = True
    grown[edges[claimed[edges[:, 1]], 0]] = True
    return grown


# --------------------------------------------------------------------------- collapses


def common_neighbour_count(adj: MeshAdjacency, source: torch.Tensor, target: torch.Tensor, num_vertices: int) -> torch.Tensor:
    """(C,) int64 number of vertices adjacent to both source[c] and target[c].

    Cost O(sum of source valences): call on vertex-disjoint candidates to stay O(V + F).
    """
    directed = torch.cat((adj.edges, adj.edges.flip(1)))
    keys, order = torch.sort(directed[:, 0] * num_vertices + directed[:, 1])
    neighbour = directed[order, 1]
    starts = torch.searchsorted(keys, source * num_vertices)
    counts = adj.valence[source]
    owner = torch.repeat_interleave(torch.arange(source.numel(), device=source.device), counts)
    offsets = torch.arange(owner.numel(), device=source.device) - (torch.cumsum(counts, 0) - counts)[owner]
    x = neighbour[starts[owner] + offsets]
    probe = target[owner] * num_vertices + x
    found = keys[torch.searchsorted(keys, probe).clamp(max=keys.numel() - 1)] == probe
    return torch.zeros_like(source).index_add(0, owner, found.to(torch.int64))


def collapse_candidates(
    mesh: SurfaceMesh, adj: MeshAdjacency, costs: torch.Tensor, allowed_faces: torch.Tensor, protected: torch.Tensor, threshold: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Edges that may collapse, with the removed endpoint and the cost.

    costs (E, 2) float per removed endpoint; allowed_faces (F,) bool: both faces of the edge
    must be allowed; protected (V,) bool vertices that must not change.
    An endpoint may be removed when it is editable, off the boundary and unprotected; the
    cheaper allowed direction wins. Returns edge ids (C,), removed vertices (C,) and kept
    vertices (C,) as int64, and the costs (C,) float.
    """
    removable = ~mesh.frozen & ~adj.boundary_vertex & ~protected
    edge_removable = removable[adj.edges]
    kept_ok = ~protected[adj.edges]
    direction_ok = edge_removable & kept_ok.flip(1)
    masked = torch.where(direction_ok, costs, torch.full_like(costs, float("inf")))
    best_cost, removed_column = masked.min(dim=1)
    faces_ok = allowed_faces[adj.edge_faces.clamp(min=0)].all(dim=1)
    candidate = ~adj.boundary_edge & faces_ok & (best_cost < threshold)
    edge_ids = torch.nonzero(candidate).squeeze(1)
    removed_column = removed_column[edge_ids]
    removed = adj.edges[edge_ids].gather(1, removed_column[:, None]).squeeze(1)
    kept = adj.edges[edge_ids].gather(1, 1 - removed_column[:, None]).squeeze(1)
    return edge_ids, removed, kept, best_cost[edge_ids]


def topology_allows_collapse(
    mesh: SurfaceMesh, adj: MeshAdjacency, edge_ids: torch.Tensor, removed: torch.Tensor, kept: torch.Tensor
) -> torch.Tensor:
    """(C,) bool link condition and opposite-vertex valences of vertex-disjoint collapses."""
    common = common_neighbour_count(adj, removed, kept, mesh.num_vertices)
    opposite = adj.opposite_vertices(mesh.faces)[edge_ids]
    minimum = torch.where(adj.boundary_vertex[opposite], MIN_BOUNDARY_OPPOSITE_VALENCE, MIN_INTERIOR_OPPOSITE_VALENCE)
    return (common == LINK_COMMON_NEIGHBOURS) & (adj.valence[opposite] >= minimum).all(dim=1)


def geometry_allows_collapse(
    mesh: SurfaceMesh, removed: torch.Tensor, kept: torch.Tensor, config: RoarConfig, reference_normals: torch.Tensor | None = None
) -> torch.Tensor:
    """(C,) bool: no surviving face of a collapse flips, slivers, becomes fully frozen or gets
    an edge longer than `max_edge_length`.

    The collapses must have disjoint one-rings, so every changed face has one owner.
    reference_normals: (F, 3) float unit normals the changed faces must stay close to;
    None means their current normals.
    """
    num_vertices = mesh.num_vertices
    owner_of_vertex = torch.full((num_vertices,), -1, dtype=torch.int64, device=mesh.device)
    owner_of_vertex[removed] = torch.arange(removed.numel(), device=mesh.device)
    remap = torch.arange(num_vertices, device=mesh.device)
    remap[removed] = kept
    new_faces = remap[mesh.faces]
    owner = owner_of_vertex[mesh.faces].amax(dim=1)
    changed = torch.nonzero((owner >= 0) & non_degenerate(new_faces)).squeeze(1)
    old_faces, moved_faces = mesh.faces[changed], new_faces[changed]
    old_normals = None if reference_normals is None else reference_normals[changed]
    bad = ~faces_stay_healthy(mesh.vertices, old_faces, moved_faces, config, old_normals)
    bad |= mesh.frozen[moved_faces].all(dim=1)
    bad |= face_edge_lengths(mesh.vertices, moved_faces).amax(dim=1) > config.max_edge_length
    veto = torch.zeros(removed.numel(), dtype=torch.bool, device=mesh.device)
    veto[owner[changed][bad]] = True
    return ~veto


def non_degenerate(faces: torch.Tensor) -> torch.Tensor:
    """(F,) bool: the three vertex ids of each (F, 3) face are distinct."""
    return (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])


def faces_stay_healthy(
    vertices: torch.Tensor, old_faces: torch.Tensor, new_faces: torch.Tensor, config: RoarConfig, old_normals: torch.Tensor | None = None
) -> torch.Tensor:
    """(N,) bool: each new face keeps its old normal within `min_normal_dot` and is not a
    sliver beyond `max_sliver_ratio` (unless the old face was already worse).

    old_faces, new_faces: (N, 3) int64; old_normals: (N, 3) float to compare with instead of
    the old faces' own normals (for faces that are themselves folded)."""
    old_normal = face_normals(vertices, old_faces) if old_normals is None else old_normals
    new_normal = face_normals(vertices, new_faces)
    aligned = (old_normal * new_normal).sum(dim=-1) >= config.min_normal_dot
    new_ratio = sliver_ratio(*triangle_corners(vertices, new_faces))
    old_ratio = sliver_ratio(*triangle_corners(vertices, old_faces))
    return aligned & ((new_ratio <= config.max_sliver_ratio) | (new_ratio <= old_ratio))


def apply_collapses(mesh: SurfaceMesh, removed: torch.Tensor, kept: torch.Tensor) -> tuple[SurfaceMesh, torch.Tensor, torch.Tensor]:
    """Merge each removed vertex into its kept partner (which keeps position and rows).

    Returns the new mesh, (F',) int64 ids of the surviving input faces and the (V,) bool
    mask of surviving input vertices, both in order.
    """
    num_vertices = mesh.num_vertices
    remap = torch.arange(num_vertices, device=mesh.device)
    remap[removed] = kept
    new_faces = remap[mesh.faces]
    survives = non_degenerate(new_faces)
    keep_vertex = torch.ones(num_vertices, dtype=torch.bool, device=mesh.device)
    keep_vertex[removed] = False
    compact = torch.cumsum(keep_vertex, 0) - 1
    face_ids = torch.nonzero(survives).squeeze(1)
    collapsed = SurfaceMesh(
        vertices=mesh.vertices[keep_vertex],
        faces=compact[new_faces[face_ids]],
        frozen=mesh.frozen[keep_vertex],
        vertex_attrs=select_rows(mesh.vertex_attrs, keep_vertex),
        face_attrs=select_rows(mesh.face_attrs, face_ids),
    )
    return collapsed, face_ids, keep_vertex


def collapse_pass(
    mesh: SurfaceMesh,
    adj: MeshAdjacency,
    edge_ids: torch.Tensor,
    removed: torch.Tensor,
    kept: torch.Tensor,
    cost: torch.Tensor,
    config: RoarConfig,
    reference_normals: torch.Tensor | None = None,
) -> tuple[SurfaceMesh, torch.Tensor, torch.Tensor, int]:
    """Collapse a one-ring-independent batch of the candidates, cheapest first.

    reference_normals: see `geometry_allows_collapse`.
    Returns the mesh, the surviving input face ids (F',) int64, the surviving input vertex
    mask (V,) bool and the number of collapses.
    """
    members = torch.stack((removed, kept), dim=1)
    winners = select_independent(unique_priority(cost), members, mesh.num_vertices, adj.edges)
    edge_ids, removed, kept = edge_ids[winners], removed[winners], kept[winners]
    ok = topology_allows_collapse(mesh, adj, edge_ids, removed, kept)
    ok &= geometry_allows_collapse(mesh, removed, kept, config, reference_normals)
    collapsed, face_ids, keep_vertex = apply_collapses(mesh, removed[ok], kept[ok])
    return collapsed, face_ids, keep_vertex, int(ok.sum())


# --------------------------------------------------------------------------- splits


def edge_lengths(vertices: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """(E,) float length of every (E, 2) edge."""
    return (vertices[edges[:, 0]] - vertices[edges[:, 1]]).norm(dim=-1)


def split_candidates(mesh: SurfaceMesh, adj: MeshAdjacency, scores: torch.Tensor, config: RoarConfig
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Edges worth splitting (C,) int64 and their lengths (C,) float.

    scores: (F,) float of the current faces, or None (no score-driven splits). The longest
    edge of every face scoring above `split_threshold` qualifies while it is longer than
    `min_edge_length` (finer than that the renders cannot see the detail), every edge longer
    than `max_edge_length`, and every edge sharper than `split_dihedral_deg` still above the
    floor (a smooth shape meshed too coarsely folds there: the tip of a grown horn, whose
    faces the SDF projection misses while the mesh still lags), except within `seam_split_rings` of the frozen vertices
    (a finer mesh there follows the SDF's errors next to kept features into creases along the
    selection border). Boundary edges and edges of fully frozen faces never split.
    """
    lengths = edge_lengths(mesh.vertices, adj.edges)
    normals = face_normals(mesh.vertices, mesh.faces)
    pair = adj.edge_faces.clamp(min=0)
    sharp = (normals[pair[:, 0]] * normals[pair[:, 1]]).sum(dim=-1) < math.cos(math.radians(config.split_dihedral_deg))
    wanted = (lengths > config.max_edge_length) | (sharp & (lengths > config.min_edge_length))
    if scores is not None:
        longest = adj.face_edges.gather(1, lengths[adj.face_edges].argmax(dim=1, keepdim=True)).squeeze(1)
        scored = (scores > config.split_threshold) & (lengths[longest] > config.min_edge_length)
        hops = ring_distance(adj.edges, mesh.frozen, config.seam_split_rings)
        scored &= hops[mesh.faces].amin(dim=1) >= config.seam_split_rings
        wanted[longest[scored]] = True
    kept_face = mesh.fully_frozen_faces()[adj.edge_faces.clamp(min=0)].any(dim=1)
    edge_ids = torch.nonzero(wanted & ~adj.boundary_edge & ~kept_face).squeeze(1)
    return edge_ids, lengths[edge_ids]


def split_positions(mesh: SurfaceMesh, adj: MeshAdjacency, edge_ids: torch.Tensor, sdf_fn: SdfFn,
                    config: RoarConfig) -> torch.Tensor:
    """(S, 3) float new-vertex positions: each edge's midpoint moved toward the zero set by at
    most `split_max_offset` of the edge length, where the projection succeeded and no child
    face tilts from its parent by more than `max_split_tilt_deg`; else the midpoint."""
    ends = mesh.vertices[adj.edges[edge_ids]]
    midpoint = ends.mean(dim=1)
    length = (ends[:, 0] - ends[:, 1]).norm(dim=-1)
    projected, sdf = project_to_zero_set(midpoint, sdf_fn, config.projection_steps)
    ok = projection_succeeded(midpoint, projected, sdf, length, config)
    offset = torch.where(ok[:, None], projected - midpoint, torch.zeros_like(midpoint))
    limit = (config.split_max_offset * length / offset.norm(dim=-1).clamp(min=NORMAL_EPS)).clamp(max=1.0)
    moved = midpoint + offset * limit[:, None]
    old, new = split_geometry(mesh, adj, edge_ids)
    vertices = torch.cat((mesh.vertices, moved))
    parent = face_normals(vertices, old.reshape(-1, 3)).repeat_interleave(2, dim=0)
    child = face_normals(vertices, new.reshape(-1, 3))
    tilt_ok = ((parent * child).sum(dim=-1) >= math.cos(math.radians(config.max_split_tilt_deg))).reshape(-1, 4).all(dim=1)
    return torch.where(tilt_ok[:, None], moved, midpoint)


def split_geometry(mesh: SurfaceMesh, adj: MeshAdjacency, edge_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The two faces of each interior edge before (S, 2, 3) and the four after (S, 4, 3), new
    vertex i numbered V + i: (a, b, c), (b, a, d) become (a, m, c), (b, m, d), (m, b, c),
    (m, a, d) (the first two keep their parents' slots)."""
    pair = adj.edge_faces[edge_ids]
    corner = adj.edge_corner[edge_ids]
    first, second = mesh.faces[pair[:, 0]], mesh.faces[pair[:, 1]]
    a, b, c = (_corner(first, corner[:, 0] + k) for k in range(3))
    d = _corner(second, corner[:, 1] + 2)
    m = mesh.num_vertices + torch.arange(edge_ids.numel(), device=mesh.device)
    old = torch.stack((torch.stack((a, b, c), 1), torch.stack((b, a, d), 1)), dim=1)
    new = torch.stack((torch.stack((a, m, c), 1), torch.stack((b, m, d), 1), torch.stack((m, b, c), 1),
                       torch.stack((m, a, d), 1)), dim=1)
    return old, new


def _corner(faces: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """(S,) vertex at corner k mod 3 (S,) of each (S, 3) face."""
    return faces.gather(1, (k % 3)[:, None]).squeeze(1)


def split_edges(mesh: SurfaceMesh, adj: MeshAdjacency, edge_ids: torch.Tensor, positions: torch.Tensor) -> SurfaceMesh:
    """Split face-disjoint interior edges at one new editable vertex each (2 faces -> 4).

    edge_ids (S,) int64; positions (S, 3) float. New vertex rows blend the edge's endpoints
    equally; the children inherit their parent's face rows (see `split_geometry` for the order).
    """
    pair = adj.edge_faces[edge_ids]
    _, new = split_geometry(mesh, adj, edge_ids)
    faces = mesh.faces.clone()
    faces[pair[:, 0]], faces[pair[:, 1]] = new[:, 0], new[:, 1]
    halves = torch.full((edge_ids.numel(), 2), 0.5, dtype=mesh.vertices.dtype, device=mesh.device)
    num_new = edge_ids.numel()
    return SurfaceMesh(
        vertices=torch.cat((mesh.vertices, positions.to(mesh.vertices.dtype))),
        faces=torch.cat((faces, new[:, 2], new[:, 3])),
        frozen=torch.cat((mesh.frozen, torch.zeros(num_new, dtype=torch.bool, device=mesh.device))),
        vertex_attrs=concat_rows(mesh.vertex_attrs, blend_rows(mesh.vertex_attrs, adj.edges[edge_ids], halves)),
        face_attrs=concat_rows(mesh.face_attrs, select_rows(mesh.face_attrs, torch.cat((pair[:, 0], pair[:, 1])))),
    )


def split_pass(mesh: SurfaceMesh, scores: torch.Tensor | None, sdf_fn: SdfFn, config: RoarConfig, room: int
               ) -> tuple[SurfaceMesh, torch.Tensor | None, int]:
    """Split a face-disjoint batch of the candidates, longest first, at most `room` of them.
    Returns the mesh, the scores carried to its faces (children inherit) and the count."""
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    edge_ids, lengths = split_candidates(mesh, adj, scores, config)
    if not edge_ids.numel() or room <= 0:
        return mesh, scores, 0
    winners = select_independent(unique_priority(-lengths), adj.edge_faces[edge_ids], mesh.num_faces, None)
    edge_ids = edge_ids[winners][torch.argsort(-lengths[winners], stable=True)[:room]]
    pair = adj.edge_faces[edge_ids]
    split = split_edges(mesh, adj, edge_ids, split_positions(mesh, adj, edge_ids, sdf_fn, config))
    if scores is not None:
        scores = torch.cat((scores, scores[pair[:, 0]], scores[pair[:, 1]]))
    return split, scores, int(edge_ids.numel())


def split_stage(mesh: SurfaceMesh, scores: torch.Tensor, sdf_fn: SdfFn, config: RoarConfig) -> tuple[SurfaceMesh, int]:
    """`split_passes` batches of edge splits within the split cap and the face budget."""
    splits = 0
    for _ in range(config.split_passes):
        room = min(config.max_splits - splits, (config.face_budget(mesh.num_faces) - mesh.num_faces) // 2)
        mesh, scores, done = split_pass(mesh, scores, sdf_fn, config, room)
        splits += done
        if not done:
            break
    return mesh, splits


# --------------------------------------------------------------------------- flips


def flip_geometry(mesh: SurfaceMesh, adj: MeshAdjacency, edge_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Faces before and after flipping interior edges.

    Returns the two faces of each edge (C, 2) int64, their old vertex triples (C, 2, 3) and
    their new triples (C, 2, 3): (a, b, c), (b, a, d) become (a, d, c), (d, b, c).
    """
    pair = adj.edge_faces[edge_ids]
    corner = adj.edge_corner[edge_ids, 0]
    first = mesh.faces[pair[:, 0]]
    a = first.gather(1, corner[:, None]).squeeze(1)
    b = first.gather(1, ((corner + 1) % 3)[:, None]).squeeze(1)
    opposite = adj.opposite_vertices(mesh.faces)[edge_ids]
    c, d = opposite[:, 0], opposite[:, 1]
    old = torch.stack((torch.stack((a, b, c), dim=1), torch.stack((b, a, d), dim=1)), dim=1)
    new = torch.stack((torch.stack((a, d, c), dim=1), torch.stack((d, b, c), dim=1)), dim=1)
    return pair, old, new


def flip_allowed(mesh: SurfaceMesh, adj: MeshAdjacency, edge_ids: torch.Tensor, config: RoarConfig) -> torch.Tensor:
    """(C,) bool: frozen rules, boundary, no existing diagonal, a near-planar pair, healthy new faces."""
    pair, old, new = flip_geometry(mesh, adj, edge_ids)
    a, b, c, d = old[:, 0, 0], old[:, 0, 1], old[:, 0, 2], old[:, 1, 2]
    frozen = mesh.frozen
    rule = (~frozen[a] & ~frozen[b]) | ~frozen[c] | ~frozen[d]
    untouched_frozen = ~(frozen[old].all(dim=2).any(dim=1))
    keys = edge_keys(adj.edges, mesh.num_vertices)
    diagonal = edge_keys(torch.stack((c, d), dim=1), mesh.num_vertices)
    exists = keys[torch.searchsorted(keys, diagonal).clamp(max=keys.numel() - 1)] == diagonal
    healthy = faces_stay_healthy(mesh.vertices, old.reshape(-1, 3), new.reshape(-1, 3), config).reshape(-1, 2).all(dim=1)
    before = face_normals(mesh.vertices, old.reshape(-1, 3)).reshape(-1, 2, 3)
    planar = (before[:, 0] * before[:, 1]).sum(dim=-1) >= math.cos(math.radians(config.max_flip_dihedral_deg))
    interior = ~adj.boundary_edge[edge_ids]
    return interior & rule & untouched_frozen & ~exists & (c != d) & healthy & planar


def apply_flips(mesh: SurfaceMesh, adj: MeshAdjacency, edge_ids: torch.Tensor) -> SurfaceMesh:
    """Flip face-disjoint interior edges in place; both faces keep their own rows."""
    pair, _, new = flip_geometry(mesh, adj, edge_ids)
    faces = mesh.faces.clone()
    faces[pair.reshape(-1)] = new.reshape(-1, 3)
    return replace(mesh, faces=faces)


def valence_gain(adj: MeshAdjacency, old: torch.Tensor) -> torch.Tensor:
    """(C,) int64 decrease of the squared valence deviation over the four flip vertices."""
    quad = torch.stack((old[:, 0, 0], old[:, 0, 1], old[:, 0, 2], old[:, 1, 2]), dim=1)
    valence = adj.valence[quad]
    target = torch.where(adj.boundary_vertex[quad], BOUNDARY_TARGET_VALENCE, INTERIOR_TARGET_VALENCE)
    delta = torch.tensor([-1, -1, 1, 1], device=valence.device)
    before = (valence - target).square().sum(dim=1)
    after = (valence + delta - target).square().sum(dim=1)
    keeps_fans = ((valence[:, :2] >= MIN_INTERIOR_FLIP_VALENCE) | adj.boundary_vertex[quad[:, :2]]).all(dim=1)
    return torch.where(keeps_fans, before - after, torch.zeros_like(before))


def valence_flip_pass(mesh: SurfaceMesh, config: RoarConfig) -> tuple[SurfaceMesh, int]:
    """Flip a vertex-disjoint batch of edges whose flip improves valences."""
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    interior = torch.nonzero(~adj.boundary_edge).squeeze(1)
    _, old, _ = flip_geometry(mesh, adj, interior)
    gain = valence_gain(adj, old)
    candidates = interior[gain > 0]
    gain, old = gain[gain > 0], old[gain > 0]
    allowed = flip_allowed(mesh, adj, candidates, config)
    candidates, gain, old = candidates[allowed], gain[allowed], old[allowed]
    members = torch.stack((old[:, 0, 0], old[:, 0, 1], old[:, 0, 2], old[:, 1, 2]), dim=1)
    winners = select_independent(unique_priority(-gain.to(mesh.vertices.dtype)), members, mesh.num_vertices, None)
    return apply_flips(mesh, adj, candidates[winners]), int(winners.sum())


# --------------------------------------------------------------------------- cleanup


def neighbour_normals(mesh: SurfaceMesh, adj: MeshAdjacency) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit normals (F, 3) of every face and the unit sum (F, 3) of its edge-neighbours'."""
    unit = face_normals(mesh.vertices, mesh.faces)
    neighbour = adj.edge_faces[adj.face_edges]
    faces = torch.arange(mesh.num_faces, device=mesh.device)[:, None]
    other = torch.where(neighbour[..., 0] == faces, neighbour[..., 1], neighbour[..., 0])
    other_normals = torch.where((other >= 0)[..., None], unit[other.clamp(min=0)], torch.zeros_like(unit[other.clamp(min=0)]))
    return unit, normalize(other_normals.sum(dim=1))


def flipped_faces(mesh: SurfaceMesh, adj: MeshAdjacency) -> torch.Tensor:
    """(F,) bool editable faces of zero area or facing against the sum of their
    edge-neighbours' normals (folded over, typically by a too-large mesh step)."""
    unit, around = neighbour_normals(mesh, adj)
    degenerate = unit.norm(dim=-1) == 0
    return (degenerate | ((unit * around).sum(dim=-1) < 0)) & ~mesh.fully_frozen_faces()


def cleanup_flipped_faces(mesh: SurfaceMesh, config: RoarConfig = RoarConfig()) -> tuple[SurfaceMesh, int]:
    """Collapse the shortest allowed edge of each flipped face (see `flipped_faces`).

    Same guards and frozen rules as ROAR collapses, except that a folded face is judged
    against its neighbours' normal rather than its own. One independent batch per call, so
    call it after every mesh step. Returns the mesh and the number of collapses.
    """
    with torch.no_grad():
        adj = build_adjacency(mesh.faces, mesh.num_vertices)
        bad = flipped_faces(mesh, adj)
        if not bool(bad.any()):  # the usual case: the mesh comes back as it is
            return mesh, 0
        unit, around = neighbour_normals(mesh, adj)
        reference = torch.where(bad[:, None], around, unit)
        on_bad_face = torch.zeros(adj.num_edges, dtype=torch.bool, device=mesh.device)
        on_bad_face[adj.face_edges[bad].reshape(-1)] = True
        lengths = (mesh.vertices[adj.edges[:, 0]] - mesh.vertices[adj.edges[:, 1]]).norm(dim=-1)
        costs = torch.where(on_bad_face, lengths, torch.full_like(lengths, float("inf")))[:, None].expand(-1, 2)
        everything = torch.ones(mesh.num_faces, dtype=torch.bool, device=mesh.device)
        nothing = torch.zeros(mesh.num_vertices, dtype=torch.bool, device=mesh.device)
        candidates = collapse_candidates(mesh, adj, costs, everything, nothing, float("inf"))
        cleaned, _, _, done = collapse_pass(mesh, adj, *candidates, config, reference)
    return cleaned, done


# --------------------------------------------------------------------------- relaxation


def relax_tangentially(mesh: SurfaceMesh, config: RoarConfig) -> SurfaceMesh:
    """`relax_iterations` steps moving every editable interior vertex `relax_weight` of the way
    to the area-weighted centroid of its one-ring, within its tangent plane: triangles even out
    (slivers from splits and collapses relax) while the surface stays where it is to first
    order. A step is taken back at the vertices of any face it would turn by more than
    `min_normal_dot` or make a worse sliver."""
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    movable = ~mesh.frozen & ~adj.boundary_vertex
    corners = mesh.faces.reshape(-1)
    vertices = mesh.vertices
    for _ in range(config.relax_iterations):
        area = face_areas(vertices, mesh.faces)
        centroid = vertices[mesh.faces].mean(dim=1)
        weight = torch.zeros(mesh.num_vertices, dtype=vertices.dtype, device=mesh.device).index_add(0, corners, area.repeat_interleave(3))
        target = torch.zeros_like(vertices).index_add(0, corners, (area[:, None] * centroid).repeat_interleave(3, dim=0))
        target = target / weight.clamp(min=NORMAL_EPS)[:, None]
        normal = vertex_normals(vertices, mesh.faces)
        delta = target - vertices
        delta = delta - (delta * normal).sum(dim=-1, keepdim=True) * normal
        moved = torch.where(movable[:, None], vertices + config.relax_weight * delta, vertices)
        bad = ~faces_stay_healthy(moved, mesh.faces, mesh.faces, config, face_normals(vertices, mesh.faces))
        bad |= sliver_ratio(*triangle_corners(moved, mesh.faces)) > sliver_ratio(*triangle_corners(vertices, mesh.faces)).clamp(min=config.max_sliver_ratio)
        undo = torch.zeros(mesh.num_vertices, dtype=torch.bool, device=mesh.device)
        undo[mesh.faces[bad].reshape(-1)] = True
        vertices = torch.where(undo[:, None], vertices, moved)
    return mesh.with_vertices(vertices)


# --------------------------------------------------------------------------- rounds


def collapse_stage(mesh: SurfaceMesh, adj: MeshAdjacency, scores: torch.Tensor, config: RoarConfig
                   ) -> tuple[SurfaceMesh, torch.Tensor, int]:
    """Collapse passes over flat patches; the vertices of faces that want a split stay.

    Returns the mesh, the scores carried to its faces and the collapse count.
    """
    edge_ids, _ = split_candidates(mesh, adj, scores, config)
    protected = torch.zeros(mesh.num_vertices, dtype=torch.bool, device=mesh.device)
    protected[adj.edges[edge_ids].reshape(-1)] = True
    collapses = 0
    for collapse_round in range(config.collapse_passes):
        if collapse_round:
            adj = build_adjacency(mesh.faces, mesh.num_vertices)
        costs = collapse_costs(mesh.vertices, mesh.faces, adj)
        flat = scores < config.collapse_max_face_score
        candidates = collapse_candidates(mesh, adj, costs, flat, protected, config.collapse_threshold)
        mesh, face_ids, keep_vertex, done = collapse_pass(mesh, adj, *candidates, config)
        protected, scores = protected[keep_vertex], scores[face_ids]
        collapses += done
    return mesh, scores, collapses


def roar_round(mesh: SurfaceMesh, sdf_fn: SdfFn, config: RoarConfig = RoarConfig(),
               hold: torch.Tensor | None = None) -> tuple[SurfaceMesh, RoarStats]:
    """One round of ROAR topology updates toward the zero set of `sdf_fn`.

    mesh: a manifold `SurfaceMesh` (closed or open), any device; sdf_fn maps points (N, 3)
    float to (sdf (N,), grad (N, 3)) on the same device; hold: optional (V,) bool vertices
    that this round treats as frozen (the frozen rules above), frozen again or not afterwards
    as they were. Runs without autograd; the result holds new tensors (attribute tables carried
    as documented on `SurfaceMesh`).
    """
    if hold is not None:
        held, stats = roar_round(_holding(mesh, hold), sdf_fn, config)
        attrs = dict(held.vertex_attrs)
        return replace(held, frozen=attrs.pop(FROZEN_COLUMN), vertex_attrs=attrs), stats
    with torch.no_grad():
        adj = build_adjacency(mesh.faces, mesh.num_vertices)
        scores, projected = face_scores(mesh.vertices, mesh.faces, sdf_fn, config, adj)
        current, carried, collapses = collapse_stage(mesh, adj, scores, config)
        current, splits = split_stage(current, carried, sdf_fn, config)
        flips = 0
        for _ in range(config.flip_passes):
            current, done = valence_flip_pass(current, config)
            flips += done
        current = relax_tangentially(current, config)

    has_faces = scores.numel() > 0
    stats = RoarStats(
        faces_before=mesh.num_faces,
        faces_after=current.num_faces,
        splits=splits,
        collapses=collapses,
        flips=flips,
        max_score=float(scores.max()) if has_faces else 0.0,
        mean_score=float(scores.mean()) if has_faces else 0.0,
        projected_fraction=float(projected.mean()) if has_faces else 0.0,
    )
    return current, stats


def _holding(mesh: SurfaceMesh, hold: torch.Tensor) -> SurfaceMesh:
    """`mesh` with `hold` frozen too and its own frozen mask in a bool column, which the round
    carries (a vertex it adds is False there, as it is editable)."""
    attrs = {**mesh.vertex_attrs, FROZEN_COLUMN: mesh.frozen.clone()}
    return replace(mesh, frozen=mesh.frozen | hold, vertex_attrs=attrs)

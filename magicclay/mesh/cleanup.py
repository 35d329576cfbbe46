"""The last passes over an edited surface: creases sharper than smooth shading hides are refined
(`refine_creases`), then edges folded past FOLD_ANGLE_DEG are relaxed by umbrella smoothing of
their ends and the ring around them, a few rounds, until none is left (`smooth_folds`).

They gather where the surface curves faster than the remesher may refine: a horn's rounded tip
narrower than the render resolves (ROAR keeps edges above one pixel) crumples over thousands of
iterations. On the demo edit at 2,000 iterations at 64², 16 of 681 region edges were folded, all
within two edge lengths of the horn's tip; four rounds left none, moving 46 vertices by at most
0.7 of a median edge, and no face came to intersect another.
"""

from __future__ import annotations

import torch

from magicclay.mesh.adjacency import build_adjacency, ring_distance, uniform_laplacian
from magicclay.mesh.geometry import vertex_normals
from magicclay.mesh.quality import CREASE_ANGLE_DEG, FOLD_ANGLE_DEG, dihedral_angles, min_corner_angles
from magicclay.mesh.roar import edge_lengths, select_independent, split_edges, split_geometry, unique_priority
from magicclay.mesh.surface import SurfaceMesh

# Share of the way to the neighbours' mean a vertex moves per round.
CLEANUP_STEP = 0.5
# Crease refinement stops at edges this share of the region's median edge. At 0.25 the demo at
# 200 iterations at 128², whose remesher refines the horn's collar to a quarter of the head's
# edges and below, kept 2.08% of its border band past 30° (the gate's bound is 2%), and more
# rounds split nothing more; at 0.06 it keeps 1.87% (docs/experiments.md).
CREASE_MIN_EDGE_SHARE = 0.06
# A crease split whose four faces would have a corner below this (or below their parents'
# smallest, where that is lower) is not made: it would trade the crease for slivers.
CREASE_SPLIT_MIN_ANGLE_DEG = 20.0


def smooth_folds(vertices: torch.Tensor, faces: torch.Tensor, movable: torch.Tensor, rounds: int,
                 fold_angle_deg: float = FOLD_ANGLE_DEG, designed: torch.Tensor | None = None,
                 designed_radius: float = 0.0) -> torch.Tensor:
    """(V, 3) `vertices` after up to `rounds` rounds that move each `movable` ((V,) bool) vertex
    within one ring of an edge folded past `fold_angle_deg` CLEANUP_STEP of the way to its
    neighbours' mean; other vertices keep their bits. Rounds stop once no such edge is left.
    A fold whose midpoint lies within `designed_radius` of a `designed` (K, 3) point (the
    input's own folds: a cylinder's rim, a box's edges) is the asset's and stays: relaxed, a
    low-poly cylinder's 90° rim pulled its cap down the long side triangles to a stub."""
    vertices = vertices.detach().clone()
    region = movable[faces].any(dim=1)
    for _ in range(rounds):
        angles, edges, edge_region = dihedral_angles(vertices, faces, region)
        folded = (angles > fold_angle_deg) & edge_region
        if designed is not None and len(designed) and folded.any():
            folded[folded.clone()] = torch.cdist(vertices[edges[folded]].mean(dim=1), designed).amin(dim=1) > designed_radius
        ends = torch.zeros_like(movable)
        ends[edges[folded].flatten()] = True
        near = (ring_distance(edges, ends, 1) <= 1) & movable
        if not near.any():
            break
        vertices[near] += CLEANUP_STEP * uniform_laplacian(vertices, edges)[near]
    return vertices


def refine_creases(mesh: SurfaceMesh, rounds: int, min_edge_length: float, angle_deg: float = CREASE_ANGLE_DEG,
                   designed: torch.Tensor | None = None, designed_radius: float = 0.0) -> SurfaceMesh:
    """`mesh` with the faces along its editable edges sharper than `angle_deg` refined, up to
    `rounds` rounds: the longest edge of each such face splits while longer than
    `min_edge_length` (a face-disjoint batch a round, longest first, none that would leave a
    corner below CREASE_SPLIT_MIN_ANGLE_DEG), at the midpoint of the cubic curve that leaves
    each end tangent to its vertex normal (the PN-triangle edge midpoint), so the new vertices
    lie on the smooth surface the mesh samples and each bend is shared out over more edges.
    The remesher cannot do this during the optimisation: it keeps edges above a render pixel,
    which at draft resolutions is longer than a typical asset's edges, and a smooth shape meshed
    that coarsely (a grown horn's flanks and tip) bends 40-60° per edge. Kept faces never
    change; a crease within `designed_radius` of a `designed` (K, 3) point (the input's own
    sharp edges) is the asset's and stays."""
    for _ in range(rounds):
        adj = build_adjacency(mesh.faces, mesh.num_vertices)
        editable = ~mesh.fully_frozen_faces()
        angles, edges, edge_region = dihedral_angles(mesh.vertices, mesh.faces, editable)
        sharp = edge_region & (angles > angle_deg)
        if designed is not None and len(designed) and sharp.any():
            sharp[sharp.clone()] = torch.cdist(mesh.vertices[edges[sharp]].mean(dim=1), designed).amin(dim=1) > designed_radius
        faces = torch.zeros(mesh.num_faces, dtype=torch.bool, device=mesh.device)
        faces[adj.edge_faces[sharp].reshape(-1)] = True
        split = _split_edges_of(mesh, adj, faces & editable, editable, min_edge_length)
        if split is mesh:
            break
        mesh = split
    return mesh


def _split_edges_of(mesh: SurfaceMesh, adj, faces: torch.Tensor, editable: torch.Tensor, min_edge_length: float
                    ) -> SurfaceMesh:
    """`mesh` with a face-disjoint batch of the (F,) `faces`' longest interior edges longer than
    `min_edge_length`, between two `editable` (F,) faces, split at their curved midpoints (`mesh`
    itself when none qualifies)."""
    lengths = edge_lengths(mesh.vertices, adj.edges)
    longest = adj.face_edges.gather(1, lengths[adj.face_edges].argmax(dim=1, keepdim=True)).squeeze(1)
    wanted = torch.zeros(adj.num_edges, dtype=torch.bool, device=mesh.device)
    wanted[longest[faces]] = True
    between_editable = editable[adj.edge_faces.clamp(min=0)].all(dim=1)
    candidates = torch.nonzero(wanted & ~adj.boundary_edge & between_editable & (lengths > min_edge_length)).squeeze(1)
    if not candidates.numel():
        return mesh
    winners = select_independent(unique_priority(-lengths[candidates]), adj.edge_faces[candidates], mesh.num_faces, None)
    chosen = candidates[winners]
    positions = curved_midpoints(mesh.vertices, vertex_normals(mesh.vertices, mesh.faces), adj.edges[chosen])
    chosen, positions = _without_slivers(mesh, adj, chosen, positions)
    return split_edges(mesh, adj, chosen, positions) if chosen.numel() else mesh


def _without_slivers(mesh: SurfaceMesh, adj, edge_ids: torch.Tensor, positions: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """The splits among (S,) `edge_ids` at (S, 3) `positions` whose four faces keep their
    corners above CREASE_SPLIT_MIN_ANGLE_DEG, or above their two parents' smallest."""
    old, new = split_geometry(mesh, adj, edge_ids)
    vertices = torch.cat((mesh.vertices, positions))
    parents = min_corner_angles(vertices, old.reshape(-1, 3)).reshape(-1, 2).amin(dim=1)
    children = min_corner_angles(vertices, new.reshape(-1, 3)).reshape(-1, 4).amin(dim=1)
    keep = children >= parents.clamp(max=CREASE_SPLIT_MIN_ANGLE_DEG)
    return edge_ids[keep], positions[keep]


def curved_midpoints(vertices: torch.Tensor, normals: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """(E, 3) midpoints of the cubic Bézier curves over (E, 2) `edges` whose tangent at each end
    is the edge projected into the plane of that end's unit normal (`normals` (V, 3)): the
    chord's midpoint plus ((d·n₁) n₁ − (d·n₀) n₀) / 8, d the edge vector. Points on a circle
    with its radial normals give its arc's midpoint to fourth order in the angle."""
    p0, p1 = vertices[edges[:, 0]], vertices[edges[:, 1]]
    n0, n1 = normals[edges[:, 0]], normals[edges[:, 1]]
    d = p1 - p0
    return 0.5 * (p0 + p1) + ((d * n1).sum(-1, keepdim=True) * n1 - (d * n0).sum(-1, keepdim=True) * n0) / 8.0

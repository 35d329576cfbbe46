"""The last pass over an edited surface: edges folded past FOLD_ANGLE_DEG are relaxed by umbrella
smoothing of their ends and the ring around them, a few rounds, until none is left.

They gather where the surface curves faster than the remesher may refine: a horn's rounded tip
narrower than the render resolves (ROAR keeps edges above one pixel) crumples over thousands of
iterations. On the demo edit at 2,000 iterations at 64², 16 of 681 region edges were folded, all
within two edge lengths of the horn's tip; four rounds left none, moving 46 vertices by at most
0.7 of a median edge, and no face came to intersect another.
"""

from __future__ import annotations

import torch

from magicclay.mesh.adjacency import ring_distance, uniform_laplacian
from magicclay.mesh.quality import FOLD_ANGLE_DEG, dihedral_angles

# Share of the way to the neighbours' mean a vertex moves per round.
CLEANUP_STEP = 0.5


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

"""Quality figures of an edited region, as an artist would judge it in a DCC.

The region R is every face with an editable vertex (the faces an edit may have changed); the
kept faces K are the rest, which never change. Figures (fractions in [0, 1], angles in
degrees):

* self_intersecting: R faces that cross another face of the mesh (`self_intersecting_faces`);
  input_self_intersecting the same on the input's region (lips that touch, an eyeball sunk in
  its socket), target_self_intersecting on the part of a reference target the region is meant
  to become, and self_intersecting_kept the R faces that cross a kept face the input's region
  did not cross (an edit pushed into the rest of the asset, which nothing excuses);
* folded_edges: edges of R whose dihedral angle (between the two face normals) exceeds
  FOLD_ANGLE_DEG;
* slivers: R faces with a corner below SLIVER_ANGLE_DEG;
* seam_ridge_p95_deg: over the edges along the selection border (edges of R with a kept
  endpoint: the seam itself and the first ring inside it), the 95th percentile of how much
  sharper each is than the sharpest edge the input had into R at its kept endpoint (kept
  vertices never move, so the comparison is with the same place);
* border_creases: the share of the border band's edges (R's edges within BORDER_RINGS rings of
  a kept vertex) sharper than CREASE_ANGLE_DEG, the bend smooth shading hides: past it a
  smooth-shaded close-up shows the edge as a dark line along the selection border, even where
  the seam's own edges stay smooth; input_border_creases the same on the input,
  target_border_creases over the target's region; border_crease_deg and
  input_border_crease_deg the band's sharpest dihedral (reported);
* input_folded_edges, input_slivers: the same two fractions on the input's region, the
  baseline of assets that are sharp or thin by design (a cylinder's rim, its long side
  triangles); the gate judges what an edit adds to them; target_folded_edges, target_slivers
  on a reference target's region;
* non_manifold_edges, input_non_manifold_edges: edges of three or more faces around the region;
  non_finite_points: editable vertices that are not finite.

`MeshQuality.faces` names, per figure, the source triangles of the faces it flags, so a refusal
can say where (`magicclay.editing` turns them into the input's polygons).

Texture figures (charts per 1000 faces, texel-density ratio) come from the bake
(`magicclay.usd.bake`). Everything is O(F) tensor passes plus a uniform-grid broad phase.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from magicclay.mesh.adjacency import build_adjacency, ring_distance
from magicclay.mesh.geometry import face_normals, triangle_corners
from magicclay.mesh.subdivision import corner_edges
from magicclay.mesh.surface import SurfaceMesh, sub_mesh
from magicclay.mesh.weld import edge_statistics

SOURCE = "source_index"
SOURCE_TRIANGLE = "source_triangle"
FOLD_ANGLE_DEG = 60.0
SLIVER_ANGLE_DEG = 10.0
RIDGE_PERCENTILE = 0.95
# The band inside the selection border that border_creases watches.
BORDER_RINGS = 3
# Smooth shading hides a bend up to about this between neighbouring faces (Blender's and Maya's
# default auto-smooth angle); past it Cycles draws a dark terminator line along the edge.
CREASE_ANGLE_DEG = 30.0
# Gaps and parameters within this fraction of a pair's size count as touching.
OVERLAP_TOLERANCE = 1e-6
# Broad-phase cells are this many times the median bounding-box size of the region's faces.
CELL_SIZE_FACES = 2.0
# Crossings of kept faces within this many rings of where the input already crossed itself are
# the input's contact moving along (self_intersecting_kept).
CONTACT_RINGS = 4
# A defect within this many of the region's median edges of one the input or the target already
# has is theirs (touching lips move a little as both move), not the edit's.
CONTACT_EDGES = 3.0
# Candidate pairs tested at once by the narrow phase.
PAIR_CHUNK = 1 << 18


@dataclass(frozen=True)
class MeshQuality:
    region_faces: int
    self_intersecting: float
    folded_edges: float
    slivers: float
    seam_ridge_p95_deg: float
    input_folded_edges: float
    input_slivers: float
    input_self_intersecting: float = 0.0
    border_crease_deg: float = 0.0
    input_border_crease_deg: float = 0.0
    border_creases: float = 0.0
    input_border_creases: float = 0.0
    self_intersecting_unexcused: float = 0.0
    folded_edges_unexcused: float = 0.0
    slivers_unexcused: float = 0.0
    border_creases_unexcused: float = 0.0
    self_intersecting_kept: float = 0.0
    non_manifold_edges: int = 0
    input_non_manifold_edges: int = 0
    non_finite_points: int = 0
    target_self_intersecting: float | None = None
    target_folded_edges: float | None = None
    target_slivers: float | None = None
    target_border_creases: float | None = None
    # figure -> the source triangles (`source_triangle`) of the result's faces it flags.
    faces: dict = field(default_factory=dict, compare=False)

    def to_dict(self) -> dict:
        figures = {k: v for k, v in asdict(self).items() if v is not None}
        del figures["faces"]
        return figures


def measure_quality(result: SurfaceMesh, original: SurfaceMesh,
                    target: tuple[torch.Tensor, torch.Tensor] | None = None) -> MeshQuality:
    """Figures of the edited `result` against the `original` it came from (same frozen set:
    the frozen vertices of both are the selection's border and everything outside) and, for a
    reference edit, the `target` (vertices (N, 3), faces (M, 3) in the input's coordinates)."""
    with torch.no_grad():
        if not (~result.frozen).any():
            return MeshQuality(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        goal = None if target is None else _defects(target[0].double(), target[1], target_region(*target, original))
        non_finite = int((~torch.isfinite(result.vertices[~result.frozen])).any(dim=1).sum())
        result, original = _near_regions(result, original)
        vertices = result.vertices.detach().double()
        ours = _defects(vertices, result.faces, ~result.frozen[result.faces].all(dim=1), result.frozen)
        own = _defects(original.vertices.detach().double(), original.faces, ~original.frozen[original.faces].all(dim=1),
                       original.frozen)
        kept_hits = _kept_crossings(result, original, ours.region, *ours.pairs, own.crossing)
        radius = CONTACT_EDGES * ours.median_edge()
        baselines = [own] if goal is None else [own, goal]
        return MeshQuality(
            region_faces=int(ours.region.sum()),
            **ours.fractions(""),
            seam_ridge_p95_deg=seam_ridge(result, ours.angles, ours.edges, ours.edge_region, original),
            border_crease_deg=ours.sharpest_in_band(),
            input_border_crease_deg=own.sharpest_in_band(),
            **own.fractions("input_"),
            **({} if goal is None else goal.fractions("target_")),
            **{f"{name}_unexcused": ours.unexcused(name, baselines, radius) for name in DEFECTS},
            self_intersecting_kept=float(kept_hits[ours.region].double().mean()),
            non_manifold_edges=edge_statistics(result.faces)["non_manifold_edges"],
            input_non_manifold_edges=edge_statistics(original.faces)["non_manifold_edges"],
            non_finite_points=non_finite,
            faces=_flagged_sources(result, {"self_intersecting": ours.crossing, "self_intersecting_kept": kept_hits,
                                            "folded_edges": _edge_faces(result, ours.folded), "slivers": ours.slivers,
                                            "border_creases": _edge_faces(result, ours.creased)}),
        )


# The defects an input or a target can already have, judged where the edit adds them.
DEFECTS = ("self_intersecting", "folded_edges", "slivers", "border_creases")


@dataclass
class _Defects:
    """Where a surface's region crosses itself (faces), folds (edges), slivers (faces) and creases
    past CREASE_ANGLE_DEG in its border band (edges; the whole region's edges without a kept set)."""

    vertices: torch.Tensor
    faces: torch.Tensor
    region: torch.Tensor
    pairs: tuple[torch.Tensor, torch.Tensor]
    crossing: torch.Tensor
    angles: torch.Tensor
    edges: torch.Tensor
    edge_region: torch.Tensor
    folded: torch.Tensor
    slivers: torch.Tensor
    band: torch.Tensor
    creased: torch.Tensor

    def flags(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(flagged (K,) bool over the figure's elements, their positions (K, 3), the region's (K,) bool)."""
        if name == "folded_edges":
            return self.folded, self.vertices[self.edges].mean(dim=1), self.edge_region
        if name == "border_creases":
            return self.creased, self.vertices[self.edges].mean(dim=1), self.band
        flagged = self.crossing if name == "self_intersecting" else self.slivers
        return flagged, self.vertices[self.faces].mean(dim=1), self.region

    def fractions(self, prefix: str) -> dict[str, float]:
        out = {}
        for name in DEFECTS:
            flagged, _, region = self.flags(name)
            out[prefix + name] = _fraction(flagged[region])
        return out

    def sharpest_in_band(self) -> float:
        """The band's largest dihedral in degrees; 0 without a band."""
        return float(self.angles[self.band].max()) if self.band.any() else 0.0

    def median_edge(self) -> float:
        ends = self.edges[self.edge_region]
        return float((self.vertices[ends[:, 0]] - self.vertices[ends[:, 1]]).norm(dim=-1).median()) if len(ends) else 0.0

    def unexcused(self, name: str, baselines: list["_Defects"], radius: float) -> float:
        """The share of the region's elements flagged for `name` farther than `radius` from every
        element the baselines (the input's, a target's) flag for it: what the edit added, not the
        lips that already touched or the crease the target has where it has it."""
        from scipy.spatial import cKDTree

        flagged, positions, region = self.flags(name)
        if not region.any():
            return 0.0
        found = positions[flagged & region].cpu().numpy()
        known = np.concatenate([p[f & r].cpu().numpy() for f, p, r in (b.flags(name) for b in baselines)])
        if len(found) and len(known):
            found = found[cKDTree(known).query(found)[0] > radius]
        return len(found) / int(region.sum())


def _defects(vertices: torch.Tensor, faces: torch.Tensor, region: torch.Tensor, frozen: torch.Tensor | None = None) -> _Defects:
    """`frozen` (V,) bool: the kept vertices whose BORDER_RINGS rings make the border band (the
    whole region without)."""
    none = torch.zeros(0, dtype=torch.long, device=faces.device)
    first, second = intersecting_pairs(vertices, faces, region) if region.any() else (none, none)
    angles, edges, edge_region = dihedral_angles(vertices, faces, region)
    band = edge_region
    if frozen is not None:
        band = band & (ring_distance(edges, frozen, BORDER_RINGS)[edges].amin(dim=1) <= BORDER_RINGS)
    return _Defects(vertices, faces, region, (first, second), _flags(first, second, len(faces)) & region, angles, edges,
                    edge_region, edge_region & (angles > FOLD_ANGLE_DEG), region & (min_corner_angles(vertices, faces) < SLIVER_ANGLE_DEG),
                    band, band & (angles > CREASE_ANGLE_DEG))


def _edge_faces(mesh: SurfaceMesh, flagged: torch.Tensor) -> torch.Tensor:
    """(F,) bool: the faces on the flagged edges (E,) of `build_adjacency(mesh.faces)`."""
    pairs = build_adjacency(mesh.faces, mesh.num_vertices).edge_faces[flagged].reshape(-1)
    faces = torch.zeros(mesh.num_faces, dtype=torch.bool, device=mesh.device)
    faces[pairs[pairs >= 0]] = True
    return faces


def _flagged_sources(mesh: SurfaceMesh, flags: dict[str, torch.Tensor]) -> dict[str, list[int]]:
    """figure -> the sorted source triangles of the faces it flags (the face ids where none are kept)."""
    source = mesh.face_attrs.get(SOURCE_TRIANGLE, torch.arange(mesh.num_faces, device=mesh.device))
    return {name: torch.unique(source[flag]).tolist() for name, flag in flags.items() if flag.any()}


def _flags(first: torch.Tensor, second: torch.Tensor, count: int) -> torch.Tensor:
    flagged = torch.zeros(count, dtype=torch.bool, device=first.device)
    flagged[first] = True
    flagged[second] = True
    return flagged


def _kept_crossings(result: SurfaceMesh, original: SurfaceMesh, region: torch.Tensor, first: torch.Tensor, second: torch.Tensor,
                    input_crossing: torch.Tensor) -> torch.Tensor:
    """(F,) bool: the region faces that cross a kept face away from where the input already
    crossed itself: beyond CONTACT_RINGS of the input's crossing faces (touching lips stay in
    contact a few faces along when both sides move). Kept faces are the input's own, found by
    their source triangle."""
    source = result.face_attrs.get(SOURCE_TRIANGLE)
    original_source = original.face_attrs.get(SOURCE_TRIANGLE)
    if source is None or original_source is None or not region.any():
        return torch.zeros_like(region)
    edges = build_adjacency(original.faces, original.num_vertices).edges
    contact = torch.zeros(original.num_vertices, dtype=torch.bool, device=original.device)
    contact[original.faces[input_crossing].reshape(-1)] = True
    near_contact = (ring_distance(edges, contact, CONTACT_RINGS) <= CONTACT_RINGS)[original.faces].any(dim=1)
    was_crossing = torch.zeros(int(max(source.max(), original_source.max())) + 1, dtype=torch.bool, device=source.device)
    was_crossing[original_source[near_contact]] = True
    hits = torch.zeros(result.num_faces, dtype=torch.bool, device=region.device)
    for a, b in ((first, second), (second, first)):
        new = region[a] & ~region[b] & ~was_crossing[source[b]]
        hits[a[new]] = True
    return hits


def target_region(vertices: torch.Tensor, faces: torch.Tensor, original: SurfaceMesh) -> torch.Tensor:
    """(M,) bool: a target's faces with a corner whose nearest input vertex is editable (the
    part of the target the selection is meant to become, as the region is the faces with an
    editable vertex)."""
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(original.vertices.detach().cpu().double().numpy()).query(vertices.detach().cpu().double().numpy())
    editable = torch.from_numpy(~original.frozen.cpu().numpy()[nearest]).to(faces.device)
    return editable[faces].any(dim=1)


def near_region(mesh: SurfaceMesh) -> tuple[SurfaceMesh, torch.Tensor]:
    """The faces of `mesh` whose bounding boxes overlap the box of its region (the faces with
    an editable vertex), and the vertex ids (U,) they keep: every face a region face can cross
    or share an edge with, found in one O(F) pass, so a small edit of a large asset is judged
    on its neighbourhood."""
    corners = mesh.vertices[mesh.faces]
    low, high = corners.amin(dim=1), corners.amax(dim=1)
    region = ~mesh.frozen[mesh.faces].all(dim=1)
    region_low, region_high = low[region].amin(dim=0), high[region].amax(dim=0)
    near = ((high >= region_low) & (low <= region_high)).all(dim=1)
    used = torch.unique(mesh.faces[near])
    return sub_mesh(mesh, near), used


def _near_regions(result: SurfaceMesh, original: SurfaceMesh) -> tuple[SurfaceMesh, SurfaceMesh]:
    """`near_region` of both meshes, the result's source indices renumbered into the original's part."""
    result_part, result_used = near_region(result)
    original_part, used = near_region(original)
    renumber = torch.full((original.num_vertices,), -1, dtype=torch.long, device=original.device)
    renumber[used] = torch.arange(len(used), device=original.device)
    source = result_part.vertex_attrs.get(SOURCE, result_used)
    result_part.vertex_attrs[SOURCE] = torch.where(source >= 0, renumber[source.clamp(min=0)], -1)
    return result_part, original_part


def _fraction(flags: torch.Tensor) -> float:
    return float(flags.double().mean()) if flags.numel() else 0.0


def min_corner_angles(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(F,) float smallest corner angle of every face, in degrees (0 on degenerate faces)."""
    p = triangle_corners(vertices, faces)
    smallest = None
    for k in range(3):
        a, b = p[(k + 1) % 3] - p[k], p[(k + 2) % 3] - p[k]
        cosine = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1)).clamp(min=torch.finfo(a.dtype).tiny)
        angle = torch.rad2deg(torch.arccos(cosine.clamp(-1.0, 1.0)))
        smallest = angle if smallest is None else torch.minimum(smallest, angle)
    return smallest


def dihedral_angles(vertices: torch.Tensor, faces: torch.Tensor, region: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Angle (E,) in degrees between the normals of each interior edge's faces (0 = flat; 0 on
    boundary edges), the edges (E, 2), and (E,) bool: the edge has a face in `region`."""
    adj = build_adjacency(faces, vertices.shape[0])
    normals = face_normals(vertices, faces)
    pair = adj.edge_faces.clamp(min=0)
    interior = (adj.edge_faces >= 0).all(dim=1)
    cosine = (normals[pair[:, 0]] * normals[pair[:, 1]]).sum(-1).clamp(-1.0, 1.0)
    angles = torch.where(interior, torch.rad2deg(torch.arccos(cosine)), torch.zeros_like(cosine))
    return angles, adj.edges, interior & region[pair].any(dim=1)


def sharpest_region_edge(num_vertices: int, angles: torch.Tensor, edges: torch.Tensor, edge_region: torch.Tensor,
                         frozen: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(V,) the largest dihedral among each vertex's region edges, and (V,) bool: the vertex is
    frozen and on a region edge (the selection's border)."""
    ends, values = edges[edge_region], angles[edge_region]
    sharpest = angles.new_zeros(num_vertices)
    for k in range(2):
        sharpest = sharpest.scatter_reduce(0, ends[:, k], values, "amax")
    border = torch.zeros(num_vertices, dtype=torch.bool, device=frozen.device)
    border[ends.reshape(-1)] = True
    return sharpest, border & frozen


def seam_ridge(result: SurfaceMesh, angles: torch.Tensor, edges: torch.Tensor, edge_region: torch.Tensor,
               original: SurfaceMesh) -> float:
    """p95 over border edges of max(0, dihedral − the input's sharpest region edge at the edge's
    kept endpoint(s))."""
    region_in = ~original.frozen[original.faces].all(dim=1)
    angles_in, edges_in, edge_region_in = dihedral_angles(original.vertices.detach().double(), original.faces, region_in)
    sharpest_in, _ = sharpest_region_edge(original.num_vertices, angles_in, edges_in, edge_region_in, original.frozen)
    border = edge_region & result.frozen[edges].any(dim=1)
    if not border.any():
        return 0.0
    source = result.vertex_attrs.get(SOURCE, torch.arange(result.num_vertices, device=result.device))
    ends = edges[border]
    kept = result.frozen[ends]
    reference = torch.where(kept, sharpest_in[source[ends].clamp(min=0)], torch.zeros_like(angles[border])[:, None]).amax(dim=1)
    increase = (angles[border] - reference).clamp(min=0.0)
    return float(torch.quantile(increase, RIDGE_PERCENTILE))


# --------------------------------------------------------------------------- self-intersections


def self_intersecting_faces(vertices: torch.Tensor, faces: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
    """(F,) bool: faces that cross another face, tested for every pair with a face in `region`.

    Faces sharing an edge never count (a fold between them is a dihedral, see
    `dihedral_angles`); faces sharing one vertex count when an edge of one crosses the other
    away from that vertex; other pairs when the closed triangles overlap (separating axes).
    """
    return _flags(*intersecting_pairs(vertices, faces, region), faces.shape[0])


def intersecting_pairs(vertices: torch.Tensor, faces: torch.Tensor, region: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The crossing face pairs (P,), (P,) of `self_intersecting_faces`, first < second."""
    first, second = candidate_pairs(vertices, faces, region)
    hits = [pairs_intersect(vertices, faces[a], faces[b]) for a, b in zip(first.split(PAIR_CHUNK), second.split(PAIR_CHUNK))]
    hit = torch.cat(hits) if hits else torch.zeros(0, dtype=torch.bool, device=faces.device)
    return first[hit], second[hit]


def candidate_pairs(vertices: torch.Tensor, faces: torch.Tensor, region: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Face pairs (P,), (P,) int64 with overlapping bounding boxes and a face in `region`,
    from a uniform grid over the region's bounding box; each pair once, first < second."""
    corners = vertices[faces]
    low, high = corners.amin(dim=1), corners.amax(dim=1)
    region_low, region_high = low[region].amin(dim=0), high[region].amax(dim=0)
    near = ((high >= region_low) & (low <= region_high)).all(dim=1)
    ids = torch.nonzero(near).squeeze(1)
    cell = float((high - low)[region].amax(dim=1).median()) * CELL_SIZE_FACES
    first_cell = torch.floor((low[ids].clamp(min=region_low) - region_low) / cell).long()
    last_cell = torch.floor((high[ids].clamp(max=region_high) - region_low) / cell).long()
    span = last_cell - first_cell + 1
    grid = torch.floor((region_high - region_low) / cell).long() + 1
    counts = span.prod(dim=1)
    owner = torch.repeat_interleave(torch.arange(ids.numel(), device=ids.device), counts)
    local = torch.arange(owner.numel(), device=ids.device) - (counts.cumsum(0) - counts)[owner]
    sx, sy = span[owner, 0], span[owner, 1]
    offset = torch.stack((local % sx, (local // sx) % sy, local // (sx * sy)), dim=1)
    cells = first_cell[owner] + offset
    key = (cells[:, 0] * grid[1] + cells[:, 1]) * grid[2] + cells[:, 2]
    key, order = torch.sort(key, stable=True)
    member = ids[owner[order]]
    _, size = torch.unique_consecutive(key, return_counts=True)
    start = size.cumsum(0) - size
    pair_counts = size * size
    group = torch.repeat_interleave(torch.arange(size.numel(), device=ids.device), pair_counts)
    within = torch.arange(group.numel(), device=ids.device) - (pair_counts.cumsum(0) - pair_counts)[group]
    a = member[start[group] + within // size[group]]
    b = member[start[group] + within % size[group]]
    keep = (a < b) & (region[a] | region[b])
    keep &= ((low[a] <= high[b]) & (low[b] <= high[a])).all(dim=1)
    unique = torch.unique(a[keep] * faces.shape[0] + b[keep])
    return unique // faces.shape[0], unique % faces.shape[0]


def pairs_intersect(vertices: torch.Tensor, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """(P,) bool for face pairs given as (P, 3) vertex triples; see `self_intersecting_faces`."""
    shared = (first[:, :, None] == second[:, None, :])
    shared_count = shared.sum(dim=(1, 2))
    p, q = vertices[first], vertices[second]
    result = torch.zeros(first.shape[0], dtype=torch.bool, device=first.device)
    apart = shared_count == 0
    if apart.any():
        result[apart] = triangles_overlap(p[apart], q[apart])
    one = shared_count == 1
    if one.any():
        result[one] = _cross_beyond_shared_vertex(p[one], q[one], shared[one])
    return result


def triangles_overlap(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """(P,) bool: closed triangles p and q (P, 3, 3) meet: no gap wider than OVERLAP_TOLERANCE
    of their size on any of the 17 candidate separating axes (both normals, the 9 edge-edge
    crosses and the 6 in-plane edge normals, which settle coplanar pairs)."""
    ep, eq = p.roll(-1, dims=1) - p, q.roll(-1, dims=1) - q
    np_ = torch.linalg.cross(ep[:, 0], ep[:, 1])[:, None]
    nq = torch.linalg.cross(eq[:, 0], eq[:, 1])[:, None]
    crosses = torch.linalg.cross(ep[:, :, None].expand(-1, 3, 3, 3), eq[:, None].expand(-1, 3, 3, 3)).flatten(1, 2)
    in_plane = torch.cat((torch.linalg.cross(np_.expand(-1, 3, 3), ep), torch.linalg.cross(nq.expand(-1, 3, 3), eq)), dim=1)
    axes = torch.cat((np_, nq, crosses, in_plane), dim=1)
    axes = axes / axes.norm(dim=-1, keepdim=True).clamp(min=torch.finfo(axes.dtype).tiny)
    proj_p, proj_q = torch.einsum("pak,pvk->pav", axes, p), torch.einsum("pak,pvk->pav", axes, q)
    overlap = torch.minimum(proj_p.amax(-1), proj_q.amax(-1)) - torch.maximum(proj_p.amin(-1), proj_q.amin(-1))
    scale = torch.cat((ep, eq), dim=1).norm(dim=-1).amax(dim=1, keepdim=True)
    return (overlap >= -OVERLAP_TOLERANCE * scale).all(dim=1)


def _cross_beyond_shared_vertex(p: torch.Tensor, q: torch.Tensor, shared: torch.Tensor) -> torch.Tensor:
    """(P,) bool for triangles sharing exactly one corner: the edge of either one facing the
    shared corner crosses the other triangle."""
    corner_p = shared.any(dim=2).long().argmax(dim=1)
    corner_q = shared.any(dim=1).long().argmax(dim=1)
    return _segment_hits(_opposite_edge(p, corner_p), q) | _segment_hits(_opposite_edge(q, corner_q), p)


def _opposite_edge(tri: torch.Tensor, corner: torch.Tensor) -> torch.Tensor:
    """(P, 2, 3) the edge of each (P, 3, 3) triangle that does not touch `corner` (P,)."""
    rows = torch.arange(tri.shape[0], device=tri.device)
    return torch.stack((tri[rows, (corner + 1) % 3], tri[rows, (corner + 2) % 3]), dim=1)


def _segment_hits(segment: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """(P,) bool: segments (P, 2, 3) pass strictly through triangles (P, 3, 3) (Möller–Trumbore)."""
    origin, direction = segment[:, 0], segment[:, 1] - segment[:, 0]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    h = torch.linalg.cross(direction, e2)
    det = (e1 * h).sum(-1)
    ok = det.abs() > torch.finfo(det.dtype).eps * (e1.norm(dim=-1) * h.norm(dim=-1)).clamp(min=torch.finfo(det.dtype).tiny)
    inv = 1.0 / torch.where(ok, det, torch.ones_like(det))
    s = origin - tri[:, 0]
    u = (s * h).sum(-1) * inv
    qv = torch.linalg.cross(s, e1)
    v = (direction * qv).sum(-1) * inv
    t = (e2 * qv).sum(-1) * inv
    eps = OVERLAP_TOLERANCE
    return ok & (u > eps) & (v > eps) & (u + v < 1 - eps) & (t > eps) & (t < 1 - eps)


def out_of_bounds(figures: dict, bounds: dict) -> list[str]:
    """One line per figure outside its bounds ((low, high), either None for open); figures that
    are missing or None (e.g. a texel-density ratio without kept faces) are not judged."""
    failures = []
    for name, (low, high) in bounds.items():
        value = figures.get(name)
        if value is None or math.isnan(value):
            continue
        if low is not None and value < low:
            failures.append(f"{name} {value:.4g} < {low:g}")
        elif high is not None and value > high:
            failures.append(f"{name} {value:.4g} > {high:g}")
    return failures


# --------------------------------------------------------------------------- subdivision cages


def cage_figures(counts: np.ndarray, indices: np.ndarray, region: np.ndarray, input_counts: np.ndarray,
                 input_indices: np.ndarray, input_region: np.ndarray) -> dict:
    """Figures of an edited subdivision cage's region (polygons `region` (F,) bool of the cage
    counts/indices) against the input's (`input_region` of input_counts/indices):

    * cage_quads: the share of the region's polygons that are quads (input_cage_quads);
    * cage_extraordinary: the share of the region's points off the regular valence (4 inside,
      3 on a boundary), where a Catmull–Clark surface is least smooth (input_cage_extraordinary);
    * cage_polygons_ratio: the region's polygons after over before;
    * cage_open_edges: region edges one polygon uses that two used in the input (cracks,
      T-junctions)."""
    after, before = _cage_region(counts, indices, region), _cage_region(input_counts, input_indices, input_region)
    open_after = set(map(tuple, after["open"])) - set(map(tuple, before["open"]))
    return {
        "cage_quads": after["quads"],
        "input_cage_quads": before["quads"],
        "cage_extraordinary": after["extraordinary"],
        "input_cage_extraordinary": before["extraordinary"],
        "cage_polygons_ratio": float(region.sum()) / max(int(input_region.sum()), 1),
        "cage_open_edges": len(open_after),
    }


def _cage_region(counts: np.ndarray, indices: np.ndarray, region: np.ndarray) -> dict:
    counts, indices = np.asarray(counts, dtype=np.int64), np.asarray(indices, dtype=np.int64)
    corner_face = np.repeat(np.arange(len(counts)), counts)
    starts = (np.cumsum(counts) - counts)[corner_face]
    next_corner = starts + (np.arange(len(indices)) - starts + 1) % counts[corner_face]
    num_points = int(indices.max()) + 1
    edges, corner_edge, uses = corner_edges(indices, next_corner, num_points)
    valence = np.bincount(edges.ravel(), minlength=num_points)
    boundary = np.zeros(num_points, dtype=bool)
    boundary[edges[uses == 1].ravel()] = True
    points = np.unique(indices[region[corner_face]])
    regular = np.where(boundary, 3, 4)
    region_edges = np.unique(corner_edge[region[corner_face]])
    return {"quads": float((counts[region] == 4).mean()) if region.any() else 1.0,
            "extraordinary": float((valence[points] != regular[points]).mean()) if len(points) else 0.0,
            "open": edges[region_edges[uses[region_edges] == 1]]}

"""Subdivision surfaces as sparse linear maps of their cage: OpenSubdiv's Catmull–Clark and
bilinear rules (uniform crease method), refined level by level, with limit positions.

A cage is polygons (counts (F,), indices (C,) into N points). `refine` returns a `Refinement`:
a sparse stencil S (R × N) with refined_points = S @ cage_points, and the refined quads. Every
rule is linear in the cage, so gradients reach the cage through Sᵀ, and a refined point whose
stencil row touches no moved cage point keeps its bits.

Rules, per level (OpenSubdiv's Sdc, Catmark scheme):
- face point: the mean of the face's vertices;
- edge point: (a + b + f₀ + f₁) / 4 on smooth edges, (a + b) / 2 on boundary edges and edges of
  sharpness ≥ 1, the blend of both by the sharpness s on 0 < s < 1;
- vertex point by the vertex's rule (the count of incident edges with sharpness > 0, boundary
  edges infinitely sharp, and the vertex's own sharpness): smooth ((n − 2) v + Σ neighbours / n
  + Σ face points / n) / n, crease (a + 6 v + b) / 8 along its two sharp edges, corner v; where
  the rule of the next level differs, the two masks are blended by the features' fractional
  sharpness;
- sharpness drops by one per level (the uniform method); INFINITE_SHARPNESS stays.
Limit positions of the last level (all quads): smooth (n² v + 4 Σ edge neighbours + Σ diagonal
neighbours) / (n (n + 5)), crease (a + 4 v + b) / 6, corner v.

Face-varying data (texture coordinates) refines on its own topology, each corner's value id as
its vertex: seams are boundaries there, and `FaceVarying` says which of its vertices are
sharpened (USD's faceVaryingLinearInterpolation).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.sparse import coo_matrix, csr_matrix, identity, vstack

from magicclay.mesh.surface import SurfaceMesh

CATMULL_CLARK = "catmullClark"
BILINEAR = "bilinear"
NONE = "none"
LOOP = "loop"
SCHEMES = (NONE, CATMULL_CLARK, LOOP, BILINEAR)
EDGE_ONLY = "edgeOnly"
EDGE_AND_CORNER = "edgeAndCorner"
BOUNDARY_NONE = "none"
BOUNDARIES = (BOUNDARY_NONE, EDGE_ONLY, EDGE_AND_CORNER)
FACE_VARYING = ("none", "cornersOnly", "cornersPlus1", "cornersPlus2", "boundaries", "all")
TRIANGLE_RULES = (CATMULL_CLARK, "smooth")
# OpenSubdiv's Sdc::Crease::SHARPNESS_INFINITE: a feature this sharp stays sharp at every level.
INFINITE_SHARPNESS = 10.0

# Vertex rules, in the order of their masks' columns below.
SMOOTH, CREASE, CORNER = 0, 1, 2


@dataclass(frozen=True, eq=False)
class SubdivisionRules:
    """How a cage subdivides (USD's UsdGeomMesh subdivision attributes).

    crease_edges (K, 2) point ids with crease_sharpness (K,); corners (J,) point ids with
    corner_sharpness (J,); holes (H,) face ids, whose refined faces are left out.
    """

    scheme: str = CATMULL_CLARK
    interpolate_boundary: str = EDGE_AND_CORNER
    face_varying: str = "cornersPlus1"
    triangle_rule: str = CATMULL_CLARK
    crease_edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    crease_sharpness: np.ndarray = field(default_factory=lambda: np.zeros(0))
    corners: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    corner_sharpness: np.ndarray = field(default_factory=lambda: np.zeros(0))
    holes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def subdivided(self) -> bool:
        return self.scheme != NONE


@dataclass
class Refinement:
    """stencil (R, N) csr float64: refined points = stencil @ cage points; quads (Q, 4) int64
    refined point ids, wound as their cage faces; quad_face (Q,) the cage face each lies in."""

    stencil: csr_matrix
    quads: np.ndarray
    quad_face: np.ndarray

    @property
    def triangles(self) -> np.ndarray:
        """(2Q, 3) the quads split along their 0–2 diagonal, both halves of quad q at 2q, 2q + 1."""
        return self.quads[:, [0, 1, 2, 0, 2, 3]].reshape(-1, 3)

    @property
    def triangle_face(self) -> np.ndarray:
        return np.repeat(self.quad_face, 2)


class _Level:
    """One level's topology and sharpness: polygons, their edges, and what is sharp.

    edge_sharpness (E,) over `edges` (boundary edges INFINITE_SHARPNESS), vertex_sharpness (V,),
    hole (F,) bool, face_of_origin (F,) the cage face each face lies in."""

    def __init__(self, counts: np.ndarray, indices: np.ndarray, num_vertices: int, hole: np.ndarray,
                 face_of_origin: np.ndarray):
        self.counts, self.indices, self.num_vertices = counts, indices, num_vertices
        self.hole, self.face_of_origin = hole, face_of_origin
        self.corner_face = np.repeat(np.arange(len(counts)), counts)
        starts = (np.cumsum(counts) - counts)[self.corner_face]
        position = np.arange(len(indices)) - starts
        size = counts[self.corner_face]
        self.next_corner = starts + (position + 1) % size
        self.prev_corner = starts + (position - 1) % size
        self.edges, self.corner_edge, self.edge_faces = corner_edges(indices, self.next_corner, num_vertices)
        self.edge_sharpness = np.where(self.edge_faces == 1, INFINITE_SHARPNESS, 0.0)
        self.vertex_sharpness = np.zeros(num_vertices)


def corner_edges(indices: np.ndarray, next_corner: np.ndarray, num_vertices: int):
    """(edges (E, 2) sorted point pairs, corner_edge (C,) the edge from each corner to the next,
    edge_faces (E,) how many corners use each edge)."""
    pairs = np.sort(np.stack([indices, indices[next_corner]], axis=1), axis=1)
    keys = pairs[:, 0] * num_vertices + pairs[:, 1]
    unique, corner_edge = np.unique(keys, return_inverse=True)
    edges = np.stack([unique // num_vertices, unique % num_vertices], axis=1)
    return edges, corner_edge.ravel(), np.bincount(corner_edge.ravel(), minlength=len(unique))


def polygon_edges(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """(E, 2) int64 the edges of polygons (counts (F,), indices (C,)) as sorted point pairs."""
    counts, indices = np.asarray(counts, dtype=np.int64), np.asarray(indices, dtype=np.int64)
    num_points = int(indices.max()) + 1 if len(indices) else 0
    return _Level(counts, indices, num_points, np.zeros(len(counts), dtype=bool), np.arange(len(counts))).edges


def edge_ids(edges: np.ndarray, pairs: np.ndarray, num_vertices: int) -> np.ndarray:
    """(K,) the id in sorted `edges` (E, 2) of each point pair (K, 2); -1 where it is no edge."""
    if not len(edges):
        return np.full(len(pairs), -1)
    keys = edges[:, 0] * num_vertices + edges[:, 1]
    ordered = np.sort(pairs, axis=1)
    wanted = ordered[:, 0] * num_vertices + ordered[:, 1]
    found = np.searchsorted(keys, wanted).clip(max=len(keys) - 1)
    return np.where(keys[found] == wanted, found, -1)


class TopologyError(ValueError):
    """The cage cannot be subdivided (a non-manifold edge, a crease on no edge)."""


def check_cage(counts: np.ndarray, indices: np.ndarray, num_points: int, rules: SubdivisionRules) -> None:
    """Raise TopologyError where the cage cannot be subdivided: an edge of more than two faces, a
    crease along no edge."""
    _first_level(np.asarray(counts, dtype=np.int64), np.asarray(indices, dtype=np.int64), num_points, rules)


def refine(counts: np.ndarray, indices: np.ndarray, num_points: int, rules: SubdivisionRules, levels: int,
           limit: bool = True) -> Refinement:
    """The cage (counts (F,), indices (C,) into num_points points) refined `levels` times by
    `rules`, at its limit positions when `limit` (Catmull–Clark)."""
    level = _first_level(np.asarray(counts, dtype=np.int64), np.asarray(indices, dtype=np.int64), num_points, rules)
    return _refined(level, rules.scheme, levels, limit)


def refine_face_varying(counts: np.ndarray, indices: np.ndarray, num_points: int, value_ids: np.ndarray, num_values: int,
                        rules: SubdivisionRules, levels: int, limit: bool = True) -> Refinement:
    """Face-varying data of the cage refined as `refine` refines its points: `value_ids` (C,) is
    the value each corner looks up (of num_values). The stencil maps the values to the refined
    values; the quads (in `refine`'s order) index those.

    The data refines on its own topology, one vertex per (point, value) pair, so a seam (corners
    of one point with different values) is a boundary there. Inside a region of one value the
    cage's creases and corners apply; `rules.face_varying` says which boundary values are pinned
    (OpenSubdiv's FVarLinearInterpolation): none pins none, cornersOnly values of one face,
    cornersPlus1 also every value of a point with three or more values and the two of a point with
    two where an infinitely sharp crease runs inside, cornersPlus2 also darts and both values where
    one is of a single face, boundaries every boundary value, all refines bilinearly."""
    counts, indices = np.asarray(counts, dtype=np.int64), np.asarray(indices, dtype=np.int64)
    cage = _first_level(counts, indices, num_points, rules)
    pairs, corner_pair = np.unique(np.stack([indices, np.asarray(value_ids, dtype=np.int64)], axis=1), axis=0, return_inverse=True)
    corner_pair = corner_pair.ravel()
    level = _Level(counts, corner_pair, len(pairs), cage.hole, cage.face_of_origin)
    inherited = cage.edge_sharpness[cage.corner_edge]
    edge_of_corner = level.corner_edge
    np.maximum.at(level.edge_sharpness, edge_of_corner, inherited)
    level.vertex_sharpness[:] = cage.vertex_sharpness[pairs[:, 0]]
    level.vertex_sharpness[_pinned_values(level, cage, pairs, rules.face_varying)] = INFINITE_SHARPNESS
    scheme = BILINEAR if rules.face_varying == "all" or rules.scheme == BILINEAR else rules.scheme
    refined = _refined(level, scheme, levels, limit)
    values = coo_matrix((np.ones(len(pairs)), (np.arange(len(pairs)), pairs[:, 1])), shape=(len(pairs), num_values))
    return Refinement(stencil=(refined.stencil @ values).tocsr(), quads=refined.quads, quad_face=refined.quad_face)


def _pinned_values(level: _Level, cage: _Level, pairs: np.ndarray, mode: str) -> np.ndarray:
    """(U,) bool: the face-varying values `mode` makes corners (see refine_face_varying)."""
    U = level.num_vertices
    point = pairs[:, 0]
    siblings = np.bincount(point, minlength=cage.num_vertices)[point]
    faces = np.bincount(level.indices, minlength=U)
    boundary = np.zeros(U, dtype=bool)
    boundary[level.edges[level.edge_faces == 1].ravel()] = True
    pinned = np.zeros(U, dtype=bool)
    if mode in ("boundaries", "all"):
        return boundary
    if mode == "none":
        return pinned
    pinned |= faces == 1
    if mode in ("cornersPlus1", "cornersPlus2"):
        pinned |= siblings > 2
        infinite = level.edges[(level.edge_faces == 2) & (level.edge_sharpness >= INFINITE_SHARPNESS)].ravel()
        crossed = np.zeros(cage.num_vertices, dtype=bool)
        crossed[point[infinite]] = True
        pinned |= (siblings == 2) & crossed[point]
    if mode == "cornersPlus2":
        single = np.zeros(cage.num_vertices, dtype=bool)
        single[point[(faces == 1) & (siblings == 2)]] = True
        cage_boundary = np.zeros(cage.num_vertices, dtype=bool)
        cage_boundary[cage.edges[cage.edge_faces == 1].ravel()] = True
        pinned |= ((siblings == 2) & single[point]) | ((siblings == 1) & boundary & ~cage_boundary[point])
    return pinned


def _refined(level: _Level, scheme: str, levels: int, limit: bool) -> Refinement:
    stencil = identity(level.num_vertices, format="csr")
    for _ in range(levels):
        child, level = _subdivide(level, scheme)
        stencil = child @ stencil
    if limit and scheme == CATMULL_CLARK and levels > 0:
        stencil = _limit_masks(level) @ stencil
    keep = ~level.hole
    quads = level.indices.reshape(-1, 4) if levels > 0 else _as_quads(level)
    return Refinement(stencil=stencil.tocsr(), quads=quads[keep], quad_face=level.face_of_origin[keep])


def _as_quads(level: _Level) -> np.ndarray:
    if not (level.counts == 4).all():
        raise TopologyError("zero levels of refinement give quads only for an all-quad cage")
    return level.indices.reshape(-1, 4)


def _first_level(counts, indices, num_points, rules: SubdivisionRules) -> _Level:
    hole = np.zeros(len(counts), dtype=bool)
    hole[np.asarray(rules.holes, dtype=np.int64)] = True
    level = _Level(counts, indices, num_points, hole, np.arange(len(counts)))
    if (level.edge_faces > 2).any():
        bad = level.edges[np.argmax(level.edge_faces > 2)]
        raise TopologyError(f"edge {int(bad[0])}-{int(bad[1])} is shared by {int(level.edge_faces.max())} faces (non-manifold)")
    if len(rules.crease_edges):
        ids = edge_ids(level.edges, np.asarray(rules.crease_edges, dtype=np.int64), num_points)
        if (ids < 0).any():
            bad = np.asarray(rules.crease_edges)[np.argmax(ids < 0)]
            raise TopologyError(f"crease {int(bad[0])}-{int(bad[1])} is not an edge of the mesh")
        np.maximum.at(level.edge_sharpness, ids, np.asarray(rules.crease_sharpness, dtype=np.float64))
    if len(rules.corners):
        np.maximum.at(level.vertex_sharpness, np.asarray(rules.corners, dtype=np.int64),
                      np.asarray(rules.corner_sharpness, dtype=np.float64))
    if rules.interpolate_boundary == EDGE_AND_CORNER:
        # A boundary vertex of one face is a corner of the surface.
        boundary = np.zeros(num_points, dtype=bool)
        boundary[level.edges[level.edge_faces == 1].ravel()] = True
        level.vertex_sharpness[boundary & (np.bincount(indices, minlength=num_points) == 1)] = INFINITE_SHARPNESS
    np.minimum(level.edge_sharpness, INFINITE_SHARPNESS, out=level.edge_sharpness)
    np.minimum(level.vertex_sharpness, INFINITE_SHARPNESS, out=level.vertex_sharpness)
    return level


def decremented(sharpness: np.ndarray) -> np.ndarray:
    """The uniform crease method: one less per level, infinite stays infinite."""
    return np.where(sharpness >= INFINITE_SHARPNESS, INFINITE_SHARPNESS, np.maximum(sharpness - 1.0, 0.0))


def _subdivide(level: _Level, scheme: str) -> tuple[csr_matrix, _Level]:
    """(child points as a (V + E + F) × V matrix of this level's points, the child level).
    Child points: the vertex points first (vertex v stays v), then edge points, then face points."""
    V, E, F = level.num_vertices, len(level.edges), len(level.counts)
    face_points = coo_matrix((1.0 / level.counts[level.corner_face], (level.corner_face, level.indices)), shape=(F, V)).tocsr()
    if scheme == BILINEAR:
        vertex_points, edge_points = identity(V, format="csr"), _edge_midpoints(level)
    else:
        vertex_points, edge_points = _vertex_points(level, face_points), _edge_points(level, face_points)
    child = vstack([vertex_points, edge_points, face_points]).tocsr()
    # Child quad of corner c: its vertex, the edge point toward the next corner, the face point,
    # the edge point from the previous corner (the parent's winding).
    quads = np.stack([level.indices, V + level.corner_edge, V + E + level.corner_face, V + level.corner_edge[level.prev_corner]],
                     axis=1)
    child_level = _Level(np.full(len(level.indices), 4, dtype=np.int64), quads.ravel(), V + E + F,
                         level.hole[level.corner_face], level.face_of_origin[level.corner_face])
    # The halves of a parent edge take its decremented sharpness; edges inside faces are smooth.
    halves = np.concatenate([quads[:, [0, 1]], quads[:, [0, 3]]])
    parent = decremented(level.edge_sharpness)
    child_level.edge_sharpness[edge_ids(child_level.edges, halves, V + E + F)] = np.concatenate(
        [parent[level.corner_edge], parent[level.corner_edge[level.prev_corner]]])
    child_level.vertex_sharpness[:V] = decremented(level.vertex_sharpness)
    return child, child_level


def _edge_midpoints(level: _Level) -> csr_matrix:
    E, V = len(level.edges), level.num_vertices
    rows = np.repeat(np.arange(E), 2)
    return coo_matrix((np.full(2 * E, 0.5), (rows, level.edges.ravel())), shape=(E, V)).tocsr()


def _edge_points(level: _Level, face_points: csr_matrix) -> csr_matrix:
    """Smooth edges (a + b + f₀ + f₁) / 4, sharp (a + b) / 2, blended by 0 < s < 1."""
    E = len(level.edges)
    sharp = np.clip(level.edge_sharpness, 0.0, 1.0)
    ends = _edge_midpoints(level)
    faces = coo_matrix((np.ones(len(level.indices)), (level.corner_edge, level.corner_face)), shape=(E, len(level.counts))).tocsr()
    smooth = 0.5 * ends + 0.25 * (faces @ face_points)
    return (_diagonal(1.0 - sharp) @ smooth + _diagonal(sharp) @ ends).tocsr()


def _rules(level: _Level, edge_sharpness: np.ndarray, vertex_sharpness: np.ndarray) -> np.ndarray:
    """(V,) each vertex's rule for the given sharpness: corner with a sharp vertex or three or
    more sharp edges, crease with two, smooth otherwise (one is a dart, which is smooth)."""
    sharp_edges = np.bincount(level.edges[edge_sharpness > 0].ravel(), minlength=level.num_vertices)
    rule = np.where(sharp_edges == 2, CREASE, SMOOTH)
    return np.where((vertex_sharpness > 0) | (sharp_edges > 2), CORNER, rule)


def _vertex_points(level: _Level, face_points: csr_matrix) -> csr_matrix:
    """Each vertex by its rule; where the next level's rule differs (a semi-sharp feature fades),
    p · this level's mask + (1 − p) · the next level's, p its fractional weight."""
    V = level.num_vertices
    child_edges, child_vertices = decremented(level.edge_sharpness), decremented(level.vertex_sharpness)
    parent_rule = _rules(level, level.edge_sharpness, level.vertex_sharpness)
    child_rule = _rules(level, child_edges, child_vertices)
    changed = parent_rule != child_rule
    p = np.where(changed, _fractional_weight(level, child_vertices), 1.0)
    smooth = _smooth_masks(level, face_points)
    parent = _by_rule(level, parent_rule, smooth, level.edge_sharpness, 0.75, 0.125)
    child = _by_rule(level, child_rule, smooth, child_edges, 0.75, 0.125)
    return (_diagonal(p) @ parent + _diagonal(1.0 - p) @ child).tocsr()


def _diagonal(weights: np.ndarray) -> coo_matrix:
    rows = np.arange(len(weights))
    return coo_matrix((weights, (rows, rows)), shape=(len(weights), len(weights)))


def _by_rule(level: _Level, rule: np.ndarray, smooth: csr_matrix, edge_sharpness: np.ndarray, own: float,
             along: float) -> csr_matrix:
    """Each vertex's row of `smooth`, of the crease mask own · v + along · (a + b) across its edges
    sharp in `edge_sharpness`, or of the corner mask v, as `rule` (V,) says."""
    V = level.num_vertices
    sharp = level.edges[edge_sharpness > 0]
    a, b = sharp[:, 0], sharp[:, 1]
    crease = own * identity(V) + coo_matrix((np.full(2 * len(sharp), along), (np.r_[a, b], np.r_[b, a])), shape=(V, V))
    pick = lambda r: _diagonal((rule == r).astype(np.float64))
    return (pick(SMOOTH) @ smooth + pick(CREASE) @ crease + pick(CORNER) @ identity(V)).tocsr()


def _fractional_weight(level: _Level, child_vertices: np.ndarray) -> np.ndarray:
    """(V,) OpenSubdiv's fractional weight (uniform creasing): the mean sharpness, at most 1, of
    the vertex's features that are sharp at this level and smooth at the next — itself, and its
    incident edges of sharpness in (0, 1]; 0 where there is none."""
    V = level.num_vertices
    fading = (level.edge_sharpness > 0) & (level.edge_sharpness <= 1.0)
    ends = level.edges[fading].ravel()
    total = np.bincount(ends, weights=np.repeat(level.edge_sharpness[fading], 2), minlength=V).astype(np.float64)
    count = np.bincount(ends, minlength=V).astype(np.float64)
    own = (level.vertex_sharpness > 0) & (child_vertices <= 0)
    total += np.where(own, level.vertex_sharpness, 0.0)
    count += own
    return np.minimum(np.divide(total, count, out=np.zeros(V), where=count > 0), 1.0)


def _valence(level: _Level) -> np.ndarray:
    return np.bincount(level.edges.ravel(), minlength=level.num_vertices).astype(np.float64)


def _smooth_masks(level: _Level, face_points: csr_matrix) -> csr_matrix:
    """((n − 2) v + Σ neighbours / n + Σ face points / n) / n for every vertex of valence n."""
    V = level.num_vertices
    n = np.maximum(_valence(level), 1.0)
    a, b = level.edges[:, 0], level.edges[:, 1]
    neighbours = coo_matrix((np.r_[1.0 / n[a] ** 2, 1.0 / n[b] ** 2], (np.r_[a, b], np.r_[b, a])), shape=(V, V))
    faces = coo_matrix((1.0 / n[level.indices] ** 2, (level.indices, level.corner_face)), shape=(V, len(level.counts)))
    own = coo_matrix(((n - 2.0) / n, (np.arange(V), np.arange(V))), shape=(V, V))
    return (own + neighbours + faces @ face_points).tocsr()


def _limit_masks(level: _Level) -> csr_matrix:
    """Limit positions of an all-quad level's vertices by their rules: smooth (n² v + 4 Σ edge
    neighbours + Σ diagonal neighbours) / (n (n + 5)), crease (a + 4 v + b) / 6, corner v; a
    smooth vertex of valence 2 takes the corner mask. Those closed forms hold where the rule
    stays as it is; interior vertices whose rule has no closed form (a dart, a sharp feature still
    fading) take the limit of their own ring instead (`_ring_limit`)."""
    V = level.num_vertices
    valence = _valence(level)
    rule = _rules(level, level.edge_sharpness, level.vertex_sharpness)
    rule = np.where((rule == SMOOTH) & (valence <= 2), CORNER, rule)
    n = np.maximum(valence, 1.0)
    scale = 1.0 / (n * (n + 5.0))
    a, b = level.edges[:, 0], level.edges[:, 1]
    edges = coo_matrix((np.r_[4.0 * scale[a], 4.0 * scale[b]], (np.r_[a, b], np.r_[b, a])), shape=(V, V))
    opposite = level.indices[level.next_corner[level.next_corner]]
    diagonals = coo_matrix((scale[level.indices], (level.indices, opposite)), shape=(V, V))
    smooth = (_diagonal(n * n * scale) + edges + diagonals).tocsr()
    closed = _by_rule(level, rule, smooth, level.edge_sharpness, 4.0 / 6.0, 1.0 / 6.0)
    special = _ring_limited(level)
    if not special.any():
        return closed
    rows, columns, weights = [], [], []
    corners_at = np.split(np.argsort(level.indices, kind="stable"), np.cumsum(np.bincount(level.indices, minlength=V))[:-1])
    for vertex in np.flatnonzero(special):
        ring, mask = _ring_limit(level, vertex, corners_at[vertex])
        rows.append(np.full(len(ring), vertex))
        columns.append(ring)
        weights.append(mask)
    ring_rows = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(columns))), shape=(V, V))
    return (_diagonal((~special).astype(np.float64)) @ closed + ring_rows).tocsr()


def _ring_limited(level: _Level) -> np.ndarray:
    """(V,) bool: interior vertices with one sharp edge (darts) or a finite sharpness left on
    themselves or an incident edge."""
    V = level.num_vertices
    s = level.edge_sharpness
    boundary = np.zeros(V, dtype=bool)
    boundary[level.edges[level.edge_faces == 1].ravel()] = True
    sharp_edges = np.bincount(level.edges[s > 0].ravel(), minlength=V)
    fading_edges = np.bincount(level.edges[(s > 0) & (s < INFINITE_SHARPNESS)].ravel(), minlength=V)
    fading = (fading_edges > 0) | ((level.vertex_sharpness > 0) & (level.vertex_sharpness < INFINITE_SHARPNESS))
    return ~boundary & (((sharp_edges == 1) & (level.vertex_sharpness <= 0)) | fading)


# Refinements of a vertex's ring after its rule has settled: the subdominant eigenvalue of a
# Catmull–Clark ring is at most about 0.6, so its row converges far below float precision.
RING_LIMIT_STEPS = 120


def _ring_limit(level: _Level, vertex: int, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ring point ids, limit weights) of an interior vertex of an all-quad level: its ring (the
    vertex, its n edge neighbours E and the n opposite corners D of its faces) maps to its own
    refinement by a (2n + 1)² matrix, so the limit is that ring's first row refined until the
    sharpness has run out, then taken to its fixed point."""
    ring_edges, diagonals = _ordered_ring(level, vertex, corners)
    n = len(ring_edges)
    edge_sharpness = level.edge_sharpness[edge_ids(level.edges, np.stack([np.full(n, vertex), ring_edges], 1), level.num_vertices)]
    vertex_sharpness = float(level.vertex_sharpness[vertex])
    steps = []
    while True:
        steps.append(_ring_matrix(n, edge_sharpness, vertex_sharpness))
        settled = np.all((edge_sharpness <= 0) | (edge_sharpness >= INFINITE_SHARPNESS))
        settled &= vertex_sharpness <= 0 or vertex_sharpness >= INFINITE_SHARPNESS
        if settled:
            break
        edge_sharpness, vertex_sharpness = decremented(edge_sharpness), float(decremented(np.array([vertex_sharpness]))[0])
    row = np.zeros(2 * n + 1)
    row[0] = 1.0
    for _ in range(RING_LIMIT_STEPS):
        row = row @ steps[-1]
    for step in reversed(steps[:-1]):
        row = row @ step
    return np.concatenate([[vertex], ring_edges, diagonals]), row


def _ordered_ring(level: _Level, vertex: int, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(E (n,), D (n,)): face i of the vertex is (vertex, E[i], D[i], E[i + 1]) in its winding."""
    after = level.indices[level.next_corner[corners]]
    before = level.indices[level.prev_corner[corners]]
    opposite = level.indices[level.next_corner[level.next_corner[corners]]]
    order, position = [0], {int(a): k for k, a in enumerate(after)}
    while len(order) < len(corners):
        order.append(position[int(before[order[-1]])])
    return after[order], opposite[order]


def _ring_matrix(n: int, edge_sharpness: np.ndarray, vertex_sharpness: float) -> np.ndarray:
    """One refinement of a vertex's ring [v, E₀…Eₙ₋₁, D₀…Dₙ₋₁] into its child's, the
    vertex's incident edges of `edge_sharpness` (n,), itself of `vertex_sharpness`."""
    size = 2 * n + 1
    v, e, d = 0, 1 + np.arange(n), 1 + n + np.arange(n)
    step = np.zeros((size, size))
    faces = np.zeros((n, size))
    for i in range(n):
        faces[i, [v, e[i], d[i], e[(i + 1) % n]]] += 0.25
    step[d] = faces
    for i in range(n):
        sharp = min(max(edge_sharpness[i], 0.0), 1.0)
        midpoint = np.zeros(size)
        midpoint[[v, e[i]]] = 0.5
        smooth = 0.5 * midpoint + 0.25 * (faces[i - 1] + faces[i])
        step[e[i]] = sharp * midpoint + (1.0 - sharp) * smooth
    child_edges, child_vertex = decremented(edge_sharpness), float(decremented(np.array([vertex_sharpness]))[0])
    parent = _ring_vertex_mask(n, faces, edge_sharpness, vertex_sharpness)
    child = _ring_vertex_mask(n, faces, child_edges, child_vertex)
    if _ring_rule(edge_sharpness, vertex_sharpness) == _ring_rule(child_edges, child_vertex):
        step[v] = parent
        return step
    fading = (edge_sharpness > 0) & (edge_sharpness <= 1.0)
    total = float(edge_sharpness[fading].sum()) + (vertex_sharpness if vertex_sharpness > 0 >= child_vertex else 0.0)
    count = int(fading.sum()) + int(vertex_sharpness > 0 >= child_vertex)
    p = min(total / count, 1.0) if count else 0.0
    step[v] = p * parent + (1.0 - p) * child
    return step


def _ring_rule(edge_sharpness: np.ndarray, vertex_sharpness: float) -> int:
    sharp = int((edge_sharpness > 0).sum())
    return CORNER if vertex_sharpness > 0 or sharp > 2 else (CREASE if sharp == 2 else SMOOTH)


def _ring_vertex_mask(n: int, faces: np.ndarray, edge_sharpness: np.ndarray, vertex_sharpness: float) -> np.ndarray:
    size = 2 * n + 1
    mask = np.zeros(size)
    rule = _ring_rule(edge_sharpness, vertex_sharpness)
    if rule == CORNER:
        mask[0] = 1.0
    elif rule == CREASE:
        mask[0] = 0.75
        mask[1 + np.flatnonzero(edge_sharpness > 0)] = 0.125
    else:
        mask[0] = (n - 2.0) / n
        mask[1: n + 1] = 1.0 / n**2
        mask += faces.sum(axis=0) / n**2
    return mask


@dataclass
class SubdivisionCage:
    """A subdivision surface's cage as an edit moves it.

    mesh: the cage as a SurfaceMesh (points, frozen mask, polygons fan-triangulated, attribute
    tables); counts (F,) and indices (C,) its polygons; edges (E, 2) int64 their edges;
    stencil (R, N): the limit surface of the whole cage, one row per vertex of the surface mesh
    an edit optimises (`Refinement.stencil`).
    """

    mesh: SurfaceMesh
    counts: np.ndarray
    indices: np.ndarray
    edges: np.ndarray
    stencil: csr_matrix

    def moving(self) -> np.ndarray:
        """(R,) bool: surface vertices whose stencil touches an editable cage point (the others
        never move)."""
        editable = (~self.mesh.frozen.cpu().numpy()).astype(np.float64)
        return (self.stencil @ editable) > 0


class _StencilProduct(torch.autograd.Function):
    """y = S x for a sparse S (R, M) and dense x (M, K); the gradient Sᵀ g is a second sparse product."""

    @staticmethod
    def forward(ctx, matrix: torch.Tensor, transpose: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        ctx.transpose = transpose
        return matrix @ x

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return None, None, ctx.transpose @ grad.contiguous()


@dataclass
class SparseStencil:
    """A stencil (or some of its rows and columns) as torch sparse tensors: calling it on points
    x (M, K) gives S x (R, K), differentiable in x."""

    matrix: torch.Tensor
    transpose: torch.Tensor

    @classmethod
    def of(cls, stencil: csr_matrix, dtype: torch.dtype, device) -> "SparseStencil":
        return cls(_sparse(stencil, dtype, device), _sparse(stencil.T, dtype, device))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return _StencilProduct.apply(self.matrix, self.transpose, x)


def _sparse(matrix, dtype: torch.dtype, device) -> torch.Tensor:
    """A torch CSR tensor of a scipy matrix: its products run 7x faster than a COO tensor's (a
    100k-polygon cage's limit surface and backward, one CPU thread: 0.19 s against 1.4 s)."""
    matrix = matrix.tocsr(copy=True)
    matrix.sum_duplicates()  # sorted, distinct column indices per row, as torch checks
    with warnings.catch_warnings():  # torch calls its CSR layout beta; its products are what we use
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(torch.from_numpy(matrix.indptr.astype(np.int64)), torch.from_numpy(matrix.indices.astype(np.int64)),
                                       torch.from_numpy(matrix.data), size=matrix.shape, dtype=dtype, device=device,
                                       check_invariants=True)

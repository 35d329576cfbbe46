"""Mapping an edited SurfaceMesh back onto the authored point/face layout of the input prim.

Frozen points keep their index and bits; points of the selected region that the edit removed
leave free slots that new vertices fill first; the rest is appended. Unselected polygons are
kept verbatim (quads stay quads) and come first, new triangles follow. A subdivision surface's
cage keeps its polygons whatever moved: a selected polygon whose points moved is *reshaped*,
kept as authored but with fresh face-varying data (baked texcoords, recomputed normals).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from magicclay.errors import OptimizationError
from magicclay.mesh import SurfaceMesh
from magicclay.mesh.geometry import face_area_normals, normalize
from magicclay.mesh.geometry import vertex_normals as mesh_vertex_normals
from magicclay.usd.read import OTHER_WINDING, SOURCE_INDEX, SOURCE_TRIANGLE, EditInput, first_points, triangulate

# Triangles of fewer points than this get one int64 key (its cube stays below 2**63).
MAX_FLAT_KEY_POINTS = 2_097_151


@dataclass
class OutputLayout:
    """Where every output point and face comes from.

    points (N', 3) float32; point_source (N',) original point index or -1 for new points;
    vertex_point (V,) output point of each mesh vertex; counts/indices the output topology;
    kept_faces (K,) original polygons kept verbatim; new_triangles (M, 3) mesh faces (output
    points); the output lists both in the order of their original polygons, each new triangle
    where the polygon it came from was (new triangles in their own order); face_source (K+M,) the original
    polygon each output face keeps or inherits from; new_parent_triangle (M,) input triangle ids;
    corner_source (C',) the input face-vertex each output corner copies, -1 on new triangles;
    fresh_corner (C',) bool: the corners whose face-varying data is made anew (new triangles'
    and reshaped polygons'), fresh_face (F',) bool the faces they belong to.
    """

    points: np.ndarray
    point_source: np.ndarray
    vertex_point: np.ndarray
    counts: np.ndarray
    indices: np.ndarray
    kept_faces: np.ndarray
    new_triangles: np.ndarray
    face_source: np.ndarray
    new_parent_triangle: np.ndarray
    corner_source: np.ndarray
    fresh_corner: np.ndarray
    fresh_face: np.ndarray

    @property
    def num_new_points(self) -> int:
        return int((self.point_source < 0).sum())

    def fresh_polygons(self) -> tuple[np.ndarray, np.ndarray]:
        """(counts, indices) of the fresh faces in output order, their corners in output order:
        the new triangles, row by row, for a mesh without subdivision."""
        return self.counts[self.fresh_face], self.indices[self.fresh_corner]



def corners_of_faces(edit_input: EditInput, faces: np.ndarray) -> np.ndarray:
    """Original face-vertex ids of the corners of `faces`, face by face."""
    return _corner_gather(edit_input.counts, faces)


def layout_output(edit_input: EditInput, mesh: SurfaceMesh) -> OutputLayout:
    """Place `mesh` (welded, with SOURCE_INDEX / SOURCE_TRIANGLE columns) into the authored layout.

    Faces come out in input polygon order: an intact polygon (every triangle still present and
    none of its points moved) stays verbatim, with its face-varying data; the triangles that
    replace a changed or moved polygon take its place (their UVs and normals are regenerated:
    the input's would be stretched over the new shape).
    """
    vertices = mesh.vertices.detach().cpu().numpy().astype(np.float32)
    source = mesh.vertex_attrs[SOURCE_INDEX].cpu().numpy()
    faces = mesh.faces.cpu().numpy()
    _check_frozen_bits(edit_input, vertices, source)
    points, point_source, vertex_point = _place_points(edit_input, vertices, source)
    kept_faces, is_kept_triangle, reshaped = _match_kept_faces(edit_input, faces, source, vertices)
    parent = mesh.face_attrs[SOURCE_TRIANGLE].cpu().numpy()[~is_kept_triangle]
    order = np.argsort(edit_input.tri_face[parent], kind="stable")
    new_faces, parent = faces[~is_kept_triangle][order], parent[order]
    new_triangles = _corner_points(edit_input, new_faces, source, parent, vertex_point)
    if edit_input.left_handed:  # authored in the mesh's own winding, as its kept polygons are
        new_triangles = new_triangles[:, OTHER_WINDING]
    new_source = edit_input.tri_face[parent]
    item_order = np.argsort(np.concatenate([kept_faces, new_source]), kind="stable")
    kept_corner = corners_of_faces(edit_input, kept_faces)
    counts = np.concatenate([edit_input.counts[kept_faces], np.full(len(new_faces), 3, dtype=np.int64)])
    gather = _corner_gather(counts, item_order)
    fresh_face = np.concatenate([reshaped, np.ones(len(new_faces), dtype=bool)])[item_order]
    return OutputLayout(
        points=points,
        point_source=point_source,
        vertex_point=vertex_point,
        counts=counts[item_order],
        indices=np.concatenate([edit_input.indices[kept_corner], new_triangles.ravel()])[gather],
        kept_faces=kept_faces,
        new_triangles=new_triangles,
        face_source=np.concatenate([kept_faces, new_source])[item_order],
        new_parent_triangle=parent,
        corner_source=np.concatenate([kept_corner, np.full(3 * len(new_faces), -1)])[gather],
        fresh_corner=np.repeat(fresh_face, counts[item_order]),
        fresh_face=fresh_face,
    )


def _corner_gather(counts: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Flat corner ids that lay out variable-size faces (given as `counts`) in `order`."""
    starts = np.cumsum(counts) - counts
    out_counts = counts[order]
    offsets = np.arange(out_counts.sum()) - np.repeat(np.cumsum(out_counts) - out_counts, out_counts)
    return np.repeat(starts[order], out_counts) + offsets


def _corner_points(edit_input, new_faces, source, parent, vertex_point) -> np.ndarray:
    """Output point of each new corner; a corner that is its parent's own vertex keeps the parent's
    authored point, so seams split in the input stay split where the surface did not change."""
    points = vertex_point[new_faces]
    parent_points = edit_input.triangles[parent]
    parent_welded = edit_input.point_to_welded[parent_points]
    same = source[new_faces][:, :, None] == parent_welded[:, None, :]
    for k in range(3):
        match = same[:, :, k]
        points[match] = np.broadcast_to(parent_points[:, k : k + 1], points.shape)[match]
    return points


def _check_frozen_bits(edit_input: EditInput, vertices: np.ndarray, source: np.ndarray) -> None:
    frozen = edit_input.frozen_welded()
    present = source >= 0
    frozen_rows = present & frozen[np.where(present, source, 0)]
    original = edit_input.welded_points[source[frozen_rows]]
    if not np.array_equal(original.view(np.uint32), vertices[frozen_rows].view(np.uint32)):
        raise OptimizationError(f"{edit_input.prim_path}: the edit moved frozen vertices; refusing to write")
    missing = np.setdiff1d(np.flatnonzero(frozen), source[present])
    if missing.size:
        raise OptimizationError(f"{edit_input.prim_path}: the edit removed {missing.size} frozen vertices; refusing to write")


def _place_points(edit_input: EditInput, vertices: np.ndarray, source: np.ndarray):
    num_points = len(edit_input.points)
    welded_row = np.full(len(edit_input.welded_points), -1, dtype=np.int64)
    welded_row[source[source >= 0]] = np.flatnonzero(source >= 0)
    row_of_point = welded_row[edit_input.point_to_welded]
    surviving = row_of_point >= 0
    points = edit_input.points.copy()
    moved = surviving & ~edit_input.frozen_welded()[edit_input.point_to_welded]
    points[moved] = vertices[row_of_point[moved]]
    point_source = np.where(surviving, np.arange(num_points), -1)
    vertex_point = np.empty(len(vertices), dtype=np.int64)
    first = first_points(edit_input.point_to_welded, len(edit_input.welded_points))
    vertex_point[source >= 0] = first[source[source >= 0]]
    new_rows = np.flatnonzero(source < 0)
    free_slots = np.flatnonzero(~surviving)
    slots = np.concatenate([free_slots, num_points + np.arange(max(0, len(new_rows) - len(free_slots)))])[: len(new_rows)]
    vertex_point[new_rows] = slots
    total = max(num_points, int(slots.max()) + 1 if slots.size else 0)
    points = np.concatenate([points, np.zeros((total - num_points, 3), dtype=np.float32)])
    points[slots] = vertices[new_rows]
    point_source = np.concatenate([point_source, np.full(total - num_points, -1, dtype=np.int64)])
    point_source[slots] = -1
    return points, point_source, vertex_point


def _match_kept_faces(edit_input: EditInput, faces: np.ndarray, source: np.ndarray, vertices: np.ndarray):
    """Intact input polygons (every unselected one must be), which mesh triangles belong to
    them, and which intact polygons are reshaped (K,) bool. A triangle with a moved vertex is
    not intact, except on a subdivision surface, whose polygons keep their topology: there it
    makes its polygon reshaped."""
    mesh_welded = source[faces]
    present = source >= 0
    unmoved = present.copy()
    unmoved[present] = (edit_input.welded_points[source[present]].view(np.uint32) == vertices[present].view(np.uint32)).all(axis=1)
    valid = (mesh_welded >= 0).all(axis=1) & (unmoved[faces].all(axis=1) | edit_input.subdivided)
    input_ids, mesh_ids = _triangle_ids(edit_input.point_to_welded[edit_input.triangles], mesh_welded[valid],
                                        len(edit_input.welded_points))
    present = np.isin(input_ids, mesh_ids)
    missing_per_face = np.bincount(edit_input.tri_face, weights=~present, minlength=len(edit_input.counts))
    intact = missing_per_face == 0
    broken = np.flatnonzero(~intact & ~edit_input.selected_faces)
    if broken.size:
        raise OptimizationError(f"{edit_input.prim_path}: the edit changed unselected face {broken[0]}; refusing to write")
    kept = np.zeros(len(faces), dtype=bool)
    kept[valid] = np.isin(mesh_ids, input_ids[intact[edit_input.tri_face]])
    moved_input = np.zeros(len(edit_input.welded_points), dtype=bool)
    moved_input[source[(source >= 0) & ~unmoved]] = True
    moved_corner = moved_input[edit_input.point_to_welded[edit_input.indices]]
    moved_face = np.bincount(np.repeat(np.arange(len(edit_input.counts)), edit_input.counts), weights=moved_corner,
                             minlength=len(edit_input.counts)) > 0
    kept_faces = np.flatnonzero(intact)
    return kept_faces, kept, moved_face[kept_faces]


def _triangle_ids(first: np.ndarray, second: np.ndarray, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Equal ids for triangles (rows of point ids < num_points) with the same corners in the same
    cyclic order: one int64 per triangle while num_points³ fits (O(n log n) on flat keys, ~10×
    faster than sorting rows), else ids from sorting the rows."""
    a, b = _canonical(first), _canonical(second)
    if num_points < MAX_FLAT_KEY_POINTS:
        flat = [(t[:, 0] * num_points + t[:, 1]) * num_points + t[:, 2] for t in (a.astype(np.int64), b.astype(np.int64))]
        return flat[0], flat[1]
    _, inverse = np.unique(np.concatenate([a, b]), axis=0, return_inverse=True)
    return inverse.ravel()[: len(a)], inverse.ravel()[len(a):]


def _canonical(triangles: np.ndarray) -> np.ndarray:
    """Rotate each triangle so its smallest id comes first (orientation preserved)."""
    shift = np.argmin(triangles, axis=1)
    rows = np.arange(len(triangles))[:, None]
    return triangles[rows, (shift[:, None] + np.arange(3)) % 3]


def parent_barycentrics(edit_input: EditInput, layout: OutputLayout) -> np.ndarray:
    """(M, 3, 3) weights of each new triangle corner w.r.t. its parent input triangle's corners.

    Corners are projected onto the parent's plane in the rest pose and clamped inside it, so
    interpolated faceVarying data stays within the parent's range; a corner that is one of the
    parent's own points takes that corner's value exactly.
    """
    parent_points = edit_input.points[edit_input.triangles[layout.new_parent_triangle]].astype(np.float64)
    corners = layout.points[layout.new_triangles].astype(np.float64)
    a, b, c = parent_points[:, 0:1], parent_points[:, 1:2], parent_points[:, 2:3]
    v0, v1, v2 = b - a, c - a, corners - a
    d00 = (v0 * v0).sum(-1)
    d01 = (v0 * v1).sum(-1)
    d11 = (v1 * v1).sum(-1)
    d20 = (v2 * v0).sum(-1)
    d21 = (v2 * v1).sum(-1)
    denom = d00 * d11 - d01 * d01
    safe = np.where(np.abs(denom) > 0, denom, 1.0)
    w1 = (d11 * d20 - d01 * d21) / safe
    w2 = (d00 * d21 - d01 * d20) / safe
    weights = np.clip(np.stack([1.0 - w1 - w2, w1, w2], axis=-1), 0.0, None)
    weights /= np.maximum(weights.sum(-1, keepdims=True), np.finfo(np.float64).tiny)
    weights[np.abs(denom[:, 0]) == 0] = 1.0 / 3.0
    same_point = layout.new_triangles[:, :, None] == edit_input.triangles[layout.new_parent_triangle][:, None, :]
    is_parent_corner = same_point.any(axis=-1)
    weights[is_parent_corner] = same_point[is_parent_corner]
    return weights


def _outward_triangles(counts: np.ndarray, indices: np.ndarray, left_handed: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(the polygons' fan triangles (T, 3) wound counter-clockwise seen from outside, each one's polygon (T,))."""
    triangles, tri_face, _ = triangulate(counts, indices)
    return torch.from_numpy(triangles[:, OTHER_WINDING] if left_handed else triangles), torch.from_numpy(tri_face)


def face_normals(points: np.ndarray, counts: np.ndarray, indices: np.ndarray, left_handed: bool = False) -> np.ndarray:
    """(P, 3) outward unit normals of polygons wound as `left_handed` says (their fan triangles' area-weighted)."""
    triangles, tri_face = _outward_triangles(counts, indices, left_handed)
    weighted = face_area_normals(torch.from_numpy(points.astype(np.float64)), triangles)
    return normalize(torch.zeros((len(counts), 3), dtype=weighted.dtype).index_add(0, tri_face, weighted)).numpy().astype(np.float32)


def vertex_normals(points: np.ndarray, counts: np.ndarray, indices: np.ndarray, left_handed: bool = False) -> np.ndarray:
    """(N, 3) area-weighted outward normals of polygons (fan-triangulated) wound as `left_handed`
    says, unit length, zero where unused."""
    triangles, _ = _outward_triangles(counts, indices, left_handed)
    return mesh_vertex_normals(torch.from_numpy(points.astype(np.float64)), triangles).numpy().astype(np.float32)

"""Per-corner tangent frames of a textured polygon mesh, as MikkTSpace (Mikkelsen 2008) defines
them: the frames that normal maps baked by Blender, Substance, Marmoset and the game engines
assume, so a rebuilt tangent shades a baked normal map as the baker meant.

Each triangle has a direction of increasing u (∂p/∂u of its uv map). At a corner, every triangle
that shares the corner's position, uv, normal and uv orientation contributes that direction
projected into the normal's plane, weighted by its angle at the corner (measured in that plane
too); the normalised sum is the corner's tangent, and the orientation (+1 where the uv map keeps
the triangle's winding, -1 where it mirrors it) its bitangent sign: bitangent = sign · n × t.

Where this differs from the reference implementation: polygons are fans from their first corner
(MikkTSpace splits a quad along its shorter uv diagonal, so a bent quad's corners can differ),
and corners are grouped by equal position, uv, normal and orientation without MikkTSpace's walk
around the vertex, which only differs on a non-manifold fan. Triangles whose uv area is zero
contribute nothing and take the frame of a non-degenerate group at the same corner.
"""

from __future__ import annotations

import numpy as np


def corner_tangents(points: np.ndarray, triangles: np.ndarray, tri_corner: np.ndarray, uv: np.ndarray,
                    normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangents (C, 3) float64, unit and orthogonal to `normals`, and bitangent signs (C,) ±1 of
    every face corner: points (N, 3); triangles (T, 3) point ids of the polygons' fans and
    tri_corner (T, 3) the face corner of each of their corners; uv (C, 2) and normals (C, 3) per
    corner. Every corner must belong to a triangle."""
    points, uv, normals = (np.asarray(a, dtype=np.float64) for a in (points, uv, normals))
    normals = _unit(normals)
    positions = np.zeros((len(uv), 3))
    positions[tri_corner.ravel()] = points[triangles.ravel()]
    direction, orientation = _triangle_directions(points[triangles], uv[tri_corner])
    group, sign = _corner_groups(positions, uv, normals, tri_corner, orientation)
    summed = np.zeros((group.max() + 1 if len(group) else 0, 3))
    for k in range(3):
        corner = tri_corner[:, k]
        n = normals[corner]
        projected = _unit(_in_plane(direction, n))
        angle = _corner_angle(points[triangles], k, n)
        np.add.at(summed, group[corner], (angle * (orientation != 0))[:, None] * projected)
    tangents = _unit(_in_plane(summed[group], normals))
    missing = np.linalg.norm(tangents, axis=1) == 0
    tangents[missing] = _any_perpendicular(normals[missing])
    return tangents, sign


def point_tangents(tangents: np.ndarray, signs: np.ndarray, normals: np.ndarray, indices: np.ndarray,
                   num_points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-point frames from the corner frames of `corner_tangents` (tangents (C, 3), signs (C,),
    normals (C, 3), `indices` (C,) each corner's point): (tangents, signs, normals) (N, …) with
    the point's normal the normalised sum of its corners', its tangent the normalised sum of its
    corners' projected into that normal's plane, and its sign the one most of them have."""
    def summed(values: np.ndarray) -> np.ndarray:
        out = np.zeros((num_points, values.shape[1]))
        np.add.at(out, indices, values)
        return out

    n = _unit(summed(normals))
    t = _unit(_in_plane(summed(tangents), n))
    return t, np.where(summed(signs[:, None])[:, 0] < 0, -1.0, 1.0), n


def _unit(vectors: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return np.divide(vectors, length, out=np.zeros_like(vectors), where=length > 0)


def _in_plane(vectors: np.ndarray, normals: np.ndarray) -> np.ndarray:
    return vectors - (vectors * normals).sum(-1, keepdims=True) * normals


def _triangle_directions(corners: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) unit ∂p/∂u of each triangle (T, 3, 3) over its corner uv (T, 3, 2), and (T,) its
    uv orientation: +1, -1, or 0 where the uv triangle has no area."""
    d1, d2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    t1, t2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    doubled_area = t1[:, 0] * t2[:, 1] - t1[:, 1] * t2[:, 0]
    orientation = np.sign(doubled_area).astype(np.int64)
    direction = t2[:, 1:2] * d1 - t1[:, 1:2] * d2
    return _unit(direction * orientation[:, None]), orientation


def _corner_angle(corners: np.ndarray, k: int, normals: np.ndarray) -> np.ndarray:
    """(T,) each triangle's angle at its corner k, its two edges projected into the plane of
    that corner's normal (T, 3)."""
    here = corners[:, k]
    to_next = _unit(_in_plane(corners[:, (k + 1) % 3] - here, normals))
    to_previous = _unit(_in_plane(corners[:, (k + 2) % 3] - here, normals))
    return np.arccos(np.clip((to_next * to_previous).sum(-1), -1.0, 1.0))


def _corner_groups(positions: np.ndarray, uv: np.ndarray, normals: np.ndarray, tri_corner: np.ndarray,
                   orientation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C,) the group of each corner (equal position, uv, normal and orientation share one) and
    (C,) its bitangent sign. A corner of only uv-degenerate triangles joins a group of the same
    position, uv and normal: the positive one where there is one, else the negative; +1 where
    neither is."""
    corner_orientation = np.zeros(len(positions), dtype=np.int64)
    live = orientation != 0
    for k in range(3):
        corner_orientation[tri_corner[live, k]] = orientation[live]
    place = np.unique(np.column_stack([positions, uv, normals]), axis=0, return_inverse=True)[1].ravel()
    positive, negative = (np.zeros(place.max() + 1, dtype=bool) for _ in range(2))
    positive[place[corner_orientation > 0]] = True
    negative[place[corner_orientation < 0]] = True
    degenerate = corner_orientation == 0
    corner_orientation[degenerate] = np.where(negative & ~positive, -1, 1)[place[degenerate]]
    group = np.unique(np.column_stack([place, corner_orientation]), axis=0, return_inverse=True)[1].ravel()
    return group, corner_orientation.astype(np.float64)


def _any_perpendicular(normals: np.ndarray) -> np.ndarray:
    """(K, 3) a unit vector orthogonal to each normal (K, 3): where no uv direction exists."""
    axis = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    return _unit(np.cross(normals, axis))

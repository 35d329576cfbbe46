"""A few large UV charts for a surface patch: least-squares conformal maps (LSCM, Lévy et al.
2002), each chart split by the direction its normals spread in until it is a disk whose map
keeps areas within MAX_AREA_DISTORTION.

xatlas alone grows charts only while their normals stay within a fixed cone, so a rounded patch
such as an edited head breaks into many charts however its cost weights are set; here a patch
stays one chart as long as its map is good, and xatlas only packs the result.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve

# A chart is accepted when the 95th / 5th percentile of its triangles' area scale (uv area over
# surface area) stays below this, and no triangle flips.
MAX_AREA_DISTORTION = 4.0
AREA_PERCENTILES = (5, 95)
# Charts this small are accepted as they are: there is nothing left to split.
MIN_SPLIT_FACES = 8


def patch_charts(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Charts of triangles (M, 3) int64 over points (N, 3): chart id (M,) int64 per triangle and
    uv (M, 3, 2) float64 per corner, each chart in its own (unscaled) plane coordinates."""
    chart = np.full(len(triangles), -1, dtype=np.int64)
    uv = np.zeros((len(triangles), 3, 2))
    pending = list(_components(triangles, np.arange(len(triangles))))
    count = 0
    while pending:
        faces = pending.pop()
        mapped = _accepted_map(points, triangles[faces]) if len(faces) else None
        if mapped is None and len(faces) > MIN_SPLIT_FACES:
            halves = _split(points, triangles, faces)
            if len(halves) > 1:
                pending.extend(halves)
                continue
        if mapped is None:
            mapped = _fallback_map(points, triangles[faces])
        chart[faces], uv[faces] = count, mapped
        count += 1
    return chart, uv


def _components(triangles: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
    """The edge-connected pieces of `faces` (ids into triangles)."""
    if len(faces) == 0:
        return []
    corners = triangles[faces]
    edges = np.sort(np.concatenate([corners[:, [0, 1]], corners[:, [1, 2]], corners[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(faces)), 3)
    _, edge_id = np.unique(edges, axis=0, return_inverse=True)
    edge_id = edge_id.ravel()
    incidence = csr_matrix((np.ones(len(owner)), (owner, edge_id)), shape=(len(faces), edge_id.max() + 1))
    count, labels = connected_components(incidence @ incidence.T, directed=False)
    return [faces[labels == label] for label in range(count)]


def _is_disk(triangles: np.ndarray) -> bool:
    """Connected pieces with Euler characteristic 1 are disks (one boundary, no handle)."""
    vertices = len(np.unique(triangles))
    edges = len(np.unique(np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1), axis=0))
    return vertices - edges + len(triangles) == 1


def _accepted_map(points: np.ndarray, triangles: np.ndarray) -> np.ndarray | None:
    """LSCM corner uv (T, 3, 2) of a disk patch whose map passes the distortion test, else None."""
    if not _is_disk(triangles):
        return None
    corners = lscm(points, triangles)
    if corners is None:
        return None
    signed = _signed_areas(corners)
    if (signed <= 0).all():
        corners = corners * np.array([-1.0, 1.0])
        signed = -signed
    if (signed <= 0).any():
        return None
    scale = signed / _surface_areas(points[triangles]).clip(np.finfo(np.float64).tiny)
    low, high = np.percentile(scale, AREA_PERCENTILES)
    return corners if high <= MAX_AREA_DISTORTION * low else None


def lscm(points: np.ndarray, triangles: np.ndarray) -> np.ndarray | None:
    """Least-squares conformal map of a disk patch: corner uv (T, 3, 2) float64, two far-apart
    vertices pinned; None when the system is singular."""
    used, local = np.unique(triangles, return_inverse=True)
    local = local.reshape(-1, 3)
    corners = points[triangles].astype(np.float64)
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    normal = np.cross(e1, e2)
    double_area = np.linalg.norm(normal, axis=1)
    if (double_area <= 0).any():
        return None
    x = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
    y = np.cross(normal / double_area[:, None], x)
    # Complex corner coordinates in each triangle's own plane (corner 0 at the origin).
    z = np.stack([np.zeros(len(corners)), (e1 * x).sum(1) + 1j * (e1 * y).sum(1), (e2 * x).sum(1) + 1j * (e2 * y).sum(1)], 1)
    weights = np.stack([z[:, 2] - z[:, 1], z[:, 0] - z[:, 2], z[:, 1] - z[:, 0]], 1) / np.sqrt(double_area)[:, None]
    rows = np.repeat(np.arange(len(corners)), 3)
    system = coo_matrix((weights.ravel(), (rows, local.ravel())), shape=(len(corners), len(used))).tocsc()
    pinned = _far_pair(points[used])
    free = np.setdiff1d(np.arange(len(used)), pinned)
    real, imag = system.real, system.imag
    # Unknowns [u; v]; residual real part Re(W)u - Im(W)v, imaginary part Im(W)u + Re(W)v.
    matrix = _stack([[real[:, free], -imag[:, free]], [imag[:, free], real[:, free]]])
    pinned_matrix = _stack([[real[:, pinned], -imag[:, pinned]], [imag[:, pinned], real[:, pinned]]])
    pinned_values = np.array([0.0, 1.0, 0.0, 0.0])  # u of both pins, then v of both pins
    normal_matrix = (matrix.T @ matrix).tocsc()
    rhs = -matrix.T @ (pinned_matrix @ pinned_values)
    with np.errstate(all="ignore"):
        solution = spsolve(normal_matrix, rhs)
    if not np.isfinite(solution).all():
        return None
    uv = np.zeros((len(used), 2))
    uv[free, 0], uv[free, 1] = solution[: len(free)], solution[len(free):]
    uv[pinned, 0], uv[pinned, 1] = pinned_values[:2], pinned_values[2:]
    return uv[local]


def _stack(blocks) -> csr_matrix:
    from scipy.sparse import bmat

    return bmat(blocks, format="csr")


def _far_pair(points: np.ndarray) -> np.ndarray:
    """Two vertex ids far apart: the farthest from the first, and the farthest from that one."""
    first = int(np.argmax(np.linalg.norm(points - points[0], axis=1)))
    second = int(np.argmax(np.linalg.norm(points - points[first], axis=1)))
    return np.array([first, second] if first != second else [0, 1 % len(points)])


def _split(points: np.ndarray, triangles: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
    """The pieces of `faces` on either side of the plane through their area centroid across
    their longest principal axis: a cut across a curved patch halves the angle its normals span,
    and a plane cut leaves contiguous halves (noisy normals would not)."""
    corners = points[triangles[faces]].astype(np.float64)
    area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    centroids = corners.mean(axis=1)
    centred = centroids - np.average(centroids, axis=0, weights=area + np.finfo(np.float64).tiny)
    axis = np.linalg.eigh((centred * area[:, None]).T @ centred)[1][:, -1]
    side = centred @ axis > 0
    if not side.any() or side.all():
        return [faces]
    return _components(triangles, faces[side]) + _components(triangles, faces[~side])


def _fallback_map(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Each triangle on its own in its plane: never wrong, used only for pieces too small to split."""
    corners = points[triangles].astype(np.float64)
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    length = np.linalg.norm(e1, axis=1, keepdims=True).clip(np.finfo(np.float64).tiny)
    x = e1 / length
    normal = np.cross(e1, e2)
    y = np.cross(normal / np.linalg.norm(normal, axis=1, keepdims=True).clip(np.finfo(np.float64).tiny), x)
    return np.stack([np.zeros((len(corners), 2)), np.stack([(e1 * x).sum(1), (e1 * y).sum(1)], 1),
                     np.stack([(e2 * x).sum(1), (e2 * y).sum(1)], 1)], 1)


def _signed_areas(uv: np.ndarray) -> np.ndarray:
    a, b = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    return 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])


def _surface_areas(corners: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)

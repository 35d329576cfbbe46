"""A few large UV charts for a surface patch: the patch is cut at its creases, then each piece
gets a least-squares conformal map (LSCM, Lévy et al. 2002). A piece whose map squeezes areas by
more than MAX_AREA_DISTORTION first gets seams inside it, cut from its most squeezed vertex (a
horn's tip) to its boundary, as an artist seams a horn along its back; a piece that still fails is
split by plane cuts, and each part tried again.

xatlas alone grows charts only while their normals stay within a fixed cone, so a rounded patch
such as an edited head breaks into many charts however its cost weights are set; here a patch
stays one chart as long as its map is good, and xatlas only packs the result.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.sparse.linalg import spsolve

# A chart is accepted when the 95th / 5th percentile of its triangles' area scale (uv area over
# surface area) stays below this, and no triangle flips: texel density varies at most 2.45x in
# length over a chart. At 4, an edited head with a grown horn broke into 6-8 charts, some of a
# handful of faces; at 6 it is two.
MAX_AREA_DISTORTION = 6.0
AREA_PERCENTILES = (5, 95)
# Charts this small are accepted as they are: there is nothing left to split.
MIN_SPLIT_FACES = 8
# Edges whose faces meet at more than this angle cut charts (a cylinder's rim, a box's edges).
CREASE_ANGLE_DEG = 60.0
# Seams cut into one chart before it is split instead: one per protrusion it holds.
MAX_SEAMS = 4


def patch_charts(points: np.ndarray, triangles: np.ndarray, groups: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Charts of triangles (M, 3) int64 over points (N, 3): chart id (M,) int64 per triangle and
    uv (M, 3, 2) float64 per corner, each chart in its own (unscaled) plane coordinates. Corners
    of one point in one chart share their uv except across a seam inside the chart. `groups`
    (M,) keeps the triangles of one polygon together: no cut, seam or split runs between them."""
    groups = np.arange(len(triangles)) if groups is None else np.asarray(groups)
    chart = np.full(len(triangles), -1, dtype=np.int64)
    uv = np.zeros((len(triangles), 3, 2))
    inner = _inner_edges(triangles, groups)
    pending = _components(triangles, np.arange(len(triangles)), _smooth_edges(points, triangles) | inner)
    count = 0
    while pending:
        faces = pending.pop()
        mapped = _seamed_map(points, triangles[faces], inner[faces])[0] if len(faces) else None
        if mapped is None and len(faces) > MIN_SPLIT_FACES:
            halves = _split(points, triangles, faces, groups, inner)
            if len(halves) > 1:
                pending.extend(halves)
                continue
        if mapped is None:
            mapped = _planar_map(points, triangles[faces])
        if mapped is None:  # each polygon a chart of its own, laid flat
            _, local = np.unique(groups[faces], return_inverse=True)
            chart[faces], uv[faces] = count + local.ravel(), _polygon_frames(points, triangles[faces], local.ravel())
            count += int(local.max()) + 1
            continue
        chart[faces], uv[faces] = count, mapped
        count += 1
    return chart, uv


def _inner_edges(triangles: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """(T, 3) bool: the edge (corner k to k + 1) is shared with a triangle of the same group."""
    edge_id = _edge_ids(triangles).ravel()
    owner = np.repeat(groups, 3)
    order = np.lexsort((owner, edge_id))
    same = np.zeros(len(edge_id), dtype=bool)
    pair = (edge_id[order][1:] == edge_id[order][:-1]) & (owner[order][1:] == owner[order][:-1])
    same[order[1:][pair]] = True
    same[order[:-1][pair]] = True
    return same.reshape(-1, 3)


def _polygon_frames(points: np.ndarray, triangles: np.ndarray, local: np.ndarray) -> np.ndarray:
    """(T, 3, 2) each group's triangles (`local` (T,) group ids) projected onto the group's plane,
    or laid flat one by one where a group is a single triangle or folds over in its plane."""
    uv = triangle_frames(points[triangles])
    for group in np.unique(local):
        members = np.flatnonzero(local == group)
        if len(members) > 1:
            flat = _planar_map(points, triangles[members])
            if flat is not None:
                uv[members] = flat
    return uv


def triangle_frames(corners: np.ndarray) -> np.ndarray:
    """(T, 3, 2) each triangle (T, 3, 3) laid flat in its own plane: corner 0 at the origin,
    corner 1 on the +x axis, counter-clockwise."""
    corners = corners.astype(np.float64)
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    tiny = np.finfo(np.float64).tiny
    x = e1 / np.linalg.norm(e1, axis=1, keepdims=True).clip(tiny)
    normal = np.cross(e1, e2)
    y = np.cross(normal / np.linalg.norm(normal, axis=1, keepdims=True).clip(tiny), x)
    flat = np.zeros((len(corners), 3, 2))
    flat[:, 1] = np.stack([(e1 * x).sum(1), (e1 * y).sum(1)], 1)
    flat[:, 2] = np.stack([(e2 * x).sum(1), (e2 * y).sum(1)], 1)
    return flat


def uv_stretch(corners: np.ndarray, uv: np.ndarray, percentile: float = 95) -> float:
    """`percentile` over triangles (T, 3, 3) of σmax / σmin of their map to uv (T, 3, 2): 1 is
    no stretch. Degenerate triangles are left out."""
    flat = triangle_frames(corners)
    planar = np.stack([flat[:, 1], flat[:, 2]], axis=2)
    uv = uv.astype(np.float64)
    mapped = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], axis=2)
    healthy = np.abs(np.linalg.det(planar)) > 0
    singular = np.linalg.svd(mapped[healthy] @ np.linalg.inv(planar[healthy]), compute_uv=False)
    ratio = singular[:, 0] / singular[:, 1].clip(np.finfo(np.float64).tiny)
    return float(np.percentile(ratio, percentile)) if len(ratio) else 1.0


def _edge_ids(triangles: np.ndarray) -> np.ndarray:
    """(T, 3) id of every triangle's edges (corner k to k + 1), shared ids for shared edges."""
    edges = np.sort(np.stack([triangles, np.roll(triangles, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    _, edge_id = np.unique(edges, axis=0, return_inverse=True)
    return edge_id.reshape(-1, 3)


def _smooth_edges(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(T, 3) bool: the edge is not a crease (its faces meet within CREASE_ANGLE_DEG)."""
    corners = points[triangles].astype(np.float64)
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True).clip(np.finfo(np.float64).tiny)
    edge_id = _edge_ids(triangles).ravel()
    summed = np.zeros((edge_id.max() + 1, 3))
    np.add.at(summed, edge_id, np.repeat(normal, 3, axis=0))
    count = np.bincount(edge_id)
    # Two unit normals at angle a sum to length 2 cos(a / 2).
    crease = (count == 2) & (np.linalg.norm(summed, axis=1) < 2.0 * np.cos(np.radians(CREASE_ANGLE_DEG) / 2.0))
    return ~crease[edge_id].reshape(-1, 3)


def _components(triangles: np.ndarray, faces: np.ndarray, joins: np.ndarray | None = None) -> list[np.ndarray]:
    """The pieces of `faces` (ids into triangles) connected through shared edges; `joins` (T, 3)
    bool over all triangles keeps only the marked edges as connections."""
    if len(faces) == 0:
        return []
    edge_id = _edge_ids(triangles[faces]).ravel()
    owner = np.repeat(np.arange(len(faces)), 3)
    keep = np.ones(len(edge_id), dtype=bool) if joins is None else joins[faces].ravel()
    incidence = csr_matrix((np.ones(int(keep.sum())), (owner[keep], edge_id[keep])), shape=(len(faces), edge_id.max() + 1))
    count, labels = connected_components(incidence @ incidence.T, directed=False)
    return [faces[labels == label] for label in range(count)]


def _unique_edges(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(E, 2) the sorted edges of triangles (T, 3) and (E,) how many triangles hold each."""
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    return np.unique(edges, axis=0, return_counts=True)


def _is_disk(triangles: np.ndarray) -> bool:
    """Connected pieces with Euler characteristic 1 are disks (one boundary, no handle)."""
    return len(np.unique(triangles)) - len(_unique_edges(triangles)[0]) + len(triangles) == 1


def _seamed_map(points: np.ndarray, triangles: np.ndarray, inner: np.ndarray) -> tuple[np.ndarray | None, float]:
    """LSCM corner uv (T, 3, 2) of a disk patch, with up to MAX_SEAMS seams cut into it until its
    map passes the distortion test (never along an `inner` (T, 3) edge), and that map's
    distortion; no uv, and the least distortion any map reached, where none passes."""
    reached = np.inf
    for seams in range(MAX_SEAMS + 1):
        corners, distortion = _mapped(points, triangles)
        if distortion <= MAX_AREA_DISTORTION:
            return corners, distortion
        reached = min(reached, distortion)
        seamed = None if corners is None or seams == MAX_SEAMS else _cut_seam(points, triangles, corners, inner)
        if seamed is None:
            return None, reached
        points, triangles = seamed


def _cut_seam(points: np.ndarray, triangles: np.ndarray, corners: np.ndarray,
              inner: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The patch with a seam along the shortest edge path, through no `inner` (T, 3) edge, from
    its interior vertex that `corners` squeeze most to its boundary: the points along it are
    doubled, one copy per side, so the patch stays a disk. None where the patch has no interior
    vertex or no boundary (a closed surface pinched at one vertex passes the Euler test of a
    disk), or no such path reaches the boundary."""
    used, local = np.unique(triangles, return_inverse=True)
    local = local.reshape(-1, 3)
    unique_edges, uses = _unique_edges(local)
    on_boundary = np.zeros(len(used), dtype=bool)
    on_boundary[unique_edges[uses == 1].ravel()] = True
    if on_boundary.all() or not on_boundary.any():  # nothing inside to start from, or nowhere to end
        return None
    scale = _signed_areas(corners) / _surface_areas(points[triangles]).clip(np.finfo(np.float64).tiny)
    squeeze = np.full(len(used), np.inf)
    np.minimum.at(squeeze, local.ravel(), np.repeat(scale, 3))
    squeeze[on_boundary] = np.inf
    source = int(np.argmin(squeeze))
    inner_edges = np.sort(np.stack([local, np.roll(local, -1, axis=1)], axis=2)[inner], axis=1)
    open_edge = ~_rows_in(unique_edges, inner_edges)
    length = np.linalg.norm(points[used[unique_edges[:, 0]]] - points[used[unique_edges[:, 1]]], axis=1)
    graph = coo_matrix((length[open_edge], (unique_edges[open_edge, 0], unique_edges[open_edge, 1])), shape=(len(used),) * 2).tocsr()
    distance, previous = dijkstra(graph, directed=False, indices=source, return_predecessors=True)
    if not np.isfinite(distance[on_boundary]).any():
        return None
    target = int(np.flatnonzero(on_boundary)[np.argmin(distance[on_boundary])])
    path = [target]
    while path[-1] != source:
        path.append(int(previous[path[-1]]))
    return _double_along(points, used, local, np.array(path))


def _rows_in(rows: np.ndarray, members: np.ndarray) -> np.ndarray:
    """(R,) bool: which rows of (R, 2) int arrays appear among `members` (K, 2)."""
    if not len(members):
        return np.zeros(len(rows), dtype=bool)
    width = int(max(rows.max(), members.max())) + 1
    return np.isin(rows[:, 0] * width + rows[:, 1], members[:, 0] * width + members[:, 1])


def _double_along(points: np.ndarray, used: np.ndarray, local: np.ndarray, path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(points, triangles) of the patch `local` ((T, 3) into used) cut open along `path`: around
    each path vertex, the faces that reach each other without crossing a path edge form one side,
    and every side after the first gets its own copy of the vertex."""
    seam = {tuple(sorted(edge)) for edge in zip(path[:-1], path[1:])}
    points_out, triangles_out = list(points[used]), local.copy()
    for vertex in path:
        faces = np.flatnonzero((local == vertex).any(axis=1))
        side = np.arange(len(faces))
        neighbours = {}
        for position, face in enumerate(faces):
            for other in local[face]:
                if other != vertex and tuple(sorted((vertex, other))) not in seam:
                    neighbours.setdefault(int(other), []).append(position)
        for shared in neighbours.values():
            if len(shared) == 2:
                side[side == side[shared[1]]] = side[shared[0]]
        for label in np.unique(side)[1:]:
            for face in faces[side == label]:
                triangles_out[face][triangles_out[face] == vertex] = len(points_out)
            points_out.append(points[used[vertex]])
    return np.asarray(points_out), triangles_out


def _mapped(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray | None, float]:
    """LSCM corner uv (T, 3, 2) of a patch and its area distortion (the 95th / 5th percentile of
    the triangles' area scale): inf where a triangle flips, and no uv either where the patch is
    no disk or the system is singular."""
    if not _is_disk(triangles):
        return None, np.inf
    corners = lscm(points, triangles)
    if corners is None:
        return None, np.inf
    signed = _signed_areas(corners)
    if (signed <= 0).all():
        corners = corners * np.array([-1.0, 1.0])
        signed = -signed
    if (signed <= 0).any():
        return corners, np.inf
    scale = signed / _surface_areas(points[triangles]).clip(np.finfo(np.float64).tiny)
    low, high = np.percentile(scale, AREA_PERCENTILES)
    return corners, high / low


def lscm(points: np.ndarray, triangles: np.ndarray) -> np.ndarray | None:
    """Least-squares conformal map of a disk patch: corner uv (T, 3, 2) float64, two far-apart
    vertices pinned; None when the system is singular."""
    used, local = np.unique(triangles, return_inverse=True)
    local = local.reshape(-1, 3)
    double_area = 2.0 * _surface_areas(points[triangles])
    if (double_area <= 0).any():
        return None
    flat = triangle_frames(points[triangles])
    z = flat[..., 0] + 1j * flat[..., 1]
    weights = np.stack([z[:, 2] - z[:, 1], z[:, 0] - z[:, 2], z[:, 1] - z[:, 0]], 1) / np.sqrt(double_area)[:, None]
    rows = np.repeat(np.arange(len(triangles)), 3)
    system = coo_matrix((weights.ravel(), (rows, local.ravel())), shape=(len(triangles), len(used))).tocsc()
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


def _split(points: np.ndarray, triangles: np.ndarray, faces: np.ndarray, groups: np.ndarray,
           inner: np.ndarray) -> list[np.ndarray]:
    """The pieces of `faces` on either side of a plane through their area centroid, across one
    of their principal axes: the cut that leaves the fewest pieces whose map still fails, seams
    allowed (as each piece will be mapped), then the fewest pieces, then the lowest worst
    distortion. A grown horn is cut from the head around it, and each seamed, where ranking the
    cuts by their seamless maps left pieces to split again (four charts, not two); a plane cut
    leaves contiguous halves, which noisy normals would not. A group's triangles go to the side
    of the group's centroid."""
    corners = points[triangles[faces]].astype(np.float64)
    area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    centroids = corners.mean(axis=1)
    centred = centroids - np.average(centroids, axis=0, weights=area + np.finfo(np.float64).tiny)
    axes = np.linalg.eigh((centred * area[:, None]).T @ centred)[1][:, ::-1].T
    centres = _group_centres(centred, area, groups[faces])
    best, best_key = [faces], None
    for axis in axes:
        side = centres @ axis > 0
        if not side.any() or side.all():
            continue
        pieces = _components(triangles, faces[side]) + _components(triangles, faces[~side])
        distortion = [_seamed_map(points, triangles[piece], inner[piece])[1] for piece in pieces]
        key = (sum(d > MAX_AREA_DISTORTION for d in distortion), len(pieces), max(distortion))
        if best_key is None or key < best_key:
            best, best_key = pieces, key
    return best


def _group_centres(centroids: np.ndarray, area: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """(T, 3) each triangle's group's area centroid (its own centroid where it is alone)."""
    _, member, size = np.unique(groups, return_inverse=True, return_counts=True)
    member = member.ravel()
    if (size == 1).all():
        return centroids
    weight = area + np.finfo(np.float64).tiny
    sums = np.stack([np.bincount(member, weights=weight * centroids[:, k]) for k in range(3)], axis=1)
    return (sums / np.bincount(member, weights=weight)[:, None])[member]


def _planar_map(points: np.ndarray, triangles: np.ndarray) -> np.ndarray | None:
    """A small piece projected onto its mean plane; None where that folds a triangle over."""
    corners = points[triangles].astype(np.float64)
    mean = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]).sum(axis=0)
    if np.linalg.norm(mean) > 0:
        axis = mean / np.linalg.norm(mean)
        x = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        x /= np.linalg.norm(x)
        projected = np.stack([corners @ x, corners @ np.cross(axis, x)], axis=-1)
        if (_signed_areas(projected) > 0).all():
            return projected
    return None


def _signed_areas(uv: np.ndarray) -> np.ndarray:
    a, b = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    return 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])


def _surface_areas(corners: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)

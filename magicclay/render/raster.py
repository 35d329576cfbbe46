"""nvdiffrast-compatible differentiable rasterization ops in pure torch.

`rasterize`, `interpolate`, `antialias` and `texture` follow nvdiffrast's tensor contracts
(Laine et al. 2020, "Modular Primitives for High-Performance Differentiable Rendering"), so
the same calling code runs on the real `nvdiffrast.torch` when it is importable and the
tensors live on CUDA (`backend="auto"`), and on this pure-torch backend anywhere else.
Differences from nvdiffrast's Python API: no GL/CUDA context argument, and each op returns
only its main output (no `rast_db` / `out_da` image-space derivatives, no mipmaps).

Pixel convention (nvdiffrast's): row 0 of `rast` is the bottom of the image (NDC y = -1);
pixel (row r, column c) has its centre at NDC ((2c + 1) / W - 1, (2r + 1) / H - 1).
`mesh_renderer.render_mesh` flips to the project's row-0-on-top images.

How the torch rasterizer works:
1. Homogeneous 2D rasterization (Olano & Greer 1997): for each triangle the 3x3 matrix of
   its clip (x, y, w) columns is inverted once; at an NDC point p = (X, Y, 1) the edge
   values e = adj(M) p have the signs of the perspective-correct barycentrics, and all
   three are >= 0 exactly when p is inside the triangle *and* in front of the eye, so
   triangles crossing w = 0 need no clipping. z/w = sum_i e_i z_i / det(M).
2. Near/far: a pixel is kept only when -1 <= z/w <= 1 (the same result as clipping to the
   near and far planes). The screen bounding box of a triangle crossing the near plane is
   that of its near-clipped polygon, so pixel enumeration stays bounded.
3. Z-buffer: faces are bucketed by bounding-box size (rounded up to 1, 2, 3, 4, 6, 8,
   12, ...), so every bucket's (triangle, pixel) candidates form a dense
   (rows, cols, faces) grid tested by broadcasting, in chunks of `CANDIDATE_CHUNK`;
   `scatter_reduce(amin)` over packed int64 keys (order-preserving depth bits << 32 |
   face index) keeps the nearest face per pixel; ties in depth go to the lower face
   index. This pass runs without autograd.
4. A differentiable recompute of (u, v, z/w) for the winning face at each covered pixel
   carries gradients to `pos`.
Adjacent triangles evaluate exactly negated edge values on their shared edge, so a
closed mesh renders without cracks. No face culling: both orientations rasterize.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

BACKENDS = ("auto", "torch", "nvdiffrast")
FILTER_MODES = ("linear", "nearest")
BOUNDARY_MODES = ("wrap", "clamp", "zero")

# Candidates (triangle, pixel) per z-buffer step: bounds peak memory at roughly
# 30 bytes per candidate.
CANDIDATE_CHUNK = 1 << 21
# Buckets with fewer faces than this merge into square buckets (see `_size_classes`).
MIN_BUCKET_FACES = 256
# Slack (in pixels) on screen bounding boxes; the exact inside test decides coverage.
BBOX_SLACK_PX = 1e-3
EMPTY_KEY = torch.iinfo(torch.int64).max
FACE_BITS = 32
FACE_MASK = (1 << FACE_BITS) - 1
SIGN_CLEAR = 0x7FFFFFFF
# Edge (k, k+1 mod 3) of every triangle; shared with `antialias` topology.
EDGE_START = (0, 1, 2)
EDGE_END = (1, 2, 0)


@functools.lru_cache(maxsize=1)
def _nvdiffrast():
    try:
        import nvdiffrast.torch as dr
    except ImportError:
        return None
    return dr


@functools.lru_cache(maxsize=None)
def _cuda_context(device: torch.device):
    return _nvdiffrast().RasterizeCudaContext(device=device)


def _use_nvdiffrast(backend: str, tensor: Tensor) -> bool:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "torch":
        return False
    available = _nvdiffrast() is not None and tensor.is_cuda
    if backend == "nvdiffrast" and not available:
        raise RuntimeError("backend='nvdiffrast' needs nvdiffrast installed and CUDA tensors")
    return available


def _check_pos_tri(pos: Tensor, tri: Tensor) -> None:
    if pos.dim() != 3 or pos.shape[-1] != 4 or not pos.is_floating_point():
        raise ValueError(f"pos must be a (B, V, 4) float tensor, got {tuple(pos.shape)} {pos.dtype}")
    if tri.dim() != 2 or tri.shape[-1] != 3 or tri.is_floating_point():
        raise ValueError(f"tri must be a (F, 3) integer tensor, got {tuple(tri.shape)} {tri.dtype}")


# --------------------------------------------------------------------------- rasterize


def _cross_rows(x, y, w, i: int) -> tuple[Tensor, Tensor, Tensor]:
    """Row i of adj(M) for M = columns V_0..2 = clip (x, y, w): V_j x V_k, (i, j, k) cyclic.

    x, y, w: sequences of three per-corner tensors of equal shape."""
    j, k = (i + 1) % 3, (i + 2) % 3
    return (y[j] * w[k] - w[j] * y[k], w[j] * x[k] - x[j] * w[k], x[j] * y[k] - y[j] * x[k])


def triangle_barycentrics(corners: Tensor, ndc: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Perspective-correct barycentrics and depth of points inside triangles.

    corners: (N, 3, 4) clip-space vertices of one triangle per point; ndc: (N, 2) NDC (X, Y)
    of the point, a constant (no gradient). Returns u, v (weights of corners 0 and 1;
    corner 2 gets 1 - u - v) and z/w, each (N,), differentiable w.r.t. `corners` with a
    hand-written backward. This is the recompute `rasterize` runs after its
    (non-differentiable) z-buffer.
    """
    return _Barycentrics.apply(corners, ndc.detach())


class _Barycentrics(torch.autograd.Function):
    """e_i = adj(M)_i . (X, Y, 1) is barycentric i times det(M) times the point's w, so
    u = e_0 / sum e, v = e_1 / sum e, and (with sum_i e_i w_i = det)
    z/w = sum e z / sum e w. Since e_i = det[V_j; V_k; p] for (i, j, k) cyclic,
    d e_i / d V_j = V_k x p and d e_i / d V_k = p x V_j, with V = clip (x, y, w)."""

    @staticmethod
    def forward(ctx, corners, ndc):
        # (4 components, 3 corners, N) contiguous, so every term is a dense vector op.
        comps = corners.permute(2, 1, 0).contiguous()
        x, y, z, w = comps
        ndc_x, ndc_y = ndc.T.contiguous()
        edge = torch.stack([adj_x * ndc_x + adj_y * ndc_y + adj_w
                            for adj_x, adj_y, adj_w in (_cross_rows(x, y, w, i) for i in range(3))])
        total = edge.sum(0)
        denominator = (edge * w).sum(0)
        u, v = edge[0] / total, edge[1] / total
        zw = (edge * z).sum(0) / denominator
        ctx.save_for_backward(comps, ndc_x, ndc_y, edge, total, denominator, u, v, zw)
        return u, v, zw

    @staticmethod
    def backward(ctx, grad_u, grad_v, grad_zw):
        comps, ndc_x, ndc_y, edge, total, denominator, u, v, zw = ctx.saved_tensors
        x, y, z, w = comps
        grad_u, grad_v, grad_zw = (torch.zeros_like(u) if g is None else g for g in (grad_u, grad_v, grad_zw))
        inv_total, inv_den = 1.0 / total, 1.0 / denominator
        depth_weight = grad_zw * inv_den
        grad_edge = (depth_weight * (z - zw * w) - (grad_u * u + grad_v * v) * inv_total).clone()
        grad_edge[0] += grad_u * inv_total
        grad_edge[1] += grad_v * inv_total
        grad = torch.empty_like(comps)
        grad[2] = depth_weight * edge
        for m in range(3):
            nxt, prv = (m + 1) % 3, (m + 2) % 3
            g_a, g_b = grad_edge[prv], grad_edge[nxt]
            grad[0, m] = g_a * (y[nxt] - w[nxt] * ndc_y) + g_b * (ndc_y * w[prv] - y[prv])
            grad[1, m] = g_a * (w[nxt] * ndc_x - x[nxt]) + g_b * (x[prv] - ndc_x * w[prv])
            grad[3, m] = (g_a * (x[nxt] * ndc_y - y[nxt] * ndc_x) + g_b * (ndc_x * y[prv] - ndc_y * x[prv])
                          - depth_weight * zw * edge[m])
        return grad.permute(2, 1, 0), None


class _Corners:
    """Flat vertex ids of the three corners of every (view, face), K = B * F, and the
    contiguous clip components they index."""

    def __init__(self, pos: Tensor, tri: Tensor):
        batch, num_verts = pos.shape[:2]
        offsets = (torch.arange(batch, device=pos.device) * num_verts)[:, None]
        self.ids = [(offsets + tri[:, k][None]).reshape(-1) for k in range(3)]
        self.components = [c.contiguous() for c in pos.reshape(-1, 4).unbind(1)]

    def gather(self, component: int, subset: Tensor | None = None) -> list[Tensor]:
        """Per-corner values (K,) (or (len(subset),)) of one clip component."""
        values = self.components[component]
        return [values.index_select(0, ids if subset is None else ids.index_select(0, subset)) for ids in self.ids]


def _orientation(x, y, w) -> Tensor:
    """det of the clip (x, y, w) corner matrix from per-corner tensors: > 0 for
    counter-clockwise on screen."""
    adj_x, adj_y, adj_w = _cross_rows(x, y, w, 0)
    return x[0] * adj_x + y[0] * adj_y + w[0] * adj_w


def _edge_planes(x, y, z, w, height: int, width: int) -> Tensor:
    """Edge functions and z/w as affine functions of integer pixel coordinates (px, py).

    x, y, z, w: per-corner lists of (K,) clip components. Returns (12, K) rows: (a, b, c)
    of edges 0, 1, 2, then (za, zb, zc), with e_i = a px + b py + c >= 0 inside the face
    and z/w = za px + zb py + zc. Edges are scaled by sign(det) only, which keeps a shared
    edge exactly antisymmetric between its two faces; degenerate faces get c = -1 so
    they never cover a pixel.
    """
    adjugate = [_cross_rows(x, y, w, i) for i in range(3)]
    det = x[0] * adjugate[0][0] + y[0] * adjugate[0][1] + w[0] * adjugate[0][2]
    sign = torch.where(det < 0, -1.0, 1.0).to(det.dtype)
    usable = det != 0
    sign = torch.where(usable, sign, 0.0)
    scale_x, scale_y = sign * (2.0 / width), sign * (2.0 / height)
    offset_x, offset_y = 1.0 / width - 1.0, 1.0 / height - 1.0
    rows = []
    for adj_x, adj_y, adj_w in adjugate:
        c = torch.where(usable, (adj_w + adj_x * offset_x + adj_y * offset_y) * sign, -1.0)
        rows += [adj_x * scale_x, adj_y * scale_y, c]
    inv_abs_det = torch.where(usable, 1.0 / det.abs(), 0.0)
    for k in range(3):
        rows.append((rows[k] * z[0] + rows[3 + k] * z[1] + rows[6 + k] * z[2]) * inv_abs_det)
    return torch.stack(rows)


def _screen_bbox(corners: _Corners, height: int, width: int) -> tuple[Tensor, Tensor]:
    """Inclusive pixel boxes (K, 4) = (x0, y0, x1, y1) of every (view, face), clipped to the
    screen, and a (K,) mask of faces that can cover a pixel. Faces reaching behind the
    near plane use the box of their near-clipped polygon; faces off screen end up with an
    empty box."""
    x, y, z, w = corners.components
    # Per-vertex projection, then per-corner gathers.
    inv_w = 1.0 / torch.where(w > 0, w, torch.ones_like(w))
    sx = x * inv_w * (width / 2.0) + (width / 2.0 - 0.5)
    sy = y * inv_w * (height / 2.0) + (height / 2.0 - 0.5)
    behind = z + w < 0
    flags = behind.to(torch.uint8) + 2 * (z > w).to(torch.uint8) + 4 * (w <= 0).to(torch.uint8)
    fl = [flags.index_select(0, ids) for ids in corners.ids]
    every = fl[0] & fl[1] & fl[2]
    anyone = fl[0] | fl[1] | fl[2]
    outside = (every & 3) != 0  # all behind the near plane or all beyond the far plane
    xs, ys = [sx.index_select(0, ids) for ids in corners.ids], [sy.index_select(0, ids) for ids in corners.ids]
    box = torch.stack([torch.minimum(torch.minimum(xs[0], xs[1]), xs[2]),
                       torch.minimum(torch.minimum(ys[0], ys[1]), ys[2]),
                       torch.maximum(torch.maximum(xs[0], xs[1]), xs[2]),
                       torch.maximum(torch.maximum(ys[0], ys[1]), ys[2])], dim=-1)
    clipped = (~outside & ((anyone & 5) != 0)).nonzero().squeeze(1)
    if clipped.numel():
        box[clipped] = _clipped_box(*(torch.stack(corners.gather(k, clipped), -1) for k in (0, 1, 3)),
                                    torch.stack(corners.gather(2, clipped), -1), height, width)
    low = (box[:, :2] - BBOX_SLACK_PX).ceil_().clamp_(min=0.0)
    high = (box[:, 2:] + BBOX_SLACK_PX).floor_()
    high = torch.minimum(high, torch.tensor([width - 1.0, height - 1.0], device=box.device, dtype=box.dtype))
    visible = ~outside & (high >= low).all(-1)
    return torch.cat([low, high], dim=-1), visible


def _clipped_box(x, y, w, z, height, width) -> Tensor:
    """(K, 4) continuous pixel box of each face's part in front of the near plane; the whole
    screen when that part reaches w <= 0 (possible only for unusual projections).
    x, y, w, z: (K, 3) corner components."""
    to_near = z + w
    following = to_near.roll(-1, -1)
    crosses = (to_near < 0) != (following < 0)
    denominator = torch.where(crosses, to_near - following, torch.ones_like(to_near))
    t = torch.where(crosses, to_near / denominator, torch.zeros_like(to_near))
    poly_x, poly_y, poly_w = (torch.cat([c, c + t * (c.roll(-1, -1) - c)], dim=-1) for c in (x, y, w))
    valid = torch.cat([to_near >= 0, crosses], dim=-1)
    unbounded = (valid & (poly_w <= 0)).any(-1)
    valid &= poly_w > 0
    safe_w = torch.where(valid, poly_w, torch.ones_like(poly_w))
    sx = (poly_x / safe_w + 1.0) * (width / 2.0) - 0.5
    sy = (poly_y / safe_w + 1.0) * (height / 2.0) - 0.5
    inf = torch.full_like(sx, float("inf"))
    box = torch.stack([torch.where(valid, sx, inf).amin(-1), torch.where(valid, sy, inf).amin(-1),
                       torch.where(valid, sx, -inf).amax(-1), torch.where(valid, sy, -inf).amax(-1)], dim=-1)
    full = torch.tensor([0.0, 0.0, width - 1.0, height - 1.0], device=x.device, dtype=box.dtype)
    return torch.where(unbounded[:, None], full, box)


def _depth_keys(zw: Tensor, face: Tensor) -> Tensor:
    """Order-preserving int64 keys: float32 bits of z/w (sign-folded) above the face index."""
    bits = zw.float().contiguous().view(torch.int32)
    ordered = torch.where(bits < 0, bits ^ SIGN_CLEAR, bits).long()
    return (ordered << FACE_BITS) | face


def _bucket_sizes(limit: int) -> Tensor:
    """Box sizes 1, 2, 3, 4, 6, 8, 12, ... (powers of two and 1.5x them) up to `limit`."""
    sizes = {1, limit}
    power = 1
    while power < limit:
        sizes.update(size for size in (power, 3 * power // 2) if size < limit)
        power *= 2
    return torch.tensor(sorted(sizes))


def _zbuffer(pos: Tensor, tri: Tensor, height: int, width: int) -> Tensor:
    """(B*H*W,) int64 nearest face per pixel (-1 = background). No autograd.

    Faces are grouped by bounding-box size rounded up to `_bucket_sizes`, so each group's
    candidate pixels form a regular grid evaluated by broadcasting, without gathers.
    """
    batch, num_faces = pos.shape[0], tri.shape[0]
    corners = _Corners(pos, tri)
    box, visible = _screen_bbox(corners, height, width)
    cand = visible.nonzero().squeeze(1)
    planes = _edge_planes(*(corners.gather(k, cand) for k in range(4)), height, width)
    box = box.index_select(0, cand)
    sizes_w = _bucket_sizes(width).to(device=pos.device, dtype=box.dtype)
    sizes_h = _bucket_sizes(height).to(device=pos.device, dtype=box.dtype)
    class_w, class_h = _size_classes(box, sizes_w, sizes_h)
    # Shift each padded grid back inside the screen so no candidate needs a bounds test.
    screen = torch.tensor([width, height], device=pos.device, dtype=box.dtype)
    padded = torch.stack([sizes_w[class_w], sizes_h[class_h]], dim=-1)
    origin = torch.minimum(box[:, :2], screen - padded).clamp_(min=0.0)
    group = class_w * sizes_h.numel() + class_h
    order = torch.argsort(group)
    groups, counts = torch.unique_consecutive(group[order], return_counts=True)
    # One gather into group order; each group then works on contiguous slices.
    table = torch.cat([planes, origin.T]).index_select(1, order)
    ids = cand[order]
    zbuf = torch.full((batch * height * width,), EMPTY_KEY, dtype=torch.int64, device=pos.device)
    workspace = _Workspace(table)
    start = 0
    for key, count in zip(groups.tolist(), counts.tolist()):
        size = (int(sizes_h[key % sizes_h.numel()]), int(sizes_w[key // sizes_h.numel()]))
        step = max(1, CANDIDATE_CHUNK // (size[0] * size[1]))
        for lo in range(start, start + count, step):
            hi = min(lo + step, start + count)
            _zbuffer_group(zbuf, ids[lo:hi], table[:, lo:hi], size, workspace, num_faces, height, width)
        start += count
    covered = zbuf != EMPTY_KEY
    return torch.where(covered, zbuf & FACE_MASK, torch.full_like(zbuf, -1))


def _size_classes(box: Tensor, sizes_w: Tensor, sizes_h: Tensor) -> tuple[Tensor, Tensor]:
    """Bucket index per axis of each box; sparsely populated (width, height) buckets are
    merged into square ones, since every bucket costs a fixed number of tensor ops."""
    class_w = torch.searchsorted(sizes_w, (box[:, 2] - box[:, 0] + 1.0).contiguous())
    class_h = torch.searchsorted(sizes_h, (box[:, 3] - box[:, 1] + 1.0).contiguous())
    group = class_w * sizes_h.numel() + class_h
    sparse = torch.bincount(group, minlength=sizes_w.numel() * sizes_h.numel())[group] < MIN_BUCKET_FACES
    side = torch.maximum(sizes_w[class_w], sizes_h[class_h])
    class_w = torch.where(sparse, torch.searchsorted(sizes_w, side).clamp(max=sizes_w.numel() - 1), class_w)
    class_h = torch.where(sparse, torch.searchsorted(sizes_h, side).clamp(max=sizes_h.numel() - 1), class_h)
    return class_w, class_h


class _Workspace:
    """Two reusable float buffers for the candidate grids: fresh multi-megabyte tensors
    per group would cost a page fault per 4 KiB on first touch."""

    def __init__(self, like: Tensor):
        self._buffer = like.new_empty(2, 0)

    def grids(self, shape: tuple[int, int, int]) -> tuple[Tensor, Tensor]:
        numel = shape[0] * shape[1] * shape[2]
        if self._buffer.shape[1] < numel:
            self._buffer = self._buffer.new_empty(2, max(numel, CANDIDATE_CHUNK))
        return self._buffer[0, :numel].view(shape), self._buffer[1, :numel].view(shape)


def _zbuffer_group(zbuf, ids, table, size, workspace, num_faces, height, width):
    """Depth-test the (size_h, size_w, faces) candidate grid of equally sized boxes.

    table: (14, n) rows = 9 edge coefficients, 3 z/w plane coefficients, grid origin x, y.
    Faces are the innermost (contiguous) grid axis so broadcasting vectorises over them.
    """
    col = table[:, None, None, :].unbind(0)  # each (1, 1, n)
    px = col[12] + torch.arange(size[1], device=ids.device, dtype=table.dtype)[None, :, None]
    py = col[13] + torch.arange(size[0], device=ids.device, dtype=table.dtype)[:, None, None]
    least, edge_value = workspace.grids((size[0], size[1], ids.numel()))
    # (a px + c) + b py: the same evaluation order in every face keeps shared edges exact.
    torch.add(col[0] * px + col[2], col[1] * py, out=least)
    for edge in (1, 2):
        torch.add(col[3 * edge] * px + col[3 * edge + 2], col[3 * edge + 1] * py, out=edge_value)
        torch.minimum(least, edge_value, out=least)
    row, col_offset, slot = (least >= 0).nonzero(as_tuple=True)
    torch.add(col[9] * px + col[11], col[10] * py, out=edge_value)
    # A 1-D gather at the flat index is cheaper than 3-D advanced indexing.
    zw = edge_value.view(-1).index_select(0, (row * size[1] + col_offset) * ids.numel() + slot)
    in_range = zw.abs() <= 1.0
    if not bool(in_range.all()):  # near / far clipping; usually nothing to drop
        keep = in_range.nonzero().squeeze(1)
        row, col_offset, slot, zw = (t.index_select(0, keep) for t in (row, col_offset, slot, zw))
    # Per-face values first (n of them), then one gather per hit.
    base = ((ids // num_faces) * height + table[13].long()) * width + table[12].long()
    pixel = base.index_select(0, slot) + row * width + col_offset
    face = (ids % num_faces).index_select(0, slot)
    zbuf.scatter_reduce_(0, pixel, _depth_keys(zw, face), "amin")


def rasterize(pos: Tensor, tri: Tensor, resolution: tuple[int, int], backend: str = "auto") -> Tensor:
    """Rasterize triangles; nvdiffrast's `rasterize` contract.

    pos: (B, V, 4) float clip-space vertices; tri: (F, 3) int32/int64 vertex indices;
    resolution: (H, W). Returns rast (B, H, W, 4) of pos's dtype: (u, v, z/w, face + 1)
    with perspective-correct barycentrics u, v of vertices 0 and 1 (vertex 2: 1 - u - v),
    zeros where no face covers the pixel centre. Row 0 = bottom (NDC y = -1).
    Differentiable w.r.t. pos through u, v and z/w.
    """
    _check_pos_tri(pos, tri)
    height, width = int(resolution[0]), int(resolution[1])
    if _use_nvdiffrast(backend, pos):
        rast, _ = _nvdiffrast().rasterize(_cuda_context(pos.device), pos.float().contiguous(),
                                          tri.int().contiguous(), (height, width))
        return rast
    tri = tri.long()
    with torch.no_grad():
        face = _zbuffer(pos.detach(), tri, height, width)
    pixel = (face >= 0).nonzero().squeeze(1)
    face = face.index_select(0, pixel)
    view, within = pixel // (height * width), pixel % (height * width)
    py, px = within // width, within % width
    ndc = torch.stack([px.to(pos.dtype) * (2.0 / width) + (1.0 / width - 1.0),
                       py.to(pos.dtype) * (2.0 / height) + (1.0 / height - 1.0)], dim=-1)
    corner_ids = (view[:, None] * pos.shape[1] + tri.index_select(0, face)).reshape(-1)
    corners = pos.reshape(-1, 4).index_select(0, corner_ids).view(-1, 3, 4)
    u, v, zw = triangle_barycentrics(corners, ndc)
    values = torch.stack([u, v, zw, (face + 1).to(pos.dtype)], dim=-1)
    out = pos.new_zeros(pos.shape[0] * height * width, 4).index_copy(0, pixel, values)
    return out.view(pos.shape[0], height, width, 4)


# --------------------------------------------------------------------------- interpolate


def interpolate(attr: Tensor, rast: Tensor, tri: Tensor, backend: str = "auto") -> Tensor:
    """Barycentric interpolation of vertex attributes; nvdiffrast's `interpolate` contract.

    attr: (V, C) or (B, V, C) float (batch 1 broadcasts); rast: (B, H, W, 4) from
    `rasterize`; tri: (F, 3) int. Returns (B, H, W, C) in attr's dtype, zeros on background.
    Differentiable w.r.t. attr and rast[..., :2].
    """
    if attr.dim() not in (2, 3) or tri.dim() != 2 or rast.shape[-1] != 4:
        raise ValueError(f"bad shapes attr {tuple(attr.shape)}, rast {tuple(rast.shape)}, tri {tuple(tri.shape)}")
    if _use_nvdiffrast(backend, rast):
        batched = attr if attr.dim() == 3 else attr[None]  # instanced mode broadcasts batch 1
        out, _ = _nvdiffrast().interpolate(batched.float().contiguous(), rast, tri.int().contiguous())
        return out
    batch, height, width = rast.shape[:3]
    flat = rast.reshape(-1, 4)
    face = flat[:, 3].detach().long() - 1
    pixel = (face >= 0).nonzero().squeeze(1)
    corner_ids = tri.long().index_select(0, face.index_select(0, pixel))
    if attr.dim() == 3 and attr.shape[0] > 1:
        view = pixel // (height * width)
        corner_ids = corner_ids + view[:, None] * attr.shape[1]
    table = attr.reshape(-1, attr.shape[-1])
    uv = flat[:, :2].index_select(0, pixel).to(attr.dtype)
    weights = torch.cat([uv, 1.0 - uv.sum(-1, keepdim=True)], dim=-1)
    corners = table.index_select(0, corner_ids.reshape(-1)).view(-1, 3, table.shape[1])
    values = (weights[:, :, None] * corners).sum(1)
    out = attr.new_zeros(flat.shape[0], attr.shape[-1]).index_copy(0, pixel, values)
    return out.view(batch, height, width, -1)


# --------------------------------------------------------------------------- antialias


def antialias_topology(tri: Tensor) -> Tensor:
    """(F, 3) int64: the face across edge k = (tri[f, k], tri[f, (k+1) % 3]) of face f.

    -1 marks boundary edges and non-manifold edges (shared by three or more faces); both are
    treated as silhouettes. Reusable across calls while `tri` does not change.
    """
    tri = tri.long()
    num_faces = tri.shape[0]
    a, b = tri[:, EDGE_START].reshape(-1), tri[:, EDGE_END].reshape(-1)
    key = torch.minimum(a, b) * (int(tri.max()) + 1 if num_faces else 1) + torch.maximum(a, b)
    order = torch.argsort(key)
    _, inverse, counts = torch.unique_consecutive(key[order], return_inverse=True, return_counts=True)
    pair_start = counts.cumsum(0) - counts
    rank = torch.arange(order.numel(), device=tri.device) - pair_start[inverse]
    partner_sorted = torch.where(rank == 0, order.roll(-1), order.roll(1))
    manifold = counts[inverse] == 2
    neighbour = torch.full_like(key, -1)
    neighbour[order] = torch.where(manifold, partner_sorted // 3, torch.full_like(order, -1))
    return neighbour.view(num_faces, 3)


def _pixel_coords(corners: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """Clip points (..., 4) -> continuous pixel coordinates (centre of pixel c is at c)."""
    return ((corners[..., 0] / corners[..., 3] + 1.0) * (width / 2.0) - 0.5,
            (corners[..., 1] / corners[..., 3] + 1.0) * (height / 2.0) - 0.5)


def _split_axes(corners: Tensor, axis: int, height: int, width: int) -> tuple[Tensor, Tensor]:
    """Pixel coordinates (along the pair direction, across it) of clip points."""
    px, py = _pixel_coords(corners, height, width)
    return (px, py) if axis == 2 else (py, px)


def _silhouettes(pos: Tensor, tri: Tensor, topology: Tensor) -> tuple[Tensor, Tensor]:
    """Silhouette edges of every view: view ids (M,) and vertex ids (M, 3) = edge start,
    edge end, and the third corner of the face that owns the edge (which side is inside).

    An edge is a silhouette when it bounds the mesh (or is non-manifold) or separates a
    front- from a back-facing face; shared ones are listed once, by their front face."""
    corners = _Corners(pos, tri)
    front = (_orientation(*(corners.gather(k) for k in (0, 1, 3))) > 0).view(pos.shape[0], -1)
    across = front[:, topology.clamp(min=0)]
    view, face, edge = ((topology < 0) | (front[:, :, None] & ~across)).nonzero(as_tuple=True)
    ends = torch.stack([tri[face, edge], tri[face, (edge + 1) % 3], tri[face, (edge + 2) % 3]], dim=-1)
    return view, ends


def _cross_2d(ax, ay, bx, by) -> Tensor:
    return ax * by - ay * bx


def _edge_crossings(pos, view, ends, depth, axis, height, width):
    """Crossings of silhouette edges with pixel pairs along `axis` (2: horizontal pairs,
    1: vertical pairs). Each edge is handled by the pair direction it is more
    perpendicular to, so summed coverage changes at the rate the true area does.

    Returns per kept crossing: edge index (N,), the integer across-coordinate (N,) and the
    first pixel's along-coordinate (N,), whether that first pixel is the inside one (N,),
    and pixel ids of the inside and outside pixel (N,). One crossing per pair: the one
    nearest to the inside pixel. No autograd.
    """
    n_along, n_across = (width, height) if axis == 2 else (height, width)
    clip = pos[view[:, None], ends]
    along, across = _split_axes(clip, axis, height, width)
    zw = clip[..., 2] / clip[..., 3]
    d_along, d_across = along[:, 1] - along[:, 0], across[:, 1] - across[:, 0]
    steep = d_across.abs() >= d_along.abs() if axis == 2 else d_across.abs() > d_along.abs()
    usable = steep & (d_across != 0) & (clip[..., 3] > 0).all(-1)
    lo = across[:, :2].amin(-1).ceil().clamp(min=0)
    hi = across[:, :2].amax(-1).floor().clamp(max=n_across - 1)
    counts = torch.where(usable, (hi - lo + 1).clamp(min=0), torch.zeros_like(lo)).long()
    edge = torch.repeat_interleave(torch.arange(view.numel(), device=pos.device), counts)
    first_line = counts.cumsum(0) - counts
    line = lo[edge] + (torch.arange(edge.numel(), device=pos.device) - first_line[edge]).to(lo.dtype)
    t = (line - across[edge, 0]) / d_across[edge]
    hit = along[edge, 0] + t * d_along[edge]
    first = hit.floor()
    # Inside = the side of the owning face's third corner.
    inside_side = _cross_2d(d_along, d_across, along[:, 2] - along[:, 0], across[:, 2] - across[:, 0])[edge]
    first_side = _cross_2d(d_along[edge], d_across[edge], first - along[edge, 0], line - across[edge, 0])
    inside_first = (first_side * inside_side) >= 0
    first, line_i = first.long(), line.long()
    pix_first = ((view[edge] * height + line_i) * width + first if axis == 2
                 else (view[edge] * height + first) * width + line_i)
    pix_second = pix_first + (1 if axis == 2 else width)
    inside_pix = torch.where(inside_first, pix_first, pix_second)
    outside_pix = torch.where(inside_first, pix_second, pix_first)
    on_screen = (first >= 0) & (first <= n_along - 2)
    inside_pix, outside_pix = inside_pix.clamp(0, depth.numel() - 1), outside_pix.clamp(0, depth.numel() - 1)
    edge_zw = zw[edge, 0] + t * (zw[edge, 1] - zw[edge, 0])
    # Visible crossing: the inside pixel shows surface, the outside one lies behind the edge.
    keep = on_screen & torch.isfinite(depth[inside_pix]) & (depth[outside_pix] > edge_zw)
    dist = torch.where(inside_first, hit - first, first + 1 - hit)
    keep = keep.nonzero().squeeze(1)
    return _nearest_per_pair(keep, torch.minimum(pix_first, pix_second)[keep], dist[keep],
                             edge, line_i, first, inside_first, inside_pix, outside_pix)


def _nearest_per_pair(keep, pair, dist, *columns):
    """Keep, for every pair id, the crossing with the smallest dist; gather `columns`."""
    order = torch.argsort(dist)
    order = order[torch.argsort(pair[order], stable=True)]
    sorted_pair = pair[order]
    leader = torch.ones_like(sorted_pair, dtype=torch.bool)
    leader[1:] = sorted_pair[1:] != sorted_pair[:-1]
    chosen = keep[order[leader]]
    return tuple(column[chosen] for column in columns)


def _blend_deltas(color, pos, view, ends, depth, axis, height, width) -> tuple[Tensor, Tensor]:
    """Target pixel ids (N,) and colour deltas (N, C) of silhouette crossings along `axis`."""
    with torch.no_grad():
        edge, line, first, inside_first, inside_pix, outside_pix = _edge_crossings(
            pos.detach(), view, ends, depth, axis, height, width)
    # Differentiable recompute of the crossing from the edge's clip-space end points.
    along, across = _split_axes(pos[view[edge, None], ends[edge, :2]], axis, height, width)
    t = (line.to(pos.dtype) - across[:, 0]) / (across[:, 1] - across[:, 0])
    hit = along[:, 0] + t * (along[:, 1] - along[:, 0])
    dist = torch.where(inside_first, hit - first.to(pos.dtype), first.to(pos.dtype) + 1.0 - hit)
    coverage_past_mid = dist - 0.5
    # The surface spills into the outside pixel, or the outside shows through the inside one.
    spills = coverage_past_mid > 0
    target = torch.where(spills, outside_pix, inside_pix)
    source = torch.where(spills, inside_pix, outside_pix)
    flat = color.reshape(-1, color.shape[-1])
    return target, coverage_past_mid.abs()[:, None].to(color.dtype) * (flat[source] - flat[target])


def antialias(color: Tensor, rast: Tensor, pos: Tensor, tri: Tensor, topology: Tensor | None = None,
              backend: str = "auto") -> Tensor:
    """Silhouette-edge antialiasing; nvdiffrast's `antialias` contract.

    color: (B, H, W, C) float; rast: (B, H, W, 4) from `rasterize(pos, tri, ...)`;
    pos: (B, V, 4) clip-space vertices; tri: (F, 3) int; topology: optional (F, 3) from
    `antialias_topology(tri)` (torch backend only; computed when None).
    Returns (B, H, W, C). Every silhouette edge (boundary edge, or edge between a front-
    and a back-facing face) is walked across the rows (steep edges) or columns (shallow
    ones) it spans; where it crosses the segment between two pixel centres, is not hidden
    (the outside pixel lies behind it) and the inside pixel shows surface, the pixel on
    the far side of the midpoint is blended with the other by the crossing's distance
    from the midpoint. Edges with an end behind the eye are skipped. Differentiable
    w.r.t. color and pos (through the crossing points).
    """
    _check_pos_tri(pos, tri)
    if _use_nvdiffrast(backend, color):
        return _nvdiffrast().antialias(color.contiguous(), rast, pos.float().contiguous(), tri.int().contiguous())
    tri = tri.long()
    topology = antialias_topology(tri) if topology is None else topology.long()
    height, width = color.shape[1:3]
    with torch.no_grad():
        view, ends = _silhouettes(pos.detach(), tri, topology)
        covered = rast[..., 3].detach() > 0
        depth = torch.where(covered, rast[..., 2].detach(), torch.full_like(rast[..., 2], float("inf"))).reshape(-1)
    if view.numel() == 0:
        return color
    blends = [_blend_deltas(color, pos, view, ends, depth, axis, height, width) for axis in (2, 1)]
    target = torch.cat([b[0] for b in blends])
    delta = torch.cat([b[1] for b in blends])
    flat = color.reshape(-1, color.shape[-1]).index_add(0, target, delta)
    return flat.view_as(color)


# --------------------------------------------------------------------------- texture


def texture(tex: Tensor, uv: Tensor, filter_mode: str = "linear", boundary_mode: str = "wrap",
            backend: str = "auto") -> Tensor:
    """Texture lookup; nvdiffrast's `texture` contract without mipmaps.

    tex: (B, Ht, Wt, C) float (batch 1 broadcasts); uv: (B, H, W, 2) with u along the width
    and v along the height of `tex` as stored (v = 0 is row 0), texel (r, c) centred at
    ((c + 0.5) / Wt, (r + 0.5) / Ht). filter_mode: "linear" | "nearest"; boundary_mode:
    "wrap" | "clamp" | "zero". Returns (B, H, W, C), differentiable w.r.t. tex and uv.
    """
    if filter_mode not in FILTER_MODES or boundary_mode not in BOUNDARY_MODES:
        raise ValueError(f"filter_mode in {FILTER_MODES}, boundary_mode in {BOUNDARY_MODES}")
    if _use_nvdiffrast(backend, uv):
        return _nvdiffrast().texture(tex.contiguous(), uv.contiguous(), filter_mode=filter_mode,
                                     boundary_mode=boundary_mode)
    image = tex.permute(0, 3, 1, 2)
    tex_h, tex_w = tex.shape[1:3]
    if boundary_mode == "wrap":
        image = _wrapped(image)
        scale = torch.tensor([tex_w, tex_h], device=uv.device, dtype=uv.dtype)
        grid = (torch.remainder(uv, 1.0) * scale + 1.0) / (scale + 2.0) * 2.0 - 1.0
        padding = "border"
    else:
        grid = uv * 2.0 - 1.0
        padding = "border" if boundary_mode == "clamp" else "zeros"
    mode = "bilinear" if filter_mode == "linear" else "nearest"
    image = image.expand(uv.shape[0], -1, -1, -1)
    out = F.grid_sample(image, grid.to(image.dtype), mode=mode, padding_mode=padding, align_corners=False)
    return out.permute(0, 2, 3, 1)


@dataclass
class _Padding:
    """A texture padded for "wrap" and what it was padded from. Holding the source means no other
    tensor can take its memory while it is the key."""

    source: Tensor | None = None
    version: int = -1
    padded: Tensor | None = None


# The last wrapped texture: a loop samples one constant texture every iteration, and padding a
# 1024² texture costs more than the lookups.
_LAST_WRAPPED = _Padding()


def _same_view(a: Tensor, b: Tensor) -> bool:
    return (a.data_ptr(), a.shape, a.stride(), a.dtype, a.device) == (b.data_ptr(), b.shape, b.stride(), b.dtype, b.device)


def _wrapped(image: Tensor) -> Tensor:
    """(B, C, H, W) -> (B, C, H + 2, W + 2): one wrapped texel on each side lets bilinear
    filtering blend across the seam. Reused while the same view of the same memory is
    unchanged (views share their version counter) and needs no gradient."""
    last = _LAST_WRAPPED
    constant = not (torch.is_grad_enabled() and image.requires_grad)
    if constant and last.source is not None and _same_view(last.source, image) and last.version == image._version:
        return last.padded
    padded = F.pad(image, (1, 1, 1, 1), mode="circular")
    if constant:
        last.source, last.version, last.padded = image, image._version, padded
    return padded

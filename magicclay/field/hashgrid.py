"""Multi-resolution hash-grid encoding (instant-NGP), pure torch, cpu and cuda.

Each level l has a grid of resolution R_l = floor(base * scale**l) cells per axis over the
box; its (R_l + 1)**3 vertices index a feature table directly while they fit in the table
("dense" coarse levels) and through a spatial hash otherwise. A point's feature at a level
is the trilinear blend of its cell's 8 corner features; levels are concatenated.

Two interchangeable evaluation paths:
- `HashGridFunction` (default): a custom autograd function that saves only the points and
  never materialises the (L, N, 8, F) gathered corner features (autograd saves ~12× more).
  Its backward recomputes corner indices and accumulates into the table; that backward is a
  custom function too, with an explicit double backward, so the Eikonal loss costs one
  table-sized accumulator instead of autograd's one per corner and gather. Its three passes
  come as `Kernels`: vectorised torch (any device), or the native CPU kernels of
  `hashgrid_cpu.cpp` (built on first use by `magicclay.field.native`), several times
  faster because they keep a cell's corners in registers instead of (L, N) temporaries.
- `encode_reference`: plain autograd over gathers, the oracle for tests and the baseline
  of the benchmark.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from magicclay.field import native
from magicclay.field.kernels import Kernels

# Primes of the instant-NGP spatial hash (Teschner et al.); the x axis uses 1 for coherence.
HASH_PRIMES = (1, 2654435761, 805459861)
# The 8 corners of a cell as (dx, dy, dz) bits, in a fixed order shared by forward/backward.
CORNER_BITS = tuple((c & 1, (c >> 1) & 1, (c >> 2) & 1) for c in range(8))
# Initial table values are U(-a, a) with this a, as in instant-NGP: small, so the MLP starts
# near its bias and the coarse levels dominate early.
TABLE_INIT_RANGE = 1e-4
# Kernel backends of `HashGrid` (see `select_kernels`).
AUTO, TORCH_BACKEND, NATIVE_BACKEND = "auto", "torch", "native"
BACKENDS = (AUTO, TORCH_BACKEND, NATIVE_BACKEND)


@dataclass(frozen=True)
class HashGridConfig:
    """Numbers of the authors' configuration (docs/hyperparameters.md)."""

    levels: int = 16
    features_per_level: int = 2
    log2_table_size: int = 19
    base_resolution: int = 16
    per_level_scale: float = 1.447
    box_min: float = -2.0
    box_max: float = 2.0

    @property
    def output_dim(self) -> int:
        return self.levels * self.features_per_level

    def resolutions(self) -> list[int]:
        return [int(math.floor(self.base_resolution * self.per_level_scale**level)) for level in range(self.levels)]


class _LevelLayout:
    """Per-level resolution, table offset and hash mask as tensors on one device.

    Dense levels come first (resolutions grow with the level), so each point's levels split
    into one dense block and one hashed block that are indexed without a per-element branch.
    """

    def __init__(self, config: HashGridConfig, device: torch.device | str = "cpu") -> None:
        table_size = 1 << config.log2_table_size
        resolutions = config.resolutions()
        sizes = [min((r + 1) ** 3, table_size) for r in resolutions]
        self.dense_levels = sum((r + 1) ** 3 <= table_size for r in resolutions)
        offsets = [0]
        for size in sizes[:-1]:
            offsets.append(offsets[-1] + size)
        self.total_rows = offsets[-1] + sizes[-1]
        self.hash_mask = table_size - 1
        self.resolution = torch.tensor(resolutions, dtype=torch.int64, device=device)
        self.offset = torch.tensor(offsets, dtype=torch.int64, device=device)

    def to(self, device: torch.device | str) -> "_LevelLayout":
        self.resolution = self.resolution.to(device)
        self.offset = self.offset.to(device)
        return self


class _Cells:
    """Everything about the cells containing N points at L levels that corners are built from.

    `factors[axis][bit]` (L, N) are the trilinear factors (1 - frac, frac); `terms[axis][bit]`
    (L, N) int64 are per-axis index terms, combined by a sum on dense levels and by XOR on
    hashed levels, so each corner costs two integer ops instead of a full index computation.
    """

    def __init__(self, unit_points: Tensor, layout: _LevelLayout) -> None:
        self.layout = layout
        resolution = layout.resolution.to(unit_points.dtype)[:, None, None]
        position = unit_points.clamp(0.0, 1.0)[None] * resolution
        # Points on the upper box face belong to the last cell (frac = 1), keeping corners in range.
        lower = torch.minimum(position.detach().floor(), resolution - 1).to(torch.int64)
        self.frac = position - lower.to(unit_points.dtype)
        frac = self.frac.unbind(-1)
        self.factors = [(1.0 - f, f) for f in frac]
        self.terms = [self._axis_terms(lower[..., axis], axis) for axis in range(3)]

    def _axis_terms(self, coordinate: Tensor, axis: int) -> tuple[Tensor, Tensor]:
        layout, k = self.layout, self.layout.dense_levels
        stride = (layout.resolution[:k, None] + 1) ** axis
        dense = coordinate[:k] * stride
        dense_next = dense + stride
        if axis == 0:
            dense, dense_next = dense + layout.offset[:k, None], dense_next + layout.offset[:k, None]
        hashed = coordinate[k:] * HASH_PRIMES[axis]
        hashed_next = hashed + HASH_PRIMES[axis]
        return torch.cat((dense, hashed)), torch.cat((dense_next, hashed_next))

    def rows(self, bits: tuple[int, int, int]) -> Tensor:
        """Table row (L, N) int64 of one corner of every point's cell at every level."""
        k = self.layout.dense_levels
        tx, ty, tz = (self.terms[axis][bit] for axis, bit in enumerate(bits))
        dense = tx[:k] + ty[:k] + tz[:k]
        hashed = torch.bitwise_xor(torch.bitwise_xor(tx[k:], ty[k:]), tz[k:])
        # Hashed levels have a power-of-two table, so the modulo is a mask.
        hashed = torch.bitwise_and(hashed, self.layout.hash_mask) + self.layout.offset[k:, None]
        return torch.cat((dense, hashed))

    def weight(self, bits: tuple[int, int, int]) -> Tensor:
        """Trilinear weight (L, N) of one corner."""
        return self.factors[0][bits[0]] * self.factors[1][bits[1]] * self.factors[2][bits[2]]

    def weight_hessian_times(self, bits: tuple[int, int, int], vectors: Tensor) -> Tensor:
        """Hessian of one corner's weight w.r.t. frac (only off-diagonal terms) times vectors (L, N, 3)."""
        fx, fy, fz = (self.factors[axis][bit] for axis, bit in enumerate(bits))
        sx, sy, sz = (2.0 * bit - 1.0 for bit in bits)
        hxy, hxz, hyz = sx * sy * fz, sx * sz * fy, sy * sz * fx
        vx, vy, vz = vectors.unbind(-1)
        return torch.stack((hxy * vy + hxz * vz, hxy * vx + hyz * vz, hxz * vx + hyz * vy), dim=-1)

    def weight_gradient(self, bits: tuple[int, int, int]) -> Tensor:
        """d(weight)/d(frac) (L, N, 3) of one corner."""
        fx, fy, fz = (self.factors[axis][bit] for axis, bit in enumerate(bits))
        sx, sy, sz = (2.0 * bit - 1.0 for bit in bits)
        return torch.stack((sx * fy * fz, sy * fx * fz, sz * fx * fy), dim=-1)


def _gather(table: Tensor, rows: Tensor) -> Tensor:
    """table[rows] for rows (L, N) -> (L, N, F)."""
    return table.index_select(0, rows.reshape(-1)).reshape(*rows.shape, table.shape[1])


def encode_reference(unit_points: Tensor, table: Tensor, layout: _LevelLayout) -> Tensor:
    """Plain-autograd encoding; same contract as `HashGridFunction.apply`."""
    cells = _Cells(unit_points, layout)
    out = 0.0
    for bits in CORNER_BITS:
        out = out + cells.weight(bits)[..., None] * _gather(table, cells.rows(bits))
    return out.permute(1, 0, 2)


def _position_scale(unit_points: Tensor, layout: _LevelLayout) -> Tensor:
    """d(frac)/d(point) (L, N, 3): the level resolution, 0 on coordinates that clamping holds."""
    resolution = layout.resolution.to(unit_points.dtype)[:, None, None]
    inside = ((unit_points >= 0.0) & (unit_points <= 1.0)).to(unit_points.dtype)
    return resolution * inside[None]


# The torch kernels work level-major, (L, N, ...) like `_Cells`; the contract's features and
# their gradients are point-major (N, L, F).

def _torch_forward(unit_points: Tensor, table: Tensor, layout: _LevelLayout) -> Tensor:
    cells = _Cells(unit_points, layout)
    out = None
    for bits in CORNER_BITS:
        term = cells.weight(bits)[..., None] * _gather(table, cells.rows(bits))
        out = term if out is None else out.add_(term)
    return out.permute(1, 0, 2).contiguous()


def _torch_backward(unit_points: Tensor, table: Tensor, grad_out: Tensor, layout: _LevelLayout,
                    want_points: bool, want_table: bool) -> tuple[Tensor | None, Tensor | None]:
    cells = _Cells(unit_points, layout)
    grad_out = grad_out.permute(1, 0, 2)
    grad_table = torch.zeros_like(table) if want_table else None
    grad_frac = torch.zeros_like(cells.frac) if want_points else None
    for bits in CORNER_BITS:
        rows = cells.rows(bits)
        if want_table:
            contribution = cells.weight(bits)[..., None] * grad_out
            grad_table.index_add_(0, rows.reshape(-1), contribution.reshape(-1, table.shape[1]))
        if want_points:
            feature_dot = (_gather(table, rows) * grad_out).sum(-1, keepdim=True)
            grad_frac.add_(feature_dot * cells.weight_gradient(bits))
    grad_points = (grad_frac * _position_scale(unit_points, layout)).sum(0) if want_points else None
    return grad_points, grad_table


def _torch_double_backward(unit_points: Tensor, table: Tensor, grad_out: Tensor, layout: _LevelLayout,
                           upstream_points: Tensor | None, upstream_table: Tensor | None,
                           needs: tuple[bool, bool, bool]) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
    cells = _Cells(unit_points, layout)
    scale = _position_scale(unit_points, layout)
    grad_out = grad_out.permute(1, 0, 2)
    need_points, need_table, need_grad_out = needs
    d_grad_out = torch.zeros_like(grad_out) if need_grad_out else None
    d_table = torch.zeros_like(table) if need_table and upstream_points is not None else None
    d_frac = torch.zeros_like(cells.frac) if need_points else None
    # Upstream on grad_points seen in frac coordinates: S = scale · P, shape (L, N, 3).
    scaled = scale * upstream_points[None] if upstream_points is not None else None
    for bits in CORNER_BITS:
        rows = cells.rows(bits)
        if upstream_table is not None:
            table_rows = _gather(upstream_table, rows)
            if need_grad_out:
                d_grad_out.add_(cells.weight(bits)[..., None] * table_rows)
            if need_points:
                d_frac.add_((table_rows * grad_out).sum(-1, keepdim=True) * cells.weight_gradient(bits))
        if scaled is not None:
            directional = (cells.weight_gradient(bits) * scaled).sum(-1, keepdim=True)
            features = _gather(table, rows)
            if need_grad_out:
                d_grad_out.add_(directional * features)
            if d_table is not None:
                d_table.index_add_(0, rows.reshape(-1), (directional * grad_out).reshape(-1, table.shape[1]))
            if need_points:
                d_frac.add_((features * grad_out).sum(-1, keepdim=True) * cells.weight_hessian_times(bits, scaled))
    d_points = (d_frac * scale).sum(0) if need_points else None
    return d_points, d_table, None if d_grad_out is None else d_grad_out.permute(1, 0, 2)


def _torch_jacobian_forward(unit_points: Tensor, table: Tensor, layout: _LevelLayout) -> tuple[Tensor, Tensor]:
    cells = _Cells(unit_points, layout)
    scale = _position_scale(unit_points, layout)
    out = jacobian = None
    for bits in CORNER_BITS:
        features = _gather(table, cells.rows(bits))
        term = cells.weight(bits)[..., None] * features
        jacobian_term = (cells.weight_gradient(bits) * scale)[..., :, None] * features[..., None, :]
        out = term if out is None else out.add_(term)
        jacobian = jacobian_term if jacobian is None else jacobian.add_(jacobian_term)
    # (L, N, F), (L, N, 3, F) -> the point-major layouts of the contract.
    return out.permute(1, 0, 2).contiguous(), jacobian.permute(1, 2, 0, 3).contiguous()


def _torch_jacobian_backward(unit_points: Tensor, table: Tensor, grad_out: Tensor, grad_jacobian: Tensor,
                             layout: _LevelLayout) -> Tensor:
    cells = _Cells(unit_points, layout)
    scale = _position_scale(unit_points, layout)
    grad_out, grad_jacobian = grad_out.permute(1, 0, 2), grad_jacobian.permute(2, 0, 1, 3)
    grad_table = torch.zeros_like(table)
    for bits in CORNER_BITS:
        slope = (cells.weight_gradient(bits) * scale)[..., :, None]
        contribution = cells.weight(bits)[..., None] * grad_out + (slope * grad_jacobian).sum(-2)
        grad_table.index_add_(0, cells.rows(bits).reshape(-1), contribution.reshape(-1, table.shape[1]))
    return grad_table


TORCH_KERNELS = Kernels("torch", _torch_forward, _torch_backward, _torch_double_backward,
                        _torch_jacobian_forward, _torch_jacobian_backward)


def select_kernels(device: torch.device, backend: str = AUTO) -> Kernels:
    """The kernels `HashGrid` uses on `device`: "auto" takes the native CPU kernels when they
    build (magicclay.field.native) and torch otherwise; "torch" and "native" force one."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown hash-grid backend {backend!r}, expected one of {BACKENDS}")
    if backend == TORCH_BACKEND or device.type != "cpu":
        if backend == NATIVE_BACKEND:
            raise RuntimeError(f"the native hash-grid kernels run on the cpu, not {device}")
        return TORCH_KERNELS
    kernels = native.cpu_kernels(required=backend == NATIVE_BACKEND)
    return kernels if kernels is not None else TORCH_KERNELS


class HashGridFunction(torch.autograd.Function):
    """(unit_points (N,3) in [0,1], table (rows, F), layout, kernels) -> features (N, L, F).

    Gradients flow to `table` and `unit_points`; the backward is `_HashGridBackward`, itself
    differentiable, so double backward (Eikonal loss) costs one table-sized accumulator.
    `kernels` defaults to the torch implementation.
    """

    @staticmethod
    def forward(ctx, unit_points: Tensor, table: Tensor, layout: _LevelLayout, kernels: Kernels = TORCH_KERNELS) -> Tensor:
        ctx.save_for_backward(unit_points, table)
        ctx.layout, ctx.kernels = layout, kernels
        return kernels.forward(unit_points, table, layout)

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor | None, Tensor | None, None, None]:
        unit_points, table = ctx.saved_tensors
        grad_points, grad_table = _HashGridBackward.apply(unit_points, table, grad_out.contiguous(), ctx.layout,
                                                          ctx.kernels, *ctx.needs_input_grad[:2])
        return grad_points, grad_table, None, None


class _HashGridBackward(torch.autograd.Function):
    """(unit_points, table, grad_out, layout, kernels, want_points, want_table) -> (grad_points, grad_table).

    grad_table[r] = Σ w_c g over the corners c that map to row r; grad_points = Σ (table[row_c]·g)
    ∇w_c · d(frac)/d(point). Its backward covers all three tensor inputs, including the
    trilinear weights' (off-diagonal) Hessian for second derivatives w.r.t. the points.
    """

    @staticmethod
    def forward(ctx, unit_points: Tensor, table: Tensor, grad_out: Tensor, layout: _LevelLayout, kernels: Kernels,
                want_points: bool, want_table: bool) -> tuple[Tensor | None, Tensor | None]:
        ctx.save_for_backward(unit_points, table, grad_out)
        ctx.layout, ctx.kernels = layout, kernels
        return kernels.backward(unit_points, table, grad_out, layout, want_points, want_table)

    @staticmethod
    def backward(ctx, upstream_points: Tensor | None, upstream_table: Tensor | None):
        unit_points, table, grad_out = ctx.saved_tensors
        d_points, d_table, d_grad_out = ctx.kernels.double_backward(
            unit_points, table, grad_out, ctx.layout, upstream_points, upstream_table, tuple(ctx.needs_input_grad[:3]))
        return d_points, d_table, d_grad_out, None, None, None, None


class HashGridJacobianFunction(torch.autograd.Function):
    """(unit_points (N,3), table, layout, kernels) -> (features (N,L,F), jacobian (N,3,L,F)),
    jacobian[n, a, l, k] = ∂features[n, l, k] / ∂unit_points[n, a]. Point-major (as
    `HashGridFunction`) so that the module's (N, D) views need no copy.

    The points are constants of this op: gradients flow to the table only, in one pass. This
    is how normals and the Eikonal term are computed at sample points that depend on nothing
    trainable (ray samples, fit samples), without the double backward of `HashGridFunction`.
    """

    @staticmethod
    def forward(ctx, unit_points: Tensor, table: Tensor, layout: _LevelLayout,
                kernels: Kernels = TORCH_KERNELS) -> tuple[Tensor, Tensor]:
        ctx.save_for_backward(unit_points, table)
        ctx.layout, ctx.kernels = layout, kernels
        return kernels.jacobian_forward(unit_points, table, layout)

    @staticmethod
    def backward(ctx, grad_out: Tensor | None, grad_jacobian: Tensor | None):
        unit_points, table = ctx.saved_tensors
        if not ctx.needs_input_grad[1]:
            return None, None, None, None
        levels, count, features = ctx.layout.resolution.shape[0], unit_points.shape[0], table.shape[1]
        if grad_out is None:
            grad_out = table.new_zeros(count, levels, features)
        if grad_jacobian is None:
            grad_jacobian = table.new_zeros(count, 3, levels, features)
        grad_table = ctx.kernels.jacobian_backward(unit_points, table, grad_out.contiguous(),
                                                   grad_jacobian.contiguous(), ctx.layout)
        return None, grad_table, None, None


class HashGrid(nn.Module):
    """Hash-grid encoding module: points (N, 3) world -> features (N, levels * features_per_level).

    Points outside [box_min, box_max]^3 are clamped to the box (zero positional gradient there).
    The output dtype follows the table (float32 by default; `.double()` for gradchecks).
    `backend` picks the custom function's kernels (`select_kernels`); `use_custom_backward=False`
    evaluates with plain autograd instead (`encode_reference`).
    """

    def __init__(self, config: HashGridConfig = HashGridConfig(), use_custom_backward: bool = True,
                 backend: str = AUTO) -> None:
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"unknown hash-grid backend {backend!r}, expected one of {BACKENDS}")
        self.config = config
        self.use_custom_backward = use_custom_backward
        self.backend = backend
        self.layout = _LevelLayout(config)
        table = torch.empty(self.layout.total_rows, config.features_per_level)
        self.table = nn.Parameter(table.uniform_(-TABLE_INIT_RANGE, TABLE_INIT_RANGE))

    def _apply(self, fn, recurse=True):
        module = super()._apply(fn, recurse)
        self.layout.to(self.table.device)
        return module

    @property
    def output_dim(self) -> int:
        return self.config.output_dim

    def to_unit(self, points: Tensor) -> Tensor:
        """World points (N, 3) -> box-normalised points (N, 3) in [0, 1] inside the box."""
        return (points.to(self.table.dtype) - self.config.box_min) / self.unit_extent

    def forward(self, points: Tensor) -> Tensor:
        unit = self.to_unit(points)
        if self.use_custom_backward:
            kernels = select_kernels(self.table.device, self.backend)
            features = HashGridFunction.apply(unit, self.table, self.layout, kernels)
        else:
            features = encode_reference(unit, self.table, self.layout)
        return features.reshape(points.shape[0], self.output_dim)

    def encode_with_jacobian(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """World points (N, 3), treated as constants -> (features (N, D), unit_jacobian (N, 3, D)),
        unit_jacobian[n, a, d] = ∂features[n, d] / ∂unit[n, a] for the box-normalised points
        (divide by `unit_extent` for world units; callers do it after contracting, on (N, 3)).
        Gradients reach the table only (`HashGridJacobianFunction`)."""
        unit = self.to_unit(points.detach())
        kernels = select_kernels(self.table.device, self.backend)
        features, jacobian = HashGridJacobianFunction.apply(unit, self.table, self.layout, kernels)
        count = points.shape[0]
        return features.reshape(count, self.output_dim), jacobian.reshape(count, 3, self.output_dim)

    @property
    def unit_extent(self) -> float:
        """World length of the box edge: d(world)/d(unit)."""
        return self.config.box_max - self.config.box_min

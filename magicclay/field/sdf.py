"""Neural SDF + appearance field: hash grid, SDF head and RGB head sharing the grid.

Convention (the paper's): negative inside, positive outside, world units.

`SDFField` = optional frozen "bias" SDF (the network fitted to the input mesh, see
`magicclay.field.fit`) + a trainable residual network whose SDF output layer starts at zero,
so at step 0 the field is exactly the fitted shape while every parameter can still move.
The NeuS variance lives here too (s = exp(10 θ), θ₀ = 0.3) so one optimizer covers the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor, nn

from magicclay.field import native
from magicclay.field.hashgrid import HashGrid, HashGridConfig

NEUS_INIT_THETA = 0.3
NEUS_THETA_SCALE = 10.0
# Central differences along each axis; small w.r.t. the finest hash cell (4 / 4100 ≈ 1e-3).
DEFAULT_FD_EPS = 1e-3
RGB_CHANNELS = 3
# Nodes per axis of the dense cache of the frozen bias used by `SDFField.pruning_sdf`: over the
# unit-radius render bound a node spacing of 0.016, whose trilinear error (≲1e-3 where Spot's
# ears curve most) is far below the band of samples that carry volume-rendering weight.
BIAS_CACHE_RESOLUTION = 128
BIAS_CACHE_CHUNK = 1 << 18
# Rows per block of an evaluation without a graph: a block's (rows, hidden) activations stay
# in the L2 cache. Measured on 150k points, one thread: the SDF head took 9.6-10 ms in blocks of
# 8192 against 32-43 ms at once, with the same bits (every op is row by row).
NO_GRAD_BLOCK = 8192
# The dtypes the native trilinear read takes; others (half, bfloat16) go through grid_sample.
NATIVE_DTYPES = (torch.float32, torch.float64)


@dataclass(frozen=True)
class FieldConfig:
    grid: HashGridConfig = field(default_factory=HashGridConfig)
    hidden_dim: int = 64
    hidden_layers: int = 1


def _mlp(in_dim: int, hidden_dim: int, hidden_layers: int, out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(hidden_layers):
        # In place: a Linear's output is a fresh tensor its backward does not read, and a new
        # (N, hidden) buffer per call costs more than the ReLU itself on CPU.
        layers += [nn.Linear(width, hidden_dim), nn.ReLU(inplace=True)]
        width = hidden_dim
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


class SDFNetwork(nn.Module):
    """Hash grid + SDF MLP head + RGB MLP head (sharing the grid features).

    `sdf(points (N,3)) -> (N,)`, `rgb(points (N,3)) -> (N,3)` in [0,1],
    `forward(points) -> (sdf (N,), rgb (N,3))` with one grid evaluation.
    dtype follows the parameters (float32 by default); inputs are cast to it.
    """

    def __init__(self, config: FieldConfig = FieldConfig(), zero_sdf_output: bool = False) -> None:
        super().__init__()
        self.config = config
        self.encoding = HashGrid(config.grid)
        self.sdf_head = _mlp(self.encoding.output_dim, config.hidden_dim, config.hidden_layers, 1)
        self.rgb_head = _mlp(self.encoding.output_dim, config.hidden_dim, config.hidden_layers, RGB_CHANNELS)
        if zero_sdf_output:
            nn.init.zeros_(self.sdf_head[-1].weight)
            nn.init.zeros_(self.sdf_head[-1].bias)

    def sdf(self, points: Tensor) -> Tensor:
        return _in_blocks(self.sdf_head, self.encoding(points)).squeeze(-1)

    def rgb(self, points: Tensor) -> Tensor:
        return torch.sigmoid(_in_blocks(self.rgb_head, self.encoding(points)))

    def forward(self, points: Tensor) -> tuple[Tensor, Tensor]:
        features = self.encoding(points)
        return _in_blocks(self.sdf_head, features).squeeze(-1), torch.sigmoid(_in_blocks(self.rgb_head, features))

    def evaluate(self, points: Tensor, with_rgb: bool = True) -> tuple[Tensor, Tensor | None, Tensor]:
        """points (N,3), constants -> (sdf (N,), rgb (N,3) or None, ∇sdf (N,3)) in one pass.

        The gradient is the grid's Jacobian times the SDF head's input gradient, both
        differentiable w.r.t. the parameters with first-order autograd only (no double
        backward); no gradient flows to `points`.
        """
        features, jacobian = self.encoding.encode_with_jacobian(points)
        sdf, gradient = _in_blocks(self._sdf_and_gradient, features, jacobian)
        rgb = torch.sigmoid(_in_blocks(self.rgb_head, features)) if with_rgb else None
        return sdf, rgb, gradient

    def _sdf_and_gradient(self, features: Tensor, jacobian: Tensor) -> tuple[Tensor, Tensor]:
        sdf, feature_gradient = _with_input_gradient(self.sdf_head, features)
        return sdf, (jacobian * feature_gradient[:, None, :]).sum(-1) / self.encoding.unit_extent

    def grid_parameters(self) -> list[nn.Parameter]:
        return list(self.encoding.parameters())

    def mlp_parameters(self) -> list[nn.Parameter]:
        return list(self.sdf_head.parameters()) + list(self.rgb_head.parameters())


def _in_blocks(evaluate: Callable, *rows: Tensor):
    """`evaluate(*rows)` (row by row: a tensor, or a tuple of tensors) over blocks of
    NO_GRAD_BLOCK rows when no graph is being built, concatenated: the same bits, with
    cache-sized temporaries. With a graph, in one call: blocks would change the order in which
    the backward sums the weights' gradients. (The grid encoding stays one call: its kernels
    block their own sweeps, and the encoding in blocks measured no faster.)"""
    if torch.is_grad_enabled() or rows[0].shape[0] <= NO_GRAD_BLOCK:
        return evaluate(*rows)
    parts = [evaluate(*block) for block in zip(*(r.split(NO_GRAD_BLOCK) for r in rows))]
    if isinstance(parts[0], Tensor):
        return torch.cat(parts)
    return tuple(torch.cat(outputs) for outputs in zip(*parts))


def _with_input_gradient(mlp: nn.Sequential, inputs: Tensor) -> tuple[Tensor, Tensor]:
    """(mlp(inputs) (N,), d mlp / d inputs (N,D)) for a scalar-output Linear/ReLU stack.

    The input gradient is a vector-Jacobian product written out layer by layer, so it is an
    ordinary first-order graph in the weights (the ReLU masks are constants).
    """
    linears = [layer for layer in mlp if isinstance(layer, nn.Linear)]
    if any(not isinstance(layer, (nn.Linear, nn.ReLU)) for layer in mlp) or linears[-1].out_features != 1:
        raise TypeError("input gradients need a Linear/ReLU stack with one output")
    masks = []
    for layer in mlp:
        if isinstance(layer, nn.ReLU):
            masks.append((inputs > 0).to(inputs.dtype))
        inputs = layer(inputs)
    gradient = linears[-1].weight.expand(inputs.shape[0], -1)
    for linear, mask in zip(reversed(linears[:-1]), reversed(masks)):
        gradient = (gradient * mask) @ linear.weight
    return inputs.squeeze(-1), gradient


def _frozen(module: nn.Module) -> nn.Module:
    for parameter in module.parameters():
        parameter.requires_grad_(False)
    return module


class ResidualWeight(nn.Module):
    """w(x) in [0, 1] that scales the residual SDF, read trilinearly with its gradient from a
    dense grid over the cube [-half_extent, half_extent]^3: `grid` (1, 4, R, R, R) holds w and
    ∂w/∂x, ∂w/∂y, ∂w/∂z at the nodes, indexed [z, y, x] as grid_sample reads it. A buffer that
    is not saved: it is rebuilt from the edit's input."""

    def __init__(self, grid: Tensor, half_extent: float) -> None:
        super().__init__()
        self.half_extent = half_extent
        # Channels last: a corner's four values share a cache line (the same bits; with
        # grid_sample, a third faster).
        self.register_buffer("grid", grid.contiguous(memory_format=torch.channels_last_3d), persistent=False)
        # w alone, for the passes that need no gradient: a one-channel read costs far less than
        # four (grid_sample: 13 ms against 85-118 ms at 262k points) and gives channel 0's bits.
        self.register_buffer("value_grid", grid[:, :1].contiguous(), persistent=False)

    def value(self, points: Tensor) -> Tensor:
        """points (N,3) -> w (N,), a constant (no graph)."""
        return self._read(self.value_grid, points)[0]

    def value_and_gradient(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """points (N,3) -> (w (N,), ∇w (N,3)), constants (no graph)."""
        read = self._read(self.grid, points)
        return read[0], read[1:].T

    def _read(self, grid: Tensor, points: Tensor) -> Tensor:
        with torch.no_grad():
            read = read_trilinear(grid, (points.detach() / self.half_extent).to(grid.dtype))
        return read.to(points.dtype)


def read_trilinear(grid: Tensor, where: Tensor) -> Tensor:
    """(C, N): `grid` (1, C, D, H, W) read trilinearly at `where` (N, 3), (x, y, z) in [-1, 1]
    from its first node to its last, the border node beyond: torch's `grid_sample` (bilinear,
    border padding, corners aligned), or on a CPU its native twin (`dense_grid_cpu.cpp`: the
    same bits, at about half the time on the field's grids). No gradient flows."""
    native_read = native.trilinear_op() if grid.device.type == "cpu" and grid.dtype in NATIVE_DTYPES else None
    if native_read is not None:
        return native_read(grid.detach(), where.detach())
    read = torch.nn.functional.grid_sample(grid, where.reshape(1, 1, 1, -1, 3), mode="bilinear",
                                           padding_mode="border", align_corners=True)
    return read.reshape(grid.shape[1], -1)


class SDFField(nn.Module):
    """bias SDF (frozen, optional) + trainable residual SDFNetwork, plus the NeuS variance.

    `bias` is an `nn.Module` mapping points (N,3) -> sdf (N,) (e.g. a fitted `SDFNetwork`'s
    `sdf` wrapped by `SDFOf`, or `SphereSDF`); its parameters are frozen here. Where the
    query points require grad, the bias enters as its first-order expansion about them:
    value and gradient exact, so normals and the Eikonal term see the sum, but its Hessian is
    dropped. Nothing trainable depends on that Hessian (the bias is frozen and the loop's
    sample points are constants), and dropping it spares the bias network a second graph
    and a double backward per query, about a third of the field's cost.
    """

    def __init__(self, config: FieldConfig = FieldConfig(), bias: nn.Module | None = None,
                 neus_init_theta: float = NEUS_INIT_THETA) -> None:
        super().__init__()
        self.residual = SDFNetwork(config, zero_sdf_output=bias is not None)
        self.bias = _frozen(bias) if bias is not None else None
        self.neus_theta = nn.Parameter(torch.tensor(float(neus_init_theta)))
        self._bias_cache: tuple[float, Tensor] | None = None
        # Optional `ResidualWeight`: where it is 0 the field is the bias, whatever the residual.
        self.residual_weight: ResidualWeight | None = None

    @property
    def inv_s(self) -> Tensor:
        """NeuS sharpness s = exp(10 θ), scalar tensor (grows as the surface sharpens)."""
        return torch.exp(NEUS_THETA_SCALE * self.neus_theta)

    def _with_bias(self, points: Tensor, residual: Tensor) -> Tensor:
        if self.bias is None:
            return residual
        return residual + _first_order(self.bias, points).to(residual.dtype)

    def _weighted(self, points: Tensor, residual: Tensor) -> Tensor:
        """residual (N,) times the residual weight at points, differentiable w.r.t. points
        through the weight's gradient (first order, as the bias)."""
        if self.residual_weight is None:
            return residual
        weight, gradient = self.residual_weight.value_and_gradient(points)
        if torch.is_grad_enabled() and points.requires_grad:
            weight = weight + (gradient * (points - points.detach())).sum(-1)
        return residual * weight.to(residual.dtype)

    def sdf(self, points: Tensor) -> Tensor:
        """points (N,3) -> signed distance (N,)."""
        return self._with_bias(points, self._weighted(points, self.residual.sdf(points)))

    def pruning_sdf(self, points: Tensor, half_extent: float) -> Tensor:
        """points (N,3) inside the cube [-half_extent, half_extent]^3 -> sdf (N,), no graph.

        For deciding which volume samples carry weight: the residual network is evaluated,
        the frozen bias is read trilinearly from a dense cache over that cube (built on first
        use, `BIAS_CACHE_RESOLUTION`^3 nodes), halving the cost of the pruning pass.
        """
        with torch.no_grad():
            residual = self.residual.sdf(points)
            if self.residual_weight is not None:
                residual = residual * self.residual_weight.value(points).to(residual.dtype)
            if self.bias is None:
                return residual
            cache = self._bias_grid(half_extent, residual.device)
            bias = read_trilinear(cache, (points / half_extent).to(cache.dtype))
            return residual + bias.reshape(-1).to(residual.dtype)

    def _bias_grid(self, half_extent: float, device: torch.device) -> Tensor:
        """(1, 1, R, R, R) bias SDF at the nodes of the cube, indexed [z, y, x] as grid_sample reads it."""
        if self._bias_cache is not None and self._bias_cache[0] == half_extent and self._bias_cache[1].device == device:
            return self._bias_cache[1]
        axis = torch.linspace(-half_extent, half_extent, BIAS_CACHE_RESOLUTION, device=device)
        z, y, x = torch.meshgrid(axis, axis, axis, indexing="ij")
        nodes = torch.stack((x, y, z), dim=-1).reshape(-1, 3)
        values = torch.cat([self.bias(chunk) for chunk in nodes.split(BIAS_CACHE_CHUNK)]).float()
        cache = values.reshape(1, 1, *z.shape)
        self._bias_cache = (half_extent, cache)
        return cache

    def rgb(self, points: Tensor) -> Tensor:
        """points (N,3) -> colour (N,3) in [0,1] from the residual network's shared grid."""
        return self.residual.rgb(points)

    def forward(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """points (N,3) -> (sdf (N,), rgb (N,3)), one grid evaluation of the residual."""
        sdf, rgb = self.residual(points)
        return self._with_bias(points, self._weighted(points, sdf)), rgb

    def sdf_and_gradient(self, points: Tensor, method: str = "analytic", eps: float = DEFAULT_FD_EPS,
                         create_graph: bool | None = None) -> tuple[Tensor, Tensor]:
        """points (N,3) -> (sdf (N,), ∇sdf (N,3)), unnormalised (|∇sdf| ≈ 1 for a true SDF).

        "analytic": autograd through the field; with `create_graph` (default: whether grad
        mode is on) the gradient is itself differentiable, for the Eikonal loss.
        "finite_difference": central differences with step `eps` (6 extra evaluations).
        """
        if method == "finite_difference":
            return self.sdf(points), finite_difference_gradient(self.sdf, points, eps)
        if method != "analytic":
            raise ValueError(f"unknown gradient method {method!r}")
        if not points.requires_grad:
            sdf, _, gradient = self._evaluate(points, False, create_graph)
            return sdf, gradient
        return analytic_gradient(self.sdf, points, create_graph)

    def query(self, points: Tensor, method: str = "analytic", eps: float = DEFAULT_FD_EPS,
              create_graph: bool | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """points (N,3) -> (sdf (N,), rgb (N,3), ∇sdf (N,3)) with one residual grid evaluation.

        Gradient options as in `sdf_and_gradient`; rgb stays differentiable w.r.t. the field.
        """
        if method == "finite_difference":
            sdf, rgb = self(points)
            return sdf, rgb, finite_difference_gradient(self.sdf, points, eps)
        if method != "analytic":
            raise ValueError(f"unknown gradient method {method!r}")
        if not points.requires_grad:
            return self._evaluate(points, True, create_graph)
        outputs: dict[str, Tensor] = {}

        def sdf_keeping_rgb(query_points: Tensor) -> Tensor:
            outputs["sdf"], outputs["rgb"] = self(query_points)
            return outputs["sdf"]

        sdf, gradient = analytic_gradient(sdf_keeping_rgb, points, create_graph)
        rgb = outputs["rgb"] if torch.is_grad_enabled() else outputs["rgb"].detach()
        return sdf, rgb, gradient

    def _evaluate(self, points: Tensor, with_rgb: bool, create_graph: bool | None) -> tuple[Tensor, Tensor | None, Tensor]:
        """The analytic path for constant points: forward-mode gradients (`SDFNetwork.evaluate`)."""
        create_graph = torch.is_grad_enabled() if create_graph is None else create_graph
        with torch.set_grad_enabled(create_graph):
            sdf, rgb, gradient = self.residual.evaluate(points, with_rgb)
        if self.residual_weight is not None:
            weight, weight_gradient = self.residual_weight.value_and_gradient(points)
            sdf, gradient = weight * sdf, weight[:, None] * gradient + sdf[:, None] * weight_gradient
        if self.bias is not None:
            bias_sdf, bias_gradient = _value_and_gradient(self.bias, points)
            sdf, gradient = sdf + bias_sdf.to(sdf.dtype), gradient + bias_gradient.to(gradient.dtype)
        return sdf, rgb, gradient

    def param_groups(self, grid_lr: float = 1e-2, mlp_lr: float = 1e-3, variance_lr: float = 1e-3) -> list[dict]:
        """Adam parameter groups (grid, MLPs, NeuS variance) at the authors' settings by default
        (docs/hyperparameters.md)."""
        return [
            {"params": self.residual.grid_parameters(), "lr": grid_lr},
            {"params": self.residual.mlp_parameters(), "lr": mlp_lr},
            {"params": [self.neus_theta], "lr": variance_lr},
        ]


def field_adam(groups: list[dict], betas: tuple[float, float], eps: float) -> torch.optim.Adam:
    """Adam over a field's parameter groups, on torch's multi-tensor path: the same bits as the
    per-tensor loop it takes on a CPU by default, a quarter faster on a 2^20-row hash table."""
    return torch.optim.Adam(groups, betas=betas, eps=eps, foreach=True)


def _first_order(sdf_fn: nn.Module, points: Tensor) -> Tensor:
    """sdf_fn(points) (N,) whose derivative w.r.t. points is ∇sdf_fn as a constant (no graph
    through sdf_fn): the value plus ∇·(points − points.detach()), which is zero in value."""
    if not (torch.is_grad_enabled() and points.requires_grad):
        with torch.no_grad():
            return sdf_fn(points)
    value, gradient = _value_and_gradient(sdf_fn, points.detach())
    return value + (gradient * (points - points.detach())).sum(-1)


def _value_and_gradient(sdf_fn: nn.Module, points: Tensor) -> tuple[Tensor, Tensor]:
    """(sdf, ∇sdf) of a frozen SDF at constant points, both without a graph."""
    if isinstance(sdf_fn, SDFOf):
        with torch.no_grad():
            sdf, _, gradient = sdf_fn.network.evaluate(points, with_rgb=False)
        return sdf, gradient
    return analytic_gradient(sdf_fn, points, create_graph=False)


def analytic_gradient(sdf_fn: Callable[[Tensor], Tensor], points: Tensor,
                      create_graph: bool | None = None) -> tuple[Tensor, Tensor]:
    """sdf_fn: (N,3) -> (N,); returns (sdf (N,), d sdf / d points (N,3))."""
    create_graph = torch.is_grad_enabled() if create_graph is None else create_graph
    with torch.enable_grad():
        query = points if points.requires_grad else points.detach().requires_grad_(True)
        sdf = sdf_fn(query)
        (gradient,) = torch.autograd.grad(sdf.sum(), query, create_graph=create_graph)
    if not create_graph:
        sdf = sdf.detach()
    return sdf, gradient


def finite_difference_gradient(sdf_fn: Callable[[Tensor], Tensor], points: Tensor, eps: float) -> Tensor:
    """Central-difference gradient (N,3) of sdf_fn (N,3) -> (N,) with step eps."""
    offsets = torch.eye(3, dtype=points.dtype, device=points.device) * eps
    shifted = torch.cat((points[None] + offsets[:, None], points[None] - offsets[:, None]))
    values = sdf_fn(shifted.reshape(-1, 3)).reshape(2, 3, points.shape[0])
    return ((values[0] - values[1]) / (2.0 * eps)).T


class SphereSDF(nn.Module):
    """Analytic sphere SDF |x - centre| - radius: points (N,3) -> (N,). A bias and a test oracle."""

    def __init__(self, radius: float, centre: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        super().__init__()
        self.radius = radius
        self.register_buffer("centre", torch.tensor(centre))

    def forward(self, points: Tensor) -> Tensor:
        return (points - self.centre.to(points.dtype)).norm(dim=-1) - self.radius


class SDFOf(nn.Module):
    """Wraps an `SDFNetwork` so that calling it returns only its SDF: points (N,3) -> (N,)."""

    def __init__(self, network: SDFNetwork) -> None:
        super().__init__()
        self.network = network

    def forward(self, points: Tensor) -> Tensor:
        return self.network.sdf(points)

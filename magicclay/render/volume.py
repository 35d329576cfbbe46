"""Volume rendering of an SDF field (NeuS or VolSDF), full-ray or mesh-guided.

Both renderers sample points along `Cameras.rays`, evaluate the field once per point
(SDF, colour and analytic gradient sharing one grid evaluation) and alpha-composite the
intervals between consecutive samples:
- NeuS (Wang et al. 2021, eq. 13): α = max((Φ_s(f_i) − Φ_s(f_{i+1})) / Φ_s(f_i), 0) from the
  SDF at the interval's two endpoints, Φ_s the logistic CDF with the field's learned s.
- VolSDF (Yariv et al. 2021): density σ = Ψ_β(−f)/β (Laplace CDF) at the interval midpoint,
  β = 1/s, α = 1 − exp(−σ δ).
`render_volume` samples the whole ray inside a bounding sphere or the field's box (uniform,
optionally occupancy-pruned: a no-grad pass finds the intervals that carry weight and only
their endpoints are re-evaluated with gradients). `render_mesh_guided` samples a few points
around the (detached) mesh hit distance, which is what lets the SDF render at 512².

Outputs (B,H,W,C), row 0 = top, keyed like `render_mesh`: "rgb" (..,3) and "normal" (..,3)
premultiplied by opacity (composited over a zero background), "opacity" (..,1), "depth"
(B,H,W) composited ray distance t (premultiplied), plus "sdf_gradient" (N,3): ∇sdf at every
point evaluated with gradients, for the Eikonal loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from magicclay.field.sdf import SDFField
from magicclay.render.camera import Cameras

NEUS = "neus"
VOLSDF = "volsdf"
METHODS = (NEUS, VOLSDF)
# NeuS's stabiliser of the CDF ratio (their reference implementation uses the same order).
NEUS_RATIO_EPS = 1e-5
# Intervals whose weight stays below this in the no-grad pass are dropped when pruning.
DEFAULT_PRUNE_WEIGHT = 1e-4
# The NeuS pruning pass reads the SDF at every PRUNE_STRIDE-th sample first, then bisects
# only the gaps where the field could come near its surface band: a field whose gradient stays
# under PRUNE_LIPSCHITZ cannot dip lower between two read samples than their mean less half
# the gap times that bound. The demo's fields measured at most 3 between adjacent samples;
# with 2, no interval of its 200 iterations changed its keep decision, and the pass read 56%
# of the samples (64% with one level of gaps four samples long).
PRUNE_STRIDE = 8  # a power of two
PRUNE_LIPSCHITZ = 2.0
DEFAULT_SAMPLES_PER_RAY = 64
# A normalised mesh-guided window whose weights sum to less than this fades to zero instead: a
# ray whose window misses the SDF's surface has no normal worth amplifying.
NORMALIZE_FLOOR = 1e-3


@dataclass(frozen=True)
class MeshGuidedConfig:
    """Samples around the mesh hit distance t: `intervals` equal intervals over [t − spread, t + spread].

    The authors' default: two intervals [t − 0.1, t] and [t, t + 0.1] (3 SDF evaluations).
    `normalized` divides the window's weights by their sum (where it reaches NORMALIZE_FLOOR), so
    that a covered pixel composites to full opacity, its colour and normal the window's weighted
    mean, as a closed surface's do in a full render. Without it the window alone holds
    1 − Φ_s(−d)/Φ_s(d) of a ray meeting the surface with SDF ±d at its ends: 0.86 head-on at the
    starting s ≈ 20 and spread 0.1, 0.63 at 60° from it, against a target's 1.
    """

    intervals: int = 2
    spread: float = 0.1
    normalized: bool = False


def interval_alpha(sdf: Tensor, t: Tensor, inv_s: Tensor, method: str = NEUS) -> Tensor:
    """Opacity (R,S−1) of the S−1 intervals between samples with SDF sdf (R,S) at ray distances t (R,S)."""
    if method == NEUS:
        cdf = torch.sigmoid(sdf * inv_s)
        ratio = (cdf[:, :-1] - cdf[:, 1:] + NEUS_RATIO_EPS) / (cdf[:, :-1] + NEUS_RATIO_EPS)
        return ratio.clamp(0.0, 1.0)
    if method == VOLSDF:
        beta = 1.0 / inv_s
        midpoint = 0.5 * (sdf[:, :-1] + sdf[:, 1:])
        # Laplace CDF of −f, split by sign so neither branch overflows.
        half_exp = 0.5 * torch.exp(-midpoint.abs() / beta)
        psi = torch.where(midpoint >= 0, half_exp, 1.0 - half_exp)
        return 1.0 - torch.exp(-(psi / beta) * (t[:, 1:] - t[:, :-1]))
    raise ValueError(f"unknown volume rendering method {method!r}, expected one of {METHODS}")


def composite_weights(alpha: Tensor) -> Tensor:
    """Weights (R,K) = α_k Π_{j<k} (1 − α_j) for interval opacities alpha (R,K)."""
    transmittance = torch.cumprod(torch.cat((torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1]), 1), 1)
    return alpha * transmittance


def _interval_mean(values: Tensor) -> Tensor:
    """(R,S,C) sample values -> (R,S−1,C) interval values (mean of the two endpoints)."""
    return 0.5 * (values[:, :-1] + values[:, 1:])


def _shade(weights: Tensor, t: Tensor, rgb: Tensor, gradient: Tensor) -> dict[str, Tensor]:
    """Composite per-ray images from weights (R,S−1), t (R,S), rgb and gradients (R,S,3)."""
    normal = torch.nn.functional.normalize(gradient, dim=-1)
    w = weights[..., None]
    return {
        "rgb": (w * _interval_mean(rgb)).sum(1),
        "normal": (w * _interval_mean(normal)).sum(1),
        "opacity": weights.sum(1, keepdim=True),
        "depth": (weights * _interval_mean(t[..., None])[..., 0]).sum(1),
    }


def _to_images(per_ray: dict[str, Tensor], rows: Tensor, shape: tuple[int, int, int],
               reference: Tensor) -> dict[str, Tensor]:
    """Scatter per-ray values of rays `rows` (R,) into zero (B,H,W,C) images."""
    images = {}
    total = shape[0] * shape[1] * shape[2]
    for key, value in per_ray.items():
        channels = value.shape[1:]
        canvas = reference.new_zeros(total, *channels, dtype=value.dtype)
        images[key] = canvas.index_put((rows,), value).reshape(*shape, *channels)
    return images


def _ray_interval(origins: Tensor, directions: Tensor, bound_radius: float | None,
                  box: tuple[float, float]) -> tuple[Tensor, Tensor, Tensor]:
    """Entry/exit distances (R,) of rays in the sphere |x| ≤ bound_radius (or the cube box), and a hit mask."""
    if bound_radius is not None:
        b = (origins * directions).sum(-1)
        c = origins.square().sum(-1) - bound_radius**2
        disc = b.square() - c
        root = disc.clamp_min(0.0).sqrt()
        near, far = -b - root, -b + root
        return near.clamp_min(0.0), far, (disc > 0) & (far > 0)
    safe = torch.where(directions.abs() > 0, directions, torch.full_like(directions, torch.finfo(directions.dtype).tiny))
    t0, t1 = (box[0] - origins) / safe, (box[1] - origins) / safe
    near = torch.minimum(t0, t1).amax(-1).clamp_min(0.0)
    far = torch.maximum(t0, t1).amin(-1)
    return near, far, far > near


def render_volume(field: SDFField, cameras: Cameras, resolution: int | tuple[int, int],
                  samples_per_ray: int = DEFAULT_SAMPLES_PER_RAY, method: str = NEUS,
                  bound_radius: float | None = None, prune_weight: float | None = None,
                  generator: torch.Generator | None = None, normal_method: str = "analytic",
                  max_depth: Tensor | None = None) -> dict[str, Tensor]:
    """Full-ray volume render of the SDF field at `resolution` (int or (H, W)).

    samples_per_ray S points per ray between the entry and exit of the sphere of radius
    `bound_radius` about the origin (default: the field's grid box); equally spaced, or
    stratified (one uniform jitter per interval) when a generator is given.
    prune_weight: when set, only intervals whose no-grad weight exceeds it are evaluated with
    gradients (others get α = 0), trading a cheap extra pass for a much smaller graph.
    max_depth: optional (B, H, W) ray distance at which each ray stops (an occluder in front of
    the field's surface: the pixel then shows only what lies before it).
    Returns the images described in the module docstring.
    """
    height, width = (resolution, resolution) if isinstance(resolution, int) else resolution
    origins, directions = cameras.rays(height, width)
    origins, directions = origins.reshape(-1, 3), directions.reshape(-1, 3)
    box = (field.residual.config.grid.box_min, field.residual.config.grid.box_max)
    near, far, hit = _ray_interval(origins, directions, bound_radius, box)
    if max_depth is not None:
        far = torch.minimum(far, max_depth.reshape(-1).to(far))
        hit = hit & (far > near)
    rows = hit.nonzero().squeeze(1)
    origins, directions, near, far = origins[rows], directions[rows], near[rows], far[rows]
    steps = torch.linspace(0.0, 1.0, samples_per_ray, device=origins.device, dtype=origins.dtype)
    steps = steps.expand(rows.shape[0], -1)
    if generator is not None:
        jitter = torch.rand(steps.shape, generator=generator, device=steps.device, dtype=steps.dtype)
        steps = (steps + (jitter - 0.5) / max(samples_per_ray - 1, 1)).clamp(0.0, 1.0).sort(1).values
    t = near[:, None] + (far - near)[:, None] * steps
    points = origins[:, None] + t[..., None] * directions[:, None]
    if prune_weight is None:
        per_ray, gradient = _composite_all(field, points, t, method, normal_method)
    else:
        half_extent = bound_radius if bound_radius is not None else max(abs(box[0]), abs(box[1]))
        per_ray, gradient, active = _composite_pruned(field, points, t, method, normal_method, prune_weight, half_extent)
        rows = rows[active]
    images = _to_images(per_ray, rows, (len(cameras), height, width), origins)
    images["sdf_gradient"] = gradient
    return images


def _composite_all(field: SDFField, points: Tensor, t: Tensor, method: str,
                   normal_method: str, normalized: bool = False) -> tuple[dict[str, Tensor], Tensor]:
    rays, samples = t.shape
    sdf, rgb, gradient = field.query(points.reshape(-1, 3), method=normal_method)
    alpha = interval_alpha(sdf.reshape(rays, samples), t, field.inv_s, method)
    weights = composite_weights(alpha)
    if normalized:
        weights = weights / weights.sum(1, keepdim=True).clamp_min(NORMALIZE_FLOOR)
    return _shade(weights, t, rgb.reshape(rays, samples, 3), gradient.reshape(rays, samples, 3)), gradient


def neus_clear_level(inv_s: Tensor, prune_weight: float) -> Tensor:
    """The SDF value above which a NeuS interval's α stays under half of `prune_weight`
    (infinite when the ratio's stabiliser alone reaches that): α ≤ 2 (1 − Φ_s(f)) + 2ε for
    an interval whose ends both lie above f."""
    room = prune_weight / 4 - NEUS_RATIO_EPS
    if room <= 0:
        return torch.full_like(inv_s, torch.inf)
    return torch.log(torch.as_tensor(1.0 / room - 1.0)) / inv_s


def pruning_sdf_bisected(field: SDFField, points: Tensor, t: Tensor, prune_weight: float,
                        half_extent: float) -> Tensor:
    """The no-grad SDF (R,S) of points (R,S,3) that the NeuS pruning pass decides on.

    Read at every `PRUNE_STRIDE`-th sample and the last, then by bisection: a gap between two
    read samples gets its middle read when the field could reach below `neus_clear_level`
    inside it. What stays unread lies in clear gaps and gets the linear interpolation of its
    read neighbours, whose intervals stay under the pruning weight as the true ones do.
    """
    rays, samples = t.shape
    index = torch.arange(samples, device=t.device)
    read = ((index % PRUNE_STRIDE == 0) | (index == samples - 1)).expand(rays, -1).clone()
    first = field.pruning_sdf(points[read], half_extent)
    sdf = first.new_zeros(rays, samples).masked_scatter_(read, first)
    level = neus_clear_level(field.inv_s.detach(), prune_weight)
    stride = PRUNE_STRIDE
    while stride > 1:
        start = torch.arange(0, samples - 1, stride, device=t.device)
        end = (start + stride).clamp(max=samples - 1)
        middle = start + stride // 2
        start, end, middle = start[middle < end], end[middle < end], middle[middle < end]
        lowest = 0.5 * (sdf[:, start] + sdf[:, end] - PRUNE_LIPSCHITZ * (t[:, end] - t[:, start]))
        # A gap inside a clear gap of the level above has an unread end: it is clear too.
        wanted = read[:, start] & read[:, end] & (lowest < level)
        new = torch.zeros_like(read)
        new[:, middle] = wanted
        sdf.masked_scatter_(new, field.pruning_sdf(points[new], half_extent))
        read |= new
        stride //= 2
    before = torch.where(read, index, 0).cummax(1).values
    after = torch.where(read, index, samples - 1).flip(1).cummin(1).values.flip(1)
    t_before, t_after = t.gather(1, before), t.gather(1, after)
    fraction = (t - t_before) / (t_after - t_before).clamp_min(torch.finfo(t.dtype).tiny)
    return torch.where(read, sdf, torch.lerp(sdf.gather(1, before), sdf.gather(1, after), fraction.to(sdf.dtype)))


def _composite_pruned(field: SDFField, points: Tensor, t: Tensor, method: str, normal_method: str,
                      prune_weight: float, half_extent: float) -> tuple[dict[str, Tensor], Tensor, Tensor]:
    """(per-ray images of the rays that keep an interval, ∇sdf at the evaluated points, (R,)
    mask of those rays): a ray that keeps none composites to zero in every image."""
    rays, samples = t.shape
    with torch.no_grad():
        if method == NEUS:
            coarse_sdf = pruning_sdf_bisected(field, points, t, prune_weight, half_extent)
        else:
            coarse_sdf = field.pruning_sdf(points.reshape(-1, 3), half_extent).reshape(rays, samples)
        keep = composite_weights(interval_alpha(coarse_sdf, t, field.inv_s, method)) > prune_weight
        active = keep.any(1)
    keep, coarse_sdf, points, t = keep[active], coarse_sdf[active], points[active], t[active]
    needed = torch.zeros_like(coarse_sdf, dtype=torch.bool)
    needed[:, :-1] |= keep
    needed[:, 1:] |= keep
    sdf_fine, rgb_fine, gradient = field.query(points[needed], method=normal_method)
    sdf = coarse_sdf.to(sdf_fine.dtype).index_put((needed,), sdf_fine)
    rgb = points.new_zeros(*t.shape, 3, dtype=rgb_fine.dtype).index_put((needed,), rgb_fine)
    grad_image = points.new_zeros(*t.shape, 3, dtype=gradient.dtype).index_put((needed,), gradient)
    alpha = torch.where(keep, interval_alpha(sdf, t, field.inv_s, method), 0.0)
    return _shade(composite_weights(alpha), t, rgb, grad_image), gradient, active


def render_mesh_guided(field: SDFField, cameras: Cameras, depth: Tensor, mask: Tensor,
                       config: MeshGuidedConfig = MeshGuidedConfig(), method: str = NEUS,
                       normal_method: str = "analytic") -> dict[str, Tensor]:
    """Render the SDF with a few samples around the mesh hit distance of each covered pixel.

    depth (B,H,W) float: ray distance t of the mesh hit (`render_mesh(...)["depth"]`), detached
    here; mask (B,H,W) bool: pixels the mesh covers (`face_id >= 0`). Uncovered pixels are
    zero. Samples: t + linspace(−spread, spread, intervals + 1). Returns the images of the
    module docstring at the resolution of `depth`.
    """
    batch, height, width = depth.shape
    origins, directions = cameras.rays(height, width)
    rows = mask.reshape(-1).nonzero().squeeze(1)
    origins, directions = origins.reshape(-1, 3)[rows], directions.reshape(-1, 3)[rows]
    hit = depth.detach().reshape(-1)[rows].to(origins.dtype)
    offsets = torch.linspace(-config.spread, config.spread, config.intervals + 1,
                             device=origins.device, dtype=origins.dtype)
    t = (hit[:, None] + offsets).clamp_min(0.0)
    points = origins[:, None] + t[..., None] * directions[:, None]
    per_ray, gradient = _composite_all(field, points, t, method, normal_method, config.normalized)
    images = _to_images(per_ray, rows, (batch, height, width), origins)
    images["sdf_gradient"] = gradient
    return images

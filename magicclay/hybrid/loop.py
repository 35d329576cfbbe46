"""`run`: the MagicClay optimisation of one edit — read → fit (SDF, then colour on textured inputs) → warm up → guided steps + ROAR.

Data flows one way: the welded input mesh goes in, an edited `SurfaceMesh` in the input's
coordinates (frozen rows restored bit-for-bit) and an appearance function come out.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch
from scipy.ndimage import binary_dilation
from scipy.spatial import cKDTree

from magicclay.errors import Interrupted, OptimizationError
from magicclay.field.fit import FitConfig, fit_sdf_network, sample_barycentrics
from magicclay.field.hashgrid import HashGridConfig
from magicclay.field.sdf import FieldConfig, ResidualWeight, SDFField, SDFNetwork, SDFOf, field_adam
from magicclay.guidance.protocol import GUIDANCE_MASK, Guidance, distinct_guidances
from magicclay.hybrid import losses
from magicclay.hybrid.cage import CageState, limit_surface
from magicclay.hybrid.checkpoint import load_checkpoint, save_checkpoint
from magicclay.hybrid.config import EditConfig
from magicclay.hybrid.events import FIT_PHASE, EventSink, IterationEvent, LossHistory
from magicclay.hybrid.region import ContextMesh, EditFrame, EditPlan, plan_edit
from magicclay.hybrid.renders import RenderSet, kept_pixels, render_all
from magicclay.mesh import SurfaceMesh
from magicclay.mesh.adjacency import build_adjacency, ring_distance, uniform_laplacian
from magicclay.mesh.cleanup import CREASE_MIN_EDGE_SHARE, refine_creases, smooth_folds
from magicclay.mesh.optim import MeshAdamConfig, SmoothingSystem, adam_step, init_state, smoothing_system, strip_state
from magicclay.mesh.quality import CREASE_ANGLE_DEG, FOLD_ANGLE_DEG, dihedral_angles
from magicclay.mesh.roar import RoarConfig, cleanup_flipped_faces, roar_round
from magicclay.render.camera import CameraRanges, Cameras, sample_cameras, sample_cone_cameras
from magicclay.render.mesh_renderer import MeshTexture, texture_colors
from magicclay.timing import PhaseClock

# Per-iteration subset of the freeze point pool: the pool is drawn once, each step samples
# this many (the paper's 100k points per step do not fit a CPU budget).
FREEZE_POINTS_PER_STEP = 8192
# Rings around the selection (either side) whose faces get a second, denser share of the freeze pool.
SEAM_POOL_RINGS = 3
# Points per step of the colour fit to the input texture.
COLOR_FIT_BATCH = 4096
# The soft selection's grid: this many cells across the blend, at most this many nodes per axis
# over the render bound; and its samples of the kept faces.
SOFT_SELECTION_CELLS_PER_WIDTH = 4
SOFT_SELECTION_MAX_RESOLUTION = 128
SOFT_SELECTION_SAMPLES = 1 << 16
# `node_distances`' blocks are this much wider than the search bound, so that rounding in the
# block indices never puts a point within the bound two blocks from its node.
NODE_BLOCK_MARGIN = 1e-9


@dataclass
class EditResult:
    """mesh: edited, input coordinates (a subdivision surface's: its limit surface, the whole of
    it); appearance: points (N,3) local -> rgb (N,3) in [0,1]; cage: a subdivision surface's
    edited cage (input coordinates, its polygons as authored), None for other meshes."""

    mesh: SurfaceMesh
    appearance: Callable[[torch.Tensor], torch.Tensor]
    history: LossHistory
    stats: dict = field(default_factory=dict)
    cage: SurfaceMesh | None = None
    phase_seconds: dict[str, float] = field(default_factory=dict)


@dataclass
class _State:
    mesh: SurfaceMesh
    field: SDFField
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    iteration: int
    history: LossHistory
    # Edge list of `edges_of` (the faces tensor it was built from), rebuilt when the topology changes.
    edges: torch.Tensor | None = None
    edges_of: torch.Tensor | None = None
    # The mesh step's factorised preconditioner, refactorised when the topology changes.
    system: SmoothingSystem | None = None
    # A subdivision surface's cage: the mesh step moves it and `mesh` is its limit surface.
    cage: CageState | None = None

    def mesh_edges(self) -> torch.Tensor:
        if self.edges_of is not self.mesh.faces:
            self.edges = build_adjacency(self.mesh.faces, self.mesh.num_vertices).edges
            self.edges_of = self.mesh.faces
        return self.edges

    def mesh_system(self, config: MeshAdamConfig) -> SmoothingSystem:
        if self.system is None or self.system.faces is not self.mesh.faces:
            self.system = smoothing_system(self.mesh, config)
        return self.system


# The loop's own vertex columns: each vertex's position at iteration 0 (what still vertices are
# judged against, and where the Laplacian term's target comes from), and the SDF's value there
# when the mesh began to move (the level set `loss.level_mesh_from_sdf` holds it on; a vertex a
# remeshing adds gets its parents' blend, like any float column).
START_POSITION = "_start_position"
START_LEVEL = "_start_level"


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        from magicclay.errors import InputError

        raise InputError("--device cuda: no CUDA device is available")
    return torch.device(name)


def run(
    edit_input,
    guidance: Guidance | tuple[Guidance, Guidance] | None,
    config: EditConfig,
    events: Iterable[EventSink] = (),
    checkpoint_path: Path | None = None,
    resume: bool = False,
    camera_fn: Callable[[int, torch.Generator], Cameras] | None = None,
    texture=None,
    plan: EditPlan | None = None,
    cancel: Callable[[], bool] | None = None,
) -> EditResult:
    """Optimise the selected region of `edit_input` (anything with `surface_mesh(device)` and
    `up_axis`) toward `guidance`: one backend for both SDF renders, or a (low-res, high-res)
    pair. `camera_fn(iteration, generator)` replaces the random camera rig (e.g. a fixed set
    of views for reconstruction). `texture` (e.g. `magicclay.usd.shading.FrozenTexture`: uv
    (T,3,2), linear image (H,W,3) row 0 on top, usable (T,) over the input's triangles) draws
    the kept faces in the mesh render, so the appearance field learns the colours around the
    selection. `plan` (magicclay.hybrid.region.plan_edit of the input on the run's device)
    frames and crops the edit; by default it is made from `config.region`. `cancel()` is asked
    after every fit step and iteration: True stops the run with `Interrupted`, after saving the
    checkpoint (also the guidance's own state) when there is one to save. Signals are the
    caller's (the CLI turns SIGINT/SIGTERM into `cancel`). Deterministic for a given
    `config.seed` on CPU."""
    started = time.monotonic()
    clock = PhaseClock()
    device = resolve_device(config.device)
    sinks = list(events)
    cage = edit_input.subdivision_cage(device) if hasattr(edit_input, "subdivision_cage") else None
    if plan is None:
        with clock("plan"):
            moving = None if cage is None else torch.from_numpy(cage.moving()).to(device)
            plan = plan_edit(edit_input.surface_mesh(device), config, moving=moving)
    up_axis = getattr(edit_input, "local_up_axis", None) or getattr(edit_input, "up_axis", "Y")
    if camera_fn is None:
        camera_fn = camera_rig(config, plan.frame, up_axis)
    context = plan.context
    cancel = cancel or _never
    guidances = distinct_guidances(guidance)  # each one's state goes into the checkpoint
    look = KeptTexture.of(texture, device)
    if resume and checkpoint_path is not None and checkpoint_path.exists():
        state = _resume(checkpoint_path, plan, config, device, guidances, cage)
    else:
        state = _start(plan, config, device, sinks, cancel, look, clock)
        state.cage = None if cage is None else CageState.of(cage, plan.working, plan.frame.normalization)
    with clock("freeze_pool"):
        pool = freeze_pool(plan.working, config)
    roar = run_roar_config(config, plan.working)
    while state.iteration < config.schedule.iterations:
        state.iteration += 1
        with clock("guided" if _guided(guidance, config, state.iteration) else "warmup"):
            event = _step(state, guidance, config, pool, camera_fn, look, roar, context, clock)
        state.history(event)
        for sink in sinks:
            sink(event)
        cancelled = cancel()
        due = config.schedule.checkpoint_every and state.iteration % config.schedule.checkpoint_every == 0
        if checkpoint_path is not None and (due or cancelled):
            with clock("checkpoint"):
                save_checkpoint(checkpoint_path, state, config, guidances)
        if cancelled:
            where = f"checkpoint {checkpoint_path} (resume to continue)" if checkpoint_path is not None else "no checkpoint"
            raise Interrupted(f"interrupted at iteration {state.iteration}; {where}", checkpoint_path)
    with clock("finish"):
        result = _finish(state, plan, config, started, device, cage)
    result.phase_seconds = clock.rounded()
    return result


def _never() -> bool:
    return False


def camera_rig(config: EditConfig, frame: EditFrame, up_axis: str) -> Callable[[int, torch.Generator], Cameras]:
    """The random rig of `config.cameras` (`config.render.batch` views a call): the whole-object
    orbit, or the cone about the selection's mean normal of a region frame."""
    ranges, c = _ranges(config), config.cameras
    if frame.axis is None:
        return lambda iteration, generator: sample_cameras(config.render.batch, generator, ranges, up_axis=up_axis)
    axis = frame.axis

    def cameras(iteration: int, generator: torch.Generator) -> Cameras:
        return sample_cone_cameras(config.render.batch, generator, axis, c.cone_deg, ranges, c.wide_fraction,
                                   c.wide_zoom, up_axis=up_axis)

    return cameras


def _start(plan: EditPlan, config: EditConfig, device, sinks, cancel: Callable[[], bool], look: "KeptTexture | None",
           clock: PhaseClock) -> _State:
    torch.manual_seed(config.seed)
    generator = torch.Generator(device=device).manual_seed(config.seed)
    mesh = plan.working
    with clock("sdf_fit"):
        vertices, faces, sign_faces = plan.fit_mesh()
        network, _ = fit_sdf_network(vertices, faces, fit_config(config), generator, _fit_progress(mesh, sinks, cancel), sign_faces)
        field_ = edit_field(network, config, device)
    if look is not None and config.sdf.color_fit_steps > 0:
        with clock("color_fit"):
            points, colors = look.samples(mesh, config.sdf.color_fit_samples, generator)
            fit_colors(field_, points, colors, config, generator, _fit_progress(mesh, sinks, cancel, "color_fit"))
    with clock("soft_selection"):
        return _optimised_state(mesh, field_, config, generator)


def _optimised_state(mesh: SurfaceMesh, field_: SDFField, config: EditConfig, generator: torch.Generator) -> _State:
    """Iteration 0 of the optimisation of `field_` and `mesh`: the soft selection set on the
    field, the optimizer built over its parameter groups."""
    field_.residual_weight = soft_selection(mesh, config)
    groups = field_.param_groups(config.sdf_optim.grid_lr, config.sdf_optim.mlp_lr,
                                  config.sdf_optim.variance_lr)
    optimizer = field_adam(groups, config.sdf_optim.betas, config.sdf_optim.eps)
    rested = replace(mesh, vertex_attrs={**mesh.vertex_attrs, START_POSITION: mesh.vertices.clone()})
    return _State(init_state(rested), field_, optimizer, generator, 0, LossHistory())


def soft_selection(mesh: SurfaceMesh, config: EditConfig) -> ResidualWeight | None:
    """The field's residual weight of `loss.soft_selection` (None when 0 or nothing is kept):
    smoothstep((d − d₀) / width) of the distance d to the kept faces (area samples), with width
    that fraction of the selection's radius and d₀ a grid cell's diagonal, so the field is the
    bias exactly on the kept surface, on a grid of SOFT_SELECTION_CELLS_PER_WIDTH cells across
    the width. Drawn from the input and the seed."""
    kept = mesh.fully_frozen_faces()
    if config.loss.soft_selection <= 0 or not kept.any():
        return None
    generator = torch.Generator(device=mesh.device).manual_seed(config.seed + 2)
    _, _, points = sample_barycentrics(mesh.vertices, mesh.faces[kept], SOFT_SELECTION_SAMPLES, generator)
    editable = mesh.vertices[~mesh.frozen]
    width = config.loss.soft_selection * float((editable - editable.mean(dim=0)).norm(dim=1).max())
    half = config.render.volume_bound_radius
    nodes = min(SOFT_SELECTION_MAX_RESOLUTION, math.ceil(2 * half * SOFT_SELECTION_CELLS_PER_WIDTH / width) + 1)
    axis = np.linspace(-half, half, nodes)
    cell = axis[1] - axis[0]
    start = math.sqrt(3.0) * cell
    # Nodes further than the blend are 1 (inf here).
    distance = node_distances(points.detach().cpu().double().numpy(), axis, start + width)
    t = np.clip((distance - start) / width, 0.0, 1.0)
    weight = t * t * (3.0 - 2.0 * t)
    dz, dy, dx = np.gradient(weight, cell)
    grid = torch.from_numpy(np.stack([weight, dx, dy, dz])[None]).float().to(mesh.device)
    return ResidualWeight(grid, half)


def node_distances(points: np.ndarray, axis: np.ndarray, bound: float) -> np.ndarray:
    """(R, R, R) distances, indexed [z, y, x], from the nodes of the grid over `axis` (R,) on
    every axis to the nearest of `points` (P, 3), inf where none lies within `bound`. Only the
    nodes in or beside a block (a little wider than `bound`) that holds a point are searched: a
    point within `bound` of a node lies in the node's block or the next one, and around a
    surface's samples that is a small share of a volume's nodes (the same distances as searching
    them all)."""
    width = bound * (1.0 + NODE_BLOCK_MARGIN)
    blocks = max(1, math.ceil((axis[-1] - axis[0]) / width))
    node_block = np.minimum(((axis - axis[0]) / width).astype(np.int64), blocks - 1)
    point_block = np.clip(np.floor((points - axis[0]) / width).astype(np.int64), 0, blocks - 1)
    occupied = np.zeros((blocks,) * 3, dtype=bool)
    occupied[point_block[:, 2], point_block[:, 1], point_block[:, 0]] = True
    near = binary_dilation(occupied, structure=np.ones((3, 3, 3), dtype=bool))
    z, y, x = np.nonzero(near[np.ix_(node_block, node_block, node_block)])
    distance = np.full((len(axis),) * 3, np.inf)
    distance[z, y, x], _ = cKDTree(points).query(np.stack([axis[x], axis[y], axis[z]], -1), distance_upper_bound=bound)
    return distance


def _fit_progress(mesh: SurfaceMesh, sinks: list[EventSink], cancel: Callable[[], bool],
                  name: str = "fit") -> Callable[[int, int, float], None]:
    """Fit steps go to the sinks as FIT_PHASE events with loss `name`; `cancel()` ends the fit
    (nothing to checkpoint yet: a rerun starts over)."""

    def progress(step: int, steps: int, loss: float) -> None:
        event = IterationEvent(step, steps, {name: loss}, mesh.num_faces, mesh.num_vertices, FIT_PHASE)
        for sink in sinks:
            sink(event)
        if cancel():
            what = "SDF fit" if name == "fit" else name.replace("_", " ")
            raise Interrupted(f"interrupted during the {what} (step {step}/{steps}); nothing to resume, rerun the edit")

    return progress


def fit_colors(field_: SDFField, points: torch.Tensor, colors: torch.Tensor, config: EditConfig,
               generator: torch.Generator, progress: Callable[[int, int, float], None] | None = None) -> None:
    """Fit the field's colour (residual grid + RGB head) to colors (N,3) at points (N,3). The
    residual's SDF output layer is still zero, so the SDF does not move."""
    residual = field_.residual
    optimizer = field_adam([{"params": residual.grid_parameters(), "lr": config.sdf_optim.grid_lr},
                            {"params": list(residual.rgb_head.parameters()), "lr": config.sdf_optim.mlp_lr}],
                           config.sdf_optim.betas, config.sdf_optim.eps)
    steps = config.sdf.color_fit_steps
    for step in range(steps):
        pick = torch.randint(len(points), (min(COLOR_FIT_BATCH, len(points)),), generator=generator, device=points.device)
        loss = (field_.rgb(points[pick]) - colors[pick]).square().mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if progress is not None:
            progress(step + 1, steps, float(loss.detach()))


def field_config(config: EditConfig) -> FieldConfig:
    f = config.sdf
    return FieldConfig(grid=HashGridConfig(levels=f.levels, log2_table_size=f.log2_table_size), hidden_dim=f.hidden_dim)


def fit_config(config: EditConfig) -> FitConfig:
    f = config.sdf
    return FitConfig(field=field_config(config), steps=f.fit_steps, surface_batch=f.fit_batch, pool_batch=f.fit_batch, pool_size=f.fit_pool)


def _resume(path: Path, plan: EditPlan, config: EditConfig, device, guidances: list[Guidance], cage) -> _State:
    state = _start_shell(plan, config, device)
    state.cage = None if cage is None else CageState.of(cage, plan.working, plan.frame.normalization)
    load_checkpoint(path, state, config, guidances)
    return state


def _start_shell(plan: EditPlan, config: EditConfig, device) -> _State:
    """A state with the right structure for a checkpoint to fill (no SDF fit)."""
    generator = torch.Generator(device=device).manual_seed(config.seed)
    return _optimised_state(plan.working, edit_field(SDFNetwork(field_config(config)), config, device), config, generator)


def edit_field(network: SDFNetwork, config: EditConfig, device) -> SDFField:
    """The edit's field: `network` (the input's fitted SDF) as its frozen bias, a zero residual,
    and the NeuS sharpness at the schedule's start."""
    bias = SDFOf(network).eval()
    return SDFField(field_config(config), bias=bias, neus_init_theta=config.sdf_optim.neus_init_theta).to(device)


@dataclass
class KeptTexture:
    """The input texture as tensors (uv (T,3,2), image (H,W,3), usable (T,) over the input's
    triangles), drawn on the kept faces of any mesh that descends from the input."""

    uv: torch.Tensor
    image: torch.Tensor
    usable: torch.Tensor

    @classmethod
    def of(cls, texture, device) -> "KeptTexture | None":
        if texture is None:
            return None
        return cls(*(torch.as_tensor(a).to(device) for a in (texture.uv, texture.image, texture.usable)))

    def samples(self, mesh: SurfaceMesh, count: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Area-uniform points (count, 3) on the textured faces of `mesh` and their colours (count, 3)."""
        texture = self.on(mesh)
        faces = texture.faces.nonzero().squeeze(1)
        pick, weights, points = sample_barycentrics(mesh.vertices, mesh.faces[faces], count, generator)
        return points, texture_colors(texture, faces[pick], weights[:, :2])

    def on(self, mesh: SurfaceMesh) -> MeshTexture:
        """Texture on the mesh's original, fully frozen faces (they never change)."""
        source = mesh.face_attrs["source_triangle"]
        picked = source.clamp(min=0)
        kept = (source >= 0) & mesh.frozen[mesh.faces].all(dim=1) & self.usable[picked]
        return MeshTexture(uv=self.uv[picked], image=self.image, faces=kept)


def seam_weights(mesh: SurfaceMesh, edges: torch.Tensor, rings: int) -> torch.Tensor:
    """(F,) float freeze weight per face of a mesh with (E, 2) `edges`: 1 on fully frozen faces,
    falling by 1 / (rings + 1) per ring of selected faces away from them, 0 beyond `rings`."""
    hops = ring_distance(edges, mesh.frozen, rings)
    ring = torch.where(mesh.fully_frozen_faces(), 0, hops[mesh.faces].amin(dim=1) + 1)
    return (1.0 - ring.to(mesh.vertices.dtype) / (rings + 1)).clamp(min=0.0)


def freeze_pool(original: SurfaceMesh, config: EditConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Area-sampled points (N, 3) on the input's kept faces and on the seam band inside the
    selection (`loss.seam_band_rings` rings of selected faces), with their weights (N,). The
    points lie on the input surface, which the SDF must keep passing through: fully on kept
    faces, fading across the band so that the edit's surface leaves the input's smoothly
    instead of in a ridge along the selection border. As many points again go to the faces
    within SEAM_POOL_RINGS of the selection: the SDF must be most exact where the edit meets the
    kept surface, thin kept features there (ears, horns) included. Drawn once from the input
    and the seed."""
    edges = build_adjacency(original.faces, original.num_vertices).edges
    weights = seam_weights(original, edges, config.loss.seam_band_rings)
    near = ring_distance(edges, ~original.frozen, SEAM_POOL_RINGS)[original.faces].amin(dim=1) <= SEAM_POOL_RINGS
    pool_generator = torch.Generator(device=original.device).manual_seed(config.seed + 1)
    points, point_weights = [], []
    for faces in (torch.nonzero(weights > 0).squeeze(1), torch.nonzero((weights > 0) & near).squeeze(1)):
        if len(faces):
            pick, _, sampled = sample_barycentrics(original.vertices, original.faces[faces], config.loss.freeze_samples, pool_generator)
            points.append(sampled)
            point_weights.append(weights[faces][pick])
    if not points:
        return original.vertices.new_zeros((0, 3)), original.vertices.new_zeros(0)
    return torch.cat(points), torch.cat(point_weights)


def _step(state: _State, guidance, config: EditConfig, pool: tuple[torch.Tensor, torch.Tensor], camera_fn,
          look: "KeptTexture | None", roar: RoarConfig, context: ContextMesh | None, clock: PhaseClock) -> IterationEvent:
    """One iteration; `clock` splits it into renders, losses (guidance included), backward (and
    the field's Adam step), mesh_step and remesh."""
    schedule = config.schedule
    guided = _guided(guidance, config, state.iteration)
    cameras = camera_fn(state.iteration, state.generator)
    mesh_step = state.iteration - schedule.warmup_iterations
    if state.cage is not None:
        moved = state.cage.mesh.vertices.detach().requires_grad_(mesh_step > 0)
        vertices = state.cage.surface(moved)
        smoothed = (moved, state.cage.edges, ~state.cage.mesh.frozen, None)
    else:
        if mesh_step > 0 and follows_levels(config, roar) and START_LEVEL not in state.mesh.vertex_attrs:
            state.mesh = with_start_levels(state.mesh, state.field)
        moved = vertices = state.mesh.vertices.detach().requires_grad_(mesh_step > 0)
        smoothed = (vertices, state.mesh_edges(), ~state.mesh.frozen, laplacian_target(state.mesh, roar, state.mesh_edges()))
    texture = look.on(state.mesh) if look is not None else None
    with clock("renders"):
        renders = render_all(vertices, state.mesh.faces, state.field, cameras, config.render, texture, context)
    with clock("losses"):
        terms = _loss_terms(state, renders, smoothed, cameras, guidance if guided else None, config, pool)
        total = sum(weight * value for weight, value in terms.values())
    if not torch.isfinite(total):
        raise OptimizationError(f"loss became {float(total)} at iteration {state.iteration}")
    with clock("backward"):
        state.optimizer.zero_grad(set_to_none=True)
        total.backward()
        state.optimizer.step()
    # The warm-up teaches the SDF the input mesh, which stays put: following the freshly fitted
    # SDF's small errors would move the whole region off the input and crease it along the
    # border before any guidance arrives (measured: an 18° seam ridge after 40 warm-up steps).
    with clock("mesh_step"):
        _mesh_step(state, moved, vertices, mesh_step, config)
    remeshed = guided and state.cage is None and mesh_step % schedule.roar_every == 0
    if remeshed:
        with clock("remesh"):
            state.mesh = _remeshed(state.mesh, _sdf_fn(state.field), roar)
    return IterationEvent(
        iteration=state.iteration,
        iterations=schedule.iterations,
        losses={"total": total.item(), **{k: v.item() for k, (_, v) in terms.items()}},
        faces=state.mesh.num_faces,
        vertices=state.mesh.num_vertices,
        phase="guided" if guided else "warmup",
        remeshed=remeshed,
    )


def follows_levels(config: EditConfig, roar: RoarConfig) -> bool:
    """Whether the run's mesh is pulled onto its start levels (`loss.level_mesh_from_sdf`): on a
    fine input only. A coarse one (`run_roar_config`) keeps its facets by the ROAR holds, and
    following the SDF's levels, which round those facets, crumpled RiggedSimple's cylinder."""
    return config.loss.level_mesh_from_sdf > 0 and roar.still_length <= 0


def with_start_levels(mesh: SurfaceMesh, field_: SDFField) -> SurfaceMesh:
    """`mesh` with its START_LEVEL column: the field's value at each vertex's start position."""
    with torch.no_grad():
        level = field_.sdf(mesh.vertex_attrs[START_POSITION]).reshape(-1)
    return replace(mesh, vertex_attrs={**mesh.vertex_attrs, START_LEVEL: level})


def level_offsets(mesh: SurfaceMesh, vertices: torch.Tensor, field_: SDFField) -> torch.Tensor:
    """(E,) how far each editable vertex of `vertices` (V, 3) lies off the level set of its
    START_LEVEL, to first order. The field is linearised at the vertices (same value and
    gradient), so the term's gradient reaches the mesh only: the SDF answers to the guidance and
    the kept surface, and must not be pulled back toward the mesh by it."""
    editable = ~mesh.frozen
    points = vertices[editable]
    sdf, gradient = _sdf_fn(field_)(points)
    return sdf.reshape(-1) + (gradient * (points - points.detach())).sum(dim=1) - mesh.vertex_attrs[START_LEVEL][editable]


def laplacian_target(mesh: SurfaceMesh, roar: RoarConfig, edges: torch.Tensor) -> torch.Tensor | None:
    """(V, 3) the Laplacian term's target: at the vertices a ROAR round would hold
    (`still_vertices`), the Laplacian that today's edges give the start positions, which is the
    input's own until a round changes a vertex's neighbours; the authors' zero elsewhere. None
    (zero everywhere) when the run holds nothing (`run_roar_config`). What the edit leaves alone
    keeps its shape, a coarse input's facets included, and what it moves, with a margin of
    rings, is smoothed as the authors smooth it. (Measured from the input's Laplacian up to the
    edge of what moved, the demo's 2,000-iteration runs creased at the horn's foot:
    docs/experiments.md.)"""
    if roar.still_length <= 0:
        return None
    own = uniform_laplacian(mesh.vertex_attrs[START_POSITION], edges)
    return own * still_vertices(mesh, roar, edges)[:, None]


def _remeshed(mesh: SurfaceMesh, sdf_fn, roar: RoarConfig) -> SurfaceMesh:
    """One ROAR round over what the edit moved: `still_vertices` sit it out."""
    hold = still_vertices(mesh, roar) if roar.still_length > 0 else None
    return roar_round(mesh, sdf_fn, roar, hold=hold)[0]


def still_vertices(mesh: SurfaceMesh, roar: RoarConfig, edges: torch.Tensor | None = None) -> torch.Tensor:
    """(V,) bool: editable input vertices within `roar.still_length` of their start (the
    START_POSITION column) and more than `roar.still_rings` rings from any vertex that is not
    (one that moved further, or one the edit added), so that a round's splits near the border of
    what moved (which `seam_split_rings` holds back near frozen vertices) are not held back too.
    `edges`: the mesh's edge list when the caller has it."""
    if roar.still_length <= 0:
        return torch.zeros_like(mesh.frozen)
    moved = (mesh.vertices - mesh.vertex_attrs[START_POSITION]).norm(dim=1) >= roar.still_length
    moving = moved | (mesh.vertex_attrs["source_index"] < 0)
    edges = build_adjacency(mesh.faces, mesh.num_vertices).edges if edges is None else edges
    near = ring_distance(edges, moving, roar.still_rings) <= roar.still_rings
    return ~mesh.frozen & ~near


def _guided(guidance, config: EditConfig, iteration: int) -> bool:
    """Whether `iteration` is guided: it has a guidance and the warm-up is over."""
    return guidance is not None and iteration > config.schedule.warmup_iterations


def _mesh_step(state: _State, moved: torch.Tensor, vertices: torch.Tensor, mesh_step: int, config: EditConfig) -> None:
    """The mesh's (or the cage's) preconditioned Adam step on the gradient of this iteration's
    losses, once the warm-up is over."""
    if mesh_step <= 0:
        return
    if state.cage is not None:
        state.cage.step(moved.grad, mesh_step, _mesh_adam(config, state.iteration))
        with torch.no_grad():
            state.mesh = state.mesh.with_vertices(state.cage.surface(state.cage.mesh.vertices))
        return
    step_config = _mesh_adam(config, state.iteration)
    state.mesh = adam_step(state.mesh, vertices.grad, mesh_step, step_config, state.mesh_system(step_config))
    state.mesh, _ = cleanup_flipped_faces(state.mesh)


def _loss_terms(state, renders: RenderSet, smoothed, cameras, guidance, config: EditConfig, pool) -> dict:
    """name -> (weight, value) for every active term; `smoothed` is (points, edges, editable,
    target) of the uniform Laplacian term: the mesh's, or a subdivision surface's cage's."""
    w = config.loss
    low = config.render.sdf_resolution
    mesh_low = {k: losses.downsample(v, low) for k, v in renders.mesh.items() if k in ("rgb", "normal", "opacity")}
    sdf = renders.sdf_low
    terms = {
        "rgb_sdf": (w.rgb_sdf_from_mesh, losses.pull(sdf["rgb"], mesh_low["rgb"]) + losses.pull(renders.sdf_high["rgb"], renders.mesh["rgb"])),
        "rgb_mesh": (w.rgb_mesh_from_sdf, losses.pull(mesh_low["rgb"], sdf["rgb"])),
        "normal_sdf": (w.normal_sdf_from_mesh, losses.pull(sdf["normal"], mesh_low["normal"]) + losses.pull(renders.sdf_high["normal"], renders.mesh["normal"])),
        "normal_mesh": (w.normal_mesh_from_sdf, losses.pull(mesh_low["normal"], sdf["normal"]) + losses.pull(renders.mesh["normal"], renders.sdf_high["normal"])),
        "opacity_sdf": (w.opacity_sdf_from_mesh, losses.pull(sdf["opacity"], mesh_low["opacity"])),
        "opacity_mesh": (w.opacity_mesh_from_sdf, losses.pull(mesh_low["opacity"], sdf["opacity"])),
        "opacity_bce": (w.opacity_bce, losses.opacity_bce(sdf["opacity"])),
        "orientation": (w.normal_orientation, losses.normal_orientation(sdf["normal"], sdf["opacity"], renders.sdf_low_directions)),
        "eikonal": (w.eikonal, losses.eikonal(_eikonal_gradients(renders))),
        "laplacian": (w.laplacian, losses.laplacian(*smoothed)),
    }
    if START_LEVEL in state.mesh.vertex_attrs:  # from the first mesh step of a run that follows levels
        terms["level_mesh"] = (w.level_mesh_from_sdf, level_offsets(state.mesh, smoothed[0], state.field).square().mean())
    points, weights = pool
    if len(points):
        pick = torch.randint(len(points), (min(FREEZE_POINTS_PER_STEP, len(points)),), generator=state.generator, device=points.device)
        terms["freeze"] = (w.freeze, losses.freeze(state.field.sdf(points[pick]), weights[pick]))
    if guidance is not None:
        low, high = guidance if isinstance(guidance, tuple) else (guidance, guidance)
        kept = state.mesh.fully_frozen_faces()
        masked = w.mask_kept_pixels and bool(kept.any())
        sdf_low, sdf_high, mesh = _masked(renders, kept) if masked else (sdf, renders.sdf_high, renders.mesh)
        # High resolution first: reference guidance then serves the low-res targets by area-averaging.
        high_loss = high.loss(sdf_high, cameras, state.iteration).loss
        terms["guidance_low"] = (w.guidance_low_res, low.loss(sdf_low, cameras, state.iteration).loss)
        terms["guidance_high"] = (w.guidance_high_res, high_loss)
        if w.guidance_mesh > 0:
            terms["guidance_mesh"] = (w.guidance_mesh, high.loss(mesh, cameras, state.iteration).loss)
    return terms


def _masked(renders: RenderSet, kept_faces: torch.Tensor) -> tuple[dict, dict, dict]:
    """The low-res SDF, mesh-guided SDF and mesh renders with their GUIDANCE_MASK: 0 on pixels
    where the mesh render shows one of the (F,) `kept_faces` or the context of a cropped edit
    (the rest of the kept surface), area-averaged for the low-res render."""
    high = (~kept_pixels(renders.mesh, kept_faces))[..., None].to(renders.mesh["opacity"].dtype)
    low = losses.downsample(high, renders.sdf_low["opacity"].shape[1])
    return ({**renders.sdf_low, GUIDANCE_MASK: low}, {**renders.sdf_high, GUIDANCE_MASK: high},
            {**renders.mesh, GUIDANCE_MASK: high})


def _eikonal_gradients(renders: RenderSet) -> torch.Tensor:
    """∇s at the rendered samples that carry weight: the band around the surface that the
    renders see. Empty space is left to the frozen bias SDF (its gradients there are not unit,
    and forcing them would drown every other term)."""
    return torch.cat([renders.sdf_low["sdf_gradient"], renders.sdf_high["sdf_gradient"]])


def _sdf_fn(field_: SDFField):
    def sdf_fn(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.enable_grad():
            sdf, grad = field_.sdf_and_gradient(points.detach(), create_graph=False)
        return sdf.detach(), grad.detach()

    return sdf_fn


def _ranges(config: EditConfig) -> CameraRanges:
    c = config.cameras
    return CameraRanges(distance=c.distance, fov_y_deg=c.fov_deg, elevation_deg=c.elevation_deg)


def _mesh_adam(config: EditConfig, iteration: int) -> MeshAdamConfig:
    tail = iteration > config.schedule.iterations - config.schedule.lr_tail_iterations
    lr = config.mesh_optim.tail_lr if tail else config.mesh_optim.lr
    return MeshAdamConfig(lr=lr, smoothing=config.mesh_optim.smoothing, order=config.mesh_optim.order, betas=config.mesh_optim.betas)


def run_roar_config(config: EditConfig, start: SurfaceMesh) -> RoarConfig:
    """`config.roar` with the run's limits: the face budget pinned to the input's face count,
    the edge-length floor at `min_edge_pixels` of the mesh render's pixel footprint (at the
    middle of the camera ranges), the limit at `max_edge_growth` times the median edge of the
    editable region of `start` (the input in the optimisation frame), the still length at
    `still_pixels` of the same footprint when that median edge is at least `still_min_edge`
    (a coarse input), else 0: nothing held, the authors' Laplacian."""
    roar = config.roar
    distance = sum(config.cameras.distance) / 2
    fov = math.radians(sum(config.cameras.fov_deg) / 2)
    pixel = 2.0 * distance * math.tan(fov / 2) / config.render.mesh_resolution
    edges = build_adjacency(start.faces, start.num_vertices).edges
    editable = edges[(~start.frozen[edges]).any(dim=1)]
    median = float((start.vertices[editable[:, 0]] - start.vertices[editable[:, 1]]).norm(dim=-1).median())
    return replace(roar, max_faces=start.num_faces + roar.extra_faces, min_edge_length=roar.min_edge_pixels * pixel,
                   max_edge_length=roar.max_edge_growth * median,
                   still_length=roar.still_pixels * pixel if median >= roar.still_min_edge else 0.0)


def _finish(state: _State, plan: EditPlan, config: EditConfig, started: float, device, cage) -> EditResult:
    if state.cage is not None:
        edited = state.cage.finished(plan.frame.normalization, cage.mesh)
        mesh = limit_surface(cage, edited, plan.original)
    else:
        edited, mesh = None, _finished_mesh(state, plan, config)
    field_ = state.field
    frame = plan.frame.normalization

    def appearance(points: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return field_.rgb(frame.to_frame(points.to(device).float())).clamp(0.0, 1.0)

    return EditResult(
        mesh=mesh,
        appearance=appearance,
        history=state.history,
        stats={"seconds": time.monotonic() - started, "device": str(device), "iterations": state.iteration,
               "framing": "region" if plan.frame.cropped else "object", "working_faces": plan.working.num_faces},
        cage=edited,
    )


def input_region_edges(start: SurfaceMesh) -> tuple[torch.Tensor, torch.Tensor, float]:
    """(the midpoints (E, 3) of the input's region edges, their dihedral angles (E,) in degrees,
    the region's median edge length): the clean-up leaves the creases and folds the input already
    has alone, and whatever of the edit's lies that close to them."""
    angles, edges, edge_region = dihedral_angles(start.vertices, start.faces, ~start.fully_frozen_faces())
    ends = start.vertices[edges[edge_region]]
    median = float((ends[:, 0] - ends[:, 1]).norm(dim=-1).median()) if len(ends) else 0.0
    return ends.mean(dim=1), angles[edge_region], median


def _plain(mesh: SurfaceMesh) -> SurfaceMesh:
    """`mesh` without the optimisation's own columns (the mesh step's moments, START_POSITION,
    START_LEVEL)."""
    own = (START_POSITION, START_LEVEL)
    return strip_state(replace(mesh, vertex_attrs={k: v for k, v in mesh.vertex_attrs.items() if k not in own}))


def _finished_mesh(state: _State, plan: EditPlan, config: EditConfig) -> SurfaceMesh:
    """The edited mesh in input coordinates, creases refined and folds relaxed, whole (the crop
    merged back)."""
    midpoints, angles, median = input_region_edges(plan.working)
    mesh = refine_creases(_plain(state.mesh), config.mesh_optim.crease_rounds, CREASE_MIN_EDGE_SHARE * median,
                          designed=midpoints[angles > CREASE_ANGLE_DEG], designed_radius=median)
    original, frame = plan.original, plan.frame.normalization
    source = mesh.vertex_attrs["source_index"]
    # Frozen vertices, and editable ones the edit never moved, get the input's bits back (the
    # round trip through the frame is not exact): untouched faces then keep their UVs and normals.
    known = source >= 0
    unmoved = known.clone()
    unmoved[known] = (mesh.vertices[known] == frame.to_frame(original.vertices[source[known]])).all(dim=1)
    restore = (mesh.frozen & known) | unmoved
    cleaned = smooth_folds(mesh.vertices, mesh.faces, ~mesh.frozen & ~unmoved, config.mesh_optim.fold_cleanup_rounds,
                           designed=midpoints[angles > FOLD_ANGLE_DEG], designed_radius=median)
    local = frame.to_local(cleaned)
    local[restore] = original.vertices[source[restore]]
    return plan.merged(replace(mesh, vertices=local))

"""`EditConfig`: every hyper-parameter of an edit in one typed value, paper defaults.

Numbers are the authors' settings; docs/hyperparameters.md says where each comes from. A TOML file overrides any field by
section, e.g.

    [schedule]
    iterations = 2000
    [loss]
    eikonal = 500.0
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from magicclay.errors import InputError
from magicclay.field.hashgrid import HashGridConfig
from magicclay.field.sdf import FieldConfig
from magicclay.mesh.quality import out_of_bounds
from magicclay.mesh.roar import RoarConfig
from magicclay.settings import HIGH_RES, LOW_RES_SDF, SDSConfig


@dataclass
class ScheduleConfig:
    iterations: int = 10_000
    warmup_iterations: int = 300  # consistency-only: no guidance
    roar_every: int = 100  # a ROAR round every N iterations after the warm-up
    lr_tail_iterations: int = 500  # the mesh lr drops for the last N iterations
    checkpoint_every: int = 500


@dataclass
class FieldSettings:
    """Hash grid of the SDF/appearance field and its initial fit to the input mesh; the grid's
    and the network's sizes default to `HashGridConfig`'s and `FieldConfig`'s own."""

    levels: int = HashGridConfig.levels
    log2_table_size: int = HashGridConfig.log2_table_size
    hidden_dim: int = FieldConfig.hidden_dim
    fit_steps: int = 800
    fit_batch: int = 1 << 14  # volume and near-surface samples per fit step (as many on the surface)
    fit_pool: int = 1 << 17  # signed-distance samples computed once before the fit
    # Textured inputs: the appearance field is first fitted to the texture on the kept faces
    # (the consistency terms alone teach it too slowly for short runs). The fit moves the grid
    # the SDF shares, so it is kept short: on the demo edit 60 steps fit the seam's colours as
    # well as 200 (error 0.094 vs 0.097) and cost the horn less (Chamfer 58% vs 52% lower).
    color_fit_steps: int = 60
    color_fit_samples: int = 1 << 15


@dataclass
class RenderConfig:
    mesh_resolution: int = 512  # mesh render and mesh-guided SDF render
    sdf_resolution: int = 128  # low-resolution volume render of the SDF
    volume_samples: int = 64  # samples per ray of the low-resolution volume render
    volume_prune: bool = True  # evaluate with gradients only the intervals that carry weight
    volume_bound_radius: float = 1.0  # rays are sampled inside this sphere (the shape fits in 0.7)
    guided_intervals: int = 4  # intervals over [t-spread, t+spread] around each mesh hit (authors: 2; thin parts need 4)
    guided_spread: float = 0.1
    # MeshGuidedConfig.normalized. Off: on an identity reference edit of a sphere's cap it took
    # the growth from 0.0025 of the radius to −0.0002, but CesiumMan's head grew nearly as much
    # (0.0087 against 0.0096) and its seam ridge rose from 5.7° to 12.1° (docs/experiments.md).
    guided_normalized: bool = False
    batch: int = 2  # cameras per iteration (4 needs ~56 GB on a GPU)
    colors_per_face: int = 3  # MeshColors sub-triangles per face edge

    def check(self, where: str) -> None:
        for name in ("mesh_resolution", "sdf_resolution", "volume_samples", "batch", "colors_per_face"):
            low = MIN_RENDER_RESOLUTION if name.endswith("resolution") else 1
            if getattr(self, name) < low:
                raise InputError(f"{where}: render.{name} must be at least {low}")


@dataclass
class CameraConfig:
    """The camera rig. The whole-object orbit (the paper's) uses distance, fov and elevation;
    region framing (`[region]`) keeps distance and fov but puts the eyes inside a cone of
    `cone_deg` about the selection's mean normal, with `wide_fraction` of the views
    `wide_zoom` times further away so the edit is also seen in its context."""

    distance: tuple[float, float] = (2.0, 2.5)
    fov_deg: tuple[float, float] = (40.0, 70.0)
    elevation_deg: tuple[float, float] = (-10.0, 90.0)
    cone_deg: float = 70.0
    wide_fraction: float = 0.25
    wide_zoom: float = 2.5


FRAMINGS = ("auto", "region", "object")
# Renders smaller than this have no room for a silhouette; 0 would divide by zero.
MIN_RENDER_RESOLUTION = 8


@dataclass
class RegionConfig:
    """How an edit is framed (magicclay.hybrid.region). framing: "region" fits the frame, the
    field and the cameras to the selection (and a reference's part of it) grown by
    `context_margin` of its radius, and optimises a crop of the selection plus `crop_rings`
    rings of kept faces, the rest of the asset rendered as an occluding context of at most
    `context_faces` decimated faces beyond the render bound; "object" frames the whole asset
    (the paper's setting, and `generate`'s); "auto" picks region when the grown selection's
    bounding sphere is under `auto_fraction` of the asset's."""

    framing: str = "auto"
    context_margin: float = 0.5
    crop_rings: int = 4
    context_faces: int = 20_000
    # The demo's head selection (0.42 of Spot's radius once grown) stays in the object frame: framed
    # on the region, its horn came out closer to the concept (head Chamfer 62-74% lower against
    # 55-71%) but thinner with a knob at its tip and a crease at its lower flank by 2,000
    # iterations (docs/experiments.md); the cheek bump (0.14) is what region framing is for.
    auto_fraction: float = 0.3

    def check(self, where: str) -> None:
        if self.framing not in FRAMINGS:
            raise InputError(f"{where}: region.framing {self.framing!r} is not one of {', '.join(FRAMINGS)}")
        if self.crop_rings < 1:
            raise InputError(f"{where}: region.crop_rings must be at least 1 (the seam needs a ring of kept faces)")
        if self.context_margin < 0:
            raise InputError(f"{where}: region.context_margin must be >= 0")


@dataclass
class LossConfig:
    guidance_low_res: float = 1.0
    guidance_high_res: float = 1.0
    # Guidance on the mesh render too. The paper's generative setting guides the SDF only (0);
    # its noise-robustness experiment reconstructs from "both SDF and mesh renderings". With a
    # reference (an exact answer in every view) 1 reaches further (docs/experiments.md): an open
    # face's mouth edit left the region's normals 3.0° off the target against 16.9°, Suzanne's
    # nose came 8.7x closer against 5.2x. But the mesh then creases near the selection border:
    # the demo at 400 iterations was refused for a 10.7° seam ridge at 1, 8.6° at 0.3, 3.2° at 0
    # (at 200 and 800 all pass). Clean seams first: 0 unless asked for.
    guidance_mesh: float = 0.0
    eikonal: float = 1000.0
    # The authors' 1000 does not hold the kept surface under a prompt's pull: on a sphere's
    # top-cap edit through the shape prior the SDF left it by 0.07 (40 times its error without
    # guidance) and the border creased at 54°; 1e6 holds it (0.0005) with a 1.7° ridge, and the
    # reference-guided demo's horn is as close to its concept (docs/experiments.md).
    freeze: float = 1_000_000.0
    freeze_samples: int = 100_000
    # The freeze loss reaches this many rings of selected faces into the selection, fading out
    # (hybrid.loop.freeze_pool); 0 is the paper's hard border, which leaves a ridge along it.
    seam_band_rings: int = 2
    # Soft selection: the field's residual is scaled by a weight rising smoothly from 0 on the
    # kept surface to 1 this fraction of the selection's radius away from it (0: off), so the
    # edit blends into the kept surface however far a prompt pulls: the sphere's top-cap edit at
    # 800 iterations left a 30° ridge without it, 4.2° at 0.3, and the demo's horn came closer
    # to its concept (head Chamfer 63% lower against 55%). 0.5 blends the cap more (2.4°) but
    # the demo's ridge rose with a run four times longer (2.4° to 3.7°); at 0.3 it falls
    # (3.7° to 1.6°; docs/experiments.md).
    soft_selection: float = 0.3
    # The uniform Laplacian (the authors' weight). On a coarse input it is measured at the input
    # vertices the edit leaves alone from the input's own, where the authors' target is zero: an
    # edit that changes nothing feels no pull (magicclay.hybrid.loop.laplacian_target).
    laplacian: float = 1.0
    # Guidance pulls only pixels that show neither a kept face nor a cropped edit's context
    # (GUIDANCE_MASK): the kept surface is the freeze loss's, and a prompt's pull there only
    # fights it (on the sphere's top-cap edit at freeze 1e5 it halved the SDF's error on the
    # kept faces, 0.0047 to 0.0024).
    mask_kept_pixels: bool = True
    rgb_sdf_from_mesh: float = 0.1
    rgb_mesh_from_sdf: float = 0.1
    normal_sdf_from_mesh: float = 0.1
    normal_mesh_from_sdf: float = 1.0
    opacity_sdf_from_mesh: float = 1.0
    # The paper pulls opacity both ways ("L2 difference between their ... opacity maps"); the
    # authors' code only pulls the SDF. Without this term the mesh follows the SDF's silhouette
    # only through normals and ROAR, which is slow when the shape moves far.
    opacity_mesh_from_sdf: float = 1.0
    # Each editable vertex pulled, in 3D, onto the level set of the SDF that passed through it
    # when the mesh began to move (magicclay.hybrid.loop.START_LEVEL): the mesh follows what the
    # SDF changes, not the start SDF's own fit error. A smooth field rounds the crease an earlier
    # edit left along the selection border, and following that rounding sharpened the crease by
    # 20° in CesiumMan's second edit; at weight 10 both draft edits land (docs/experiments.md).
    # Off (0, the authors' loop, where only the renders tie the mesh to the SDF) until it passes
    # the demo's quality matrix: at 10, with the crease refinement's earlier floor (a quarter of
    # the median edge), the demo at 200 iterations at 128² creased its border band (4.2%
    # unexcused against the 2% bound); at 100 the demo's seam ridge doubled (7.2° at 64²), at 30
    # its band creased. Not yet measured with today's floor (mesh.cleanup). Applied to a fine
    # input only: not to a coarse one, which keeps its facets by the ROAR holds (at weight 10
    # RiggedSimple's cylinder crumpled into 33 charts), nor to a subdivision cage, whose
    # vertices are not on its surface.
    level_mesh_from_sdf: float = 0.0
    opacity_bce: float = 0.1
    normal_orientation: float = 0.1


@dataclass
class SDFOptimConfig:
    """The field's Adam. `neus_init_theta` is the NeuS variance's start (sharpness s = exp(10 θ)):
    the authors' 0.3 (s ≈ 20). A sharper start makes the volume render cheaper (its pruning keeps
    fewer samples) but was not adopted for the draft preset (docs/experiments.md, "A sharper
    NeuS start")."""

    grid_lr: float = 1e-2
    mlp_lr: float = 1e-3
    variance_lr: float = 1e-3
    neus_init_theta: float = 0.3
    betas: tuple[float, float] = (0.9, 0.99)
    eps: float = 1e-15


@dataclass
class MeshOptimConfig:
    """The preconditioned mesh step (magicclay.mesh.optim): lr is the largest step of a vertex
    per iteration in the optimisation frame (the shape fits a sphere of radius 0.7)."""

    lr: float = 1e-2
    tail_lr: float = 5e-3
    smoothing: float = 5.0
    order: int = 1
    betas: tuple[float, float] = (0.9, 0.99)
    # Rounds of the final clean-up of folded edges (magicclay.mesh.cleanup); 0 turns it off, and
    # keeps creases past 60° that the edit moved inside the selection as sharp as it left them.
    fold_cleanup_rounds: int = 10
    # Rounds of the final refinement of creases past smooth shading's angle (30°) among the
    # edited faces (magicclay.mesh.cleanup.refine_creases, a face-disjoint batch of edge splits a
    # round); 0 turns it off.
    crease_rounds: int = 6


# Refinement levels of a subdivision surface's limit surface that an edit optimises and judges.
MAX_SUBDIVISION_LEVELS = 4


@dataclass
class SubdivisionConfig:
    """Subdivision surfaces (a mesh whose subdivisionScheme is not `none`): the edit moves the
    cage's points and everything that looks at the surface (renders, losses, the SDF fit, the
    freeze loss, reference targets, quality figures) sees the cage refined `levels` times, at its
    limit positions when `limit` (what Blender's modifier and Storm show)."""

    levels: int = 2
    limit: bool = True

    def check(self, where: str) -> None:
        if not 1 <= self.levels <= MAX_SUBDIVISION_LEVELS:
            raise InputError(f"{where}: subdivision.levels must be 1 to {MAX_SUBDIVISION_LEVELS}, got {self.levels}")


@dataclass
class QualityConfig:
    """The quality gate (on by default): an edit whose figures (magicclay.mesh.quality and the
    bake's texture figures) leave these bounds fails with exit 3 before anything is written, so
    a farm never publishes a torn mesh. Fractions are of the edited region's faces or edges.

    What an input can already have is judged above its own: self-intersections, folds, slivers
    and creases along the selection border may exceed the larger of the input region's figure (input_*) and, for a reference
    edit, the target's (target_*) by the bound; the UV chart rate may reach the kept faces' own.
    What no input excuses is absolute: crossing kept faces away from the input's own contact
    (self_intersecting_kept), a new non-manifold edge, a point that is not finite, the seam
    ridge (already measured against the input's sharpest edge there). docs/architecture.md has
    the table."""

    gate: bool = True
    max_self_intersecting: float = 0.005
    max_folded_edges: float = 0.01
    max_slivers: float = 0.02
    # Of the border band's edges (magicclay.mesh.quality.border_creases): creases past smooth
    # shading's 30° away from the input's and the target's own. The demo at 200 iterations had
    # 0.028 before the final crease refinement (a dark line along the horn's foot in Cycles), 0.009 after.
    max_border_creases: float = 0.02
    max_seam_ridge_deg: float = 10.0
    max_charts_per_1000_faces: float = 10.0
    # A region of a few hundred faces may take this many charts whatever the rate above says
    # (the demo's unmoved head region, 194 faces, maps to 3 charts within the stretch bound).
    min_charts_allowed: int = 4
    texel_density_ratio: tuple[float, float] = (0.8, 1.25)
    # Subdivision cages (magicclay.mesh.quality.cage_figures): the region stays this much quads
    # where the input's was, its extraordinary points within this share (or the input's own), its
    # polygons grow at most this much, and it opens no edge.
    min_cage_quads: float = 0.9
    max_cage_extraordinary: float = 0.15
    max_cage_polygons_ratio: float = 2.0

    def bounds(self) -> dict[str, tuple[float | None, float | None]]:
        """Absolute figures: name -> (low, high), None for an open side."""
        return {
            "self_intersecting_kept": (None, self.max_self_intersecting),
            "seam_ridge_p95_deg": (None, self.max_seam_ridge_deg),
            "texel_density_ratio": self.texel_density_ratio,
            "cage_polygons_ratio": (None, self.max_cage_polygons_ratio),
            "cage_open_edges": (None, 0),
            "non_manifold_edges_added": (None, 0),
            "non_finite_points": (None, 0),
        }

    def relative(self) -> dict[str, float]:
        """Defects an input or a target can have, judged where the edit adds them (their
        `*_unexcused` share): name -> its bound."""
        return {"self_intersecting": self.max_self_intersecting, "folded_edges": self.max_folded_edges,
                "slivers": self.max_slivers, "border_creases": self.max_border_creases}

    def failures(self, figures: dict) -> list[str]:
        """One line per figure out of bounds (none when the gate is off)."""
        return list(self.judge(figures).values())

    def judge(self, figures: dict) -> dict[str, str]:
        """The figures out of bounds, each with its line: the result's value, and the input's and
        the target's where it is judged against them (empty when the gate is off)."""
        if not self.gate:
            return {}
        judged = {**figures}
        if "non_manifold_edges" in figures:
            judged["non_manifold_edges_added"] = max(0, figures["non_manifold_edges"] - figures.get("input_non_manifold_edges", 0))
        failed = {line.split()[0].removesuffix("_added"): line for line in out_of_bounds(judged, self.bounds())}
        for name, bound in self.relative().items():
            if figures.get(f"{name}_unexcused", 0.0) > bound:
                failed[name] = _unexcused_line(figures, name, bound)
        failed.update(self._chart_failures(figures))
        failed.update(self._cage_failures(figures))
        return failed

    def _chart_failures(self, figures: dict) -> dict[str, str]:
        """Charts per 1000 faces past the bound and the kept faces' own rate, with more charts than
        a few and than the input's own region takes (input_uv_charts)."""
        charts, rate = figures.get("uv_charts"), figures.get("charts_per_1000_faces")
        allowed = max(self.max_charts_per_1000_faces, figures.get("input_charts_per_1000_faces") or 0.0)
        few = max(self.min_charts_allowed, figures.get("input_uv_charts") or 0)
        if charts is None or charts <= few or rate <= allowed:
            return {}
        kept = figures.get("input_charts_per_1000_faces")
        baseline = "" if kept is None else f", the kept faces' {kept:.4g}"
        return {"charts_per_1000_faces": f"charts_per_1000_faces {rate:.4g} > {allowed:.4g} ({charts} charts, the input's "
                                         f"region {figures.get('input_uv_charts')}{baseline})"}

    def _cage_failures(self, figures: dict) -> dict[str, str]:
        """The quad share is held where the input's region had it, the extraordinary points at
        the larger of the bound and the input's own share."""
        failed = {}
        quads, input_quads = figures.get("cage_quads"), figures.get("input_cage_quads")
        if quads is not None and input_quads >= self.min_cage_quads and quads < self.min_cage_quads:
            failed["cage_quads"] = f"cage_quads {quads:.4g} < {self.min_cage_quads:g} (input {input_quads:.4g})"
        extraordinary, before = figures.get("cage_extraordinary"), figures.get("input_cage_extraordinary")
        if extraordinary is not None and extraordinary > max(self.max_cage_extraordinary, before):
            failed["cage_extraordinary"] = (f"cage_extraordinary {extraordinary:.4g} > {max(self.max_cage_extraordinary, before):.4g} "
                                            f"(input {before:.4g})")
        return failed


def _unexcused_line(figures: dict, name: str, bound: float) -> str:
    """A failed defect's line: the result's share, the input's and the target's, and the share
    away from theirs against its bound."""
    own, target = figures.get(f"input_{name}", 0.0), figures.get(f"target_{name}")
    theirs = f"input {own:.4g}" + ("" if target is None else f", target {target:.4g}")
    whose = "the input's" if target is None else "the input's and the target's"
    return (f"{name} {figures[name]:.4g} ({theirs}): {figures[f'{name}_unexcused']:.4g} of the region away from "
            f"{whose} own > {bound:g}")


@dataclass
class EditConfig:
    """One edit's settings. `seed` drives every random choice (cameras, noise, timesteps)."""

    seed: int = 0
    device: str = "auto"
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    sdf: FieldSettings = field(default_factory=FieldSettings)
    render: RenderConfig = field(default_factory=RenderConfig)
    cameras: CameraConfig = field(default_factory=CameraConfig)
    region: RegionConfig = field(default_factory=RegionConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    sdf_optim: SDFOptimConfig = field(default_factory=SDFOptimConfig)
    mesh_optim: MeshOptimConfig = field(default_factory=MeshOptimConfig)
    roar: RoarConfig = field(default_factory=RoarConfig)  # max_faces is set per run: input faces + extra_faces
    quality: QualityConfig = field(default_factory=QualityConfig)
    subdivision: SubdivisionConfig = field(default_factory=SubdivisionConfig)
    # Score distillation (prompt guidance): the term on the low-resolution SDF render and the one
    # on the mesh-guided render; unused by reference guidance.
    sds_low: SDSConfig = LOW_RES_SDF
    sds_high: SDSConfig = HIGH_RES

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def apply_overrides(config: EditConfig, overrides: dict[str, Any], where: str = "config") -> EditConfig:
    """A copy of `config` with nested `overrides` applied; unknown keys are input errors."""
    return _merge(config, overrides, where)


def _merge(value, overrides: dict[str, Any], where: str):
    if not dataclasses.is_dataclass(value):
        raise InputError(f"{where}: is a value, not a section")
    fields = {f.name: f for f in dataclasses.fields(value)}
    changes = {}
    for key, new in overrides.items():
        if key not in fields:
            raise InputError(f"{where}: unknown setting {key!r} (known: {', '.join(fields)})")
        current = getattr(value, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(new, dict):
                raise InputError(f"{where}.{key}: expected a [section]")
            changes[key] = _merge(current, new, f"{where}.{key}")
        else:
            changes[key] = _coerce(current, new, f"{where}.{key}")
    try:
        return dataclasses.replace(value, **changes)
    except InputError as error:  # a section that checks its own values
        raise InputError(f"{where}: {error}") from None


def _coerce(current, new, where: str):
    if current is None:  # an optional number that is off by default (TOML has no null to turn it off again)
        if not isinstance(new, (int, float)) or isinstance(new, bool):
            raise InputError(f"{where}: expected a number, got {new!r}")
        return new
    if isinstance(current, tuple):
        if not isinstance(new, list) or len(new) != len(current):
            raise InputError(f"{where}: expected a list of {len(current)} numbers")
        return tuple(float(v) for v in new)
    if isinstance(current, bool) or not isinstance(current, (int, float)):
        if type(new) is not type(current):
            raise InputError(f"{where}: expected {type(current).__name__}, got {new!r}")
        return new
    if not isinstance(new, (int, float)) or isinstance(new, bool):
        raise InputError(f"{where}: expected a number, got {new!r}")
    if isinstance(current, int) and not float(new).is_integer():
        raise InputError(f"{where}: expected a whole number, got {new!r}")
    return type(current)(new)


# A CPU-sized run of the paper's schedule: a smaller field and fit, a shorter warm-up and more
# frequent remeshing, so two cores finish in minutes (the demo's settings).
DRAFT_SETTINGS = {
    "schedule": {"warmup_iterations": 40, "roar_every": 20, "checkpoint_every": 100, "lr_tail_iterations": 50},
    "sdf": {"levels": 12, "log2_table_size": 16, "fit_steps": 200, "fit_batch": 4096, "fit_pool": 1 << 15},
    "render": {"volume_samples": 32, "sdf_resolution": 64},
    "loss": {"freeze_samples": 20_000},
}
DRAFT_ITERATIONS = 200
DRAFT_RESOLUTION = 64
# Named starting points (`--preset`), under the --config file and the flags. final is the
# paper's schedule (EditConfig's defaults); draft its CPU-sized version at 200 iterations, 64².
PRESETS = {
    "final": {},
    "draft": {**DRAFT_SETTINGS, "schedule": {**DRAFT_SETTINGS["schedule"], "iterations": DRAFT_ITERATIONS},
              "render": {**DRAFT_SETTINGS["render"], "mesh_resolution": DRAFT_RESOLUTION}},
}


def load_config(path: Path | None, preset: str | None = None, **overrides: Any) -> EditConfig:
    """Defaults, then the named preset, then the TOML file, then keyword overrides (CLI flags) on top."""
    config = EditConfig()
    if preset is not None:
        if preset not in PRESETS:
            raise InputError(f"--preset {preset}: not one of {', '.join(PRESETS)}")
        config = apply_overrides(config, PRESETS[preset], where=f"--preset {preset}")
    if path is not None:
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise InputError(f"--config {path}: no such file") from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"--config {path}: not valid TOML ({exc})") from None
        config = apply_overrides(config, data, where=str(path))
    config = apply_overrides(config, {k: v for k, v in overrides.items() if v is not None}, where="options")
    for section in (config.region, config.render, config.subdivision):
        section.check(str(path) if path is not None else "options")
    return config


def build_config(config_file: Path | None = None, seed: int | None = None, device: str | None = None, iterations: int | None = None,
                 resolution: int | None = None, quality_gate: bool = True, preset: str | None = None,
                 subdivision_levels: int | None = None) -> EditConfig:
    """The edit CLI's settings: the `preset` (PRESETS), then the TOML `config_file`, then the
    flags on top. `resolution` sets the mesh render size and caps the low-resolution SDF render
    at it; `quality_gate=False` turns the gate off; `subdivision_levels` sets subdivision.levels.
    A `seed` or `device` of None leaves the file's (a flag's default used to override it)."""
    config = load_config(config_file, preset=preset, seed=seed, device=device)
    nested: dict = {}
    if iterations is not None:
        nested["schedule"] = {"iterations": iterations}
    if resolution is not None:
        if resolution < MIN_RENDER_RESOLUTION:
            raise InputError(f"--resolution {resolution}: must be at least {MIN_RENDER_RESOLUTION}")
        nested["render"] = {"mesh_resolution": resolution, "sdf_resolution": min(resolution, config.render.sdf_resolution)}
    if not quality_gate:
        nested["quality"] = {"gate": False}
    if subdivision_levels is not None:
        SubdivisionConfig(levels=subdivision_levels).check("--subdivision-levels")
        nested["subdivision"] = {"levels": subdivision_levels}
    return apply_overrides(config, nested, where="options")

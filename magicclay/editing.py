"""`edit` and `generate`: one edit end to end (read → plan → guidance → optimise → bake → write),
the only place that strings the stages together. `magicclay.api` hands them to a pipeline TD and
the CLI; the demo and the benchmarks call them here.

The library prints nothing and owns no signals: progress goes to the `events` sinks
(`magicclay.api.ProgressPrinter`, `LossLog`, or the host's own), cancellation comes from
`cancel()`, and notices go to the `magicclay` logger.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import torch

import magicclay.usd  # noqa: F401  (registers the schema before pxr's registry loads)
from magicclay import __version__
from magicclay.atomic import check_writable_folder, move_into, stage_lock, stage_lock_path, temporary_folder, write_bytes
from magicclay.errors import InputError, Interrupted
from magicclay.hybrid.config import EditConfig
from magicclay.hybrid.events import EventSink
from magicclay.hybrid.region import plan_edit
from magicclay.recipes import GuidanceRecipe, GuidanceSetup, ReferenceRecipe, as_recipe, describe_built
from magicclay.timing import PhaseClock
from magicclay.usd.history import check_history_outputs, check_layer_suffix, check_root_can_take_history, default_shot, history_folder
from magicclay.usd.read import EditInput, check_not_animated
from magicclay.usd.shading import read_textured_input
from magicclay.usd.stage import find_mesh, open_stage
from pxr import Usd

log = logging.getLogger("magicclay")


@dataclass(frozen=True)
class BakeOptions:
    """How the new surface's colours are written (docs/usd-textures.md).

    `texture_format`: "png" (8-bit sRGB) or "exr" (half linear). `texture_resolution`: texels per
    side of the baked tile (None: the original's density). `colors`: untextured inputs get a
    "texture" or "displaycolor". `texture_transfer`: where the new surface lies on the old one,
    take the original texels rather than the appearance field's."""

    texture_format: str = "png"
    texture_resolution: int | None = None
    colors: str = "texture"
    texture_transfer: bool = True

    def __post_init__(self):
        if self.texture_resolution is not None and self.texture_resolution < 1:
            raise InputError(f"--texture-resolution {self.texture_resolution}: must be at least 1")


@dataclass
class EditReport:
    """What one edit did. `to_dict()` is the JSON report (`edit --json`, and beside the layer for usdview)."""

    edit_id: str
    layer: Path
    root_layer: Path
    prim: str
    provenance: dict[str, Any]  # guidance name, its recipe's and its own settings, seed
    iterations: int
    faces_before: int
    faces_after: int
    vertices_before: int
    vertices_after: int
    triangles_after: int
    frozen_vertices: int
    frozen_max_abs_change: float  # over the input's frozen points of the written stage: 0.0
    non_manifold_edges: int  # around the edited region
    device: str
    framing: str  # "region" or "object"
    working_faces: int  # the faces the loop optimised (the crop of a region edit)
    optimize_seconds: float
    seconds: float
    # Where the seconds went: the loop's phases (plan, sdf_fit, color_fit, soft_selection,
    # freeze_pool, warmup and guided iterations, split again into renders, losses, backward,
    # mesh_step and remesh; checkpoint, finish), then quality, layout, bake (charts and texels),
    # author, validate, write and previews (docs/benchmarks.md).
    phase_seconds: dict[str, float]
    written: dict[str, Any]  # new points and faces, transferred and blocked primvars
    textures: list[str]
    warnings: list[str]
    quality: dict[str, float]
    final_losses: dict[str, float]
    stage: Path
    previews: list[Path] = field(default_factory=list)
    tool_version: str = __version__

    def to_dict(self) -> dict[str, Any]:
        report = asdict(self)
        report.update(report.pop("provenance"))
        return json.loads(json.dumps(report, default=str))


def edit(
    stage: Usd.Stage | str | Path,
    guidance,
    *,
    prim: str | None = None,
    selection: str | None = None,
    config: EditConfig | None = None,
    output: str | Path | None = None,
    events: Iterable[EventSink] = (),
    cancel: Callable[[], bool] | None = None,
    resume: bool = False,
    label: str | None = None,
    bake: BakeOptions | None = None,
    preview: str | Path | None = None,
) -> EditReport:
    """Sculpt the selected region of a mesh toward `guidance` and record it as the stage's next edit layer.

    `stage`: a path, or an open `Usd.Stage` whose layers are saved (its files are what the edit
    reads and extends). `guidance`: a recipe (`magicclay.recipes.reference(path)`,
    `.sds(model, prompt)`, `.from_name(name, ...)`) or a ready `Guidance` (or a (low-res,
    high-res) pair). `prim`: the mesh (default: the only one). `selection`: a GeomSubset or
    vertex primvar (default: family magicclay:selection). `config`: every setting
    (`EditConfig`; `magicclay.build_config` makes one from a preset). `output`: a
    new shot layer to write instead of extending the stage; without it a stage whose root layer
    cannot take the history (a flat export) gets `<stem>.shot.usda` beside it. `cancel()`,
    asked after every step, stops the run with `Interrupted` whose `checkpoint` a call with
    `resume=True` continues from. Raises `InputError` (bad input), `OptimizationError`
    (diverged, or the result fails validation or the quality gate: nothing is written) or
    `Interrupted`.
    """
    started = time.monotonic()
    config = config or EditConfig()
    _check_guided(config)
    recipe = as_recipe(guidance)
    stage, stage_path = _opened(stage)
    prim_path = str(find_mesh(stage, prim).GetPath())
    check_not_animated(stage, prim_path)
    output = Path(output) if output is not None else None
    shot = default_shot(stage, prim_path) if output is None else None
    if shot is not None:
        log.info("%s: %s; the edit goes to %s, the stage stays untouched", stage_path, shot[1], shot[0])
    else:
        check_root_can_take_history(stage, prim_path, output)
    job = _Job(recipe, config, stage_path, output or (shot[0] if shot is not None else stage_path), output, selection,
               list(events), cancel, resume, label, bake or BakeOptions(), Path(preview) if preview is not None else None)
    check_history_outputs(job.root_path, job.output)
    if job.preview is not None:  # the previews are staged beside it, in its parent
        check_writable_folder(job.preview, "--preview")
        check_writable_folder(job.preview.parent, "--preview")
    with stage_lock(job.root_path):
        if shot is not None:  # an earlier edit made the shot root, or one that held the lock just did
            stage, job.output = (open_stage(shot[0]), None) if shot[0].exists() else (stage, shot[0])
        clock = PhaseClock()
        with clock("read"):
            stage.Reload()  # an edit that held the lock may have stacked a layer meanwhile
            edit_input = read_textured_input(stage, prim_path, selection, levels=config.subdivision.levels,
                                             limit=config.subdivision.limit)
        report = _run_job(job, stage, edit_input, clock)
    report.seconds = round(time.monotonic() - started, 3)
    write_report(report.layer.with_suffix(".json"), report.to_dict())  # beside the layer, for usdview
    return report


def generate(
    output: str | Path,
    guidance,
    *,
    primitive: str = "sphere",
    config: EditConfig | None = None,
    events: Iterable[EventSink] = (),
    cancel: Callable[[], bool] | None = None,
    resume: bool = False,
    label: str | None = None,
    bake: BakeOptions | None = None,
    preview: str | Path | None = None,
) -> EditReport:
    """Text- or reference-to-3D through the same path: a new stage `output` holding a `primitive`
    ("sphere" or "cube") with every face selected, then `edit` of it. A reference places and
    sizes the primitive on its bounds. When the edit fails, the stage and everything written
    beside it for it are removed again; when it is interrupted they stay, for `edit(output,
    ..., resume=True)` to continue."""
    from magicclay.usd.assets import build_primitive_stage

    recipe = as_recipe(guidance)
    points = recipe.target_points(None)
    bounds = (points.min(axis=0), points.max(axis=0)) if points is not None else None
    output = Path(output)
    check_layer_suffix(output)
    check_writable_folder(output.parent, "--output")
    before = set(output.parent.iterdir()) if output.parent.is_dir() else set()
    try:
        stage_path, prim = build_primitive_stage(output, primitive, bounds)
        return edit(stage_path, recipe, prim=prim, config=config, events=events, cancel=cancel, resume=resume,
                    label=label or f"generate-{primitive}", bake=bake, preview=preview)
    except Interrupted:
        raise
    except Exception:  # a second signal's KeyboardInterrupt keeps them too, as an interruption does
        _remove_generated(output, before)
        raise


def _remove_generated(output: Path, before: set[Path]) -> None:
    """Removes what generating `output` wrote beside it: the new entries of its folder named
    after it (the stage, its asset layer, history folder and lock)."""
    import shutil

    for path in set(output.parent.iterdir()) - before:
        if not (path.name in (output.name, stage_lock_path(output).name) or path.name.startswith(f"{output.stem}.")):
            continue
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()


def _check_guided(config: EditConfig) -> None:
    """A run that ends within the warm-up would never see its guidance."""
    schedule = config.schedule
    if schedule.iterations <= schedule.warmup_iterations:
        raise InputError(f"{schedule.iterations} iterations (--iterations, [schedule] iterations) end within the "
                         f"{schedule.warmup_iterations}-iteration warm-up, which has no guidance: ask for more, or a "
                         "shorter [schedule] warmup_iterations")


def _opened(stage: Usd.Stage | str | Path) -> tuple[Usd.Stage, Path]:
    """The stage and its root layer's file. A host's open stage must be saved: the edit reloads
    its layers from disk and extends the files."""
    if not isinstance(stage, Usd.Stage):
        opened = open_stage(stage)
        return opened, Path(opened.GetRootLayer().realPath or stage)
    root = stage.GetRootLayer()
    if not root.realPath:
        raise InputError(f"stage {root.identifier}: in memory only; save it to a file before editing")
    dirty = [layer.identifier for layer in stage.GetUsedLayers() if layer.dirty and not layer.anonymous]
    if dirty:
        raise InputError(f"layer {dirty[0]}: has unsaved changes; save the stage before editing (the edit reloads it)")
    return stage, Path(root.realPath)


@dataclass
class _Job:
    """One `edit` call's settings; `root_path` is the layer whose history takes the edit (and whose lock is held)."""

    recipe: GuidanceRecipe
    config: EditConfig
    stage_path: Path
    root_path: Path
    output: Path | None
    selection: str | None
    events: list[EventSink]
    cancel: Callable[[], bool] | None
    resume: bool
    label: str | None
    bake: BakeOptions
    preview: Path | None


def _run_job(job: _Job, stage: Usd.Stage, edit_input: EditInput, clock: PhaseClock) -> EditReport:
    """The edit of what was read under the lock: plan, guidance, loop, bake and write, each
    phase's seconds added to `clock`."""
    from magicclay.hybrid.loop import resolve_device, run
    from magicclay.mesh.quality import measure_quality, near_region
    from magicclay.mesh.weld import edge_statistics
    from magicclay.usd.bake import Appearance
    from magicclay.usd.commit import commit_edit

    recipe, config, bake = job.recipe, job.config, job.bake
    with clock("plan_guidance"):
        plan, built = plan_and_guidance(edit_input, recipe, config, resolve_device(config.device))
    provenance = {"guidance": recipe.name, **recipe.describe(), "seed": config.seed, "guidance_settings": describe_built(built)}
    checkpoint = history_folder(job.root_path) / "checkpoints" / f"{_run_key(edit_input, job.selection, recipe, config)}.pt"
    texture = edit_input.texture
    result = run(edit_input, built, config, job.events, checkpoint_path=checkpoint, resume=job.resume, texture=texture,
                 plan=plan, cancel=job.cancel)
    clock.seconds.update(result.phase_seconds)
    appearance = Appearance(color_fn=result.appearance, texture_format=bake.texture_format,
                            texture_resolution=bake.texture_resolution, colors=bake.colors,
                            transfer_from=texture if bake.texture_transfer else None)
    with clock("quality"):
        measured = measure_quality(result.mesh, edit_input.surface_mesh(), _target_mesh(recipe, edit_input))
    quality = measured.to_dict()
    written = result.cage if result.cage is not None else result.mesh  # a cage's polygons, not its limit surface
    counts = _counts(edit_input, written)
    with temporary_folder(job.preview) as staged:
        # Rendered before the root layer is written, moved in once it is: it is touched last.
        with clock("previews"):
            previews = _previews(staged, edit_input, result, plan, texture) if staged is not None else []
        committed = commit_edit(stage, edit_input, written, {**provenance, **counts},
                                job.label or _default_label(recipe), output=job.output,
                                appearance=appearance, quality=quality, gate=config.quality.judge, quality_faces=measured.faces,
                                clock=clock)
        previews = [move_into(path, job.preview) for path in previews]
    checkpoint.unlink(missing_ok=True)
    report = EditReport(
        edit_id=committed.edit_id,
        layer=committed.layer_path,
        root_layer=committed.root_path,
        prim=edit_input.prim_path,
        provenance=provenance,
        iterations=result.stats["iterations"],
        faces_after=committed.summary.faces,
        frozen_max_abs_change=committed.frozen_max_abs_change,
        non_manifold_edges=edge_statistics(near_region(result.mesh)[0].faces.cpu())["non_manifold_edges"],
        device=result.stats["device"],
        framing=result.stats["framing"],
        working_faces=result.stats["working_faces"],
        optimize_seconds=round(result.stats["seconds"], 3),
        seconds=0.0,
        phase_seconds=clock.rounded(),
        written={"new_points": committed.summary.new_points, "new_faces": committed.summary.new_faces,
                 "transferred": committed.summary.transferred, "blocked": committed.summary.blocked,
                 "creases_dropped": committed.summary.creases_dropped},
        textures=list(committed.summary.bake.file_names) if committed.summary.bake else [],
        warnings=committed.summary.warnings,
        quality=committed.quality,
        final_losses={k: v[-1] for k, v in result.history.terms.items()},
        stage=job.stage_path,
        **counts,
    )
    report.previews = previews
    return report


def plan_and_guidance(edit_input: EditInput, recipe: GuidanceRecipe, config: EditConfig, device: torch.device):
    """(the edit's plan, framed with the recipe's target shape where it has one and in the
    recipe's own `framing` where it names one; the loop's guidance built for that plan)."""
    target = recipe.target_points(edit_input)
    cage = edit_input.subdivision_cage(device)
    plan = plan_edit(edit_input.surface_mesh(device), config, None if target is None else torch.from_numpy(target).to(device),
                     getattr(recipe, "framing", None), None if cage is None else torch.from_numpy(cage.moving()).to(device))
    return plan, recipe.build(GuidanceSetup(plan, device, config, edit_input))


def _target_mesh(recipe: GuidanceRecipe, edit_input: EditInput) -> tuple[torch.Tensor, torch.Tensor] | None:
    """A reference edit's target (vertices, faces) in the input's coordinates, whose own figures
    in the region bound what the edit may ask for; None for other guidance."""
    if not isinstance(recipe, ReferenceRecipe):
        return None
    points, triangles = recipe.target(edit_input)
    return torch.from_numpy(points), torch.from_numpy(triangles)


def _default_label(recipe: GuidanceRecipe) -> str:
    """The history's label: the prompt, the reference's name, or the guidance's."""
    described = recipe.describe()
    if described.get("prompt"):
        return described["prompt"]
    return Path(described["reference"]).stem if described.get("reference") else recipe.name


def _previews(folder: Path, edit_input: EditInput, result, plan, texture) -> list[Path]:
    from magicclay.preview import write_previews
    from magicclay.usd.read import mesh_to_device

    region = (plan.frame.normalization, plan.frame.axis.cpu()) if plan.frame.axis is not None else None
    return write_previews(folder, edit_input.surface_mesh(), mesh_to_device(result.mesh, "cpu"), result.history,
                          edit_input.local_up_axis, appearance=result.appearance, texture=texture, region=region)


def _counts(edit_input: EditInput, mesh) -> dict:
    return {
        "faces_before": int(len(edit_input.counts)),
        "vertices_before": int(len(edit_input.welded_points)),
        "vertices_after": int(mesh.num_vertices),
        "triangles_after": int(mesh.num_faces),
        "frozen_vertices": int(edit_input.frozen_welded().sum()),
    }


def _run_key(edit_input: EditInput, selection: str | None, recipe: GuidanceRecipe, config: EditConfig) -> str:
    """Checkpoints belong to one exact run: the same mesh (by content, wherever the stage lies),
    prim, selection, guidance and settings."""
    mesh = hashlib.sha256()
    for array in (edit_input.points, edit_input.counts, edit_input.indices, edit_input.selected_faces):
        mesh.update(np.ascontiguousarray(array).tobytes())
    key = json.dumps([edit_input.prim_path, selection, recipe.name, recipe.describe(), config.to_dict(),
                      mesh.hexdigest()], sort_keys=True, default=str)
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def write_report(path: Path, report: dict) -> None:
    """The JSON report at `path`, atomically."""
    write_bytes(path, (json.dumps(report, indent=2, sort_keys=True) + "\n").encode())


"""`magicclay-usd edit` / `generate`: read → guidance → optimise → write, with a JSON report.

The report is written for every run, also on failure (with `error` and `exit_code`).
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from magicclay import __version__
from magicclay.errors import InputError, MagicClayError, QualityGateError
from magicclay.hybrid.config import EditConfig, load_config
from magicclay.hybrid.events import LossLog, ProgressPrinter
from magicclay.hybrid.region import EditPlan, plan_edit
from magicclay.mesh.quality import measure_quality, near_region
from magicclay.mesh.weld import edge_statistics
from magicclay.usd.atomic import stage_lock, write_bytes
from magicclay.usd.history import history_folder
from magicclay.usd.read import EditInput, check_not_animated, mesh_to_device, read_edit_input
from magicclay.usd.stage import open_stage

REFERENCE_WEIGHTS = {"normal": 1.0, "opacity": 1.0}
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")


@dataclass
class EditRequest:
    """Everything the CLI parsed for one edit."""

    stage: Path
    prim: str | None = None
    selection: str | None = None
    prompt: str | None = None
    model: Path | None = None
    reference: Path | None = None
    noise_sigma: float = 0.0
    output: Path | None = None
    report: Path | None = None
    preview: Path | None = None
    log: Path | None = None
    resume: bool = False
    config: EditConfig = field(default_factory=EditConfig)
    label: str | None = None
    texture_format: str = "png"
    texture_resolution: int | None = None
    colors: str = "texture"
    texture_transfer: bool = True

    def check_guidance_options(self) -> None:
        """Fail before any work when the guidance options cannot make a guidance."""
        if self.reference is not None:
            if self.prompt is not None:
                raise InputError("pass either --reference or --prompt, not both")
            if not self.reference.exists():
                raise InputError(f"--reference {self.reference}: no such file")
        elif self.prompt is None or self.model is None:
            raise InputError("edit needs --reference FILE, or --prompt TEXT with --model DIR")
        elif not self.model.is_dir():
            raise InputError(f"--model {self.model}: not a folder")
        if self.noise_sigma < 0:
            raise InputError(f"--noise {self.noise_sigma}: must be >= 0")
        schedule = self.config.schedule
        if schedule.iterations <= schedule.warmup_iterations:
            raise InputError(f"{schedule.iterations} iterations (--iterations) end within the {schedule.warmup_iterations}-iteration "
                             "warm-up, which has no guidance: pass more, or a --config with a shorter [schedule] warmup_iterations")


def build_config(config_file: Path | None, seed, device, iterations, resolution, quality_gate: bool = True,
                 preset: str | None = None) -> EditConfig:
    """The `--preset` (magicclay.hybrid.config.PRESETS), then the `--config` file, with CLI flags
    on top; `--resolution R` sets the mesh render size and caps the low-resolution SDF render at
    R; `quality_gate=False` (`--no-quality-gate`) turns the gate off."""
    overrides: dict = {"seed": seed, "device": device}
    config = load_config(config_file, preset=preset, **overrides)
    nested: dict = {}
    if iterations is not None:
        nested["schedule"] = {"iterations": iterations}
    if resolution is not None:
        nested["render"] = {"mesh_resolution": resolution, "sdf_resolution": min(resolution, config.render.sdf_resolution)}
    if not quality_gate:
        nested["quality"] = {"gate": False}
    from magicclay.hybrid.config import apply_overrides

    return apply_overrides(config, nested, where="options")


def run_edit(request: EditRequest) -> dict:
    """Run one edit end to end; returns the report (also written to `request.report`)."""
    started = time.monotonic()
    report: dict = {"tool_version": __version__, "stage": str(request.stage), "seed": request.config.seed}
    try:
        report.update(_edit(request))
        report["seconds"] = round(time.monotonic() - started, 3)
        _write_report(request.report, report)
        _write_report(Path(report["layer"]).with_suffix(".json"), report)  # beside the layer, for usdview
        return report
    except MagicClayError as exc:
        report.update({"error": str(exc), "exit_code": exc.exit_code, "seconds": round(time.monotonic() - started, 3)})
        if isinstance(exc, QualityGateError):
            report["quality"] = exc.figures
        _write_report(request.report, report)
        raise


def _to_default_shot(request: EditRequest, stage, prim_path: str, announce: bool = True):
    """(request, stage) aimed at the stage's default shot root when its own root layer cannot
    take the history and no --output is given: the new shot, or the one an earlier edit left."""
    from magicclay.usd.history import default_shot

    found = default_shot(stage, prim_path) if request.output is None else None
    if found is None:
        return request, stage
    shot, reason = found
    if announce:
        print(f"magicclay-usd: {request.stage}: {reason}; the edit goes to {shot}, the stage stays untouched", file=sys.stderr)
    if shot.exists():
        return replace(request, stage=shot), open_stage(shot)
    return replace(request, output=shot), stage


def _write_report(path: Path | None, report: dict) -> None:
    if path is not None:
        write_bytes(path, (json.dumps(report, indent=2, sort_keys=True) + "\n").encode())


def _edit(request: EditRequest) -> dict:
    from magicclay.hybrid.loop import resolve_device, run
    from magicclay.usd.bake import Appearance, frozen_texture
    from magicclay.usd.commit import commit_edit
    from magicclay.usd.history import check_root_can_take_history

    request.check_guidance_options()
    stage = open_stage(request.stage)
    prim_path = read_edit_input(stage, request.prim, request.selection).prim_path
    check_not_animated(stage, prim_path)
    requested = request
    request, stage = _to_default_shot(requested, stage, prim_path)
    root_path = request.output if request.output is not None else Path(stage.GetRootLayer().realPath or request.stage)
    check_root_can_take_history(stage, prim_path, request.output)
    device = resolve_device(request.config.device)
    with stage_lock(root_path):
        if request is not requested:  # an edit that held the lock may have created the default shot meanwhile
            request, stage = _to_default_shot(requested, open_stage(requested.stage), prim_path, announce=False)
        # Read (again) under the lock: an edit that held it may have stacked a layer meanwhile.
        stage.Reload()
        edit_input = read_edit_input(stage, request.prim, request.selection)
        plan, guidance, provenance = plan_and_guidance(request, edit_input, device)
        checkpoint = history_folder(root_path) / "checkpoints" / f"{_run_key(request, edit_input)}.pt"
        texture = frozen_texture(stage, edit_input)
        sinks = [ProgressPrinter()] + ([LossLog(request.log)] if request.log is not None else [])
        result = run(edit_input, guidance, request.config, sinks, checkpoint_path=checkpoint,
                     resume=request.resume, texture=texture, plan=plan)
        label = request.label or request.prompt or (request.reference.stem if request.reference else "edit")
        appearance = Appearance(
            color_fn=result.appearance,
            texture_format=request.texture_format,
            texture_resolution=request.texture_resolution,
            colors=request.colors,
            transfer_from=texture if request.texture_transfer else None,
        )
        quality = measure_quality(result.mesh, edit_input.surface_mesh()).to_dict()
        committed = commit_edit(
            request.stage, edit_input, result.mesh, {**provenance, **_counts(edit_input, result.mesh)}, label,
            output=request.output, appearance=appearance, quality=quality, gate=request.config.quality.failures,
        )
        checkpoint.unlink(missing_ok=True)
    report = {
        "edit_id": committed.edit_id,
        "layer": str(committed.layer_path),
        "root_layer": str(committed.root_path),
        "prim": edit_input.prim_path,
        **provenance,
        "iterations": result.stats["iterations"],
        **_counts(edit_input, result.mesh),
        "faces_after": committed.summary.faces,
        "frozen_max_abs_change": _frozen_change(edit_input, committed.root_path),
        "non_manifold_edges": edge_statistics(near_region(result.mesh)[0].faces.cpu())["non_manifold_edges"],
        "device": result.stats["device"],
        "framing": result.stats["framing"],
        "working_faces": result.stats["working_faces"],
        "optimize_seconds": round(result.stats["seconds"], 3),
        "written": {"new_points": committed.summary.new_points, "new_faces": committed.summary.new_faces,
                    "transferred": committed.summary.transferred, "blocked": committed.summary.blocked},
        "textures": list(committed.summary.bake.file_names) if committed.summary.bake else [],
        "warnings": committed.summary.warnings,
        "quality": committed.quality,
        "final_losses": {k: v[-1] for k, v in result.history.terms.items()} if result.history.terms else {},
    }
    if request.preview is not None:
        from magicclay.preview import write_previews

        before = edit_input.surface_mesh()
        after = mesh_to_device(result.mesh, "cpu")
        region = (plan.frame.normalization, plan.frame.axis.cpu()) if plan.frame.axis is not None else None
        previews = write_previews(request.preview, before, after, result.history, edit_input.up_axis,
                                  appearance=result.appearance, texture=texture, region=region)
        report["previews"] = [str(p) for p in previews]
    return report


def _counts(edit_input: EditInput, mesh) -> dict:
    return {
        "faces_before": int(len(edit_input.counts)),
        "vertices_before": int(len(edit_input.welded_points)),
        "vertices_after": int(mesh.num_vertices),
        "triangles_after": int(mesh.num_faces),
        "frozen_vertices": int(edit_input.frozen_welded().sum()),
    }


def _frozen_change(edit_input: EditInput, root_path: Path) -> float:
    """max |Δ| over frozen points between the written stage and the input (must be 0.0)."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(root_path))
    points = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(edit_input.prim_path)).GetPointsAttr().Get(), dtype=np.float64)
    frozen = edit_input.frozen_welded()[edit_input.point_to_welded]
    return float(np.abs(points[: len(frozen)][frozen] - edit_input.points[frozen].astype(np.float64)).max(initial=0.0))


def _run_key(request: EditRequest, edit_input: EditInput) -> str:
    """Checkpoints belong to one exact run: same prim, selection, guidance and settings."""
    key = json.dumps(
        [edit_input.prim_path, request.selection, request.prompt, str(request.model), str(request.reference),
         request.noise_sigma, request.config.to_dict(), int(edit_input.selected_faces.sum())],
        sort_keys=True, default=str,
    )
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def plan_and_guidance(request: EditRequest, edit_input: EditInput, device) -> tuple[EditPlan, object, dict]:
    """The edit's plan (magicclay.hybrid.region: frame, crop, context), its guidance, and the
    guidance's provenance. A reference takes part in the framing."""
    target = load_reference_mesh(request.reference, edit_input) if request.reference is not None else None
    plan = plan_edit(edit_input.surface_mesh(device), request.config,
                     None if target is None else torch.from_numpy(target[0]).to(device))
    guidance, provenance = build_guidance(request, plan, device, target)
    return plan, guidance, provenance


def build_guidance(request: EditRequest, plan: EditPlan, device, target: tuple[np.ndarray, np.ndarray] | None = None):
    """The request's guidance and its provenance; `target` is the reference mesh
    (`load_reference_mesh`) when the request has one."""
    if request.reference is not None:
        return _reference_guidance(request, plan, device, target)
    from magicclay.guidance.sds import HIGH_RES, LOW_RES_SDF, SDSGuidance, load_diffusion_model

    model = load_diffusion_model(request.model, device, LOW_RES_SDF)
    low = SDSGuidance(model, request.prompt, LOW_RES_SDF, seed=request.config.seed)
    high = SDSGuidance(model, request.prompt, HIGH_RES, seed=request.config.seed + 1)
    provenance = {"guidance": "sds", "prompt": request.prompt, "model": str(request.model), "seed": request.config.seed}
    return (low, high), provenance


def _reference_guidance(request: EditRequest, plan: EditPlan, device, target: tuple[np.ndarray, np.ndarray]):
    from magicclay.guidance.reference import IMAGE_SUM, ReferenceGuidance
    from magicclay.hybrid.region import crop_target
    from magicclay.hybrid.renders import mesh_target_fn

    vertices = plan.frame.normalization.to_frame(torch.from_numpy(target[0]).to(device))
    faces = torch.from_numpy(target[1]).to(device)
    if plan.crop is not None:
        vertices, faces = crop_target(vertices, faces, request.config.render.volume_bound_radius)
    target_fn = mesh_target_fn(vertices, faces, plan.context)
    guidance = ReferenceGuidance(
        target_fn, weights=REFERENCE_WEIGHTS, noise_sigma=request.noise_sigma, seed=request.config.seed, reduction=IMAGE_SUM
    )
    provenance = {"guidance": "reference", "reference": str(request.reference.resolve()), "seed": request.config.seed}
    return guidance, provenance


def load_reference_mesh(path: Path, edit_input: EditInput | None) -> tuple[np.ndarray, np.ndarray]:
    """Target triangles in the edited prim's local space: a USD stage (placed by its world
    transform; in world space when `edit_input` is None) or a mesh file (taken to be in the
    prim's local space already)."""
    if path.suffix.lower() in MESH_SUFFIXES:
        import trimesh

        try:
            mesh = trimesh.load(str(path), force="mesh", process=True)
        except (ValueError, OSError) as exc:
            raise InputError(f"--reference {path}: cannot read mesh ({exc})") from None
        return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.int64)
    target = read_edit_input(path, None, require_selection=False)
    to_local = target.local_to_world * (edit_input.local_to_world.GetInverse() if edit_input is not None else 1.0)
    homogeneous = np.concatenate([target.welded_points.astype(np.float64), np.ones((len(target.welded_points), 1))], axis=1)
    placed = homogeneous @ np.asarray(to_local)
    return placed[:, :3].astype(np.float32), target.point_to_welded[target.triangles]

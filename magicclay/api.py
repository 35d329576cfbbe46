"""The library face (docs/api.md): everything a pipeline TD's script and the `magicclay-usd`
command line call, gathered from the layers below so that neither reaches past it.

Grouped by concern: an edit and its settings, the guidance it follows, its progress, the
stage's selection, history and wedges, the benchmarks and the demo, and files written whole.
The library prints nothing and owns no signals (docs/api.md).
"""

from __future__ import annotations

from pathlib import Path

import magicclay.usd  # noqa: F401  (registers the schema before pxr's registry loads)
from magicclay.atomic import check_writable_file, check_writable_folder, write_bytes
from magicclay.bench import run_all as run_benchmarks
from magicclay.demo import DEMO_ITERATIONS, DEMO_RESOLUTION, run_demo
from magicclay.editing import BakeOptions, EditReport, edit, generate, write_report
from magicclay.errors import InputError
from magicclay.hybrid.config import EditConfig, build_config
from magicclay.hybrid.events import EventSink, IterationEvent, LossLog, ProgressPrinter
from magicclay.hybrid.loop import resolve_device
from magicclay.recipes import GuidanceRecipe, GuidanceSetup, from_name, reference, registered, sds, write_prompt_embeddings
from magicclay.usd.history import list_edits, revert
from magicclay.usd.inspect import format_report as format_inspection
from magicclay.usd.inspect import inspect_stage
from magicclay.usd.select_cmd import select_faces
from magicclay.usd.selection import parse_index_list
from magicclay.usd.stage import open_stage
from magicclay.usd.variants import VARIANT_SET, CollectResult, collect_wedge

__all__ = [
    # an edit and its settings
    "edit", "generate", "EditReport", "BakeOptions", "EditConfig", "build_config", "resolve_device", "write_report",
    # the guidance
    "reference", "sds", "from_name", "registered", "write_prompt_embeddings", "GuidanceRecipe", "GuidanceSetup",
    # progress
    "EventSink", "IterationEvent", "ProgressPrinter", "LossLog",
    # the stage: what it holds, its selection, its history, its wedges
    "describe_stage", "format_inspection", "parse_index_list", "select_faces", "list_history", "revert_edits",
    "collect_wedge", "VARIANT_SET", "CollectResult",
    # benchmarks and the demo
    "run_benchmarks", "run_demo", "DEMO_ITERATIONS", "DEMO_RESOLUTION",
    # files written whole
    "write_bytes", "check_writable_file", "check_writable_folder",
]


def describe_stage(stage: str | Path) -> dict:
    """What the stage at `stage` holds (`magicclay-usd inspect`): meshes, primvars, skinning,
    subsets, selection, topology, history and validation, ready for JSON."""
    return inspect_stage(open_stage(stage))


def list_history(stage: str | Path) -> list[dict]:
    """The edits of the stage at `stage`, strongest first, as JSON-ready records."""
    opened = open_stage(stage)  # its layers live only as long as a stage holds them
    return [record.to_json() for record in list_edits(opened.GetRootLayer())]


def revert_edits(stage: str | Path, *, keep: int | None = None, delete: bool = False) -> tuple[int, int]:
    """Drops the edits of the stage at `stage` numbered above `keep` (None: the strongest one) from
    its sublayers, their files too when `delete`; (edits removed, edits left)."""
    opened = open_stage(stage)  # its layers live only as long as a stage holds them
    root = opened.GetRootLayer()
    records = list_edits(root)
    if not records:
        raise InputError(f"{stage}: no edits to revert")
    keep = records[0].number - 1 if keep is None else keep
    if keep < 0:
        raise InputError(f"--to {keep}: must be 0 or more")
    removed = revert(Path(root.realPath), keep, delete=delete)
    return len(removed), len(records) - len(removed)

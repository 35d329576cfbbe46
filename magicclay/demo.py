"""`magicclay-usd demo`: the bundled Spot stage, its head selected, and what the pipeline can show today.

The optimizer (issue 5) is not wired in yet, so the demo stops after selection and inspection
and says so; it never prints a result it did not compute.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from magicclay.errors import EXIT_OK
from magicclay.usd.assets import build_spot_stage
from magicclay.usd.atomic import write_bytes
from magicclay.usd.inspect import format_report, inspect_stage
from magicclay.usd.read import read_edit_input
from magicclay.usd.select_cmd import select_faces
from magicclay.usd.selection import faces_in_sphere
from magicclay.usd.stage import open_stage

# Spot's head in its own (Y-up) coordinates: a ball around the snout and ears.
HEAD_CENTRE = np.array([0.0, 0.55, -0.45])
HEAD_RADIUS = 0.3


def run_demo(out: Path) -> int:
    stage_path, prim = build_spot_stage(out / "spot.usda")
    edit_input = read_edit_input(stage_path, prim, require_selection=False)
    faces = faces_in_sphere(edit_input.points, edit_input.counts, edit_input.indices, HEAD_CENTRE, HEAD_RADIUS)
    select_faces(stage_path, prim, faces=faces)
    report = inspect_stage(open_stage(stage_path))
    write_bytes(out / "inspect.json", json.dumps(report, indent=2).encode())
    print(format_report(report))
    print(f"\nwrote {stage_path} with {len(faces)} head faces selected; report in {out / 'inspect.json'}")
    print("the optimizer is not part of this build yet: no edit was run")
    return EXIT_OK

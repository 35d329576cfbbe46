"""Fake wedge output: candidate shot layers made with the USD helpers, no optimizer involved."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from magicclay.usd.commit import commit_edit
from magicclay.usd.read import read_edit_input
from magicclay.usd.selection import faces_in_sphere
from tests.usd.helpers import SPLIT_OFFSET, spot_stage, split_selected

HEAD = (np.array([0.0, 0.45, 0.75]), 0.35)
WIDE = (32, 64)  # rows, columns of a 2:1 preview
SQUARE = (32, 32)


def fake_candidates(folder: Path, seeds: tuple[int, ...]) -> tuple[Path, str, Path]:
    """Spot under `folder`, and per seed N `candidates/seed-N.usda` whose head is split with offset N*SPLIT_OFFSET.

    Returns (stage path, mesh prim path, candidates folder).
    """
    stage_path, prim = spot_stage(folder)
    candidates = folder / "candidates"
    for seed in seeds:
        edit_input = read_edit_input(stage_path, prim, require_selection=False)
        faces = faces_in_sphere(edit_input.points, edit_input.counts, edit_input.indices, *HEAD)
        edit_input.selected_faces[:] = False
        edit_input.selected_faces[faces] = True
        edited = split_selected(edit_input.surface_mesh(), edit_input.selected_triangles, offset=SPLIT_OFFSET * seed)
        provenance = {"guidance": "reference", "seed": seed}
        committed = commit_edit(stage_path, edit_input, edited, provenance, "wedge", output=candidates / f"seed-{seed}.usda")
        report = {"edit_id": committed.edit_id, "layer": str(committed.layer_path), "prim": prim, "seed": seed}
        (candidates / f"seed-{seed}.json").write_text(json.dumps(report))
    return stage_path, prim, candidates


def write_preview(path: Path, rgb: tuple[float, float, float], shape: tuple[int, int]) -> None:
    """A solid-colour 8-bit PNG of `shape` (rows, columns)."""
    import OpenImageIO as oiio

    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.broadcast_to(np.asarray(rgb, dtype=np.float32), (*shape, 3)).copy()
    image = oiio.ImageBuf(oiio.ImageSpec(shape[1], shape[0], 3, oiio.FLOAT))
    image.set_pixels(oiio.ROI(0, shape[1], 0, shape[0], 0, 1, 0, 3), pixels)
    assert image.write(str(path), oiio.UINT8), image.geterror()

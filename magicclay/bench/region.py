"""Region benchmark for `magicclay-usd bench` (suite "region"): does a small selection on a
large asset cost what the selection costs, not what the asset costs?

Two edits of the same selection size on Spot (magicclay.bench.region_cases), each run as its own
`magicclay-usd edit` process so its peak memory is its own: one on Spot subdivided to
1,499,136 faces, one on the bundled 5,856-face Spot, both with the draft preset at 64² for
EDIT_ITERATIONS iterations and one thread. Keys:

* hybrid_iter_scale_ratio: seconds per guided iteration, large over small;
* edit_peak_rss_ratio: peak resident memory of the whole edit process, large over small;
* edit_seconds_scale_ratio: wall time of the whole edit (read, fit, loop, bake, write, validate);
* read_write_2m_s: reading a 2,000,000-triangle stage and committing an edit of a small patch;
* read_write_linearity: its seconds per face over those of a 500,000-triangle grid (1 = linear).

Quick mode shrinks the large asset to 93,696 faces and the edits to a few iterations.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SELECTED_FACES = 5000
LARGE_FACES = 1_400_000
QUICK_LARGE_FACES = 90_000
QUICK_SELECTED_FACES = 300
EDIT_ITERATIONS = 60
QUICK_ITERATIONS = 8
# Quick mode shortens the draft preset's 40-iteration warm-up (so some iterations are guided)
# and its 200-step SDF fit.
QUICK_WARMUP = 4
QUICK_FIT_STEPS = 40
GRID_SIDE = 1000  # 1000 × 1000 quads: 2,000,000 triangles
QUICK_GRID_SIDE = 200
GRID_PATCH_RADIUS = 0.01


def run_benchmarks(quick: bool, device: str) -> dict:
    from magicclay.bench.region_cases import build_cheek_case

    selected = QUICK_SELECTED_FACES if quick else SELECTED_FACES
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder)
        large = build_cheek_case(out / "large", QUICK_LARGE_FACES if quick else LARGE_FACES, selected)
        small = build_cheek_case(out / "small", 0, selected)
        runs = {name: _timed_edit(case, out / name, quick, device) for name, case in (("large", large), ("small", small))}
        side = QUICK_GRID_SIDE if quick else GRID_SIDE
        grid = _read_write_grid(out / "grid", side)
        quarter = _read_write_grid(out / "grid-quarter", side // 2)
    big, little = runs["large"], runs["small"]
    return {
        "region_large_faces": large.faces,
        "region_small_faces": small.faces,
        "region_selected_faces": selected,
        "hybrid_iter_scale_ratio": big["iteration_s"] / little["iteration_s"],
        "edit_peak_rss_ratio": big["peak_rss_gb"] / little["peak_rss_gb"],
        "edit_seconds_scale_ratio": big["seconds"] / little["seconds"],
        "region_large_iteration_s": big["iteration_s"],
        "region_small_iteration_s": little["iteration_s"],
        "region_large_edit_s": big["seconds"],
        "region_small_edit_s": little["seconds"],
        "region_large_peak_rss_gb": big["peak_rss_gb"],
        "region_small_peak_rss_gb": little["peak_rss_gb"],
        f"read_write_{'quick' if quick else '2m'}_s": grid,
        # Seconds per face at four times the faces over seconds per face at a quarter: 1 is linear.
        "read_write_linearity": (grid / quarter) / 4.0,
    }


def _timed_edit(case, folder: Path, quick: bool, device: str) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    arguments = [str(case.stage), "--reference", str(case.target), "--preset", "draft", "--resolution", "64",
                 "--iterations", str(QUICK_ITERATIONS if quick else EDIT_ITERATIONS), "--device", device, "--no-quality-gate"]
    if quick:
        arguments += ["--config", str(_quick_config(folder))]
    return timed_edit(arguments, folder / "losses.jsonl")


def timed_edit(arguments: list[str], log: Path, threads: int = 1) -> dict:
    """`magicclay-usd edit ARGUMENTS` on `threads` threads in a child process (so its peak memory
    is its own): wall time, peak RSS (GB) and seconds per guided iteration (from the --log
    timestamps, after the first guided iteration)."""
    command = [sys.executable, "-c", "import sys; from magicclay.cli import main; sys.exit(main(sys.argv[1:]))",
               "edit", *arguments, "--threads", str(threads), "--log", str(log)]
    started = time.perf_counter()
    child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(child.pid, 0)
    seconds = time.perf_counter() - started
    error = child.stderr.read().decode(errors="replace")
    child.stderr.close()
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"bench edit {arguments[0]} failed: {error.strip().splitlines()[-1:]}")
    guided = [line for line in map(json.loads, log.read_text().splitlines()) if line["phase"] == "guided"]
    iteration_s = (guided[-1]["time"] - guided[0]["time"]) / max(len(guided) - 1, 1)
    return {"seconds": seconds, "peak_rss_gb": usage.ru_maxrss / 2**20, "iteration_s": iteration_s}


def _quick_config(folder: Path) -> Path:
    path = folder / "quick.toml"
    path.write_text(f"[schedule]\nwarmup_iterations = {QUICK_WARMUP}\nroar_every = 4\n[sdf]\nfit_steps = {QUICK_FIT_STEPS}\n")
    return path


def _read_write_grid(folder: Path, side: int) -> float:
    """Seconds to read a side × side quad grid (2·side² triangles) with a small patch selected
    and commit that patch pushed up a little."""
    from magicclay.usd.assets import build_stage
    from magicclay.usd.commit import commit_edit
    from magicclay.usd.read import read_edit_input
    from magicclay.usd.select_cmd import select_faces
    from magicclay.usd.selection import faces_in_sphere

    points, faces = grid_mesh(side)
    stage, prim = build_stage(folder / "grid.usda", points, faces, name="Grid")
    patch = faces_in_sphere(points, np.full(len(faces), 3), faces.ravel(), np.array([0.5, 0.5, 0.0]), GRID_PATCH_RADIUS)
    select_faces(stage, prim, faces=patch)
    started = time.perf_counter()
    edit_input = read_edit_input(stage, prim)
    mesh = edit_input.surface_mesh()
    moved = mesh.vertices.clone()
    moved[~mesh.frozen, 2] += GRID_PATCH_RADIUS / 4
    commit_edit(stage, edit_input, mesh.with_vertices(moved), {"guidance": "bench"}, "bench")
    return time.perf_counter() - started


def grid_mesh(side: int) -> tuple[np.ndarray, np.ndarray]:
    """(points, triangles) of a unit square of side × side quads, two triangles each, in z = 0."""
    u = np.linspace(0.0, 1.0, side + 1, dtype=np.float32)
    x, y = np.meshgrid(u, u, indexing="ij")
    points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size, dtype=np.float32)], axis=1)
    corner = (np.arange(side)[:, None] * (side + 1) + np.arange(side)[None, :]).ravel()
    a, b, c, d = corner, corner + side + 1, corner + side + 2, corner + 1
    faces = np.concatenate([np.stack([a, b, c], axis=1), np.stack([a, c, d], axis=1)])
    return points, faces.astype(np.int64)

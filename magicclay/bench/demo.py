"""Demo benchmark for `magicclay-usd bench` (suite "demo"): how long `make demo`'s horn edit takes.

The edit is the demo's (the bundled Spot, its head selection, reference guidance toward
Spot-with-a-horn, the draft preset: 200 iterations at 64²), run as a `magicclay-usd edit`
child process without previews, once on one thread and once on two. Keys:

* demo_edit_s, demo_edit_2t_s: the edit's `optimize_seconds` (SDF and colour fits, warm-up,
  guided iterations, clean-up; the figure the README quotes) on one and on two threads;
* demo_edit_total_s: the one-thread edit's whole `seconds` (read, bake, write, validation too);
* demo_phase_<name>_s: the one-thread edit's `phase_seconds` (docs/benchmarks.md);
* demo_edit_per_iter_128: demo_edit_s over `hybrid_iter_128_s` when the hybrid suite ran in the
  same bench run (`magicclay.bench.run_all` adds it), so that machines can be compared.

Quick mode runs QUICK_ITERATIONS with a short warm-up and fit, on one thread only.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

QUICK_ITERATIONS = 8
QUICK_SETTINGS = "[schedule]\nwarmup_iterations = 4\nroar_every = 4\n[sdf]\nfit_steps = 40\n"


def run_benchmarks(quick: bool, device: str) -> dict:
    from magicclay.bench.region import timed_edit
    from magicclay.demo import build_demo_stage, write_target

    results = {}
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder)
        target = write_target(out / "target.obj")
        for threads in (1,) if quick else (1, 2):
            run = out / f"threads-{threads}"
            stage, prim, _ = build_demo_stage(run)
            arguments = [str(stage), "--prim", prim, "--reference", str(target), "--preset", "draft", "--device", device,
                         "--json", str(run / "report.json")]
            if quick:
                (run / "quick.toml").write_text(QUICK_SETTINGS)
                arguments += ["--iterations", str(QUICK_ITERATIONS), "--config", str(run / "quick.toml")]
            timed_edit(arguments, run / "losses.jsonl", threads)
            report = json.loads((run / "report.json").read_text())
            results["demo_edit_s" if threads == 1 else f"demo_edit_{threads}t_s"] = report["optimize_seconds"]
            if threads == 1:
                results["demo_edit_total_s"] = report["seconds"]
                results.update({f"demo_phase_{name}_s": value for name, value in report["phase_seconds"].items()})
    return results

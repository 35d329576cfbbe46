"""`magicclay-usd bench --quick --only hybrid` runs the real edit path and reports its keys."""

from __future__ import annotations

import json

import pytest

from magicclay.cli import main


@pytest.mark.slow
def test_quick_hybrid_bench_reports_seconds_per_iteration(tmp_path, capsys):
    report = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--only", "hybrid", "--json", str(report)]) == 0
    results = json.loads(report.read_text())
    assert 0 < results["hybrid_iter_64_s"] < 60 and results["hybrid_faces"] == 5856
    assert results["hashgrid_kernels"] in ("native", "torch") and results["cpu_threads"] >= 1


@pytest.mark.slow
def test_quick_region_bench_reports_its_ratios(tmp_path):
    report = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--only", "region", "--threads", "1", "--json", str(report)]) == 0
    results = json.loads(report.read_text())
    assert results["region_large_faces"] == 93_696 and results["region_small_faces"] == 5856
    for key in ("hybrid_iter_scale_ratio", "edit_peak_rss_ratio", "edit_seconds_scale_ratio", "read_write_linearity"):
        assert 0 < results[key] < 100
    assert results["region_large_peak_rss_gb"] > 0.1 and results["read_write_quick_s"] > 0


@pytest.mark.slow
def test_sds_bench_times_a_prompt_edit_per_model_folder(tmp_path, monkeypatch):
    """The sds suite on a cache holding one (tiny) model folder: a real `edit --prompt` child
    process per folder, its guided-iteration time, peak memory and the backbone it reports."""
    from tests.guidance.tiny_models import write_tiny_stable_diffusion

    write_tiny_stable_diffusion(tmp_path / "layouts" / "sd15")
    monkeypatch.setenv("MAGICCLAY_SDS_LAYOUTS", str(tmp_path / "layouts"))
    report = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--only", "sds", "--threads", "1", "--json", str(report)]) == 0
    results = json.loads(report.read_text())
    assert results["sds_sd15_backbone"] == "stable_diffusion" and results["sds_sd15_dtype"] == "float32"
    assert 0 < results["sds_sd15_step_s"] < results["sds_sd15_edit_s"] and results["sds_sd15_peak_rss_gb"] > 0.1
    assert not any(key.startswith("sds_sd21") for key in results)
    monkeypatch.setenv("MAGICCLAY_SDS_LAYOUTS", str(tmp_path / "empty"))
    assert main(["bench", "--only", "sds"]) == 2, "no folders: a one-line error naming the builder"


@pytest.mark.slow
def test_quick_demo_bench_reports_the_edit_and_its_phases(tmp_path):
    report = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--only", "demo", "--json", str(report)]) == 0
    results = json.loads(report.read_text())
    assert 0 < results["demo_edit_s"] <= results["demo_edit_total_s"]
    phases = {key for key in results if key.startswith("demo_phase_")}
    assert {"demo_phase_sdf_fit_s", "demo_phase_guided_s", "demo_phase_renders_s", "demo_phase_write_s"} <= phases
    # The loop's own phases add up to its optimisation time (plan and guidance are the API's).
    loop = ("sdf_fit", "color_fit", "soft_selection", "freeze_pool", "warmup", "guided", "checkpoint", "finish")
    assert sum(results.get(f"demo_phase_{name}_s", 0.0) for name in loop) == pytest.approx(results["demo_edit_s"], rel=0.05)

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

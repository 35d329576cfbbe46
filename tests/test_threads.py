"""Thread defaults: the cores a process may really use, and --threads."""

from __future__ import annotations

import json
import os

import torch

from magicclay.cli import main
from magicclay.threads import usable_cores


def test_a_cgroup_quota_caps_the_affinity(tmp_path):
    cores = len(os.sched_getaffinity(0))
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert usable_cores(tmp_path) == cores
    (tmp_path / "cpu.max").write_text("150000 100000\n")
    assert usable_cores(tmp_path) == 1
    (tmp_path / "cpu.max").unlink()
    (tmp_path / "cpu").mkdir()
    (tmp_path / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")
    (tmp_path / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert usable_cores(tmp_path) == cores
    assert usable_cores(tmp_path / "none") == cores


def test_threads_flag_sets_torch_threads(tmp_path):
    before = torch.get_num_threads()
    try:
        report = tmp_path / "bench.json"
        assert main(["bench", "--quick", "--only", "mesh", "--threads", "1", "--json", str(report)]) == 0
        assert json.loads(report.read_text())["cpu_threads"] == 1
    finally:
        torch.set_num_threads(before)

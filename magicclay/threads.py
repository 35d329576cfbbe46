"""How many threads torch may use, and how its OpenMP threads wait for work.

Farm nodes run several tasks at once, and a container may be granted fewer cores than the
machine has. On the 2-core development VM with another job holding a core, two threads with
libgomp's default waiting (spinning hundreds of thousands of times before sleeping) made a
hybrid iteration 4.7x slower than one thread; spinning 3,000 times made it 1.2x, while on the
idle machine two threads stayed 1.2x faster than one (docs/benchmarks.md).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

# libgomp reads it when torch loads it, so it is set before torch is imported.
SPIN_COUNT = "3000"
CGROUP_ROOT = Path("/sys/fs/cgroup")


def set_openmp_waiting() -> None:
    """Short OpenMP spin-waits unless the environment already says otherwise."""
    os.environ.setdefault("GOMP_SPINCOUNT", SPIN_COUNT)


def usable_cores(cgroup_root: Path = CGROUP_ROOT) -> int:
    """Cores this process may run on: its CPU affinity, capped by a cgroup CPU quota (v2
    `cpu.max`, or v1 `cpu.cfs_quota_us` / `cpu.cfs_period_us`), rounded down, at least 1."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    quota = _cgroup_quota(cgroup_root)
    if quota is not None:
        cores = min(cores, max(1, math.floor(quota)))
    return max(1, cores)


def _cgroup_quota(root: Path) -> float | None:
    """CPUs granted by the cgroup quota, or None when there is none (or no cgroup to read)."""
    try:
        if (root / "cpu.max").exists():
            quota, period = (root / "cpu.max").read_text().split()[:2]
            return None if quota == "max" else int(quota) / int(period)
        v1 = root / "cpu"
        if (v1 / "cpu.cfs_quota_us").exists():
            quota, period = int((v1 / "cpu.cfs_quota_us").read_text()), int((v1 / "cpu.cfs_period_us").read_text())
            return None if quota <= 0 else quota / period
    except (OSError, ValueError):
        return None
    return None


def set_threads(requested: int | None) -> int:
    """torch's intra-op threads: `requested` (`--threads`), else OMP_NUM_THREADS when set, else
    usable_cores(). Returns the count in use."""
    import torch

    if requested is None and os.environ.get("OMP_NUM_THREADS"):
        return torch.get_num_threads()
    count = requested if requested is not None else usable_cores()
    torch.set_num_threads(count)
    return count

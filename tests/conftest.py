"""Shared fixtures. Test data is read through `shared_data()` only."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data(*parts: str) -> Path:
    """Path inside `../shared/data` next to the repository root; skips nothing, fails loudly."""
    path = REPO_ROOT.parent / "shared" / "data" / Path(*parts)
    if not path.exists():
        raise FileNotFoundError(f"shared test data missing: {path}")
    return path


# One intra-op thread: the suite's tensors are small, where torch's thread pool costs more than
# it gains, and a 2-core CI machine shared with anything else slows 10x with two threads. The
# environment says so too, so that the CLI's thread default (magicclay.threads) keeps it.
os.environ["OMP_NUM_THREADS"] = "1"
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _deterministic_torch():
    torch.manual_seed(0)
    yield


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip_cuda = pytest.mark.skip(reason="no CUDA device on this machine")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip_cuda)

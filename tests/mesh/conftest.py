"""tests/mesh run single-threaded: their tensors are small, and on a shared 2-core machine
intra-op threads spend more time waiting for each other than computing."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _single_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)

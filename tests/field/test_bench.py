"""The saved-for-backward memory measure used for `mesh_guided_peak_mem_ratio`."""

import torch

from magicclay.field.bench import saved_tensor_bytes


def test_saved_tensor_bytes_counts_activations_not_parameters():
    weight = torch.nn.Parameter(torch.ones(1000))
    activation = torch.ones(1000).requires_grad_(False) * 2.0

    def step():
        # mul saves both operands: the parameter (excluded) and the activation (4000 bytes).
        return (weight * activation).sum()

    assert saved_tensor_bytes(step) == 4000


def test_saved_tensor_bytes_deduplicates_storages():
    x = torch.ones(250, requires_grad=True) * 1.0

    def step():
        return (x * x).sum() + x.sin().sum()

    assert saved_tensor_bytes(step) == 1000

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from magicclay.mesh.attributes import blend_rows, resparsify_weights


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 12), st.integers(1, 8), st.integers(1, 6), st.integers(0, 2**31 - 1), st.floats(0.0, 0.9))
def test_resparsify_keeps_top_k_renormalised(num_vertices, num_joints, k, seed, sparsity):
    generator = torch.Generator().manual_seed(seed)
    dense = torch.rand(num_vertices, num_joints, generator=generator, dtype=torch.float64)
    dense[torch.rand(num_vertices, num_joints, generator=generator) < sparsity] = 0
    indices, weights = resparsify_weights(dense, k)
    assert indices.shape == (num_vertices, k) and indices.dtype == torch.int64
    assert weights.shape == (num_vertices, k) and weights.dtype == dense.dtype
    positive_rows = dense.sum(dim=1) > 0
    assert torch.allclose(weights.sum(dim=1)[positive_rows], torch.ones(int(positive_rows.sum()), dtype=dense.dtype))
    assert (weights[~positive_rows] == 0).all()
    assert (indices[weights == 0] == 0).all()
    assert (weights[:, :-1] >= weights[:, 1:]).all()
    kept = min(k, num_joints)
    for row in range(num_vertices):
        top = torch.sort(dense[row], descending=True).values[:kept]
        top = top[top > 0]
        if top.numel():
            assert torch.allclose(weights[row, : top.numel()], top / top.sum())
            assert torch.allclose(dense[row, indices[row, : top.numel()]], top)


def test_blend_rows_interpolates_floats_and_resets_identities():
    table = {
        "weights": torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]),
        "source_index": torch.tensor([7, 8, 9]),
        "selected": torch.tensor([True, True, True]),
        "offset": torch.arange(9, dtype=torch.float64).reshape(3, 3, 1),
    }
    parents = torch.tensor([[0, 1, 2]])
    weights = torch.full((1, 3), 1.0 / 3.0)
    rows = blend_rows(table, parents, weights)
    assert torch.allclose(rows["weights"], torch.tensor([[0.5, 0.5]]))
    assert rows["source_index"].tolist() == [-1] and rows["source_index"].dtype == torch.int64
    assert rows["selected"].tolist() == [False]
    assert rows["offset"].shape == (1, 3, 1) and rows["offset"].dtype == torch.float64
    assert torch.allclose(rows["offset"][0, :, 0], torch.tensor([3.0, 4.0, 5.0], dtype=torch.float64))

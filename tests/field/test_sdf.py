"""SDF field: bias + residual, NeuS variance, analytic and finite-difference gradients, Eikonal backward."""

import math
import shutil

import pytest
import torch

from magicclay.field import native
from magicclay.field.hashgrid import HashGridConfig
from magicclay.field.sdf import NO_GRAD_BLOCK, FieldConfig, SDFField, SDFNetwork, SphereSDF, read_trilinear

TINY = FieldConfig(grid=HashGridConfig(levels=3, log2_table_size=10, base_resolution=4), hidden_dim=8)


def _points(count=64, seed=0):
    return torch.rand(count, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 2 - 1


def test_initial_field_equals_bias_and_variance():
    field = SDFField(TINY, bias=SphereSDF(0.5)).double()
    points = _points()
    with torch.no_grad():
        torch.testing.assert_close(field.sdf(points), points.norm(dim=-1) - 0.5)
    torch.testing.assert_close(field.inv_s, torch.tensor(math.exp(3.0), dtype=torch.float64), rtol=1e-6, atol=0)


def test_analytic_and_finite_difference_gradients_of_sphere():
    field = SDFField(TINY, bias=SphereSDF(0.5)).double()
    points = _points()
    _, analytic = field.sdf_and_gradient(points, create_graph=False)
    _, finite = field.sdf_and_gradient(points, method="finite_difference", eps=1e-5)
    expected = points / points.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(analytic, expected)
    torch.testing.assert_close(finite, expected, atol=1e-6, rtol=0)


def test_query_shares_one_evaluation_and_matches_parts():
    field = SDFField(TINY).double()
    points = _points(32)
    sdf, rgb, gradient = field.query(points)
    torch.testing.assert_close(sdf, field.sdf(points))
    torch.testing.assert_close(rgb, field.rgb(points))
    assert rgb.shape == (32, 3) and ((rgb >= 0) & (rgb <= 1)).all()
    torch.testing.assert_close(gradient, field.sdf_and_gradient(points)[1])


def test_eikonal_parameter_gradients_agree_across_the_three_paths():
    # Forward-mode (constant points), the custom double backward (points that require grad)
    # and plain autograd over gathers must give the same second-order parameter gradients.
    torch.manual_seed(3)
    fields = [SDFField(TINY).double() for _ in range(3)]
    with torch.no_grad():
        fields[0].residual.encoding.table.normal_()
    for other in fields[1:]:
        other.load_state_dict(fields[0].state_dict())
    fields[2].residual.encoding.use_custom_backward = False
    points = _points(50) * 0.9
    grads = []
    for index, field in enumerate(fields):
        query = points if index == 0 else points.clone().requires_grad_(True)
        _, gradient = field.sdf_and_gradient(query)
        eikonal = (gradient.norm(dim=-1) - 1).square().mean()
        grads.append(torch.autograd.grad(eikonal, [field.residual.encoding.table, field.residual.sdf_head[0].weight]))
    for expected, *others in zip(grads[2], grads[0], grads[1]):
        assert expected.abs().sum() > 0
        for got in others:
            torch.testing.assert_close(got, expected)


def test_bias_enters_with_exact_value_and_gradient_but_no_graph():
    from magicclay.field.sdf import SDFNetwork, SDFOf

    torch.manual_seed(5)
    network = SDFNetwork(TINY).double()
    with torch.no_grad():
        network.encoding.table.normal_()
    field = SDFField(TINY, bias=SDFOf(network)).double()
    points = _points(40) * 0.9
    sdf, gradient = field.sdf_and_gradient(points)
    query = points.clone().requires_grad_(True)
    full = field.residual.sdf(query) + network.sdf(query)
    (expected,) = torch.autograd.grad(full.sum(), query)
    torch.testing.assert_close(sdf, full.detach())
    torch.testing.assert_close(gradient, expected)
    # Second derivatives reach the residual only: the frozen bias keeps no graph.
    eikonal = (gradient.norm(dim=-1) - 1).square().mean()
    (table_grad,) = torch.autograd.grad(eikonal, [field.residual.encoding.table])
    assert torch.isfinite(table_grad).all()


@pytest.mark.cuda
def test_constant_point_queries_on_cuda_match_cpu():
    from magicclay.field.sdf import SDFNetwork, SDFOf

    torch.manual_seed(7)
    network = SDFNetwork(TINY)
    with torch.no_grad():
        network.encoding.table.normal_()
    field = SDFField(TINY, bias=SDFOf(network))
    points = torch.rand(200, 3) * 2 - 1
    expected = field.query(points)
    got = field.cuda().query(points.cuda())
    for a, b in zip(got, expected):
        torch.testing.assert_close(a.cpu(), b.detach(), rtol=1e-4, atol=1e-5)


def _weighted_field(weight_of_y):
    """A field with a non-zero residual and a residual weight w(y) on a 128³ grid over [-1, 1]³."""
    import numpy as np

    from magicclay.field.sdf import ResidualWeight

    torch.manual_seed(0)
    field = SDFField(TINY, bias=SphereSDF(0.5))
    torch.nn.init.normal_(field.residual.sdf_head[-1].weight, std=0.5)
    axis = np.linspace(-1.0, 1.0, 128)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    weight = weight_of_y(y)
    dz, dy, dx = np.gradient(weight, axis[1] - axis[0])
    field.residual_weight = ResidualWeight(torch.from_numpy(np.stack([weight, dx, dy, dz])[None]).float(), 1.0)
    return field


def test_a_zero_residual_weight_leaves_the_bias_exactly():
    import numpy as np

    field = _weighted_field(np.zeros_like)
    points = _points().float() * 0.9
    sdf, gradient = field.sdf_and_gradient(points)
    expected = points.norm(dim=-1) - 0.5
    torch.testing.assert_close(sdf, expected)
    torch.testing.assert_close(gradient, points / points.norm(dim=-1, keepdim=True))
    with torch.no_grad():
        torch.testing.assert_close(field.sdf(points), expected)
    torch.testing.assert_close(field.pruning_sdf(points, 1.0), expected, atol=2e-3, rtol=0)


def test_the_weighted_residual_has_one_gradient_on_every_path():
    """w·r + bias: the forward-mode gradient (constant points) and autograd's agree, and both
    follow a finite difference within the weight grid's interpolation (its cell is 0.016)."""
    import numpy as np

    field = _weighted_field(lambda y: 0.5 + 0.5 * np.tanh(3.0 * (y - 0.2)))
    points = _points().float() * 0.6
    sdf, forward_mode = field.sdf_and_gradient(points)
    sdf_autograd, autograd = field.sdf_and_gradient(points.clone().requires_grad_(True), create_graph=False)
    torch.testing.assert_close(sdf, sdf_autograd)
    torch.testing.assert_close(forward_mode, autograd, atol=1e-5, rtol=0)
    finite = field.sdf_and_gradient(points, method="finite_difference", eps=2e-3)[1]
    assert (forward_mode - finite).abs().max() < 0.03
    unweighted = SDFField(TINY, bias=SphereSDF(0.5))
    unweighted.residual.load_state_dict(field.residual.state_dict())
    assert (unweighted.sdf_and_gradient(points)[0] - sdf).abs().max() > 1e-2, "the weight changes the field"


def test_the_pruning_pass_reads_the_same_weight_as_the_shaded_pass():
    """The pruning pass reads w alone from a one-channel copy of the grid: the same bits as the
    w that the shaded samples read with its gradient, so both passes see one field."""
    import numpy as np

    field = _weighted_field(lambda y: 0.5 + 0.5 * np.tanh(3.0 * (y - 0.2)))
    points = _points().float() * 0.9
    weight, _ = field.residual_weight.value_and_gradient(points)
    assert torch.equal(field.residual_weight.value(points), weight)
    assert 0.0 < float(weight.min()) < float(weight.max()) < 1.0
    with torch.no_grad():
        residual = field.residual.sdf(points) * weight
    bias_only = SDFField(TINY, bias=SphereSDF(0.5))
    torch.testing.assert_close(field.pruning_sdf(points, 1.0) - residual, bias_only.pruning_sdf(points, 1.0))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("channels_last", [False, True])
def test_native_trilinear_read_has_grid_samples_bits(dtype, channels_last):
    if shutil.which("c++") is None:
        pytest.skip("no C++ compiler: the reads go through grid_sample here")
    generator = torch.Generator().manual_seed(5)
    grid = torch.randn(1, 4, 9, 6, 5, generator=generator, dtype=dtype)
    if channels_last:
        grid = grid.contiguous(memory_format=torch.channels_last_3d)
    where = torch.rand(3000, 3, generator=generator, dtype=dtype) * 2.6 - 1.3  # beyond the border too
    where[:8] = torch.tensor([[1.0, -1.0, 1.0]], dtype=dtype)  # nodes exactly, the last ones included
    where[8, 0] = float("nan")
    native_read = native.trilinear_op()
    assert native_read is not None  # with a compiler the build must work
    expected = torch.nn.functional.grid_sample(grid, where.reshape(1, 1, 1, -1, 3), mode="bilinear",
                                               padding_mode="border", align_corners=True).reshape(4, -1)
    assert torch.equal(native_read(grid, where), expected)
    assert torch.equal(read_trilinear(grid[:, 1:2], where), expected[1:2])
    with pytest.raises(RuntimeError, match="empty dimension"):
        native_read(grid[:, :, :0], where)


def test_evaluations_without_a_graph_run_in_blocks_with_the_same_bits():
    network = SDFNetwork(TINY)
    points = torch.rand(NO_GRAD_BLOCK * 2 + 17, 3, generator=torch.Generator().manual_seed(2)) * 2 - 1
    whole = (network.sdf(points), *network(points), *network.evaluate(points))  # a graph: one call
    with torch.no_grad():
        blocks = (network.sdf(points), *network(points), *network.evaluate(points))
    for a, b in zip(whole, blocks):
        assert torch.equal(a.detach(), b)

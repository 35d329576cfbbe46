"""SDF field: bias + residual, NeuS variance, analytic and finite-difference gradients, Eikonal backward."""

import math

import pytest
import torch

from magicclay.field.hashgrid import HashGridConfig
from magicclay.field.sdf import FieldConfig, SDFField, SphereSDF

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

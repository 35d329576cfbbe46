"""Hash grid: custom backward against autograd (float64), double backward, layout invariants."""

import torch
import pytest

from magicclay.field.hashgrid import HashGrid, HashGridConfig, HashGridFunction, _LevelLayout, encode_reference

# Small enough for gradcheck; one dense and three hashed levels so both index paths are covered.
SMALL = HashGridConfig(levels=4, features_per_level=2, log2_table_size=6, base_resolution=3, per_level_scale=2.0)


def _inputs(count=6, seed=0):
    generator = torch.Generator().manual_seed(seed)
    layout = _LevelLayout(SMALL)
    table = torch.randn(layout.total_rows, SMALL.features_per_level, dtype=torch.float64, generator=generator)
    # Keep points off cell faces, where trilinear interpolation is only C0.
    points = torch.rand(count, 3, dtype=torch.float64, generator=generator) * 0.9 + 0.05
    return points.requires_grad_(True), table.requires_grad_(True), layout


def test_small_config_mixes_dense_and_hashed_levels():
    layout = _LevelLayout(SMALL)
    assert 0 < layout.dense_levels < SMALL.levels


def test_custom_forward_matches_reference():
    points, table, layout = _inputs(50)
    torch.testing.assert_close(HashGridFunction.apply(points, table, layout), encode_reference(points, table, layout))


def test_custom_backward_gradcheck():
    points, table, layout = _inputs()
    assert torch.autograd.gradcheck(lambda p, t: HashGridFunction.apply(p, t, layout), (points, table))


def test_custom_double_backward_gradgradcheck():
    points, table, layout = _inputs(4)
    assert torch.autograd.gradgradcheck(lambda p, t: HashGridFunction.apply(p, t, layout), (points, table))


def test_custom_gradients_match_autograd_reference():
    points, table, layout = _inputs(40)
    weights = torch.randn(SMALL.levels, 40, SMALL.features_per_level, dtype=torch.float64)
    custom = torch.autograd.grad((HashGridFunction.apply(points, table, layout) * weights).sum(), (points, table))
    reference = torch.autograd.grad((encode_reference(points, table, layout) * weights).sum(), (points, table))
    for got, expected in zip(custom, reference):
        torch.testing.assert_close(got, expected)


def test_trilinear_reproduces_linear_function_on_dense_level():
    # A table holding a linear function of the vertex coordinates is interpolated exactly.
    config = HashGridConfig(levels=1, features_per_level=1, log2_table_size=12, base_resolution=7)
    grid = HashGrid(config).double()
    resolution = config.resolutions()[0]
    axis = torch.arange(resolution + 1, dtype=torch.float64) / resolution
    z, y, x = torch.meshgrid(axis, axis, axis, indexing="ij")
    with torch.no_grad():
        grid.table.copy_((x + 2 * y - 3 * z).reshape(-1, 1))
    points = torch.rand(100, 3, dtype=torch.float64) * 4 - 2
    unit = (points + 2) / 4
    expected = unit[:, 0] + 2 * unit[:, 1] - 3 * unit[:, 2]
    torch.testing.assert_close(grid(points)[:, 0], expected)


def test_default_config_and_module_shapes():
    grid = HashGrid()
    assert grid.config.levels == 16 and grid.config.log2_table_size == 19
    out = grid(torch.rand(10, 3) * 4 - 2)
    assert out.shape == (10, 32) and out.dtype == torch.float32


def test_points_outside_box_are_clamped_with_zero_gradient():
    grid = HashGrid(SMALL).double()
    outside = torch.tensor([[3.0, 0.1, 0.2]], dtype=torch.float64, requires_grad=True)
    clamped = torch.tensor([[2.0, 0.1, 0.2]], dtype=torch.float64)
    torch.testing.assert_close(grid(outside), grid(clamped))
    (gradient,) = torch.autograd.grad(grid(outside).sum(), outside)
    assert gradient[0, 0] == 0
    grid.use_custom_backward = False
    (expected,) = torch.autograd.grad(grid(outside).sum(), outside)
    torch.testing.assert_close(gradient, expected)
    assert expected[0, 1] != 0


@pytest.mark.cuda
def test_cuda_matches_cpu():
    grid = HashGrid(SMALL)
    points = torch.rand(64, 3) * 4 - 2
    torch.testing.assert_close(grid.cuda()(points.cuda()).cpu(), grid.cpu()(points), rtol=1e-5, atol=1e-6)

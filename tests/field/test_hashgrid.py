"""Hash grid: custom backward against autograd (float64), double backward, layout invariants."""

import shutil

import pytest
import torch

from magicclay.field import native
from magicclay.field.hashgrid import (TORCH_KERNELS, HashGrid, HashGridConfig, HashGridFunction,
                                      HashGridJacobianFunction, _LevelLayout,
                                      encode_reference, select_kernels)

# Small enough for gradcheck; one dense and three hashed levels so both index paths are covered.
SMALL = HashGridConfig(levels=4, features_per_level=2, log2_table_size=6, base_resolution=3, per_level_scale=2.0)


def _inputs(count=6, seed=0):
    generator = torch.Generator().manual_seed(seed)
    layout = _LevelLayout(SMALL)
    table = torch.randn(layout.total_rows, SMALL.features_per_level, dtype=torch.float64, generator=generator)
    # Keep points off cell faces, where trilinear interpolation is only C0.
    points = torch.rand(count, 3, dtype=torch.float64, generator=generator) * 0.9 + 0.05
    return points.requires_grad_(True), table.requires_grad_(True), layout


def _native_kernels():
    if shutil.which("c++") is None:
        pytest.skip("no C++ compiler: the hash grid runs its torch kernels here")
    # With a compiler the build must work: a silent fallback would only show up as slowness.
    return native.cpu_kernels(required=True)


@pytest.fixture(params=["torch", "native"])
def kernels(request):
    return TORCH_KERNELS if request.param == "torch" else _native_kernels()


def test_small_config_mixes_dense_and_hashed_levels():
    layout = _LevelLayout(SMALL)
    assert 0 < layout.dense_levels < SMALL.levels


def test_custom_forward_matches_reference(kernels):
    points, table, layout = _inputs(50)
    torch.testing.assert_close(HashGridFunction.apply(points, table, layout, kernels), encode_reference(points, table, layout))


def test_custom_backward_gradcheck(kernels):
    points, table, layout = _inputs()
    assert torch.autograd.gradcheck(lambda p, t: HashGridFunction.apply(p, t, layout, kernels), (points, table))


def test_custom_double_backward_gradgradcheck(kernels):
    points, table, layout = _inputs(4)
    assert torch.autograd.gradgradcheck(lambda p, t: HashGridFunction.apply(p, t, layout, kernels), (points, table))


def test_custom_gradients_match_autograd_reference(kernels):
    points, table, layout = _inputs(40)
    weights = torch.randn(40, SMALL.levels, SMALL.features_per_level, dtype=torch.float64)
    custom = torch.autograd.grad((HashGridFunction.apply(points, table, layout, kernels) * weights).sum(), (points, table))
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


def test_native_kernels_match_torch_in_float32_on_the_default_grid():
    native_kernels = _native_kernels()
    grid = HashGrid()
    generator = torch.Generator().manual_seed(3)
    with torch.no_grad():
        grid.table.normal_(generator=generator)
    points = torch.rand(500, 3, generator=generator) * 4.4 - 2.2  # some outside the box
    outputs = []
    for kernels in (TORCH_KERNELS, native_kernels):
        unit = grid.to_unit(points).requires_grad_(True)
        features = HashGridFunction.apply(unit, grid.table, grid.layout, kernels)
        (d_points,) = torch.autograd.grad(features.square().sum(), unit, create_graph=True)
        d_table, d_unit = torch.autograd.grad(d_points.square().sum(), (grid.table, unit))
        outputs.append((features, d_points, d_table, d_unit))
    # float32, and the native kernels group the trilinear sums differently: agreement to
    # rounding relative to each tensor's scale (sums that cancel lose their own digits).
    for got, expected in zip(outputs[1], outputs[0]):
        assert (got - expected).abs().max() <= 1e-4 * expected.abs().max()


def test_backend_selection():
    assert select_kernels(torch.device("cpu"), "torch") is TORCH_KERNELS
    if native.cpu_kernels() is not None:
        assert select_kernels(torch.device("cpu")).name == "native"
    with pytest.raises(ValueError, match="backend"):
        HashGrid(SMALL, backend="fortran")
    with pytest.raises(RuntimeError, match="cpu"):
        select_kernels(torch.device("meta"), "native")


def test_jacobian_forward_matches_autograd(kernels):
    points, table, layout = _inputs(30)
    features, jacobian = HashGridJacobianFunction.apply(points.detach(), table, layout, kernels)
    torch.testing.assert_close(features, encode_reference(points, table, layout))
    for level in range(SMALL.levels):
        for feature in range(SMALL.features_per_level):
            (expected,) = torch.autograd.grad(encode_reference(points, table, layout)[:, level, feature].sum(), points)
            torch.testing.assert_close(jacobian[:, :, level, feature], expected)


def test_jacobian_backward_gradcheck(kernels):
    points, table, layout = _inputs(5)
    assert torch.autograd.gradcheck(lambda t: HashGridJacobianFunction.apply(points.detach(), t, layout, kernels), (table,))


def test_world_jacobian_of_module_matches_autograd():
    grid = HashGrid(SMALL).double()
    with torch.no_grad():
        grid.table.normal_()
    points = torch.rand(20, 3, dtype=torch.float64) * 3.6 - 1.8
    features, jacobian = grid.encode_with_jacobian(points)
    query = points.clone().requires_grad_(True)
    reference = grid(query)
    torch.testing.assert_close(features, reference.detach())
    (expected,) = torch.autograd.grad(reference[:, 5].sum(), query)
    torch.testing.assert_close(jacobian[:, :, 5] / grid.unit_extent, expected)


def test_native_results_do_not_depend_on_the_thread_count():
    native_kernels = _native_kernels()
    grid = HashGrid(HashGridConfig(levels=6, log2_table_size=12))
    generator = torch.Generator().manual_seed(11)
    with torch.no_grad():
        grid.table.normal_(generator=generator)
    unit = torch.rand(3000, 3, generator=generator)
    features, jacobian = native_kernels.jacobian_forward(unit, grid.table, grid.layout)
    grad_out, grad_jacobian = torch.randn_like(features), torch.randn_like(jacobian)

    def passes():
        return (native_kernels.forward(unit, grid.table, grid.layout),
                *native_kernels.jacobian_forward(unit, grid.table, grid.layout),
                native_kernels.jacobian_backward(unit, grid.table, grad_out, grad_jacobian, grid.layout),
                native_kernels.backward(unit, grid.table, torch.randn(3000, 6, 2, generator=torch.Generator().manual_seed(1)),
                                        grid.layout, False, True)[1])

    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        serial = passes()
        torch.set_num_threads(2)
        parallel = passes()
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(serial, parallel):
        assert torch.equal(a, b)

"""B-spline basis and KAN layers against scalar reference formulas."""

import math

import pytest
import torch

from lerobot_kanweflow.model.kan import KAN, KANLinear, uniform_b_spline_basis, uniform_extended_grid


def cox_de_boor(i, order, x, knots):
    """Scalar B-spline B_{i,order}(x) by the textbook recursion."""
    if order == 0:
        return 1.0 if knots[i] <= x < knots[i + 1] else 0.0
    left = (x - knots[i]) / (knots[i + order] - knots[i]) * cox_de_boor(i, order - 1, x, knots)
    right = (
        (knots[i + order + 1] - x)
        / (knots[i + order + 1] - knots[i + 1])
        * cox_de_boor(i + 1, order - 1, x, knots)
    )
    return left + right


def test_extended_grid_values():
    grid = uniform_extended_grid(grid_size=5, spline_order=3, grid_range=(-1.0, 1.0))
    expected = torch.tensor([-1.0 + 0.4 * j for j in range(-3, 9)])
    torch.testing.assert_close(grid, expected)


def basis(x, grid_size, order, grid_range=(-1.0, 1.0), axis=-1):
    """The closed-form basis on the same extended uniform grid as `uniform_extended_grid`."""
    step = (grid_range[1] - grid_range[0]) / grid_size
    return uniform_b_spline_basis(x, grid_range[0] - order * step, step, grid_size + order, order, axis=axis)


@pytest.mark.parametrize("order", [0, 1, 2, 3, 4, 5])
def test_basis_matches_scalar_recursion(order):
    knots = [-1.0 + 0.4 * j for j in range(-order, 5 + order + 1)]  # exact in float64
    # Off the knots, where rounding would decide which half-open order-0 piece a point is in.
    x = torch.linspace(-3.0, 3.0, 76, dtype=torch.float64) + 1e-3
    bases = basis(x, 5, order)
    assert bases.shape == (76, 5 + order)
    expected = torch.tensor(
        [[cox_de_boor(i, order, xi, knots) for i in range(5 + order)] for xi in x.tolist()],
        dtype=torch.float64,
    )
    torch.testing.assert_close(bases, expected)


def test_float32_basis_is_accurate_far_outside_and_inside_the_grid():
    knots = [-1.0 + 0.4 * j for j in range(-3, 9)]
    x = torch.cat([torch.linspace(-2.5, 2.5, 301), torch.tensor([-1e4, -30.0, 30.0, 1e4])])
    expected = torch.tensor(
        [[cox_de_boor(i, 3, xi, knots) for i in range(8)] for xi in x.double().tolist()], dtype=torch.float64
    )
    torch.testing.assert_close(basis(x, 5, 3).double(), expected, rtol=0, atol=1e-6)


def test_basis_is_a_partition_of_unity_inside_the_grid():
    x = torch.rand(1000) * 3.5 - 2.0
    torch.testing.assert_close(basis(x, 7, 3, (-2.0, 1.5)).sum(-1), torch.ones(1000))


def test_kan_linear_matches_edge_function_loop():
    torch.manual_seed(0)
    layer = KANLinear(3, 2, grid_size=4, spline_order=2, grid_range=(-1.5, 1.5)).double()
    with torch.no_grad():  # visible spline contribution
        layer.spline_weight.normal_()
    x = torch.randn(6, 3, dtype=torch.float64)
    knots = layer.grid.double().tolist()
    expected = torch.zeros(6, 2, dtype=torch.float64)
    for n in range(6):
        for q in range(2):
            for p in range(3):
                xp = x[n, p].item()
                spline = sum(
                    layer.spline_weight[0, q, p, j].item() * cox_de_boor(j, 2, xp, knots) for j in range(6)
                )
                silu = xp / (1 + math.exp(-xp))
                expected[n, q] += (
                    layer.base_weight[0, q, p].item() * silu + layer.spline_scaler[0, q, p].item() * spline
                )
    torch.testing.assert_close(layer(x), expected)
    assert sum(p.numel() for p in layer.parameters()) == 3 * 2 * (4 + 2 + 2)


def test_grouped_layer_equals_independent_layers():
    torch.manual_seed(0)
    grouped = KANLinear(3, 2, groups=4)
    x = torch.randn(5, 7, 12)
    out = grouped(x)
    assert out.shape == (5, 7, 8)
    for g in range(4):
        single = KANLinear(3, 2)
        with torch.no_grad():
            single.base_weight.copy_(grouped.base_weight[g : g + 1])
            single.spline_weight.copy_(grouped.spline_weight[g : g + 1])
            single.spline_scaler.copy_(grouped.spline_scaler[g : g + 1])
        torch.testing.assert_close(out[..., 2 * g : 2 * g + 2], single(x[..., 3 * g : 3 * g + 3]))


def test_kan_stack_shapes_and_bad_input():
    kan = KAN([4, 6, 2], groups=2)
    assert kan(torch.randn(3, 8)).shape == (3, 4)
    with pytest.raises(ValueError, match="x"):
        kan(torch.randn(3, 5))
    with pytest.raises(ValueError, match="widths"):
        KAN([4])
    with pytest.raises(ValueError, match="grid_range"):
        KANLinear(2, 2, grid_range=(1.0, -1.0))


def test_cached_inference_coefficients_follow_parameter_updates():
    torch.manual_seed(0)
    layer = KANLinear(3, 2)
    x = torch.randn(4, 3)
    with torch.no_grad():
        first = layer(x)
        layer.spline_weight.normal_()  # an optimizer or EMA step, in place
        second = layer(x)
    fresh = KANLinear(3, 2)
    fresh.load_state_dict(layer.state_dict())
    torch.testing.assert_close(second, fresh(x))
    assert not torch.allclose(first, second)


@pytest.mark.parametrize("axis", [0, -2, 1])
def test_basis_axis_only_moves_the_basis_dimension(axis):
    x = torch.randn(4, 3, 6, dtype=torch.float64) * 1.5
    expected = basis(x, 5, 3).movedim(-1, axis)
    torch.testing.assert_close(basis(x, 5, 3, axis=axis), expected)

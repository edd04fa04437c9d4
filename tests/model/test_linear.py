"""The weight-first Linear against nn.Linear's formula x @ W^T + b, values and gradients."""

import pytest
import torch

from lerobot_kanweflow.model.linear import Linear


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("leading", [(1,), (1, 4), (3, 5, 2)])
def test_matches_x_times_w_transposed(bias, leading):
    torch.manual_seed(0)
    layer = Linear(6, 5, bias=bias).double()
    x = torch.randn(*leading, 6, dtype=torch.float64, requires_grad=True)
    expected = x @ layer.weight.T + (layer.bias if bias else 0)
    out = layer(x)
    assert out.shape == (*leading, 5) and out.is_contiguous()
    torch.testing.assert_close(out, expected)
    grads = torch.autograd.grad(out.square().sum(), [x, *layer.parameters()])
    reference = torch.autograd.grad(expected.square().sum(), [x, *layer.parameters()])
    for got, want in zip(grads, reference, strict=True):
        torch.testing.assert_close(got, want)


def test_state_dict_is_nn_linear_compatible():
    plain = torch.nn.Linear(4, 3)
    layer = Linear(4, 3)
    layer.load_state_dict(plain.state_dict())
    x = torch.randn(2, 4)
    torch.testing.assert_close(layer(x), plain(x))

"""bidirectional_wkv against a plain sequential evaluation of paper Eq. 2 (forward + reversed, summed)."""

import pytest
import torch

from lerobot_kanweflow.model import wkv
from lerobot_kanweflow.model.wkv import bidirectional_wkv


def forward_wkv_loop(k, v, w, u):
    """Eq. 2 literally (0-indexed): sum over i < t with weight exp(-(t-1-i) w + k_i), current token exp(u + k_t)."""
    batch, horizon, channels = k.shape
    out = torch.zeros_like(v)
    for b in range(batch):
        for t in range(horizon):
            for c in range(channels):
                numerator = torch.exp(u[c] + k[b, t, c]) * v[b, t, c]
                denominator = torch.exp(u[c] + k[b, t, c])
                for i in range(t):
                    weight = torch.exp(-(t - 1 - i) * w[c] + k[b, i, c])
                    numerator = numerator + weight * v[b, i, c]
                    denominator = denominator + weight
                out[b, t, c] = numerator / denominator
    return out


def bidirectional_wkv_loop(k, v, w, u):
    backward = forward_wkv_loop(k.flip(1), v.flip(1), w, u).flip(1)
    return forward_wkv_loop(k, v, w, u) + backward


def random_inputs(key_scale, horizon=5, channels=3, dtype=torch.float64, seed=0):
    generator = torch.Generator().manual_seed(seed)
    k = (torch.rand(2, horizon, channels, generator=generator, dtype=dtype) * 2 - 1) * key_scale
    v = torch.randn(2, horizon, channels, generator=generator, dtype=dtype)
    w = torch.tensor([0.0, 0.7, 4.0], dtype=dtype)[:channels]
    u = torch.randn(channels, generator=generator, dtype=dtype)
    return k, v, w, u


@pytest.mark.parametrize("key_scale", [1.0, 80.0])
def test_values_and_gradients_match_sequential_loop(key_scale):
    inputs = random_inputs(key_scale)
    projection = torch.randn(2, 5, 3, dtype=torch.float64)
    results = []
    for fn in (bidirectional_wkv, bidirectional_wkv_loop):
        leaves = [x.clone().requires_grad_(True) for x in inputs]
        out = fn(*leaves)
        (out * projection).sum().backward()
        results.append((out.detach(), [leaf.grad for leaf in leaves]))
    (out_parallel, grads_parallel), (out_loop, grads_loop) = results
    assert torch.isfinite(out_parallel).all()
    torch.testing.assert_close(out_parallel, out_loop, rtol=1e-10, atol=1e-10)
    for name, g_parallel, g_loop in zip("kvwu", grads_parallel, grads_loop, strict=True):
        torch.testing.assert_close(g_parallel, g_loop, rtol=1e-8, atol=1e-10, msg=f"gradient of {name}")


def test_gradcheck():
    inputs = [x.requires_grad_(True) for x in random_inputs(3.0, horizon=4)]
    assert torch.autograd.gradcheck(bidirectional_wkv, inputs)


def test_float32_with_huge_keys_stays_finite_and_accurate():
    k, v, w, u = random_inputs(80.0)
    reference = bidirectional_wkv_loop(k, v, w, u)
    out = bidirectional_wkv(k.float(), v.float(), w.float(), u.float())
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), reference, rtol=1e-4, atol=1e-4)


def test_half_precision_inputs_under_autocast_compute_in_float32():
    k, v, w, u = random_inputs(20.0)
    reference = bidirectional_wkv_loop(k, v, w, u)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = bidirectional_wkv(k.bfloat16(), v.bfloat16(), w.float(), u.float())
    assert out.dtype == torch.bfloat16
    # Only the rounding of the inputs and of the result to bfloat16 remains.
    rounded_reference = bidirectional_wkv_loop(k.bfloat16().double(), v.bfloat16().double(), w, u)
    torch.testing.assert_close(out.double(), rounded_reference, rtol=1e-2, atol=1e-2)
    assert (out.double() - reference).abs().max() < 0.2


def test_single_step_is_twice_the_value():
    # T = 1: each scan sees only the current token, so each returns v.
    v = torch.randn(2, 1, 3)
    out = bidirectional_wkv(torch.randn(2, 1, 3), v, torch.rand(3), torch.randn(3))
    torch.testing.assert_close(out, 2 * v)


@pytest.mark.parametrize(
    "field, shapes",
    [
        ("k", [(2, 3), (2, 3), (3,), (3,)]),
        ("v", [(2, 4, 3), (2, 4, 2), (3,), (3,)]),
        ("decay", [(2, 4, 3), (2, 4, 3), (2,), (3,)]),
        ("bonus", [(2, 4, 3), (2, 4, 3), (3,), (1, 3)]),
    ],
)
def test_bad_shapes_name_the_field(field, shapes):
    with pytest.raises(ValueError, match=field):
        bidirectional_wkv(*(torch.zeros(s) for s in shapes))


def test_constants_cached_under_inference_mode_serve_training():
    # lerobot-eval runs under inference_mode; the per-horizon constants it caches must not be
    # inference tensors, or a later training step in the same process could not backpropagate.
    wkv._SCAN_CONSTANTS.clear()  # so that inference mode below builds them
    k, v, w, u = random_inputs(1.0, horizon=7, dtype=torch.float32, seed=3)
    with torch.inference_mode():
        inference = bidirectional_wkv(k, v, w, u)
    for tensor in (k, w, u):  # decay and bonus are parameters in TimeMixing
        tensor.requires_grad_(True)
    out = bidirectional_wkv(k, v, w, u)
    out.sum().backward()
    torch.testing.assert_close(out.detach(), inference)
    torch.testing.assert_close(
        out.detach(), bidirectional_wkv_loop(*(t.detach().double() for t in (k, v, w, u))).float()
    )
    assert all(t.grad is not None and torch.isfinite(t.grad).all() for t in (k, w, u))

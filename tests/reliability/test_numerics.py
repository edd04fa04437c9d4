"""Numerics at the policy level: extreme WKV parameters, bf16 autocast, extreme but valid inputs.

References: the same policy in float64 (precision is the only variable), a float32 WKV evaluation
outside autocast, and closed forms of the min-max (un)normalisation.
"""

import copy

import pytest
import torch
from tiny_policy import (
    ACTION_DIM,
    POINTS,
    STATE,
    fixed_noise,
    make_policy,
    observations,
    stats,
    training_batch,
)

from lerobot.policies.factory import make_pre_post_processors

import lerobot_kanweflow.model.rwkv as rwkv
from lerobot_kanweflow.model.rwkv import TimeMixing


def with_wkv_parameters(policy, decay_log: float, key_scale: float):
    """A copy of `policy` whose every TimeMixing has decay w = exp(decay_log) and keys scaled by `key_scale`."""
    policy = copy.deepcopy(policy)
    with torch.no_grad():
        for module in policy.modules():
            if isinstance(module, TimeMixing):
                module.decay_log.fill_(decay_log)
                module.key.weight.mul_(key_scale)
    return policy


# decay_log 80 -> w = 5.5e34 (near float32's 3.4e38), -80 -> w = 1.8e-35; key scale 1e4 makes |k| ~ 1e3-1e4,
# so exp(k) overflows float32 unless the WKV subtracts the running maximum.
EXTREME_WKV = [(80.0, 1.0), (-80.0, 1.0), (0.0, 1e4), (80.0, 1e4), (-80.0, 1e4)]


@pytest.mark.parametrize("decay_log,key_scale", EXTREME_WKV)
def test_extreme_keys_and_decays_give_float32_actions_equal_to_float64(decay_log, key_scale):
    policy = with_wkv_parameters(make_policy(), decay_log, key_scale)
    obs, noise = observations(), fixed_noise()
    actions = policy.predict_action_chunk(obs, noise=noise)
    reference = (
        copy.deepcopy(policy)
        .double()
        .predict_action_chunk({k: v.double() for k, v in obs.items()}, noise=noise.double())
    )
    # Measured <= 7e-7 on these cases: float32 round-off only. An overflowing exp would give NaN/inf
    # (or, if clamped, errors of order 1), far beyond 1e-5.
    torch.testing.assert_close(actions.double(), reference, rtol=0, atol=1e-5)


@pytest.mark.parametrize("decay_log,key_scale", EXTREME_WKV)
def test_extreme_keys_and_decays_give_finite_loss_and_gradients(decay_log, key_scale):
    policy = with_wkv_parameters(make_policy(), decay_log, key_scale).train()
    torch.manual_seed(0)
    loss, _ = policy.forward(training_batch())
    loss.backward()
    assert torch.isfinite(loss)
    grads = [p.grad for p in policy.model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_decay_that_overflows_float32_still_gives_finite_actions():
    policy = with_wkv_parameters(make_policy(), 89.0, 1.0)
    assert torch.isfinite(policy.predict_action_chunk(observations(), noise=fixed_noise())).all()


@pytest.fixture
def wkv_calls(monkeypatch):
    """Record (k, v, decay, bonus, output) of every WKV call the policy makes."""
    calls = []
    original = rwkv.bidirectional_wkv

    def recording(k, v, decay, bonus):
        out = original(k, v, decay, bonus)
        calls.append(tuple(t.detach() for t in (k, v, decay, bonus, out)))
        return out

    monkeypatch.setattr(rwkv, "bidirectional_wkv", recording)
    return calls, original


def test_bf16_autocast_training_keeps_wkv_in_float32_with_finite_loss_and_grads(wkv_calls):
    calls, wkv_float32 = wkv_calls
    policy = make_policy().train()
    torch.manual_seed(0)
    loss32, _ = policy.forward(training_batch())
    calls.clear()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        torch.manual_seed(0)  # same t and noise draws as the float32 pass
        loss16, _ = policy.forward(training_batch())
    loss16.backward()
    assert torch.isfinite(loss16)
    grads = [p.grad for p in policy.model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    # bf16 keeps 8 mantissa bits (0.4% per rounding), with the WKV in float32 the loss moves by less; 5% leaves room.
    assert abs(loss16.item() - loss32.item()) <= 0.05 * abs(loss32.item())
    # Autocast reached the WKV (bf16 keys), and its output is the float32 computation rounded once to
    # bf16: bit-equal to evaluating it on the same inputs in float32 outside autocast.
    assert calls and any(k.dtype == torch.bfloat16 for k, *_ in calls)
    for k, v, decay, bonus, out in calls:
        assert decay.dtype == torch.float32
        expected = wkv_float32(k.float(), v.float(), decay.float(), bonus.float()).to(out.dtype)
        assert torch.equal(out, expected)


# --- Extreme but valid inputs, through the saved pre/post-processors, as at evaluation time.


def act(dataset_stats, state, cloud):
    """One env step: raw (1, 9) state and (1, 32, 3) cloud -> post-processed (1, 4) action."""
    policy = make_policy()
    pre, post = make_pre_post_processors(policy.config, dataset_stats=dataset_stats)
    noise = fixed_noise(batch=1)
    return post(
        policy.select_action(pre({"observation.state": state, "observation.pointcloud": cloud}), noise=noise)
    )


def assert_in_action_range(action, low=-2.0, high=3.0):
    assert torch.isfinite(action).all()
    # Normalised actions are clipped to [-1, 1], which min-max maps back into [min, max].
    assert (action >= low - 1e-5).all() and (action <= high + 1e-5).all(), action


@pytest.mark.parametrize("value", [-1.0, 1.0])
def test_inputs_at_the_edge_of_the_normalised_range(value):
    state = torch.full((1, STATE), value)  # stats [-1, 1]: normalised exactly to +-1
    cloud = torch.full((1, POINTS, 3), 0.5 * value)  # stats [-0.5, 0.5] per coordinate
    assert_in_action_range(act(stats(), state, cloud))


@pytest.mark.parametrize("scale", [1e6, 1e30])
def test_huge_raw_values_give_finite_actions(scale):
    # Normalised state ~1e6 / 1e30 and cloud ~2e6 / 2e30: far outside training; the policy bounds them.
    g = torch.Generator().manual_seed(0)
    state = (torch.rand(1, STATE, generator=g) * 2 - 1) * scale
    cloud = (torch.rand(1, POINTS, 3, generator=g) * 2 - 1) * scale
    assert_in_action_range(act(stats(), state, cloud))


def test_cloud_whose_points_are_all_identical():
    cloud = torch.tensor([0.1, -0.2, 0.3]).expand(1, POINTS, 3).clone()
    assert_in_action_range(act(stats(), torch.zeros(1, STATE), cloud))


def test_zero_variance_stats_give_finite_actions_and_the_constant_action():
    # Every stat has min == max (a constant state, action and scene): LeRobot substitutes eps for the
    # range, the cloud step clamps it; raw inputs off the constant normalise to ~1e8 and are bounded.
    constant = stats(
        state_low=0.7, state_high=0.7, action_low=0.25, action_high=0.25, cloud_low=0.1, cloud_high=0.1
    )
    g = torch.Generator().manual_seed(0)
    action = act(constant, torch.rand(1, STATE, generator=g), torch.rand(1, POINTS, 3, generator=g))
    # Closed form of min-max unnormalisation with max == min: (a + 1) / 2 * 0 + min = min for any a in [-1, 1].
    torch.testing.assert_close(action, torch.full((1, ACTION_DIM), 0.25), rtol=0, atol=1e-6)

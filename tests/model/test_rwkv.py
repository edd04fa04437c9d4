"""RWKV time mixing, channel mixing and the mixer block (paper Eq. 1-7)."""

import torch

from lerobot_kanweflow.model.rwkv import ChannelMixing, RWKVMixer, TimeMixing, token_shift
from lerobot_kanweflow.model.wkv import bidirectional_wkv


def parameter_count(module):
    return sum(p.numel() for p in module.parameters())


def test_token_shift_is_previous_step_with_zero_start():
    x = torch.randn(2, 5, 3)
    shifted = token_shift(x)
    assert torch.equal(shifted[:, 0], torch.zeros(2, 3))
    assert torch.equal(shifted[:, 1:], x[:, :-1])


def test_time_mixing_matches_the_equations():
    torch.manual_seed(0)
    tm = TimeMixing(6)
    x = torch.randn(2, 4, 6)
    previous = torch.cat([torch.zeros(2, 1, 6), x[:, :-1]], dim=1)

    def mixed(mix):
        return mix * x + (1 - mix) * previous

    k = mixed(tm.mix_k) @ tm.key.weight.T
    v = mixed(tm.mix_v) @ tm.value.weight.T
    r = mixed(tm.mix_r) @ tm.receptance.weight.T
    decay = torch.exp(tm.decay_log)
    assert (decay > 0).all()
    expected = (torch.sigmoid(r) * bidirectional_wkv(k, v, decay, tm.bonus)) @ tm.output.weight.T
    torch.testing.assert_close(tm(x), expected)
    # Projections are C x C without bias (Eq. 1, 4): 4 C^2 plus 5 per-channel vectors.
    assert parameter_count(tm) == 4 * 36 + 5 * 6


def test_time_mixing_sees_past_and_future():
    torch.manual_seed(0)
    tm = TimeMixing(4)
    x = torch.randn(1, 5, 4)
    base = tm(x)
    for step, changed in ((0, slice(1, 5)), (4, slice(0, 4))):
        perturbed = x.clone()
        perturbed[:, step] += 1.0
        assert not torch.allclose(tm(perturbed)[:, changed], base[:, changed])


def test_channel_mixing_matches_equation_and_is_tokenwise():
    torch.manual_seed(0)
    cm = ChannelMixing(5, hidden_ratio=2.0)
    x = torch.randn(2, 3, 5)
    hidden = torch.relu(x @ cm.key.weight.T) ** 2
    expected = torch.sigmoid(x @ cm.receptance.weight.T) * (hidden @ cm.value.weight.T)
    torch.testing.assert_close(cm(x), expected)
    assert parameter_count(cm) == 5 * 10 * 2 + 25
    # No token shift: each step depends on itself only.
    torch.testing.assert_close(cm(x[:, 1:2]), cm(x)[:, 1:2])


def test_paper_default_channel_mixing_is_three_square_matrices():
    assert parameter_count(ChannelMixing(8)) == 3 * 64


def test_mixer_order_is_channel_then_time():
    torch.manual_seed(0)
    mixer = RWKVMixer(6)
    x = torch.randn(2, 4, 6)
    y = x + mixer.channel_mixing(mixer.channel_norm(x))
    expected = y + mixer.time_mixing(mixer.time_norm(y))
    torch.testing.assert_close(mixer(x), expected)


def test_disabled_branches_are_removed():
    torch.manual_seed(0)
    x = torch.randn(2, 4, 6)
    time_only = RWKVMixer(6, use_channel_mixing=False)
    assert time_only.channel_mixing is None and time_only.channel_norm is None
    assert parameter_count(time_only) == parameter_count(time_only.time_mixing) + parameter_count(
        time_only.time_norm
    )
    torch.testing.assert_close(time_only(x), x + time_only.time_mixing(time_only.time_norm(x)))

    channel_only = RWKVMixer(6, use_time_mixing=False)
    assert channel_only.time_mixing is None and channel_only.time_norm is None
    assert parameter_count(channel_only) == parameter_count(channel_only.channel_mixing) + 2 * 6
    torch.testing.assert_close(channel_only(x), x + channel_only.channel_mixing(channel_only.channel_norm(x)))

    neither = RWKVMixer(6, use_time_mixing=False, use_channel_mixing=False)
    assert parameter_count(neither) == 0
    assert torch.equal(neither(x), x)

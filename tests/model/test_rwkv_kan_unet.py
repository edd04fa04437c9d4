"""RWKV-KAN UNet and the DP3 ConditionalUnet1D: shapes, horizon checks, parameter counts, ablations."""

import pytest
import torch

from lerobot_kanweflow.model.conditional_unet1d import ConditionalUnet1D
from lerobot_kanweflow.model.observation_encoder import ObservationEncoder
from lerobot_kanweflow.model.rwkv_kan_unet import RWKVKANUNet
from lerobot_kanweflow.model.unet_inputs import check_horizon

# Meta-World input: 1024-point xyz cloud, 9-d state, 4-d action, n_obs_steps = 2.
ACTION_DIM, STATE_DIM, N_OBS = 4, 9, 2


def metaworld_encoder():
    return ObservationEncoder(state_dim=STATE_DIM, pointcloud_shape=(1024, 3), image_shapes={})


def count(*modules):
    return sum(p.numel() for m in modules for p in m.parameters())


@pytest.fixture(scope="module")
def default_net():
    torch.manual_seed(0)
    return RWKVKANUNet(action_dim=ACTION_DIM, global_cond_dim=N_OBS * metaworld_encoder().feature_dim)


def test_metaworld_condition_is_256():
    assert N_OBS * metaworld_encoder().feature_dim == 256


# Measured parameter counts of the default networks with the Meta-World input. The count is deterministic,
# so the test is exact: any changed layer (one LayerNorm at the smallest width is 512 parameters, one
# RWKV-KAN block there about a million) fails it. Update the number only with a deliberate architecture change.
KANWEFLOW_PARAMETERS = 33_742_052  # paper (Table III): 33.6M
DP3_UNET_PARAMETERS = 255_138_308  # DP3 paper / Table III: 255.1M


def test_default_policy_has_the_papers_size(default_net):
    total = count(metaworld_encoder(), default_net)
    print(f"\nKAN-We-Flow policy parameters (Meta-World input): {total / 1e6:.2f}M (paper: 33.6M)")
    assert total == KANWEFLOW_PARAMETERS
    assert abs(total - 33.6e6) / 33.6e6 < 0.005  # the paper's figure, to its 3 significant digits


@pytest.mark.parametrize("horizon", [4, 8, 16])
def test_rwkv_kan_unet_shapes(default_net, horizon):
    out = default_net(torch.randn(2, horizon, ACTION_DIM), torch.rand(2), torch.randn(2, 256))
    assert out.shape == (2, horizon, ACTION_DIM)
    assert torch.isfinite(out).all()


def test_rwkv_kan_unet_mixes_the_whole_chunk(default_net):
    sample = torch.randn(1, 8, ACTION_DIM)
    cond = torch.randn(1, 256)
    base = default_net(sample, torch.tensor([0.3]), cond)
    perturbed = sample.clone()
    perturbed[:, -1] += 1.0
    assert not torch.allclose(default_net(perturbed, torch.tensor([0.3]), cond)[:, 0], base[:, 0])
    assert not torch.allclose(default_net(sample, torch.tensor([0.7]), cond), base)


@pytest.mark.parametrize("horizon", [1, 2, 3, 5, 6, 10])
def test_bad_horizons_are_rejected(default_net, horizon):
    with pytest.raises(ValueError, match=rf"horizon.*got {horizon}\b"):
        default_net(torch.randn(1, horizon, ACTION_DIM), torch.rand(1), torch.randn(1, 256))
    with pytest.raises(ValueError, match="horizon"):
        check_horizon(horizon, 3)


def test_check_horizon_accepts_multiples():
    for horizon in (4, 8, 12, 16):
        check_horizon(horizon, 3)
    check_horizon(3, 1)


def test_bad_inputs_name_the_argument(default_net):
    with pytest.raises(ValueError, match="sample"):
        default_net(torch.randn(1, 4, 3), torch.rand(1), torch.randn(1, 256))
    with pytest.raises(ValueError, match="timestep"):
        default_net(torch.randn(1, 4, 4), torch.rand(2), torch.randn(1, 256))
    with pytest.raises(ValueError, match="global_cond"):
        default_net(torch.randn(1, 4, 4), torch.rand(1), torch.randn(1, 255))
    with pytest.raises(ValueError, match="mixer"):
        RWKVKANUNet(4, 8, down_dims=(16, 32, 64), mixer="mamba")


ABLATIONS = {
    "no_time_mixing": {"use_time_mixing": False},
    "no_channel_mixing": {"use_channel_mixing": False},
    "no_group_kan": {"calibration": "none"},
    "conv_mixer": {"mixer": "conv"},
    "attention_mixer": {"mixer": "attention"},
    "plain_kan": {"calibration": "kan"},
    "mlp_calibration": {"calibration": "mlp"},
}


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_ablation_builds_and_trains(name):
    torch.manual_seed(0)
    net = RWKVKANUNet(action_dim=ACTION_DIM, global_cond_dim=256, **ABLATIONS[name])
    print(f"\n{name}: {count(metaworld_encoder(), net) / 1e6:.2f}M parameters with the encoders")
    sample = torch.randn(2, 4, ACTION_DIM, requires_grad=True)
    out = net(sample, torch.rand(2), torch.randn(2, 256))
    assert out.shape == (2, 4, ACTION_DIM)
    out.square().mean().backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


def test_switches_remove_parameters():
    full = count(RWKVKANUNet(4, 8, down_dims=(16, 32, 64)))
    no_time = count(RWKVKANUNet(4, 8, down_dims=(16, 32, 64), use_time_mixing=False))
    no_channel = count(RWKVKANUNet(4, 8, down_dims=(16, 32, 64), use_channel_mixing=False))
    # One time mixing costs 4 C^2 + 5 C plus its LayerNorm 2 C; two blocks per stage, encoder + decoder.
    blocks_at = {16: 4, 32: 4, 64: 2}
    assert full - no_time == sum(n * (4 * c * c + 7 * c) for c, n in blocks_at.items())
    assert full - no_channel == sum(n * (3 * c * c + 2 * c) for c, n in blocks_at.items())


@pytest.fixture(scope="module")
def dp3_unet():
    torch.manual_seed(0)
    return ConditionalUnet1D(action_dim=ACTION_DIM, global_cond_dim=256)


def test_dp3_unet_has_255m_parameters(dp3_unet):
    total = count(metaworld_encoder(), dp3_unet)
    print(f"\nDP3 ConditionalUnet1D policy parameters: {total / 1e6:.2f}M (DP3 paper: 255.1M)")
    assert total == DP3_UNET_PARAMETERS
    assert round(total / 1e6, 1) == 255.1


@pytest.mark.parametrize("horizon", [4, 8, 16])
def test_dp3_unet_shapes(dp3_unet, horizon):
    with torch.no_grad():
        out = dp3_unet(torch.randn(2, horizon, ACTION_DIM), torch.rand(2), torch.randn(2, 256))
    assert out.shape == (2, horizon, ACTION_DIM)


@pytest.mark.parametrize("horizon", [3, 6])
def test_dp3_unet_rejects_bad_horizons(dp3_unet, horizon):
    with pytest.raises(ValueError, match="horizon"):
        dp3_unet(torch.randn(1, horizon, ACTION_DIM), torch.rand(1), torch.randn(1, 256))

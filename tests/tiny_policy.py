"""A tiny KAN-We-Flow policy with hand-set features (state 9, cloud (32, 3) unless told, action 4), built without a
dataset."""

import torch

from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy

POINTS, STATE, ACTION_DIM = 32, 9, 4
# A small network so plugin tests run in seconds; the paper's widths are tested in tests/model.
TINY_POLICY_KWARGS = {
    "down_dims": (32, 64, 128),
    "blocks_per_stage": 1,
    "time_embed_dim": 32,
    "pointcloud_hidden_dims": (16, 32, 64),
    "pointcloud_feature_dim": 32,
    "state_hidden_dims": (32, 32),
    "kan_grid_size": 3,
    "device": "cpu",
}


def make_config(points: int = POINTS, **overrides) -> KANWeFlowConfig:
    config = KANWeFlowConfig(**{**TINY_POLICY_KWARGS, **overrides})
    config.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, (points, 3)),
    }
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    return config


def make_policy(seed: int = 0, points: int = POINTS, **overrides) -> KANWeFlowPolicy:
    torch.manual_seed(seed)
    return KANWeFlowPolicy(make_config(points, **overrides)).eval()


def observations(
    batch: int = 2, n_obs: int = 2, seed: int = 0, dtype=torch.float32
) -> dict[str, torch.Tensor]:
    """Normalised observations in [-1, 1]: state (B, n_obs, 9), cloud (B, n_obs, 32, 3)."""
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": (torch.rand(batch, n_obs, STATE, generator=g) * 2 - 1).to(dtype),
        "observation.pointcloud": (torch.rand(batch, n_obs, POINTS, 3, generator=g) * 2 - 1).to(dtype),
    }


def training_batch(
    batch: int = 4, horizon: int = 4, seed: int = 0, dtype=torch.float32
) -> dict[str, torch.Tensor]:
    data = observations(batch, 2, seed, dtype)
    g = torch.Generator().manual_seed(seed + 1)
    data["action"] = (torch.rand(batch, horizon, ACTION_DIM, generator=g) * 2 - 1).to(dtype)
    data["action_is_pad"] = torch.zeros(batch, horizon, dtype=torch.bool)
    return data


def fixed_noise(batch: int = 2, horizon: int = 4, seed: int = 1, dtype=torch.float32) -> torch.Tensor:
    return torch.randn(batch, horizon, ACTION_DIM, generator=torch.Generator().manual_seed(seed)).to(dtype)


def stats(state_low=-1.0, state_high=1.0, action_low=-2.0, action_high=3.0, cloud_low=-0.5, cloud_high=0.5):
    """Dataset stats as LeRobot computes them (per point slot for the cloud)."""

    def minmax(shape, low, high):
        return {
            "min": torch.full(shape, low),
            "max": torch.full(shape, high),
            "mean": torch.full(shape, (low + high) / 2),
            "std": torch.full(shape, (high - low) / 4),
        }

    return {
        "observation.state": minmax((STATE,), state_low, state_high),
        "observation.pointcloud": minmax((POINTS, 3), cloud_low, cloud_high),
        "action": minmax((ACTION_DIM,), action_low, action_high),
    }


def save_checkpoint(directory, seed: int = 0, **overrides) -> KANWeFlowPolicy:
    """A tiny policy and its processors (normalised by `stats()`) saved as a pretrained_model directory."""
    from lerobot_kanweflow.processor_kanweflow import make_kanweflow_pre_post_processors

    policy = make_policy(seed, **overrides)
    for artefact in (policy, *make_kanweflow_pre_post_processors(policy.config, stats())):
        artefact.save_pretrained(directory)
    return policy

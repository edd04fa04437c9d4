"""Regenerate the backward-compatibility checkpoint `tests/artifacts/kanweflow_tiny/`.

    .venv/bin/python tests/artifacts/make_compat_checkpoint.py

Only run this together with a migration note in `tests/artifacts/README.md` (see the rule there):
the point of the artifact is that it was written by an *older* version of the code.

Writes, deterministically from fixed seeds:
  - `config.json`, `model.safetensors` (online model and EMA target, made to differ; the code since
    2026-12-15 writes the online model only, so a regenerated artifact has no target: see the README),
  - `policy_preprocessor*.json/.safetensors`, `policy_postprocessor*` (min-max stats, per-coordinate cloud stats),
  - `fixtures.safetensors`: a raw env observation `observation.state` (B, 9) and `observation.pointcloud`
    (B, N, 3), the flow's starting `noise` (B, horizon, A), and `expected_actions` (n_action_steps, B, A):
    what `select_action` returned, post-processed, on n_action_steps consecutive calls with that observation.
"""

from pathlib import Path

import torch
from safetensors.torch import save_file

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors

from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy

OUT = Path(__file__).resolve().parent / "kanweflow_tiny"
STATE, POINTS, ACTION_DIM, BATCH = 9, 16, 4, 2
# Narrow enough for a ~100 KB checkpoint; every module kind of the default architecture is present.
CONFIG_KWARGS = dict(
    down_dims=(8, 16, 16),
    blocks_per_stage=1,
    time_embed_dim=8,
    pointcloud_hidden_dims=(8, 8, 8),
    pointcloud_feature_dim=8,
    state_hidden_dims=(8, 8),
    kan_grid_size=3,
    channel_affinity_reduction=2,
    device="cpu",
)


def dataset_stats() -> dict[str, dict[str, torch.Tensor]]:
    """Stats as LeRobot computes them: per dimension for state/action, per point slot for the cloud."""
    g = torch.Generator().manual_seed(1)
    state_min = -1 - torch.rand(STATE, generator=g)
    action_min = -1 - torch.rand(ACTION_DIM, generator=g)
    cloud_min = -0.5 - torch.rand(POINTS, 3, generator=g)
    return {
        "observation.state": {"min": state_min, "max": state_min + 2 + torch.rand(STATE, generator=g)},
        "action": {"min": action_min, "max": action_min + 2 + torch.rand(ACTION_DIM, generator=g)},
        "observation.pointcloud": {"min": cloud_min, "max": cloud_min + 1 + torch.rand(POINTS, 3, generator=g)},
    }


def build_policy() -> KANWeFlowPolicy:
    config = KANWeFlowConfig(**CONFIG_KWARGS)
    config.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, (POINTS, 3)),
    }
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    torch.manual_seed(0)
    policy = KANWeFlowPolicy(config)
    # Stand-in for training: move the online weights, then one EMA step, so online != target != init.
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    policy.update()
    return policy.eval()


def main() -> None:
    policy = build_policy()
    pre, post = make_pre_post_processors(policy.config, dataset_stats=dataset_stats())
    OUT.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(OUT)
    pre.save_pretrained(OUT)
    post.save_pretrained(OUT)

    g = torch.Generator().manual_seed(2)
    observation = {
        "observation.state": torch.rand(BATCH, STATE, generator=g) * 2 - 1,
        "observation.pointcloud": torch.rand(BATCH, POINTS, 3, generator=g) - 0.5,
    }
    noise = torch.randn(BATCH, policy.config.horizon, ACTION_DIM, generator=g)
    policy.reset()
    actions = [post(policy.select_action(pre(dict(observation)), noise=noise)) for _ in range(policy.config.n_action_steps)]
    save_file(
        {**observation, "noise": noise, "expected_actions": torch.stack(actions)},
        str(OUT / "fixtures.safetensors"),
    )
    size = sum(p.stat().st_size for p in OUT.iterdir())
    print(f"wrote {OUT} ({size / 1024:.0f} KB)")


if __name__ == "__main__":
    main()

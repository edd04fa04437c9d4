"""A saved KAN-We-Flow policy with the processors `lerobot-train` saved beside it."""

from __future__ import annotations

from pathlib import Path


def load_saved_policy(checkpoint: Path):
    """(policy in eval mode, preprocessor, postprocessor) from a pretrained_model directory, as
    `lerobot-eval` loads them."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_kanweflow import KANWeFlowPolicy

    policy = KANWeFlowPolicy.from_pretrained(checkpoint).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    return policy, pre, post


def observation_batch(observation: dict, preprocessor, env_preprocessor=None) -> dict:
    """The policy's input (a batch of one) for one env observation, as `lerobot-eval` builds it from
    a vector env of one: `preprocess_observation`, the env's processors, then the policy's."""
    from lerobot.envs.utils import preprocess_observation

    batch = preprocess_observation({key: value[None] for key, value in observation.items()})
    if env_preprocessor is not None:
        batch = env_preprocessor(batch)
    return preprocessor(batch)

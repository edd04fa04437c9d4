"""The depth map of the point-cloud envs reaches a policy in `lerobot-eval` exactly as a LeRobot depth
camera's frame reaches it in `lerobot-rollout` (key, dtype, layout, values)."""

import numpy as np
import pytest
import torch

from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.utils import NEW_ROLLOUT_OPTION, env_to_policy_features, preprocess_observation
from lerobot.policies.utils import prepare_observation_for_inference
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.scripts.lerobot_eval import rollout

import lerobot_kanweflow  # noqa: F401  (registers the env types)
from lerobot_kanweflow.envs.configs import AdroitPointCloudEnvConfig, MetaworldPointCloudEnvConfig

DEPTH, RGB = "observation.images.corner2_depth", "observation.images.corner2"
SIZE = 40
SMALL = {"task": "reach-v3", "num_points": 32, "image_size": SIZE, "include_depth": True}


def robot_frame(obs, env_index: int) -> dict[str, torch.Tensor]:
    """What `lerobot-rollout` gives a policy for a robot whose `corner2` camera returned this frame."""
    raw = {
        DEPTH: obs["images.corner2_depth"][env_index].copy(),  # (H, W, 1) uint16 mm, like a robot
        RGB: obs["pixels"]["corner2"][env_index].copy(),  # (H, W, 3) uint8
    }
    return prepare_observation_for_inference(raw, torch.device("cpu"))


class _RecordingPolicy(torch.nn.Module):
    """Acts with zeros and keeps the depth and image batches it was given."""

    def __init__(self):
        super().__init__()
        self.batches = []

    def reset(self):
        pass

    def select_action(self, batch):
        self.batches.append({key: batch[key].clone() for key in (DEPTH, RGB)})
        return torch.zeros(batch[DEPTH].shape[0], 4)


def _identity_policy_processors():
    post = PolicyProcessorPipeline(
        steps=[], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
    )
    return PolicyProcessorPipeline(steps=[]), post


def test_lerobot_eval_hands_the_policy_the_deployment_depth_tensor():
    cfg = MetaworldPointCloudEnvConfig(include_pixels=True, episode_length=2, **SMALL)
    features = env_to_policy_features(cfg)
    assert features[DEPTH].shape == (1, SIZE, SIZE) and features[DEPTH].type.name == "VISUAL"
    assert features[RGB].shape == (3, SIZE, SIZE) and "observation.image" not in features

    vec = make_env(cfg, n_envs=2)["reach-v3"][0]
    env_pre, env_post = cfg.get_env_processors()
    policy = _RecordingPolicy()
    try:
        obs, _ = vec.reset(seed=[0, 1], options={NEW_ROLLOUT_OPTION: True})
        # LeRobot's eval loop: preprocess_observation -> env preprocessor -> policy preprocessor -> policy.
        rollout(vec, policy, env_pre, env_post, *_identity_policy_processors(), seeds=[0, 1])
    finally:
        vec.close()
    first = policy.batches[0]
    assert first[DEPTH].dtype == torch.uint16 and first[DEPTH].shape == (2, 1, SIZE, SIZE)
    for env_index in range(2):
        deployed = robot_frame(obs, env_index)
        assert deployed[DEPTH].dtype == torch.uint16 and deployed[DEPTH].shape == (1, 1, SIZE, SIZE)
        assert torch.equal(first[DEPTH][env_index : env_index + 1], deployed[DEPTH])
        assert torch.equal(first[RGB][env_index : env_index + 1], deployed[RGB])
    # Metric millimetres of Meta-World's workspace, not a normalised image.
    depth_mm = first[DEPTH].int()  # torch has few uint16 kernels (no min/max): a step must cast first
    assert depth_mm.min() > 500 and depth_mm.max() < 4000


def test_depth_map_is_the_render_in_mm_aligned_with_the_image():
    cfg = MetaworldPointCloudEnvConfig(include_pixels=True, **SMALL)
    env = cfg.make_task_env("reach-v3")
    try:
        obs, _ = env.reset(seed=0)
        data = env.sawyer_env.data
        env._camera.flipped = False  # MuJoCo's own render
        depth_m = env._camera.render_depth(data).astype(np.float64)
        rgb = env._camera.render_rgb(data)
    finally:
        env.close()
    depth = obs["images.corner2_depth"]
    assert depth.dtype == np.uint16 and depth.shape == (SIZE, SIZE, 1)
    # LeRobot shows corner2 upside down -> flipped on both axes; the depth map is flipped the same way.
    np.testing.assert_array_equal(obs["pixels"]["corner2"], rgb[::-1, ::-1])
    np.testing.assert_array_equal(depth[..., 0], np.round(depth_m[::-1, ::-1] * 1000).astype(np.uint16))


def test_layout_options():
    depth_only = MetaworldPointCloudEnvConfig(include_pointcloud=False, **SMALL)
    assert set(env_to_policy_features(depth_only)) == {"action", "observation.state", DEPTH}
    env = depth_only.make_task_env("reach-v3")
    try:
        obs, _ = env.reset(seed=0)
        assert set(obs) == {"agent_pos", "images.corner2_depth"}
        assert env.observation_space["images.corner2_depth"].contains(obs["images.corner2_depth"])
    finally:
        env.close()
    # Without depth the image keeps LeRobot's Meta-World key.
    assert "observation.image" in env_to_policy_features(MetaworldPointCloudEnvConfig(include_pixels=True))
    adroit = make_env_config("adroit_pointcloud", task="pen", include_depth=True, include_pixels=True)
    assert env_to_policy_features(adroit)["observation.images.fixed_depth"].shape == (1, 84, 84)
    assert adroit.depth_keys == ["observation.images.fixed_depth"]
    with pytest.raises(ValueError, match="env.include_pointcloud"):
        AdroitPointCloudEnvConfig(include_pointcloud=False)
    # Without depth, eval gets no depth step.
    assert len(MetaworldPointCloudEnvConfig().get_env_processors()[0].steps) == 0


def test_depth_step_refuses_a_channel_first_batch():
    env_pre, _ = MetaworldPointCloudEnvConfig(**SMALL).get_env_processors()
    batch = preprocess_observation({"images.corner2_depth": np.zeros((2, 1, SIZE, SIZE), np.uint16)})
    with pytest.raises(ValueError, match="corner2_depth"):
        env_pre({**batch, "task": ["", ""]})

"""metaworld_pointcloud through LeRobot's env factory, vector envs and observation preprocessing."""

import numpy as np
import pytest
import torch

from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS
from lerobot.envs.utils import NEW_ROLLOUT_OPTION, env_to_policy_features, preprocess_observation
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.scripts.lerobot_eval import rollout

import lerobot_kanweflow  # noqa: F401  (registers the env types)
from lerobot_kanweflow.envs.configs import MetaworldPointCloudEnvConfig
from lerobot_kanweflow.envs.dataset_frames import dataset_features
from lerobot_kanweflow.envs.metaworld_pointcloud import (
    MetaworldPointCloudEnv,
    metaworld_agent_pos,
    resolve_metaworld_tasks,
)

SMALL = {"num_points": 128, "image_size": 64}


class _ExpertPolicy(torch.nn.Module):
    """Stands in for a trained policy: acts with Meta-World's scripted experts on each sub-env."""

    def __init__(self, cfg, vec):
        super().__init__()
        self.envs = [e.unwrapped for e in vec.envs]
        self.experts = [cfg.make_expert(e.task) for e in self.envs]

    def reset(self):
        pass

    def select_action(self, batch):
        assert batch["observation.pointcloud"].shape[1:] == (128, 3)
        actions = [np.clip(x(e), -1, 1) for x, e in zip(self.experts, self.envs, strict=True)]
        return torch.from_numpy(np.stack(actions).astype(np.float32))


def _identity_processors():
    env_pre, env_post = PolicyProcessorPipeline(steps=[]), PolicyProcessorPipeline(steps=[])
    pre = PolicyProcessorPipeline(steps=[])
    post = PolicyProcessorPipeline(
        steps=[], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
    )
    return env_pre, env_post, pre, post


def test_registered_and_policy_features():
    cfg = make_env_config("metaworld_pointcloud", task="reach-v3")
    assert isinstance(cfg, MetaworldPointCloudEnvConfig)
    features = env_to_policy_features(cfg)
    assert features["observation.pointcloud"].shape == (1024, 3)
    assert features["observation.state"].shape == (9,)
    assert features["action"].shape == (4,)
    rgb = env_to_policy_features(MetaworldPointCloudEnvConfig(use_rgb=True, include_pixels=True))
    assert rgb["observation.pointcloud"].shape == (1024, 6)
    assert rgb["observation.image"].shape == (3, 128, 128)


def test_task_resolution_matches_lerobot_groups():
    assert resolve_metaworld_tasks("reach-v3") == ["reach-v3"]
    assert resolve_metaworld_tasks("easy") == DIFFICULTY_TO_TASKS["easy"]
    assert resolve_metaworld_tasks("reach-v3, push-v3,reach-v3") == ["reach-v3", "push-v3"]
    cfg = MetaworldPointCloudEnvConfig(task="hard,reach-v3")
    assert list(cfg.tasks_by_group()) == ["hard", "reach-v3"]
    with pytest.raises(ValueError, match="env.task"):
        resolve_metaworld_tasks("reach-v9")


def test_bad_config_values_name_the_field():
    with pytest.raises(ValueError, match="env.num_points"):
        MetaworldPointCloudEnvConfig(num_points=0)
    with pytest.raises(ValueError, match="env.crop_min"):
        MetaworldPointCloudEnvConfig(crop_min=[0, 0, 1], crop_max=[1, 1, 0])


def test_sync_vector_env_rollout_with_expert_reports_success():
    cfg = MetaworldPointCloudEnvConfig(task="reach-v3", include_pixels=True, episode_length=120, **SMALL)
    envs = make_env(cfg, n_envs=2)
    vec = envs["reach-v3"][0]
    try:
        obs, _ = vec.reset(seed=[0, 1], options={NEW_ROLLOUT_OPTION: True})
        assert obs["pointcloud"].shape == (2, 128, 3) and obs["pointcloud"].dtype == np.float32
        assert obs["agent_pos"].shape == (2, 9) and obs["pixels"].shape == (2, 64, 64, 3)
        batch = preprocess_observation(obs)
        assert batch["observation.pointcloud"].shape == (2, 128, 3)
        assert batch["observation.state"].shape == (2, 9)
        assert batch["observation.image"].shape == (2, 3, 64, 64)
        assert list(vec.call("task_description")) == ["Reach a goal position"] * 2
        assert vec.call("_max_episode_steps")[0] == 120

        # LeRobot's own eval loop, driven by a "policy" that queries the scripted experts.
        result = rollout(vec, _ExpertPolicy(cfg, vec), *_identity_processors(), seeds=[0, 1])
        assert result["success"].any(dim=1).all()  # how lerobot-eval scores an episode
        assert result["done"][:, -1].all() and result["action"].shape[1] < 120  # ended on success
    finally:
        vec.close()


def test_same_seed_same_cloud_and_agent_pos_is_dp3_state():
    env = MetaworldPointCloudEnv("reach-v3", **SMALL)
    try:
        first, _ = env.reset(seed=7)
        other, _ = env.reset(seed=8)
        again, _ = env.reset(seed=7)
        np.testing.assert_array_equal(first["pointcloud"], again["pointcloud"])
        assert not np.array_equal(first["pointcloud"], other["pointcloud"])
        sawyer = env.sawyer_env
        np.testing.assert_allclose(again["agent_pos"][:3], sawyer.data.body("hand").xpos, rtol=1e-6)
        np.testing.assert_allclose(
            again["agent_pos"][3:6], sawyer.data.site("rightEndEffector").xpos, rtol=1e-6
        )
        np.testing.assert_array_equal(metaworld_agent_pos(sawyer), again["agent_pos"])
        # Cloud inside the workspace box (or zero padding).
        cloud = again["pointcloud"]
        tol = 1e-6  # float32 rounding of points cropped in float64
        lo, hi = np.array(env.cloud_spec.box_min) - tol, np.array(env.cloud_spec.box_max) + tol
        inside = np.all((cloud > lo) & (cloud < hi), axis=1)
        assert np.all(inside | np.all(cloud == 0, axis=1))
        with pytest.raises(ValueError, match="action"):
            env.step(np.zeros(3))
    finally:
        env.close()


def test_object_position_in_the_state_is_the_objects_body_position():
    cfg = MetaworldPointCloudEnvConfig(task="sweep-into-v3", include_object_position=True, **SMALL)
    assert env_to_policy_features(cfg)["observation.state"].shape == (12,)
    assert dataset_features(cfg, video=False)["observation.state"]["shape"] == (12,)
    env = cfg.make_task_env("sweep-into-v3")
    plain = MetaworldPointCloudEnv("sweep-into-v3", **SMALL)
    try:
        for seed in (3, 4):
            obs, _ = env.reset(seed=seed)
            reference, _ = plain.reset(seed=seed)
            for _ in range(seed):  # also after steps that move the hand (and perhaps the puck)
                obs, *_ = env.step(np.array([0.0, 1.0, -1.0, 1.0]))
                reference, *_ = plain.step(np.array([0.0, 1.0, -1.0, 1.0]))
            assert obs["agent_pos"].shape == (12,) and reference["agent_pos"].shape == (9,)
            np.testing.assert_array_equal(obs["agent_pos"][:9], reference["agent_pos"])
            # The puck's body in MuJoCo's own state, not Meta-World's observation vector.
            np.testing.assert_allclose(obs["agent_pos"][9:], env.sawyer_env.data.body("obj").xpos, rtol=1e-6)
    finally:
        env.close()
        plain.close()


@pytest.mark.parametrize(
    ("include_object_position", "agent_pos_dim", "expected"),
    [(False, 9, 9), (True, 9, 12), (True, 12, 12), (False, 12, None), (True, 7, None), (False, 10, None)],
)
def test_state_size_follows_the_object_position_switch(include_object_position, agent_pos_dim, expected):
    kwargs = {
        "task": "sweep-into-v3",
        "include_object_position": include_object_position,
        "agent_pos_dim": agent_pos_dim,
    }
    if expected is None:
        with pytest.raises(ValueError, match="env.agent_pos_dim"):
            MetaworldPointCloudEnvConfig(**kwargs)
    else:
        assert MetaworldPointCloudEnvConfig(**kwargs).agent_pos_dim == expected


@pytest.mark.slow  # ~40 s: forkserver workers import LeRobot and Meta-World
def test_async_vector_env_steps():
    cfg = MetaworldPointCloudEnvConfig(task="reach-v3", **SMALL)
    vec = make_env(cfg, n_envs=2, use_async_envs=True)["reach-v3"][0]
    try:
        obs, _ = vec.reset(seed=[0, 1], options={NEW_ROLLOUT_OPTION: True})
        assert obs["pointcloud"].shape == (2, 128, 3)
        obs, reward, terminated, truncated, info = vec.step(np.zeros((2, 4), dtype=np.float32))
        assert obs["agent_pos"].shape == (2, 9) and reward.shape == (2,)
        assert not info["is_success"].any()
    finally:
        vec.close()

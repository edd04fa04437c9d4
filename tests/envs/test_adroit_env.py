"""adroit_pointcloud: registration, features, vector env, DP3's hand state and success rule."""

import numpy as np
import pytest

from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.utils import NEW_ROLLOUT_OPTION, env_to_policy_features, preprocess_observation

import lerobot_kanweflow  # noqa: F401  (registers the env types)
from lerobot_kanweflow.envs.adroit_pointcloud import AdroitPointCloudEnv, resolve_adroit_task
from lerobot_kanweflow.envs.configs import AdroitPointCloudEnvConfig

SMALL = {"num_points": 64, "image_size": 48}

# DP3's hand slices of qpos (3D-Diffusion-Policy rrl_multicam.py `get_obs`).
DP3_HAND_SLICES = {
    "door": slice(4, -2),
    "hammer": slice(2, -7),
    "pen": slice(None, -6),
    "relocate": slice(6, -6),
}


@pytest.mark.parametrize("task,action_dim", [("door", 28), ("hammer", 26), ("pen", 24), ("relocate", 30)])
def test_features_and_dp3_hand_state(task, action_dim):
    cfg = make_env_config("adroit_pointcloud", task=task)
    features = env_to_policy_features(cfg)
    assert features["observation.pointcloud"].shape == (512, 3)
    assert features["observation.state"].shape == (24,)
    assert features["action"].shape == (action_dim,)
    env = AdroitPointCloudEnv(task, **SMALL)
    try:
        obs, _ = env.reset(seed=0)
        obs, *_ = env.step(env.action_space.sample())
        qpos = env.adroit_env.data.qpos
        np.testing.assert_array_equal(obs["agent_pos"], qpos[DP3_HAND_SLICES[task]].astype(np.float32))
        assert obs["pointcloud"].shape == (64, 3) and env._max_episode_steps == 200
    finally:
        env.close()


def test_task_names_and_errors():
    assert resolve_adroit_task("AdroitHandPen-v1") == "pen"
    with pytest.raises(ValueError, match="env.task"):
        resolve_adroit_task("kettle")
    with pytest.raises(ValueError, match="action size"):
        AdroitPointCloudEnvConfig(task="door,pen")
    # The action size follows the task: unset or the task's own is accepted, another names the field.
    assert AdroitPointCloudEnvConfig(task="pen").action_dim == 24
    assert AdroitPointCloudEnvConfig(task="pen", action_dim=24).action_dim == 24
    with pytest.raises(ValueError, match="env.action_dim"):
        AdroitPointCloudEnvConfig(task="pen", action_dim=28)


def test_success_is_the_goal_state_at_the_last_step():
    env = AdroitPointCloudEnv("door", episode_length=3, **SMALL)
    try:
        env.reset(seed=0)
        state = env.adroit_env.get_env_state()
        state["qpos"][-2] = 1.5  # door hinge open past gymnasium-robotics' 1.35 rad success threshold
        env.adroit_env.set_env_state(state)
        zero = np.zeros(28, dtype=np.float32)
        infos = [env.step(zero)[-1] for _ in range(3)]
        assert [i["goal_achieved"] for i in infos] == [True, True, True]
        assert [i["is_success"] for i in infos] == [False, False, True]
    finally:
        env.close()


def test_sync_vector_env_and_preprocessing():
    cfg = AdroitPointCloudEnvConfig(task="pen", include_pixels=True, use_rgb=True, **SMALL)
    vec = make_env(cfg, n_envs=2)["pen"][0]
    try:
        obs, _ = vec.reset(seed=[0, 1], options={NEW_ROLLOUT_OPTION: True})
        batch = preprocess_observation(obs)
        assert batch["observation.pointcloud"].shape == (2, 64, 6)
        assert batch["observation.state"].shape == (2, 24)
        assert batch["observation.image"].shape == (2, 3, 48, 48)
        obs, reward, terminated, truncated, info = vec.step(np.zeros((2, 24), dtype=np.float32))
        assert not terminated.any() and not info["is_success"].any()
        rgb = obs["pointcloud"][..., 3:]
        assert rgb.min() >= 0 and rgb.max() <= 1
    finally:
        vec.close()

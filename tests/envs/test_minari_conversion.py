"""Minari -> point-cloud LeRobotDataset on a tiny Adroit door dataset the test records itself
(random actions, env state stored in infos the way Minari's D4RL Adroit datasets store it)."""

import json

import gymnasium as gym
import numpy as np
import pytest

minari = pytest.importorskip("minari")
pytest.importorskip("jax")  # minari's DataCollector needs it (minari[create])
pytest.importorskip("h5py")  # Minari's default storage (minari[hdf5])

# Imported after the skips above: they need the optional packages to be present.
from lerobot.datasets import LeRobotDataset  # noqa: E402

from lerobot_kanweflow.envs.adroit_pointcloud import AdroitPointCloudEnv, hand_qpos_indices  # noqa: E402
from lerobot_kanweflow.envs.configs import AdroitPointCloudEnvConfig  # noqa: E402
from lerobot_kanweflow.record import (  # noqa: E402
    DEPTH_CALIBRATION_FILE,
    RECORDING_LOG,
    DatasetRecordConfig,
    MinariSourceConfig,
    RecordConfig,
    record,
)

STEPS = 6


class EnvStateCallback(minari.StepDataCallback):
    """D4RL's Adroit layout: infos["state"] = env.get_env_state(), next to infos["success"]."""

    def __call__(self, env, **kwargs):
        step = super().__call__(env, **kwargs)
        step["info"] = {
            "success": bool(step["info"].get("success", False)),
            "state": env.unwrapped.get_env_state(),
        }
        return step


@pytest.fixture(scope="module")
def tiny_door_dataset(tmp_path_factory):
    import gymnasium_robotics

    root = tmp_path_factory.mktemp("minari")
    gym.register_envs(gymnasium_robotics)
    collector = minari.DataCollector(
        gym.make("AdroitHandDoor-v1", max_episode_steps=STEPS),
        step_data_callback=EnvStateCallback,
        record_infos=True,
    )
    collector.action_space.seed(0)
    qpos = []
    for seed in (0, 1):
        collector.reset(seed=seed)
        episode = [collector.unwrapped.data.qpos.copy()]
        for _ in range(STEPS):
            _, _, terminated, truncated, _ = collector.step(collector.action_space.sample())
            episode.append(collector.unwrapped.data.qpos.copy())
            if terminated or truncated:
                break
        qpos.append(np.stack(episode))
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        dataset = collector.create_dataset(dataset_id="test/door/random-v0", algorithm_name="random")
    collector.close()
    return root / "test" / "door" / "random-v0", dataset, qpos


def test_converts_recorded_states_into_point_cloud_episodes(tiny_door_dataset, tmp_path):
    path, minari_dataset, qpos = tiny_door_dataset
    env_cfg = AdroitPointCloudEnvConfig(task="door", num_points=64, image_size=48)
    cfg = RecordConfig(
        env=env_cfg,
        dataset=DatasetRecordConfig(repo_id="local/door_pc", root=str(tmp_path / "ds"), num_episodes=2),
        source="minari",
        minari=MinariSourceConfig(dataset_path=str(path), min_goal_steps=0),  # random actions never open it
    )
    root = record(cfg)
    dataset = LeRobotDataset("local/door_pc", root=root)
    assert dataset.num_episodes == 2 and dataset.num_frames == 2 * STEPS and dataset.fps == 100
    item = dataset[0]
    assert item["observation.pointcloud"].shape == (64 * 3,)  # stored flat (lerobot_kanweflow.cloud_layout)
    assert item["observation.state"].shape == (24,)
    assert item["action"].shape == (28,)

    # Frames carry the recorded actions and the hand joints of the recorded states.
    episode = next(minari_dataset.iterate_episodes())
    env = AdroitPointCloudEnv("door", num_points=64, image_size=48)
    hand = hand_qpos_indices(env.adroit_env.model)
    for t in range(STEPS):
        frame = dataset[t]
        np.testing.assert_allclose(frame["action"].numpy(), episode.actions[t], rtol=1e-6)
        np.testing.assert_allclose(frame["observation.state"].numpy(), qpos[0][t][hand], rtol=1e-5, atol=1e-6)

    # The cloud equals what the env renders in the same state (same observation function).
    env.reset(seed=0)
    env.adroit_env.set_env_state({k: v[3] for k, v in episode.infos["state"].items()})
    np.testing.assert_allclose(
        dataset[3]["observation.pointcloud"].numpy().reshape(64, 3),
        env.observation()["pointcloud"],
        atol=1e-6,
    )
    env.close()

    log = json.loads((root / RECORDING_LOG).read_text())
    assert [ep["minari_episode"] for ep in log["episodes"]] == [0, 1]


def test_dp3_goal_rule_skips_failed_episodes(tiny_door_dataset, tmp_path):
    path, _, _ = tiny_door_dataset
    cfg = RecordConfig(
        env=AdroitPointCloudEnvConfig(task="door", num_points=32, image_size=32),
        dataset=DatasetRecordConfig(repo_id="local/door_pc", root=str(tmp_path / "ds"), num_episodes=2),
        source="minari",
        minari=MinariSourceConfig(dataset_path=str(path)),  # default: >= 10 goal steps
    )
    root = record(cfg)
    assert json.loads((root / RECORDING_LOG).read_text())["episodes"] == []


def test_task_must_match_the_minari_env(tiny_door_dataset, tmp_path):
    path, _, _ = tiny_door_dataset
    cfg = RecordConfig(
        env=AdroitPointCloudEnvConfig(task="pen", num_points=32, image_size=32),
        dataset=DatasetRecordConfig(repo_id="local/pen_pc", root=str(tmp_path / "ds"), num_episodes=1),
        source="minari",
        minari=MinariSourceConfig(dataset_path=str(path), min_goal_steps=0),
    )
    with pytest.raises(ValueError, match="env.task"):
        record(cfg)


def test_converts_into_depth_episodes_with_the_calibration(tiny_door_dataset, tmp_path):
    path, minari_dataset, _ = tiny_door_dataset
    env_kwargs = {"task": "door", "image_size": 32, "include_depth": True, "include_pointcloud": False}
    cfg = RecordConfig(
        env=AdroitPointCloudEnvConfig(**env_kwargs),
        dataset=DatasetRecordConfig(repo_id="local/door_depth", root=str(tmp_path / "ds"), num_episodes=1),
        source="minari",
        minari=MinariSourceConfig(dataset_path=str(path), min_goal_steps=0),
    )
    root = record(cfg)
    dataset = LeRobotDataset("local/door_depth", root=root)  # depth in mm, LeRobot's default
    assert dataset.meta.depth_keys == ["observation.images.fixed_depth"]
    assert "observation.pointcloud" not in dataset.features

    # The stored depth map is the env's, in the recorded state (12-bit codes every 0.49 mm: exact in mm).
    episode = next(minari_dataset.iterate_episodes())
    env = AdroitPointCloudEnv(num_points=512, **env_kwargs)
    env.reset(seed=0)
    env.adroit_env.set_env_state({k: v[2] for k, v in episode.infos["state"].items()})
    expected = env.observation()["images.fixed_depth"][..., 0].astype(np.float32)
    stored = dataset[2]["observation.images.fixed_depth"].numpy()[0]
    np.testing.assert_array_equal(stored, np.minimum(expected, 2000.0))  # the far plane clips to 2 m
    calibration = json.loads((root / DEPTH_CALIBRATION_FILE).read_text())
    assert calibration == env.depth_calibration()
    env.close()

"""kanweflow-record on short Meta-World reach episodes (small clouds and images to stay fast)."""

import json

import numpy as np
import pytest
from synthetic_dataset import write_synthetic_dataset

from lerobot.datasets import LeRobotDataset

from lerobot_kanweflow.cloud_layout import flatten_cloud_dataset
from lerobot_kanweflow.envs.configs import MetaworldPointCloudEnvConfig
from lerobot_kanweflow.envs.metaworld_pointcloud import metaworld_expert
from lerobot_kanweflow.record import RECORDING_LOG, DatasetRecordConfig, RecordConfig, record

# The reach expert succeeds in ~35-55 steps; 80 leaves room and bounds a failing attempt.
ENV = {"task": "reach-v3", "num_points": 64, "image_size": 48, "episode_length": 80}


def _config(root, num_episodes, resume=False, **env_overrides) -> RecordConfig:
    return RecordConfig(
        env=MetaworldPointCloudEnvConfig(**{**ENV, **env_overrides}),
        dataset=DatasetRecordConfig(
            repo_id="local/test_reach", root=str(root), num_episodes=num_episodes, max_attempts=5
        ),
        resume=resume,
    )


def _fails_on_seeds(bad_seeds: set[int]):
    """The real expert, except that it stands still (and so fails) on the given reset seeds."""

    def make_expert(self, task):
        expert = metaworld_expert(task)
        state = {"attempt_seed": -1}

        def act(env):
            if env._steps == 0:
                state["attempt_seed"] += 1  # attempts use seeds 0, 1, 2, ...
            return np.zeros(4) if state["attempt_seed"] in bad_seeds else expert(env)

        return act

    return make_expert


def test_records_loadable_dataset_with_pixels_and_drops_failed_attempts(tmp_path, monkeypatch):
    monkeypatch.setattr(MetaworldPointCloudEnvConfig, "make_expert", _fails_on_seeds({0}))
    root = record(_config(tmp_path / "ds", num_episodes=1, include_pixels=True))

    dataset = LeRobotDataset("local/test_reach", root=root)
    assert dataset.num_episodes == 1 and dataset.fps == 80
    item = dataset[0]
    # Clouds are stored flat, point after point, with their (N, D) layout in the feature's info.
    assert item["observation.pointcloud"].shape == (64 * 3,)
    assert dataset.meta.features["observation.pointcloud"]["info"] == {"cloud_shape": [64, 3]}
    env = MetaworldPointCloudEnvConfig(**{**ENV, "include_pixels": True}).make_task_env("reach-v3")
    try:
        first = env.reset(seed=1)[0]["pointcloud"]  # the kept episode's reset seed
    finally:
        env.close()
    np.testing.assert_array_equal(item["observation.pointcloud"].numpy().reshape(64, 3), first)
    assert item["observation.state"].shape == (9,)
    assert item["action"].shape == (4,)
    assert item["observation.image"].shape == (3, 48, 48)
    assert item["task"] == "Reach a goal position"

    log = json.loads((root / RECORDING_LOG).read_text())
    assert log["failed_attempts"] == [{"task": "reach-v3", "seed": 0, "length": 80}]
    assert [(ep["seed"], ep["attempt"]) for ep in log["episodes"]] == [(1, 2)]
    assert log["episodes"][0]["length"] == dataset.num_frames < 80  # ended on success, not truncation


def test_interrupt_keeps_finished_episodes_and_resume_appends(tmp_path, monkeypatch):
    calls = {"episodes": 0}
    real = metaworld_expert("reach-v3")

    def interrupting_expert(self, task):
        def act(env):
            if env._steps == 0:
                calls["episodes"] += 1
            if calls["episodes"] == 2:
                raise KeyboardInterrupt
            return real(env)

        return act

    monkeypatch.setattr(MetaworldPointCloudEnvConfig, "make_expert", interrupting_expert)
    root = record(_config(tmp_path / "ds", num_episodes=3))
    assert LeRobotDataset("local/test_reach", root=root).num_episodes == 1

    monkeypatch.undo()
    record(_config(tmp_path / "ds", num_episodes=2, resume=True))
    dataset = LeRobotDataset("local/test_reach", root=root)
    assert dataset.num_episodes == 2
    log = json.loads((root / RECORDING_LOG).read_text())
    assert [ep["seed"] for ep in log["episodes"]] == [0, 1]  # the interrupted attempt (seed 1) is redone
    # The two episodes start from different object layouts (different reset seeds).
    starts = [dataset[int(i)]["observation.pointcloud"] for i in dataset.meta.episodes["dataset_from_index"]]
    assert not np.array_equal(starts[0].numpy(), starts[1].numpy())


def test_resume_rejects_a_different_cloud_shape(tmp_path):
    root = tmp_path / "ds"
    record(_config(root, num_episodes=1))
    with pytest.raises(ValueError, match="observation.pointcloud"):
        record(_config(root, num_episodes=2, resume=True, num_points=32))


def test_resume_refuses_clouds_stored_n_by_3_and_appends_once_converted(tmp_path):
    """A dataset with the recorder's features but (N, 3) cloud arrays, as recorded before the flat layout."""
    old = write_synthetic_dataset(
        tmp_path / "old", "local/test_reach", num_episodes=1, episode_length=5, num_points=64, fps=80
    )
    with pytest.raises(
        ValueError, match=r"observation.pointcloud as \(64, 3\) arrays.*kanweflow-flatten-clouds"
    ):
        record(_config(old, num_episodes=1, resume=True))
    converted = flatten_cloud_dataset(old, tmp_path / "converted")
    record(_config(converted, num_episodes=1, resume=True))
    before, after = (
        LeRobotDataset("local/test_reach", root=old),
        LeRobotDataset("local/test_reach", root=converted),
    )
    assert after.num_episodes == 2
    np.testing.assert_array_equal(
        after[4]["observation.pointcloud"].numpy(), before[4]["observation.pointcloud"].numpy().reshape(-1)
    )
    assert after[5]["observation.pointcloud"].shape == (64 * 3,)  # the appended episode's first frame


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="minari.dataset_path"):
        RecordConfig(env=MetaworldPointCloudEnvConfig(), source="minari")
    with pytest.raises(ValueError, match="dataset.num_episodes"):
        RecordConfig(dataset=DatasetRecordConfig(num_episodes=0))

"""Bad input beyond the per-batch checks: datasets the policy cannot use, checkpoints that do not fit
the env they are evaluated in, clouds with fewer points than configured.
"""

import logging

import numpy as np
import pytest
import torch
from tiny_policy import POINTS, STATE, TINY_POLICY_KWARGS, fixed_noise, make_policy, observations, stats

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import make_policy as lerobot_make_policy, make_pre_post_processors

from lerobot_kanweflow import KANWeFlowConfig, observation_checks

STATE_ONLY = {
    "observation.state": {"dtype": "float32", "shape": (STATE,), "names": None},
    "action": {"dtype": "float32", "shape": (4,), "names": None},
}


def test_make_policy_from_a_dataset_without_cloud_or_images_names_what_is_missing(tmp_path):
    dataset = LeRobotDataset.create(
        repo_id="local/state_only", fps=10, features=STATE_ONLY, root=tmp_path / "d", use_videos=False
    )
    for _ in range(3):
        dataset.add_frame(
            {"observation.state": np.zeros(STATE, np.float32), "action": np.zeros(4, np.float32), "task": "t"}
        )
    dataset.save_episode()
    dataset.finalize()
    meta = LeRobotDataset("local/state_only", root=tmp_path / "d").meta
    with pytest.raises(
        ValueError,
        match=r"needs a point cloud \(`observation.pointcloud`.*got inputs \['observation.state'\]",
    ):
        lerobot_make_policy(KANWeFlowConfig(**TINY_POLICY_KWARGS), ds_meta=meta)


def test_an_empty_dataset_is_refused_when_loaded_for_training(tmp_path):
    """`lerobot-train` loads the dataset before building the policy; LeRobot 0.6.1 refuses a dataset with no
    episodes there. It does so by treating it as not downloaded: offline, the error names the repo id."""
    features = {
        **STATE_ONLY,
        "observation.pointcloud": {"dtype": "float32", "shape": (POINTS, 3), "names": None},
    }
    LeRobotDataset.create(
        repo_id="local/empty", fps=10, features=features, root=tmp_path / "e", use_videos=False
    ).finalize()
    with pytest.raises(Exception, match="local/empty"):
        LeRobotDataset("local/empty", root=tmp_path / "e")


def env_step(agent_pos: np.ndarray, cloud: np.ndarray | None) -> dict[str, torch.Tensor]:
    """An env observation as `lerobot-eval` converts it (`preprocess_observation`), batch of 1."""
    raw = {"agent_pos": agent_pos[None].astype(np.float32)}
    if cloud is not None:
        raw["pointcloud"] = cloud[None].astype(np.float32)
    return preprocess_observation(raw)


@pytest.fixture
def checkpoint_pipeline():
    """The tiny policy (state 9, cloud (32, 3)) with the processors a checkpoint carries."""
    policy = make_policy()
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats())
    return policy, pre, post


def test_env_without_a_cloud_is_refused_naming_the_feature(checkpoint_pipeline):
    policy, pre, _ = checkpoint_pipeline
    with pytest.raises(
        ValueError, match=r"Missing observation features \['observation.pointcloud'\].*\(32, 3\)"
    ):
        policy.select_action(pre(env_step(np.zeros(STATE), None)))


def test_env_with_an_xyzrgb_cloud_for_an_xyz_checkpoint_is_refused_naming_the_feature(checkpoint_pipeline):
    policy, pre, _ = checkpoint_pipeline
    with pytest.raises(ValueError, match=r"`observation.pointcloud`.*6.*\(\.\.\., N, 3\)"):
        policy.select_action(pre(env_step(np.zeros(STATE), np.zeros((POINTS, 6)))))


def test_policy_refuses_a_state_of_the_wrong_size_naming_the_feature(checkpoint_pipeline):
    policy, _, _ = checkpoint_pipeline
    observation = {
        "observation.state": torch.zeros(1, 4),
        "observation.pointcloud": torch.zeros(1, POINTS, 3),
    }
    with pytest.raises(ValueError, match=r"`observation.state` must have shape \(\.\.\., 9\), got \(1, 4\)"):
        policy.select_action(observation)


def test_env_state_of_the_wrong_size_is_refused_naming_the_feature_before_normalisation(checkpoint_pipeline):
    policy, pre, _ = checkpoint_pipeline
    with pytest.raises(ValueError, match=r"observation.state.*9"):
        policy.select_action(pre(env_step(np.zeros(4), np.zeros((POINTS, 3)))))


def test_fewer_points_than_configured_are_used_as_they_are_with_a_warning(caplog, monkeypatch):
    """Documented handling (`observation_checks.py`): the encoder max-pools over points, so 7 points give the
    action of a 32-point cloud made of those 7 points, repeated (a max over a multiset is the max over its set)."""
    monkeypatch.setattr(observation_checks, "_warned_point_counts", set())  # it warns once per process
    policy = make_policy()
    few = observations(batch=2, seed=3)
    few["observation.pointcloud"] = few["observation.pointcloud"][:, :, :7]
    repeated = dict(
        few, **{"observation.pointcloud": few["observation.pointcloud"][:, :, [i % 7 for i in range(POINTS)]]}
    )
    noise = fixed_noise()
    with caplog.at_level(logging.WARNING):
        got = policy.predict_action_chunk(few, noise=noise)
    reference = policy.predict_action_chunk(repeated, noise=noise)
    # Not bit-exact: the per-point MLP runs as a matmul over 7 vs 32 rows, which may block differently.
    torch.testing.assert_close(got, reference, rtol=0, atol=1e-6)
    assert "has 7 points, the policy was configured with 32" in caplog.text

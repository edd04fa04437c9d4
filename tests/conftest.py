"""Shared test setup: offline, headless rendering, two CPU threads, and a tiny point-cloud dataset."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

from benchmarks.synthetic_dataset import ACTION_DIM, STATE_DIM, write_synthetic_dataset  # noqa: E402

torch.set_num_threads(2)

TINY_POINTS = 64
TINY_STATE_DIM = STATE_DIM
TINY_ACTION_DIM = ACTION_DIM


def make_tiny_pointcloud_dataset(root, repo_id="local/tiny_pointcloud", num_episodes=3, episode_length=24, seed=0):
    """A small LeRobotDataset with `observation.state` (9,), `observation.pointcloud` (64, 3) and `action` (4,)
    whose expert is a known map of the state, so a policy can learn it (`benchmarks.synthetic_dataset`)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    write_synthetic_dataset(root, repo_id, num_episodes, episode_length, num_points=TINY_POINTS, seed=seed)
    return LeRobotDataset(repo_id, root=root)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny_pointcloud"
    return make_tiny_pointcloud_dataset(root)


# A small network so plugin tests run in seconds; the paper's widths are tested in tests/model.
TINY_POLICY_KWARGS = dict(
    down_dims=(32, 64, 128),
    blocks_per_stage=1,
    time_embed_dim=32,
    pointcloud_hidden_dims=(16, 32, 64),
    pointcloud_feature_dim=32,
    state_hidden_dims=(32, 32),
    kan_grid_size=3,
    device="cpu",
)

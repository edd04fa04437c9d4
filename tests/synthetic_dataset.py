"""A small synthetic LeRobotDataset with `kanweflow-record`'s features, for the tests and the speed benchmarks.

Features: `observation.state` (9,), optionally `observation.pointcloud` (N, 3) and one RGB camera
(H, W, 3) uint8, and `action` (4,). The cloud is an (N, 3) feature (LeRobot's `Array2D`), or with
`flat_clouds=True` stored flat as `kanweflow-record` stores it ((3N,), `lerobot_kanweflow.cloud_layout`).
The content is a learnable task: each episode starts at a uniform random state in [-1, 1]^9, the
expert action is the known map tanh(2 * state[:4]), the state moves by 0.05 * action, and the cloud
is a Gaussian blob (std 0.1) around state[:3]. Images are uniform noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

STATE_DIM, ACTION_DIM = 9, 4
# The cloud size of the tests' shared dataset (`make_tiny_pointcloud_dataset`).
TINY_POINTS = 64


def write_synthetic_dataset(
    root: str | Path,
    repo_id: str | None = None,
    num_episodes: int = 3,
    episode_length: int = 24,
    num_points: int | None = 64,
    image_key: str | None = None,
    image_size: int = 32,
    state_names: list[str] | None = None,
    action_names: list[str] | None = None,
    task: str = "reach the point",
    fps: int = 10,
    seed: int = 0,
    flat_clouds: bool = False,
) -> Path:
    """Write the dataset at `root` (LeRobotDataset v3, no videos) and return `root`.

    repo_id: default `local/<root's folder name>`. num_points: points per cloud, None for no cloud.
    image_key: the camera feature (e.g. `observation.images.corner2`), None for no image; its frames are
    image_size x image_size. state_names / action_names: the features' `names` (a robot's motor names).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_kanweflow.cloud_layout import flat_cloud_feature

    if num_points is None and image_key is None:
        raise ValueError(
            "num_points, image_key: the dataset needs a cloud or an image (the policy reads one)"
        )
    root = Path(root)
    features = {"observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": state_names}}
    if num_points is not None:
        features["observation.pointcloud"] = (
            flat_cloud_feature((num_points, 3))
            if flat_clouds
            else {"dtype": "float32", "shape": (num_points, 3), "names": None}
        )
    if image_key is not None:
        features[image_key] = {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        }
    features["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": action_names}
    dataset = LeRobotDataset.create(
        repo_id=repo_id or f"local/{root.name}", fps=fps, features=features, root=root, use_videos=False
    )
    rng = np.random.default_rng(seed)
    for _ in range(num_episodes):
        state = rng.uniform(-1, 1, STATE_DIM).astype(np.float32)
        for _ in range(episode_length):
            frame = {"observation.state": state}
            if num_points is not None:
                cloud = (rng.normal(size=(num_points, 3)) * 0.1 + state[:3]).astype(np.float32)
                frame["observation.pointcloud"] = cloud.reshape(-1) if flat_clouds else cloud
            if image_key is not None:
                frame[image_key] = rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8)
            action = np.tanh(state[:ACTION_DIM] * 2).astype(np.float32)
            dataset.add_frame({**frame, "action": action, "task": task})
            state = (state + 0.05 * np.pad(action, (0, STATE_DIM - ACTION_DIM))).astype(np.float32)
        dataset.save_episode()
    dataset.finalize()
    return root


def make_tiny_pointcloud_dataset(
    root, repo_id="local/tiny_pointcloud", num_episodes=3, episode_length=24, seed=0
):
    """The dataset at `root` with 64-point clouds, loaded as a LeRobotDataset: 3 episodes of 24 frames unless told."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    write_synthetic_dataset(root, repo_id, num_episodes, episode_length, num_points=TINY_POINTS, seed=seed)
    return LeRobotDataset(repo_id, root=root)

"""How a point-cloud env's observations become LeRobotDataset frames (`kanweflow-record` and the
Minari conversion both write them).

Dataset keys are the keys the env gives the policy (`observation_items`): `observation.state`,
`observation.pointcloud`, `observation.image` or `observation.images.<cam>`,
`observation.images.<cam>_depth`, and `action`. The cloud, (N, D) in the env, is stored flat: (N*D,)
with `info.cloud_shape` [N, D] (`cloud_layout.py`: LeRobot reads a 1-D feature about twice as fast). A camera named `observation.images.<cam>` gets the
feature spec `lerobot-record` gives a robot's camera (`hw_to_dataset_features`, which flags a
single-channel camera `info.is_depth_map`), so a recorded depth map is a LeRobot depth feature:
stored as 12-bit quantised video or as lossless TIFF images, and loaded as float millimetres or
metres per `--dataset.depth_output_unit`.
"""

from __future__ import annotations

import numpy as np

from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STR
from lerobot.utils.feature_utils import hw_to_dataset_features

from lerobot_kanweflow.cloud_layout import flat_cloud_feature
from lerobot_kanweflow.constants import OBS_POINTCLOUD

Frame = dict[str, np.ndarray | str]


def dataset_features(env_cfg, video: bool) -> dict[str, dict]:
    """LeRobotDataset feature spec of a `PointCloudEnvConfig`'s observations and actions.

    `video`: store images and depth maps as videos (else PNG / TIFF image files).
    """
    features: dict[str, dict] = {}
    for item in env_cfg.observation_items:
        if item.policy_key == OBS_POINTCLOUD:
            features[item.policy_key] = flat_cloud_feature(item.shape)
        elif not item.visual:
            features[item.policy_key] = {"dtype": "float32", "shape": item.shape, "names": None}
        elif item.policy_key.startswith(f"{OBS_IMAGES}."):
            camera = item.policy_key.removeprefix(f"{OBS_IMAGES}.")
            features.update(hw_to_dataset_features({camera: item.shape}, OBS_STR, use_video=video))
        else:
            features[item.policy_key] = {
                "dtype": "video" if video else "image",
                "shape": item.shape,
                "names": ["height", "width", "channels"],
            }
    features[ACTION] = {"dtype": "float32", "shape": (env_cfg.action_dim,), "names": None}
    return features


def observation_frame(env_cfg, obs: dict, action: np.ndarray, task: str) -> Frame:
    """One dataset frame from an env observation and the action taken from it.

    Images and depth maps keep the env's (H, W, C) uint8 / (H, W, 1) uint16 arrays (what
    `LeRobotDataset.add_frame` takes from a robot camera); other arrays become float32, the (N, D)
    cloud flattened to (N*D,), point after point.
    """
    frame: Frame = {}
    for item in env_cfg.observation_items:
        value = obs
        for part in item.env_key.split("/"):
            value = value[part]
        frame[item.policy_key] = value if item.visual else np.asarray(value, dtype=np.float32)
        if item.policy_key == OBS_POINTCLOUD:
            frame[item.policy_key] = frame[item.policy_key].reshape(-1)
    frame[ACTION] = np.asarray(action, dtype=np.float32)
    frame["task"] = task
    return frame

"""`kanweflow-view-cloud`: save a point cloud as a PNG (3-D scatter, with the camera image beside it).

From a live env reset (the image is the cloud camera's):
    kanweflow-view-cloud --env.type=metaworld_pointcloud --env.task=reach-v3 --seed=0 --output=reach.png
From a recorded dataset frame (the image is `observation.image` when the dataset has one):
    kanweflow-view-cloud --repo_id=local/reach_pc --root=DIR --episode=0 --frame=10 --output=f.png

Points are coloured by their rgb when the cloud has 6 columns, else by height (z). Zero rows (DP3's
padding of clouds with fewer than N points) are left out. Used to choose the workspace crop boxes.
"""

# No `from __future__ import annotations`: lerobot.configs.parser.wrap reads the config class from
# `view_main`'s annotation.
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot.configs import parser
from lerobot.envs.configs import EnvConfig
from lerobot.utils.utils import init_logging

from lerobot_kanweflow.envs.configs import PointCloudEnvConfig
from lerobot_kanweflow.envs.view_cloud import save_cloud_png


@dataclass
class ViewCloudConfig:
    env: EnvConfig | None = None  # live mode: reset this env
    seed: int = 0
    repo_id: str | None = None  # dataset mode
    root: str | None = None
    episode: int = 0
    frame: int = 0
    output: str = "cloud.png"

    def __post_init__(self):
        if (self.env is None) == (self.repo_id is None):
            raise ValueError("give exactly one of --env.type=... (live env) or --repo_id=... (dataset frame)")
        if self.env is not None and not isinstance(self.env, PointCloudEnvConfig):
            raise ValueError(
                f"env.type must be metaworld_pointcloud or adroit_pointcloud, got {self.env.type!r}"
            )
        if self.env is not None and not self.env.include_pointcloud:
            raise ValueError("env.include_pointcloud must be true to view the env's cloud")


def _from_env(cfg: ViewCloudConfig) -> tuple[np.ndarray, np.ndarray, str]:
    task = cfg.env.all_tasks()[0]
    env = cfg.env.make_task_env(task)
    try:
        obs, _ = env.reset(seed=cfg.seed)
        return obs["pointcloud"], env.render(), f"{cfg.env.type} {task} seed {cfg.seed}"
    finally:
        env.close()


def _from_dataset(cfg: ViewCloudConfig) -> tuple[np.ndarray, np.ndarray | None, str]:
    from lerobot.datasets import LeRobotDataset
    from lerobot.utils.constants import OBS_IMAGE

    from lerobot_kanweflow.cloud_layout import recorded_cloud_shape
    from lerobot_kanweflow.constants import OBS_POINTCLOUD

    dataset = LeRobotDataset(cfg.repo_id, root=cfg.root, episodes=[cfg.episode])
    if not 0 <= cfg.frame < dataset.num_frames:
        raise ValueError(
            f"frame must be in [0, {dataset.num_frames}) for episode {cfg.episode}, got {cfg.frame}"
        )
    if OBS_POINTCLOUD not in dataset.features:
        raise ValueError(
            f"dataset {cfg.repo_id} has no {OBS_POINTCLOUD} (recorded with --env.include_pointcloud=false?); "
            f"its features: {sorted(dataset.features)}"
        )
    item = dataset[cfg.frame]
    image = None
    if OBS_IMAGE in item:
        image = (item[OBS_IMAGE].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    cloud = item[OBS_POINTCLOUD].numpy().reshape(recorded_cloud_shape(dataset.features[OBS_POINTCLOUD]))
    return cloud, image, f"{cfg.repo_id} episode {cfg.episode} frame {cfg.frame}"


@parser.wrap()
def view_main(cfg: ViewCloudConfig) -> Path:
    cloud, image, title = _from_env(cfg) if cfg.env is not None else _from_dataset(cfg)
    path = save_cloud_png(cloud, image, cfg.output, title)
    logging.info("Saved %s", path)
    return path


def main() -> None:
    init_logging()
    view_main()


if __name__ == "__main__":
    main()

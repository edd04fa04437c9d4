"""kanweflow-view-cloud writes a PNG from a live env reset and from a dataset frame."""

import numpy as np
import pytest
from PIL import Image

from lerobot_kanweflow.envs.configs import MetaworldPointCloudEnvConfig
from lerobot_kanweflow.envs.view_cloud import save_cloud_png
from lerobot_kanweflow.record import DatasetRecordConfig, RecordConfig, record
from lerobot_kanweflow.scripts.kanweflow_view_cloud import ViewCloudConfig, view_main


def test_save_cloud_png_with_and_without_image(tmp_path):
    rng = np.random.default_rng(0)
    cloud = np.concatenate([rng.normal(size=(50, 3)), rng.uniform(size=(50, 3))], axis=1)
    cloud[:5] = 0  # padding rows are dropped, not drawn at the origin
    with_image = save_cloud_png(cloud, np.zeros((16, 16, 3), np.uint8), tmp_path / "a.png")
    without = save_cloud_png(cloud[:, :3], None, tmp_path / "b.png")
    assert Image.open(with_image).size[0] > Image.open(without).size[0]  # image panel beside the cloud
    with pytest.raises(ValueError, match="cloud"):
        save_cloud_png(np.zeros((4, 2)), None, tmp_path / "c.png")


def test_view_live_env_and_dataset_frame(tmp_path):
    env_cfg = MetaworldPointCloudEnvConfig(task="reach-v3", num_points=64, image_size=48, include_pixels=True)
    live = view_main(ViewCloudConfig(env=env_cfg, output=str(tmp_path / "live.png")))
    assert Image.open(live).size[0] > 0

    root = record(
        RecordConfig(
            env=env_cfg,
            dataset=DatasetRecordConfig(repo_id="local/view", root=str(tmp_path / "ds"), num_episodes=1),
        )
    )
    frame = view_main(
        ViewCloudConfig(repo_id="local/view", root=str(root), frame=3, output=str(tmp_path / "f.png"))
    )
    assert Image.open(frame).size[0] > 0
    with pytest.raises(ValueError, match="exactly one"):
        ViewCloudConfig()

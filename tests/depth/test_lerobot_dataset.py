"""A real LeRobot RGB-D dataset (depth stored as images, loaded as float mm) through LeRobot's own
factories in-process: features, stats, training windows, one training step; and the preview command."""

import json

import draccus
import numpy as np
import pytest
import torch
from scenes import DEPTH_KEY, RGB_KEY, calibration, camera, pinhole_point, tabletop_depth_mm
from tiny_policy import TINY_POLICY_KWARGS

from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors

from lerobot_kanweflow import KANWeFlowConfig
from lerobot_kanweflow.depth.config import DepthConfig
from lerobot_kanweflow.scripts.kanweflow_preview_depth import PreviewDepthConfig, preview_main

H, W, STATE = 8, 10, 4


@pytest.fixture(scope="module")
def rgbd_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("rgbd") / "tiny_rgbd"
    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE,), "names": None},
        DEPTH_KEY: {
            "dtype": "image",
            "shape": (H, W, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True, "depth_unit": "mm"},
        },
        RGB_KEY: {"dtype": "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (4,), "names": None},
    }
    dataset = LeRobotDataset.create(
        repo_id="local/tiny_rgbd", fps=10, features=features, root=root, use_videos=False
    )
    rng = np.random.default_rng(0)
    for episode in range(2):
        for t in range(6):
            dataset.add_frame(
                {
                    "observation.state": rng.uniform(-1, 1, STATE).astype(np.float32),
                    DEPTH_KEY: tabletop_depth_mm(seed=10 * episode + t).astype(np.uint16)[..., None],
                    RGB_KEY: rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                    "action": rng.uniform(-1, 1, 4).astype(np.float32),
                    "task": "t",
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return root


def test_lerobot_builds_trains_and_batches_a_depth_policy_from_the_dataset(rgbd_dataset):
    cfg = KANWeFlowConfig(
        **TINY_POLICY_KWARGS, depth=DepthConfig(calibration=calibration(), num_points=16, use_rgb=True)
    )
    meta = LeRobotDataset("local/tiny_rgbd", root=rgbd_dataset).meta
    policy = make_policy(cfg, ds_meta=meta)  # input features from the dataset, as lerobot-train does
    assert set(cfg.input_features) == {"observation.state", DEPTH_KEY, RGB_KEY}
    assert cfg.dataset_depth.keys == {DEPTH_KEY}
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    dataset = LeRobotDataset(
        "local/tiny_rgbd", root=rgbd_dataset, delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
    batch = next(iter(torch.utils.data.DataLoader(dataset, batch_size=3, shuffle=False)))
    assert batch[DEPTH_KEY].shape == (3, cfg.n_obs_steps, 1, H, W) and batch[DEPTH_KEY].is_floating_point()
    processed = pre(batch)
    assert processed["observation.pointcloud"].shape == (3, cfg.n_obs_steps, 16, 6)
    # Frame 1 of episode 0 (batch row 1, last observation step) is the hand-computed scene: its first
    # point (FPS starts at the first valid pixel) is pixel (0, 0) at its stored depth.
    low, high = torch.tensor(calibration()["crop_min"]), torch.tensor(calibration()["crop_max"])
    first = (processed["observation.pointcloud"][1, -1, 0, :3] + 1) / 2 * (high - low) + low
    np.testing.assert_allclose(
        first.numpy(), pinhole_point(0, 0, tabletop_depth_mm(seed=1)[0, 0] / 1000, camera()), atol=1e-5
    )
    loss, _ = policy.forward(processed)
    loss.backward()
    assert torch.isfinite(loss)


def test_the_preview_command_reports_the_cloud_of_a_recorded_frame(rgbd_dataset, tmp_path, capsys):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(calibration()))
    output = tmp_path / "cloud.png"
    preview_main(
        draccus.parse(
            PreviewDepthConfig,
            args=[
                "--repo_id=local/tiny_rgbd",
                f"--root={rgbd_dataset}",
                f"--depth.calibration_path={path}",
                "--frame=2",
                "--depth.num_points=32",
                "--depth.use_rgb=true",
                f"--output={output}",
            ],
        )
    )
    printed = capsys.readouterr().out
    assert f"camera top: {H * W} of {H * W} pixels valid, {H * W} inside the crop box" in printed
    assert "cloud: 80 valid points -> 32" in printed
    assert output.stat().st_size > 0

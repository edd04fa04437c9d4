"""kanweflow-record stores the env's depth maps as LeRobot depth features with the camera calibration,
and LeRobot loads them back within the stated quantisation error."""

import json

import draccus
import numpy as np
import pytest

from lerobot.configs import DepthEncoderConfig
from lerobot.configs.video import DEPTH_QMAX
from lerobot.datasets import LeRobotDataset
from lerobot.utils.feature_utils import dataset_to_policy_features

import lerobot_kanweflow.record as record_module
from lerobot_kanweflow.depth.calibration import check_calibration_features, parse_calibration
from lerobot_kanweflow.envs.configs import MetaworldPointCloudEnvConfig
from lerobot_kanweflow.record import DEPTH_CALIBRATION_FILE, DatasetRecordConfig, RecordConfig, record

DEPTH, RGB = "observation.images.corner2_depth", "observation.images.corner2"
SIZE = 32
# Depth maps instead of clouds, with the RGB camera; the reach expert succeeds in ~35-55 steps.
ENV = {
    "task": "reach-v3",
    "image_size": SIZE,
    "episode_length": 80,
    "include_depth": True,
    "include_pixels": True,
}


def _config(root, num_episodes, resume=False, video=True, env=None, **dataset) -> RecordConfig:
    return RecordConfig(
        env=MetaworldPointCloudEnvConfig(**{**ENV, "include_pointcloud": False, **(env or {})}),
        dataset=DatasetRecordConfig(
            repo_id="local/reach_depth",
            root=str(root),
            num_episodes=num_episodes,
            max_attempts=3,
            video=video,
            **dataset,
        ),
        resume=resume,
    )


@pytest.fixture
def written_depth(monkeypatch):
    """The depth maps the recorder hands to LeRobotDataset, in frame order."""
    frames = []
    real = record_module.write_episode

    def keep(dataset, episode):
        frames.extend(frame[DEPTH][..., 0].astype(np.float64) for frame in episode)
        real(dataset, episode)

    monkeypatch.setattr(record_module, "write_episode", keep)
    return frames


def check_calibration_file(root, dataset):
    """Accepted by the policy's parser for this dataset's features, and equal to the env's own calibration."""
    calibration = json.loads((root / DEPTH_CALIBRATION_FILE).read_text())
    parsed = parse_calibration(calibration, str(root / DEPTH_CALIBRATION_FILE))
    assert parsed.to_dict() == calibration  # written in canonical form
    # What lerobot-train checks before training: depth and RGB features of the calibrated size.
    check_calibration_features(parsed, dataset_to_policy_features(dataset.features), {DEPTH}, use_rgb=True)
    (camera,) = parsed.cameras
    assert (camera.name, camera.depth_key, camera.rgb_key, camera.depth_unit) == ("corner2", DEPTH, RGB, "mm")
    assert 0 < camera.max_depth_m <= 2.0
    env = MetaworldPointCloudEnvConfig(**ENV).make_task_env("reach-v3")
    env.reset(seed=0)
    assert calibration == env.depth_calibration()
    env.close()


def test_depth_video_round_trips_within_the_quantisation_step(tmp_path, written_depth):
    cfg = _config(tmp_path / "ds", num_episodes=2)
    root = record(cfg)
    written = np.stack(written_depth)  # (T, H, W) integer millimetres

    encoder = cfg.dataset.depth_encoder
    step_mm = 1000.0 * (encoder.depth_max - encoder.depth_min) / DEPTH_QMAX
    clipped = np.clip(written, 1000.0 * encoder.depth_min, 1000.0 * encoder.depth_max)
    for unit, scale, tolerance_mm in (("mm", 1.0, 0.0), ("m", 1000.0, step_mm / 2 + 1e-3)):
        dataset = LeRobotDataset("local/reach_depth", root=root, depth_output_unit=unit)
        assert dataset.num_episodes == 2 and dataset.num_frames == len(written)
        assert dataset.meta.depth_keys == [DEPTH]
        assert dataset.features[DEPTH]["info"]["is_depth_map"] is True
        assert dataset.features[RGB]["info"]["is_depth_map"] is False
        assert "observation.pointcloud" not in dataset.features
        loaded = np.stack([dataset[i][DEPTH].numpy() for i in range(dataset.num_frames)])
        assert loaded.shape == (len(written), 1, SIZE, SIZE)
        assert dataset[0][RGB].shape == (3, SIZE, SIZE)
        # mm: 0.49 mm codes, so LeRobot's rounding to the millimetre gives the recorded integers back.
        error_mm = np.abs(loaded[:, 0] * scale - clipped)
        assert error_mm.max() <= tolerance_mm, (unit, error_mm.max())
    # The far plane (3.4 m, nothing hit) is clipped to depth_max, beyond the calibration's range.
    assert written.max() > 1000.0 * encoder.depth_max
    check_calibration_file(root, dataset)

    # Appended videos must be quantised like the recorded ones (LeRobot decodes a feature one way).
    other = DepthEncoderConfig(depth_min=0.0, depth_max=3.0, use_log=False)
    with pytest.raises(ValueError, match="depth_encoder.depth_max"):
        record(_config(tmp_path / "ds", num_episodes=3, resume=True, depth_encoder=other))


def test_depth_tiff_is_lossless_and_resume_keeps_the_depth_features(tmp_path, written_depth):
    root = record(_config(tmp_path / "ds", num_episodes=1, video=False))
    record(_config(tmp_path / "ds", num_episodes=2, video=False, resume=True))
    written = np.stack(written_depth)
    for unit, scale in (("mm", 1.0), ("m", 1000.0)):
        dataset = LeRobotDataset("local/reach_depth", root=root, depth_output_unit=unit)
        assert dataset.num_episodes == 2 and dataset.meta.depth_keys == [DEPTH]
        loaded = np.stack([dataset[i][DEPTH].numpy()[0] for i in range(dataset.num_frames)])
        np.testing.assert_allclose(loaded * scale, written, rtol=1e-6, atol=0)
    check_calibration_file(root, dataset)

    def resume(**env):
        record(_config(tmp_path / "ds", num_episodes=3, video=False, resume=True, env=env))

    with pytest.raises(ValueError, match="calibration"):  # another crop box: another calibration
        resume(crop_max=[0.68, 0.99, 0.7])
    with pytest.raises(ValueError, match="include_depth"):
        resume(include_depth=False)


def test_quantiser_that_clips_the_workspace_is_refused_before_recording(tmp_path):
    short = DepthEncoderConfig(depth_min=0.0, depth_max=1.0, use_log=False)
    with pytest.raises(ValueError, match="dataset.depth_encoder.depth_max"):
        record(_config(tmp_path / "ds", num_episodes=1, depth_encoder=short))
    assert not (tmp_path / "ds").exists()


def test_depth_encoder_flags_keep_the_linear_default():
    # draccus builds a nested config from its class defaults when one of its fields is given.
    flags = [
        "--env.type=metaworld_pointcloud",
        "--env.include_depth=true",
        "--dataset.depth_encoder.depth_max=3",
    ]
    cfg = draccus.parse(RecordConfig, args=flags)
    encoder = cfg.dataset.depth_encoder
    assert (encoder.depth_min, encoder.depth_max, encoder.use_log) == (0.0, 3.0, False)
    assert cfg.env.include_depth and encoder.vcodec == "hevc" and encoder.pix_fmt == "gray12le"

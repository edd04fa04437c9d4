"""LeRobot's streaming reader (`--dataset.streaming=true`) against its default map-style reader, on our delta
indices, and the order statistics the speed benchmark reports (docs/speed.md: data path)."""

import json

import numpy as np
import pytest
import torch
from synthetic_dataset import make_tiny_pointcloud_dataset, write_synthetic_dataset
from tiny_policy import TINY_POLICY_KWARGS

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from benchmarks.speed import data_path
from lerobot_kanweflow import KANWeFlowConfig

BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")


@pytest.fixture(scope="module", params=["array2d", "flat"])
def tiny_root(tmp_path_factory, request):
    """(N, 3) clouds (datasets recorded before) or clouds stored flat (`kanweflow-record`'s)."""
    root = tmp_path_factory.mktemp("data_path") / "tiny_pointcloud"
    if request.param == "flat":
        return write_synthetic_dataset(
            root, "local/tiny_pointcloud", num_episodes=3, episode_length=9, flat_clouds=True
        )
    make_tiny_pointcloud_dataset(root, num_episodes=3, episode_length=9)
    return root


def test_streaming_serves_exactly_the_samples_of_the_default_path(tiny_root):
    """Every frame once per pass, with the keys, values and `*_is_pad` flags LeRobotDataset[index] gives,
    episode boundaries included (n_obs_steps 2 looks one frame back, the horizon three frames ahead),
    whichever the cloud layout."""
    config = KANWeFlowConfig(**TINY_POLICY_KWARGS)
    default = data_path.training_dataset(tiny_root, config)
    streaming = data_path.training_dataset(tiny_root, config, streaming=True, num_workers=1)
    served = list(streaming)
    assert sorted(int(item["index"]) for item in served) == list(range(default.num_frames))
    padded = 0
    for item in served:
        expected = default[int(item["index"])]
        assert set(item) == set(expected)
        for key, value in expected.items():
            if key in BOOKKEEPING:
                # The streaming reader gives these as Python numbers (batched: float64 timestamps), the
                # map-style one as 0-d tensors; the policy reads neither.
                assert float(item[key]) == float(value), key
            elif isinstance(value, torch.Tensor):
                torch.testing.assert_close(item[key], value, rtol=0, atol=0, msg=key)  # dtype included
            else:
                assert item[key] == value, key
        padded += int(expected["action_is_pad"].any()) + int(expected["observation.state_is_pad"].any())
    assert padded >= 2 * 3  # the boundaries of all three episodes were among the compared samples


def test_order_statistics_against_hand_counted_orders():
    episode_of = np.repeat(np.arange(3), 4)  # frames 0-3: episode 0, 4-7: episode 1, 8-11: episode 2
    sequential = data_path.order_statistics(np.arange(12), episode_of, batch_size=4)
    assert sequential == {
        "distinct_episodes_per_batch": 1.0,
        "same_episode_pairs": 9 / 11,
        "median_gap": 1.0,
        "fraction_gap_le_10": 1.0,
    }
    interleaved = data_path.order_statistics(np.array([0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11]), episode_of, 3)
    assert interleaved["distinct_episodes_per_batch"] == 3.0
    assert interleaved["same_episode_pairs"] == 0.0
    assert interleaved["median_gap"] == 4.0


def test_synthetic_dataset_has_the_recorder_features_and_loads_as_lerobot_train_loads_it(tmp_path):
    root = write_synthetic_dataset(tmp_path / "clouds", num_episodes=2, episode_length=5, num_points=16)
    dataset = data_path.training_dataset(root, KANWeFlowConfig(**TINY_POLICY_KWARGS))
    item = dataset[0]
    assert item["observation.pointcloud"].shape == (2, 16, 3)  # n_obs_steps frames of (N, 3)
    assert item["observation.state"].shape == (2, 9)
    assert item["action"].shape == (4, 4)  # horizon actions
    assert item["observation.state_is_pad"].tolist() == [True, False]  # frame 0 has no previous frame
    loader = data_path.training_loader(dataset, batch_size=4)
    assert sorted(data_path.served_order(loader, 10).tolist()) == list(range(10))
    # The documented task: action = tanh(2 state[:4]), the next state = state + 0.05 action, a cloud around state[:3].
    frames = LeRobotDataset("local/clouds", root=root)
    for index in range(4):
        state, action = frames[index]["observation.state"], frames[index]["action"]
        torch.testing.assert_close(action, torch.tanh(2 * state[:4]))
        torch.testing.assert_close(frames[index + 1]["observation.state"][:4], state[:4] + 0.05 * action)
        assert (frames[index]["observation.pointcloud"].mean(0) - state[:3]).abs().max() < 0.1


def test_synthetic_dataset_with_a_named_camera_and_no_cloud(tmp_path):
    root = write_synthetic_dataset(
        tmp_path / "images",
        num_episodes=1,
        episode_length=3,
        num_points=None,
        image_key="observation.images.front",
        image_size=8,
        state_names=[f"s{i}" for i in range(9)],
    )
    meta = LeRobotDataset("local/images", root=root).meta
    assert set(meta.features) >= {"observation.state", "observation.images.front", "action"}
    assert "observation.pointcloud" not in meta.features
    assert tuple(meta.features["observation.images.front"]["shape"]) == (8, 8, 3)
    assert meta.features["observation.state"]["names"] == [f"s{i}" for i in range(9)]


def test_a_flat_synthetic_dataset_holds_the_clouds_of_the_n_by_3_one(tmp_path):
    content = {"num_episodes": 2, "episode_length": 4, "num_points": 16, "seed": 5}
    n_by_3 = LeRobotDataset("local/a", root=write_synthetic_dataset(tmp_path / "a", **content))
    flat = LeRobotDataset(
        "local/f", root=write_synthetic_dataset(tmp_path / "f", flat_clouds=True, **content)
    )
    assert flat.meta.features["observation.pointcloud"]["info"] == {"cloud_shape": [16, 3]}
    for index in range(n_by_3.num_frames):
        flat_cloud = flat[index]["observation.pointcloud"]
        assert flat_cloud.shape == (48,)
        torch.testing.assert_close(
            flat_cloud.reshape(16, 3), n_by_3[index]["observation.pointcloud"], rtol=0, atol=0
        )


def test_the_layout_comparison_reports_both_layouts_and_their_ratios(tmp_path):
    figures = data_path.main(["--quick", f"--json={tmp_path / 'figures.json'}"])
    measured = ("cloud_to_tensor_ms", "map_style_samples_per_s", "streaming_samples_per_s")
    assert set(figures["layouts"]) == {"array2d", "flat"}
    for layout in figures["layouts"].values():
        assert all(layout[name] > 0 for name in measured) and len(layout["rounds"]) == 1
    base, flat = figures["layouts"]["array2d"], figures["layouts"]["flat"]
    assert figures["flat_speedup"]["cloud_to_tensor_ms"] == pytest.approx(
        base["cloud_to_tensor_ms"] / flat["cloud_to_tensor_ms"]
    )
    assert figures["flat_speedup"]["streaming_samples_per_s"] == pytest.approx(
        flat["streaming_samples_per_s"] / base["streaming_samples_per_s"]
    )
    assert figures["dataset"] == {"episodes": 4, "frames": 80, "points": 64}
    assert "load_average_end" in json.loads((tmp_path / "figures.json").read_text())["machine"]

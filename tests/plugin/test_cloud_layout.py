"""Clouds stored flat (`lerobot_kanweflow.cloud_layout`): the converter of (N, D) datasets, and a policy
trained on a flat dataset seeing exactly what it sees on the same data stored (N, D)."""

import hashlib
import json

import draccus
import pyarrow.parquet as pq
import pytest
import torch
from synthetic_dataset import write_synthetic_dataset
from tiny_policy import TINY_POLICY_KWARGS

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors

from benchmarks.speed import data_path
from lerobot_kanweflow import KANWeFlowConfig, cloud_layout
from lerobot_kanweflow.cloud_layout import flatten_cloud_dataset, recorded_cloud_shape
from lerobot_kanweflow.scripts.kanweflow_flatten_clouds import FlattenCloudsConfig, flatten_main

CLOUD = "observation.pointcloud"
POINTS = 16


def _tree_digest(root):
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    """The same content written (N, 3) and flat, and the (N, 3) one converted."""
    tmp = tmp_path_factory.mktemp("layouts")
    content = {"num_episodes": 3, "episode_length": 6, "num_points": POINTS, "seed": 3}
    old = write_synthetic_dataset(tmp / "old", **content)
    flat = write_synthetic_dataset(tmp / "flat", flat_clouds=True, **content)
    digest = _tree_digest(old)
    converted = flatten_cloud_dataset(old, tmp / "converted")
    assert _tree_digest(old) == digest  # the source is only read
    return old, flat, converted


def test_the_converted_dataset_yields_the_same_clouds_frame_for_frame(layouts):
    old, _, converted = layouts
    before, after = LeRobotDataset("local/old", root=old), LeRobotDataset("local/converted", root=converted)
    assert recorded_cloud_shape(after.meta.features[CLOUD]) == (POINTS, 3)
    assert after.num_frames == before.num_frames == 18
    for index in range(before.num_frames):
        original, flat = before[index], after[index]
        assert flat[CLOUD].shape == (POINTS * 3,)
        torch.testing.assert_close(flat[CLOUD].reshape(POINTS, 3), original[CLOUD], rtol=0, atol=0)
        for key in ("observation.state", "action", "episode_index", "frame_index", "index"):
            torch.testing.assert_close(flat[key], original[key], rtol=0, atol=0)


def test_the_converted_dataset_is_the_one_the_recorder_writes_flat(layouts):
    """Every table, the info and the statistics (per episode and pooled) equal a dataset written flat."""
    _, flat, converted = layouts
    assert json.loads((converted / "meta/info.json").read_text()) == json.loads(
        (flat / "meta/info.json").read_text()
    )
    assert json.loads((converted / "meta/stats.json").read_text()) == json.loads(
        (flat / "meta/stats.json").read_text()
    )
    files = sorted(p.relative_to(flat) for p in flat.rglob("*.parquet"))
    assert files == sorted(p.relative_to(converted) for p in converted.rglob("*.parquet"))
    assert len(files) >= 3  # data, episodes, tasks
    for path in files:
        assert pq.read_table(converted / path).equals(pq.read_table(flat / path)), path
        assert (
            pq.ParquetFile(converted / path).metadata.num_row_groups
            == pq.ParquetFile(flat / path).metadata.num_row_groups
        )


def test_a_conversion_failing_midway_leaves_the_source_and_no_output(layouts, tmp_path, monkeypatch):
    old, _, _ = layouts
    digest = _tree_digest(old)

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(cloud_layout, "_write_episode_stats", fail)
    with pytest.raises(OSError, match="disk full"):
        flatten_cloud_dataset(old, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []  # neither the output nor its scratch folder
    assert _tree_digest(old) == digest


def test_the_converter_refuses_an_existing_output_an_output_inside_the_source_a_flat_source_and_no_cloud(
    layouts, tmp_path
):
    old, flat, _ = layouts
    (tmp_path / "taken").mkdir()
    with pytest.raises(FileExistsError, match="taken exists"):
        flatten_main(
            draccus.parse(FlattenCloudsConfig, args=[f"--root={old}", f"--output_root={tmp_path / 'taken'}"])
        )
    with pytest.raises(ValueError, match="lies inside --root"):
        flatten_cloud_dataset(old, old / "converted")
    with pytest.raises(ValueError, match="stored flat already"):
        flatten_cloud_dataset(flat, tmp_path / "out")
    with pytest.raises(ValueError, match="has no `observation.images.front`"):
        flatten_cloud_dataset(old, tmp_path / "out", key="observation.images.front")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


def test_a_cloud_feature_whose_layout_contradicts_its_shape_is_refused_by_name():
    with pytest.raises(
        ValueError, match=r"`observation.pointcloud` has shape \(48,\) but info.cloud_shape=\[16, 2\]"
    ):
        recorded_cloud_shape({"dtype": "float32", "shape": [48], "info": {"cloud_shape": [16, 2]}})
    with pytest.raises(
        ValueError, match=r"`observation.pointcloud` has shape \(48,\) and no info.cloud_shape"
    ):
        recorded_cloud_shape({"dtype": "float32", "shape": [48]})


def _training_batch_and_loss(root, repo_id):
    """What `lerobot-train` builds from the dataset: the policy (make_policy with the dataset's metadata),
    its preprocessor from the dataset's statistics, a batch of its training dataset preprocessed, and the loss."""
    torch.manual_seed(0)
    config = KANWeFlowConfig(**TINY_POLICY_KWARGS)
    dataset = data_path.training_dataset(root, config)
    policy = make_policy(config, ds_meta=dataset.meta)
    preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    batch = preprocessor(next(iter(torch.utils.data.DataLoader(dataset, batch_size=6, shuffle=False))))
    torch.manual_seed(1)
    loss, _ = policy.forward(batch)
    return policy.config, batch, loss


def test_a_policy_trains_on_a_flat_dataset_as_on_the_same_data_stored_n_by_3(layouts):
    old, flat, _ = layouts
    old_config, old_batch, old_loss = _training_batch_and_loss(old, "local/old")
    flat_config, flat_batch, flat_loss = _training_batch_and_loss(flat, "local/flat")
    assert (
        tuple(flat_config.input_features[CLOUD].shape)
        == tuple(old_config.input_features[CLOUD].shape)
        == (POINTS, 3)
    )
    assert flat_batch[CLOUD].shape == (6, 2, POINTS, 3)  # batch, n_obs_steps, points, xyz
    for key in (CLOUD, "observation.state", "action"):
        torch.testing.assert_close(flat_batch[key], old_batch[key], rtol=0, atol=1e-6, msg=key)
    # The cloud normalised per coordinate with the same statistics: within [-1, 1] over the whole dataset.
    assert flat_batch[CLOUD].abs().max() <= 1 + 1e-6
    torch.testing.assert_close(flat_loss, old_loss, rtol=1e-5, atol=1e-6)


def test_input_features_given_with_the_stored_flat_shape_become_n_by_d():
    """`lerobot-train --policy.input_features=...` copied from a flat dataset's info (benchmarks.arms does)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_kanweflow.cloud_layout import flat_cloud_feature

    config = KANWeFlowConfig(**TINY_POLICY_KWARGS)
    config.input_features = {CLOUD: PolicyFeature(FeatureType.STATE, (POINTS * 3,))}
    config.set_dataset_feature_metadata({CLOUD: flat_cloud_feature((POINTS, 3))})
    assert config.input_features[CLOUD] == PolicyFeature(FeatureType.STATE, (POINTS, 3))
    config.set_dataset_feature_metadata({CLOUD: {"dtype": "float32", "shape": (POINTS, 3), "names": None}})
    assert config.input_features[CLOUD].shape == (POINTS, 3)
    config.input_features = {CLOUD: PolicyFeature(FeatureType.STATE, (POINTS * 3,))}
    with pytest.raises(
        ValueError, match=r"`observation.pointcloud` has shape \(48,\) but info.cloud_shape=\[16, 6\]"
    ):
        config.set_dataset_feature_metadata(
            {CLOUD: {"dtype": "float32", "shape": (48,), "info": {"cloud_shape": [16, 6]}}}
        )

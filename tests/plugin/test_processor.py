"""Processors: per-coordinate cloud normalisation, state/action min-max, save/load round trip."""

import json

import numpy as np
import pytest
import torch

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import (
    batch_to_transition,
    policy_action_to_transition,
    transition_to_batch,
    transition_to_policy_action,
)

from lerobot_kanweflow import KANWeFlowConfig, make_kanweflow_pre_post_processors
from lerobot_kanweflow.processor_kanweflow import pointcloud_stats_per_coordinate


def _raw_data(seed=0, frames=50, points=32):
    rng = np.random.default_rng(seed)
    scale = np.array([1.0, 5.0, 0.1])
    offset = np.array([0.0, -2.0, 3.0])
    cloud = rng.normal(size=(frames, points, 3)) * scale + offset
    state = rng.uniform(-3, 7, size=(frames, 5))
    action = rng.uniform(-0.5, 2.0, size=(frames, 2))
    return cloud, state, action


def _per_slot_stats(x):
    """What LeRobot computes for an (N, D) feature: reduction over frames only."""
    return {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}


@pytest.mark.parametrize("stored", ["per_slot", "flat"])
def test_folded_stats_equal_stats_over_frames_and_points(stored):
    """Per point slot (N, 3), or per value of a cloud stored flat (3N,), point after point."""
    cloud, _, _ = _raw_data()
    stats = _per_slot_stats(cloud if stored == "per_slot" else cloud.reshape(len(cloud), -1))
    folded = pointcloud_stats_per_coordinate(stats, point_dim=3)
    flat = cloud.reshape(-1, 3)
    np.testing.assert_allclose(folded["min"], flat.min(0), rtol=1e-6)
    np.testing.assert_allclose(folded["max"], flat.max(0), rtol=1e-6)
    np.testing.assert_allclose(folded["mean"], flat.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(folded["std"], flat.std(0), rtol=1e-5)


def test_stats_that_do_not_fold_into_the_clouds_coordinates_are_refused_by_name():
    cloud, _, _ = _raw_data(points=5)
    for stats in (_per_slot_stats(cloud.reshape(len(cloud), -1)[:, :14]), _per_slot_stats(cloud[..., :2])):
        with pytest.raises(
            ValueError, match=r"`observation.pointcloud` statistics have shape \((14,|5, 2)\)"
        ):
            pointcloud_stats_per_coordinate(stats, point_dim=3)


def _config(points=32):
    cfg = KANWeFlowConfig(device="cpu")
    cfg.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (5,)),
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, (points, 3)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (2,))}
    return cfg


def _stats():
    cloud, state, action = _raw_data()
    return {
        "observation.pointcloud": _per_slot_stats(cloud),
        "observation.state": _per_slot_stats(state),
        "action": _per_slot_stats(action),
    }, (cloud, state, action)


def test_preprocessor_normalises_cloud_per_coordinate_and_state_min_max():
    stats, (cloud, state, _) = _stats()
    pre, _ = make_kanweflow_pre_post_processors(_config(), stats)
    frame = {
        "observation.pointcloud": torch.tensor(cloud[3], dtype=torch.float32),
        "observation.state": torch.tensor(state[3], dtype=torch.float32),
    }
    out = pre(frame)
    flat = cloud.reshape(-1, 3)
    lo, hi = flat.min(0), flat.max(0)
    expected_cloud = 2 * (cloud[3] - lo) / (hi - lo) - 1
    np.testing.assert_allclose(out["observation.pointcloud"][0].numpy(), expected_cloud, rtol=1e-4, atol=1e-5)
    expected_state = 2 * (state[3] - state.min(0)) / (state.max(0) - state.min(0)) - 1
    np.testing.assert_allclose(out["observation.state"][0].numpy(), expected_state, rtol=1e-4, atol=1e-5)
    # Every normalised coordinate of every training cloud lies in [-1, 1].
    all_out = pre({"observation.pointcloud": torch.tensor(cloud, dtype=torch.float32)})[
        "observation.pointcloud"
    ]
    assert all_out.min() >= -1 - 1e-5 and all_out.max() <= 1 + 1e-5
    assert not torch.equal(frame["observation.pointcloud"], out["observation.pointcloud"][0])  # input kept


def test_postprocessor_unnormalises_actions():
    stats, (_, _, action) = _stats()
    _, post = make_kanweflow_pre_post_processors(_config(), stats)
    normalised = torch.tensor([[-1.0, 1.0], [0.0, 0.5]])
    lo, hi = action.min(0), action.max(0)
    expected = (normalised.numpy() + 1) / 2 * (hi - lo) + lo
    np.testing.assert_allclose(post(normalised).numpy(), expected, rtol=1e-5)


def test_processors_save_and_load_with_identical_outputs(tmp_path):
    stats, (cloud, state, _) = _stats()
    pre, post = make_kanweflow_pre_post_processors(_config(), stats)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    pre2 = PolicyProcessorPipeline.from_pretrained(
        tmp_path,
        config_filename="policy_preprocessor.json",
        to_transition=batch_to_transition,
        to_output=transition_to_batch,
    )
    post2 = PolicyProcessorPipeline.from_pretrained(
        tmp_path,
        config_filename="policy_postprocessor.json",
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    frame = {
        "observation.pointcloud": torch.tensor(cloud[7], dtype=torch.float32),
        "observation.state": torch.tensor(state[7], dtype=torch.float32),
    }
    a, b = pre(dict(frame)), pre2(dict(frame))
    for key in frame:
        assert torch.equal(a[key], b[key]), key
    action = torch.rand(3, 2) * 2 - 1
    assert torch.equal(post(action), post2(action))


def test_cloud_with_wrong_point_dimension_is_refused_by_the_normaliser():
    stats, _ = _stats()
    pre, _ = make_kanweflow_pre_post_processors(_config(), stats)
    with pytest.raises(ValueError, match="observation.pointcloud"):
        pre({"observation.pointcloud": torch.zeros(32, 4), "observation.state": torch.zeros(5)})


def test_a_cloud_stored_flat_is_preprocessed_as_the_same_cloud_n_by_3():
    """A flat dataset's per-value statistics and flat clouds give what the (N, 3) ones give."""
    stats, (cloud, state, _) = _stats()
    flat_stats = {**stats, "observation.pointcloud": _per_slot_stats(cloud.reshape(len(cloud), -1))}
    pre, _ = make_kanweflow_pre_post_processors(_config(), stats)
    flat_pre, _ = make_kanweflow_pre_post_processors(_config(), flat_stats)
    batch = torch.tensor(cloud[:6], dtype=torch.float32).reshape(3, 2, 32, 3)  # (B, n_obs_steps, N, 3)
    expected = pre({"observation.pointcloud": batch})["observation.pointcloud"]
    got = flat_pre({"observation.pointcloud": batch.reshape(3, 2, 96)})["observation.pointcloud"]
    torch.testing.assert_close(got, expected)
    # A single flat frame, and (N, 3) clouds (an env's) through the flat dataset's pipeline.
    frame = {
        "observation.pointcloud": torch.tensor(cloud[3], dtype=torch.float32),
        "observation.state": torch.zeros(5),
    }
    single = flat_pre({**frame, "observation.pointcloud": frame["observation.pointcloud"].reshape(-1)})
    torch.testing.assert_close(single["observation.pointcloud"], pre(dict(frame))["observation.pointcloud"])
    torch.testing.assert_close(
        flat_pre({"observation.pointcloud": batch})["observation.pointcloud"], expected
    )


def test_a_saved_preprocessor_reads_flat_clouds_with_the_steps_checkpoints_already_have(tmp_path):
    """No new step: a checkpoint saved before the flat layout, with the same steps, reads flat batches."""
    stats, (cloud, _, _) = _stats()
    pre, _ = make_kanweflow_pre_post_processors(_config(), stats)
    pre.save_pretrained(tmp_path)
    steps = json.loads((tmp_path / "policy_preprocessor.json").read_text())["steps"]
    shape_check = next(step for step in steps if step["registry_name"] == "kanweflow_observation_shape_check")
    assert set(shape_check["config"]) == {"shapes", "image_keys"}
    loaded = PolicyProcessorPipeline.from_pretrained(
        tmp_path,
        config_filename="policy_preprocessor.json",
        to_transition=batch_to_transition,
        to_output=transition_to_batch,
    )
    batch = torch.tensor(cloud[:4], dtype=torch.float32).reshape(2, 2, 32, 3)
    expected = pre({"observation.pointcloud": batch})["observation.pointcloud"]
    got = loaded({"observation.pointcloud": batch.reshape(2, 2, 96)})["observation.pointcloud"]
    torch.testing.assert_close(got, expected)

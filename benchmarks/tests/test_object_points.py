"""`python -m benchmarks.diagnostics.object_points`: cloud points near a Meta-World task's object."""

import functools

import numpy as np
import pytest

pytest.importorskip("metaworld")

from benchmarks.diagnostics import object_points  # noqa: E402


def test_counts_span_none_to_every_point():
    # Closed bounds: a radius wider than the workspace holds every point of every frame, a vanishing one none.
    everything = object_points.object_point_counts(
        "push-wall-v3", 64, episodes=1, episode_length=3, radius=100.0
    )
    nothing = object_points.object_point_counts("push-wall-v3", 64, episodes=1, episode_length=3, radius=1e-9)
    counted = ("per_frame", "at_reset", "distinct")
    assert {k: everything[k] for k in counted} == {
        "per_frame": [64, 64, 64],
        "at_reset": [64],
        "distinct": [64, 64, 64],
    }
    assert {k: nothing[k] for k in counted} == {
        "per_frame": [0, 0, 0],
        "at_reset": [0],
        "distinct": [64, 64, 64],
    }
    # A band taller than the scene holds the whole cloud.
    tall = object_points.object_point_counts(
        "push-wall-v3", 64, episodes=1, episode_length=1, radius=0.03, band=100.0
    )
    assert tall["densest_band_at_reset"] == [1.0]


def test_the_whole_crop_holds_the_sampled_object_points_and_all_of_them_in_a_cloud_of_every_pixel():
    sampled = object_points.object_point_counts(
        "push-wall-v3", 256, episodes=2, episode_length=1, radius=0.03
    )
    every_pixel = object_points.object_point_counts(
        "push-wall-v3", 128 * 128, episodes=2, episode_length=1, radius=0.03
    )
    assert sampled["in_crop_at_reset"] == every_pixel["in_crop_at_reset"] == every_pixel["at_reset"]
    assert all(
        0 < n < whole for n, whole in zip(sampled["at_reset"], sampled["in_crop_at_reset"], strict=True)
    )


def test_densest_height_share_is_the_largest_fraction_in_any_band():
    heights = np.array([0.10, 0.0, 0.02, 0.01, 0.5])
    assert object_points.densest_height_share(heights, 0.025) == 3 / 5  # 0, 0.01, 0.02
    assert object_points.densest_height_share(heights, 0.02) == 2 / 5  # [h, h + band) is half-open
    assert object_points.densest_height_share(heights, 1.0) == 1.0
    assert object_points.densest_height_share(np.array([]), 0.025) == 0.0


def test_repeated_points_count_once(monkeypatch):
    # A cloud larger than its crop repeats points: a 64-point cloud made of 16 points, each 4 times.
    from lerobot_kanweflow.envs.metaworld_pointcloud import MetaworldPointCloudEnv

    observation = MetaworldPointCloudEnv.observation

    def repeated(self):
        obs = observation(self)
        obs["pointcloud"] = np.tile(obs["pointcloud"][:16], (4, 1))
        return obs

    monkeypatch.setattr(MetaworldPointCloudEnv, "observation", repeated)
    counts = object_points.object_point_counts("push-wall-v3", 64, episodes=1, episode_length=1, radius=100.0)
    assert {k: counts[k] for k in ("per_frame", "at_reset", "distinct")} == {
        "per_frame": [16],
        "at_reset": [16],
        "distinct": [16],
    }


def test_the_puck_is_in_the_cloud_and_more_points_find_more_of_it():
    small = object_points.object_point_counts("push-wall-v3", 256, episodes=1, episode_length=1, radius=0.03)
    large = object_points.object_point_counts("push-wall-v3", 1024, episodes=1, episode_length=1, radius=0.03)
    assert 0 < small["at_reset"][0] < large["at_reset"][0] < 1024


def test_a_crop_floor_above_sweep_intos_platform_or_the_default_cloud_puts_more_of_the_points_on_the_puck():
    # sweep-into-v3's puck lies on a raised platform (top near z = 0.05) that the crop box alone keeps;
    # without it (a floor above it, or the default cloud without its support planes) the same number of
    # points is drawn from the rest of the scene.
    counts = functools.partial(
        object_points.object_point_counts, "sweep-into-v3", 1024, episodes=1, episode_length=1, radius=0.03
    )
    plain = counts(support_planes="keep")
    cropped = counts(crop_min=(-0.68, 0.22, 0.065), support_planes="keep")
    default = counts()
    assert cropped["distinct"] == plain["distinct"] == [1024]
    assert cropped["at_reset"][0] > 2 * plain["at_reset"][0] > 0
    assert default["at_reset"][0] > 2 * plain["at_reset"][0]
    # Most of the plain crop's cloud is the platform; push-wall-v3's table scene spreads over heights.
    push_wall = object_points.object_point_counts(
        "push-wall-v3", 1024, episodes=1, episode_length=1, radius=0.03
    )
    assert plain["densest_band_at_reset"][0] > 0.6 > 0.3 > push_wall["densest_band_at_reset"][0]
    assert cropped["densest_band_at_reset"][0] < 0.6 and default["densest_band_at_reset"][0] < 0.6
    with pytest.raises(SystemExit, match="--crop_min"):
        object_points.main(["--tasks=sweep-into-v3", "--crop_min=0,0.2"])
    with pytest.raises(SystemExit):
        object_points.main(["--tasks=sweep-into-v3", "--support_planes=drop"])


def test_the_cli_counts_under_the_crop_it_is_given_with_a_checkpoint(tmp_path):
    from tiny_policy import POINTS, save_checkpoint

    save_checkpoint(tmp_path)
    crop = (-0.68, 0.22, 0.065)
    reference = object_points.object_point_counts(
        "sweep-into-v3", POINTS, 1, 1, radius=0.05, crop_min=crop, support_planes="keep"
    )
    plain = object_points.object_point_counts(
        "sweep-into-v3", POINTS, 1, 1, radius=0.05, support_planes="keep"
    )
    assert reference["at_reset"] != plain["at_reset"]
    rows = object_points.main(
        [
            "--tasks=sweep-into-v3",
            f"--points={POINTS}",
            "--episodes=1",
            "--episode_length=1",
            "--radius=0.05",
            "--crop_min=-0.68,0.22,0.065",
            "--support_planes=keep",
            f"--checkpoint={tmp_path}",
        ]
    )
    assert rows[0]["at_reset"] == reference["at_reset"] and "won_median" in rows[0]


def test_cli_prints_a_row_per_task_and_size(capsys):
    rows = object_points.main(
        ["--tasks=push-wall-v3", "--points=64,128", "--episodes=1", "--episode_length=2"]
    )
    assert [(r["task"], r["points"]) for r in rows] == [("push-wall-v3", 64), ("push-wall-v3", 128)]
    assert capsys.readouterr().out.count("| push-wall-v3 |") == 2
    with pytest.raises(SystemExit, match="--points"):
        object_points.main(["--points=many"])


def test_the_encoders_winners_are_the_argmax_of_its_point_mlp_on_the_normalised_cloud(tmp_path):
    from tiny_policy import POINTS, save_checkpoint

    policy = save_checkpoint(tmp_path)
    winners, channels = object_points.encoder_channel_winners(tmp_path)
    assert channels == policy.config.pointcloud_hidden_dims[-1]
    cloud = np.random.default_rng(0).uniform(-0.5, 0.5, (POINTS, 3)).astype(np.float32)
    observation = {"agent_pos": np.zeros(9, np.float32), "pointcloud": cloud}
    # The reference: stats() normalise the cloud from [-0.5, 0.5] to [-1, 1], then a plain loop over channels.
    import torch

    with torch.no_grad():
        features = policy.acting_model.observation_encoder.pointcloud_encoder.point_mlp(
            torch.from_numpy(2 * cloud)
        )
    expected = [max(range(POINTS), key=lambda i: features[i, c].item()) for c in range(channels)]
    assert winners(observation).tolist() == expected


def test_every_channel_is_won_on_the_object_when_the_object_holds_every_point(tmp_path):
    from tiny_policy import POINTS, save_checkpoint

    save_checkpoint(tmp_path)
    winners, channels = object_points.encoder_channel_winners(tmp_path)
    everything = object_points.object_point_counts(
        "push-wall-v3", POINTS, 1, 2, radius=100.0, channel_winners=winners
    )
    nothing = object_points.object_point_counts(
        "push-wall-v3", POINTS, 1, 2, radius=1e-9, channel_winners=winners
    )
    assert everything["channels_won"] == [channels, channels] and nothing["channels_won"] == [0, 0]
    rows = object_points.main(
        [
            "--tasks=push-wall-v3",
            f"--points={POINTS}",
            "--episodes=1",
            "--episode_length=2",
            f"--checkpoint={tmp_path}",
            "--radius=100",
        ]
    )
    assert rows[0]["won_median"] == channels and rows[0]["won_none"] == 0.0
    with pytest.raises(SystemExit, match="one task"):
        object_points.main(["--tasks=push-wall-v3,sweep-into-v3", f"--checkpoint={tmp_path}"])


def test_a_colour_policy_reads_colour_clouds_and_counts_by_position(tmp_path):
    import torch
    from tiny_policy import POINTS, make_config, stats

    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_kanweflow import KANWeFlowPolicy
    from lerobot_kanweflow.processor_kanweflow import make_kanweflow_pre_post_processors

    config = make_config()
    config.input_features["observation.pointcloud"] = PolicyFeature(FeatureType.STATE, (POINTS, 6))
    colour_stats = stats()
    colour_stats["observation.pointcloud"] = {
        k: torch.cat([v, v], dim=-1) for k, v in colour_stats["observation.pointcloud"].items()
    }
    for artefact in (KANWeFlowPolicy(config), *make_kanweflow_pre_post_processors(config, colour_stats)):
        artefact.save_pretrained(tmp_path)
    winners, channels = object_points.encoder_channel_winners(tmp_path)
    counts = object_points.object_point_counts(
        "push-wall-v3", POINTS, 1, 2, radius=100.0, channel_winners=winners, use_rgb=True
    )
    assert counts["channels_won"] == [channels, channels] and counts["per_frame"] == [POINTS, POINTS]

"""`kanweflow-set-calibration`: a cloud checkpoint acting from depth frames, a depth checkpoint re-calibrated.

References: the input checkpoint's own files (weights, normaliser statistics, byte for byte), the
env's own cloud and its uncropped back-projection of MuJoCo's metric depth for the same simulator
state, and the calibration files the tests write.
"""

import hashlib
import json
import logging
import sys

import numpy as np
import pytest
import torch
from deploy_helpers import (
    DEPTH_KEY,
    SIM_IMAGE_SIZE,
    SIM_POINTS,
    depth_checkpoint,
    env_cloud_checkpoint,
    robot_calibration_file,
    sim_robot_config,
)
from safetensors.torch import load_file

from lerobot_kanweflow.checkpoint_calibration import set_calibration
from lerobot_kanweflow.depth.calibration import CalibrationError, parse_calibration
from lerobot_kanweflow.depth.processor import DepthToPointCloudStep

pytest.importorskip("metaworld")

CLOUD_NORMALIZER = "kanweflow_pointcloud_normalizer"


def digest(directory) -> dict[str, str]:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(directory.iterdir()) if p.is_file()
    }


def steps(checkpoint) -> list[dict]:
    return json.loads((checkpoint / "policy_preprocessor.json").read_text())["steps"]


def state_file(checkpoint, registry_name: str) -> dict[str, torch.Tensor]:
    (step,) = [s for s in steps(checkpoint) if s["registry_name"] == registry_name]
    return load_file(str(checkpoint / step["state_file"]))


def robot_calibration() -> dict:
    return json.loads(robot_calibration_file().read_text())


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """The env-cloud checkpoint with the robot's calibration, and the digest of the input before the command."""
    source = env_cloud_checkpoint()
    before = digest(source)
    output = set_calibration(
        source, robot_calibration_file(), tmp_path_factory.mktemp("set_calibration") / "converted"
    )
    return source, before, output


def test_a_cloud_checkpoint_reads_depth_and_keeps_its_network_and_cloud_normaliser(converted):
    source, before, output = converted
    assert digest(source) == before  # the input is only read
    config = json.loads((output / "config.json").read_text())
    assert set(config["input_features"]) == {"observation.state", DEPTH_KEY}
    assert config["input_features"][DEPTH_KEY]["shape"] == [1, SIM_IMAGE_SIZE, SIM_IMAGE_SIZE]
    assert config["depth"]["calibration"] == parse_calibration(robot_calibration()).to_dict()
    assert config["depth"]["num_points"] == SIM_POINTS and config["depth"]["use_rgb"] is False
    assert digest(output)["model.safetensors"] == before["model.safetensors"]
    assert "train_config.json" not in digest(output)

    names = [s["registry_name"] for s in steps(output)]
    assert (
        names
        == [s["registry_name"] for s in steps(source)][:5] + ["kanweflow_depth_to_pointcloud"] + names[6:]
    )
    assert names[4] == "device_processor"  # where training puts the depth step: on the policy's device
    depth_step = steps(output)[5]["config"]
    assert depth_step["calibration"] == config["depth"]["calibration"]
    assert (depth_step["num_points"], depth_step["sampling"], depth_step["use_rgb"]) == (
        SIM_POINTS,
        "fps",
        False,
    )
    shapes = next(s for s in steps(output) if s["registry_name"] == "kanweflow_observation_shape_check")[
        "config"
    ]
    assert shapes["shapes"] == {"observation.state": [9], DEPTH_KEY: [1, SIM_IMAGE_SIZE, SIM_IMAGE_SIZE]}
    for registry_name in (CLOUD_NORMALIZER, "normalizer_processor"):
        trained, kept = state_file(source, registry_name), state_file(output, registry_name)
        assert kept.keys() == trained.keys()
        assert all(torch.equal(kept[k], trained[k]) for k in trained)


def chamfer_mm(a: torch.Tensor, b: torch.Tensor) -> float:
    """Symmetric Chamfer distance (mean nearest-neighbour distance both ways, averaged), mm."""
    distances = torch.cdist(a.double(), b.double())
    return float((distances.min(1).values.mean() + distances.min(0).values.mean()) / 2 * 1000)


def test_its_preprocessor_turns_the_robots_depth_frame_into_the_envs_cloud(converted, tmp_path):
    """For the same simulator state, the converted preprocessor's cloud (from the uint16 mm frame, as
    `lerobot-rollout` hands it over, un-normalised with the training stats) against the env's cloud.

    The env builds its cloud with the depth step's own pipeline from the same millimetre frame, so
    the two are the same FPS sample, up to the float rounding of normalising and un-normalising.
    Looser checks that hold for any sample of the scene: any point the env could have sampled lies
    within the env cloud's covering radius r (the largest distance from an in-box point to the env's
    cloud), so the tolerance on the Chamfer distance is r; and every point of the cloud lies within
    1 mm of a pixel of MuJoCo's metric depth back-projected (rounding to the millimetre moves a point
    by at most 0.5 mm along its ray, times the ray's length over its depth, < 1.1 here).
    """
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.utils import prepare_observation_for_inference
    from lerobot.robots import make_robot_from_config
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    from lerobot_kanweflow import KANWeFlowConfig
    from lerobot_kanweflow.depth.pointcloud import back_project, inside_box

    _, _, output = converted
    config = KANWeFlowConfig.from_pretrained(output)
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(output))
    stats = state_file(output, CLOUD_NORMALIZER)
    low, span = stats["min"].double(), (stats["max"] - stats["min"]).double()

    robot = make_robot_from_config(sim_robot_config(tmp_path, pointcloud=True))
    robot.connect()
    try:
        features = hw_to_dataset_features(robot.observation_features, "observation")
        for _ in range(3):
            obs = robot.get_observation()
            batch = prepare_observation_for_inference(
                build_dataset_frame(features, obs, "observation"), torch.device("cpu")
            )
            normalised = preprocessor(batch)["observation.pointcloud"][0]
            assert normalised.shape == (SIM_POINTS, 3)
            cloud = (normalised.double() + 1) / 2 * span + low

            env_cloud = torch.from_numpy(obs["pointcloud"]).double()
            torch.testing.assert_close(cloud, env_cloud, rtol=0, atol=1e-5)
            calibration = parse_calibration(robot.depth_calibration())
            depth_m = torch.from_numpy(robot._camera.render_depth(robot._env.sawyer_env.data))[None]
            pixels = back_project(depth_m, calibration.cameras[0])[0].double()
            in_box = pixels[inside_box(pixels, calibration.crop_min, calibration.crop_max)]
            covering_radius_mm = float(torch.cdist(in_box, env_cloud).min(1).values.max()) * 1000
            assert chamfer_mm(cloud, env_cloud) <= covering_radius_mm, (
                chamfer_mm(cloud, env_cloud),
                covering_radius_mm,
            )
            nearest_pixel = torch.cdist(cloud, pixels).min(1).values
            assert float(nearest_pixel.max()) < 1e-3, float(nearest_pixel.max())
            for _ in range(15):  # move the arm: another scene
                robot.send_action({"x.vel": 0.6, "y.vel": 0.4, "z.vel": -0.3, "gripper.pos": 1.0})
    finally:
        robot.disconnect()


def test_a_crop_box_that_cuts_the_training_clouds_is_warned_about(tmp_path, caplog):
    calibration = robot_calibration()
    with caplog.at_level(logging.WARNING):
        set_calibration(env_cloud_checkpoint(), calibration, tmp_path / "same_box")
    assert "crop box" not in caplog.text  # the env's box: its clouds lie inside
    caplog.clear()
    calibration["crop_max"] = [calibration["crop_max"][0], calibration["crop_max"][1], 0.05]
    with caplog.at_level(logging.WARNING):
        set_calibration(env_cloud_checkpoint(), calibration, tmp_path / "low_box")
    assert "cuts away" in caplog.text and "z: the training clouds reach" in caplog.text, caplog.text


def test_recalibrating_a_depth_checkpoint_replaces_both_copies_and_nothing_else(tmp_path):
    source = depth_checkpoint()
    calibration = robot_calibration()
    camera = calibration["cameras"]["corner2"]
    camera["camera_to_base"][0][3] += 0.02  # the camera moved 2 cm along x
    camera["max_depth_m"] = 1.7
    output = set_calibration(source, calibration, tmp_path / "moved", config=None)
    expected = parse_calibration(calibration).to_dict()
    old_config, new_config = (json.loads((d / "config.json").read_text()) for d in (source, output))
    assert new_config["depth"]["calibration"] == expected

    def without_calibration(config):
        return {**config, "depth": {**config["depth"], "calibration": None}}

    assert without_calibration(new_config) == without_calibration(old_config)
    old_steps, new_steps = steps(source), steps(output)
    for old, new in zip(old_steps, new_steps, strict=True):
        if new["registry_name"] == "kanweflow_depth_to_pointcloud":
            assert new["config"]["calibration"] == expected
            new, old = (
                {**new, "config": {**new["config"], "calibration": None}},
                {**old, "config": {**old["config"], "calibration": None}},
            )
        assert new == old
    old_files, new_files = digest(source), digest(output)
    for name in ("model.safetensors", *(s["state_file"] for s in old_steps if "state_file" in s)):
        assert new_files[name] == old_files[name]


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda c: c.__setitem__("crop_min", [-0.5, 0.22, 0.005]), "crop_min"),
        (lambda c: c["cameras"]["corner2"].update(width=64, height=64, cx=31.5, cy=31.5), "width"),
        (lambda c: c.__setitem__("cameras", {"front": c["cameras"]["corner2"]}), "list of cameras"),
    ],
    ids=["crop box", "image size", "camera name"],
)
def test_a_recalibration_that_would_break_the_normaliser_or_the_inputs_is_refused(tmp_path, change, message):
    calibration = robot_calibration()
    change(calibration)
    with pytest.raises(CalibrationError, match=message):
        set_calibration(depth_checkpoint(), calibration, tmp_path / "out")
    assert not (tmp_path / "out").exists() and list(tmp_path.iterdir()) == []


def test_the_command_refuses_an_existing_output_and_changes_to_the_trained_policy(tmp_path, monkeypatch):
    from lerobot_kanweflow.scripts import kanweflow_set_calibration as command

    existing = tmp_path / "existing"
    existing.mkdir()
    with pytest.raises(FileExistsError, match="--output"):
        set_calibration(env_cloud_checkpoint(), robot_calibration_file(), existing)
    assert list(existing.iterdir()) == []

    def run_command(*flags):
        monkeypatch.setattr(
            sys,
            "argv",
            [
                "kanweflow-set-calibration",
                f"--policy.path={env_cloud_checkpoint()}",
                f"--calibration={robot_calibration_file()}",
                *flags,
            ],
        )
        return command.set_calibration_main()

    with pytest.raises(ValueError, match=r"not \['horizon'\]"):
        run_command(f"--output={tmp_path / 'longer'}", "--policy.horizon=8")
    output = run_command(f"--output={tmp_path / 'random'}", "--policy.depth.sampling=random")
    (depth_step,) = [s for s in steps(output) if s["registry_name"] == "kanweflow_depth_to_pointcloud"]
    assert depth_step["config"]["sampling"] == "random"
    assert json.loads((output / "config.json").read_text())["pretrained_path"] is None


def test_coloured_cloud_checkpoints_need_an_rgb_camera_per_depth_camera(tmp_path):
    """A (N, 6) cloud checkpoint built in-process: its colours must come from pixel-aligned RGB images."""
    from tiny_policy import TINY_POLICY_KWARGS

    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy
    from lerobot_kanweflow.processor_kanweflow import make_kanweflow_pre_post_processors

    config = KANWeFlowConfig(
        **TINY_POLICY_KWARGS,
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (9,)),
            "observation.pointcloud": PolicyFeature(FeatureType.STATE, (16, 6)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    )
    checkpoint = tmp_path / "rgb_cloud"
    KANWeFlowPolicy(config).save_pretrained(checkpoint)
    stats = {"observation.pointcloud": {"min": np.zeros(6), "max": np.ones(6)}}
    for pipeline in make_kanweflow_pre_post_processors(config, stats):
        pipeline.save_pretrained(checkpoint)

    calibration = robot_calibration()
    calibration["cameras"]["corner2"]["rgb_key"] = None
    with pytest.raises(CalibrationError, match="rgb_key"):
        set_calibration(checkpoint, calibration, tmp_path / "no_colour")
    output = set_calibration(checkpoint, robot_calibration(), tmp_path / "coloured")
    new_config = json.loads((output / "config.json").read_text())
    rgb_key = robot_calibration()["cameras"]["corner2"]["rgb_key"]
    assert new_config["input_features"][rgb_key]["shape"] == [3, SIM_IMAGE_SIZE, SIM_IMAGE_SIZE]
    assert new_config["depth"]["use_rgb"] is True and new_config["depth"]["num_points"] == 16
    step = DepthToPointCloudStep(
        **dict(
            next(s for s in steps(output) if s["registry_name"] == "kanweflow_depth_to_pointcloud")[
                "config"
            ].items()
        )
    )
    assert step.use_rgb and step.point_dim == 6

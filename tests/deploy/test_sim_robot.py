"""The simulated Meta-World robot: LeRobot's robot API, the depth-camera layout, units, calibration."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from lerobot.robots import RobotConfig, make_robot_from_config

from lerobot_kanweflow.robots import MetaworldSimRobotConfig
from lerobot_kanweflow.robots.metaworld_sim_robot import ACTION_NAMES, STATE_NAMES

pytest.importorskip("metaworld")

from deploy_helpers import SIM_CAMERA, SIM_IMAGE_SIZE, SIM_POINTS, sim_robot_config  # noqa: E402

DEPTH_KEY = f"{SIM_CAMERA}_depth"


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sim_robot")
    robot = make_robot_from_config(
        sim_robot_config(tmp, pointcloud=True, depth_calibration_path=str(tmp / "calibration.json"))
    )
    robot.connect()
    yield robot
    robot.disconnect()


def test_the_plugin_registers_the_robot_type():
    from lerobot_kanweflow.robots.metaworld_sim_robot import MetaworldSimRobot

    assert RobotConfig.get_choice_class("kanweflow_sim_metaworld") is MetaworldSimRobotConfig
    assert MetaworldSimRobot.config_class is MetaworldSimRobotConfig


def test_observation_layout_is_a_lerobot_depth_camera_robot(robot):
    from lerobot.policies.utils import prepare_observation_for_inference
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    from lerobot_kanweflow.envs.metaworld_pointcloud import metaworld_agent_pos

    obs = robot.get_observation()
    assert set(obs) == set(robot.observation_features) | {"pointcloud"}
    assert list(robot.observation_features)[:9] == STATE_NAMES
    state = np.array([obs[k] for k in STATE_NAMES])
    assert all(type(obs[k]) is float for k in STATE_NAMES)
    np.testing.assert_allclose(state, metaworld_agent_pos(robot._env.sawyer_env), rtol=0, atol=1e-6)
    assert obs[SIM_CAMERA].shape == (SIM_IMAGE_SIZE, SIM_IMAGE_SIZE, 3) and obs[SIM_CAMERA].dtype == np.uint8
    assert obs[DEPTH_KEY].shape == (SIM_IMAGE_SIZE, SIM_IMAGE_SIZE, 1) and obs[DEPTH_KEY].dtype == np.uint16
    assert obs["pointcloud"].shape == (SIM_POINTS, 3) and obs["pointcloud"].dtype == np.float32
    assert robot.action_features == dict.fromkeys(ACTION_NAMES, float)

    # What LeRobot makes of it: the policy keys a user expects, depth flagged and kept uint16 mm.
    features = hw_to_dataset_features(robot.observation_features, "observation")
    assert set(features) == {
        "observation.state",
        f"observation.images.{SIM_CAMERA}",
        f"observation.images.{DEPTH_KEY}",
    }
    assert features["observation.state"]["names"] == STATE_NAMES
    assert features[f"observation.images.{DEPTH_KEY}"]["info"]["is_depth_map"]
    batch = prepare_observation_for_inference(
        build_dataset_frame(features, obs, "observation"), torch.device("cpu")
    )
    depth = batch[f"observation.images.{DEPTH_KEY}"]
    assert depth.dtype == torch.uint16 and depth.shape == (1, 1, SIM_IMAGE_SIZE, SIM_IMAGE_SIZE)
    assert batch[f"observation.images.{SIM_CAMERA}"].shape == (1, 3, SIM_IMAGE_SIZE, SIM_IMAGE_SIZE)
    assert torch.equal(batch["observation.state"], torch.from_numpy(state[None].astype(np.float32)))


def test_frames_are_mujocos_render_in_mm_flipped_upright(robot):
    """Against a renderer of our own: RGB and metric depth, flipped on both axes like LeRobot's corner2
    images, depth in millimetres within rounding (1 mm), saturated where MuJoCo's depth does not fit in uint16."""
    import mujoco

    sawyer = robot._env.sawyer_env
    obs = robot.get_observation()
    renderer = mujoco.Renderer(sawyer.model, height=SIM_IMAGE_SIZE, width=SIM_IMAGE_SIZE)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    try:
        renderer.update_scene(sawyer.data, camera=SIM_CAMERA)
        rgb = renderer.render().copy()
        renderer.enable_depth_rendering()
        renderer.update_scene(sawyer.data, camera=SIM_CAMERA)
        depth_m = renderer.render().copy()
    finally:
        renderer.close()
    np.testing.assert_array_equal(obs[SIM_CAMERA], rgb[::-1, ::-1])
    expected_mm = depth_m[::-1, ::-1].astype(np.float64) * 1000.0
    depth_mm = obs[DEPTH_KEY][..., 0].astype(np.float64)
    in_range = expected_mm <= 65535
    assert in_range.mean() > 0.9
    assert np.abs(depth_mm - expected_mm)[in_range].max() <= 0.5 + 1e-6
    assert (depth_mm[~in_range] == 65535).all()


def test_its_calibration_back_projects_its_depth_onto_the_envs_cloud(robot, tmp_path_factory):
    """The written calibration, applied with the documented pinhole formula to the uint16 depth frame,
    gives the points the env's own pipeline (metric depth, MuJoCo camera axes) samples its cloud from."""
    calibration_path = next(tmp_path_factory.getbasetemp().glob("sim_robot*/calibration.json"))
    calibration = json.loads(calibration_path.read_text())
    assert calibration == robot.depth_calibration()
    assert calibration["format"] == "kanweflow-depth-calibration/1"
    camera = calibration["cameras"][SIM_CAMERA]
    assert camera["depth_key"] == f"observation.images.{DEPTH_KEY}" and camera["depth_unit"] == "mm"
    assert (camera["width"], camera["height"]) == (SIM_IMAGE_SIZE, SIM_IMAGE_SIZE)
    transform = np.array(camera["camera_to_base"])
    rotation = transform[:3, :3]
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(rotation) == pytest.approx(1.0) and np.array_equal(transform[3], [0, 0, 0, 1])

    obs = robot.get_observation()
    z = obs[DEPTH_KEY][..., 0].astype(np.float64) / 1000.0
    v, u = np.meshgrid(np.arange(camera["height"]), np.arange(camera["width"]), indexing="ij")
    points_camera = np.stack(
        [(u - camera["cx"]) * z / camera["fx"], (v - camera["cy"]) * z / camera["fy"], z], axis=-1
    ).reshape(-1, 3)
    points = points_camera[z.reshape(-1) > 0] @ rotation.T + transform[:3, 3]

    cloud = obs["pointcloud"].astype(np.float64)
    assert np.all((cloud > calibration["crop_min"]) & (cloud < calibration["crop_max"]))
    # Every cloud point is a back-projected pixel; millimetre rounding of the depth moves it by at most
    # about 0.5 mm along its ray. (Not cropped here: rounding may move a point across the box's edge.)
    nearest = np.sqrt(((cloud[:, None, :] - points[None, :, :]) ** 2).sum(-1)).min(axis=1)
    assert nearest.max() < 1.5e-3, nearest.max()


def test_its_calibration_is_the_envs_and_fits_the_policy_side_parser(robot):
    """What the robot writes is what `kanweflow-record` writes for the same camera (so a depth checkpoint
    trained on a recording acts on the robot with either file), and the policy accepts it for the
    robot's depth feature as LeRobot names and shapes it."""
    from lerobot.utils.feature_utils import dataset_to_policy_features, hw_to_dataset_features

    from lerobot_kanweflow.depth.calibration import check_calibration_features, parse_calibration
    from lerobot_kanweflow.envs.configs import MetaworldPointCloudEnvConfig

    calibration = robot.depth_calibration()
    env = MetaworldPointCloudEnvConfig(
        task=robot.config.task, image_size=SIM_IMAGE_SIZE, include_depth=True, include_pixels=True
    ).make_task_env(robot.config.task)
    env.reset(seed=0)
    try:
        assert calibration == env.depth_calibration()
    finally:
        env.close()
    parsed = parse_calibration(calibration, "robot")
    assert parsed.to_dict() == calibration  # already canonical: every optional field written
    features = dataset_to_policy_features(hw_to_dataset_features(robot.observation_features, "observation"))
    check_calibration_features(parsed, features, {f"observation.images.{DEPTH_KEY}"}, use_rgb=True)


def test_send_action_steps_the_simulation_with_the_clipped_action(robot):
    before = robot.get_observation()["hand_x.pos"]
    sent = None
    for _ in range(5):
        sent = robot.send_action({"x.vel": 3.0, "y.vel": 0.0, "z.vel": 0.0, "gripper.pos": -2.0})
    assert sent == {"x.vel": 1.0, "y.vel": 0.0, "z.vel": 0.0, "gripper.pos": -1.0}
    assert robot.get_observation()["hand_x.pos"] > before + 0.01  # the mocap moves 1 cm per step at 1.0

    with pytest.raises(ValueError, match="expected the keys"):
        robot.send_action({"x.vel": 0.0})
    with pytest.raises(ValueError, match="non-finite"):
        robot.send_action({"x.vel": float("nan"), "y.vel": 0.0, "z.vel": 0.0, "gripper.pos": 0.0})


def test_hand_position_targets_return_the_robot_to_its_start_pose(robot):
    """How `lerobot-rollout` returns a robot to its initial position: `.pos` observation keys as targets."""
    obs = robot.get_observation()
    target = {k: obs[k] for k in STATE_NAMES}
    target["hand_x.pos"] -= 0.03
    target["hand_z.pos"] += 0.02
    for _ in range(40):
        robot.send_action(target)
    obs = robot.get_observation()
    reached = np.array([obs[k] for k in STATE_NAMES[:3]])
    np.testing.assert_allclose(reached, [target[k] for k in STATE_NAMES[:3]], atol=5e-3)


def test_the_scene_resets_instead_of_passing_metaworlds_step_limit(tmp_path):
    robot = make_robot_from_config(
        sim_robot_config(tmp_path, use_rgb=False, use_depth=False, episode_length=500)
    )
    robot.connect()
    try:
        start = robot.get_observation()["hand_z.pos"]
        for _ in range(501):  # Meta-World raises on step 501 of an episode
            robot.send_action({"x.vel": 0.0, "y.vel": 0.0, "z.vel": 1.0, "gripper.pos": 0.0})
        assert robot.get_observation()["hand_z.pos"] == pytest.approx(
            start, abs=0.02
        )  # one step after the reset
    finally:
        robot.disconnect()


def test_config_errors_name_the_field(tmp_path):
    with pytest.raises(ValueError, match="episode_length"):
        MetaworldSimRobotConfig(episode_length=501)
    with pytest.raises(ValueError, match="pointcloud_rgb"):
        MetaworldSimRobotConfig(pointcloud_rgb=True)


def test_without_the_sim_extra_the_robot_says_what_to_install(tmp_path, monkeypatch):
    import importlib.util

    from lerobot_kanweflow.robots import metaworld_sim_robot

    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "metaworld" else real_find_spec(name, *a),
    )
    with pytest.raises(ImportError, match=r"lerobot_policy_kanweflow\[sim\]"):
        metaworld_sim_robot.MetaworldSimRobot(sim_robot_config(tmp_path))


BLOCK_SIMULATORS = """
import importlib.abc, logging, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("mujoco", "metaworld"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, Block())
records = []
logging.getLogger().addHandler(type("H", (logging.Handler,), {"emit": lambda self, r: records.append(r)})())
try:
    import lerobot_kanweflow
except ModuleNotFoundError as error:
    print("PACKAGE_NEEDS", error.name)
    raise SystemExit(0)
from lerobot.robots import RobotConfig
RobotConfig.get_choice_class("kanweflow_sim_metaworld")
print("REGISTERED", [r.getMessage() for r in records if r.levelno >= logging.WARNING])
"""


def test_registration_needs_no_simulator():
    """The robot type registers, silently, where mujoco and metaworld are not installed."""
    proc = subprocess.run(
        [sys.executable, "-c", BLOCK_SIMULATORS], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    if proc.stdout.startswith("PACKAGE_NEEDS"):
        pytest.skip(
            f"`import lerobot_kanweflow` itself still needs the simulators here: {proc.stdout.strip()}"
        )
    assert "REGISTERED []" in proc.stdout, proc.stdout

"""A simulated LeRobot robot: a Meta-World v3 task with one RGB-D camera (`kanweflow_sim_metaworld`).

The stand-in for an arm with a depth camera (an SO-101 or Koch with a RealSense) in `lerobot-rollout`,
LeRobot's `robot_client` and the tests. What a LeRobot robot gives, named so that LeRobot maps it to
the policy keys a user expects:

    observation            LeRobot feature                          value
    hand_x.pos ... (9)     observation.state (9,)                   DP3's robot state (`metaworld_agent_pos`):
                                                                    hand, right and left finger pads, metres
    <camera>               observation.images.<camera> (3, H, W)    uint8 RGB, flipped upright for corner2
                                                                    as LeRobot's Meta-World env does
    <camera>_depth         observation.images.<camera>_depth        uint16 millimetres (H, W, 1), the layout
                           (1, H, W)                                of LeRobot's depth cameras; 0 = no
                                                                    reading; pixel-aligned with <camera>
    pointcloud (optional)  (not a LeRobot feature)                  the env's cloud, see the config

    action                 x.vel, y.vel, z.vel, gripper.pos         Meta-World's action in [-1, 1]: the hand
                                                                    moves by 1 cm per unit per step; gripper
                                                                    -1 open, +1 closed (clipped to [-1, 1])

So a checkpoint trained on a `kanweflow-record` dataset of the same task (state (9,), action (4,))
acts on this robot unchanged. Simulation time advances one Meta-World step (12.5 ms) per
`send_action`, however fast the caller runs; the scene resets to the next seed every
`episode_length` actions. The depth calibration the camera implies (`depth_calibration`) turns its
depth frames into the env's clouds.
"""

from __future__ import annotations

import importlib.util
import logging
from functools import cached_property

import numpy as np

from lerobot.robots.robot import Robot
from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected

from lerobot_kanweflow.robots.config_metaworld_sim_robot import SIM_ROBOT_TYPE, MetaworldSimRobotConfig

logger = logging.getLogger(__name__)

STATE_NAMES = [f"{part}_{axis}.pos" for part in ("hand", "right_pad", "left_pad") for axis in "xyz"]
HAND_NAMES = STATE_NAMES[:3]
ACTION_NAMES = ["x.vel", "y.vel", "z.vel", "gripper.pos"]
POINTCLOUD_KEY = "pointcloud"


class MetaworldSimRobot(Robot):
    """LeRobot's robot API over `MetaworldPointCloudEnv`'s simulator and an RGB-D render of its camera."""

    config_class = MetaworldSimRobotConfig
    name = SIM_ROBOT_TYPE

    def __init__(self, config: MetaworldSimRobotConfig):
        missing = [m for m in ("mujoco", "metaworld") if importlib.util.find_spec(m) is None]
        if missing:
            raise ImportError(
                f"The {SIM_ROBOT_TYPE} robot needs {missing}: pip install 'lerobot_policy_kanweflow[sim]'."
            )
        super().__init__(config)
        self.config = config
        self._env = None  # MetaworldPointCloudEnv: the task, its seeded resets, DP3's camera placement
        self._camera = None  # DepthCamera
        self._episode = 0
        self._steps = 0
        self._actions_sent = 0
        self._succeeded = False
        self._gripper = -1.0  # last gripper command, kept by end-effector position targets

    # --- Features.
    @cached_property
    def observation_features(self) -> dict[str, type | tuple]:
        features: dict[str, type | tuple] = dict.fromkeys(STATE_NAMES, float)
        size = (self.config.image_size, self.config.image_size)
        if self.config.use_rgb:
            features[self.config.camera] = (*size, 3)
        if self.config.use_depth:
            features[f"{self.config.camera}_depth"] = (*size, 1)
        return features

    @cached_property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(ACTION_NAMES, float)

    # --- Connection.
    @property
    def is_connected(self) -> bool:
        return self._env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """No motors to calibrate. The camera's depth calibration is `depth_calibration()`, written to
        `depth_calibration_path` on connect (so `lerobot-calibrate --robot.depth_calibration_path=FILE` writes it)."""

    def configure(self) -> None:
        """Nothing to configure."""

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        from lerobot_kanweflow.envs.metaworld_pointcloud import MetaworldPointCloudEnv

        cfg = self.config
        env = MetaworldPointCloudEnv(
            cfg.task,
            episode_length=cfg.episode_length,
            num_points=cfg.num_points,
            image_size=cfg.image_size,
            camera_name=cfg.camera,
            use_rgb=cfg.pointcloud_rgb,
        )
        self._env = env
        self._reset_scene()
        # The env's own camera (its renderer, crop box, sampling and upright flip of corner2): the robot's
        # frames and clouds are the env's.
        self._camera = env.camera
        if cfg.depth_calibration_path:
            from lerobot_kanweflow.depth.calibration import save_calibration_file

            path = save_calibration_file(self.depth_calibration(), cfg.depth_calibration_path)
            logger.info("Wrote the %s depth calibration to %s", cfg.camera, path)
        logger.info("%s connected: %s, seed %d", self, env.task, cfg.seed)

    @check_if_not_connected
    def disconnect(self) -> None:
        logger.info("%s disconnected after %d actions in episode %d", self, self._actions_sent, self._episode)
        self._env.close()  # closes its camera too
        self._camera = None
        self._env = None

    # --- Observation and action.
    @check_if_not_connected
    def get_observation(self) -> dict:
        """The current state and camera frames; see the module docstring for keys, dtypes and units."""
        from lerobot_kanweflow.envs.depth_observation import to_millimetres
        from lerobot_kanweflow.envs.metaworld_pointcloud import metaworld_agent_pos

        cfg = self.config
        sawyer = self._env.sawyer_env
        observation: dict = dict(zip(STATE_NAMES, map(float, metaworld_agent_pos(sawyer)), strict=True))
        rgb = self._camera.render_rgb(sawyer.data) if cfg.use_rgb or cfg.pointcloud_rgb else None
        depth = self._camera.render_depth(sawyer.data) if cfg.use_depth or cfg.pointcloud else None
        if cfg.use_rgb:
            observation[cfg.camera] = rgb
        if cfg.use_depth:
            observation[f"{cfg.camera}_depth"] = to_millimetres(depth)
        if cfg.pointcloud:
            observation[POINTCLOUD_KEY] = self._camera.point_cloud(sawyer.data, rgb, depth)
        return observation

    @check_if_not_connected
    def send_action(self, action: dict) -> dict:
        """Step the simulation once with `action` and return the action applied (clipped to [-1, 1]).

        `action` holds the four action features, or end-effector position targets `hand_x.pos`,
        `hand_y.pos`, `hand_z.pos` in metres (other state keys ignored), which move the hand towards
        the target as far as one step allows: how LeRobot's rollout returns a robot to its start pose.
        """
        keys = set(action)
        if keys == set(ACTION_NAMES):
            command = np.array([action[k] for k in ACTION_NAMES], dtype=np.float64)
        elif set(HAND_NAMES) <= keys <= set(STATE_NAMES):
            sawyer = self._env.sawyer_env
            target = np.array([action[k] for k in HAND_NAMES], dtype=np.float64)
            # Steer the mocap body the hand is welded to (not the lagging hand), so the hand settles on the target.
            command = np.append((target - sawyer.data.mocap_pos[0]) / sawyer.action_scale, self._gripper)
        else:
            raise ValueError(
                f"{self.name}.send_action: expected the keys {ACTION_NAMES} (or the hand position targets "
                f"{HAND_NAMES}), got {sorted(keys)}."
            )
        if not np.isfinite(command).all():
            raise ValueError(f"{self.name}.send_action: non-finite action {action}.")
        command = np.clip(command, -1.0, 1.0)
        if self._steps >= self.config.episode_length:
            self._episode += 1
            self._reset_scene()
        _, _, _, _, info = self._env.sawyer_env.step(command.astype(np.float32))
        self._steps += 1
        self._actions_sent += 1
        self._gripper = float(command[3])
        if info.get("success") and not self._succeeded:
            self._succeeded = True
            logger.info(
                "%s: %s succeeded after %d steps (episode %d)",
                self,
                self._env.task,
                self._steps,
                self._episode,
            )
        return dict(zip(ACTION_NAMES, map(float, command), strict=True))

    # --- Camera calibration.
    @check_if_not_connected
    def depth_calibration(self) -> dict:
        """The camera's calibration in the `kanweflow-depth-calibration/1` format (docs/depth.md).

        The one the `metaworld_pointcloud` env writes for its depth maps (`envs/mujoco_camera_calibration.py:
        camera_calibration`): MuJoCo's pinhole intrinsics, the camera's world pose in OpenCV axes with
        the upright flip of corner2, the env's crop box and the box's farthest depth as `max_depth_m`.
        """
        cfg = self.config
        rgb_key = f"observation.images.{cfg.camera}" if cfg.use_rgb else None
        return self._camera.calibration(self._env.sawyer_env.data, rgb_key=rgb_key)

    # --- Internals.
    def _reset_scene(self) -> None:
        self._env.reset(seed=self.config.seed + self._episode)
        self._steps = 0
        self._succeeded = False

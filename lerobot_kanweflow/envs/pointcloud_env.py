"""What the point-cloud envs share: the camera observation, its layout, the camera's depth
calibration, and the check that the simulator packages are installed.

Observation layout (env key -> the key `lerobot.envs.utils.preprocess_observation` gives the policy):
    agent_pos           (S,) float32          -> observation.state
    pointcloud          (N, 3|6) float32      -> observation.pointcloud   (include_pointcloud)
    pixels              (H, W, 3) uint8       -> observation.image        (include_pixels)
With include_depth the camera takes a LeRobot depth camera's layout (a robot's `<cam>` and `<cam>_depth`):
    pixels/<cam>        (H, W, 3) uint8       -> observation.images.<cam> (include_pixels; `pixels` is a dict)
    images.<cam>_depth  (H, W, 1) uint16 mm   -> observation.images.<cam>_depth
`preprocess_observation` refuses non-uint8 `pixels`, and passes any other array through as float32
under `observation.<key>`: the depth map is therefore a top-level key, and the env processor
(`depth_observation.DepthCameraFrameStep`) turns the float32 (B, H, W, 1) it gets back into the
uint16 (B, 1, H, W) millimetre tensor `lerobot-rollout` hands a policy from a real depth camera.
The image and the depth map are pixel-aligned (both flipped when the env shows its images flipped).
The cloud is the one the policy's depth step builds from that depth map and the env's calibration
(`depth_camera.frame_cloud`), whether the env emits the depth map or not.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot.utils.constants import OBS_IMAGE, OBS_IMAGES, OBS_STATE, OBS_STR

from lerobot_kanweflow.constants import OBS_POINTCLOUD
from lerobot_kanweflow.envs.depth_camera import CloudSpec, DepthCamera
from lerobot_kanweflow.envs.depth_observation import UINT16_MAX, to_millimetres

SIM_EXTRA_INSTALL = 'pip install "lerobot_policy_kanweflow[sim]"'


def depth_env_key(camera: str) -> str:
    """Env observation key of a camera's depth map (`preprocess_observation` prefixes "observation.")."""
    return f"images.{camera}_depth"


def require_modules(env_type: str, modules: tuple[str, ...]) -> None:
    """Import `modules`, or raise an ImportError that names the missing ones and the extra to install."""
    missing = []
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise ImportError(
            f"env.type={env_type} needs {', '.join(missing)}, which the base install of the KAN-We-Flow "
            f"plugin leaves out; install the simulation extra: {SIM_EXTRA_INSTALL}"
        )


@dataclass(frozen=True)
class ObservationItem:
    """One array of the observation.

    env_key: key in the env's observation dict ("a/b" = key b of the dict under key a).
    policy_key: the key the policy sees. shape, dtype, low, high: its Gymnasium Box.
    visual: an image or depth map (a VISUAL feature, stored as a video or image in datasets).
    """

    env_key: str
    policy_key: str
    shape: tuple[int, ...]
    dtype: type
    low: float
    high: float
    visual: bool = False

    @property
    def is_depth(self) -> bool:
        """A single-channel image: a depth map (LeRobot's rule, `hw_to_dataset_features`)."""
        return self.visual and self.shape[-1] == 1


def square_camera_spec(
    camera_name: str,
    image_size: int,
    crop_min,
    crop_max,
    num_points: int,
    use_rgb: bool,
    support_planes: str = "remove",
) -> CloudSpec:
    """The camera spec of an env: square `image_size` renders, clouds cropped to the box (and without
    their support planes unless `support_planes` is "keep")."""
    return CloudSpec(
        camera=camera_name,
        height=image_size,
        width=image_size,
        box_min=tuple(crop_min),
        box_max=tuple(crop_max),
        num_points=num_points,
        use_rgb=use_rgb,
        support_planes=support_planes,
    )


def observation_items(
    agent_pos_dim: int,
    spec: CloudSpec,
    include_pointcloud: bool = True,
    include_pixels: bool = False,
    include_depth: bool = False,
) -> list[ObservationItem]:
    """The observation layout (module docstring) of a point-cloud env, in observation order."""
    hw = (spec.height, spec.width)
    items = [ObservationItem("agent_pos", OBS_STATE, (agent_pos_dim,), np.float32, -np.inf, np.inf)]
    if include_pointcloud:
        cloud_shape = (spec.num_points, spec.point_dim)
        items.append(ObservationItem("pointcloud", OBS_POINTCLOUD, cloud_shape, np.float32, -np.inf, np.inf))
    if include_pixels:
        env_key, policy_key = ("pixels", OBS_IMAGE)
        if include_depth:
            env_key, policy_key = f"pixels/{spec.camera}", f"{OBS_IMAGES}.{spec.camera}"
        items.append(ObservationItem(env_key, policy_key, (*hw, 3), np.uint8, 0, 255, visual=True))
    if include_depth:
        env_key = depth_env_key(spec.camera)
        policy_key = f"{OBS_STR}.{env_key}"
        items.append(ObservationItem(env_key, policy_key, (*hw, 1), np.uint16, 0, UINT16_MAX, visual=True))
    return items


def observation_space(items: list[ObservationItem]) -> spaces.Dict:
    """The Gymnasium space of an observation layout (nested Dict for "a/b" keys)."""
    tree: dict[str, Any] = {}
    for item in items:
        *parents, leaf = item.env_key.split("/")
        node = tree
        for parent in parents:
            node = node.setdefault(parent, {})
        node[leaf] = spaces.Box(item.low, item.high, item.shape, item.dtype)

    def to_space(node):
        return spaces.Dict({k: to_space(v) for k, v in node.items()}) if isinstance(node, dict) else node

    return to_space(tree)


class PointCloudEnv(gym.Env):
    """Base of the point-cloud envs: one simulated task seen by one camera.

    Subclasses set `task` and `task_description`, build the simulator (`_make_simulator`, returning
    an object with MuJoCo `.model` and `.data`), read the robot state (`_agent_pos`), and implement
    `reset` / `step`. `image_flipped` says whether the env shows its camera's images flipped on both
    axes. The constructor first imports `required_modules`, so a missing simulator is reported by
    name with the extra to install, before anything imports it.
    """

    env_type: str = ""  # the LeRobot env type, for error messages
    required_modules: tuple[str, ...] = ()  # imported before anything is built
    image_flipped: bool = False

    def __init__(
        self,
        episode_length: int | None,
        agent_pos_dim: int,
        action_dim: int,
        num_points: int,
        image_size: int,
        camera_name: str,
        crop_min: tuple[float, float, float],
        crop_max: tuple[float, float, float],
        use_rgb: bool = False,
        include_pixels: bool = False,
        include_depth: bool = False,
        include_pointcloud: bool = True,
        support_planes: str = "remove",
    ):
        super().__init__()
        require_modules(self.env_type, self.required_modules)
        self.render_mode = "rgb_array"
        self._max_episode_steps = episode_length
        self.include_pixels = include_pixels
        self.include_depth = include_depth
        self.include_pointcloud = include_pointcloud
        self.cloud_spec = square_camera_spec(
            camera_name, image_size, crop_min, crop_max, num_points, use_rgb, support_planes
        )
        self.observation_items = observation_items(
            agent_pos_dim, self.cloud_spec, include_pointcloud, include_pixels, include_depth
        )
        self.observation_space = observation_space(self.observation_items)
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        # Built on first use, inside the process that steps it (async vector env workers get their
        # own simulator and GL context instead of inheriting the parent's).
        self._env = None
        self._camera: DepthCamera | None = None
        self._steps = 0

    def _make_simulator(self):
        raise NotImplementedError

    def _agent_pos(self) -> np.ndarray:
        raise NotImplementedError

    def _ensure_env(self) -> None:
        if self._env is None:
            self._env = self._make_simulator()
            self._camera = DepthCamera(self._env.model, self.cloud_spec, flipped=self.image_flipped)

    @property
    def camera(self) -> DepthCamera:
        """The env's camera (built with the simulator on first use; closed by `close()`)."""
        self._ensure_env()
        return self._camera

    def observation(self) -> dict[str, Any]:
        """The observation of the simulator's current state (also used after restoring a state)."""
        self._ensure_env()
        data = self._env.data
        need_rgb = self.include_pixels or (self.include_pointcloud and self.cloud_spec.use_rgb)
        rgb = self._camera.render_rgb(data) if need_rgb else None
        need_depth = self.include_pointcloud or self.include_depth
        depth = self._camera.render_depth(data) if need_depth else None
        obs: dict[str, Any] = {"agent_pos": self._agent_pos()}
        if self.include_pointcloud:
            obs["pointcloud"] = self._camera.point_cloud(data, rgb, depth)
        if self.include_pixels:
            obs["pixels"] = {self.cloud_spec.camera: rgb} if self.include_depth else rgb
        if self.include_depth:
            obs[depth_env_key(self.cloud_spec.camera)] = to_millimetres(depth)
        return obs

    def depth_calibration(self) -> dict:
        """The camera's calibration in the policy's JSON format (`lerobot_kanweflow.depth.calibration`), for
        the depth maps this env emits (flipped like its images), under the keys it emits them; call after `reset()`."""
        if self._env is None:
            raise RuntimeError("depth_calibration() reads the simulator's camera pose: call reset() first")
        keys = {item.env_key: item.policy_key for item in self.observation_items}
        camera = self.cloud_spec.camera
        return self._camera.calibration(
            self._env.data,
            depth_key=keys.get(depth_env_key(camera)),
            rgb_key=keys.get(f"pixels/{camera}", keys.get("pixels")),
        )

    def render(self) -> np.ndarray:
        """(H, W, 3) uint8 image of the cloud camera, as the env shows it (used by lerobot-eval's videos)."""
        self._ensure_env()
        return self._camera.render_rgb(self._env.data)

    def close(self) -> None:
        if self._camera is not None:
            self._camera.close()
            self._camera = None
        if self._env is not None:
            self._env.close()
            self._env = None

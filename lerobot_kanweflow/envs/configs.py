"""LeRobot env types `metaworld_pointcloud` and `adroit_pointcloud` (registered on import).

Both expose env observation keys `agent_pos`, `pointcloud` and (optionally) `pixels` and a depth map
(`pointcloud_env.py` has the layout), which `lerobot.envs.utils.preprocess_observation` turns into
`observation.state`, `observation.pointcloud`, `observation.image` / `observation.images.<cam>` and
`observation.images.<cam>_depth`; `features` / `features_map` below declare the same names and shapes
so `env_to_policy_features` (used by `lerobot-eval` to build a policy) reports them, plus `action`.
The env preprocessor (`get_env_processors`) gives depth maps the uint16 (B, 1, H, W) millimetre
layout of a LeRobot depth camera at deployment (`depth_observation.py`).

This module imports no simulator: the env types register with LeRobot's base install, and creating
an env without the simulator packages raises an ImportError naming the `sim` extra to install.

`create_envs` returns `{group: {task_id: VectorEnv}}` like LeRobot's `metaworld` config: one vector
env per task, groups being the comma-separated items of `task` (a difficulty group expands to its
tasks). Sub-envs are wrapped in LeRobot's `FreezeAfterEpisodeEnd` with next-step autoreset, so a
finished sub-env stops rendering clouds while the rest of the batch runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import gymnasium as gym
import numpy as np

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.processor import PolicyProcessorPipeline
from lerobot.utils.constants import ACTION

from lerobot_kanweflow.depth.support_planes import check_support_planes
from lerobot_kanweflow.envs.adroit_pointcloud import (
    ADROIT_ACTION_DIMS,
    ADROIT_AGENT_POS_DIM,
    ADROIT_CAMERA,
    ADROIT_CROP_MAX,
    ADROIT_CROP_MIN,
    ADROIT_FPS,
    AdroitPointCloudEnv,
    resolve_adroit_task,
)
from lerobot_kanweflow.envs.depth_observation import DepthCameraFrameStep
from lerobot_kanweflow.envs.metaworld_pointcloud import (
    METAWORLD_ACTION_DIM,
    METAWORLD_AGENT_POS_DIM,
    METAWORLD_CROP_MAX,
    METAWORLD_CROP_MIN,
    METAWORLD_FPS,
    MetaworldPointCloudEnv,
    metaworld_expert,
    metaworld_state_dim,
    resolve_metaworld_tasks,
)
from lerobot_kanweflow.envs.pointcloud_env import (
    ObservationItem,
    PointCloudEnv,
    observation_items,
    require_modules,
    square_camera_spec,
)


def _check_positive(name: str, value: int) -> None:
    if not isinstance(value, int) or value <= 0:
        raise ValueError(f"env.{name} must be a positive integer, got {value!r}")


def _derived(name: str, given: int, default: int, derived: int, source: str) -> int:
    """`derived`, the value field `name` follows from `source`; `given` must be it or the field's
    default (a saved config names the field, so it is kept rather than removed)."""
    if given not in (default, derived):
        raise ValueError(
            f"env.{name}: {derived} with {source}, got {given}; leave env.{name} unset, it follows them"
        )
    return derived


def _check_box(crop_min, crop_max) -> None:
    if len(crop_min) != 3 or len(crop_max) != 3:
        raise ValueError(
            f"env.crop_min / env.crop_max must have 3 values (x, y, z), got {crop_min} / {crop_max}"
        )
    if any(lo >= hi for lo, hi in zip(crop_min, crop_max, strict=True)):
        raise ValueError(
            f"env.crop_min must be below env.crop_max on every axis, got {crop_min} / {crop_max}"
        )


def _vector_env(env_fns: list[Callable[[], gym.Env]], use_async: bool):
    from lerobot.envs.utils import _LazyAsyncVectorEnv, freeze_after_episode_end

    if use_async and len(env_fns) > 1:
        # LeRobot's lazy async env (forkserver workers, created on first use) keeps only the task
        # being evaluated alive, instead of n_envs processes per task of a difficulty group.
        return _LazyAsyncVectorEnv(env_fns)
    return gym.vector.SyncVectorEnv(
        [freeze_after_episode_end(fn) for fn in env_fns], autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP
    )


@dataclass
class PointCloudEnvConfig(EnvConfig):
    """Fields shared by the point-cloud env types; see the subclasses for defaults."""

    env_class: ClassVar[type[PointCloudEnv]]

    num_points: int = 1024
    image_size: int = 128
    camera_name: str = ""
    use_rgb: bool = False  # pointcloud (N, 6) = xyz + rgb in [0, 1] instead of (N, 3)
    include_pixels: bool = False  # also return the camera image (observation.image; see include_depth)
    crop_min: list[float] = field(default_factory=list)
    crop_max: list[float] = field(default_factory=list)
    # "remove": each cloud also drops its large horizontal surfaces (a table, a platform such as
    # sweep-into-v3's), so that the objects on them keep their share of the points; "keep": the crop
    # box alone (DP3's and the paper's clouds, and those recorded before this field existed: evaluate
    # a policy trained on them with "keep"). See `depth/support_planes.py`.
    support_planes: str = "remove"
    agent_pos_dim: int = 0
    action_dim: int = 0

    # --- Depth camera: depth maps in the layout of a LeRobot depth camera ---------------------------
    # Return the camera's depth map as observation.images.<camera_name>_depth: what a policy gets
    # from a real depth camera at deployment, uint16 millimetres (B, 1, H, W). The image of
    # include_pixels then takes the camera's name too, observation.images.<camera_name>, and is
    # pixel-aligned with the depth map. The camera's calibration: env.depth_calibration().
    include_depth: bool = False
    # Return observation.pointcloud (false: no cloud is built, e.g. for a policy that makes its own
    # cloud from the depth map).
    include_pointcloud: bool = True

    def __post_init__(self):
        _check_positive("num_points", self.num_points)
        _check_positive("image_size", self.image_size)
        _check_box(self.crop_min, self.crop_max)
        check_support_planes("env.support_planes", self.support_planes)
        if not (self.include_pointcloud or self.include_depth or self.include_pixels):
            raise ValueError(
                "env.include_pointcloud, env.include_depth and env.include_pixels are all false: "
                "the env would observe nothing but the robot state; enable at least one"
            )
        self.features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(self.action_dim,))}
        self.features_map = {ACTION: ACTION}
        for item in self.observation_items:
            # No point-cloud FeatureType exists; LeRobot datasets type any non-image observation as STATE.
            feature_type = FeatureType.VISUAL if item.visual else FeatureType.STATE
            self.features[item.env_key] = PolicyFeature(type=feature_type, shape=item.shape)
            self.features_map[item.env_key] = item.policy_key

    @property
    def observation_items(self) -> list[ObservationItem]:
        """The env's observation layout (`pointcloud_env.py`)."""
        spec = square_camera_spec(
            self.camera_name,
            self.image_size,
            self.crop_min,
            self.crop_max,
            self.num_points,
            self.use_rgb,
            self.support_planes,
        )
        return observation_items(
            self.agent_pos_dim, spec, self.include_pointcloud, self.include_pixels, self.include_depth
        )

    @property
    def depth_keys(self) -> list[str]:
        """Policy keys of the depth maps (observation.images.<cam>_depth)."""
        return [item.policy_key for item in self.observation_items if item.is_depth]

    def get_env_processors(self):
        steps = [DepthCameraFrameStep(depth_keys=self.depth_keys)] if self.include_depth else []
        return PolicyProcessorPipeline(steps=steps), PolicyProcessorPipeline(steps=[])

    def require_simulator(self) -> None:
        """ImportError naming the `sim` extra when the simulator packages of this env type are missing."""
        require_modules(self.type, self.env_class.required_modules)

    def resolve_tasks(self, group: str) -> list[str]:
        """Task names of one comma-separated item of `task` (a task or a group of tasks)."""
        raise NotImplementedError

    def make_task_env(self, task: str) -> PointCloudEnv:
        """One (non-vectorised) env for a resolved task name."""
        return self.env_class(task=task, **self.gym_kwargs)

    def make_expert(self, task: str) -> Callable[[gym.Env], np.ndarray]:
        """A scripted expert: called with the env after reset/step, returns the next action."""
        raise NotImplementedError(
            f"env.type={self.type} has no scripted expert; record it from a dataset with --source=minari"
        )

    def tasks_by_group(self) -> dict[str, list[str]]:
        groups = [g.strip() for g in (self.task or "").split(",") if g.strip()]
        if not groups:
            raise ValueError(
                f"env.task: expected a task name or a comma list for env.type={self.type}, got nothing"
            )
        return {group: self.resolve_tasks(group) for group in groups}

    def all_tasks(self) -> list[str]:
        """Every resolved task, in order, without duplicates."""
        return list(dict.fromkeys(t for tasks in self.tasks_by_group().values() for t in tasks))

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        _check_positive("n_envs", n_envs)
        # Here rather than in the envs only: async workers build them later, in another process.
        self.require_simulator()
        return {
            group: {
                task_id: _vector_env([lambda t=task: self.make_task_env(t)] * n_envs, use_async_envs)
                for task_id, task in enumerate(tasks)
            }
            for group, tasks in self.tasks_by_group().items()
        }

    def depth_calibration(self) -> dict:
        """The camera's calibration (`PointCloudEnv.depth_calibration`), the same for every task.

        Builds and resets each task's env once; raises if two tasks see the scene from different
        cameras, which one calibration file could not describe.
        """
        calibration, first_task = None, None
        for task in self.all_tasks():
            env = self.make_task_env(task)
            try:
                env.reset(seed=0)
                task_calibration = env.depth_calibration()
            finally:
                env.close()
            if calibration is None:
                calibration, first_task = task_calibration, task
            elif task_calibration != calibration:
                raise ValueError(
                    f"env.task: tasks {first_task!r} and {task!r} have different camera calibrations; "
                    "record them as separate datasets"
                )
        return calibration

    @property
    def gym_kwargs(self) -> dict:
        return {
            "episode_length": self.episode_length,
            "num_points": self.num_points,
            "image_size": self.image_size,
            "camera_name": self.camera_name,
            "crop_min": tuple(self.crop_min),
            "crop_max": tuple(self.crop_max),
            "use_rgb": self.use_rgb,
            "include_pixels": self.include_pixels,
            "include_depth": self.include_depth,
            "include_pointcloud": self.include_pointcloud,
            "support_planes": self.support_planes,
        }


@EnvConfig.register_subclass("metaworld_pointcloud")
@dataclass
class MetaworldPointCloudEnvConfig(PointCloudEnvConfig):
    """Meta-World v3 with a `corner2` depth-camera cloud (see `metaworld_pointcloud.py`).

    task: a v3 task (`reach-v3`), a difficulty group (`easy`, `medium`, `hard`, `very_hard`) or a comma
    list of either, exactly as LeRobot's `metaworld` env type accepts.
    episode_length: 400, the value of LeRobot's `metaworld` config (whose env ignores it and runs to
    Meta-World's 500-step `max_path_length`); here it is enforced as truncation.
    """

    env_class: ClassVar[type[PointCloudEnv]] = MetaworldPointCloudEnv

    task: str = "reach-v3"
    fps: int = METAWORLD_FPS
    episode_length: int = 400
    num_points: int = 1024  # paper / DP3
    image_size: int = 128  # DP3's Meta-World render size
    camera_name: str = "corner2"
    crop_min: list[float] = field(default_factory=lambda: list(METAWORLD_CROP_MIN))
    crop_max: list[float] = field(default_factory=lambda: list(METAWORLD_CROP_MAX))
    agent_pos_dim: int = METAWORLD_AGENT_POS_DIM
    action_dim: int = METAWORLD_ACTION_DIM
    # Append the first object's world position (the puck, the mug, ...) to observation.state, making it
    # 12-d. A simulator's privileged state, which a robot's sensors do not give: for diagnostics, e.g.
    # whether a policy fails for want of seeing the object precisely or for another reason.
    include_object_position: bool = False

    def __post_init__(self):
        _check_positive("episode_length", self.episode_length)
        self.agent_pos_dim = _derived(
            "agent_pos_dim",
            self.agent_pos_dim,
            METAWORLD_AGENT_POS_DIM,
            metaworld_state_dim(self.include_object_position),
            f"env.include_object_position={str(self.include_object_position).lower()}",
        )
        super().__post_init__()

    @property
    def gym_kwargs(self) -> dict:
        return {**super().gym_kwargs, "include_object_position": self.include_object_position}

    def resolve_tasks(self, group: str) -> list[str]:
        self.require_simulator()  # LeRobot's task tables import metaworld
        return resolve_metaworld_tasks(group)

    def make_expert(self, task: str) -> Callable[[gym.Env], np.ndarray]:
        return metaworld_expert(task)


@EnvConfig.register_subclass("adroit_pointcloud")
@dataclass
class AdroitPointCloudEnvConfig(PointCloudEnvConfig):
    """Adroit hand tasks with a depth-camera cloud (see `adroit_pointcloud.py`).

    task: door, hammer, pen or relocate (or a comma list; the gym ids `AdroitHandDoor-v1` work too).
    A comma list must share one action size (door 28, hammer 26, pen 24, relocate 30).
    episode_length: None = the registered `max_episode_steps` of the task (200 for all four).
    There is no scripted expert: record Adroit datasets from Minari with `--source=minari`.
    """

    env_class: ClassVar[type[PointCloudEnv]] = AdroitPointCloudEnv

    task: str = "door"
    fps: int = ADROIT_FPS
    episode_length: int | None = None
    num_points: int = 512  # paper / DP3
    image_size: int = 84  # DP3's Adroit render size (PointCloudGenerator default)
    camera_name: str = ADROIT_CAMERA
    crop_min: list[float] = field(default_factory=lambda: list(ADROIT_CROP_MIN))
    crop_max: list[float] = field(default_factory=lambda: list(ADROIT_CROP_MAX))
    agent_pos_dim: int = ADROIT_AGENT_POS_DIM
    action_dim: int = 0  # derived from the task(s)

    def __post_init__(self):
        if self.episode_length is not None:
            _check_positive("episode_length", self.episode_length)
        dims = {ADROIT_ACTION_DIMS[t] for t in self.all_tasks()}
        if len(dims) != 1:
            raise ValueError(
                f"env.task: Adroit tasks in one config must share an action size, got {self.task!r}"
            )
        (action_dim,) = dims
        self.action_dim = _derived("action_dim", self.action_dim, 0, action_dim, f"env.task={self.task!r}")
        super().__post_init__()

    def resolve_tasks(self, group: str) -> list[str]:
        return [resolve_adroit_task(group)]

"""Meta-World v3 tasks with DP3-style point-cloud observations, as a Gymnasium env.

Observation (a dict, the keys LeRobot's `preprocess_observation` maps to `observation.*`):
    agent_pos   (9,) float32   end-effector position + right and left finger pad positions
                               (DP3's `get_robot_state`, see `metaworld_agent_pos`); (12,) with
                               `include_object_position`, the first object's world position appended.
    pointcloud  (N, 3|6) float32 world-frame xyz (+ rgb in [0, 1]) from the `corner2` depth camera,
                               cropped to the table workspace and farthest-point sampled (N = 1024).
    pixels      (H, W, 3) uint8  optional, the same camera's image, flipped upright like LeRobot's
                               Meta-World env does for `corner2`.
    images.corner2_depth (H, W, 1) uint16  optional depth map in millimetres, flipped like the image
                               (see `pointcloud_env.py` for the depth-camera layout).
Action: (4,) in [-1, 1] (xyz end-effector delta + gripper), Meta-World's own action.
Success: `info["is_success"]` every step; the episode terminates on the first success (as
LeRobot's `metaworld` env does) and truncates after `episode_length` steps.

Task names, descriptions, difficulty groups and scripted experts are LeRobot's tables
(`lerobot.envs.metaworld`), so `--env.task` accepts exactly what `--env.type=metaworld` accepts.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lerobot_kanweflow.envs.pointcloud_env import PointCloudEnv

# DP3 (YanjieZe/3D-Diffusion-Policy, env/metaworld/metaworld_wrapper.py) moves `corner2` closer to the
# table than Meta-World's default (1.3, -0.2, 1.1) and narrows the clip range to znear=0.1, zfar=1.5
# (in units of the model extent) for finer depth resolution.
DP3_CORNER2_POS = (0.6, 0.295, 0.8)
DP3_ZNEAR, DP3_ZFAR = 0.1, 1.5

# World-frame workspace box (metres), chosen by looking at clouds of reach, drawer-open, door-open,
# shelf-place, basketball and bin-picking (kanweflow-view-cloud): the table top is the plane z = 0 and
# its rim walls stand at x = -0.7, y = 0.2 and y = 1.0 up to z = 0.12; the floor is at z = -0.91.
# The box keeps the gripper, the visible arm links and every object, and drops table, floor and the rims'
# tops; its x_min and y_min faces lie exactly on the rims' inner walls, whose pixels float rounding puts
# on either side (docs/recording.md: about a tenth of a sampled cloud).
METAWORLD_CROP_MIN = (-0.68, 0.22, 0.005)
METAWORLD_CROP_MAX = (0.68, 0.99, 0.8)

METAWORLD_FPS = 80  # Meta-World: timestep 0.0025 s x frame_skip 5 (also LeRobot's `metaworld` fps).
METAWORLD_AGENT_POS_DIM = 9
# Meta-World's state vector holds the first object's world position at entries 4-6 (after the hand
# position and the gripper opening).
OBJECT_POSITION = slice(4, 7)
METAWORLD_ACTION_DIM = 4


def metaworld_agent_pos(sawyer_env) -> np.ndarray:
    """DP3's 9-d robot state of a Meta-World Sawyer env.

    Returns (9,) float32: `get_endeff_pos()` (the `hand` body), then the `rightEndEffector` and
    `leftEndEffector` finger-pad sites, in world coordinates. The env and the recorder both call this.
    """
    return np.concatenate(
        [
            sawyer_env.get_endeff_pos(),
            sawyer_env._get_site_pos("rightEndEffector"),
            sawyer_env._get_site_pos("leftEndEffector"),
        ]
    ).astype(np.float32)


def metaworld_state_dim(include_object_position: bool) -> int:
    """Size of `agent_pos`: DP3's 9-d robot state, plus 3 with the object's position."""
    return METAWORLD_AGENT_POS_DIM + (3 if include_object_position else 0)


def resolve_metaworld_tasks(task: str) -> list[str]:
    """Expand `task` (a task, a difficulty group easy/medium/hard/very_hard, or a comma list of
    either) into Meta-World v3 task names, in order and without duplicates."""
    from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS, TASK_DESCRIPTIONS

    names: list[str] = []
    for item in (t.strip() for t in task.split(",")):
        if not item:
            continue
        for name in DIFFICULTY_TO_TASKS.get(item, [item.removeprefix("metaworld-")]):
            if name not in TASK_DESCRIPTIONS:
                raise ValueError(
                    f"env.task: unknown Meta-World task {name!r}; expected a v3 task name such as "
                    f"'reach-v3', a difficulty group {sorted(DIFFICULTY_TO_TASKS)}, or a comma list of them"
                )
            if name not in names:
                names.append(name)
    if not names:
        raise ValueError(
            "env.task: expected at least one Meta-World task or difficulty group, got an empty string"
        )
    return names


def metaworld_expert(task: str):
    """Meta-World's scripted policy for `task` (LeRobot's TASK_POLICY_MAPPING), as a function of the env.

    Returns `expert(env: MetaworldPointCloudEnv) -> (4,) action`, reading the state vector the
    scripted policies are written for (`env.raw_observation`).
    """
    from lerobot.envs.metaworld import TASK_POLICY_MAPPING

    policy = TASK_POLICY_MAPPING[task]()
    return lambda env: policy.get_action(env.raw_observation)


class MetaworldPointCloudEnv(PointCloudEnv):
    """One Meta-World v3 task (MT1 train task 0, object positions drawn from the reset seed)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": METAWORLD_FPS}
    env_type = "metaworld_pointcloud"
    required_modules = ("mujoco", "metaworld")

    def __init__(
        self,
        task: str,
        episode_length: int = 400,
        num_points: int = 1024,
        image_size: int = 128,
        camera_name: str = "corner2",
        crop_min: tuple[float, float, float] = METAWORLD_CROP_MIN,
        crop_max: tuple[float, float, float] = METAWORLD_CROP_MAX,
        use_rgb: bool = False,
        include_pixels: bool = False,
        include_depth: bool = False,
        include_pointcloud: bool = True,
        include_object_position: bool = False,
        support_planes: str = "remove",
    ):
        self.include_object_position = include_object_position
        super().__init__(
            episode_length=episode_length,
            agent_pos_dim=metaworld_state_dim(include_object_position),
            action_dim=METAWORLD_ACTION_DIM,
            num_points=num_points,
            image_size=image_size,
            camera_name=camera_name,
            crop_min=crop_min,
            crop_max=crop_max,
            use_rgb=use_rgb,
            include_pixels=include_pixels,
            include_depth=include_depth,
            include_pointcloud=include_pointcloud,
            support_planes=support_planes,
        )
        from lerobot.envs.metaworld import TASK_DESCRIPTIONS  # imports metaworld: after the check above

        (self.task,) = resolve_metaworld_tasks(task)
        self.task_description = TASK_DESCRIPTIONS[self.task]
        # Meta-World's `corner2` camera is mounted upside down; LeRobot flips its images on both axes.
        self.image_flipped = camera_name == "corner2"
        self._raw_obs: np.ndarray | None = None

    def _make_simulator(self):
        import metaworld
        import mujoco

        # LeRobot's recipe (lerobot.envs.metaworld.MetaworldEnv): MT1 task 0 with unfrozen, seeded
        # reset randomisation, so `reset(seed=s)` fixes the object and goal positions.
        mt1 = metaworld.MT1(self.task, seed=42)
        env = mt1.train_classes[self.task]()
        env.set_task(mt1.train_tasks[0])
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        if self.cloud_spec.camera == "corner2":
            cam_id = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, "corner2")
            env.model.cam_pos[cam_id] = DP3_CORNER2_POS
        env.model.vis.map.znear = DP3_ZNEAR
        env.model.vis.map.zfar = DP3_ZFAR
        return env

    def _agent_pos(self) -> np.ndarray:
        state = metaworld_agent_pos(self._env)
        if self.include_object_position:
            state = np.concatenate([state, self.raw_observation[OBJECT_POSITION].astype(np.float32)])
        return state

    @property
    def sawyer_env(self):
        """The underlying Meta-World env (what `metaworld.policies` experts read via `raw_observation`)."""
        self._ensure_env()
        return self._env

    @property
    def raw_observation(self) -> np.ndarray:
        """(39,) Meta-World state vector of the last reset/step: the input of the scripted experts."""
        if self._raw_obs is None:
            raise RuntimeError("raw_observation is only available after reset()")
        return self._raw_obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._ensure_env()
        if seed is not None:
            self._env.seed(seed)
        self._raw_obs, _ = self._env.reset()
        self._steps = 0
        return self.observation(), {"is_success": False, "task": self.task}

    def step(self, action: np.ndarray):
        self._ensure_env()
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (METAWORLD_ACTION_DIM,):
            raise ValueError(f"action must have shape ({METAWORLD_ACTION_DIM},), got {action.shape}")
        self._raw_obs, reward, _, mw_truncated, mw_info = self._env.step(action)
        self._steps += 1
        is_success = bool(mw_info.get("success", 0.0))
        truncated = bool(mw_truncated) or self._steps >= self._max_episode_steps
        info = {"is_success": is_success, "task": self.task}
        return self.observation(), float(reward), is_success, truncated, info

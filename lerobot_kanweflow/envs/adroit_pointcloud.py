"""Adroit hand tasks (gymnasium-robotics `AdroitHand{Door,Hammer,Pen,Relocate}-v1`) with point clouds.

Observation:
    agent_pos   (24,) float32  the hand's joint positions (wrist WRJ1-0 and the finger joints FF, MF, RF,
                               LF, TH), without the arm/base joints and the object joints: exactly
                               DP3's slices of qpos (door [4:-2], hammer [2:-7], pen [:-6],
                               relocate [6:-6]; 3D-Diffusion-Policy `rrl_multicam.py`).
    pointcloud  (512, 3|6) float32  world-frame cloud from one depth camera, cropped, FPS-sampled.
    pixels      (H, W, 3) uint8  optional camera image.
    images.fixed_depth (H, W, 1) uint16  optional depth map in millimetres (see `pointcloud_env.py`).
Action: the env's own (door 28, hammer 26, pen 24, relocate 30), in [-1, 1].
Success: DP3 scores an Adroit episode by `goal_achieved` at its last step (no early termination;
`adroit_runner.py`). LeRobot's eval counts an episode successful if any step reports
`info["is_success"]`, so the env reports the goal state only on the final (truncating) step and
False before it. `info["goal_achieved"]` carries the per-step flag.

Camera: DP3 uses `top` (door, hammer, relocate) and `vil_camera` (pen), but gymnasium-robotics'
models only define `fixed` (0, -0.7, 0.7), `vil_camera` (0, -1.2, 1.2) and, for pen, `view_1..5`.
`fixed` is the nearest to a top view, and `vil_camera` is so far away that a pen cloud at 84x84
keeps ~200 points in the workspace box (fewer than 512), against ~960 with `fixed`; so every task
uses `fixed` by default.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from lerobot_kanweflow.envs.pointcloud_env import PointCloudEnv

ADROIT_TASKS = {
    "door": "AdroitHandDoor-v1",
    "hammer": "AdroitHandHammer-v1",
    "pen": "AdroitHandPen-v1",
    "relocate": "AdroitHandRelocate-v1",
}
ADROIT_ACTION_DIMS = {"door": 28, "hammer": 26, "pen": 24, "relocate": 30}
ADROIT_TASK_DESCRIPTIONS = {
    "door": "Open the door with the dexterous hand",
    "hammer": "Hammer the nail into the board with the dexterous hand",
    "pen": "Rotate the pen to the target orientation with the dexterous hand",
    "relocate": "Move the ball to the target position with the dexterous hand",
}
ADROIT_AGENT_POS_DIM = 24
ADROIT_FPS = 100  # gymnasium-robotics Adroit: timestep 0.002 s x frame_skip 5
ADROIT_CAMERA = "fixed"
# World-frame box (metres), chosen from clouds of all four tasks (kanweflow-view-cloud): the table
# top is the plane z = 0 spanning about |x| < 0.6, -0.5 < y < 0.5; the box keeps the forearm,
# hand, door/hammer/board/pen/ball and the relocate target, and drops the table, legs and floor.
ADROIT_CROP_MIN = (-0.6, -0.6, 0.005)
ADROIT_CROP_MAX = (0.6, 0.6, 0.8)
_HAND_JOINT_PREFIXES = ("WR", "FF", "MF", "RF", "LF", "TH")


def resolve_adroit_task(task: str) -> str:
    """Normalise `door` / `AdroitHandDoor-v1` (any case) to the short task name."""
    name = task.strip()
    for short, gym_id in ADROIT_TASKS.items():
        if name.lower() in (short, gym_id.lower()):
            return short
    raise ValueError(f"env.task: unknown Adroit task {task!r}; expected one of {sorted(ADROIT_TASKS)}")


def hand_qpos_indices(model) -> np.ndarray:
    """qpos addresses of the 24 hand joints (names starting WR/FF/MF/RF/LF/TH), in model order."""
    import mujoco

    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    indices = np.array(
        [model.jnt_qposadr[j] for j, n in enumerate(names) if n.startswith(_HAND_JOINT_PREFIXES)]
    )
    if len(indices) != ADROIT_AGENT_POS_DIM:
        raise ValueError(f"expected {ADROIT_AGENT_POS_DIM} Adroit hand joints, found {len(indices)}: {names}")
    return indices


class AdroitPointCloudEnv(PointCloudEnv):
    """One Adroit task; `reset(seed)` fixes the object/goal placement drawn by gymnasium-robotics."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": ADROIT_FPS}
    env_type = "adroit_pointcloud"
    required_modules = ("mujoco", "gymnasium_robotics")

    def __init__(
        self,
        task: str,
        episode_length: int | None = None,
        num_points: int = 512,
        image_size: int = 84,
        camera_name: str = ADROIT_CAMERA,
        crop_min: tuple[float, float, float] = ADROIT_CROP_MIN,
        crop_max: tuple[float, float, float] = ADROIT_CROP_MAX,
        use_rgb: bool = False,
        include_pixels: bool = False,
        include_depth: bool = False,
        include_pointcloud: bool = True,
        support_planes: str = "remove",
    ):
        self.task = resolve_adroit_task(task)
        super().__init__(
            episode_length=episode_length,
            agent_pos_dim=ADROIT_AGENT_POS_DIM,
            action_dim=ADROIT_ACTION_DIMS[self.task],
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
        self.task_description = ADROIT_TASK_DESCRIPTIONS[self.task]
        self.gym_id = ADROIT_TASKS[self.task]
        self._max_episode_steps = episode_length or self._registered_episode_length()
        self._hand_qpos: np.ndarray | None = None

    def _registered_episode_length(self) -> int:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        return gym.spec(self.gym_id).max_episode_steps

    def _make_simulator(self):
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        env = gym.make(self.gym_id, disable_env_checker=True).unwrapped
        self._hand_qpos = hand_qpos_indices(env.model)
        return env

    def _agent_pos(self) -> np.ndarray:
        return self._env.data.qpos[self._hand_qpos].astype(np.float32)

    @property
    def adroit_env(self):
        """The underlying gymnasium-robotics env (for `get_env_state` / `set_env_state`)."""
        self._ensure_env()
        return self._env

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._ensure_env()
        self._env.reset(seed=seed)
        self._steps = 0
        return self.observation(), {"is_success": False, "goal_achieved": False, "task": self.task}

    def step(self, action: np.ndarray):
        self._ensure_env()
        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {action.shape}")
        _, reward, _, _, adroit_info = self._env.step(action)
        self._steps += 1
        goal_achieved = bool(adroit_info["success"])
        truncated = self._steps >= self._max_episode_steps
        info = {"is_success": goal_achieved and truncated, "goal_achieved": goal_achieved, "task": self.task}
        return self.observation(), float(reward), False, truncated, info

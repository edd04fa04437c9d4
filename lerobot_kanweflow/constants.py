"""Names every layer of the plugin shares: the policy type, observation keys, and what a key says
about its feature.

The policy (configuration, processor, modeling) and the modules below it (depth/, envs/, robots/,
serving/, export/, the observation checks, the recorder) read these from here; this module imports
nothing of the plugin, so any of them may import it.
"""

POLICY_TYPE = "kanweflow"
"""The registered policy type (`--policy.type=kanweflow`, `config.json`'s `type`)."""

OBS_POINTCLOUD = "observation.pointcloud"
"""Dataset / env key of the point cloud, (N, 3) xyz or (N, 6) xyz + rgb (the key DP3's LeRobot port uses)."""
OBS_TASK_INDEX = "observation.task_index"
"""What the network reads of the frame's task with `task_conditioning`: (1,) int64, the task string's
position in `tasks` (set by the preprocessor from the batch's `task`, never stored in a dataset)."""


def is_image_key(key: str) -> bool:
    """LeRobot's camera keys: `observation.image` and `observation.images.<camera>`."""
    return key == "observation.image" or key.startswith("observation.images.")


def is_depth_key(key: str) -> bool:
    """LeRobot names a robot's depth stream `<camera>_depth`, stored as
    `observation.images.<camera>_depth`."""
    return is_image_key(key) and key.endswith("_depth")

"""`--policy.depth.*`: depth cameras as the policy's cloud input (docs/depth.md).

With a calibration, the depth maps a dataset or robot provides (`observation.images.<cam>_depth`,
(1, H, W)) stay the policy's input features, and its preprocessor turns them into
`observation.pointcloud` (num_points, 3|6) in the robot-base frame, which the network is built for.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from lerobot.configs.video import DEFAULT_DEPTH_MIN

from .calibration import DepthCalibration, load_calibration_file, parse_calibration
from .sampling import SAMPLING_METHODS
from .support_planes import check_support_planes


@dataclass
class DepthConfig:
    """How depth maps become the cloud; without a calibration depth maps are not an input."""

    # The calibration (`kanweflow-depth-calibration/1` JSON) from a file or inline. A file is read once,
    # when the config is built, and kept inline (canonical form), so a checkpoint needs no file.
    calibration_path: str | None = None
    calibration: dict[str, Any] | None = None
    # DP3 (and the paper after it) samples 1024 points for Meta-World.
    num_points: int = 1024
    # "fps": farthest point sampling (DP3); "random": uniform without replacement (cheaper); "voxel": one
    # point per occupied voxel of `voxel_size_m` first (spatially even, like FPS), uniformly;
    # "voxel_fps": farthest point sampling over one point per occupied voxel (deterministic, far fewer
    # candidates than "fps" on a large depth map, not the same points). See `depth/sampling.py`.
    sampling: str = "fps"
    voxel_size_m: float = 0.01
    # Colour each point from its camera's `rgb_key` image (must be pixel-aligned): (N, 6) clouds.
    use_rgb: bool = False
    # The calibration's RGB cameras only colour the cloud unless this is set, which also feeds them to the
    # image encoder. RGB cameras the calibration does not name are image inputs as usual.
    rgb_as_image: bool = False
    # Pixels at or nearer than this are invalid: LeRobot stores a missing reading (0) as its depth
    # quantiser's depth_min (0.01 m by default), and no depth camera measures that close.
    min_valid_m: float = DEFAULT_DEPTH_MIN
    # On a live stream, a frame with no valid point (a sensor glitch) reuses the previous cloud for up to
    # this many frames in a row; then, or on the first frame, the step raises. 0: always raise.
    max_empty_frames: int = 3
    # "remove": each frame also drops its large horizontal surfaces (a table, a platform), so that the
    # objects on them keep their share of the N points; "keep": the crop box alone (DP3's and the
    # paper's clouds). See `depth/support_planes.py`. A checkpoint saved before this field existed
    # keeps the crop box alone: its preprocessor's depth step was saved without it.
    support_planes: str = "remove"

    def __post_init__(self):
        if self.sampling not in SAMPLING_METHODS:
            raise ValueError(f"`depth.sampling` must be one of {SAMPLING_METHODS}, got {self.sampling!r}.")
        if self.num_points < 1:
            raise ValueError(f"`depth.num_points` must be >= 1, got {self.num_points}.")
        if not self.voxel_size_m > 0:
            raise ValueError(f"`depth.voxel_size_m` must be > 0 (metres), got {self.voxel_size_m}.")
        if not self.min_valid_m >= 0:
            raise ValueError(f"`depth.min_valid_m` must be >= 0 (metres), got {self.min_valid_m}.")
        if self.max_empty_frames < 0:
            raise ValueError(f"`depth.max_empty_frames` must be >= 0, got {self.max_empty_frames}.")
        check_support_planes("depth.support_planes", self.support_planes)
        self._read_calibration()

    def _read_calibration(self) -> None:
        """Validate the calibration and keep it inline, in its canonical form."""
        source = "depth.calibration"
        if self.calibration_path is not None:
            if self.calibration is not None:
                raise ValueError(
                    "Give one of `depth.calibration_path` and `depth.calibration`, not both. A config loaded from a "
                    "checkpoint already carries its calibration inline, and the checkpoint's preprocessor its own copy, "
                    "so a new file here would not reach it; to re-calibrate a trained policy see docs/depth.md."
                )
            source = self.calibration_path
            self.calibration = load_calibration_file(self.calibration_path)
            self.calibration_path = None
        if self.calibration is not None:
            self.calibration = parse_calibration(self.calibration, source).to_dict()

    @property
    def cameras(self) -> DepthCalibration | None:
        """The parsed calibration, or None without one."""
        if self.calibration is None:
            return None
        return parse_calibration(self.calibration, "depth.calibration")

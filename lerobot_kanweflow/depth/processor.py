"""`DepthToPointCloudStep`: the preprocessor step that turns calibrated depth maps into the policy's cloud.

Registered as `kanweflow_depth_to_pointcloud` (the name saved processor JSON files refer to). The
policy's preprocessor puts it right after the device step, so the cloud is built on the policy's
device, before normalisation; `crop_box_cloud_stats` gives that cloud's normalisation statistics
(the crop box bounds every point) and `check_depth_units` refuses a calibration whose depth unit
contradicts a dataset's depth values.
"""

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.configs.video import DEFAULT_DEPTH_MIN
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry

from ..constants import OBS_POINTCLOUD
from .calibration import DepthCalibration, parse_calibration
from .config import DepthConfig
from .pointcloud import depth_to_pointcloud
from .sampling import SAMPLING_METHODS
from .support_planes import check_support_planes

# No depth camera reads beyond tens of metres, or (validly) nearer than a few centimetres: a dataset's
# largest depth below this can only be metres, above it only millimetres.
DEPTH_UNIT_SPLIT = 50.0


@ProcessorStepRegistry.register(name="kanweflow_depth_to_pointcloud")
@dataclass
class DepthToPointCloudStep(ObservationProcessorStep):
    """Replace the calibrated depth maps of an observation by one merged, sampled `observation.pointcloud`.

    Reads each camera's depth map, (B, 1, H, W) for a live frame or (B, n_obs, 1, H, W) for a training
    window (uint16 millimetres, or float in the camera's `depth_unit`), and with `use_rgb` its RGB
    image ((..., 3, H, W), [0, 1]); writes the cloud (B[, n_obs], num_points, 3|6) in the robot-base
    frame, metres, computed on the tensors' device (`pointcloud.depth_to_pointcloud`), and drops
    the depth maps. The calibration is part of the step's config, so a saved preprocessor carries it.

    A frame with no valid point inside the crop box: in a training window it is refused (it means a
    wrong calibration or a broken recording, and training on it would be silent garbage). On a live
    stream (B, 1, H, W) it is a sensor glitch more often than not, so each batch row reuses its
    previous cloud for up to `max_empty_frames` frames in a row (with a warning) rather than stopping
    the robot mid-motion; beyond that, or with no previous cloud, the step raises. `reset()` (called by
    `lerobot-rollout` at each episode) forgets the previous clouds.
    """

    calibration: dict[str, Any] = field(default_factory=dict)
    num_points: int = 1024
    sampling: str = "fps"
    voxel_size_m: float = 0.01
    use_rgb: bool = False
    min_valid_depth_m: float = DEFAULT_DEPTH_MIN
    max_empty_frames: int = 3
    # A step saved before support-plane removal existed has no such entry and keeps the crop box alone,
    # as it was trained; `depth_step_from_config` passes the config's (by default "remove").
    support_planes: str = "keep"
    key: str = OBS_POINTCLOUD
    _calibration: DepthCalibration | None = field(default=None, init=False, repr=False)
    _held: torch.Tensor | None = field(default=None, init=False, repr=False)
    _empty_run: torch.Tensor | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        self._calibration = parse_calibration(self.calibration, f"{type(self).__name__}.calibration")
        self.calibration = self._calibration.to_dict()
        if self.sampling not in SAMPLING_METHODS:
            raise ValueError(f"`sampling` must be one of {SAMPLING_METHODS}, got {self.sampling!r}.")
        if self.num_points < 1:
            raise ValueError(f"`num_points` must be >= 1, got {self.num_points}.")
        if self.max_empty_frames < 0:
            raise ValueError(f"`max_empty_frames` must be >= 0, got {self.max_empty_frames}.")
        check_support_planes("support_planes", self.support_planes)
        if self.use_rgb:
            uncoloured = [camera.name for camera in self._calibration.cameras if camera.rgb_key is None]
            if uncoloured:
                raise ValueError(
                    f"`use_rgb` needs an `rgb_key` for every camera; cameras {uncoloured} have none."
                )

    @property
    def point_dim(self) -> int:
        return 6 if self.use_rgb else 3

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        cameras = self._calibration.cameras
        depths = {
            camera.depth_key: observation[camera.depth_key]
            for camera in cameras
            if camera.depth_key in observation
        }
        rgbs = None
        if self.use_rgb:
            rgbs = {
                camera.rgb_key: observation[camera.rgb_key]
                for camera in cameras
                if camera.rgb_key in observation
            }
        cloud, counts = depth_to_pointcloud(
            depths,
            self._calibration,
            self.num_points,
            self.sampling,
            rgbs=rgbs,
            voxel_size_m=self.voxel_size_m,
            min_valid_depth_m=self.min_valid_depth_m,
            support_planes=self.support_planes,
        )
        observation = {k: v for k, v in observation.items() if k not in depths}
        observation[self.key] = self._fill_empty_frames(cloud, counts)
        return observation

    def _fill_empty_frames(self, cloud: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
        """cloud (*lead, N, D), counts (*lead,) -> cloud with empty live frames replaced by the previous cloud."""
        empty = counts == 0
        keys = self._calibration.depth_keys
        advice = (
            "check the calibration (`depth_unit`: dataset depth comes in --dataset.depth_output_unit, mm by default; "
            "`camera_to_base`; `crop_min`/`crop_max`; `max_depth_m`) and that the camera is streaming."
        )
        if counts.dim() != 1:
            if bool(empty.any()):
                frames = [tuple(index) for index in torch.nonzero(empty).tolist()]
                raise ValueError(
                    f"The depth maps {keys} have no valid pixel inside the crop box in frames {frames} (batch row, "
                    f"observation step) of this batch; {advice}"
                )
            return cloud
        if self._held is None or self._held.shape != cloud.shape or self._held.device != cloud.device:
            self._held, self._empty_run = None, torch.zeros_like(counts)
        if bool(empty.any()):
            if self._held is None:
                raise RuntimeError(
                    f"The first depth frame of {keys} has no valid pixel inside the crop box; {advice}"
                )
            self._empty_run = torch.where(empty, self._empty_run + 1, 0)
            longest = int(self._empty_run.max())
            if longest > self.max_empty_frames:
                raise RuntimeError(
                    f"{longest} depth frames in a row of {keys} had no valid pixel inside the crop box (more than "
                    f"max_empty_frames={self.max_empty_frames}); {advice}"
                )
            logging.warning(
                f"A depth frame of {keys} has no valid pixel inside the crop box; reusing the previous cloud "
                f"({longest} frame(s) in a row, at most {self.max_empty_frames})."
            )
            cloud = torch.where(empty[:, None, None], self._held, cloud)
        else:
            self._empty_run.zero_()
        self._held = cloud
        return cloud

    def reset(self) -> None:
        self._held, self._empty_run = None, None

    def get_config(self) -> dict[str, Any]:
        return {
            "calibration": self.calibration,
            "num_points": self.num_points,
            "sampling": self.sampling,
            "voxel_size_m": self.voxel_size_m,
            "use_rgb": self.use_rgb,
            "min_valid_depth_m": self.min_valid_depth_m,
            "max_empty_frames": self.max_empty_frames,
            "support_planes": self.support_planes,
            "key": self.key,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        observation = {
            k: v
            for k, v in features.get(PipelineFeatureType.OBSERVATION, {}).items()
            if k not in self._calibration.depth_keys
        }
        observation[self.key] = PolicyFeature(FeatureType.STATE, (self.num_points, self.point_dim))
        return {**features, PipelineFeatureType.OBSERVATION: observation}


def depth_step_from_config(depth: DepthConfig) -> DepthToPointCloudStep:
    """The depth -> cloud step of a `--policy.depth` group with a calibration."""
    return DepthToPointCloudStep(
        calibration=depth.calibration,
        num_points=depth.num_points,
        sampling=depth.sampling,
        voxel_size_m=depth.voxel_size_m,
        use_rgb=depth.use_rgb,
        min_valid_depth_m=depth.min_valid_m,
        max_empty_frames=depth.max_empty_frames,
        support_planes=depth.support_planes,
    )


def crop_box_cloud_stats(calibration: DepthCalibration, use_rgb: bool) -> dict[str, np.ndarray]:
    """Per-coordinate min/max of clouds built with `calibration`: the crop box (and [0, 1] per colour)."""
    low, high = list(calibration.crop_min), list(calibration.crop_max)
    if use_rgb:
        low, high = low + [0.0] * 3, high + [1.0] * 3
    return {"min": np.asarray(low, dtype=np.float32), "max": np.asarray(high, dtype=np.float32)}


def check_depth_units(calibration: DepthCalibration, dataset_stats: dict[str, dict[str, Any]] | None) -> None:
    """Refuse a calibration whose float depth unit contradicts the dataset's depth values (mm read as m or back)."""
    for camera in calibration.cameras:
        stats = (dataset_stats or {}).get(camera.depth_key) or {}
        if "max" not in stats:
            continue
        largest = float(np.max(np.asarray(stats["max"], dtype=np.float64)))
        looks_like = "m" if largest < DEPTH_UNIT_SPLIT else "mm"
        if looks_like != camera.depth_unit:
            raise ValueError(
                f"depth.calibration: `cameras.{camera.name}.depth_unit` is {camera.depth_unit!r} but the dataset's "
                f"`{camera.depth_key}` reaches {largest:g}, which is depth in {looks_like!r}; set depth_unit to "
                f"{looks_like!r} or load the dataset with --dataset.depth_output_unit={camera.depth_unit}."
            )

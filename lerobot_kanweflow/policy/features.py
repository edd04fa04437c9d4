"""What a KAN-We-Flow config's features mean: which inputs are depth maps, the cloud and the images the
network reads, and the checks of the input and output features.

Every function takes the policy's `KANWeFlowConfig` (which imports this module). The config exposes
these as its properties and LeRobot's hooks
(`validate_features`, `set_dataset_feature_metadata`); the rules live here. With a depth calibration
(`depth.calibration`), depth maps (`observation.images.<camera>_depth`) are inputs and the
preprocessor turns them into the cloud the network reads, `observation.pointcloud`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.configs.video import DEFAULT_DEPTH_MIN
from lerobot.utils.constants import ACTION, OBS_STATE

from ..cloud_layout import is_flat_cloud, recorded_cloud_shape
from ..constants import OBS_POINTCLOUD, OBS_TASK_INDEX, is_depth_key, is_image_key
from ..depth.calibration import check_calibration_features


@dataclass(frozen=True)
class DatasetDepth:
    """What the training dataset says of its depth maps: the keys it flags as depth maps
    (`info.is_depth_map`), and for those stored as video the depth a missing reading (0) comes back as
    (`video.depth_min`, m)."""

    keys: frozenset[str] = frozenset()
    floors_m: Mapping[str, float] = field(default_factory=dict)


def adopt_dataset_features(config: PreTrainedConfig, dataset_features: dict[str, dict]) -> None:
    """LeRobot's `make_policy` hook, with the dataset's features: give a cloud stored flat its (N, D)
    input feature (LeRobot reads it as its stored (N*D,) shape) and keep the dataset's depth maps
    (`config.dataset_depth`)."""
    cloud, stored = (config.input_features or {}).get(OBS_POINTCLOUD), dataset_features.get(OBS_POINTCLOUD)
    flat = stored is not None and is_flat_cloud(stored)
    if cloud is not None and flat and tuple(cloud.shape) == tuple(stored["shape"]):
        config.input_features[OBS_POINTCLOUD] = PolicyFeature(cloud.type, recorded_cloud_shape(stored))
    flagged = {key: ft for key, ft in dataset_features.items() if (ft.get("info") or {}).get("is_depth_map")}
    # Video depth is quantised with codes clamped to [depth_min, depth_max]: a 0 comes back as depth_min.
    floors = {
        key: float(ft["info"].get("video.depth_min", DEFAULT_DEPTH_MIN))
        for key, ft in flagged.items()
        if ft.get("dtype") == "video"
    }
    config.dataset_depth = DatasetDepth(frozenset(flagged), floors)


def depth_input_keys(config: PreTrainedConfig) -> set[str]:
    """Input features that are depth maps: named `*_depth`, flagged by the dataset, or calibrated."""
    inputs = set(config.input_features or {})
    keys = {key for key in inputs if is_depth_key(key)} | (inputs & config.dataset_depth.keys)
    calibration = config.depth.cameras
    if calibration is not None:
        keys |= inputs & set(calibration.depth_keys)
    return keys


def pointcloud_feature(config: PreTrainedConfig) -> PolicyFeature | None:
    """The cloud the network reads: built from depth with a calibration, else the `observation.pointcloud`
    input."""
    if config.depth.calibration is not None:
        return PolicyFeature(FeatureType.STATE, (config.depth.num_points, 6 if config.depth.use_rgb else 3))
    return (config.input_features or {}).get(OBS_POINTCLOUD)


def image_features(config: PreTrainedConfig) -> dict[str, PolicyFeature]:
    """Image encoder inputs: every camera except depth maps and (unless `depth.rgb_as_image`) the RGB
    cameras that colour the cloud."""
    excluded = depth_input_keys(config)
    calibration = config.depth.cameras
    if calibration is not None and not config.depth.rgb_as_image:
        excluded |= set(calibration.rgb_keys)
    # Images are recognised by key as well as by type: a dataset written without video/image dtype
    # still reports its cameras under these names.
    return {
        k: ft
        for k, ft in (config.input_features or {}).items()
        if (is_image_key(k) or ft.type is FeatureType.VISUAL) and k not in excluded
    }


def observation_features(config: PreTrainedConfig) -> dict[str, PolicyFeature]:
    """What the network reads, i.e. the observations after the preprocessor: state, cloud, images, and
    the task's index with `task_conditioning`."""
    features = {}
    if OBS_STATE in (config.input_features or {}):
        features[OBS_STATE] = config.input_features[OBS_STATE]
    cloud = pointcloud_feature(config)
    if cloud is not None:
        features[OBS_POINTCLOUD] = cloud
    if config.task_conditioning:
        features[OBS_TASK_INDEX] = PolicyFeature(FeatureType.STATE, (1,))
    return {**features, **image_features(config)}


def check_features(config: PreTrainedConfig) -> None:
    """Check the input/output features once, when the policy is built (names the bad field)."""
    inputs = dict(config.input_features or {})
    outputs = dict(config.output_features or {})
    if ACTION not in outputs:
        raise ValueError(f"KAN-We-Flow needs an `{ACTION}` output feature; got outputs {sorted(outputs)}.")
    action_shape = tuple(outputs[ACTION].shape)
    if len(action_shape) != 1 or action_shape[0] < 1:
        raise ValueError(f"`{ACTION}` must be a vector of shape (action_dim,), got shape {action_shape}.")

    depth_keys = depth_input_keys(config)
    calibration = config.depth.cameras
    if depth_keys and calibration is None:
        raise ValueError(
            f"The input features {sorted(depth_keys)} are depth maps. KAN-We-Flow turns depth maps into a "
            "point cloud given the cameras' calibration: pass "
            "--policy.depth.calibration_path=<calibration.json> (format: docs/depth.md), or leave them out "
            "of --policy.input_features. Depth maps are never fed to the image encoder."
        )
    colour_keys = set()
    if calibration is not None:
        check_calibration_features(calibration, inputs, depth_keys, config.depth.use_rgb)
        colour_keys = set(calibration.rgb_keys)
        for key in calibration.depth_keys:
            floor = config.dataset_depth.floors_m.get(key)
            if floor is not None and floor > config.depth.min_valid_m:
                raise ValueError(
                    f"The dataset stores `{key}` with depth_min={floor} m, so its missing readings (0) load "
                    f"as {floor} m; pass --policy.depth.min_valid_m={floor} to keep them invalid."
                )
        if OBS_POINTCLOUD in inputs:
            logging.warning(
                f"The inputs have a stored `{OBS_POINTCLOUD}` and a depth calibration: the policy uses the "
                "cloud it builds from the depth maps and ignores the stored one."
            )
    images = image_features(config)
    supported = {OBS_POINTCLOUD, OBS_STATE, *images, *depth_keys, *colour_keys}
    extra = sorted(set(inputs) - supported)
    if extra:
        raise ValueError(
            f"KAN-We-Flow does not know what to do with input features {extra}. It reads "
            f"`{OBS_POINTCLOUD}` (N, 3|6), `{OBS_STATE}` (S,), and images `observation.image` / "
            "`observation.images.<camera>` (C, H, W). Rename them (`--rename_map`) or pass "
            "`--policy.input_features` with the ones to use."
        )
    cloud = pointcloud_feature(config)
    if cloud is None and not images:
        raise ValueError(
            f"KAN-We-Flow needs a point cloud (`{OBS_POINTCLOUD}`, shape (N, 3) or (N, 6)) or at least one "
            f"camera image (`observation.image`, `observation.images.*`); got inputs {sorted(inputs)}."
        )
    if cloud is not None:
        shape = tuple(cloud.shape)
        if len(shape) != 2 or shape[1] not in (3, 6) or shape[0] < 1:
            raise ValueError(
                f"`{OBS_POINTCLOUD}` must have shape (N, 3) for xyz or (N, 6) for xyz + rgb, got {shape}."
            )
    if OBS_STATE in inputs:
        shape = tuple(inputs[OBS_STATE].shape)
        if len(shape) != 1 or shape[0] < 1:
            raise ValueError(f"`{OBS_STATE}` must be a vector of shape (state_dim,), got {shape}.")
    for key, ft in images.items():
        shape = tuple(ft.shape)
        if len(shape) != 3 or shape[0] not in (1, 3):
            raise ValueError(f"`{key}` must be an image of shape (C, H, W) with C in (1, 3), got {shape}.")

"""What a served checkpoint reads from a robot's observation, and the check of each observation against it.

LeRobot's server maps a raw observation to the policy's features with the client's own
`lerobot_features` (`build_dataset_frame`: `np.array` over every value the client's names point at,
as many names as the client lists, for every feature the client declares), and converts whatever
frame that gives. Here the features come from the checkpoint (`policy.config.input_features`, under
the client's `rename_map`), with their dtypes and shapes, and every value is checked before numpy,
torch or a processor touches it:

- a vector feature (`observation.state` (S,)): S scalars (int, float or a numpy number), one per
  robot key. The checkpoint stores no key names, so they are the client's
  (`lerobot_features[...]["names"]`), but exactly S of them, distinct, each a short str;
- a camera (`observation.images.<camera>` (C, H, W), depth maps included): the robot's `<camera>`
  frame, a numpy array of shape (H, W, C) and dtype uint8, uint16 or float32;
- a stored cloud (`observation.pointcloud` (N, D)): the robot's `pointcloud`, a float32 or float64
  numpy array of shape exactly (N, D).

Keys the checkpoint does not read are never touched, so a frame costs what the checkpoint's features
cost, whatever the client sends: `raw_bytes` before preprocessing, `frame_bytes` after it.
"""

import math
from dataclasses import dataclass

import numpy as np

from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_kanweflow.constants import OBS_POINTCLOUD, is_image_key

# The robot's key of its point cloud (`kanweflow_sim_metaworld` with `--robot.pointcloud=true`).
ROBOT_POINTCLOUD_KEY = "pointcloud"
CAMERA_PREFIX = "observation.images."
CAMERA_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32))
CLOUD_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))
MAX_NAME_CHARS = 256
MAX_TASK_CHARS = 4096
# Bytes per element after preprocessing: every feature becomes float32.
PROCESSED_ITEMSIZE = 4


class ObservationRefused(ValueError):
    """An observation, or policy instructions, that do not fit the checkpoint; the text names the key."""


def _scalar(value) -> bool:
    kind = type(value)
    return kind is int or kind is float or (isinstance(value, np.generic) and value.dtype.kind in "iuf")


@dataclass(frozen=True)
class VectorFeature:
    """`frame_key` (S,) float32 from the S robot keys `names`."""

    frame_key: str
    names: tuple[str, ...]

    def build(self, raw: dict) -> np.ndarray:
        for name in self.names:
            if name not in raw:
                raise ObservationRefused(f"the observation has no {name!r}, an entry of {self.frame_key}")
            if not _scalar(raw[name]):
                raise ObservationRefused(
                    f"{name!r} (an entry of {self.frame_key}) must be a number, got {type(raw[name]).__name__}"
                )
        return np.array([raw[name] for name in self.names], dtype=np.float32)

    @property
    def raw_bytes(self) -> int:
        return PROCESSED_ITEMSIZE * len(self.names)


@dataclass(frozen=True)
class ArrayFeature:
    """`frame_key` from the robot's `raw_key`: a numpy array of exactly `shape` and one of `dtypes`."""

    frame_key: str
    raw_key: str
    shape: tuple[int, ...]
    dtypes: tuple[np.dtype, ...]

    def build(self, raw: dict) -> np.ndarray:
        if self.raw_key not in raw:
            raise ObservationRefused(f"the observation has no {self.raw_key!r} (for {self.frame_key})")
        value = raw[self.raw_key]
        if type(value) is not np.ndarray:
            raise ObservationRefused(f"{self.raw_key!r} must be a numpy array, got {type(value).__name__}")
        if value.shape != self.shape or value.dtype not in self.dtypes:
            raise ObservationRefused(
                f"{self.raw_key!r} must be {self.shape} of {'/'.join(map(str, self.dtypes))} for the checkpoint's "
                f"{self.frame_key}, got {value.shape} {value.dtype}"
            )
        return value if self.frame_key != OBS_POINTCLOUD else value.astype(np.float32, copy=False)

    @property
    def raw_bytes(self) -> int:
        return math.prod(self.shape) * max(dtype.itemsize for dtype in self.dtypes)


def _names(client_features, frame_key: str, size: int) -> tuple[str, ...]:
    feature = client_features.get(frame_key) if isinstance(client_features, dict) else None
    names = feature.get("names") if isinstance(feature, dict) else None
    if type(names) not in (list, tuple) or len(names) != size:
        raise ObservationRefused(
            f"the checkpoint reads {frame_key} ({size},): lerobot_features[{frame_key!r}]['names'] must list the "
            f"{size} robot keys of its entries"
        )
    if (
        not all(type(name) is str and 0 < len(name) <= MAX_NAME_CHARS for name in names)
        or len(set(names)) != size
    ):
        raise ObservationRefused(
            f"lerobot_features[{frame_key!r}]['names'] must be {size} distinct non-empty str"
        )
    return tuple(names)


class ObservationSpec:
    """The raw observation a checkpoint reads, from its `input_features` (keys after the preprocessor's
    rename) and the client's `rename_map` and `lerobot_features` (for vector entry names only).

    `ignored`: input features the policy does not read (a stored cloud beside a depth calibration).
    `processed`: the features of a preprocessed frame (`frame_bytes`).
    Raises `ObservationRefused` (naming the feature) if the checkpoint reads something a robot's
    observation cannot give under this `rename_map`.
    """

    def __init__(
        self,
        input_features: dict[str, PolicyFeature],
        processed: dict[str, PolicyFeature],
        rename_map: dict[str, str],
        client_features,
        ignored: frozenset[str] = frozenset(),
    ):
        sources: dict[str, str] = {}
        for source, target in rename_map.items():
            if target in sources:
                raise ObservationRefused(
                    f"rename_map maps both {sources[target]!r} and {source!r} to {target!r}"
                )
            sources[target] = source
        self.features: list[VectorFeature | ArrayFeature] = []
        for key, feature in input_features.items():
            if key in ignored:
                continue
            frame_key = sources.get(key, key)
            shape = tuple(feature.shape)
            if key == OBS_POINTCLOUD:
                self.features.append(ArrayFeature(frame_key, ROBOT_POINTCLOUD_KEY, shape, CLOUD_DTYPES))
            elif (feature.type is FeatureType.VISUAL or is_image_key(key)) and len(shape) == 3:
                if not frame_key.startswith(CAMERA_PREFIX):
                    raise ObservationRefused(
                        f"the checkpoint reads {key}, which no robot camera gives: map one to it with rename_map "
                        f"({{'{CAMERA_PREFIX}<camera>': '{key}'}})"
                    )
                channels, height, width = shape
                self.features.append(
                    ArrayFeature(
                        frame_key, frame_key[len(CAMERA_PREFIX) :], (height, width, channels), CAMERA_DTYPES
                    )
                )
            elif len(shape) == 1:
                self.features.append(VectorFeature(frame_key, _names(client_features, frame_key, shape[0])))
            else:
                raise ObservationRefused(
                    f"the checkpoint reads {key} {shape}, which a robot's observation does not give"
                )
        self.frame_bytes = sum(
            math.prod(feature.shape) * PROCESSED_ITEMSIZE for feature in processed.values()
        )
        self.raw_bytes = sum(feature.raw_bytes for feature in self.features)

    def frame(self, raw: dict) -> dict[str, np.ndarray]:
        """The frame (LeRobot's dataset keys, images (H, W, C)) of the raw observation `raw`, every value
        checked first; raises `ObservationRefused` naming the key."""
        return {feature.frame_key: feature.build(raw) for feature in self.features}


def task_of(raw: dict) -> str:
    """The observation's task text ("" if none), refused past `MAX_TASK_CHARS`."""
    task = raw.get("task")
    if type(task) is not str:
        return ""
    if len(task) > MAX_TASK_CHARS:
        raise ObservationRefused(f"'task' is longer than {MAX_TASK_CHARS} characters")
    return task

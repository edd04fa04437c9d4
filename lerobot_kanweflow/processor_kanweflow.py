"""Pre/post-processing pipelines of KAN-We-Flow, saved and loaded with every checkpoint.

LeRobot's default pipeline (rename -> batch -> device -> normalise; unnormalise -> cpu) with three
changes. A batch of clouds stored flat ((N*D,) per frame, as `kanweflow-record` writes them:
`cloud_layout.py`) is reshaped to the (N, D) the network reads (`ObservationShapeCheckStep`). The
point cloud is normalised per x/y/z coordinate (and per colour channel) with statistics over frames
*and points*, as DP3 does. LeRobot reduces a flat cloud's statistics over frames only, which gives
one min/max per point slot and coordinate; farthest-point-sampled clouds have no meaningful slot
order, so those per-slot numbers are folded into per-coordinate ones and applied by a step of our
own (`PointCloudNormalizerStep`); an (N, D) feature's statistics LeRobot already pools per
coordinate. LeRobot's normaliser is told to normalise only what the network reads, skipping the
cloud and any depth map (`normalize_observation_keys`), a setting that survives LeRobot's stats
overrides when fine-tuning.

With a depth calibration, `DepthToPointCloudStep` (`depth/processor.py`) builds the cloud from the
depth maps right after the device step (so on the policy's device, before normalisation). Its cloud
is normalised with the crop box as min/max: every point lies strictly inside the box, so the box
bounds the data exactly like dataset statistics would, without a pass over the data, identically for
every dataset and deployment with this calibration (rgb: [0, 1]).
"""

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    TransitionKey,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from .configuration_kanweflow import KANWeFlowConfig
from .constants import OBS_POINTCLOUD, OBS_TASK_INDEX, is_image_key

# Importing the depth step registers it (`kanweflow_depth_to_pointcloud`), so that saved
# preprocessors that contain it load.
from .depth.processor import check_depth_units, crop_box_cloud_stats, depth_step_from_config
from .observation_checks import check_trailing_shapes
from .policy.task_vocabulary import check_task_vocabulary, task_indices


def pointcloud_stats_per_coordinate(
    stats: dict[str, Any], point_dim: int, key: str = OBS_POINTCLOUD
) -> dict[str, torch.Tensor]:
    """Fold per-point-slot cloud stats into per-coordinate stats, shape (D,) with D = `point_dim`.

    Per-slot stats have shape (N, D) (a 2-D cloud feature) or (N*D,) (a cloud stored flat, point after
    point: `cloud_layout.py`). Exact for min, max, mean and std (every slot holds the same number of
    frames, so the pooled mean is the mean of slot means and the pooled variance is
    mean(std^2 + mean^2) - mean^2). Quantiles cannot be pooled exactly and are dropped. Stats already
    of shape (D,) pass through. Raises ValueError naming `key` for any other shape.
    """
    as_tensor = {
        k: torch.as_tensor(np.asarray(v), dtype=torch.float64)
        for k, v in stats.items()
        if k in ("min", "max", "mean", "std")
    }
    shape = tuple(as_tensor["min"].shape)
    if shape == (point_dim,):
        return {k: v.float() for k, v in as_tensor.items()}
    per_slot = len(shape) == 2 and shape[1] == point_dim
    flat = len(shape) == 1 and shape[0] % point_dim == 0
    if not (per_slot or flat):
        raise ValueError(
            f"`{key}` statistics have shape {shape}, but the policy reads clouds of {point_dim} values per point; "
            f"expected per-coordinate ({point_dim},), per point slot (N, {point_dim}) or flat (N*{point_dim},) statistics."
        )
    flat = {k: v.reshape(-1, point_dim) for k, v in as_tensor.items()}
    folded = {"min": flat["min"].amin(0), "max": flat["max"].amax(0)}
    if "mean" in flat:
        folded["mean"] = flat["mean"].mean(0)
        if "std" in flat:
            second_moment = (flat["std"] ** 2 + flat["mean"] ** 2).mean(0)
            folded["std"] = (second_moment - folded["mean"] ** 2).clamp_min(0).sqrt()
    return {k: v.float() for k, v in folded.items()}


@ProcessorStepRegistry.register(name="kanweflow_pointcloud_add_batch_dim")
@dataclass
class AddPointCloudBatchDimStep(ObservationProcessorStep):
    """Give a single (N, D) cloud a batch dim, (1, N, D), as LeRobot's batch step does for state and images."""

    key: str = OBS_POINTCLOUD

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        cloud = observation.get(self.key)
        if isinstance(cloud, torch.Tensor) and cloud.dim() == 2:
            observation = dict(observation)
            observation[self.key] = cloud.unsqueeze(0)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"key": self.key}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="kanweflow_observation_shape_check")
@dataclass
class ObservationShapeCheckStep(ObservationProcessorStep):
    """Refuse observations whose per-step shape differs from the checkpoint's, before normalisation.

    Without it a mismatched env (say a 4-d state for a 9-d checkpoint) fails inside LeRobot's
    normaliser with a bare broadcasting error that names no feature. Images (`image_keys`) may have
    any height and width, as the image encoder resizes them; their channel count must match.

    Clouds stored flat, (..., N*D) point after point (`cloud_layout.py`), are first reshaped to the
    checkpoint's (..., N, D) (a single frame, (N*D,), to (1, N, D)): this step is in every checkpoint that has a shape check, so one
    saved before the flat layout trains on a flat dataset too. With N = 1 the two layouts cannot be
    told apart and nothing is reshaped.
    """

    shapes: dict[str, list[int]] = field(default_factory=dict)
    # None (checkpoints saved before this field existed): the keys named like images.
    image_keys: list[str] | None = None

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        cloud, shape = observation.get(OBS_POINTCLOUD), self.shapes.get(OBS_POINTCLOUD)
        flat = isinstance(cloud, torch.Tensor) and shape is not None and shape[0] > 1 and cloud.dim() >= 1
        if flat and cloud.shape[-1] == shape[0] * shape[1]:
            cloud = cloud.unflatten(-1, tuple(shape))
            # A single frame: the batch dim `AddPointCloudBatchDimStep` gives an (N, D) one.
            observation = {**observation, OBS_POINTCLOUD: cloud.unsqueeze(0) if cloud.dim() == 2 else cloud}
        image_keys = (
            self.image_keys if self.image_keys is not None else [k for k in self.shapes if is_image_key(k)]
        )
        check_trailing_shapes(observation, {k: tuple(v) for k, v in self.shapes.items()}, image_keys)
        return observation

    def get_config(self) -> dict[str, Any]:
        config: dict[str, Any] = {"shapes": {k: list(v) for k, v in self.shapes.items()}}
        if self.image_keys is not None:
            config["image_keys"] = list(self.image_keys)
        return config

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="kanweflow_pointcloud_normalizer")
@dataclass
class PointCloudNormalizerStep(ObservationProcessorStep):
    """Min-max normalise a cloud (..., N, D) to [-1, 1] per coordinate with (D,)-shaped stats.

    `stats` may be LeRobot's per-slot stats ((N, D) or flat (N*D,) arrays, folded with `point_dim` = D)
    or already folded ones; without stats the cloud passes through unchanged (a policy built from an
    env, before any data).
    """

    key: str = OBS_POINTCLOUD
    stats: dict[str, Any] | None = None
    eps: float = 1e-8
    point_dim: int | None = None
    _min: torch.Tensor | None = field(default=None, init=False, repr=False)
    _max: torch.Tensor | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        if self.stats:
            if self.point_dim is None:
                raise ValueError(
                    f"PointCloudNormalizerStep: `point_dim` (values per point of `{self.key}`) is needed to fold its "
                    "statistics."
                )
            folded = pointcloud_stats_per_coordinate(self.stats, self.point_dim, self.key)
            self._min, self._max = folded["min"], folded["max"]
        self.stats = None  # kept as tensors (saved in the safetensors state), not in the JSON config

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if self._min is None or self.key not in observation:
            return observation
        cloud = torch.as_tensor(observation[self.key])
        if cloud.shape[-1] != self._min.shape[-1]:
            raise ValueError(
                f"`{self.key}` has {cloud.shape[-1]} values per point but the normalisation stats have "
                f"{self._min.shape[-1]}; expected a cloud of shape (..., N, {self._min.shape[-1]})."
            )
        low = self._min.to(cloud.device, cloud.dtype)
        span = (self._max.to(cloud.device, cloud.dtype) - low).clamp_min(self.eps)
        observation = dict(observation)
        observation[self.key] = 2 * (cloud - low) / span - 1
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"key": self.key, "eps": self.eps}

    def state_dict(self) -> dict[str, torch.Tensor]:
        if self._min is None:
            return {}
        return {"min": self._min, "max": self._max}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        if state:
            self._min, self._max = state["min"].float(), state["max"].float()

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="kanweflow_task_index")
@dataclass
class TaskIndexStep(ObservationProcessorStep):
    """The batch's `task` strings (LeRobot's complementary data) -> `observation.task_index` (B, 1) int64,
    their positions in the checkpoint's `tasks` (policy/task_vocabulary.py); an unknown string is refused."""

    tasks: list[str] = field(default_factory=list)

    def __post_init__(self):
        check_task_vocabulary(self.tasks)

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        complementary = self.transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        task = complementary.get("task")
        if task is None:
            raise ValueError(
                f"This policy is conditioned on the task (one of {self.tasks}): the batch needs its `task` string."
            )
        tensors = [value for value in observation.values() if isinstance(value, torch.Tensor)]
        batch_size = tensors[0].shape[0] if tensors else None
        indices = task_indices(task, self.tasks, batch_size)
        device = tensors[0].device if tensors else None
        observation = dict(observation)
        observation[OBS_TASK_INDEX] = torch.tensor(indices, dtype=torch.long, device=device).unsqueeze(-1)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"tasks": list(self.tasks)}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        observation = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        observation[OBS_TASK_INDEX] = PolicyFeature(FeatureType.STATE, (1,))
        return {**features, PipelineFeatureType.OBSERVATION: observation}


def make_kanweflow_pre_post_processors(
    config: KANWeFlowConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the pipelines from `dataset_stats` as LeRobot computes them (`dataset.meta.stats`).

    Pre: rename -> add batch dim (cloud included) -> flat cloud batches to (..., N, D), shape check ->
    device -> [depth maps -> cloud, with a depth calibration] -> normalise state/images
    (LeRobot) -> normalise cloud [-> task string -> index, with task conditioning].
    Post: unnormalise action -> cpu.
    """
    other_stats = {k: v for k, v in (dataset_stats or {}).items() if k != OBS_POINTCLOUD}
    steps = make_default_policy_processor_steps(config, other_stats if dataset_stats is not None else None)
    cloud_stats = (dataset_stats or {}).get(OBS_POINTCLOUD)
    steps.normalize.normalize_observation_keys = {
        k for k in config.observation_features if k not in (OBS_POINTCLOUD, OBS_TASK_INDEX)
    }
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        AddPointCloudBatchDimStep(),
        ObservationShapeCheckStep(
            shapes={k: list(ft.shape) for k, ft in config.input_features.items()},
            image_keys=sorted(config.image_features),
        ),
        steps.to_device,
    ]
    calibration = config.depth.cameras
    if calibration is not None:
        check_depth_units(calibration, dataset_stats)
        input_steps.append(depth_step_from_config(config.depth))
        cloud_stats = crop_box_cloud_stats(calibration, config.depth.use_rgb)
    cloud = config.pointcloud_feature
    if cloud is None:
        normalize_cloud = PointCloudNormalizerStep()  # a dataset's cloud that the policy does not read
    else:
        normalize_cloud = PointCloudNormalizerStep(stats=cloud_stats, point_dim=cloud.shape[-1])
    task_steps = []
    if config.task_conditioning:
        if not config.tasks:
            raise ValueError(
                "task_conditioning: `tasks` is not set; build the policy from the dataset first (make_policy)."
            )
        task_steps.append(TaskIndexStep(tasks=list(config.tasks)))
    return make_policy_processor_pipelines(
        input_steps=[*input_steps, steps.normalize, normalize_cloud, *task_steps],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )

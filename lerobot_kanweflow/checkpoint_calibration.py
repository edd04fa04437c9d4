"""Attach or replace the depth calibration of a trained checkpoint (`kanweflow-set-calibration`,
`scripts/kanweflow_set_calibration.py`).

`set_calibration` writes a NEW checkpoint directory (the input is never modified; an existing output is
refused) that acts from live depth frames (`observation.images.<cam>_depth`, uint16 mm, as
`lerobot-rollout` hands them over) with the given calibration (`kanweflow-depth-calibration/1`,
docs/depth.md):

- A **cloud checkpoint** (trained on stored `observation.pointcloud` (N, 3|6), e.g. from
  `kanweflow-record`): its inputs become the calibration's depth maps (and, for (N, 6) clouds, their
  RGB images), and the registered depth step (`kanweflow_depth_to_pointcloud`, N points, the cloud's
  colour channels) is inserted in the saved preprocessor after the device step, where training puts
  it. The network, its weights and the cloud normaliser's statistics stay those of training, so the
  live cloud is normalised as the training clouds were. That only makes sense if the crop box keeps
  what the training clouds held: a warning names every coordinate where the training clouds' range
  (the normaliser's min/max) reaches outside the box.
- A **depth checkpoint** (trained with a calibration): the calibration is replaced in `config.json`
  and in the preprocessor's depth step. Camera names and order, depth keys, image sizes and the crop
  box must stay (the cloud normaliser of a depth checkpoint is the crop box); so must every RGB camera
  the policy reads. A camera that moved, or intrinsics re-estimated at the same resolution, is the
  change this is for.

Either way the calibration is parsed by the policy's own parser (`depth/calibration.py: parse_calibration`)
and checked against the new input features (`KANWeFlowConfig.validate_features`), and the network
must read exactly what it read before (same observation features and shapes), else nothing is written.
The depth step's settings come from the checkpoint's config and may be changed on the way with
`--policy.depth.sampling`, `--policy.depth.voxel_size_m`, `--policy.depth.min_valid_m`,
`--policy.depth.max_empty_frames` and `--policy.depth.support_planes`; for a cloud checkpoint the default
`fps` sampling is the one `kanweflow-record` samples its clouds with, and `support_planes` must be the
`--env.support_planes` its dataset was recorded with ("keep" for a dataset recorded before that field;
a depth checkpoint keeps its saved depth step's unless the flag is given). `train_config.json` (the training run, with its dataset
and features) is not copied: the new directory is for acting; resume training from the original.
"""

import dataclasses
import logging
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.processor import DeviceProcessorStep, PolicyProcessorPipeline
from lerobot.processor.converters import batch_to_transition, transition_to_batch
from lerobot.utils.constants import POLICY_PREPROCESSOR_DEFAULT_NAME

from lerobot_kanweflow.configuration_kanweflow import KANWeFlowConfig
from lerobot_kanweflow.constants import OBS_POINTCLOUD
from lerobot_kanweflow.depth.calibration import (
    CalibrationError,
    DepthCalibration,
    load_calibration_file,
    parse_calibration,
)
from lerobot_kanweflow.depth.processor import DepthToPointCloudStep
from lerobot_kanweflow.processor_kanweflow import (
    ObservationShapeCheckStep,
    PointCloudNormalizerStep,
    make_kanweflow_pre_post_processors,
)

PREPROCESSOR_FILE = f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json"
# Files of the input checkpoint that the new one writes itself or leaves out (see the module docstring).
_REWRITTEN = ("config.json", "train_config.json", PREPROCESSOR_FILE)
# The depth step's settings (fields of `config.depth`), which change how depth becomes a cloud but not what
# the network was trained on.
STEP_SETTINGS = ("sampling", "voxel_size_m", "min_valid_m", "max_empty_frames", "support_planes")
# How far (metres) the training clouds may reach past the crop box before the warning: float rounding.
CROP_TOLERANCE_M = 1e-6


def cloud_range_outside_crop_box(stats_min, stats_max, calibration: DepthCalibration) -> list[str]:
    """The coordinates where training clouds (per-coordinate min/max, (D,) with D >= 3) leave the crop box.

    Returns one message per offending axis bound, e.g. "x: the training clouds reach -0.70 m, the crop
    box keeps x > -0.68 m"; an empty list when the clouds' range lies inside the box.
    """
    problems = []
    for axis, low, high, box_low, box_high in zip(
        "xyz", stats_min[:3], stats_max[:3], calibration.crop_min, calibration.crop_max, strict=True
    ):
        if low < box_low - CROP_TOLERANCE_M:
            problems.append(
                f"{axis}: the training clouds reach {low:.4g} m, the crop box keeps {axis} > {box_low:.4g} m"
            )
        if high > box_high + CROP_TOLERANCE_M:
            problems.append(
                f"{axis}: the training clouds reach {high:.4g} m, the crop box keeps {axis} < {box_high:.4g} m"
            )
    return problems


def set_calibration(
    checkpoint: str | Path,
    calibration: Mapping[str, Any] | str | Path,
    output: str | Path,
    config: KANWeFlowConfig | None = None,
) -> Path:
    """Write a copy of `checkpoint` (a `pretrained_model` directory) that acts with `calibration` to `output`.

    calibration: the calibration dict, or the path of its JSON file. config: the checkpoint's config with
    command-line overrides applied (default: read from `checkpoint`); only the `STEP_SETTINGS` fields of
    its `depth` group may differ from the saved config. Returns `output`. Raises before writing anything if the calibration
    or the checkpoint does not fit (see the module docstring).
    """
    checkpoint, output = Path(checkpoint), Path(output)
    if not (checkpoint / "config.json").is_file() or not (checkpoint / PREPROCESSOR_FILE).is_file():
        raise FileNotFoundError(
            f"--policy.path: {checkpoint} is not a checkpoint directory (needs config.json and {PREPROCESSOR_FILE})."
        )
    if output.exists():
        raise FileExistsError(
            f"--output: {output} already exists; give a new directory (nothing is overwritten)."
        )
    saved = PreTrainedConfig.from_pretrained(checkpoint)
    config = saved if config is None else config
    if not isinstance(config, KANWeFlowConfig):
        raise ValueError(
            f"--policy.path: {checkpoint} holds a {config.type!r} policy; this command is for kanweflow."
        )
    changed = sorted(
        f.name
        for f in dataclasses.fields(KANWeFlowConfig)
        if f.init and f.name != "depth" and getattr(config, f.name) != getattr(saved, f.name)
    ) + sorted(
        f"depth.{f.name}"
        for f in dataclasses.fields(config.depth)
        if f.name not in STEP_SETTINGS and getattr(config.depth, f.name) != getattr(saved.depth, f.name)
    )
    if changed:
        raise ValueError(
            f"--policy: only the depth step's settings {[f'depth.{name}' for name in STEP_SETTINGS]} may be changed "
            f"here, not {changed} (they would change the trained policy)."
        )
    source = str(calibration) if isinstance(calibration, (str, Path)) else "--calibration"
    data = load_calibration_file(calibration) if isinstance(calibration, (str, Path)) else calibration
    new_calibration = parse_calibration(data, source)

    preprocessor = PolicyProcessorPipeline.from_pretrained(
        checkpoint,
        config_filename=PREPROCESSOR_FILE,
        to_transition=batch_to_transition,
        to_output=transition_to_batch,
    )
    saved_step = [step for step in preprocessor.steps if isinstance(step, DepthToPointCloudStep)]
    if saved_step and config.depth.support_planes == saved.depth.support_planes:
        # The saved step is how the checkpoint builds its clouds: a config.json written before the field
        # existed reads as today's default, its step (without the field) as the crop box alone.
        config = dataclasses.replace(
            config, depth=dataclasses.replace(config.depth, support_planes=saved_step[0].support_planes)
        )
    if config.depth.calibration is None:
        new_config = _cloud_to_depth(config, new_calibration, preprocessor, source)
    else:
        new_config = _replace_calibration(config, new_calibration, source)
    new_config.validate_features()
    before, after = _network_inputs(config), _network_inputs(new_config)
    if before != after:
        raise CalibrationError(
            f"{source}: with this calibration the network would read {after} instead of the {before} it was trained on."
        )
    _rewrite_preprocessor(preprocessor, new_config)

    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{output.name}.", dir=output.parent) as tmp:
        staging = Path(tmp) / output.name
        staging.mkdir()
        for item in checkpoint.iterdir():
            if item.name in _REWRITTEN or item.name.startswith(f"{POLICY_PREPROCESSOR_DEFAULT_NAME}_step_"):
                continue
            if item.is_dir():
                shutil.copytree(item, staging / item.name)
            else:
                shutil.copy2(item, staging / item.name)
        new_config._save_pretrained(staging)
        preprocessor.save_pretrained(staging, config_filename=PREPROCESSOR_FILE)
        # One rename: `output` appears complete or not at all.
        staging.rename(output)
    logging.info("Wrote %s: %s with the depth calibration %s", output, checkpoint, source)
    return output


def _network_inputs(config: KANWeFlowConfig) -> dict[str, tuple[int, ...]]:
    """What the network reads after the preprocessor: {key: shape}."""
    return {key: tuple(feature.shape) for key, feature in config.observation_features.items()}


def _cloud_to_depth(
    config: KANWeFlowConfig, calibration: DepthCalibration, preprocessor: PolicyProcessorPipeline, source: str
) -> KANWeFlowConfig:
    """A cloud checkpoint's config reading the calibration's depth maps instead of `observation.pointcloud`."""
    cloud = (config.input_features or {}).get(OBS_POINTCLOUD)
    if cloud is None:
        raise ValueError(
            f"--policy.path: the policy reads no `{OBS_POINTCLOUD}` and has no depth calibration; a calibration "
            "only serves a policy trained on point clouds or depth maps."
        )
    num_points, point_dim = cloud.shape
    use_rgb = point_dim == 6
    if use_rgb:
        uncoloured = [camera.name for camera in calibration.cameras if camera.rgb_key is None]
        if uncoloured:
            raise CalibrationError(
                f"{source}: the policy was trained on coloured clouds ({OBS_POINTCLOUD} {tuple(cloud.shape)}), so every "
                f"camera needs its pixel-aligned RGB image: `cameras.<name>.rgb_key` is missing for {uncoloured}."
            )
    normalizer = _only_step(preprocessor, PointCloudNormalizerStep)
    state = normalizer.state_dict()
    if not state:
        logging.warning(
            "The checkpoint's cloud normaliser has no statistics (a policy built before any data): the crop box "
            "cannot be checked against the training clouds."
        )
    else:
        problems = cloud_range_outside_crop_box(state["min"].tolist(), state["max"].tolist(), calibration)
        if problems:
            logging.warning(
                f"{source}: the crop box cuts away parts of the space the training clouds covered, so the live clouds "
                f"will miss points the policy saw in training: {'; '.join(problems)}. Use the crop box of the training "
                "data (kanweflow-record writes it in the dataset's meta/depth_calibration.json)."
            )
    inputs = {key: feature for key, feature in config.input_features.items() if key != OBS_POINTCLOUD}
    for camera in calibration.cameras:
        inputs[camera.depth_key] = PolicyFeature(FeatureType.VISUAL, camera.depth_shape)
        if use_rgb:
            inputs.setdefault(
                camera.rgb_key, PolicyFeature(FeatureType.VISUAL, (3, camera.height, camera.width))
            )
    # An RGB camera the policy already feeds its image encoder keeps feeding it.
    images = set(config.image_features)
    depth = dataclasses.replace(
        config.depth,
        calibration=calibration.to_dict(),
        num_points=num_points,
        use_rgb=use_rgb,
        rgb_as_image=bool(images & set(calibration.rgb_keys)),
    )
    return dataclasses.replace(config, input_features=inputs, depth=depth)


def _replace_calibration(
    config: KANWeFlowConfig, calibration: DepthCalibration, source: str
) -> KANWeFlowConfig:
    """A depth checkpoint's config with `calibration` instead of its own, which must describe the same images."""
    old = config.depth.cameras

    def refuse(what: str, was: Any, now: Any) -> None:
        raise CalibrationError(
            f"{source}: {what} is {now!r} but the policy was trained with {was!r}. Re-calibrating keeps camera names, "
            "depth keys, image sizes and the crop box (the cloud normaliser of a depth checkpoint is the crop box); "
            "record and train with the new setup instead."
        )

    if [c.name for c in calibration.cameras] != [c.name for c in old.cameras]:
        refuse("the list of cameras", [c.name for c in old.cameras], [c.name for c in calibration.cameras])
    for was, now in zip(old.cameras, calibration.cameras, strict=True):
        for field in ("depth_key", "width", "height"):
            if getattr(now, field) != getattr(was, field):
                refuse(f"`cameras.{now.name}.{field}`", getattr(was, field), getattr(now, field))
        if (config.depth.use_rgb or config.depth.rgb_as_image) and now.rgb_key != was.rgb_key:
            refuse(f"`cameras.{now.name}.rgb_key`", was.rgb_key, now.rgb_key)
    for field in ("crop_min", "crop_max"):
        if not np.allclose(getattr(calibration, field), getattr(old, field), rtol=0, atol=1e-9):
            refuse(f"`{field}`", list(getattr(old, field)), list(getattr(calibration, field)))
    return dataclasses.replace(
        config, depth=dataclasses.replace(config.depth, calibration=calibration.to_dict())
    )


def _only_step(pipeline: PolicyProcessorPipeline, step_type: type) -> Any:
    found = [step for step in pipeline.steps if isinstance(step, step_type)]
    if len(found) != 1:
        raise ValueError(
            f"--policy.path: expected one {step_type.__name__} in {PREPROCESSOR_FILE}, found {len(found)}; "
            "was the checkpoint saved by this plugin?"
        )
    return found[0]


def _depth_step(config: KANWeFlowConfig) -> DepthToPointCloudStep:
    """The depth step the policy's processor factory builds for `config` (what training would have saved)."""
    preprocessor, _ = make_kanweflow_pre_post_processors(config)
    return _only_step(preprocessor, DepthToPointCloudStep)


def _rewrite_preprocessor(preprocessor: PolicyProcessorPipeline, config: KANWeFlowConfig) -> None:
    """Put `config`'s depth step in `preprocessor` (replacing one, or after the device step) and make the shape
    check expect the depth maps (and colouring images) instead of a stored cloud."""
    steps = preprocessor.steps
    existing = [i for i, step in enumerate(steps) if isinstance(step, DepthToPointCloudStep)]
    if existing:
        steps[existing[0]] = _depth_step(config)
        return
    device = steps.index(_only_step(preprocessor, DeviceProcessorStep))
    steps.insert(device + 1, _depth_step(config))
    shape_check = _only_step(preprocessor, ObservationShapeCheckStep)
    shapes = {key: shape for key, shape in shape_check.shapes.items() if key != OBS_POINTCLOUD}
    for key, feature in config.input_features.items():
        shapes.setdefault(key, list(feature.shape))
    shape_check.shapes = shapes

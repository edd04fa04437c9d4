"""`kanweflow-depth-to-clouds`: precompute the clouds of an RGB-D dataset once, as a new dataset.

    kanweflow-depth-to-clouds --repo_id=<rgbd dataset> --root=DIR \
        --depth.calibration_path=calibration.json --output_repo_id=<user>/<name>_clouds --output_root=OUT \
        --depth.num_points=1024 --depth.sampling=fps

`--depth.*` is the `--policy.depth.*` group of a depth policy (`depth/config.py`); the source is checked
against it as `lerobot-train` checks a depth policy's dataset. What is written: `depth/conversion.py`.
"""

# No `from __future__ import annotations`: lerobot.configs.parser.wrap reads the real config class
# from `depth_to_clouds_main`'s annotation.
from dataclasses import dataclass, field

from lerobot.configs import parser
from lerobot.utils.constants import ACTION, OBS_STATE
from lerobot.utils.feature_utils import dataset_to_policy_features
from lerobot.utils.utils import init_logging

from lerobot_kanweflow.configuration_kanweflow import KANWeFlowConfig
from lerobot_kanweflow.constants import OBS_POINTCLOUD
from lerobot_kanweflow.depth.config import DepthConfig
from lerobot_kanweflow.depth.conversion import convert
from lerobot_kanweflow.depth.processor import check_depth_units, depth_step_from_config

DEPTH_OUTPUT_UNITS = ("mm", "m")


@dataclass
class DepthToCloudsConfig:
    # The LeRobot dataset with the depth features, and its local folder (None: the Hugging Face cache).
    repo_id: str | None = None
    root: str | None = None
    # The unit LeRobot loads depth in, as `--dataset.depth_output_unit`.
    depth_output_unit: str = "mm"
    # The new cloud dataset: its id and a new folder.
    output_repo_id: str | None = None
    output_root: str | None = None
    # How depth becomes the cloud, as `--policy.depth.*`; `--depth.calibration_path` is required.
    depth: DepthConfig = field(default_factory=DepthConfig)
    # Frames per call of the depth step, and data-loading processes.
    batch_size: int = 64
    num_workers: int = 0

    def __post_init__(self) -> None:
        if not self.repo_id or not self.output_repo_id or not self.output_root:
            raise ValueError(
                "kanweflow-depth-to-clouds needs `--repo_id`, `--output_repo_id` and `--output_root` "
                "(a new folder)."
            )
        if self.depth.calibration is None:
            raise ValueError("kanweflow-depth-to-clouds needs `--depth.calibration_path=<calibration.json>`.")
        if self.depth_output_unit not in DEPTH_OUTPUT_UNITS:
            raise ValueError(
                f"`depth_output_unit` must be one of {DEPTH_OUTPUT_UNITS}, got {self.depth_output_unit!r}."
            )


def depth_policy_config(dataset_meta, depth: DepthConfig) -> KANWeFlowConfig:
    """A depth policy config for this dataset, validated as `lerobot-train` validates it (calibration
    against the features, depth unit against the statistics, the depth quantiser's floor)."""
    config = KANWeFlowConfig(depth=depth)
    calibration = config.depth.cameras
    features = dataset_to_policy_features(dataset_meta.features)
    inputs = [*calibration.depth_keys, *(calibration.rgb_keys if config.depth.use_rgb else []), OBS_STATE]
    config.input_features = {key: features[key] for key in inputs if key in features}
    config.output_features = {ACTION: features[ACTION]}
    config.set_dataset_feature_metadata(dataset_meta.features)
    config.validate_features()
    check_depth_units(calibration, dataset_meta.stats)
    return config


@parser.wrap()
def depth_to_clouds_main(cfg: DepthToCloudsConfig):
    from lerobot.datasets import LeRobotDataset

    source = LeRobotDataset(cfg.repo_id, root=cfg.root, depth_output_unit=cfg.depth_output_unit)
    config = depth_policy_config(source.meta, cfg.depth)
    converted = convert(
        source,
        depth_step_from_config(config.depth),
        cfg.output_repo_id,
        cfg.output_root,
        cfg.depth_output_unit,
        batch_size=cfg.batch_size,
        num_workers=cfg.num_workers,
    )
    shape = tuple(converted.meta.features[OBS_POINTCLOUD]["shape"])
    print(
        f"wrote {converted.root}: {converted.num_episodes} episodes, {converted.num_frames} frames, "
        f"{OBS_POINTCLOUD} {shape}"
    )
    return converted


def main() -> None:
    init_logging()
    depth_to_clouds_main()


if __name__ == "__main__":
    main()

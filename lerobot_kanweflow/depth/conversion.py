"""Precompute the clouds of an RGB-D dataset once: `python -m lerobot_kanweflow.depth.conversion`.

    python -m lerobot_kanweflow.depth.conversion --repo_id=<rgbd dataset> --root=DIR \
        --calibration=calibration.json --output_repo_id=<user>/<name>_clouds --output_root=OUT \
        --depth_num_points=1024 --depth_sampling=fps

Optional: `lerobot-train --policy.depth.calibration_path=...` trains on the depth maps directly. A
CPU run spends much of each step building clouds (farthest point sampling of 64 frames per step
at batch 32); converting once and training on `observation.pointcloud` removes that cost.

The new dataset is the source with its calibrated depth maps replaced by `observation.pointcloud`
((N, 3), or (N, 6) with --depth_use_rgb), each frame's cloud built by the policy's own
`DepthToPointCloudStep` with the same settings as the `--policy.depth.*` fields of the same names,
from the depth LeRobot loads (`--depth_output_unit`, as `--dataset.depth_output_unit`). FPS is
deterministic, so these are the clouds a depth policy with those settings builds in training
(`random` and `voxel` draw new points at every visit instead). Every other feature is copied
unchanged (videos are copied, not re-encoded), a stored `observation.pointcloud` is replaced, the
cloud's statistics are computed, and `meta/depth_conversion.json` records the step's configuration.
Frames without a valid point inside the crop box are refused, as in training.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.video import DEFAULT_DEPTH_MIN
from lerobot.utils.constants import ACTION, OBS_STATE
from lerobot.utils.feature_utils import dataset_to_policy_features

from ..configuration_kanweflow import OBS_POINTCLOUD, KANWeFlowConfig
from .config import DepthConfig
from .calibration import load_calibration_file
from .processor import DepthToPointCloudStep, check_depth_units, depth_step_from_config
from .sampling import SAMPLING_METHODS
from .support_planes import SUPPORT_PLANE_MODES

CONVERSION_FILE = "meta/depth_conversion.json"


def depth_policy_config(dataset_meta, calibration: dict, **depth_fields) -> KANWeFlowConfig:
    """A depth policy config for this dataset, validated as `lerobot-train` validates it (calibration
    against the features, depth unit against the statistics, the depth quantiser's floor).

    depth_fields: fields of `DepthConfig` (`num_points`, `sampling`, ...)."""
    config = KANWeFlowConfig(depth=DepthConfig(calibration=calibration, **depth_fields))
    calibration_ = config.depth.cameras
    features = dataset_to_policy_features(dataset_meta.features)
    inputs = [*calibration_.depth_keys, *(calibration_.rgb_keys if config.depth.use_rgb else []), OBS_STATE]
    config.input_features = {key: features[key] for key in inputs if key in features}
    config.output_features = {ACTION: features[ACTION]}
    config.set_dataset_feature_metadata(dataset_meta.features)
    config.validate_features()
    check_depth_units(calibration_, dataset_meta.stats)
    return config


@torch.no_grad()
def dataset_clouds(
    dataset, step: DepthToPointCloudStep, keys: list[str], batch_size: int = 64, num_workers: int = 0
) -> np.ndarray:
    """(num_frames, N, D) float32: the step's cloud of every frame of `dataset` (reading `keys`: its
    depth and, with colour, RGB features), in index order."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
    clouds = []
    for batch in loader:
        # One observation step per frame, (B, 1, C, H, W): a training window, where a frame without a
        # valid point is refused instead of replaced by the previous cloud as on a live stream.
        observation = step.observation({key: batch[key].unsqueeze(1) for key in keys})
        clouds.append(observation[step.key][:, 0].numpy())
    return np.concatenate(clouds).astype(np.float32)


def convert(
    repo_id: str,
    root: str | Path | None,
    calibration: dict,
    output_repo_id: str,
    output_root: str | Path,
    depth_output_unit: str = "mm",
    batch_size: int = 64,
    num_workers: int = 0,
    **depth_fields,
):
    """Write the cloud dataset (module docstring) to `output_root`; returns it as a LeRobotDataset."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
    from lerobot.datasets.dataset_tools import modify_features, remove_feature
    from lerobot.datasets.io_utils import write_stats

    output_root = Path(output_root)
    if output_root.exists():
        raise FileExistsError(f"--output_root {output_root} exists; choose a new folder (nothing was written).")
    source = LeRobotDataset(repo_id, root=root, depth_output_unit=depth_output_unit)
    config = depth_policy_config(source.meta, calibration, **depth_fields)
    step = depth_step_from_config(config)
    calibration_ = config.depth.cameras
    depth_keys = calibration_.depth_keys
    clouds = dataset_clouds(
        source, step, depth_keys + (calibration_.rgb_keys if config.depth.use_rgb else []), batch_size, num_workers
    )
    feature = {"dtype": "float32", "shape": list(clouds.shape[1:]), "names": None}
    scratch = output_root.with_name(output_root.name + ".without_cloud")
    try:
        if OBS_POINTCLOUD in source.meta.features:
            # LeRobot adds a feature only under a new name: drop the stored cloud in a first copy.
            logging.warning(f"Replacing the dataset's stored `{OBS_POINTCLOUD}` by the clouds built from {depth_keys}.")
            source = remove_feature(source, OBS_POINTCLOUD, output_dir=scratch, repo_id=output_repo_id)
        converted = modify_features(
            source,
            add_features={OBS_POINTCLOUD: (clouds, feature)},
            remove_features=depth_keys,
            output_dir=output_root,
            repo_id=output_repo_id,
        )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    # The copy keeps the other features' statistics; the cloud's are computed per episode and pooled as
    # the recorder's are (LeRobot's recompute_stats cannot select rows of a 2-D feature's column).
    episodes = np.asarray(source.hf_dataset["episode_index"])
    cloud_stats = aggregate_stats([
        compute_episode_stats({OBS_POINTCLOUD: clouds[episodes == episode]}, {OBS_POINTCLOUD: feature})
        for episode in np.unique(episodes)
    ])
    write_stats({**converted.meta.stats, **cloud_stats}, output_root)
    record = {"source": {"repo_id": repo_id, "root": str(root) if root else None, "depth_output_unit": depth_output_unit}}
    record["step"] = step.get_config()
    (output_root / CONVERSION_FILE).write_text(json.dumps(record, indent=1) + "\n")
    return LeRobotDataset(output_repo_id, root=output_root)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repo_id", required=True, help="LeRobot dataset with the depth features")
    parser.add_argument("--root", default=None, help="its local folder (default: the Hugging Face cache)")
    parser.add_argument("--calibration", required=True, help="kanweflow-depth-calibration/1 JSON file")
    parser.add_argument("--output_repo_id", required=True)
    parser.add_argument("--output_root", required=True, help="a new folder for the cloud dataset")
    parser.add_argument("--depth_output_unit", default="mm", choices=["mm", "m"], help="as --dataset.depth_output_unit")
    parser.add_argument("--depth_num_points", type=int, default=1024, help="as --policy.depth.num_points")
    parser.add_argument("--depth_sampling", default="fps", choices=SAMPLING_METHODS, help="as --policy.depth.sampling")
    parser.add_argument("--depth_voxel_size_m", type=float, default=0.01, help="as --policy.depth.voxel_size_m")
    parser.add_argument("--depth_use_rgb", action="store_true", help="(N, 6) clouds, as --policy.depth.use_rgb=true")
    parser.add_argument("--depth_min_valid_m", type=float, default=DEFAULT_DEPTH_MIN, help="as --policy.depth.min_valid_m")
    parser.add_argument("--depth_support_planes", default="remove", choices=SUPPORT_PLANE_MODES,
                        help="as --policy.depth.support_planes")
    parser.add_argument("--batch_size", type=int, default=64, help="frames per call of the step")
    parser.add_argument("--num_workers", type=int, default=0, help="data-loading processes")
    args = parser.parse_args(argv)
    converted = convert(
        args.repo_id,
        args.root,
        load_calibration_file(args.calibration),
        args.output_repo_id,
        args.output_root,
        depth_output_unit=args.depth_output_unit,
        batch_size=args.batch_size,
        num_workers=args.num_workers,
        num_points=args.depth_num_points,
        sampling=args.depth_sampling,
        voxel_size_m=args.depth_voxel_size_m,
        use_rgb=args.depth_use_rgb,
        min_valid_m=args.depth_min_valid_m,
        support_planes=args.depth_support_planes,
    )
    shape = tuple(converted.meta.features[OBS_POINTCLOUD]["shape"])
    print(f"wrote {converted.root}: {converted.num_episodes} episodes, {converted.num_frames} frames, "
          f"{OBS_POINTCLOUD} {shape}")


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    main()

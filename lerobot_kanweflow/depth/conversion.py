"""Precompute the clouds of an RGB-D dataset once (`kanweflow-depth-to-clouds`,
`scripts/kanweflow_depth_to_clouds.py`).

    kanweflow-depth-to-clouds --repo_id=<rgbd dataset> --root=DIR \
        --depth.calibration_path=calibration.json --output_repo_id=<user>/<name>_clouds --output_root=OUT \
        --depth.num_points=1024 --depth.sampling=fps

Optional: `lerobot-train --policy.depth.calibration_path=...` trains on the depth maps directly. A
CPU run spends much of each step building clouds (farthest point sampling of 64 frames per step
at batch 32); converting once and training on `observation.pointcloud` removes that cost.

The new dataset is the source with its calibrated depth maps replaced by `observation.pointcloud`
((N, 3), or (N, 6) with --depth.use_rgb=true), each frame's cloud built by the policy's own
`DepthToPointCloudStep` with the settings of `--depth.*`, the `--policy.depth.*` group of a depth
policy, from the depth LeRobot loads (`--depth_output_unit`, as `--dataset.depth_output_unit`). FPS is
deterministic, so these are the clouds a depth policy with those settings builds in training
(`random` and `voxel` draw new points at every visit instead). Every other feature is copied
unchanged (videos are copied, not re-encoded), a stored `observation.pointcloud` is replaced, the
cloud's statistics are computed, and `meta/depth_conversion.json` records the step's configuration.
Frames without a valid point inside the crop box are refused, as in training.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import torch

from ..constants import OBS_POINTCLOUD
from .calibration import parse_calibration
from .processor import DepthToPointCloudStep

CONVERSION_FILE = "meta/depth_conversion.json"


@torch.no_grad()
def dataset_clouds(
    dataset, step: DepthToPointCloudStep, keys: list[str], batch_size: int = 64, num_workers: int = 0
) -> np.ndarray:
    """(num_frames, N, D) float32: the step's cloud of every frame of `dataset` (reading `keys`: its
    depth and, with colour, RGB features), in index order."""
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers
    )
    clouds = []
    for batch in loader:
        # One observation step per frame, (B, 1, C, H, W): a training window, where a frame without a
        # valid point is refused instead of replaced by the previous cloud as on a live stream.
        observation = step.observation({key: batch[key].unsqueeze(1) for key in keys})
        clouds.append(observation[step.key][:, 0].numpy())
    return np.concatenate(clouds).astype(np.float32)


def convert(
    source,
    step: DepthToPointCloudStep,
    output_repo_id: str,
    output_root: str | Path,
    depth_output_unit: str,
    batch_size: int = 64,
    num_workers: int = 0,
):
    """Write the cloud dataset of `source` (a LeRobotDataset opened with `depth_output_unit`), each frame's
    cloud built by `step` (module docstring), to `output_root`; returns it as a LeRobotDataset.

    Check `step` against `source` first, as training would (`kanweflow-depth-to-clouds` does)."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
    from lerobot.datasets.dataset_tools import modify_features, remove_feature
    from lerobot.datasets.io_utils import write_stats

    output_root = Path(output_root)
    if output_root.exists():
        raise FileExistsError(
            f"--output_root {output_root} exists; choose a new folder (nothing was written)."
        )
    provenance = {"repo_id": source.repo_id, "root": str(source.root), "depth_output_unit": depth_output_unit}
    calibration = parse_calibration(step.calibration, "depth.calibration")
    depth_keys = calibration.depth_keys
    clouds = dataset_clouds(
        source, step, depth_keys + (calibration.rgb_keys if step.use_rgb else []), batch_size, num_workers
    )
    feature = {"dtype": "float32", "shape": list(clouds.shape[1:]), "names": None}
    scratch = output_root.with_name(output_root.name + ".without_cloud")
    try:
        if OBS_POINTCLOUD in source.meta.features:
            # LeRobot adds a feature only under a new name: drop the stored cloud in a first copy.
            logging.warning(
                f"Replacing the dataset's stored `{OBS_POINTCLOUD}` by the clouds built from {depth_keys}."
            )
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
    cloud_stats = aggregate_stats(
        [
            compute_episode_stats({OBS_POINTCLOUD: clouds[episodes == episode]}, {OBS_POINTCLOUD: feature})
            for episode in np.unique(episodes)
        ]
    )
    write_stats({**converted.meta.stats, **cloud_stats}, output_root)
    record = {"source": provenance, "step": step.get_config()}
    (output_root / CONVERSION_FILE).write_text(json.dumps(record, indent=1) + "\n")
    return LeRobotDataset(output_repo_id, root=output_root)

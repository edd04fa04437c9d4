"""`kanweflow-preview-depth`: check a depth calibration on one recorded frame before training.

    kanweflow-preview-depth --repo_id=<user>/<rgbd dataset> --depth.calibration_path=calibration.json \
        --episode=0 --frame=0 --output=cloud.png   # --root=DIR for a local dataset

Builds the cloud of that frame exactly as the policy's preprocessor will (same function, and `--depth.*`
is the `--policy.depth.*` group with its defaults), prints per camera how many pixels are valid and
how many of those fall inside the crop box, the merged cloud's extent in the base frame, and saves it
as a PNG (3-D scatter beside the first camera's RGB image when the calibration names one; needs
matplotlib). A table seen by the camera should come out flat at the table's height; a wrong extrinsic
tilts or mirrors it, a wrong unit leaves no point inside the box.
"""

# No `from __future__ import annotations`: lerobot.configs.parser.wrap reads the real config class
# from `preview_main`'s annotation.
from dataclasses import dataclass, field

import numpy as np
import torch

from lerobot.configs import parser

from lerobot_kanweflow.depth.config import DepthConfig
from lerobot_kanweflow.depth.pointcloud import (
    back_project,
    depth_to_metres,
    depth_to_pointcloud,
    inside_box,
    valid_pixels,
)
from lerobot_kanweflow.envs.view_cloud import save_cloud_png


@dataclass
class PreviewDepthConfig:
    # The LeRobot dataset with the depth features, and its local folder (None: the Hugging Face cache).
    repo_id: str | None = None
    root: str | None = None
    episode: int = 0
    # The frame's index within the episode.
    frame: int = 0
    # The unit LeRobot loads depth in, as `--dataset.depth_output_unit`.
    depth_output_unit: str = "mm"
    # How depth becomes the cloud, as `--policy.depth.*`; `--depth.calibration_path` is required.
    depth: DepthConfig = field(default_factory=DepthConfig)
    output: str = "cloud.png"

    def __post_init__(self) -> None:
        if not self.repo_id:
            raise ValueError("kanweflow-preview-depth needs `--repo_id=<dataset with depth features>`.")
        if self.depth.calibration is None:
            raise ValueError("kanweflow-preview-depth needs `--depth.calibration_path=<calibration.json>`.")


@parser.wrap()
def preview_main(cfg: PreviewDepthConfig) -> None:
    from lerobot.datasets import LeRobotDataset

    depth = cfg.depth
    calibration = depth.cameras
    dataset = LeRobotDataset(
        cfg.repo_id, root=cfg.root, episodes=[cfg.episode], depth_output_unit=cfg.depth_output_unit
    )
    if not 0 <= cfg.frame < dataset.num_frames:
        raise SystemExit(
            f"--frame must be in [0, {dataset.num_frames}) for episode {cfg.episode}, got {cfg.frame}"
        )
    item = dataset[cfg.frame]
    missing = [key for key in calibration.depth_keys if key not in item]
    if missing:
        raise SystemExit(f"The dataset has no {missing}; its features: {sorted(dataset.meta.features)}")
    depths = {key: item[key][None] for key in calibration.depth_keys}
    for camera in calibration.cameras:
        depth_m = depth_to_metres(depths[camera.depth_key][:, 0], camera.depth_unit)
        valid = valid_pixels(depth_m, depth.min_valid_m, camera.max_depth_m)
        inside = valid & inside_box(back_project(depth_m, camera), calibration.crop_min, calibration.crop_max)
        depth_range = ""
        if valid.any():
            values = depth_m.flatten()[valid.flatten()]
            depth_range = f"; valid depth {float(values.min()):.3f} .. {float(values.max()):.3f} m"
        print(
            f"camera {camera.name}: {int(valid.sum())} of {valid.numel()} pixels valid, {int(inside.sum())} inside the "
            f"crop box{depth_range}"
        )
    rgbs = {key: item[key][None] for key in calibration.rgb_keys} if depth.use_rgb else None
    cloud, counts = depth_to_pointcloud(
        depths,
        calibration,
        depth.num_points,
        depth.sampling,
        rgbs=rgbs,
        voxel_size_m=depth.voxel_size_m,
        min_valid_depth_m=depth.min_valid_m,
        support_planes=depth.support_planes,
    )
    if int(counts[0]) == 0:
        raise SystemExit(
            "No valid point inside the crop box: check depth_unit, camera_to_base and crop_min/crop_max."
        )
    # A short cloud is its points then repeats of the first: show the distinct ones.
    points = cloud[0, : min(int(counts[0]), depth.num_points)].numpy()
    print(f"cloud: {int(counts[0])} valid points -> {depth.num_points}; extent in the base frame (m):")
    for axis, low, high in zip("xyz", points[:, :3].min(0), points[:, :3].max(0), strict=True):
        print(f"  {axis}: {low:+.3f} .. {high:+.3f}")
    image = None
    if calibration.rgb_keys and calibration.rgb_keys[0] in item:
        image = (item[calibration.rgb_keys[0]].permute(1, 2, 0).clamp(0, 1).numpy() * 255).astype(np.uint8)
    title = f"{cfg.repo_id} episode {cfg.episode} frame {cfg.frame}"
    print(f"saved {save_cloud_png(points, image, cfg.output, title)}")


def main() -> None:
    torch.set_grad_enabled(False)
    preview_main()


if __name__ == "__main__":
    main()

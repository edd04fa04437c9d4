"""Check a depth calibration on one recorded frame before training: `python -m lerobot_kanweflow.depth.preview`.

    python -m lerobot_kanweflow.depth.preview --repo_id=<user>/<rgbd dataset> --calibration=calibration.json \
        --episode=0 --frame=0 --output=cloud.png   # --root=DIR for a local dataset

Builds the cloud of that frame exactly as the policy's preprocessor will (same function, same
defaults), prints per camera how many pixels are valid and how many of those fall inside the crop
box, the merged cloud's extent in the base frame, and saves it as a PNG (3-D scatter beside the
first camera's RGB image when the calibration names one; needs matplotlib). A table seen by the
camera should come out flat at the table's height; a wrong extrinsic tilts or mirrors it, a wrong
unit leaves no point inside the box.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from lerobot.configs.video import DEFAULT_DEPTH_MIN

from .calibration import load_calibration_file, parse_calibration
from .pointcloud import back_project, depth_to_metres, depth_to_pointcloud, inside_box, valid_pixels
from .sampling import SAMPLING_METHODS


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repo_id", required=True, help="LeRobot dataset with the depth features")
    parser.add_argument("--root", default=None, help="local dataset folder (default: the Hugging Face cache)")
    parser.add_argument("--calibration", required=True, help="kanweflow-depth-calibration/1 JSON file")
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--frame", type=int, default=0, help="frame index within the episode")
    parser.add_argument("--depth_output_unit", default="mm", choices=["mm", "m"], help="as --dataset.depth_output_unit")
    parser.add_argument("--num_points", type=int, default=1024)
    parser.add_argument("--sampling", default="fps", choices=SAMPLING_METHODS)
    parser.add_argument("--use_rgb", action="store_true", help="colour the points (as --policy.depth.use_rgb)")
    parser.add_argument("--min_valid_m", type=float, default=DEFAULT_DEPTH_MIN, help="as --policy.depth.min_valid_m")
    parser.add_argument("--output", default="cloud.png")
    args = parser.parse_args(argv)

    from lerobot.datasets import LeRobotDataset

    from ..envs.view_cloud import save_cloud_png

    calibration = parse_calibration(load_calibration_file(args.calibration), args.calibration)
    dataset = LeRobotDataset(args.repo_id, root=args.root, episodes=[args.episode], depth_output_unit=args.depth_output_unit)
    if not 0 <= args.frame < dataset.num_frames:
        raise SystemExit(f"--frame must be in [0, {dataset.num_frames}) for episode {args.episode}, got {args.frame}")
    item = dataset[args.frame]
    missing = [key for key in calibration.depth_keys if key not in item]
    if missing:
        raise SystemExit(f"The dataset has no {missing}; its features: {sorted(dataset.meta.features)}")
    depths = {key: item[key][None] for key in calibration.depth_keys}
    for camera in calibration.cameras:
        depth_m = depth_to_metres(depths[camera.depth_key][:, 0], camera.depth_unit)
        valid = valid_pixels(depth_m, args.min_valid_m, camera.max_depth_m)
        inside = valid & inside_box(back_project(depth_m, camera), calibration.crop_min, calibration.crop_max)
        depth_range = ""
        if valid.any():
            values = depth_m.flatten()[valid.flatten()]
            depth_range = f"; valid depth {float(values.min()):.3f} .. {float(values.max()):.3f} m"
        print(
            f"camera {camera.name}: {int(valid.sum())} of {valid.numel()} pixels valid, {int(inside.sum())} inside the "
            f"crop box{depth_range}"
        )
    rgbs = {key: item[key][None] for key in calibration.rgb_keys} if args.use_rgb else None
    cloud, counts = depth_to_pointcloud(
        depths, calibration, args.num_points, args.sampling, rgbs=rgbs, min_valid_depth_m=args.min_valid_m
    )
    if int(counts[0]) == 0:
        raise SystemExit("No valid point inside the crop box: check depth_unit, camera_to_base and crop_min/crop_max.")
    # A short cloud is its points then repeats of the first: show the distinct ones.
    points = cloud[0, : min(int(counts[0]), args.num_points)].numpy()
    print(f"cloud: {int(counts[0])} valid points -> {args.num_points}; extent in the base frame (m):")
    for axis, low, high in zip("xyz", points[:, :3].min(0), points[:, :3].max(0)):
        print(f"  {axis}: {low:+.3f} .. {high:+.3f}")
    image = None
    if calibration.rgb_keys and calibration.rgb_keys[0] in item:
        image = (item[calibration.rgb_keys[0]].permute(1, 2, 0).clamp(0, 1).numpy() * 255).astype(np.uint8)
    title = f"{args.repo_id} episode {args.episode} frame {args.frame}"
    print(f"saved {save_cloud_png(points, image, args.output, title)}")


if __name__ == "__main__":
    torch.set_grad_enabled(False)
    main()

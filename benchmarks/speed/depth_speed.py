"""Per-frame cost of depth -> point cloud: `python -m benchmarks.speed.depth_speed`.

Times `lerobot_kanweflow.depth.pointcloud.depth_to_pointcloud` (what the preprocessor's
`DepthToPointCloudStep` runs: unit conversion, back-projection, validity and crop masks, packing, sampling) for each sampling
option, on a synthetic tabletop seen from above by one camera: 128x128 (the Meta-World camera) and
480x640 (a RealSense at its default resolution), with the crop box keeping about half of the pixels
and 2% of pixels invalid (holes). Prints milliseconds per frame at batch 1 (a live frame) and at the
batch of one training step (64 frames: batch 32 x 2 observation steps; the work is vectorised over
frames, and on a CPU such a batch takes the pruned FPS form), the number of valid points sampling
starts from, and the load average (other processes on the cores inflate CPU figures).
"""

from __future__ import annotations

import argparse
import os

import torch

from lerobot_kanweflow.depth.calibration import parse_calibration
from lerobot_kanweflow.depth.pointcloud import depth_to_pointcloud
from lerobot_kanweflow.depth.sampling import SAMPLING_METHODS

from ..figures import hardware
from ..flags import check_device
from .overview import measure_latency

DEPTH_KEY = "observation.images.top_depth"
# Focal lengths: Meta-World's 45-degree camera at 128 px; a RealSense D435 colour stream at 640x480.
CAMERAS = {(128, 128): 154.5, (480, 640): 615.0}
# The crop box covers this fraction of the view's half-extent on each axis (about half the pixels).
CROP_FRACTION = 0.72


def tabletop(height: int, width: int, focal: float, frames: int, device: str, seed: int = 0):
    """A camera 1 m above a table with a few boxes on it; returns (uint16 mm depth (F, 1, H, W), calibration)."""
    generator = torch.Generator().manual_seed(seed)
    depth = torch.full((frames, 1, height, width), 1000.0)
    for f in range(frames):
        for _ in range(6):
            v, u = torch.randint(0, height - height // 6, (2,), generator=generator).tolist()
            box_height = float(torch.rand((), generator=generator)) * 200
            depth[f, 0, v : v + height // 6, u : u + width // 6] -= box_height
    depth[torch.rand(depth.shape, generator=generator) < 0.02] = 0  # sensor holes
    half_x, half_y = width / 2 / focal, height / 2 / focal
    calibration = {
        "format": "kanweflow-depth-calibration/1",
        "cameras": {
            "top": {
                "depth_key": DEPTH_KEY,
                "width": width,
                "height": height,
                "fx": focal,
                "fy": focal,
                "cx": width / 2 - 0.5,
                "cy": height / 2 - 0.5,
                # Looking straight down from 1 m: camera +z is base -z, camera +y (image down) is base -y.
                "camera_to_base": [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1.0], [0, 0, 0, 1]],
            }
        },
        "crop_min": [-CROP_FRACTION * half_x, -CROP_FRACTION * half_y, -0.01],
        "crop_max": [CROP_FRACTION * half_x, CROP_FRACTION * half_y, 0.5],
    }
    return depth.to(torch.uint16).to(device), parse_calibration(calibration)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    parser.add_argument("--points", type=int, default=1024, help="N, points per cloud")
    parser.add_argument(
        "--batches", type=int, nargs="+", default=[1, 64], help="frames per call (64: a training step)"
    )
    parser.add_argument("--sampling", nargs="+", default=list(SAMPLING_METHODS), choices=SAMPLING_METHODS)
    parser.add_argument("--sizes", nargs="+", default=["128x128", "480x640"], help="HxW depth map sizes")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per figure (after one warm-up)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    args = parser.parse_args(argv)
    check_device(args.device)
    torch.set_num_threads(args.threads)
    sizes = []
    for size in args.sizes:
        height, width = (int(x) for x in size.lower().split("x"))
        if (height, width) not in CAMERAS:
            raise SystemExit(f"--sizes: expected some of {[f'{h}x{w}' for h, w in CAMERAS]}, got {size!r}")
        sizes.append((height, width))

    def load() -> str:
        return ", ".join(f"{value:.2f}" for value in os.getloadavg())

    info = hardware()
    print(
        f"device {args.device} ({info.get('gpu', info['cpu'])}), torch {info['torch']}, {torch.get_num_threads()} threads, "
        f"{info['cpu_count']} CPUs, load average {load()}"
    )
    print(
        f"{'depth map':>10} {'valid pts':>10} {'batch':>5} {'sampling':>8} {'ms/frame':>10}  timing of one call"
    )
    for height, width in sizes:
        for batch in args.batches:
            depth, calibration = tabletop(height, width, CAMERAS[(height, width)], batch, args.device)
            for method in args.sampling:
                torch.manual_seed(0)

                def call(depth=depth, calibration=calibration, method=method):
                    cloud, counts = depth_to_pointcloud({DEPTH_KEY: depth}, calibration, args.points, method)
                    if cloud.is_cuda:
                        torch.cuda.synchronize()
                    return counts

                counts = call()
                timing = measure_latency(call, args.repeats, warmup=1)
                print(
                    f"{height:>4}x{width:<5} {int(counts.float().mean()):>10} {batch:>5} {method:>8} "
                    f"{timing.median_ms / batch:>10.2f}  {timing}"
                )
    print(f"load average at the end {load()}")


if __name__ == "__main__":
    main()

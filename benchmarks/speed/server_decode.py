"""What the policy server's decoder costs per observation: `python -m benchmarks.speed.server_decode`.

Decodes one pickled `TimedObservation` as LeRobot's `robot_client` sends it (the sim robot's state and
a 1024-point cloud; then with a 640x480 RGB and depth frame added) with `restricted_pickle.loads` and
with plain `pickle.loads`, and prints the median and p90 per call and the load average.
"""

import argparse
import os
import pickle  # nosec: the reference the restricted decoder is compared with, on our own bytes
import statistics
import time

import numpy as np

from lerobot.async_inference.helpers import TimedObservation

from lerobot_kanweflow.robots.metaworld_sim_robot import STATE_NAMES
from lerobot_kanweflow.serving import restricted_pickle


def observations() -> dict[str, dict]:
    rng = np.random.default_rng(0)
    cloud = {
        **{
            name: float(value)
            for name, value in zip(STATE_NAMES, rng.normal(size=len(STATE_NAMES)), strict=True)
        },
        "pointcloud": rng.normal(size=(1024, 3)).astype(np.float32),
        "task": "reach",
    }
    cameras = {
        **cloud,
        "front": rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
        "front_depth": rng.integers(0, 5000, (480, 640, 1), dtype=np.uint16),
    }
    return {"state + 1024-point cloud": cloud, "+ 640x480 RGB + depth": cameras}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--repeats", type=int, default=3000, help="decodes of the cloud message (a tenth with cameras)"
    )
    args = parser.parse_args(argv)
    print("load average at start", os.getloadavg())
    for index, (name, raw) in enumerate(observations().items()):
        data = pickle.dumps(
            TimedObservation(timestamp=time.time(), timestep=7, observation=raw, must_go=True)
        )
        repeats = args.repeats if index == 0 else max(args.repeats // 10, 1)
        for label, loads in (
            ("pickle.loads", pickle.loads),
            ("restricted_pickle.loads", restricted_pickle.loads),
        ):
            samples = []
            for _ in range(repeats):
                start = time.perf_counter()
                loads(data)
                samples.append(time.perf_counter() - start)
            samples.sort()
            print(
                f"{name:26s} {len(data):8d} B  {label:24s} median {statistics.median(samples) * 1e3:7.3f} ms  "
                f"p90 {samples[int(0.9 * len(samples))] * 1e3:7.3f} ms  ({repeats} decodes)"
            )
    print("load average at end", os.getloadavg())


if __name__ == "__main__":
    main()

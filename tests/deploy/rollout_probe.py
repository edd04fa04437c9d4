"""Run `lerobot-rollout` unchanged while counting what the policy computes.

Usage: `python rollout_probe.py <lerobot-rollout arguments>`.

LeRobot's own `main()` runs the rollout; before, three class methods are wrapped to count calls:
`KANWeFlowPolicy.predict_action_chunk` (chunks), `KANWeFlowModel.velocity` (network evaluations) and
`DepthToPointCloudStep.observation` (depth frames turned into clouds by the preprocessor). At exit the
counts are printed as one line `KANWEFLOW_PROBE chunks=<n> network=<n> clouds=<n>`.
"""

import atexit
import sys
import threading

COUNTS = {"chunks": 0, "network": 0, "clouds": 0}
_LOCK = threading.Lock()  # LeRobot's RTC engine computes chunks in its own thread


def _counted(owner, name: str, key: str) -> None:
    original = getattr(owner, name)

    def wrapper(*args, **kwargs):
        with _LOCK:
            COUNTS[key] += 1
        return original(*args, **kwargs)

    setattr(owner, name, wrapper)


def install() -> None:
    from lerobot_kanweflow.depth.processor import DepthToPointCloudStep
    from lerobot_kanweflow.modeling_kanweflow import KANWeFlowModel, KANWeFlowPolicy

    _counted(KANWeFlowPolicy, "predict_action_chunk", "chunks")
    _counted(KANWeFlowModel, "velocity", "network")
    _counted(DepthToPointCloudStep, "observation", "clouds")
    atexit.register(
        lambda: print("KANWEFLOW_PROBE " + " ".join(f"{k}={v}" for k, v in COUNTS.items()), flush=True)
    )


if __name__ == "__main__":
    install()
    from lerobot.scripts.lerobot_rollout import main

    sys.argv = ["lerobot-rollout", *sys.argv[1:]]
    sys.exit(main())

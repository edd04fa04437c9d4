"""`lerobot-rollout` on the sim robot from its live depth frames: the path of a real arm with a depth camera.

A depth checkpoint (trained on `kanweflow-record`'s RGB-D frames with the robot's calibration) runs
with sync inference and with RTC; a checkpoint trained on the env's stored clouds runs once
`kanweflow-set-calibration` has given it the robot's calibration. The probe counts, inside the
rollout process, chunks, network evaluations and depth frames turned into clouds by the preprocessor.
"""

import pytest
from deploy_helpers import depth_checkpoint, env_cloud_checkpoint, robot_calibration_file, rollout

from lerobot_kanweflow.checkpoint_calibration import set_calibration

pytest.importorskip("metaworld")


def check_acts_from_depth(counts: dict[str, int]) -> None:
    assert counts["chunks"] > 0 and counts["network"] == counts["chunks"], counts  # one evaluation per chunk
    assert counts["clouds"] >= counts["chunks"], counts  # every chunk read a cloud built from a depth frame


def test_depth_checkpoint_sync(tmp_path):
    _, counts = rollout(depth_checkpoint(), tmp_path, "--return_to_initial_position=false")
    check_acts_from_depth(counts)
    # Sync inference preprocesses every control tick's frame, also on the ticks a queued chunk serves
    # (how many ticks fit in the 2 s depends on the machine's load: count them, not the seconds).
    assert counts["clouds"] >= counts["actions"] > counts["chunks"], counts


def test_depth_checkpoint_rtc(tmp_path):
    log, counts = rollout(
        depth_checkpoint(),
        tmp_path,
        "--inference.type=rtc",
        "--inference.queue_threshold=1",
        "--return_to_initial_position=false",
    )
    check_acts_from_depth(counts)
    assert "RTC inference error" not in log and "Fatal error in RTC thread" not in log, log[-6000:]


def test_cloud_checkpoint_acts_from_depth_with_the_robots_calibration(tmp_path):
    converted = set_calibration(
        env_cloud_checkpoint(), robot_calibration_file(), tmp_path / "cloud_from_depth"
    )
    _, counts = rollout(converted, tmp_path, "--return_to_initial_position=false")
    check_acts_from_depth(counts)

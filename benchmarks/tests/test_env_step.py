"""benchmarks.speed.env_step's plumbing: each version's figures come from that version's plugin, and one
version's run sees the same clouds every time. (The timings are printed by the command, not tested.)"""

import pytest

from benchmarks.speed import env_step
from benchmarks.speed.checkout import REPOSITORY


@pytest.mark.slow
def test_a_child_runs_the_plugin_of_the_root_it_is_given_and_the_clouds_repeat(tmp_path):
    baseline = env_step.unpack_plugin("HEAD", tmp_path / "baseline")
    runs = [
        env_step.in_child(root, tmp_path, "steps", "reach-v3", "16", "3", "1")
        for root in (baseline, REPOSITORY)
    ]
    assert runs[0]["plugin"] == str(baseline / "lerobot_kanweflow")
    assert runs[1]["plugin"] == str(REPOSITORY / "lerobot_kanweflow")
    assert runs[0]["cloud_digest"] == runs[1]["cloud_digest"]  # HEAD and this checkout build the same clouds
    assert runs[0]["step_ms"] > runs[0]["mujoco_step_ms"] > 0

"""`python -m benchmarks.object_points`: cloud points near a Meta-World task's object."""

import numpy as np
import pytest

pytest.importorskip("metaworld")

from benchmarks import object_points  # noqa: E402


def test_counts_span_none_to_every_point():
    # Closed bounds: a radius wider than the workspace holds every point of every frame, a vanishing one none.
    everything = object_points.object_point_counts("push-wall-v3", 64, episodes=1, episode_length=3, radius=100.0)
    nothing = object_points.object_point_counts("push-wall-v3", 64, episodes=1, episode_length=3, radius=1e-9)
    assert everything == {"per_frame": [64, 64, 64], "at_reset": [64], "distinct": [64, 64, 64]}
    assert nothing == {"per_frame": [0, 0, 0], "at_reset": [0], "distinct": [64, 64, 64]}


def test_repeated_points_count_once(monkeypatch):
    # A cloud larger than its crop repeats points: a 64-point cloud made of 16 points, each 4 times.
    from lerobot_kanweflow.envs.metaworld_pointcloud import MetaworldPointCloudEnv

    observation = MetaworldPointCloudEnv.observation

    def repeated(self):
        obs = observation(self)
        obs["pointcloud"] = np.tile(obs["pointcloud"][:16], (4, 1))
        return obs

    monkeypatch.setattr(MetaworldPointCloudEnv, "observation", repeated)
    counts = object_points.object_point_counts("push-wall-v3", 64, episodes=1, episode_length=1, radius=100.0)
    assert counts == {"per_frame": [16], "at_reset": [16], "distinct": [16]}


def test_the_puck_is_in_the_cloud_and_more_points_find_more_of_it():
    small = object_points.object_point_counts("push-wall-v3", 256, episodes=1, episode_length=1, radius=0.03)
    large = object_points.object_point_counts("push-wall-v3", 1024, episodes=1, episode_length=1, radius=0.03)
    assert 0 < small["at_reset"][0] < large["at_reset"][0] < 1024


def test_cli_prints_a_row_per_task_and_size(capsys):
    rows = object_points.main(["--tasks=push-wall-v3", "--points=64,128", "--episodes=1", "--episode_length=2"])
    assert [(r["task"], r["points"]) for r in rows] == [("push-wall-v3", 64), ("push-wall-v3", 128)]
    assert capsys.readouterr().out.count("| push-wall-v3 |") == 2
    with pytest.raises(SystemExit, match="--points"):
        object_points.main(["--points=many"])

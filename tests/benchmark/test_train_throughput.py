"""benchmarks.train_throughput's part that needs no training run: the baseline's files.
(The command itself runs at --quick sizes as a docs command, tests/docs/test_doc_commands.py.)"""

import subprocess

from benchmarks import train_throughput


def test_the_baseline_is_the_commits_files(tmp_path):
    root = train_throughput.unpack_commit("HEAD", tmp_path / "baseline")
    path = "lerobot_kanweflow/configuration_kanweflow.py"
    committed = subprocess.run(["git", "-C", str(train_throughput.REPOSITORY), "show", f"HEAD:{path}"],
                               capture_output=True, check=True).stdout
    assert (root / path).read_bytes() == committed
    assert (root / "lerobot_policy_kanweflow").is_dir()  # the module LeRobot's plugin discovery imports


def test_the_runs_train_the_demos_widths_as_lerobot_train_flags():
    assert train_throughput.override_flags(train_throughput.WIDTHS["demo"]) == [
        "--policy.down_dims=[128,256,512]",
        "--policy.blocks_per_stage=1",
        "--policy.pointcloud_hidden_dims=[32,64,128]",
    ]
    assert train_throughput.WIDTHS["paper"] == {}

"""benchmarks.speed.train_throughput's part that needs no training run: the baseline's files.
(The command itself runs at --quick sizes as a docs command, tests/docs/test_doc_commands.py.)"""

import subprocess

import pytest

from benchmarks.speed import train_throughput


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


def test_the_baseline_trains_on_n_by_3_clouds_and_this_checkout_on_both_layouts():
    """The baseline reads no flat clouds; `current_array2d` beside it isolates what the layout changes."""
    assert set(train_throughput.VERSION_LAYOUT) == set(train_throughput.VERSION_FLAGS)
    assert train_throughput.VERSION_LAYOUT["baseline"] == train_throughput.VERSION_LAYOUT["current_array2d"] == "array2d"
    assert train_throughput.VERSION_LAYOUT["current"] == train_throughput.VERSION_LAYOUT["current_bf16"] == "flat"
    assert train_throughput.VERSION_FLAGS["current_array2d"] == train_throughput.VERSION_FLAGS["current"] == []


def test_an_unknown_widths_name_is_refused_by_flag():
    with pytest.raises(SystemExit, match="--widths: unknown \\['tiny'\\]"):
        train_throughput.main(["--baseline=HEAD", "--widths=demo,tiny"])

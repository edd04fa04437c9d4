"""benchmarks.speed.train_throughput's part that needs no training run: the baseline's files, the flags.
(The command itself runs at --quick sizes as a docs command, tests/docs/test_doc_commands.py.)"""

import subprocess

import pytest

from benchmarks.speed import train_throughput
from benchmarks.speed.checkout import REPOSITORY, unpack_commit


def test_the_baseline_is_the_commits_files(tmp_path):
    root = unpack_commit("HEAD", tmp_path / "baseline")
    path = "lerobot_kanweflow/configuration_kanweflow.py"
    committed = subprocess.run(
        ["git", "-C", str(REPOSITORY), "show", f"HEAD:{path}"], capture_output=True, check=True
    ).stdout
    assert (root / path).read_bytes() == committed
    assert (root / "lerobot_policy_kanweflow").is_dir()  # the module LeRobot's plugin discovery imports


def test_an_unknown_widths_name_is_refused_by_flag():
    with pytest.raises(SystemExit, match="--widths: unknown \\['tiny'\\]"):
        train_throughput.main(["--baseline=HEAD", "--widths=demo,tiny"])

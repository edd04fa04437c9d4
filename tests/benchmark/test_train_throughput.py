"""benchmarks.train_throughput's parts that need no training run: the log it reads and the baseline's files.
(The command itself runs at --quick sizes as a docs command, tests/docs/test_doc_commands.py.)"""

import subprocess

from benchmarks import train_throughput


def test_the_timing_lines_of_a_lerobot_train_log_are_read_and_others_skipped():
    line = ("INFO 2026-12-20 14:00:01 ot_train.py:650 step:10 smpl:320 ep:1 epch:0.62 loss:0.512 grdn:1.204 "
            "lr:1.0e-04 updt_s:0.251 data_s:0.083")
    assert train_throughput.log_window(line) == {"step": 10, "updt_s": 0.251, "data_s": 0.083}
    assert train_throughput.log_window("INFO Creating dataset; updt_s comes later") is None
    assert train_throughput.log_window("INFO 'log10_cfm_loss': -2.9, substep:3 updt_s:0.2") is None


def test_the_baseline_is_the_commits_files(tmp_path):
    root = train_throughput.unpack_commit("HEAD", tmp_path / "baseline")
    path = "lerobot_kanweflow/configuration_kanweflow.py"
    committed = subprocess.run(["git", "-C", str(train_throughput.REPOSITORY), "show", f"HEAD:{path}"],
                               capture_output=True, check=True).stdout
    assert (root / path).read_bytes() == committed
    assert (root / "lerobot_policy_kanweflow").is_dir()  # the module LeRobot's plugin discovery imports

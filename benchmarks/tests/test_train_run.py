"""benchmarks.speed.train_run against a stand-in `lerobot-train` that prints LeRobot's log lines at known times."""

import os
import stat
import time

import pytest

from benchmarks.speed import train_run


def test_the_timing_lines_of_a_lerobot_train_log_are_read_and_others_skipped():
    line = (
        "INFO 2026-12-20 14:00:01 ot_train.py:650 step:10 smpl:320 ep:1 epch:0.62 loss:0.512 grdn:1.204 "
        "lr:1.0e-04 updt_s:0.251 data_s:0.083"
    )
    assert train_run.log_window(line) == {"step": 10, "updt_s": 0.251, "data_s": 0.083}
    assert train_run.log_window("INFO Creating dataset; updt_s comes later") is None
    assert train_run.log_window("INFO 'log10_cfm_loss': -2.9, substep:3 updt_s:0.2") is None


def test_the_rate_counts_the_samples_between_the_first_and_last_line():
    windows = [
        {"step": 10, "arrived_s": 100.0},
        {"step": 20, "arrived_s": 101.0},
        {"step": 40, "arrived_s": 104.0},
    ]
    assert train_run.wall_clock_rate(windows, 32) == pytest.approx(32 * 30 / 4.0)
    with pytest.raises(ValueError, match="windows"):
        train_run.wall_clock_rate(windows[:1], 32)


def _stand_in(tmp_path, monkeypatch, script: str):
    """`lerobot-train` replaced by a shell script (what train_run finds next to the interpreter)."""
    path = tmp_path / "bin" / "lerobot-train"
    path.parent.mkdir()
    path.write_text("#!/bin/sh\n" + script)
    path.chmod(path.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setattr(train_run, "BIN", path.parent)


def test_the_rate_is_the_wall_clock_of_the_log_lines_arrival(tmp_path, monkeypatch):
    # data_s, the longest wait of a window in LeRobot's log, is large here: the wall-clock rate must not use it.
    _stand_in(
        tmp_path,
        monkeypatch,
        "\n".join(
            [
                "echo 'INFO step:10 smpl:320 loss:0.5 updt_s:0.100 data_s:0.900'",
                "sleep 1",
                "echo 'INFO step:20 smpl:640 loss:0.4 updt_s:0.200 data_s:0.900'",
                "echo 'INFO step:30 smpl:960 loss:0.3 updt_s:0.400 data_s:0.700'",
            ]
        )
        + "\n",
    )
    run = train_run.train_run(
        tmp_path / "data", tmp_path / "out", [], batch_size=32, steps=30, log_freq=10, env=dict(os.environ)
    )
    assert len(run["windows"]) == 3
    assert 32 * 20 / 1.6 < run["samples_per_s"] < 32 * 20 / 0.95  # about 640 samples over the 1 s sleep
    assert run["update_s"] == pytest.approx(0.3) and run["data_s"] == pytest.approx(
        0.8
    )  # medians after the first


def test_a_failed_or_stuck_run_says_so_with_its_log(tmp_path, monkeypatch):
    _stand_in(tmp_path, monkeypatch, "echo 'ValueError: no such dataset'\nexit 3\n")
    with pytest.raises(RuntimeError, match=r"failed \(3\)(.|\n)*no such dataset"):
        train_run.train_run(tmp_path / "data", tmp_path / "out", [], 32, 10, 5)
    (tmp_path / "bin" / "lerobot-train").write_text(
        "#!/bin/sh\necho 'INFO step:5 updt_s:0.1 data_s:0.0'\nexec sleep 60\n"
    )
    start = time.perf_counter()
    with pytest.raises(RuntimeError, match=r"ran past 1 s(.|\n)*step:5"):
        train_run.train_run(tmp_path / "data", tmp_path / "out", [], 32, 10, 5, timeout_s=1)
    assert time.perf_counter() - start < 30
    (tmp_path / "bin" / "lerobot-train").write_text("#!/bin/sh\necho 'INFO step:5 updt_s:0.1 data_s:0.0'\n")
    with pytest.raises(RuntimeError, match="fewer than two timing lines"):
        train_run.train_run(tmp_path / "data", tmp_path / "out", [], 32, 10, 5)

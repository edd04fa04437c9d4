"""One short `lerobot-train` run of the kanweflow policy, timed as its user waits for it.

Its rate is the wall-clock one: samples trained between the first and the last log line over the
time between their arrival (read as lerobot-train prints them), so the start-up and the first log
window are left out and data loading, the pre-processor and logging are in. Beside it, LeRobot's own
parts, medians over the log windows after the first: `updt_s` (forward, backward, clipping,
optimizer, `update()`) and `data_s` (the longest wait for a batch in the window: LeRobot's
`MetricsTracker` keeps the max, so batch / (updt_s + data_s) would understate the rate).
"""

from __future__ import annotations

import re
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

BIN = Path(sys.executable).parent
_LOG_FIELD = re.compile(r"\b(step|updt_s|data_s):([0-9.]+)")


def log_window(line: str) -> dict[str, float] | None:
    """The step, `updt_s` and `data_s` of a lerobot-train log line, or None for another line."""
    fields = dict(_LOG_FIELD.findall(line))
    if not {"step", "updt_s", "data_s"} <= fields.keys():
        return None
    return {name: float(value) for name, value in fields.items()}


def wall_clock_rate(windows: list[dict], batch_size: int) -> float:
    """Samples/s between the first and the last of `windows` ({"step", "arrived_s"} each, in order)."""
    if len(windows) < 2:
        raise ValueError(f"windows: need two log lines to time the steps between them, got {len(windows)}")
    first, last = windows[0], windows[-1]
    return batch_size * (last["step"] - first["step"]) / (last["arrived_s"] - first["arrived_s"])


def train_run(
    dataset_root: str | Path,
    output_dir: str | Path,
    policy_flags: list[str],
    batch_size: int,
    steps: int,
    log_freq: int,
    num_workers: int = 1,
    streaming: bool = True,
    device: str = "cpu",
    env: dict[str, str] | None = None,
    timeout_s: float = 1800,
) -> dict:
    """Train for `steps` steps with `policy_flags` (`--policy.*`) in environment `env` (default: this
    process's) and time it.

    Returns samples_per_s (wall clock), update_s and data_s (LeRobot's, medians) and the log windows
    ({"step", "updt_s", "data_s", "arrived_s"} each). Raises RuntimeError, with the log's tail, when
    lerobot-train fails, runs past `timeout_s` (it is killed) or logs fewer than two timing lines.
    """
    dataset_root = Path(dataset_root)
    command = [
        str(BIN / "lerobot-train"),
        "--policy.type=kanweflow",
        f"--dataset.repo_id=local/{dataset_root.name}",
        f"--dataset.root={dataset_root}",
        f"--dataset.streaming={str(streaming).lower()}",
        f"--num_workers={num_workers}",
        f"--batch_size={batch_size}",
        f"--steps={steps}",
        f"--log_freq={log_freq}",
        "--save_checkpoint=false",
        "--env_eval_freq=0",
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        f"--output_dir={output_dir}",
        *policy_flags,
    ]
    windows, tail = [], []
    with subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    ) as proc:
        # Reading the output blocks, so the time limit is a timer that kills the run.
        timer = threading.Timer(timeout_s, proc.kill)
        timer.start()
        try:
            for line in proc.stdout:  # LeRobot's logging writes each record at once: it arrives when logged
                window = log_window(line)
                if window is not None:
                    windows.append({**window, "arrived_s": time.perf_counter()})
                tail = (tail + [line])[-200:]
            returncode = proc.wait()
        finally:
            timed_out = not timer.is_alive()
            timer.cancel()
    log_tail = "".join(tail)[-4000:]
    if timed_out and returncode != 0:
        raise RuntimeError(f"lerobot-train ran past {timeout_s} s and was stopped:\n{log_tail}")
    if returncode != 0:
        raise RuntimeError(f"lerobot-train failed ({returncode}):\n{log_tail}")
    if len(windows) < 2:
        raise RuntimeError(f"lerobot-train logged fewer than two timing lines:\n{log_tail}")
    return {
        "samples_per_s": wall_clock_rate(windows, batch_size),
        "update_s": statistics.median(w["updt_s"] for w in windows[1:]),
        "data_s": statistics.median(w["data_s"] for w in windows[1:]),
        "windows": windows,
    }

"""Running LeRobot's command-line tools from the tests (subprocesses, offline, CPU)."""

import os
import subprocess
import sys
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file
from tiny_policy import TINY_POLICY_KWARGS

BIN = Path(sys.executable).parent
PROBE = Path(__file__).parent / "reliability" / "train_probe.py"
ENV = {
    **os.environ,
    "HF_HUB_OFFLINE": "1",
    "MUJOCO_GL": "egl",
    "WANDB_MODE": "disabled",
    # Same thread count in every run: CPU kernels are bit-reproducible for a fixed thread count.
    "OMP_NUM_THREADS": "2",
}


def policy_flags(kwargs: dict = TINY_POLICY_KWARGS) -> list[str]:
    """`--policy.<key>=<value>` flags; tuples as draccus lists `[a,b]`."""
    out = []
    for key, value in kwargs.items():
        if isinstance(value, tuple):
            value = "[" + ",".join(map(str, value)) + "]"
        out.append(f"--policy.{key}={value}")
    return out


def train_flags(
    dataset, output_dir: Path, steps: int, batch_size: int, save_freq: int, seed: int = 7
) -> list[str]:
    """A fresh `lerobot-train` run of the tiny KAN-We-Flow policy on `dataset` (single-process loading)."""
    return [
        "--policy.type=kanweflow",
        f"--dataset.repo_id={dataset.repo_id}",
        f"--dataset.root={dataset.root}",
        f"--output_dir={output_dir}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={save_freq}",
        "--log_freq=1",
        "--env_eval_freq=0",
        "--num_workers=0",
        f"--seed={seed}",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        *policy_flags(),
    ]


def run(cmd: list, timeout: int = 900, expect_ok: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, env=ENV)
    if expect_ok:
        assert proc.returncode == 0, (
            f"{' '.join(map(str, cmd))}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-6000:]}"
        )
    return proc


def probe_cmd(dump_dir: Path, *args) -> list:
    """`lerobot-train <args>` through `train_probe.py`, which records every step into `dump_dir`."""
    return [sys.executable, PROBE, dump_dir, *args]


def load_step(dump_dir: Path, step: int, rank: int = 0) -> dict[str, torch.Tensor]:
    """What `train_probe.py` recorded before optimizer step `step` (0-based) on `rank`."""
    return load_file(str(dump_dir / f"rank{rank}_step{step:04d}.safetensors"))


def load_metadata(dump_dir: Path, step: int, rank: int = 0) -> dict[str, str]:
    """The run facts `train_probe.py` stored with a record (distributed_type, num_processes, backend)."""
    with safe_open(str(dump_dir / f"rank{rank}_step{step:04d}.safetensors"), "pt") as f:
        return f.metadata()


def group(record: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """The entries of a probe record under `prefix.` (e.g. "online", "target", "optim", "rng", "batch")."""
    return {k: v for k, v in record.items() if k.startswith(prefix + ".")}

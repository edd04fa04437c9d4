"""Command-line errors name the flag and what was expected; the smoke scale end to end (slow)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.paper.cli import main

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--arms=kanweflow,unicorn"], r"--arms: unknown arm\(s\) \['unicorn'\]"),
        (["--seeds=0,x"], "--seeds: expected a comma list of ints"),
        (["--tasks=,"], "--tasks: expected a comma-separated list"),
        (["--device=tpu"], "--device: expected cpu"),
        (["--threads=0"], "--threads: expected a positive number of threads, got 0"),
        (["--num_points=0"], "--num_points: expected a positive number of points, got 0"),
    ],
)
def test_bad_flags_are_explained(flags, message, tmp_path):
    with pytest.raises(SystemExit, match=message):
        main(["--scale=smoke", f"--output_dir={tmp_path}", *flags])


def test_scales_do_not_mix_in_one_output_dir(tmp_path):
    (tmp_path / "scale.json").write_text(json.dumps({"name": "cpu"}))
    with pytest.raises(SystemExit, match="--output_dir=.* holds a `cpu` benchmark"):
        main(
            [
                "--scale=smoke",
                f"--output_dir={tmp_path}",
                "--skip_success",
                "--skip_efficiency",
            ]
        )


def test_threads_reach_the_commands_it_runs(tmp_path, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    main(["--scale=smoke", f"--output_dir={tmp_path}", "--skip_success", "--skip_efficiency", "--threads=1"])
    # `ledger.execute` starts every command with this process's environment.
    assert os.environ["OMP_NUM_THREADS"] == "1"


def test_num_points_reach_the_scale_of_the_run(tmp_path):
    main(
        [
            "--scale=curves",
            f"--output_dir={tmp_path}",
            "--skip_success",
            "--skip_efficiency",
            "--num_points=4096",
        ]
    )
    assert json.loads((tmp_path / "scale.json").read_text())["num_points"] == 4096
    # The same output dir at another cloud size would train on the demos recorded at 4096 points.
    with pytest.raises(
        SystemExit,
        match="--num_points: .* holds runs with 4096 points per cloud, not the env's default cloud size",
    ):
        main(["--scale=curves", f"--output_dir={tmp_path}", "--skip_success", "--skip_efficiency"])


@pytest.mark.slow
def test_smoke_scale_end_to_end(tmp_path):
    pytest.importorskip("metaworld")
    out = tmp_path / "smoke"
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "MUJOCO_GL": "egl",
        "WANDB_MODE": "disabled",
    }
    command = [sys.executable, "-m", "benchmarks", "--scale=smoke", f"--output_dir={out}"]
    proc = subprocess.run(
        command, check=False, capture_output=True, text=True, env=env, cwd=REPO, timeout=3600
    )
    assert proc.returncode == 0, proc.stderr[-5000:]
    report = json.loads((out / "report.json").read_text())
    runs = report["success"]["reach-v3"]["arms"]
    assert set(runs) == {"kanweflow", "flowpolicy"}
    for arm in runs.values():
        checkpoints = arm["0"]["checkpoints"]
        assert [c["step"] for c in checkpoints] == [10, 20]
        assert all(0.0 <= c["pc_success"] <= 100.0 and c["n_episodes"] == 2 for c in checkpoints)
    assert set(report["efficiency"]["arms"]) == {"kanweflow", "flowpolicy"}
    assert (out / "success_vs_step.png").stat().st_size > 0 and (out / "efficiency.png").stat().st_size > 0
    # A second invocation finds every run done and only rewrites the report.
    again = subprocess.run(
        command, check=False, capture_output=True, text=True, env=env, cwd=REPO, timeout=600
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert json.loads((out / "ledger.json").read_text()) == report["runs"]


def test_efficiency_only_run_and_its_cache(tmp_path, monkeypatch):
    from benchmarks.paper import efficiency

    calls = []

    def fake_table(arms, *args, **kwargs):
        calls.append([a.name for a in arms])
        rows = {
            a.name: {
                "arm": a.name,
                "params": 1,
                "weights_mb": 0.0,
                "flops_per_chunk": 2,
                "backbone_flops_per_chunk": 1,
                "flops_by_module": {},
                "network_evaluations_per_chunk": 1,
                "latency": {
                    "cpu": {
                        "median_ms": 1.0,
                        "p10_ms": 1.0,
                        "p90_ms": 1.0,
                        "min_ms": 1.0,
                        "calls": 10,
                    }
                },
            }
            for a in arms
        }
        return {"devices": ["cpu"], "threads": 2, "arms": rows}

    monkeypatch.setattr(efficiency, "efficiency_table", fake_table)
    flags = ["--scale=smoke", f"--output_dir={tmp_path}", "--skip_success"]
    main([*flags, "--efficiency_arms=kanweflow,no_acr"])
    main([*flags, "--efficiency_arms=kanweflow,no_acr"])  # cached: not measured again
    main([*flags, "--efficiency_arms=kanweflow"])  # other arms: measured again
    assert calls == [["kanweflow", "no_acr"], ["kanweflow"]]
    assert "KAN-We-Flow without ACR" not in (tmp_path / "report.md").read_text()

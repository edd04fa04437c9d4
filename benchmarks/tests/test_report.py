"""The report keeps our numbers and the paper's apart, and holds every raw number."""

import json

from benchmarks.paper.report import success_summary, write_report
from benchmarks.paper.scales import get_scale


def _run(rates, episodes=10):
    from benchmarks.paper.metrics import sr_metrics

    return {
        "train_dir": "t",
        "total_steps": 30,
        "checkpoints": [
            {"step": 10 * (i + 1), "pc_success": r, "n_episodes": episodes} for i, r in enumerate(rates)
        ],
        "sr": sr_metrics(rates),
    }


SUCCESS = {
    "reach-v3": {
        "env_type": "metaworld_pointcloud",
        "column": "metaworld/easy",
        "same_episodes": None,
        "arms": {
            "kanweflow": {
                "0": _run([10.0, 30.0, 20.0]),
                "42": _run([40.0, 50.0, 30.0]),
            },
            "flowpolicy": {"0": _run([0.0, 10.0, 10.0]), "42": _run([0.0, 0.0, 20.0])},
        },
    },
    "button-press-v3": {
        "env_type": "metaworld_pointcloud",
        "column": "metaworld/easy",
        "same_episodes": None,
        "arms": {
            "kanweflow": {
                "0": _run([70.0, 90.0, 80.0]),
                "42": _run([50.0, 60.0, 70.0]),
            },
        },
    },
    "stick-pull-v3": {
        "env_type": "metaworld_pointcloud",
        "column": "metaworld/very_hard",
        "same_episodes": None,
        "arms": {"kanweflow": {"0": _run([5.0, 15.0, 10.0], 20), "42": _run([0.0, 5.0, 5.0], 20)}},
    },
}
EFFICIENCY = {
    "devices": ["cpu"],
    "threads": 2,
    "widths": "paper",
    "width_overrides": {},
    "arms": {
        name: {
            "arm": name,
            "params": p,
            "weights_mb": p * 4 / 2**20,
            "flops_per_chunk": 2e8,
            "backbone_flops_per_chunk": 3e7,
            "flops_by_module": {},
            "network_evaluations_per_chunk": 1,
            "latency": {
                "cpu": {
                    "median_ms": m,
                    "p10_ms": m - 1,
                    "p90_ms": m + 2,
                    "min_ms": m - 2,
                    "calls": 50,
                }
            },
        }
        for name, p, m in (
            ("kanweflow", 31_000_000, 40.0),
            ("flowpolicy", 255_000_000, 200.0),
        )
    },
}


def test_tier_value_is_the_mean_over_tasks_per_seed_then_over_seeds():
    summary = success_summary(SUCCESS)
    # SR1 per task: reach 30 (seed 0), 50 (seed 42); button 90, 70. Easy tier per seed: 60, 60 -> 60 +- 0.
    assert summary["per_task"]["reach-v3"]["kanweflow"]["SR1"] == (40.0, 10.0)
    assert summary["per_column"]["metaworld/easy"]["kanweflow"]["SR1"] == (60.0, 0.0)
    # Only reach-v3 has a flowpolicy run: SR1 10 and 20 -> 15 +- 5.
    assert summary["per_column"]["metaworld/easy"]["flowpolicy"]["SR1"] == (15.0, 5.0)


def test_report_files_label_ours_and_paper(tmp_path):
    scale = get_scale("cpu")
    from dataclasses import asdict

    ledger = {
        "train/reach-v3/kanweflow/seed0": {
            "command": [
                "/x/bin/lerobot-train",
                "--steps=30",
                '--policy.input_features={"a": 1}',
            ],
            "wall_s": 12.0,
        }
    }
    paths = write_report(
        tmp_path,
        asdict(scale),
        ["python", "-m", "benchmarks", "--scale=cpu"],
        SUCCESS,
        EFFICIENCY,
        ledger,
        "complete",
    )
    md = paths["markdown"].read_text()
    for line in md.splitlines():
        if "92.0 ± 1.0" in line:  # the paper's KAN-We-Flow easy-tier number
            assert line.startswith("| paper: KAN-We-Flow")
        if line.startswith("| ours: KAN-We-Flow |") and "metaworld/easy" not in line:
            assert "92.0" not in line
    assert "| ours: KAN-We-Flow | 60.0 ± 0.0 |" in md
    assert "Completed runs: 1, 0.2 min of wall time in all." in md  # the ledger's 12 s
    assert "| paper: FlowPolicy | 85.0 ± 3.3 | 53.0 ± 6.0 |" in md
    # Table III's stick-pull column: ours SR1 15 and 5 -> 10 +- 5, beside the paper's 90.2.
    assert "| ours: KAN-We-Flow | 10.0 ± 5.0 |" in md
    assert "| paper: KAN-We-Flow | 90.2 |" in md
    # Checkpoints pooled over the two seeds (10 episodes each) with Wilson 95% intervals, by hand:
    # reach-v3 step 10: 1 + 4 = 5/20, centre (0.25 + z^2/40) / (1 + z^2/20) = 0.2903, half width 0.1784.
    assert (
        "| ours: KAN-We-Flow | 5/20: 25.0 [11.2, 46.9] | 8/20: 40.0 [21.9, 61.3] | 5/20: 25.0 [11.2, 46.9] |"
        in md
    )
    assert "| ours: FlowPolicy (its CFM + DP3 UNet) | 0/20: 0.0 [0.0, 16.1] | 1/20: 5.0 [0.9, 23.6] |" in md
    # Copy-pasteable: the JSON flag is shell-quoted.
    assert "`lerobot-train --steps=30 '--policy.input_features={\"a\": 1}'`" in md
    assert paths["success"].stat().st_size > 0 and paths["efficiency"].stat().st_size > 0
    report = json.loads(paths["json"].read_text())
    assert report["success"]["reach-v3"]["arms"]["kanweflow"]["42"]["checkpoints"][1]["pc_success"] == 50.0
    assert report["efficiency"]["arms"]["flowpolicy"]["params"] == 255_000_000
    assert report["runs"] == ledger and report["scale"]["name"] == "cpu" and "cpu" in report["hardware"]
    assert report["paper_reference"]["table3"]["rows"]["KAN-We-Flow"]["params_m"] == 33.6


def test_the_report_records_the_commit_and_dirty_state_of_the_code(tmp_path):
    import subprocess

    from benchmarks.figures import source_revision

    def git(*args):
        return subprocess.run(
            ["git", *args], cwd=repo, check=True, capture_output=True, text=True
        ).stdout.strip()

    repo = tmp_path / "checkout"
    repo.mkdir()
    git("init", "-q")
    (repo / "code.py").write_text("x = 1\n")
    git("add", "code.py")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "first")
    head = git("rev-parse", "HEAD")
    assert source_revision(repo) == {"commit": head, "dirty": False, "changes": []}
    (repo / "code.py").write_text("x = 2\n")
    assert source_revision(repo) == {"commit": head, "dirty": True, "changes": [" M code.py"]}
    outside = tmp_path / "not_a_checkout"
    outside.mkdir()
    assert source_revision(outside)["commit"] is None

    # The report of this checkout names its commit in report.md's header and in report.json.
    from dataclasses import asdict

    (tmp_path / "report").mkdir()
    paths = write_report(
        tmp_path / "report",
        asdict(get_scale("smoke")),
        ["python", "-m", "benchmarks"],
        {},
        {},
        {},
        "complete",
    )
    ours = source_revision()
    report = json.loads(paths["json"].read_text())
    assert report["source"] == ours and len(ours["commit"]) == 40
    assert f"Code: commit `{ours['commit']}`" in paths["markdown"].read_text()


def test_timed_checkpoints_get_a_wall_clock_row_and_plot(tmp_path):
    from dataclasses import asdict

    run = _run([20.0, 40.0, 60.0])
    for checkpoint, seconds in zip(run["checkpoints"], (1800.0, 3600.0, None), strict=True):
        checkpoint["train_s"] = seconds  # the last checkpoint's log is gone
    run["checkpoints"][0]["log10_acr_loss"] = -1.234
    success = {
        "sweep-into-v3": {
            "env_type": "metaworld_pointcloud",
            "column": "metaworld/medium",
            "same_episodes": None,
            "arms": {"kanweflow": {"0": run}},
        }
    }
    paths = write_report(
        tmp_path, asdict(get_scale("curves")), ["python", "-m", "benchmarks"], success, {}, {}, "running"
    )
    md = paths["markdown"].read_text()
    assert "| training wall-clock (h), seed 0 | 0.50 | 1.00 | - |" in md
    assert "| log10 ACR loss, seed 0 | -1.23 | - | - |" in md
    assert "training loss, seed 0" not in md  # no checkpoint logged it
    assert paths["success"].stat().st_size > 0

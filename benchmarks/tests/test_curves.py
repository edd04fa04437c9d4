"""The curves record in git (`benchmarks/paper/curves.py`): merging a report, the docs table, the figure."""

import json

import pytest

from benchmarks.paper import curves


def checkpoint(step, pc_success, **logged):
    return {"step": step, "pc_success": pc_success, "n_episodes": 20, **logged}


def record_with(runs: dict) -> dict:
    return {
        "idle_step_s": {"kanweflow": 0.338, "flowpolicy": 0.693},
        "success": {"push-wall-v3": {"column": "medium", "arms": runs}},
    }


def report_with(runs: dict, commit="abc123", dirty=False) -> dict:
    return {
        "source": {"commit": commit, "dirty": dirty},
        "success": {"push-wall-v3": {"column": "medium", "arms": runs}},
    }


def test_collect_keeps_earlier_checkpoints_and_replaces_re_evaluated_ones():
    record = record_with(
        {
            "kanweflow": {
                "0": {"trained_at": "old", "checkpoints": [checkpoint(2000, 50.0), checkpoint(4000, 55.0)]}
            }
        }
    )
    report = report_with(
        {
            "kanweflow": {
                "0": {
                    "total_steps": 20000,
                    "checkpoints": [checkpoint(4000, 60.0, train_s=900.0, sr=1), checkpoint(6000, 65.0)],
                },
                "1": {"total_steps": 20000, "checkpoints": [checkpoint(2000, 45.0, loss=0.05, train_s=None)]},
            },
            "flowpolicy": {"1": {"total_steps": 10000, "checkpoints": []}},
        },
        dirty=True,
    )
    merged = curves.collect(record, report, trained_at="new")
    assert merged == ["push-wall-v3/kanweflow/seed0", "push-wall-v3/kanweflow/seed1"]
    runs = record["success"]["push-wall-v3"]["arms"]
    assert "flowpolicy" not in runs  # a run with nothing evaluated adds nothing
    seed0 = runs["kanweflow"]["0"]
    assert [(c["step"], c["pc_success"]) for c in seed0["checkpoints"]] == [
        (2000, 50.0),
        (4000, 60.0),
        (6000, 65.0),
    ]
    assert seed0["checkpoints"][1] == {"step": 4000, "pc_success": 60.0, "n_episodes": 20, "train_s": 900.0}
    assert seed0["trained_at"] == "new" and seed0["evaluated_at"] == "abc123 (with uncommitted changes)"
    assert seed0["total_steps"] == 20000
    assert runs["kanweflow"]["1"]["checkpoints"] == [
        {"step": 2000, "pc_success": 45.0, "n_episodes": 20, "loss": 0.05}
    ]


def test_collect_defaults_the_training_commit_to_a_new_runs_report():
    record = record_with({"kanweflow": {"0": {"trained_at": "t0", "checkpoints": [checkpoint(2000, 50.0)]}}})
    report = report_with(
        {
            "kanweflow": {"0": {"total_steps": 4000, "checkpoints": [checkpoint(4000, 60.0)]}},
            "flowpolicy": {"0": {"total_steps": 4000, "checkpoints": [checkpoint(2000, 40.0)]}},
        }
    )
    curves.collect(record, report)
    runs = record["success"]["push-wall-v3"]["arms"]
    assert runs["kanweflow"]["0"]["trained_at"] == "t0"  # a resumed run keeps the commit it trained at
    assert runs["flowpolicy"]["0"]["trained_at"] == "abc123"


def test_table_rows_against_hand_computed_values():
    record = record_with(
        {
            "kanweflow": {
                "0": {
                    "trained_at": "t0",
                    "checkpoints": [
                        checkpoint(2000, 50.0, train_s=864.0, loss=0.0571, log10_cfm_loss=-2.834),
                        checkpoint(4000, 100.0),
                        checkpoint(6000, 75.0),
                    ],
                }
            }
        }
    )
    lines = curves.table(record)
    # Wilson 95% of 10/20: centre (0.5 + z^2/40) / (1 + z^2/20) = 0.5, half-width 0.2009 -> [29.9, 70.1];
    # of 20/20 the lower bound is n / (n + z^2) = 20 / 23.84 = 83.9. Idle hours: 2000 * 0.338 s = 0.19 h.
    assert (
        lines[2]
        == "| push-wall-v3 | kanweflow | 0 | 2000 | 10/20: 50.0 [29.9, 70.1] | 0.24 | 0.19 | 0.057 | -2.83 | - | - |"
    )
    assert lines[3].startswith(
        "| push-wall-v3 | kanweflow | 0 | 4000 | 20/20: 100.0 [83.9, 100.0] | - | 0.38 |"
    )
    # SR1 the best checkpoint; SR3 and SR5 the mean of the best three (all there are).
    assert lines[-1] == "| push-wall-v3 | kanweflow | 0 | t0 | 100.0 / 75.0 / 75.0 |"


def test_idle_hours_name_a_missing_step_time():
    record = record_with({"diffusion": {"0": {"checkpoints": [checkpoint(2000, 50.0)]}}})
    with pytest.raises(ValueError, match="idle_step_s.*diffusion"):
        curves.table(record)


def test_plot_writes_both_axes(tmp_path):
    record = record_with(
        {
            "kanweflow": {"0": {"checkpoints": [checkpoint(2000, 50.0), checkpoint(4000, 100.0)]}},
            "flowpolicy": {"0": {"checkpoints": [checkpoint(2000, 0.0)]}},
        }
    )
    path = curves.plot(record, tmp_path / "figures" / "curves.png")
    assert path.read_bytes().startswith(b"\x89PNG")


def test_cli_collect_round_trip_and_clear_errors(tmp_path, capsys):
    record_path = tmp_path / "curves.json"
    record_path.write_text(json.dumps(record_with({})))
    out = tmp_path / "run"
    out.mkdir()
    with pytest.raises(SystemExit, match="--output_dir: .*report.json does not exist"):
        curves.main(["--record", str(record_path), "collect", "--output_dir", str(out)])
    (out / "report.json").write_text(
        json.dumps(
            report_with({"kanweflow": {"1": {"total_steps": 2000, "checkpoints": [checkpoint(2000, 5.0)]}}})
        )
    )
    curves.main(["--record", str(record_path), "collect", "--output_dir", str(out), "--trained_at", "t1"])
    assert "push-wall-v3/kanweflow/seed1" in capsys.readouterr().out
    saved = json.loads(record_path.read_text())
    assert saved["success"]["push-wall-v3"]["arms"]["kanweflow"]["1"]["trained_at"] == "t1"
    (tmp_path / "broken.json").write_text(json.dumps({"success": {}}))
    with pytest.raises(SystemExit, match="--record: .*idle_step_s"):
        curves.main(["--record", str(tmp_path / "broken.json"), "table"])


def test_the_committed_record_loads_and_draws(tmp_path):
    record = curves.load(curves.RECORD)
    assert set(record["success"]) >= {"sweep-into-v3", "push-wall-v3"}
    assert not {"coffee-push-v3", "door-open-v3"} & set(record["success"])  # held out for independent checks
    assert curves.table(record)


def test_equal_hours_pools_the_seeds_both_arms_ran_at_the_nearest_checkpoints():
    def run(*pairs):
        return {"checkpoints": [checkpoint(step, pc) for step, pc in pairs]}

    record = record_with(
        {
            # KAN-We-Flow's 4,000 steps take 0.376 h at 0.338 s, the FlowPolicy arm's 2,000 0.385 h at 0.693 s.
            "kanweflow": {
                "0": run((2000, 50.0), (4000, 50.0)),
                "1": run((2000, 0.0), (4000, 70.0)),
                "2": run((4000, 0.0)),
            },
            "flowpolicy": {"0": run((2000, 45.0)), "1": run((2000, 50.0), (4000, 100.0))},
        }
    )
    # Seed 2 has no FlowPolicy run and seed 1's 4,000 has no seed-0 partner: neither enters.
    assert curves.equal_hours(record, "push-wall-v3", "kanweflow", "flowpolicy") == [
        "| push-wall-v3 | 0, 1 | 4000 (0.38 h): 24/40: 60.0 [44.6, 73.7] | flowpolicy | 2000 (0.39 h): 19/40: 47.5 [32.9, 62.5] |"
    ]


def test_the_docs_show_the_records_table():
    # docs/benchmarks.md's learning-curve tables are `python -m benchmarks.paper.curves table` pasted: they
    # must change with the record.
    docs = (curves.RECORD.parents[1] / "benchmarks.md").read_text()
    assert "\n".join(curves.table(curves.load(curves.RECORD))) in docs


def test_tier_pools_the_tasks_and_seeds_at_one_checkpoint_and_names_what_is_missing():
    run = lambda *checkpoints: {"checkpoints": list(checkpoints)}  # noqa: E731
    record = {
        "idle_step_s": {"kanweflow": 0.338},
        "success": {
            "task-a": {
                "column": "medium",
                "arms": {
                    "kanweflow": {
                        "0": run(checkpoint(2000, 50.0), checkpoint(4000, 0.0)),
                        "1": run(checkpoint(2000, 100.0)),
                    }
                },
            },
            "task-b": {"column": "medium", "arms": {"kanweflow": {"0": run(checkpoint(2000, 25.0))}}},
            "task-d": {"column": "medium", "arms": {"kanweflow": {"0": run(checkpoint(2000, 0.0))}}},
        },
    }
    lines = curves.tier(record, ("task-a", "task-b", "task-c"), "kanweflow", 2000, "metaworld/medium")
    rows = {line.split(" | ")[0].strip("| *"): line for line in lines if line.startswith("|")}
    assert "| 0, 1 | 30/40: 75.0" in rows["task-a"]  # 10 + 20 of 20 each; step 4000 left out
    assert "5/20: 25.0" in rows["task-b"]
    assert "not run yet" in rows["task-c"]
    assert "task-d" not in rows  # not in the tier
    # 35 of 60 episodes; Wilson 95% by hand: centre (p + z^2/2n) / (1 + z^2/n), half-width as in Wilson (1927).
    assert "**35/60: 58.3 [45.7, 69.9]**" in rows["pooled, 2 of 3 tasks"]
    assert (
        lines[-1]
        == "Table I, metaworld/medium (paper, SR over checkpoints, 3 seeds): KAN-We-Flow 72.0, FlowPolicy 59.0, DP3 45.5."
    )

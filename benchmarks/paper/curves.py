"""`python -m benchmarks.paper.curves`: the learning curves that docs/benchmarks.md publishes, kept in git.

A `--scale=curves` run keeps its checkpoints and evaluations in its output dir (`outputs/`, not in
git), which a later working session's machine may not have. So what is published is collected from
each run's report into `docs/data/curves.json`, and the docs' table and figure are drawn from there:

    python -m benchmarks.paper.curves collect --output_dir=outputs/curves/push-wall-v3 --trained_at=<commit>
    python -m benchmarks.paper.curves table
    python -m benchmarks.paper.curves plot

Two wall-clocks per checkpoint: the run's own from its logs (`train_s`, including whatever shared
the machine with it) and the steps times the arm's `lerobot-train` step time on the idle machine
(`idle_step_s` in the record), the axis on which arms are compared at equal wall-clock.
"""

import argparse
import json
from pathlib import Path

from .metrics import sr_metrics, successes
from .paper_reference import table1_value
from .report import interval_cell, plot_success
from .scales import tier_tasks

RECORD = Path(__file__).resolve().parents[2] / "docs" / "data" / "curves.json"
FIGURE = Path(__file__).resolve().parents[2] / "docs" / "images" / "curves.png"
# What a checkpoint keeps from the report: its evaluation, and the training logs' wall-clock and losses.
CHECKPOINT_KEYS = (
    "step",
    "pc_success",
    "n_episodes",
    "eval_s",
    "train_s",
    "loss",
    "log10_cfm_loss",
    "log10_acr_loss",
)


def load(path: Path) -> dict:
    """The record: {"idle_step_s": {arm: s}, "success": {task: {"column", "arms": {arm: {seed: run}}}}}.

    A run is {"trained_at", "evaluated_at", "total_steps", "checkpoints": [{CHECKPOINT_KEYS}]}.
    """
    record = json.loads(Path(path).read_text())
    for key in ("idle_step_s", "success"):
        if key not in record:
            raise ValueError(f"{path}: the record has no {key!r} field")
    return record


def collect(record: dict, report: dict, trained_at: str | None = None) -> list[str]:
    """Merge a benchmark report's evaluated checkpoints into `record`; -> "task/arm/seed" of each run.

    A checkpoint already in the record is replaced by the report's; the record's other checkpoints
    of that run stay (an earlier session may have evaluated them from an output dir that is gone).
    `trained_at` is the commit the run trained at; by default the one the report was written at.
    """
    source = report.get("source") or {}
    evaluated_at = source.get("commit")
    if source.get("dirty"):
        evaluated_at = f"{evaluated_at} (with uncommitted changes)"
    merged = []
    for task, entry in report.get("success", {}).items():
        for arm, seeds in entry["arms"].items():
            for seed, run in seeds.items():
                if not run["checkpoints"]:
                    continue
                task_entry = record["success"].setdefault(task, {"column": entry["column"], "arms": {}})
                kept = task_entry["arms"].setdefault(arm, {}).setdefault(str(seed), {"checkpoints": []})
                by_step = {c["step"]: c for c in kept["checkpoints"]}
                for checkpoint in run["checkpoints"]:
                    by_step[checkpoint["step"]] = {
                        key: checkpoint[key] for key in CHECKPOINT_KEYS if checkpoint.get(key) is not None
                    }
                kept.update(
                    trained_at=trained_at or kept.get("trained_at") or evaluated_at,
                    evaluated_at=evaluated_at,
                    total_steps=run["total_steps"],
                    checkpoints=[by_step[step] for step in sorted(by_step)],
                )
                merged.append(f"{task}/{arm}/seed{seed}")
    return merged


# The arms set beside KAN-We-Flow at the demo's widths at equal idle hours.
COMPARED_ARMS = ("flowpolicy", "kanweflow_paper_widths")


def idle_hours(record: dict, arm: str, step: int) -> float:
    """Hours `step` steps of `arm` take at its idle `lerobot-train` step time."""
    try:
        return step * record["idle_step_s"][arm] / 3600
    except KeyError:
        raise ValueError(f"idle_step_s: the record has no step time for arm {arm!r}") from None


def _number(value, form: str) -> str:
    return "-" if value is None else format(value, form)


def table(record: dict) -> list[str]:
    """Markdown: one row per checkpoint (task, arm, seed, step), each run's SR1 / SR3 / SR5, then each of
    `COMPARED_ARMS` beside `kanweflow` at equal idle hours (`equal_hours`)."""
    lines = [
        "| task | arm | seed | step | success (Wilson 95%) | log wall-clock (h) | idle hours | loss "
        "| log10 CFM loss | log10 ACR loss | evaluation (s) |",
        "|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    summary = ["", "| task | arm | seed | trained at | SR1 / SR3 / SR5 (%) |", "|---|---|---:|---|---|"]
    for task, entry in record["success"].items():
        for arm, seeds in entry["arms"].items():
            for seed, run in sorted(seeds.items(), key=lambda item: int(item[0])):
                for c in run["checkpoints"]:
                    train_s = c.get("train_s")
                    lines.append(
                        f"| {task} | {arm} | {seed} | {c['step']} "
                        f"| {interval_cell(successes(c['pc_success'], c['n_episodes']), c['n_episodes'])} "
                        f"| {_number(None if train_s is None else train_s / 3600, '.2f')} "
                        f"| {idle_hours(record, arm, c['step']):.2f} | {_number(c.get('loss'), '.3f')} "
                        f"| {_number(c.get('log10_cfm_loss'), '.2f')} | {_number(c.get('log10_acr_loss'), '.2f')} "
                        f"| {_number(c.get('eval_s'), '.0f')} |"
                    )
                sr = sr_metrics([c["pc_success"] for c in run["checkpoints"]])
                summary.append(
                    f"| {task} | {arm} | {seed} | {run.get('trained_at', '-')} "
                    f"| {' / '.join(f'{sr[k]:.1f}' for k in ('SR1', 'SR3', 'SR5'))} |"
                )
    pairs = [
        "",
        "| task | seeds | kanweflow: step (idle hours): pooled success | other arm | the other arm: the same |",
        "|---|---|---|---|---|",
    ]
    for task in record["success"]:
        for other in COMPARED_ARMS:
            pairs += equal_hours(record, task, "kanweflow", other)
    return lines + summary + (pairs if len(pairs) > 3 else [])


def equal_hours(record: dict, task: str, first: str, second: str) -> list[str]:
    """Markdown rows (task, seeds, `first`'s cell, `second`'s name, its cell): at each of `second`'s
    checkpoints, `first`'s checkpoint nearest in idle hours, each arm's successes pooled over the seeds
    both arms ran at those checkpoints, Wilson 95%."""
    runs = record["success"][task]["arms"]
    seeds = sorted(set(runs.get(first, {})) & set(runs.get(second, {})), key=int)
    rows = []
    if not seeds:
        return rows
    by_step = {
        arm: {seed: {c["step"]: c for c in runs[arm][seed]["checkpoints"]} for seed in seeds}
        for arm in (first, second)
    }
    first_steps = sorted(set.intersection(*(set(by_step[first][seed]) for seed in seeds)))
    second_steps = sorted(set.intersection(*(set(by_step[second][seed]) for seed in seeds)))
    for step in second_steps:
        hours = idle_hours(record, second, step)
        nearest = min(first_steps, key=lambda s: abs(idle_hours(record, first, s) - hours), default=None)
        if nearest is None:
            continue
        cells = []
        for arm, at in ((first, nearest), (second, step)):
            checkpoints = [by_step[arm][seed][at] for seed in seeds]
            k = sum(successes(c["pc_success"], c["n_episodes"]) for c in checkpoints)
            n = sum(c["n_episodes"] for c in checkpoints)
            cells.append(f"{at} ({idle_hours(record, arm, at):.2f} h): {interval_cell(k, n)}")
        rows.append(f"| {task} | {', '.join(seeds)} | {cells[0]} | {second} | {cells[1]} |")
    return rows


def tier(record: dict, tasks: tuple[str, ...], arm: str, step: int, paper_column: str) -> list[str]:
    """Markdown: each of `tasks`' successes at checkpoint `step` of `arm` (seeds pooled), then the tier's
    pooled over the tasks and seeds that have the checkpoint, beside Table I's tier means.

    A pooled rate over fewer than all of `tasks` is not the tier's mean: the row says how many it holds.
    """
    lines = [f"| task | seeds | success at step {step:,} (Wilson 95%) |", "|---|---|---|"]
    total_k = total_n = 0
    present = []
    for task in tasks:
        runs = record["success"].get(task, {}).get("arms", {}).get(arm, {})
        found = {seed: c for seed, run in runs.items() for c in run["checkpoints"] if c["step"] == step}
        if not found:
            lines.append(f"| {task} | - | not run yet |")
            continue
        k = sum(successes(c["pc_success"], c["n_episodes"]) for c in found.values())
        n = sum(c["n_episodes"] for c in found.values())
        total_k, total_n = total_k + k, total_n + n
        present.append(task)
        lines.append(f"| {task} | {', '.join(sorted(found, key=int))} | {interval_cell(k, n)} |")
    pooled = interval_cell(total_k, total_n) if total_n else "-"
    lines.append(f"| **pooled, {len(present)} of {len(tasks)} tasks** | | **{pooled}** |")
    paper = ", ".join(
        f"{method} {value[0]:.1f}"
        for method in ("KAN-We-Flow", "FlowPolicy", "DP3")
        if (value := table1_value(method, paper_column)) is not None
    )
    return lines + ["", f"Table I, {paper_column} (paper, SR over checkpoints, 3 seeds): {paper}."]


def plot(record: dict, path: Path) -> Path:
    """Success (Wilson 95% bars) against steps and against idle hours, one line per arm and seed."""
    success = {
        task: {
            **entry,
            "arms": {
                arm: {
                    seed: {
                        **run,
                        "checkpoints": [
                            {**c, "idle_hours": idle_hours(record, arm, c["step"])}
                            for c in run["checkpoints"]
                        ],
                    }
                    for seed, run in seeds.items()
                }
                for arm, seeds in entry["arms"].items()
            },
        }
        for task, entry in record["success"].items()
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return plot_success(
        success,
        Path(path),
        hours=lambda checkpoint: checkpoint["idle_hours"],
        hours_label="hours at the idle step time (steps x s/step)",
        title="Learning curves (docs/data/curves.json)",
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.paper.curves",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--record", type=Path, default=RECORD, help="the curves record (JSON)")
    commands = parser.add_subparsers(dest="command", required=True)
    gather = commands.add_parser("collect", help="merge a curves output dir's report.json into the record")
    gather.add_argument("--output_dir", type=Path, required=True)
    gather.add_argument("--trained_at", help="the commit the runs trained at (default: the report's)")
    commands.add_parser("table", help="print the Markdown tables")
    summary = commands.add_parser("tier", help="print one checkpoint's success over a Meta-World tier")
    # The hard and very hard tiers are kept for independent checks of the results: not reported here.
    summary.add_argument("--tier", default="medium", choices=("medium",), help="LeRobot's group")
    summary.add_argument("--arm", default="kanweflow")
    summary.add_argument("--step", type=int, required=True, help="the checkpoint's training step")
    draw = commands.add_parser("plot", help="draw success against steps and idle hours")
    draw.add_argument("--out", type=Path, default=FIGURE)
    args = parser.parse_args(argv)
    try:
        record = load(args.record)
    except (OSError, ValueError) as error:
        raise SystemExit(f"--record: {error}") from None
    if args.command == "collect":
        report_path = args.output_dir / "report.json"
        if not report_path.exists():
            raise SystemExit(f"--output_dir: {report_path} does not exist (run the benchmark there first)")
        merged = collect(record, json.loads(report_path.read_text()), args.trained_at)
        args.record.write_text(json.dumps(record, indent=1) + "\n")
        print(f"{args.record}: merged {', '.join(merged) or 'nothing (no evaluated checkpoints)'}")
    elif args.command == "table":
        print("\n".join(table(record)))
    elif args.command == "tier":
        tasks = tier_tasks(args.tier)
        print("\n".join(tier(record, tasks, args.arm, args.step, f"metaworld/{args.tier}")))
    else:
        print(plot(record, args.out))


if __name__ == "__main__":
    main()

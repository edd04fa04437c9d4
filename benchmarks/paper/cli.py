"""`python -m benchmarks`: reproduce the paper's tables at a chosen scale with LeRobot's own tools.

Run from the repository root:

    python -m benchmarks --scale=smoke --output_dir=outputs/benchmark_smoke      # a plumbing check
    nohup python -m benchmarks --scale=cpu --output_dir=outputs/benchmark_cpu &  # hours on a CPU
    nohup python -m benchmarks --scale=objective --output_dir=outputs/benchmark_objective &  # docs/objective.md
    python -m benchmarks --scale=paper --output_dir=outputs/benchmark_paper --device=cuda
    nohup python -m benchmarks --scale=curves --tasks=sweep-into-v3 --threads=1 \
        --output_dir=outputs/curves/sweep-into-v3 &                                        # docs/runs.md
    nohup python -m benchmarks --scale=medium --skip_efficiency --threads=1 \
        --output_dir=outputs/medium &                                                      # the medium tier
    nohup python -m benchmarks --scale=medium --skip_efficiency --threads=1 --arms=kanweflow --seeds=0 \
        --train_until=2000 --output_dir=outputs/medium &               # every task to its first checkpoint

1. Efficiency (Tables II, III): every arm built in this process, parameters, FLOPs, memory and
   batch-1 latency per chunk (CPU, and CUDA when present). Cached in `efficiency.json`.
2. Success (Tables I, IV, V): `kanweflow-record` demos, `lerobot-train` per task/seed/arm, `lerobot-eval`
   per checkpoint, SR1/SR3/SR5. Completed runs are in `ledger.json` and are not redone: rerun the same
   command to resume.
3. The report: `report.md`, `report.json`, `success_vs_step.png`, `efficiency.png` (rewritten after each
   stage, so a long run can be inspected while it goes).
"""

import argparse
import json
import os
import sys
from dataclasses import asdict
from pathlib import Path

from ..arms import ARMS, resolve_arms
from ..flags import check_device, comma_list
from .scales import SCALES, get_scale


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--scale", required=True, choices=SCALES)
    parser.add_argument("--output_dir", required=True, type=Path)
    parser.add_argument(
        "--tasks",
        help="comma list of tasks: 'reach-v3', 'env_type:task', either optionally with "
        "'@DATASET_DIR' to train on existing demos instead of recording (Adroit: "
        "'adroit_pointcloud:door@DIR'); default: the scale's",
    )
    parser.add_argument(
        "--arms",
        help=f"comma list of success arms out of {','.join(ARMS)}; default: the scale's",
    )
    parser.add_argument(
        "--efficiency_arms",
        help="comma list of arms for Tables II/III; default: the scale's (cpu, paper: every arm)",
    )
    parser.add_argument("--seeds", help="comma list of integer seeds; default: the scale's")
    parser.add_argument(
        "--num_points",
        type=int,
        help="points per cloud of the recorded demos and the evaluation env; default: the scale's "
        "(the env's 1024 where the scale sets none)",
    )
    parser.add_argument(
        "--device",
        default="cpu",
        help="torch device for lerobot-train / lerobot-eval (cpu, cuda)",
    )
    parser.add_argument("--skip_efficiency", action="store_true", help="do not measure Tables II/III")
    parser.add_argument(
        "--threads",
        type=int,
        help="torch threads of every command it runs (OMP_NUM_THREADS); 1 lets two benchmarks share a "
        "2-core machine, each about as fast as alone (a CPU step is bound by per-op overhead there)",
    )
    parser.add_argument(
        "--evaluate_saved",
        action="store_true",
        help="train nothing: evaluate the checkpoints the runs have saved so far (a long run's curve so "
        "far, while it trains or between sessions)",
    )
    parser.add_argument(
        "--train_until",
        type=int,
        help="stop each training at its checkpoint at this step and evaluate what it saved (every task's "
        "early checkpoints before any task's late ones); the same command with a larger value resumes them",
    )
    parser.add_argument(
        "--skip_success",
        action="store_true",
        help="do not train/evaluate (Tables I/IV/V)",
    )
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    from .ledger import CHILD_ENV

    for key, value in CHILD_ENV.items():
        os.environ.setdefault(key, value)
    if args.threads is not None:
        if args.threads < 1:
            raise SystemExit(f"--threads: expected a positive number of threads, got {args.threads}")
        os.environ["OMP_NUM_THREADS"] = str(args.threads)
    check_device(args.device)
    try:
        scale = get_scale(args.scale).with_overrides(
            tasks=comma_list(args.tasks, "--tasks"),
            seeds=comma_list(args.seeds, "--seeds", int),
            arms=comma_list(args.arms, "--arms"),
            num_points=args.num_points,
        )
    except ValueError as error:
        raise SystemExit(str(error)) from None
    try:
        arms = resolve_arms(list(scale.arms))
        efficiency_names = (
            comma_list(args.efficiency_arms, "--efficiency_arms") or scale.efficiency_arms or scale.arms
        )
        efficiency_arms = resolve_arms(list(efficiency_names))
    except ValueError as error:
        raise SystemExit(str(error)) from None

    from tqdm import tqdm

    from .efficiency import efficiency_table
    from .ledger import Ledger, RunError
    from .pipeline import SuccessBenchmark, parse_task
    from .report import write_report

    try:
        tasks = [parse_task(t) for t in scale.tasks]
    except ValueError as error:
        raise SystemExit(str(error)) from None
    out = args.output_dir.resolve()
    out.mkdir(parents=True, exist_ok=True)
    scale_file = out / "scale.json"
    scale_dict = asdict(scale)
    stored = json.loads(scale_file.read_text()) if scale_file.exists() else None
    if stored is not None and stored["name"] != scale.name:
        raise SystemExit(
            f"--output_dir={out} holds a `{stored['name']}` benchmark; "
            f"use another --output_dir for --scale={scale.name} (runs of two scales must not mix)"
        )
    if stored is not None and stored.get("num_points", scale.num_points) != scale.num_points:

        def clouds(num_points):
            return f"{num_points} points per cloud" if num_points else "the env's default cloud size"

        raise SystemExit(
            f"--num_points: --output_dir={out} holds runs with {clouds(stored['num_points'])}, not "
            f"{clouds(scale.num_points)}; use another --output_dir (its recorded demos would be reused)"
        )
    scale_file.write_text(json.dumps(scale_dict, indent=1, default=str))
    command = ["python", "-m", "benchmarks", *(argv if argv is not None else sys.argv[1:])]
    ledger = Ledger(out / "ledger.json")
    state = {"efficiency": {}, "status": "running"}

    def report(benchmark=None):
        paths = write_report(
            out,
            scale_dict,
            command,
            benchmark.results if benchmark else {},
            state["efficiency"],
            ledger.entries,
            state["status"],
        )
        return paths

    if not args.skip_efficiency:
        cache = out / "efficiency.json"
        cached = json.loads(cache.read_text()) if cache.exists() else {}
        # The cached table serves only the same arms (delete the file to measure again, e.g. on a quiet machine).
        if list(cached.get("arms", {})) == [arm.name for arm in efficiency_arms]:
            state["efficiency"] = cached
        else:
            with tqdm(
                total=len(efficiency_arms),
                desc="efficiency (Tables II/III)",
                unit="arm",
            ) as bar:
                table = efficiency_table(
                    efficiency_arms,
                    scale.efficiency_widths,
                    scale.latency_calls,
                    scale.latency_warmup,
                    scale.latency_budget_s,
                    progress=lambda name: bar.update(1),
                )
            table["widths"] = f"scaled down ({scale.name} scale)" if scale.efficiency_widths else "paper"
            table["width_overrides"] = scale.efficiency_widths or {}
            cache.write_text(json.dumps(table, indent=1))
            state["efficiency"] = table
        report()

    benchmark = None
    if not args.skip_success:
        benchmark = SuccessBenchmark(
            scale, out, args.device, ledger, evaluate_saved=args.evaluate_saved, train_until=args.train_until
        )
        with tqdm(
            total=benchmark.num_runs(tasks, arms),
            desc="success (Tables I/IV/V): runs",
            unit="run",
        ) as bar:
            benchmark.progress = lambda key: (bar.set_postfix_str(key), bar.update(1))
            try:
                benchmark.run(tasks, arms)
            except RunError as error:
                state["status"] = f"incomplete: {str(error).splitlines()[0]}"
                report(benchmark)
                raise SystemExit(
                    f"{error}\nRerun the same command to resume after fixing the cause."
                ) from None
            except KeyboardInterrupt:
                state["status"] = "interrupted (rerun the same command to resume)"
                report(benchmark)
                raise
    state["status"] = "complete"
    paths = report(benchmark)
    print("\n".join(f"{name}: {path}" for name, path in paths.items()))


if __name__ == "__main__":
    main()

"""The benchmark report: `report.md` (tables), `report.json` (every raw number), PNG plots.

Our numbers and the paper's are always in separate, labelled rows or columns ("ours" / "paper");
the paper's come only from `paper_reference.py`. Table I cells are SR1, since the paper's Table I
values equal the SR1 of its Tables IV/V (Pen 68.0, Door 83.0).
"""

import json
import shlex
from pathlib import Path

from ..arms import ARMS
from ..figures import hardware, source_revision
from . import paper_reference as paper
from .metrics import aggregate_seeds, successes, wilson_interval

SR_KEYS = ("SR1", "SR3", "SR5")


def fmt(pair) -> str:
    return "-" if pair is None else f"{pair[0]:.1f} ± {pair[1]:.1f}"


def _revision_line(revision: dict) -> str:
    if revision["commit"] is None:
        return "Code: unknown commit (not run from a git checkout)."
    state = (
        f"with uncommitted changes to {len(revision['changes'])} file(s)" if revision["dirty"] else "clean"
    )
    return f"Code: commit `{revision['commit']}` ({state})."


# --- success.
def success_summary(success: dict) -> dict:
    """Per task and per Table I column: {arm: {"SR1": (mean, std), ...}} over seeds."""
    per_task, per_column = {}, {}
    columns: dict[str, dict[str, dict[str, list]]] = {}
    for task, entry in success.items():
        for arm, seeds in entry["arms"].items():
            per_task.setdefault(task, {})[arm] = aggregate_seeds([run["sr"] for run in seeds.values()])
            for seed, run in seeds.items():
                columns.setdefault(entry["column"], {}).setdefault(arm, {}).setdefault(seed, []).append(
                    run["sr"]
                )
    # A tier's value for one seed is the mean over its tasks (as the paper's tier averages); then seeds.
    for column, arms in columns.items():
        for arm, seeds in arms.items():
            per_seed = [{k: sum(sr[k] for sr in srs) / len(srs) for k in SR_KEYS} for srs in seeds.values()]
            per_column.setdefault(column, {})[arm] = aggregate_seeds(per_seed)
    return {"per_task": per_task, "per_column": per_column}


def _ours_sr1_rows(arms: list[str], by_group: dict, groups: list[str]) -> list[str]:
    """One Markdown row per arm: its SR1 in each group (a task or a Table I column), '-' if not run."""
    return [
        f"| ours: {ARMS[arm].label} | "
        + " | ".join(fmt(by_group[g][arm]["SR1"]) if arm in by_group[g] else "-" for g in groups)
        + " |"
        for arm in arms
    ]


def interval_cell(k: int, n: int) -> str:
    """ "k/n: rate [low, high]" in percent, with the Wilson 95% interval."""
    low, high = wilson_interval(k, n)
    return f"{k}/{n}: {100 * k / n:.1f} [{100 * low:.1f}, {100 * high:.1f}]"


# Rows under an arm's checkpoint successes, from its training logs: (checkpoint key, label, cell).
LOGGED_ROWS = (
    ("train_s", "training wall-clock (h)", lambda seconds: f"{seconds / 3600:.2f}"),
    ("loss", "training loss", lambda value: f"{value:.4f}"),
    ("log10_cfm_loss", "log10 consistency flow matching loss", lambda value: f"{value:.2f}"),
    ("log10_acr_loss", "log10 ACR loss", lambda value: f"{value:.2f}"),
)


def checkpoint_interval_tables(success: dict) -> list[str]:
    """Per task, one row per arm: every checkpoint's successes / episodes, pooled over seeds, with the
    Wilson 95% interval of that success rate."""
    lines = [
        (
            "Every checkpoint: successes / episodes (summed over seeds), success rate and its Wilson 95% "
            "interval, percent. The interval is the binomial one of those episodes; it leaves out "
            "seed-to-seed variation, and SR1 (the best checkpoint) is biased upwards by the selection."
        ),
        "",
    ]
    for task, entry in success.items():
        pooled: dict[str, dict[int, list[int]]] = {}
        for arm, seeds in entry["arms"].items():
            for run in seeds.values():
                for checkpoint in run["checkpoints"]:
                    counts = pooled.setdefault(arm, {}).setdefault(checkpoint["step"], [0, 0])
                    counts[0] += successes(checkpoint["pc_success"], checkpoint["n_episodes"])
                    counts[1] += checkpoint["n_episodes"]
        steps = sorted({step for by_step in pooled.values() for step in by_step})
        lines += [
            f"{task} ({entry['column']}):",
            "",
            "| arm | " + " | ".join(f"step {step}" for step in steps) + " |",
            "|---|" + "---|" * len(steps),
        ]
        for arm, by_step in pooled.items():
            cells = [interval_cell(*by_step[step]) if step in by_step else "-" for step in steps]
            lines.append(f"| ours: {ARMS[arm].label} | " + " | ".join(cells) + " |")
            for seed, run in entry["arms"][arm].items():
                # What the training logs say at each checkpoint: its wall-clock and the loss terms.
                for key, label, value in LOGGED_ROWS:
                    logged = {c["step"]: value(c[key]) for c in run["checkpoints"] if c.get(key) is not None}
                    if logged:
                        cells = [logged.get(step, "-") for step in steps]
                        lines.append(f"| {label}, seed {seed} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def success_tables(success: dict, summary: dict) -> list[str]:
    lines = ["## Success (Table I protocol)", ""]
    if not success:
        return lines + ["No success runs at this scale.", ""]
    arms = list(dict.fromkeys(a for entry in success.values() for a in entry["arms"]))
    tasks = list(success)
    lines += ["Ours: SR1 / SR3 / SR5 (mean ± std over seeds, percent) per task.", ""]
    lines += [
        "| arm | " + " | ".join(f"{t} ({success[t]['column']})" for t in tasks) + " |",
        "|---|" + "---|" * len(tasks),
    ]
    for arm in arms:
        cells = []
        for task in tasks:
            sr = summary["per_task"][task].get(arm)
            cells.append("-" if sr is None else " / ".join(fmt(sr[k]) for k in SR_KEYS))
        lines.append(f"| ours: {ARMS[arm].label} | " + " | ".join(cells) + " |")
    lines += ["", *checkpoint_interval_tables(success)]
    columns = list(summary["per_column"])
    lines += [
        "",
        (
            "Table I columns: ours (SR1, tier = mean over the tasks we ran) beside the paper's "
            "(its tiers hold 21/4/4/5 tasks; we ran the tasks listed above)."
        ),
        "",
    ]
    lines += [
        "| method | " + " | ".join(columns) + " |",
        "|---|" + "---|" * len(columns),
    ]
    lines += _ours_sr1_rows(arms, summary["per_column"], columns)
    for method in list(
        dict.fromkeys(
            [paper.ARM_TO_PAPER_METHOD.get(a) for a in arms if a in paper.ARM_TO_PAPER_METHOD]
            + ["DP3", "MP1"]
        )
    ):
        cells = [fmt(paper.table1_value(method, c)) if c in paper.TABLE1_COLUMNS else "-" for c in columns]
        lines.append(f"| paper: {method} | " + " | ".join(cells) + " |")
    hard = [t for t in tasks if t in paper.TABLE3_TASKS]
    if hard:
        lines += [
            "",
            "Table III tasks: ours SR1 beside the paper's success rate.",
            "",
            "| method | " + " | ".join(hard) + " |",
            "|---|" + "---|" * len(hard),
        ]
        lines += _ours_sr1_rows(arms, summary["per_task"], hard)
        for method, row in paper.TABLE3.items():
            cells = [f"{row['sr'][paper.TABLE3_TASKS.index(t)]:.1f}" for t in hard]
            lines.append(f"| paper: {method} | " + " | ".join(cells) + " |")
    lines += ["", *ablation_tables(arms, summary), ""]
    return lines


def ablation_tables(arms: list[str], summary: dict) -> list[str]:
    lines = []
    for title, table, task in (
        ("Table IV (components)", paper.TABLE4, paper.TABLE4_TASK),
        ("Table V (replacements)", paper.TABLE5, paper.TABLE5_TASK),
    ):
        ours = [a for a in table if a in arms]
        if len(ours) < 2:
            continue
        columns = list(summary["per_column"])
        lines += [
            f"### {title}: ours on {', '.join(columns)}; paper on {task}",
            "",
            "| row | "
            + " | ".join(f"ours {c} SR1/SR3/SR5" for c in columns)
            + f" | paper {task} SR1/SR3/SR5 |",
            "|---|" + "---|" * (len(columns) + 1),
        ]
        for row, values in table.items():
            label = ARMS[row].label if row in ARMS else row
            cells = [
                " / ".join(fmt(summary["per_column"][c][row][k]) for k in SR_KEYS)
                if row in summary["per_column"][c]
                else "not run"
                for c in columns
            ]
            lines.append(
                f"| {label} | " + " | ".join(cells) + " | " + " / ".join(fmt(v) for v in values) + " |"
            )
        lines.append("")
    return lines


# --- efficiency.
def _share(latency: dict) -> str:
    return f", {latency['core_share']:.2f}" if "core_share" in latency else ""


def _load_note(efficiency: dict) -> str:
    load = efficiency.get("load_average_1min")
    if not load:
        return ""
    busy = max(load) > efficiency.get("cpu_count", 1)
    return f" System load (1-min average) {load[0]:.1f} -> {load[1]:.1f} during the measurement" + (
        "; other processes competed for the cores, so CPU latencies are inflated and noisy." if busy else "."
    )


def efficiency_lines(efficiency: dict) -> list[str]:
    if not efficiency:
        return []
    rows = efficiency["arms"]
    devices = efficiency["devices"]
    reference = rows.get("kanweflow")
    lines = [
        "## Efficiency (Tables II, III), one process, batch 1, one action chunk",
        "",
        (
            f"Widths: {efficiency['widths']} {json.dumps(efficiency.get('width_overrides') or '')}. "
            f"Devices: {', '.join(devices)}; {efficiency['threads']} CPU threads." + _load_note(efficiency)
        ),
        (
            "FLOPs counted by torch.utils.flop_counter (2 per multiply-add) over every network evaluation of the "
            "chunk, encoders included; the paper's 'FLOPs' are likely multiply-adds of the backbone."
        ),
        "",
        "| arm | params (M) | GFLOPs / chunk (backbone only) | net evals / chunk | weights (MB) | "
        + " | ".join(f"latency {d} median ms [p10, p90] (calls, core share)" for d in devices)
        + (" | CUDA peak (MB)" if "cuda" in devices else "")
        + " | latency vs KAN-We-Flow |",
        "|---|---|---|---|---|" + "---|" * len(devices) + ("---|" if "cuda" in devices else "") + "---|",
    ]
    for name, row in rows.items():
        lat = [
            f"{r['median_ms']:.1f} [{r['p10_ms']:.1f}, {r['p90_ms']:.1f}] ({r['calls']}{_share(r)})"
            for r in (row["latency"][d] for d in devices)
        ]
        ratio = (
            f"{row['latency']['cpu']['median_ms'] / reference['latency']['cpu']['median_ms']:.2f}x (cpu)"
            if reference
            else "-"
        )
        lines.append(
            f"| ours: {ARMS[name].label} | {row['params'] / 1e6:.2f} | {row['flops_per_chunk'] / 1e9:.3f} "
            f"({row['backbone_flops_per_chunk'] / 1e9:.4f}) | "
            f"{row['network_evaluations_per_chunk']} | {row['weights_mb']:.1f} | "
            + " | ".join(lat)
            + (f" | {row.get('cuda_peak_mb', float('nan')):.1f}" if "cuda" in devices else "")
            + f" | {ratio} |"
        )
    lines += [
        "",
        "Paper (RTX 3090): Table III parameters / FLOPs / GPU memory, Table II Meta-World latency per tier.",
        "",
        "| method | params (M) | GFLOPs | GPU (MB) | latency easy / medium / hard / very hard (ms) |",
        "|---|---|---|---|---|",
    ]
    for method in ("KAN-We-Flow", "FlowPolicy", "DP3", "MambaPolicy"):
        t3 = paper.TABLE3.get(method, {})
        t2 = paper.TABLE2.get(method)
        lat = " / ".join(fmt(v) for v in t2[3:]) if t2 else "-"
        lines.append(
            f"| paper: {method} | {t3.get('params_m', '-')} | {t3.get('gflops', '-')} | {t3.get('gpu_mb', '-')} | {lat} |"
        )
    return lines + [""]


# --- plots.
def logged_hours(checkpoint: dict) -> float | None:
    """A checkpoint's training wall-clock from its run's logs, in hours (None where they did not time it)."""
    seconds = checkpoint.get("train_s")
    return None if seconds is None else seconds / 3600


def plot_success(
    success: dict,
    path: Path,
    hours=logged_hours,
    hours_label: str = "training wall-clock (hours)",
    title: str = "Ours: checkpoint success (one line per seed)",
) -> Path | None:
    """Checkpoint success, with its Wilson 95% interval, against training step and, where `hours` gives a
    checkpoint's training hours (by default those its run's logs timed), against hours (a second row)."""
    if not success:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(success)
    timed = any(
        hours(c) is not None
        for entry in success.values()
        for seeds in entry["arms"].values()
        for run in seeds.values()
        for c in run["checkpoints"]
    )
    axes_by = [("step", "training step")] + ([("hours", hours_label)] if timed else [])
    fig, axes = plt.subplots(
        len(axes_by), len(tasks), figsize=(max(8, 5 * len(tasks)), 4 * len(axes_by)), squeeze=False
    )
    styles = [("o", "-"), ("s", "--"), ("^", ":"), ("D", "-."), ("v", "-"), ("P", "--")]
    for row, (axis, xlabel) in enumerate(axes_by):
        for ax, task in zip(axes[row], tasks, strict=True):
            for i, (arm, seeds) in enumerate(success[task]["arms"].items()):
                marker, linestyle = styles[
                    i % len(styles)
                ]  # distinct even where curves coincide (e.g. all 0 %)
                for index, (seed, run) in enumerate(seeds.items()):
                    points = [
                        (c["step"] if axis == "step" else hours(c), c["pc_success"], c["n_episodes"])
                        for c in run["checkpoints"]
                        if axis == "step" or hours(c) is not None
                    ]
                    if not points:
                        continue
                    x, rate, episodes = zip(*points, strict=True)
                    bounds = [
                        wilson_interval(successes(r, n), n) for r, n in zip(rate, episodes, strict=True)
                    ]
                    ax.errorbar(
                        x,
                        rate,
                        yerr=[
                            [r - 100 * low for r, (low, _) in zip(rate, bounds, strict=True)],
                            [100 * high - r for r, (_, high) in zip(rate, bounds, strict=True)],
                        ],
                        marker=marker,
                        linestyle=linestyle,
                        markerfacecolor="none",
                        color=f"C{i}",
                        alpha=1.0 if index == 0 else 0.6,
                        capsize=2,
                        elinewidth=0.7,
                        label=f"{ARMS[arm].label}, seed {seed}",
                    )
            ax.set(
                title=f"{task} ({success[task]['column']})",
                xlabel=xlabel,
                ylabel="success rate (%)",
                ylim=(-5, 105),
            )
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.suptitle(f"{title}; bars: Wilson 95% intervals", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _scale(values: list[float]) -> str:
    """Log axis only when the bars span more than two orders of magnitude (else bar heights mislead)."""
    return "log" if max(values) > 100 * min(values) > 0 else "linear"


def plot_efficiency(efficiency: dict, path: Path) -> Path | None:
    if not efficiency:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = efficiency["arms"]
    names = list(rows)
    labels = [ARMS[n].label.replace(" (", "\n(") for n in names]
    devices = efficiency["devices"]
    fig, axes = plt.subplots(1, 1 + len(devices), figsize=(5.5 * (1 + len(devices)), 4.2))
    params = [rows[n]["params"] / 1e6 for n in names]
    bars = axes[0].bar(labels, params, color="tab:blue")
    axes[0].bar_label(bars, fmt="%.2f", fontsize=7)
    axes[0].set(title="parameters (ours)", ylabel="million", yscale=_scale(params))
    for ax, device in zip(axes[1:], devices, strict=True):
        med = [rows[n]["latency"][device]["median_ms"] for n in names]
        low = [m - rows[n]["latency"][device]["p10_ms"] for m, n in zip(med, names, strict=True)]
        high = [rows[n]["latency"][device]["p90_ms"] - m for m, n in zip(med, names, strict=True)]
        bars = ax.bar(labels, med, yerr=[low, high], capsize=4, color="tab:orange")
        ax.bar_label(bars, fmt="%.1f", fontsize=7, label_type="center")
        ax.set(
            title=f"latency per chunk, batch 1, {device} (ours; whiskers p10-p90)",
            ylabel="ms",
            yscale=_scale(med),
        )
    for ax in axes:
        ax.tick_params(axis="x", labelsize=7, rotation=30)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"Efficiency of every arm, {efficiency['widths']} widths")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- the report.
def gap_notes(scale: dict, success: dict) -> list[str]:
    budget = (
        f"{scale['steps']} steps at batch {scale['batch_size']}"
        if scale["steps"]
        else f"{scale['epochs']} epochs at batch {scale['batch_size']}"
    )
    notes = [
        "## How far from the paper, and why",
        "",
        (
            f"- Budget: {budget}, {scale['num_demos']} demos, {scale['eval_episodes']} episodes per checkpoint"
            f" (episode length {scale['episode_length'] or 'env default'}); the paper trains 3000 epochs at batch 128 on "
            "10 demos and evaluates 20 episodes every 200 epochs."
        ),
        f"- Seeds: {list(scale['seeds'])} (paper: 0, 42, 100). With one seed the ± is 0 by construction.",
        f"- Widths: {scale['width_overrides'] or 'paper widths'}.",
        f"- Clouds: {scale.get('num_points') or 'the env default'} points per frame (paper: 1024 for Meta-World, 512 for Adroit).",
        (
            "- Demos come from Meta-World's scripted experts and our depth-camera clouds, not the paper's data;"
            " LeRobot's difficulty groups differ from the paper's tiers (28/11/6/5 vs 21/4/4/5 tasks)."
        ),
        (
            "- The FlowPolicy arm is FlowPolicy's objective re-implemented on DP3's UNet inside this project, not "
            "its original code; Diffusion Policy is LeRobot's implementation on 128x128 images resized to 84x84."
        ),
    ]
    columns = {entry["column"] for entry in success.values()}
    if not any(c.startswith("adroit/") for c in columns):
        notes.append(
            "- Adroit (Table I, and the tasks of Tables IV/V) not run: it has no scripted expert; give recorded "
            "demos with `--tasks=adroit_pointcloud:door@DATASET_DIR`. DexArt has no env in this project."
        )
    not_run = [name for name in ARMS if name not in scale["arms"]]
    if not_run:
        notes.append(f"- Arms not trained at this scale (add them with `--arms`): {', '.join(not_run)}.")
    if scale["name"] != "paper":
        notes.append(
            "- At this scale success rates are a plumbing check, not a replication: expect them far "
            "below the paper's."
        )
    return notes + [""]


def _run_time_line(ledger: dict) -> str:
    """Total wall time of the completed runs (recording, training, evaluation), from the ledger."""
    seconds = sum(entry.get("wall_s", 0.0) for entry in ledger.values())
    return f"Completed runs: {len(ledger)}, {seconds / 60:.1f} min of wall time in all."


def command_lines(ledger: dict) -> list[str]:
    """Every recording and training command, and the first evaluation command of each trained arm."""
    shown, evaluated = [], set()
    for key, entry in ledger.items():
        kind, run = key.split("/")[0], "/".join(key.split("/")[1:4])
        if kind == "eval":
            if run in evaluated:
                continue
            evaluated.add(run)
        command = [Path(entry["command"][0]).name, *entry["command"][1:]]
        shown.append(f"- `{key}` ({entry['wall_s']:.0f} s): `{shlex.join(command)}`")
    evals = sum(k.startswith("eval/") for k in ledger)
    return [
        "## Commands run",
        "",
        (
            f"{len(ledger)} runs completed ({evals} evaluations; each arm's first is shown, "
            "all are in `report.json`)."
        ),
        "",
        *shown,
        "",
    ]


def write_report(
    output_dir: Path,
    scale: dict,
    command: list[str],
    success: dict,
    efficiency: dict,
    ledger: dict,
    status: dict,
) -> dict[str, Path]:
    output_dir = Path(output_dir)
    summary = success_summary(success) if success else {"per_task": {}, "per_column": {}}
    plots = {
        "success": plot_success(success, output_dir / "success_vs_step.png"),
        "efficiency": plot_efficiency(efficiency, output_dir / "efficiency.png"),
    }
    hw = hardware()
    revision = source_revision()
    md = [
        f"# KAN-We-Flow benchmark, scale `{scale['name']}`",
        "",
        f"Command: `{shlex.join(command)}`",
        f"Status: {status}",
        _revision_line(revision),
        f"Hardware: {hw['cpu']} ({hw['cpu_count']} cores, {hw['torch_threads']} torch threads)"
        + (f", GPU {hw['gpu']}" if "gpu" in hw else ", no GPU")
        + f"; torch {hw['torch']}, lerobot {hw['lerobot']}.",
        f"Tasks: {', '.join(scale['tasks'])}; arms: {', '.join(scale['arms'])}; seeds: {list(scale['seeds'])}.",
        _run_time_line(ledger),
        (
            "Rows marked 'ours' were measured by this run; rows marked 'paper' are quoted from the paper "
            f"({paper.PAPER}) for comparison only."
        ),
        "",
        *success_tables(success, summary),
        *efficiency_lines(efficiency),
        *gap_notes(scale, success),
        *command_lines(ledger),
        "## Files",
        "",
        *(f"- ![{name}]({p.name})" for name, p in plots.items() if p),
        (
            "- `report.json`: every raw number (per checkpoint success, latency samples' statistics), the exact "
            "commands of every run with wall times, seeds, scale and hardware. `ledger.json`: completed runs."
        ),
        "",
    ]
    report = {
        "scale": scale,
        "command": command,
        "status": status,
        "source": revision,
        "hardware": hw,
        "success": success,
        "success_summary": {
            k: {
                t: {a: {m: list(v) for m, v in sr.items()} for a, sr in arms.items()} for t, arms in d.items()
            }
            for k, d in summary.items()
        },
        "efficiency": efficiency,
        "runs": ledger,
        "paper_reference": {
            "table1": {"columns": paper.TABLE1_COLUMNS, "rows": paper.TABLE1},
            "table2": {"columns": paper.TABLE2_COLUMNS, "rows": paper.TABLE2},
            "table3": {"tasks": paper.TABLE3_TASKS, "rows": paper.TABLE3},
            "table4": {"task": paper.TABLE4_TASK, "rows": paper.TABLE4},
            "table5": {"task": paper.TABLE5_TASK, "rows": paper.TABLE5},
        },
    }
    paths = {"markdown": output_dir / "report.md", "json": output_dir / "report.json"}
    paths["markdown"].write_text("\n".join(md))
    paths["json"].write_text(json.dumps(report, indent=1, default=str))
    return {**paths, **{k: v for k, v in plots.items() if v}}

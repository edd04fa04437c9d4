"""Table I's protocol with LeRobot's own tools: record demos, train every arm, evaluate every checkpoint.

Per task: record the expert demos once (a second, image recording of the same episodes when an image
arm runs). Per task, seed and arm: `lerobot-train` saves a checkpoint every `save_freq` steps; each is
evaluated by its own `lerobot-eval` run; SR1/SR3/SR5 are the means of the best 1/3/5 checkpoint
success rates. An evaluation variant (`Arm.evaluates`) trains nothing: its evaluations read its base
arm's run (trained once, whether or not the base arm is itself listed) with the variant's extra flags.
Every run goes through the `Ledger`, so an interrupted benchmark resumes where it was.

Layout of the output dir:
    datasets/<task>_cloud, datasets/<task>_image       LeRobotDatasets
    train/<task>/<arm>/seed<s>/                         lerobot-train output (checkpoints/<step>/...)
    eval/<task>/<arm>/seed<s>/step<step>/eval_info.json lerobot-eval output (a variant's under its own name)
    logs/...                                            one log per run
"""

import json
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from ..arms import Arm, arm_overrides, policy_flags, training_arm
from .commands import eval_command, record_command, resume_command, train_command
from .ledger import Ledger, Run
from .metrics import sr_metrics
from .scales import Scale

DEFAULT_ENV = "metaworld_pointcloud"
# Eval reset seeds start here (+ the training seed), away from the demos' reset seeds 0, 1, ...
EVAL_SEED_OFFSET = 1000


@dataclass(frozen=True)
class Task:
    env_type: str
    name: str
    # An existing LeRobotDataset of demos (e.g. Adroit, which has no scripted expert); None = record.
    demos: Path | None = None

    @property
    def column(self) -> str:
        """Table I column: "metaworld/<tier>" for Meta-World tasks, "<suite>/<task>" otherwise."""
        if self.env_type == DEFAULT_ENV:
            from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS

            for tier, tasks in DIFFICULTY_TO_TASKS.items():
                if self.name in tasks:
                    return f"metaworld/{tier}"
            return "metaworld/other"
        return f"{self.env_type.removesuffix('_pointcloud')}/{self.name}"


def parse_task(spec: str) -> Task:
    """ "reach-v3" (Meta-World), "<env.type>:<task>", either with "@<dataset dir>" to use existing demos.

    e.g. "adroit_pointcloud:door@outputs/door_pointcloud" (a `kanweflow-record --source=minari` dataset).
    """
    spec, _, demos = spec.partition("@")
    env_type, _, name = spec.rpartition(":")
    if not name:
        raise ValueError(
            f"--tasks: expected 'task', 'env_type:task' or either with '@dataset_dir', got {spec!r}"
        )
    if demos and not (Path(demos) / "meta" / "info.json").exists():
        raise ValueError(
            f"--tasks: {demos!r} (demos of {name}) is not a LeRobotDataset: no meta/info.json in it"
        )
    return Task(env_type or DEFAULT_ENV, name, Path(demos).resolve() if demos else None)


def checkpoint_steps(steps: int, save_freq: int) -> list[int]:
    """The steps at which `lerobot-train` saves (every `save_freq` steps and the last step)."""
    if steps < 1 or save_freq < 1:
        raise ValueError(f"steps and save frequency must be >= 1, got {steps} and {save_freq}")
    return sorted({*range(save_freq, steps + 1, save_freq), steps})


def training_logs(output_dir: Path, task: str, arm: str, seed: int) -> list[Path]:
    """The first attempt's log path, then the logs of the resumed attempts that exist, in order."""
    folder = Path(output_dir) / "logs" / "train" / task / arm
    resumed = sorted(folder.glob(f"seed{seed}.resume*.log"), key=lambda p: int(p.stem.rsplit("resume", 1)[1]))
    return [folder / f"seed{seed}.log", *resumed]


_LOG_TIME = re.compile(r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) ")
_CHECKPOINT = re.compile(r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) \S+ Checkpoint policy after step (\d+)")
# The training losses `lerobot-train` logs (the policy's terms: loss, log10_cfm_loss, log10_acr_loss, ...).
_LOSS = re.compile(r"\b((?:log10_)?\w*loss):(-?[0-9.]+(?:e[-+]?\d+)?)")


def checkpoint_records(logs: list[Path]) -> dict[int, dict[str, float]]:
    """Training wall-clock and logged losses at each checkpoint of one run, from its attempts' logs.

    -> {step: {"train_s": seconds, "loss": ..., "log10_acr_loss": ..., ...}}. The wall-clock counts
    each attempt from its first logged line (start-up included) to its last checkpoint; what an
    attempt did after that checkpoint was done again by the next one, so it is not counted. The
    losses are those of the log line before the checkpoint, i.e. the mean over the log window ending
    at that step (when the log frequency divides the save frequency, as in every scale). Logs that do
    not exist are skipped.
    """
    records: dict[int, dict[str, float]] = {}
    before = 0.0  # wall-clock of the earlier attempts, up to their last checkpoint
    for log in logs:
        if not log.exists():
            continue
        lines = log.read_text(errors="replace").splitlines()
        start = next((match for line in lines if (match := _LOG_TIME.search(line))), None)
        if start is None:
            continue
        start = datetime.fromisoformat(start.group(1))
        elapsed, losses = 0.0, {}
        for line in lines:
            if "updt_s:" in line:
                losses = {name: float(value) for name, value in _LOSS.findall(line)}
            elif checkpoint := _CHECKPOINT.search(line):
                elapsed = (datetime.fromisoformat(checkpoint.group(1)) - start).total_seconds()
                records[int(checkpoint.group(2))] = {"train_s": before + elapsed, **losses}
        before += elapsed
    return records


def step_id(step: int, total_steps: int) -> str:
    """LeRobot's checkpoint dir name (`lerobot.common.train_utils.get_step_identifier`)."""
    from lerobot.common.train_utils import get_step_identifier

    return get_step_identifier(step, total_steps)


def dataset_features(root: Path) -> tuple[int, dict[str, tuple]]:
    """(frame count, {feature key: policy-side shape}) of a recorded LeRobotDataset."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    info = json.loads((root / "meta" / "info.json").read_text())
    shapes = {key: tuple(ft.shape) for key, ft in dataset_to_policy_features(info["features"]).items()}
    return info["total_frames"], shapes


def same_actions(root_a: Path, root_b: Path) -> bool:
    """Whether two recordings hold the same action sequence (i.e. the same episodes)."""
    import pyarrow.parquet as pq

    def actions(root):
        return [
            row
            for f in sorted((root / "data").rglob("*.parquet"))
            for row in pq.read_table(f, columns=["action"]).column(0).to_pylist()
        ]

    return actions(root_a) == actions(root_b)


class SuccessBenchmark:
    def __init__(
        self,
        scale: Scale,
        output_dir: Path,
        device: str,
        ledger: Ledger,
        progress: Callable[[str], None] = lambda key: None,
        evaluate_saved: bool = False,
        train_until: int | None = None,
    ):
        self.scale = scale
        self.out = Path(output_dir)
        self.device = device
        self.ledger = ledger
        self.progress = progress
        # Train nothing; evaluate the checkpoints the runs have saved so far (a long run's curve so far).
        self.evaluate_saved = evaluate_saved
        # Train each run only up to its checkpoint at this step, evaluating what it has saved, so every
        # task's early checkpoints land before any task's late ones; a larger value later resumes them.
        self.train_until = train_until
        # Filled run by run, so an interrupted benchmark still reports what it finished.
        self.results: dict = {}

    def num_runs(self, tasks: list[Task], arms: list[Arm]) -> int:
        """Runs of the whole benchmark, for the progress bar (checkpoint count does not depend on data)."""
        steps, save = (
            (self.scale.steps, self.scale.save_every)
            if self.scale.steps
            else (self.scale.epochs, self.scale.save_every_epochs)
        )
        evaluations = sum(
            len(checkpoint_steps(self.scale.steps_by_arm.get(training_arm(arm).name, steps), save))
            for arm in arms
        )
        trainings = len({training_arm(arm).name for arm in arms})
        records = sum((1 + any(arm.uses_images for arm in arms)) * (task.demos is None) for task in tasks)
        return records + len(tasks) * len(self.scale.seeds) * (trainings + evaluations)

    # --- one run each.
    def record(self, task: Task, images: bool) -> Path:
        if task.demos is not None:  # given demos hold whatever they hold; arms check their features
            return task.demos
        root = self.out / "datasets" / f"{task.name}_{'image' if images else 'cloud'}"
        run = Run(
            key=f"record/{task.env_type}/{task.name}/{'image' if images else 'cloud'}",
            command=record_command(
                task.env_type, task.name, root, self.scale.num_demos, images, self.scale.num_points
            ),
            log=self.out / "logs" / "record" / f"{root.name}.log",
            proof=root / "meta" / "info.json",
        )
        self.ledger.run(run, before=lambda: shutil.rmtree(root, ignore_errors=True))
        self.progress(run.key)
        return root

    def train(self, task: Task, arm: Arm, seed: int, dataset: Path) -> tuple[Path, list[int], int]:
        """(training dir, checkpoint steps, total steps) of `arm`'s run, trained unless the ledger has it."""
        if arm.evaluates is not None:
            raise ValueError(
                f"arm {arm.name!r} trains nothing: train {arm.evaluates!r}, whose runs it evaluates"
            )
        num_frames, shapes = dataset_features(dataset)
        steps, save_freq = self.scale.steps_for(num_frames, arm.name)
        train_dir = self.out / "train" / task.name / arm.name / f"seed{seed}"
        flags = policy_flags(arm, arm_overrides(arm, self.scale.width_overrides), shapes)
        command = train_command(
            dataset,
            train_dir,
            flags,
            steps,
            save_freq,
            self.scale.batch_size,
            seed,
            self.device,
            self.scale.num_workers,
            self.scale.streaming,
        )
        key = f"train/{task.name}/{arm.name}/seed{seed}"
        log = training_logs(self.out, task.name, arm.name, seed)[0]
        proof = train_dir / "checkpoints" / step_id(steps, steps) / "training_state" / "training_step.json"
        last = train_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
        # An interrupted run with a checkpoint continues from it; one without is started over
        # (lerobot-train refuses to write into an existing output dir).
        resume = last.exists()
        if resume:  # each attempt keeps its own log: together they time the whole run
            log = log.with_name(
                f"seed{seed}.resume{len(training_logs(self.out, task.name, arm.name, seed))}.log"
            )
        stop_when = None
        if self.train_until is not None and self.train_until < steps:

            def stop_when():
                return last.exists() and int(last.parents[1].resolve().name) >= self.train_until

        run = Run(key, resume_command(last) if resume else command, log, proof, stop_when)

        def clear_partial():
            if not resume:
                shutil.rmtree(train_dir, ignore_errors=True)
                for stale in training_logs(self.out, task.name, arm.name, seed)[1:]:
                    stale.unlink()  # a resumed attempt of a run that is started over

        saved = checkpoint_steps(steps, save_freq)
        if not self.evaluate_saved:
            self.ledger.run(run, before=clear_partial)
            self.progress(run.key)
        if self.evaluate_saved or stop_when is not None:
            saved = [
                s
                for s in saved
                if (train_dir / "checkpoints" / step_id(s, steps) / "pretrained_model").is_dir()
            ]
        return train_dir, saved, steps

    def evaluate(self, task: Task, arm: Arm, seed: int, train_dir: Path, step: int, total: int) -> dict:
        eval_dir = self.out / "eval" / task.name / arm.name / f"seed{seed}" / f"step{step_id(step, total)}"
        run = Run(
            key=f"eval/{task.name}/{arm.name}/seed{seed}/step{step}",
            command=eval_command(
                train_dir / "checkpoints" / step_id(step, total) / "pretrained_model",
                task.env_type,
                task.name,
                eval_dir,
                self.scale.eval_episodes,
                self.scale.episode_length,
                arm.uses_images,
                EVAL_SEED_OFFSET + seed,
                self.device,
                self.scale.num_points,
                arm.eval_flags,
            ),
            log=self.out / "logs" / "eval" / task.name / arm.name / f"seed{seed}" / f"step{step}.log",
            proof=eval_dir / "eval_info.json",
        )
        self.ledger.run(run, before=lambda: shutil.rmtree(eval_dir, ignore_errors=True))
        self.progress(run.key)
        overall = json.loads(run.proof.read_text())["overall"]
        return {
            "step": step,
            "pc_success": overall["pc_success"],
            "n_episodes": overall["n_episodes"],
            "eval_s": overall.get("eval_s"),
        }

    # --- the whole protocol.
    def run(self, tasks: list[Task], arms: list[Arm]) -> dict:
        """{task: {"column", "same_episodes", "arms": {arm: {seed: {"checkpoints": [...], "sr": {...}}}}}}."""
        results = self.results
        for task in tasks:
            cloud = self.record(task, images=False)
            image = self.record(task, images=True) if any(arm.uses_images for arm in arms) else None
            entry = results[task.name] = {
                "env_type": task.env_type,
                "column": task.column,
                "datasets": {
                    "cloud": str(cloud),
                    **({"image": str(image)} if image else {}),
                },
                "same_episodes": same_actions(cloud, image) if image and image != cloud else None,
                "arms": {},
            }
            for seed in self.scale.seeds:
                # One training per trained arm, shared by its evaluation variants.
                trained: dict[str, tuple[Path, list[int], int]] = {}
                for arm in arms:
                    base = training_arm(arm)
                    if base.name not in trained:
                        trained[base.name] = self.train(
                            task, base, seed, image if base.uses_images else cloud
                        )
                    train_dir, steps, total = trained[base.name]
                    if not steps:  # `evaluate_saved` before the run's first checkpoint: nothing to score yet
                        continue
                    logged = checkpoint_records(training_logs(self.out, task.name, base.name, seed))
                    checkpoints = [
                        {
                            **self.evaluate(task, arm, seed, train_dir, s, total),
                            "train_s": None,
                            **logged.get(s, {}),
                        }
                        for s in steps
                    ]
                    entry["arms"].setdefault(arm.name, {})[str(seed)] = {
                        "train_dir": str(train_dir),
                        "trained_by": base.name,
                        "total_steps": total,
                        "checkpoints": checkpoints,
                        "sr": sr_metrics([c["pc_success"] for c in checkpoints]),
                    }
        return results

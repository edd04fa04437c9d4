"""What `--scale` means: tasks, seeds, arms, demos, training budget, evaluation and latency settings.

- `smoke`: minutes; one easy task, one seed, two arms with tiny widths, a handful of steps and episodes.
  It proves the chain record -> lerobot-train -> lerobot-eval per checkpoint -> report works.
- `cpu`: a CPU-sized run: one easy and one medium Meta-World task (the hard and very hard tiers are
  kept for independent checks of the results: no scale trains on them but `paper`), the two point-cloud arms at reduced widths (both backbones scaled down alike), 512-point clouds, 600
  steps at batch 32 (about 15 epochs of 10 demos, 0.5% of the paper's 3000), 3 checkpoints of 10
  episodes of at most 200 steps. On a CPU, LeRobot's per-frame decoding of the clouds, not the network,
  bounds a training step, so two loader workers overlap it with the step. The efficiency tables still
  cover every arm at the paper's widths.
- `paper`: the paper's protocol for a GPU: every Meta-World task of the four tiers, seeds 0/42/100,
  every arm of the paper's tables at the paper's widths, 10 demos, batch 128, 3000 epochs, a
  checkpoint every 200 epochs evaluated on 20 episodes (DP3's schedule).
- `objective`: the objective study of `docs/objective.md`: KAN-We-Flow with and without ACR under the
  paper's and FlowPolicy's time rules, FlowPolicy's whole objective on both networks, and KAN-We-Flow's
  checkpoints acting with the online weights instead of their EMA (an evaluation of the same runs), at
  `examples/demo.py`'s budget and widths (10 demos, 512-point clouds, 1000 steps at batch 32, two
  loader workers), checkpoints at 500 and 1000 steps, 20 episodes of at most 200 steps each, on an
  easy and a medium Meta-World task. The medium task, sweep-into-v3, has a scripted expert that solves
  almost every reset seed, a fixed goal with only the puck moving, and success rates away from both
  ends of the scale at this budget (docs/objective.md).

- `curves`: issue #18's learning curves toward the paper's medium tier: two Meta-World medium tasks
  (sweep-into-v3, push-wall-v3; coffee-push-v3 and door-open-v3 are kept for independent checks),
  10 demos, the paper's 1024-point clouds, horizon 4 / n_obs 2 / n_action 3 (the config defaults),
  KAN-We-Flow at demo widths for 20k steps at batch 32 with a checkpoint every 2k steps, each
  evaluated on 20 episodes of at most 200 steps; the FlowPolicy arm for 10k steps, the same
  wall-clock. One run takes hours on a CPU: it is resumed from its
  last checkpoint when the same command is run again, and `--evaluate_saved` scores the checkpoints
  a run has saved so far. LeRobot's streaming reader with one worker feeds it (docs/speed.md).
- `medium`: the whole Meta-World medium tier (LeRobot's `DIFFICULTY_TO_TASKS["medium"]`, eleven tasks,
  against the paper's tier mean, Table I) under one recipe: the curves' demos, clouds, widths, reader
  and evaluation, 12,000 steps for KAN-We-Flow and 6,000 for the FlowPolicy arm (the same wall-clock,
  as in the curves), a checkpoint every 2,000 steps; seeds 0 and 1 (the FlowPolicy arm's seed 0 alone:
  `--arms=flowpolicy --seeds=0`). Resumable like the curves.

Step budgets given in epochs are converted with the recorded dataset's frame count (`steps_for`).
"""

import math
from dataclasses import dataclass, field, replace

from ..arms import ARMS, TRAINING_ONLY_ARMS
from ..widths import CPU_WIDTHS, DEMO_WIDTHS, TINY_WIDTHS

PAPER_SEEDS = (0, 42, 100)
TIERS = ("easy", "medium", "hard", "very_hard")

# The arms of the paper's tables (the objective study's extra arms train the same networks, an
# evaluation variant acts with its base arm's network, and at the paper's widths a paper-widths arm is
# its base arm).
PAPER_ARMS = tuple(
    name
    for name, arm in ARMS.items()
    if name not in TRAINING_ONLY_ARMS and arm.evaluates is None and not arm.paper_widths
)
OBJECTIVE_ARMS = (
    "kanweflow",
    "no_acr",
    "kanweflow_fp_rule",
    "no_acr_fp_rule",
    "no_acr_fp_objective",
    "flowpolicy",
    "kanweflow_online_target",
    "kanweflow_online_weights",
)


@dataclass(frozen=True)
class Scale:
    name: str
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    arms: tuple[str, ...]
    # Arms of the efficiency tables (no training, so every arm is affordable); None = `arms`.
    efficiency_arms: tuple[str, ...] | None
    num_demos: int
    batch_size: int
    # Exactly one of steps / epochs; checkpoints every save_every steps or save_every_epochs epochs.
    steps: int | None = None
    save_every: int | None = None
    epochs: int | None = None
    save_every_epochs: int | None = None
    # Arms trained for another number of steps than `steps` (same `save_every`), e.g. to match another
    # arm's wall-clock.
    steps_by_arm: dict[str, int] = field(default_factory=dict)
    eval_episodes: int = 20
    # None: the env type's default episode length / cloud size (Meta-World 1024, Adroit 512).
    episode_length: int | None = None
    num_points: int | None = None
    width_overrides: dict = field(default_factory=dict)
    # Widths of the efficiency tables (None: the paper's widths, i.e. the config defaults).
    efficiency_widths: dict | None = None
    # Data loader workers (default: lerobot-train's 0). LeRobot decodes every cloud frame from Python
    # lists, which bounds a CPU step; workers overlap that decoding with the step.
    num_workers: int = 0
    # LeRobot's streaming reader (`--dataset.streaming=true`, needs num_workers >= 1; docs/speed.md).
    streaming: bool = False
    latency_calls: int = 50
    latency_warmup: int = 5
    # The slowest arms (100-step diffusion on a CPU) stop after this many seconds of timed calls.
    latency_budget_s: float = 60.0

    def steps_for(self, num_frames: int, arm: str | None = None) -> tuple[int, int]:
        """(total steps, save frequency) of `arm`'s runs on a dataset of `num_frames` frames."""
        if arm in self.steps_by_arm:
            return self.steps_by_arm[arm], self.save_every
        if self.steps is not None:
            return self.steps, self.save_every
        per_epoch = math.ceil(num_frames / self.batch_size)
        return self.epochs * per_epoch, self.save_every_epochs * per_epoch

    def with_overrides(self, tasks=None, seeds=None, arms=None, num_points=None) -> "Scale":
        """The same scale restricted/extended by --tasks, --seeds, --arms, --num_points (None keeps the default)."""
        changes = {k: tuple(v) for k, v in (("tasks", tasks), ("seeds", seeds), ("arms", arms)) if v}
        if num_points is not None:
            if num_points < 1:
                raise ValueError(f"--num_points: expected a positive number of points, got {num_points}")
            changes["num_points"] = num_points
        return replace(self, **changes)


def tier_tasks(tier: str) -> tuple[str, ...]:
    from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS

    return tuple(DIFFICULTY_TO_TASKS[tier])


def _paper_tasks() -> tuple[str, ...]:
    return tuple(task for tier in TIERS for task in tier_tasks(tier))


def get_scale(name: str) -> Scale:
    if name == "smoke":
        return Scale(
            name="smoke",
            tasks=("reach-v3",),
            seeds=(0,),
            arms=("kanweflow", "flowpolicy"),
            efficiency_arms=None,
            num_demos=2,
            batch_size=8,
            steps=20,
            save_every=10,
            eval_episodes=2,
            episode_length=40,
            width_overrides=TINY_WIDTHS,
            efficiency_widths=TINY_WIDTHS,
            latency_calls=10,
            latency_warmup=2,
            latency_budget_s=10.0,
        )
    if name == "cpu":
        return Scale(
            name="cpu",
            tasks=("button-press-v3", "hammer-v3"),
            seeds=(0,),
            arms=("kanweflow", "flowpolicy"),
            efficiency_arms=PAPER_ARMS,
            num_demos=10,
            batch_size=32,
            steps=600,
            save_every=200,
            eval_episodes=10,
            episode_length=200,
            num_points=512,
            num_workers=2,
            width_overrides=CPU_WIDTHS,
            latency_calls=50,
            latency_budget_s=60.0,
        )
    if name == "paper":
        return Scale(
            name="paper",
            tasks=_paper_tasks(),
            seeds=PAPER_SEEDS,
            arms=PAPER_ARMS,
            efficiency_arms=PAPER_ARMS,
            num_demos=10,
            batch_size=128,
            epochs=3000,
            save_every_epochs=200,
            eval_episodes=20,
            num_workers=4,
            latency_calls=200,
            latency_warmup=20,
            latency_budget_s=300.0,
        )
    if name == "objective":
        return Scale(
            name="objective",
            tasks=("button-press-v3", "sweep-into-v3"),
            seeds=(0,),
            arms=OBJECTIVE_ARMS,
            efficiency_arms=("kanweflow", "flowpolicy"),
            num_demos=10,
            batch_size=32,
            steps=1000,
            save_every=500,
            eval_episodes=20,
            episode_length=200,
            num_points=512,
            num_workers=2,
            width_overrides=DEMO_WIDTHS,
            efficiency_widths=DEMO_WIDTHS,
            latency_calls=50,
            latency_budget_s=60.0,
        )
    if name == "curves":
        # The objective study's demos, widths and evaluation, with the paper's 1024-point clouds and a
        # 20x longer run.
        return replace(
            get_scale("objective"),
            name="curves",
            tasks=("sweep-into-v3", "push-wall-v3"),
            arms=("kanweflow",),
            steps=20_000,
            save_every=2_000,
            num_points=None,
            num_workers=1,
            streaming=True,
            # FlowPolicy's `lerobot-train` step at these widths is the slower one: 10,000 of its steps take
            # KAN-We-Flow's 20,000 in wall-clock on the 2-core CPU (measured in docs/benchmarks.md,
            # "Learning curves"), with LeRobot's cosine schedule over its own 10,000.
            # The paper's widths on about the same wall-clock: their `lerobot-train` step here is about 0.75 s
            # with one thread, against the demo widths' 0.34 (docs/benchmarks.md, "Learning curves").
            steps_by_arm={"flowpolicy": 10_000, "kanweflow_paper_widths": 8_000},
        )
    if name == "medium":
        return replace(
            get_scale("curves"),
            name="medium",
            tasks=tier_tasks("medium"),
            arms=("kanweflow", "flowpolicy"),
            seeds=(0, 1),
            steps=12_000,
            steps_by_arm={"flowpolicy": 6_000},
        )
    raise ValueError(f"--scale: expected one of {', '.join(SCALES)}; got {name!r}")


SCALES = ("smoke", "cpu", "paper", "objective", "curves", "medium")

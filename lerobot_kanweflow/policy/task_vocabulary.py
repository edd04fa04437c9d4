"""The task strings a task-conditioned policy tells apart (`--policy.task_conditioning=true`).

    batch["task"] (B strings, as every LeRobotDataset frame and `lerobot-eval` step carry it)
        --`TaskIndexStep` (processor_kanweflow.py), this vocabulary--> observation.task_index (B, 1) int64
        --`TaskEmbedding` (model/task_embedding.py)--> (B, task_embedding_dim), appended to the global
        condition the velocity network's FiLM layers read.

The vocabulary is the training dataset's list of tasks in its `task_index` order
(`LeRobotDatasetMetadata.tasks`), saved in config.json as `tasks`. There is no text encoder, so nothing
is downloaded; the price is that only the trained strings are understood. A string outside the
vocabulary is refused, naming the known ones: its embedding would be one no training step ever moved,
and the robot would act on noise.
"""

from __future__ import annotations

from collections.abc import Sequence


def check_task_vocabulary(tasks: Sequence[str]) -> None:
    """Raise naming `tasks` unless it is a non-empty list of distinct, non-empty strings."""
    if isinstance(tasks, str) or not isinstance(tasks, Sequence):
        raise ValueError(f"`tasks` must be a list of task strings, got {type(tasks).__name__}.")
    if not tasks:
        raise ValueError("`tasks` must name at least one task.")
    for task in tasks:
        if not isinstance(task, str) or not task:
            raise ValueError(f"`tasks` must hold non-empty strings, got {task!r}.")
    repeated = sorted({task for task in tasks if list(tasks).count(task) > 1})
    if repeated:
        raise ValueError(f"`tasks` names {repeated} more than once.")


def dataset_task_vocabulary(dataset_meta) -> list[str]:
    """The task strings of a LeRobot dataset, ordered by their `task_index`.

    `dataset_meta.tasks` is a table indexed by the task string with a `task_index` column (LeRobot's
    v3 `meta/tasks.parquet`)."""
    tasks = getattr(dataset_meta, "tasks", None)
    if tasks is None or len(tasks) == 0:
        raise ValueError(
            "task_conditioning: the dataset lists no tasks (meta/tasks.parquet); record it with a task string per frame."
        )
    ordered = tasks.sort_values("task_index")
    return [str(task) for task in ordered.index]


def task_indices(
    tasks: str | Sequence[str], vocabulary: Sequence[str], batch_size: int | None = None
) -> list[int]:
    """Positions of `tasks` in `vocabulary`: one per batch element.

    tasks: one string, or a list of one (LeRobot's batch step wraps a frame's string so), for every
        element of a batch of `batch_size`; or one per element.
    Raises ValueError naming the unknown task and the known ones.
    """
    tasks = [tasks] if isinstance(tasks, str) else list(tasks)
    if len(tasks) == 1 and batch_size is not None:
        tasks = tasks * batch_size
    if batch_size is not None and len(tasks) != batch_size:
        raise ValueError(f"`task`: got {len(tasks)} task strings for a batch of {batch_size}.")
    positions = {task: index for index, task in enumerate(vocabulary)}
    indices = []
    for task in tasks:
        if not isinstance(task, str):
            raise ValueError(f"`task` must be a string per batch element, got {type(task).__name__}.")
        if task not in positions:
            raise ValueError(
                f"`task` {task!r} is not one this policy was trained on; it knows {list(vocabulary)}."
            )
        indices.append(positions[task])
    return indices

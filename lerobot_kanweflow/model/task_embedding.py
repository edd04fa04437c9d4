"""A learned vector per known task (task conditioning; `policy/task_vocabulary.py`)."""

from __future__ import annotations

from torch import Tensor, nn


class TaskEmbedding(nn.Module):
    """task_index (B, n_obs, 1) int64 -> (B, dim): the vector of each element's task.

    The task is the same over an observation window, so the newest step's index is the one read.
    """

    def __init__(self, num_tasks: int, dim: int):
        super().__init__()
        self.embedding = nn.Embedding(num_tasks, dim)

    def forward(self, task_index: Tensor) -> Tensor:
        return self.embedding(task_index[:, -1, 0].long())

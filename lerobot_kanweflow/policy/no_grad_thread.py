"""The training step's work without autograd on a second thread, while the online network's runs.

A training step evaluates two networks on the same batch: the online one (with autograd) and the
consistency target theta^- (without). Neither reads what the other computes until the loss, so they
can run at the same time. After the optimizer step, `update()` moves the two weight averages (theta^-
and the acting EMA) towards the new online weights: memory-bound passes over every weight that the
next step's online pass does not need, so they run on the same thread, queued before the next target
pass. On a CPU this is worth doing because a training step at the demo's widths is bound by the fixed
cost of each small operation (PyTorch's dispatch and allocation), which one intra-op thread pool
cannot spread over the cores; a second Python thread can, since PyTorch releases the GIL inside every
operation. The values are those of running everything one after the other: the same operations on
the same inputs, every random draw of the step happens in the caller before the target pass starts
(the target network is in eval mode and draws nothing), and the one worker runs its jobs in the
order they were submitted.

On CUDA everything stays on the caller's thread: kernels are queued asynchronously already, and a
second thread would issue them on its own current stream.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager

import torch
from torch import Tensor

# Created on first use, so that importing the policy (or forking DataLoader workers before training)
# starts no thread.
_worker: ThreadPoolExecutor | None = None
_worker_thread_id: int | None = None


def _record_worker_thread() -> None:
    global _worker_thread_id
    _worker_thread_id = threading.get_ident()


def on_no_grad_thread() -> bool:
    """Whether the caller runs on the worker thread (a job there must not wait for jobs queued after it)."""
    return threading.get_ident() == _worker_thread_id

def _run_without_grad(
    function: Callable[..., Tensor], args: tuple, autocast: torch.dtype | None, threads: int
) -> Tensor:
    # Grad mode, autocast and the intra-op thread count are per thread: the worker starts with the
    # defaults, not the caller's.
    torch.set_num_threads(threads)
    with torch.no_grad(), torch.autocast("cpu", dtype=autocast, enabled=autocast is not None):
        return function(*args)


def submit_without_grad(function: Callable[..., Tensor], *args, threads: int = 1) -> Future:
    """Run `function(*args)` under no_grad, with the caller's CPU autocast setting and `threads` intra-op
    threads, on the worker thread after the jobs submitted before it (the policy uses it for CPU
    training only).

    The caller must wait for the result (`Future.result()`) before anything writes the tensors or the
    weights `function` reads, or reads what it writes.
    """
    global _worker
    if _worker is None:
        _worker = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="kanweflow-no-grad", initializer=_record_worker_thread
        )
    autocast = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else None
    return _worker.submit(_run_without_grad, function, args, autocast, threads)


@contextmanager
def split_threads():
    """Halve the caller's intra-op threads while the two passes overlap; yields the worker's share.

    Two passes that each used every thread would fight over the cores (on two cores: one thread each).
    The caller's count is restored afterwards.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, threads - threads // 2))
    try:
        yield max(1, threads // 2)
    finally:
        torch.set_num_threads(threads)

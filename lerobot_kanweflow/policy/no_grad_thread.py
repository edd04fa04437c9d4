"""The training step's work without autograd on a second thread, beside the caller's work.

A training step evaluates two networks on the same batch: the online one (with autograd) and the
consistency target theta^- (without). Neither reads what the other computes until the loss, so they
can run at the same time; so can the two weight averages' updates after the optimizer step (each reads
the online weights and writes only its own copy). On a CPU this is worth doing because a training step
at the demo's widths is bound by the fixed cost of each small operation (PyTorch's dispatch and
allocation), which one intra-op thread pool cannot spread over the cores; a second Python thread can,
since PyTorch releases the GIL inside every operation. The values are those of running everything one
after the other: the same operations on the same inputs, every random draw of the step happens in the
caller (the target network is in eval mode and draws nothing), and the one worker runs its jobs in the
order they were submitted.

Work started here never outlives the block that started it (`beside`), so no caller has anything to
wait for afterwards. On CUDA everything stays on the caller's thread: kernels are queued
asynchronously already, and a second thread would issue them on its own current stream.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor, wait
from contextlib import contextmanager

import torch

# Created on first use, so that importing the policy (or forking DataLoader workers before training)
# starts no thread.
_worker: ThreadPoolExecutor | None = None


def _run_without_grad(function: Callable, args: tuple, autocast: torch.dtype | None, threads: int):
    # Grad mode, autocast and the intra-op thread count are per thread: the worker starts with the
    # defaults, not the caller's.
    torch.set_num_threads(threads)
    with torch.no_grad(), torch.autocast("cpu", dtype=autocast, enabled=autocast is not None):
        return function(*args)


def _submit_without_grad(function: Callable, args: tuple, threads: int) -> Future:
    global _worker
    if _worker is None:
        _worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="kanweflow-no-grad")
    autocast = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else None
    return _worker.submit(_run_without_grad, function, args, autocast, threads)


@contextmanager
def split_threads() -> Iterator[int]:
    """Halve the caller's intra-op threads while two computations overlap; yields the worker's share.

    Two computations that each used every thread would fight over the cores (on two cores: one thread
    each). The caller's count is restored afterwards.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, threads - threads // 2))
    try:
        yield max(1, threads // 2)
    finally:
        torch.set_num_threads(threads)


@contextmanager
def beside(function: Callable, *args, on_thread: bool) -> Iterator[Future]:
    """`function(*args)` under no_grad, beside the caller's block; yields the Future of its value.

    on_thread: run it on the worker thread while the block runs (with the caller's CPU autocast
    setting and half of its intra-op threads), else on the caller's thread once the block is done.
    Either way it has finished when the block exits, also when the block raises (the function reads
    tensors the caller may change next). Its error is raised by `result()` on the thread, by the
    block's exit on the caller's. The block must not change what `function` reads.
    """
    if not on_thread:
        done: Future = Future()
        yield done
        with torch.no_grad():
            done.set_result(function(*args))
        return
    with split_threads() as worker_threads:
        pending = _submit_without_grad(function, args, worker_threads)
        try:
            yield pending
        finally:
            wait([pending])

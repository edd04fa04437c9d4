"""The consistency target's forward pass on a second thread, while the online network's runs.

A training step evaluates two networks on the same batch: the online one (with autograd) and the
consistency target theta^- (without). Neither reads what the other computes until the loss, so they
can run at the same time. On a CPU this is worth doing because a training step at the demo's widths
is bound by the fixed cost of each small operation (PyTorch's dispatch and allocation), which one
intra-op thread pool cannot spread over the cores; a second Python thread can, since PyTorch
releases the GIL inside every operation. The values are those of running the two passes one after
the other: the same operations on the same inputs, and every random draw of the step happens in the
caller before the target pass starts (the target network is in eval mode and draws nothing).

On CUDA the passes stay sequential: kernels are queued asynchronously already, and a second thread
would issue them on its own current stream.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager

import torch
from torch import Tensor

# Created on first use, so that importing the policy (or forking DataLoader workers before training)
# starts no thread.
_worker: ThreadPoolExecutor | None = None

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
    threads, on the worker thread (the policy uses it for CPU training only).

    The caller must wait for the result (`Future.result()`) before anything writes the tensors or the
    weights `function` reads.
    """
    global _worker
    if _worker is None:
        _worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="kanweflow-target")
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

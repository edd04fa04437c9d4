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
from contextlib import ExitStack, contextmanager

import torch
from torch import Tensor

# Created on first use, so that importing the policy (or forking DataLoader workers before training)
# starts no thread.
_worker: ThreadPoolExecutor | None = None

_AUTOCAST_DEVICES = ("cpu", "cuda")


def _run_without_grad(function: Callable[..., Tensor], args: tuple, autocast: list[tuple[str, torch.dtype]]) -> Tensor:
    # Grad mode and autocast are thread-local: the worker starts with the defaults, not the caller's.
    with torch.no_grad(), ExitStack() as stack:
        for device_type, dtype in autocast:
            stack.enter_context(torch.autocast(device_type, dtype=dtype))
        return function(*args)


def submit_without_grad(function: Callable[..., Tensor], *args) -> Future:
    """Run `function(*args)` under no_grad, with the caller's autocast settings, on the worker thread.

    The caller must wait for the result (`Future.result()`) before anything writes the tensors or the
    weights `function` reads.
    """
    global _worker
    if _worker is None:
        _worker = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="kanweflow-target", initializer=torch.set_num_threads, initargs=(1,)
        )
    autocast = [
        (device, torch.get_autocast_dtype(device)) for device in _AUTOCAST_DEVICES if torch.is_autocast_enabled(device)
    ]
    return _worker.submit(_run_without_grad, function, args, autocast)


@contextmanager
def one_core_each():
    """The caller's intra-op thread pool shrunk to one thread while the two passes overlap (the worker's
    is one thread too), restored afterwards: two passes of two threads each would fight over two cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)

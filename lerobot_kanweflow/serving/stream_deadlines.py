"""Time limits on streaming RPCs: one thread cancels every RPC still open past its deadline.

A client that opens `SendObservations` and then sends nothing would hold a worker thread for as long
as it likes (gRPC's server gets no deadline of its own). Cancelling the RPC (`context.cancel()`) ends
the handler's wait for the next chunk. One watchdog thread serves every stream, so a stream costs a
heap entry, not a thread of its own.
"""

import heapq
import itertools
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager


class StreamDeadlines:
    """`with deadlines.limit(context, seconds):` cancels the RPC of `context` if the block is still running
    `seconds` later."""

    def __init__(self):
        self._pending: list[tuple[float, int]] = []  # (deadline, id), a heap
        self._open: dict[int, object] = {}  # id -> context of the blocks still running
        self._ids = itertools.count()
        self._condition = threading.Condition()
        self._thread: threading.Thread | None = None

    @contextmanager
    def limit(self, context, seconds: float) -> Iterator[None]:
        with self._condition:
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._watch, name="kanweflow-stream-deadlines", daemon=True
                )
                self._thread.start()
            entry = next(self._ids)
            self._open[entry] = context
            heapq.heappush(self._pending, (time.monotonic() + seconds, entry))
            self._condition.notify()
        try:
            yield
        finally:
            with self._condition:
                del self._open[entry]

    def _watch(self) -> None:
        with self._condition:
            while True:
                while self._pending and self._pending[0][1] not in self._open:
                    heapq.heappop(self._pending)
                if not self._pending:
                    self._condition.wait()
                    continue
                deadline, entry = self._pending[0]
                now = time.monotonic()
                if now < deadline:
                    self._condition.wait(deadline - now)
                    continue
                heapq.heappop(self._pending)
                self._open[entry].cancel()

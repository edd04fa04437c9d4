"""Loaded policies shared by the server's sessions: one per (resolved checkpoint, device), a bounded number.

Keys are the resolved checkpoint directory and the validated device (`checkpoint_access`), so
spellings of one path share one load. At most `capacity` are kept, the least recently asked for
dropped first (a session still using a dropped one keeps it until the session ends). A load runs
under its own entry's lock only: other clients' RPCs, and loads of other checkpoints, go on
meanwhile, and concurrent requests for one checkpoint wait for its single load.
"""

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

logger = logging.getLogger(__name__)


@dataclass
class LoadedPolicy:
    """A policy loaded once and shared by the sessions that asked for its checkpoint and device;
    `lock` serialises its inference."""

    policy: object
    lock: threading.Lock = field(default_factory=threading.Lock)


class _Entry:
    def __init__(self):
        self.lock = threading.Lock()
        self.loaded: LoadedPolicy | None = None


class PolicyCache:
    """`get(checkpoint, device)`: the shared `LoadedPolicy`, loaded with `load(checkpoint, device)` on first use."""

    def __init__(self, capacity: int, load: Callable[[Path, str], object]):
        self.capacity = capacity
        self._load = load
        self._entries: OrderedDict[tuple[Path, str], _Entry] = OrderedDict()
        self._lock = threading.Lock()  # guards `_entries` only; never held while loading

    def get(self, checkpoint: Path, device: str) -> LoadedPolicy:
        key = (checkpoint, device)
        with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                entry = self._entries[key] = _Entry()
                while len(self._entries) > self.capacity:
                    dropped, _ = self._entries.popitem(last=False)
                    logger.info("policy cache: dropped %s on %s", *dropped)
            self._entries.move_to_end(key)
        with entry.lock:
            if entry.loaded is None:
                try:
                    logger.info("policy cache: loading %s on %s", checkpoint, device)
                    entry.loaded = LoadedPolicy(self._load(checkpoint, device))
                except BaseException:
                    with self._lock:
                        if self._entries.get(key) is entry:
                            del self._entries[key]
                    raise
            return entry.loaded

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

"""What one client may make `kanweflow-policy-server` hold or wait for: `--decode.*` and `--limits.*` flags.

`DecodeLimits` bounds what one message may build (`restricted_pickle.loads`); `ServerLimits` bounds
streams, sessions and loaded policies. The defaults fit LeRobot's `robot_client` with a few
full-resolution cameras.
"""

from dataclasses import dataclass, field

MIB = 1 << 20


@dataclass
class DecodeLimits:
    """Bounds on the objects one message may build, checked before each object is built."""

    max_depth: int = field(default=16, metadata={"help": "Containers nested in containers, at most"})
    max_entries_per_container: int = field(
        default=1024,
        metadata={"help": "Entries of one dict or set (colliding keys cost quadratic time in one)"},
    )
    max_entries: int = field(default=16384, metadata={"help": "Dict and set insertions in one message"})
    allocation_ratio: float = field(
        default=4.0, metadata={"help": "Bytes the message's objects may take per byte of the message..."}
    )
    min_allocation_bytes: int = field(
        default=1 * MIB, metadata={"help": "...or this many, whichever is more,"}
    )
    max_allocation_bytes: int = field(default=256 * MIB, metadata={"help": "...and never more than this"})
    max_cpu_s: float = field(
        default=0.25,
        metadata={"help": "CPU seconds decoding one message may take (LeRobot's messages take milliseconds)"},
    )

    def __post_init__(self):
        for name in (
            "max_depth",
            "max_entries_per_container",
            "max_entries",
            "min_allocation_bytes",
            "max_allocation_bytes",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"decode.{name} must be at least 1, got {getattr(self, name)}")
        for name in ("allocation_ratio", "max_cpu_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"decode.{name} must be positive, got {getattr(self, name)}")

    def allocation_budget(self, message_bytes: int) -> int:
        """Bytes the objects decoded from a message of `message_bytes` may take."""
        return min(
            max(self.min_allocation_bytes, int(self.allocation_ratio * message_bytes)),
            self.max_allocation_bytes,
        )


@dataclass
class ServerLimits:
    """Bounds on what clients may hold on the server: streams, RPCs in flight, sessions, loaded policies."""

    max_message_bytes: int = field(
        default=64 * MIB, metadata={"help": "Bytes one SendObservations stream may carry"}
    )
    stream_timeout_s: float = field(
        default=10.0,
        metadata={"help": "Seconds one SendObservations stream may stay open; then it is cancelled"},
    )
    max_concurrent_rpcs: int = field(
        default=32,
        metadata={"help": "RPCs in flight at once, each with its own worker thread; more are refused"},
    )
    max_rpcs_per_host: int = field(
        default=8,
        metadata={"help": "SendPolicyInstructions, SendObservations and GetActions in flight from one host"},
    )
    max_sessions: int = field(default=16, metadata={"help": "Client sessions kept at once"})
    max_sessions_per_host: int = field(
        default=8, metadata={"help": "Client sessions of one host kept at once"}
    )
    session_idle_s: float = field(
        default=10.0,
        metadata={
            "help": "A session with no RPC in flight for this long may make room for a new client's Ready"
        },
    )
    max_cached_policies: int = field(
        default=2, metadata={"help": "Loaded (checkpoint, device) pairs kept at once"}
    )

    def __post_init__(self):
        for name in (
            "max_message_bytes",
            "max_concurrent_rpcs",
            "max_rpcs_per_host",
            "max_sessions",
            "max_sessions_per_host",
            "max_cached_policies",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"limits.{name} must be at least 1, got {getattr(self, name)}")
        for name in ("stream_timeout_s", "session_idle_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"limits.{name} must be positive, got {getattr(self, name)}")

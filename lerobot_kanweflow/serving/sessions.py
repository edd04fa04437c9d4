"""Client sessions by gRPC peer, under limits an anonymous `Ready` caller cannot use against other clients.

LeRobot's protocol has no identity but the connection: a client calls `Ready` once, then sends its
policy instructions, observations and `GetActions` calls on the same channel (one gRPC peer, "ipv4:
host:port"). A host is the peer's normalised address (`peer_host`): an IPv4-mapped IPv6 address is
its IPv4 address, and every loopback address (127.0.0.0/8, ::1: a server bound to `localhost`
listens on both) is one host, this machine. The registry keeps one session per peer, at most
`max_sessions_per_host` per host and `max_sessions` in all. A `Ready` beyond a limit makes room only
by ending a session that is idle: no RPC in flight and none for `session_idle_s` (LeRobot's
`robot_client` always has a `GetActions` in flight or just finished, so a working client is never
idle); with none idle the `Ready` is refused.
A peer's own `Ready` replaces its session. `admit()` admits an RPC only while its host has fewer than
`max_rpcs_per_host` in flight, so held-open streams from one host cannot take every worker thread.
"""

import ipaddress
import threading
import time
import urllib.parse
from collections.abc import Callable

from lerobot_kanweflow.serving.limits import ServerLimits


class SessionsExhausted(RuntimeError):
    """A `Ready` or RPC refused because its host or the server is at a limit; the text says which."""


LOOPBACK_HOST = "loopback"


def peer_host(peer: str) -> str:
    """The host of a gRPC peer, normalised: "ipv4:10.0.0.1:5000" -> "10.0.0.1", "ipv6:[::ffff:10.0.0.1]:5"
    -> "10.0.0.1", "ipv6:[2001:DB8::1]:5" -> "2001:db8::1", any loopback address -> "loopback";
    "unix:..." and other forms stay whole."""
    if not peer.startswith(("ipv4:", "ipv6:")):
        return peer
    host = urllib.parse.unquote(peer[5:].rsplit(":", 1)[0]).removeprefix("[").removesuffix("]")
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return peer.rsplit(":", 1)[0]
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return LOOPBACK_HOST if address.is_loopback else str(address)


class _Slot:
    def __init__(self, session, now: float):
        self.session = session
        self.in_flight = 0
        self.last_active = now


class SessionRegistry:
    """Sessions made by `make_session()` on `open(peer)`, used through `admit(peer)`; `stop()` is called on a
    session when it is replaced or ended."""

    def __init__(
        self,
        limits: ServerLimits,
        make_session: Callable[[], object],
        clock: Callable[[], float] = time.monotonic,
    ):
        self.limits = limits
        self._make_session = make_session
        self._clock = clock
        self._slots: dict[str, _Slot] = {}
        self._rpcs_by_host: dict[str, int] = {}
        self._lock = threading.Lock()

    def open(self, peer: str):
        """A fresh session for `peer` (its previous one, if any, stopped); raises `SessionsExhausted`."""
        host = peer_host(peer)
        ended = []
        with self._lock:
            now = self._clock()
            previous = self._slots.pop(peer, None)
            if previous is not None:
                ended.append(previous)
            same_host = [p for p in self._slots if peer_host(p) == host]
            if len(same_host) >= self.limits.max_sessions_per_host:
                ended.append(self._end_idle(same_host, now, f"host {host} has {len(same_host)} sessions"))
            if len(self._slots) >= self.limits.max_sessions:
                ended.append(
                    self._end_idle(list(self._slots), now, f"the server has {len(self._slots)} sessions")
                )
            session = self._make_session()
            self._slots[peer] = _Slot(session, now)
        for slot in ended:
            slot.session.stop()
        return session

    def _end_idle(self, peers: list[str], now: float, why: str) -> "_Slot":
        idle = [
            p
            for p in peers
            if self._slots[p].in_flight == 0
            and now - self._slots[p].last_active >= self.limits.session_idle_s
        ]
        if not idle:
            raise SessionsExhausted(
                f"{why} and none has been idle for {self.limits.session_idle_s} s "
                "(--limits.max_sessions_per_host, --limits.max_sessions, --limits.session_idle_s)"
            )
        return self._slots.pop(min(idle, key=lambda p: self._slots[p].last_active))

    def admit(self, peer: str) -> "Admission":
        """Admit one RPC of `peer`: `with registry.admit(peer) as session` (None before the peer's `Ready`).

        Raises `SessionsExhausted` when the peer's host has `max_rpcs_per_host` RPCs in flight.
        """
        host = peer_host(peer)
        with self._lock:
            if self._rpcs_by_host.get(host, 0) >= self.limits.max_rpcs_per_host:
                raise SessionsExhausted(
                    f"host {host} has {self.limits.max_rpcs_per_host} RPCs in flight (--limits.max_rpcs_per_host)"
                )
            self._rpcs_by_host[host] = self._rpcs_by_host.get(host, 0) + 1
            slot = self._slots.get(peer)
            if slot is not None:
                slot.in_flight += 1
                slot.last_active = self._clock()
        return Admission(self, host, slot)

    def _release(self, host: str, slot: "_Slot | None") -> None:
        with self._lock:
            self._rpcs_by_host[host] -= 1
            if not self._rpcs_by_host[host]:
                del self._rpcs_by_host[host]
            if slot is not None:
                slot.in_flight -= 1
                slot.last_active = self._clock()

    def __len__(self) -> int:
        with self._lock:
            return len(self._slots)


class Admission:
    """One admitted RPC: its session while it runs (`with`), released on exit."""

    def __init__(self, registry: SessionRegistry, host: str, slot: _Slot | None):
        self._registry, self._host, self._slot = registry, host, slot

    def __enter__(self):
        return None if self._slot is None else self._slot.session

    def __exit__(self, *exc_info) -> None:
        self._registry._release(self._host, self._slot)

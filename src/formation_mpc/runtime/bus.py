"""A small publish/subscribe bus: an in-process implementation and one over Eclipse Zenoh.

Keys: :mod:`formation_mpc.runtime.topics` (re-exported here), every one scoped by the run
(``formation/<run>/...``: one ``run --distributed`` does not hear another's).

Subscriber callbacks run on the middleware's threads and only append the raw payload and its
receive time to a bounded :class:`Inbox` (the GIL stays free for the control loop); decoding,
filtering and every computation happen in the caller's loop, which drains the inbox.

:class:`ZenohBus` opens a Zenoh session in peer mode with loopback-only TCP endpoints
(``tcp/127.0.0.1:<port>``), multicast scouting off (gossip over the configured unicast links
stays on, so peers that only share the coordinator find each other), and a 1 s lease: a
crashed process' liveliness token disappears within about a second. Use it as a context
manager so the session is always closed.
"""

from __future__ import annotations

import random
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Protocol

from formation_mpc.errors import InputError
from formation_mpc.runtime.topics import (  # re-exported: the bus's keys
    DEFAULT_RUN,
    PLANT,
    alive_key,
    alive_prefix,
    check_run,
    key_matches,
    params_key,
    pose_key,
    schedule_key,
    schedule_keys,
    state_key,
    state_keys,
)
from formation_mpc.runtime.zenoh_config import ZenohSettings, parse_peer

__all__ = [
    "DEFAULT_RUN",
    "PLANT",
    "Bus",
    "InProcessBus",
    "Inbox",
    "LiveSet",
    "LocalHub",
    "Received",
    "ZenohBus",
    "ZenohSettings",
    "alive_key",
    "alive_prefix",
    "check_run",
    "key_matches",
    "params_key",
    "parse_peer",
    "pose_key",
    "schedule_key",
    "schedule_keys",
    "state_key",
    "state_keys",
    "wait_for",
]

@dataclass(frozen=True)
class Received:
    """A payload as the callback stored it: key, bytes, receive time (wall clock), and — when
    the inbox has a gate — the authenticated sender and the decoded message."""

    key: str
    payload: bytes
    time: float
    sender: str = ""
    message: Any = None


Gate = Callable[[str, bytes], "tuple[str, Any] | str"]


class Inbox:
    """Bounded, thread-safe store of received payloads, **one queue per sender**.

    ``gate(key, payload)`` (optional) runs in the callback before anything is queued and returns
    ``(sender, message)`` or a rejection reason, counted in :attr:`rejected`: an unauthenticated
    or malformed payload never enters a queue. Each sender's queue holds ``capacity`` entries
    (oldest dropped), so a flood from one sender cannot push out another's messages. Without a
    gate the sender is the key. ``loss`` (probability, application-level loss injection) drops
    accepted payloads at random, counted as ``rejected["injected-loss"]``.

    :meth:`supersede` (optional): when a full queue takes a new entry, it drops the oldest one
    that a newer queued entry (or the new one) of the same group replaces for the consumer, and
    counts it in :attr:`superseded`; only a queue without such an entry drops its oldest,
    counted as ``rejected["overflow"]`` (a genuine loss).
    """

    def __init__(
        self,
        capacity: int = 64,
        clock: Callable[[], float] = time.time,
        gate: Gate | None = None,
        loss: float = 0.0,
        seed: int | None = None,
    ) -> None:
        if not isinstance(capacity, int) or capacity < 1:
            raise InputError("capacity", f"must be a positive integer, got {capacity!r}")
        if not 0.0 <= loss < 1.0:
            raise InputError("loss", f"must be in [0, 1), got {loss!r}")
        self.capacity = capacity
        self._queues: dict[str, deque[Received]] = {}
        self._lock = threading.Lock()
        self._clock = clock
        self._gate = gate
        self._loss = loss
        self._rng = random.Random(seed)
        self.received = 0
        self.rejected: dict[str, int] = {}
        self.superseded = 0
        self._group: Callable[[Any], Any] | None = None
        self._on_superseded: Callable[[Any], object] | None = None
        self._event = threading.Event()

    def supersede(
        self, group: Callable[[Any], Any], on_superseded: Callable[[Any], object] | None = None
    ) -> None:
        """On overflow drop a superseded entry first: an older message whose ``group(message)``
        equals a newer one's (the consumer keeps only the newest of a group);
        ``on_superseded(message)`` is called (under the inbox's lock) for each one dropped."""
        self._group, self._on_superseded = group, on_superseded

    def _superseded_index(self, q: deque[Received], item: Received) -> int | None:
        """The oldest entry of ``q`` that a newer one (or ``item``) of its group replaces."""
        if self._group is None:
            return None
        seen = {self._group(item.message)}
        found = None
        for i in range(len(q) - 1, -1, -1):
            g = self._group(q[i].message)
            if g in seen:
                found = i
            seen.add(g)
        return found

    def _reject(self, reason: str) -> None:
        with self._lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def put(self, key: str, payload: bytes) -> None:
        """Check (gate) and store one payload (called from the middleware's callback)."""
        now = self._clock()
        sender, message = key, None
        if self._gate is not None:
            verdict = self._gate(key, payload)
            if isinstance(verdict, str):
                self._reject(verdict)
                return
            sender, message = verdict
        if self._loss > 0.0 and self._rng.random() < self._loss:
            self._reject("injected-loss")
            return
        item = Received(key, payload, now, sender, message)
        with self._lock:
            q = self._queues.get(sender)
            if q is None:
                q = self._queues[sender] = deque(maxlen=self.capacity)
            if len(q) == self.capacity:
                old = self._superseded_index(q, item)
                if old is None:
                    self.rejected["overflow"] = self.rejected.get("overflow", 0) + 1
                else:
                    gone = q[old]
                    del q[old]
                    self.superseded += 1
                    if self._on_superseded is not None:
                        self._on_superseded(gone.message)
            q.append(item)
            self.received += 1
        self._event.set()

    def drain(self) -> list[Received]:
        """Take every stored payload, oldest first (at most ``capacity`` per sender)."""
        with self._lock:
            items = [r for q in self._queues.values() for r in q]
            for q in self._queues.values():
                q.clear()
            self._event.clear()
        items.sort(key=lambda r: r.time)
        return items

    def wait(self, timeout: float) -> bool:
        """Block until something is stored or ``timeout`` seconds pass."""
        return self._event.wait(timeout)


class LiveSet:
    """The set of liveliness keys currently alive under an expression, with a change log."""

    def __init__(self, clock: Callable[[], float] = time.time) -> None:
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self._clock = clock
        self.log: list[tuple[float, str, bool]] = []

    def update(self, key: str, alive: bool) -> None:
        """Record a token appearing (``alive``) or disappearing (callback-side: cheap)."""
        with self._lock:
            if alive:
                self._alive.add(key)
            else:
                self._alive.discard(key)
            self.log.append((self._clock(), key, alive))

    def alive(self) -> frozenset[str]:
        """Keys alive now."""
        with self._lock:
            return frozenset(self._alive)


class Bus(Protocol):
    """What the runtime needs from a middleware."""

    def publish(self, key: str, payload: bytes) -> None:
        """Send ``payload`` on ``key``."""

    def subscribe(
        self, key_expr: str, capacity: int = 64, gate: Gate | None = None, loss: float = 0.0
    ) -> Inbox:
        """An inbox that receives every payload published on keys matching ``key_expr``."""

    def declare_alive(self, role: str, ident: str, *, run: str = DEFAULT_RUN) -> None:
        """Hold the liveliness token ``formation/<run>/alive/<role>/<id>`` until :meth:`close`."""

    def watch_alive(self, key_expr: str) -> LiveSet:
        """Track the liveliness tokens matching ``key_expr``."""

    def close(self) -> None:
        """Release every resource (tokens disappear)."""


class _BusBase:
    def __enter__(self) -> Any:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class LocalHub:
    """In-process message switch shared by several :class:`InProcessBus` endpoints.

    Delivery is synchronous (``publish`` appends to the matching inboxes before it returns), so
    a simulation driven by a fake clock is deterministic.
    """

    def __init__(self, clock: Callable[[], float] = time.time) -> None:
        self.clock = clock
        self._lock = threading.Lock()
        self._subs: list[tuple[str, Inbox, InProcessBus]] = []
        self._tokens: dict[str, InProcessBus] = {}
        self._watchers: list[tuple[str, LiveSet, InProcessBus]] = []
        self._routes: dict[str, list[Inbox]] = {}  # key -> matching inboxes (reset on change)

    def connect(self) -> InProcessBus:
        """A new endpoint on this hub."""
        return InProcessBus(self)

    def _publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            targets = self._routes.get(key)
            if targets is None:
                targets = [inbox for expr, inbox, _ in self._subs if key_matches(expr, key)]
                self._routes[key] = targets
        for inbox in targets:
            inbox.put(key, payload)

    def _subscribe(self, expr: str, inbox: Inbox, owner: InProcessBus) -> None:
        with self._lock:
            self._subs.append((expr, inbox, owner))
            self._routes = {}

    def _token(self, key: str, owner: InProcessBus, alive: bool) -> None:
        with self._lock:
            if alive:
                self._tokens[key] = owner
            else:
                self._tokens.pop(key, None)
            watchers = [ls for expr, ls, _ in self._watchers if key_matches(expr, key)]
        for ls in watchers:
            ls.update(key, alive)

    def _watch(self, expr: str, live: LiveSet, owner: InProcessBus) -> None:
        with self._lock:
            self._watchers.append((expr, live, owner))
            present = [k for k in self._tokens if key_matches(expr, k)]
        for k in present:
            live.update(k, True)

    def _detach(self, owner: InProcessBus) -> None:
        with self._lock:
            self._subs = [s for s in self._subs if s[2] is not owner]
            self._routes = {}
            self._watchers = [w for w in self._watchers if w[2] is not owner]
            gone = [k for k, o in self._tokens.items() if o is owner]
        for k in gone:
            self._token(k, owner, False)


class InProcessBus(_BusBase):
    """A :class:`Bus` endpoint on a :class:`LocalHub` (threads or a single deterministic loop)."""

    def __init__(self, hub: LocalHub) -> None:
        self.hub = hub
        self.closed = False

    def publish(self, key: str, payload: bytes) -> None:
        """Deliver to every matching inbox on the hub."""
        if self.closed:
            raise InputError("bus", "publish on a closed bus")
        self.hub._publish(key, bytes(payload))

    def subscribe(
        self, key_expr: str, capacity: int = 64, gate: Gate | None = None, loss: float = 0.0
    ) -> Inbox:
        """An inbox for ``key_expr`` (``gate``, ``loss``: see :class:`Inbox`)."""
        inbox = Inbox(capacity, self.hub.clock, gate, loss)
        self.hub._subscribe(key_expr, inbox, self)
        return inbox

    def declare_alive(self, role: str, ident: str, *, run: str = DEFAULT_RUN) -> None:
        """Hold ``formation/<run>/alive/<role>/<id>``."""
        self.hub._token(alive_key(run, role, ident), self, True)

    def watch_alive(self, key_expr: str) -> LiveSet:
        """Track tokens matching ``key_expr``."""
        live = LiveSet(self.hub.clock)
        self.hub._watch(key_expr, live, self)
        return live

    def close(self) -> None:
        """Detach from the hub; this endpoint's tokens disappear."""
        if not self.closed:
            self.closed = True
            self.hub._detach(self)


class ZenohBus(_BusBase):
    """A :class:`Bus` over an Eclipse Zenoh session (peer mode, loopback, 1 s lease)."""

    def __init__(self, settings: ZenohSettings, clock: Callable[[], float] = time.time) -> None:
        import zenoh

        self.settings = settings
        self._clock = clock
        config = zenoh.Config()
        for key, value in settings.config_entries().items():
            config.insert_json5(key, value)
        self._session: Any = zenoh.open(config)
        self._publishers: dict[str, Any] = {}
        self._entities: list[Any] = []
        self.closed = False

    @property
    def session(self) -> Any:
        """The underlying ``zenoh.Session``."""
        return self._session

    def publish(self, key: str, payload: bytes) -> None:
        """Put ``payload`` on ``key`` (one declared publisher per key)."""
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._session.declare_publisher(key)
            self._publishers[key] = pub
        pub.put(bytes(payload))

    def subscribe(
        self, key_expr: str, capacity: int = 64, gate: Gate | None = None, loss: float = 0.0
    ) -> Inbox:
        """An inbox filled by a callback that only checks (``gate``) and stores the payload."""
        inbox = Inbox(capacity, self._clock, gate, loss)

        def store(sample: Any) -> None:
            inbox.put(str(sample.key_expr), sample.payload.to_bytes())

        self._entities.append(self._session.declare_subscriber(key_expr, store))
        return inbox

    def declare_alive(self, role: str, ident: str, *, run: str = DEFAULT_RUN) -> None:
        """Hold the liveliness token ``formation/<run>/alive/<role>/<id>``."""
        token = self._session.liveliness().declare_token(alive_key(run, role, ident))
        self._entities.append(token)

    def watch_alive(self, key_expr: str) -> LiveSet:
        """Track liveliness tokens (with history: tokens already alive are reported)."""
        import zenoh

        live = LiveSet(self._clock)

        def note(sample: Any) -> None:
            live.update(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        sub = self._session.liveliness().declare_subscriber(key_expr, note, history=True)
        self._entities.append(sub)
        return live

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        if self.closed:
            return
        self.closed = True
        for ent in (*self._entities, *self._publishers.values()):
            try:
                ent.undeclare()
            except Exception:  # closing the session below releases it anyway
                continue
        self._session.close()


def wait_for(predicate: Callable[[], bool], timeout: float, poll: float = 0.01) -> bool:
    """Poll ``predicate`` until it holds or ``timeout`` seconds pass (tests, start-up)."""
    end = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(poll)

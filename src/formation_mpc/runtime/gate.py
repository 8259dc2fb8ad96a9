"""What a subscriber callback checks before a payload is queued (docs/security.md).

:class:`Gate` runs on the middleware's thread, does a bounded amount of work per payload
(a size check, at most one HMAC, one decode) and returns ``(sender, message)`` or the reason of
the rejection, which the :class:`~formation_mpc.runtime.bus.Inbox` counts. Order, cheapest
first: size; the key's run (``formation/<run>/...``: a key of another run is ``wrong-run``);
the sender the key expression allows (``formation/<run>/params``: the coordinator only;
``formation/<run>/vehicle/<id>/state`` and ``.../schedule``: vehicle ``<id>`` only, and only an
``<id>`` of the fleet, else ``unknown-sender``; ``formation/<run>/plant/<id>/pose``: the plant
only); the message's own HMAC tag for this receiver (with keys); the frame's CRC and fields; a
state, schedule or pose message's vehicle column against the key's (``wrong-vehicle``), a
parameter message's target against the fleet (``wrong-target``); with keys, a newer
``(epoch, seq)`` than the sender's last queued one (``replay``: a replayed authentic message
would otherwise fill that sender's queue) that is also plausible on the local clock — an epoch
not from the future, a sequence number not ahead of what the sender can have sent
(:func:`~formation_mpc.onboard.filter.epoch_from_future`,
:func:`~formation_mpc.onboard.filter.seq_jumps`, the parameter filter's bounds) — so that one
implausible authentic message (a sender's clock jump, a key holder's stray packet) cannot
become the newest and shut out every later genuine one; it is rejected and not recorded
(without keys, as the C vehicle module's gate, the loops judge sequence numbers: the parameter
filter, the plant's :func:`~formation_mpc.runtime.schedule.judge_schedule`). Every id and column
a loop takes from a queued message has passed here. Freshness is judged again later, in the
loop, by the filters. (Zenoh delivers one publisher's messages in order.)
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import Any

from formation_mpc.errors import InputError
from formation_mpc.onboard.auth import AuthError, KeyRing
from formation_mpc.onboard.filter import FilterSettings, epoch_from_future, seq_jumps
from formation_mpc.onboard.messages import (
    PARAMETER_SIZE,
    STATE_SIZE,
    decode_parameters,
    decode_state,
)
from formation_mpc.runtime.schedule import SCHEDULE_SIZE, decode_schedule
from formation_mpc.runtime.topics import DEFAULT_RUN, PLANT, ROOT, check_run

__all__ = ["COORDINATOR", "KINDS", "Gate", "key_kind", "parse_key", "sender_of"]

COORDINATOR = "coordinator"
MAX_PAYLOAD = 4096


KINDS = {  # gate kind -> frame size, decoder
    "params": (PARAMETER_SIZE, decode_parameters),
    "state": (STATE_SIZE, decode_state),
    "schedule": (SCHEDULE_SIZE, decode_schedule),
    "pose": (STATE_SIZE, decode_state),  # the plant's measurement: a state frame
}


def parse_key(key: str) -> tuple[str, str, str] | None:
    """``(run, kind, the only identity allowed to publish on key)``; ``None``: not a fleet key.

    The layout: ``formation/<run>/params``, ``formation/<run>/vehicle/<id>/state``,
    ``formation/<run>/vehicle/<id>/schedule``, ``formation/<run>/plant/<id>/pose``.
    """
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        return None
    run = parts[1]
    try:
        check_run(run)
    except InputError:
        return None
    rest = parts[2:]
    if rest == ["params"]:
        return run, "params", COORDINATOR
    if len(rest) == 3 and rest[0] == "vehicle" and rest[2] in ("state", "schedule") and rest[1]:
        return run, rest[2], rest[1]
    if len(rest) == 3 and rest[0] == "plant" and rest[2] == "pose" and rest[1]:
        return run, "pose", PLANT
    return None


def key_kind(key: str, run: str | None = None) -> tuple[str, str] | None:
    """``(kind, the only identity allowed to publish on key)``; ``None``: not a fleet key (or,
    with ``run``, a key of another run)."""
    parsed = parse_key(key)
    if parsed is None or (run is not None and parsed[0] != run):
        return None
    return parsed[1], parsed[2]


def sender_of(key: str, run: str | None = None) -> str | None:
    """The only identity allowed to publish on ``key`` (``None``: not a fleet key of ``run``)."""
    kk = key_kind(key, run)
    return None if kk is None else kk[1]


class Gate:
    """The pre-queue check of one inbox: one kind of message.

    ``kind``: ``"params"``, ``"state"``, ``"schedule"`` (to the plant) or ``"pose"`` (from the
    plant). ``keys``: this process's :class:`~formation_mpc.onboard.auth.KeyRing` (``None``: no
    authentication, loopback only). ``columns``: sender id → column, to bind a message's
    ``vehicle`` field to the key it came on (a pose gate: ``{"plant": own column}``); required
    for every kind but ``"params"``: a sender not in it is ``unknown-sender``. ``fleet``: the
    number of vehicles (a parameter message's ``target`` must be below it; ``None``: unknown).
    ``run``: the run whose keys this gate takes (another run's: ``wrong-run``).
    ``bounds``: the epoch and sequence bounds (``max_age``, ``max_seq_rate``, ``seq_slack``;
    default :class:`~formation_mpc.onboard.filter.FilterSettings`), judged on ``clock`` (the
    process's wall clock, seconds since the Unix epoch).
    """

    def __init__(
        self,
        kind: str,
        keys: KeyRing | None = None,
        columns: Mapping[str, int] | None = None,
        *,
        run: str = DEFAULT_RUN,
        fleet: int | None = None,
        bounds: FilterSettings | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if kind not in KINDS:
            raise InputError("kind", f"must be one of {sorted(KINDS)}, got {kind!r}")
        if kind != "params" and not columns:
            raise InputError("columns", f"a {kind} gate needs the senders' columns")
        if fleet is not None and (
            isinstance(fleet, bool) or not isinstance(fleet, int) or fleet < 1
        ):
            raise InputError("fleet", f"must be a positive integer, got {fleet!r}")
        self.kind = kind
        self.run = check_run(run)
        self.keys = keys
        self.fleet = fleet
        self.columns = dict(columns or {})
        self.frame_size, self._decode = KINDS[kind]
        self.bounds = bounds or FilterSettings()
        self.clock = clock
        self._newest: dict[str, tuple[int, int]] = {}
        self._newest_time: dict[str, float] = {}

    def __call__(self, key: str, payload: bytes) -> tuple[str, Any] | str:
        """``(sender, decoded message)`` or the reason of the rejection."""
        if len(payload) > MAX_PAYLOAD:
            return "oversize"
        parsed = parse_key(key)
        if parsed is None or parsed[1] != self.kind:
            return "wrong-key"
        if parsed[0] != self.run:
            return "wrong-run"
        sender = parsed[2]
        if self.kind != "params" and sender not in self.columns:
            return "unknown-sender"
        frame = payload
        if self.keys is not None:
            try:
                frame, sender = self.keys.open(payload, self.frame_size, sender)
            except AuthError as exc:
                return exc.reason
        try:
            msg: Any = self._decode(frame)
        except InputError as exc:
            return f"malformed:{exc.field}"
        if self.kind != "params":
            if msg.vehicle != self.columns.get(sender):
                return "wrong-vehicle"
        elif self.fleet is not None and msg.target >= self.fleet:
            return "wrong-target"
        if self.keys is not None:  # authentic: a replay cannot fill the sender's queue
            key_ = (msg.epoch, msg.seq)
            newest = self._newest.get(sender)
            if newest is not None and key_ <= newest:
                return "replay"
            now = self.clock()
            if epoch_from_future(msg.epoch, now, self.bounds.max_age):
                return "epoch-future"
            since = self._newest_time.get(sender, -math.inf)
            if seq_jumps(msg.epoch, msg.seq, newest, since, now, self.bounds):
                return "seq-jump"
            self._newest[sender] = key_
            self._newest_time[sender] = now
        return sender, msg

"""The vehicle's parameter filter (DESIGN.md, "Communication"): epochs, ages, hold, safe mode.

A vehicle accepts only newer ``(epoch, seq)`` under an age limit, keeps the last matrix for a
bounded hold time, then falls back to the safe mode (stand still). No single message can poison
the state (docs/security.md): an epoch is a start time in ms and may not lie in the future, a
sequence number may not run ahead of what the coordinator can have sent since the last accepted
one (``max_seq_rate`` per second plus ``seq_slack``), and the sample time must lie within
``[send_time − max_sample_lag, send_time + max_age]`` — so the periods a vehicle propagates
are bounded by ``(max_sample_lag + hold_time) / δ + 2`` whatever a message says. Vehicle-state
messages pass :func:`judge_state` (not from the future beyond ``max_age``, not older than the
timeout, newer than the last).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from formation_mpc.errors import InputError
from formation_mpc.onboard.messages import ParameterMessage


@dataclass(frozen=True)
class FilterSettings:
    """Acceptance rules of :class:`ParameterFilter`.

    ``max_age``: a message whose ``send_time`` is older than this (receiver's clock) is rejected,
    and so is one from more than ``max_age`` in the future (clock skew). ``hold_time``: the last
    accepted matrix stays in force this long after its ``send_time``; then the vehicle falls
    back to its safe mode (stop). Clocks are the wall clocks of the two hosts: across machines
    they must be synchronised (NTP/PTP) to well under ``max_age``. Defaults: the hold covers one
    or two lost messages at ``δ = π/24``; a held matrix keeps giving its corner on a half-space
    (``realise_matrix``), so a long hold lets a vehicle drive on past its goal (docs/runtime.md).
    """

    max_age: float = 0.25
    hold_time: float = 0.3
    max_sample_lag: float = 1.0
    max_seq_rate: float = 2000.0
    seq_slack: int = 1000

    def __post_init__(self) -> None:
        for name in ("max_age", "hold_time", "max_sample_lag", "max_seq_rate"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise InputError(name, f"must be a positive finite number, got {v!r}")
        if isinstance(self.seq_slack, bool) or not isinstance(self.seq_slack, int):
            raise InputError("seq_slack", f"must be an integer, got {self.seq_slack!r}")
        if self.seq_slack < 1:
            raise InputError("seq_slack", f"must be >= 1, got {self.seq_slack}")

    def max_periods(self, delta: float) -> int:
        """The most periods a vehicle ever propagates one accepted message by."""
        return math.ceil((self.max_sample_lag + self.hold_time) / delta) + 2


@dataclass(frozen=True)
class FilterOutput:
    """What a vehicle should act on now.

    ``message``: the parameter message in force (``None`` in safe mode); ``safe_mode``: no fresh
    command (none yet, the last one is older than the hold time); ``age``: seconds
    since the in-force (or last) message was sent (``inf`` if none).
    """

    message: ParameterMessage | None
    safe_mode: bool
    age: float
    reason: str


class ParameterFilter:
    """Accept only newer ``(epoch, seq)`` under an age limit; hold the last; then safe mode.

    A vehicle ``vehicle`` (its column; ``None`` for a listener that takes only broadcasts)
    accepts broadcasts (``target = -1``) and messages addressed to it. In force is the newest
    broadcast, unless the vehicle's own docking message belongs to the same period or a later
    one (``sample_time`` not older than the broadcast's), which then takes precedence.
    """

    def __init__(self, settings: FilterSettings | None = None, vehicle: int | None = None) -> None:
        self.settings = settings or FilterSettings()
        self.vehicle = vehicle
        self._last: tuple[int, int] | None = None
        self._last_time = -math.inf
        self._broadcast: ParameterMessage | None = None
        self._own: ParameterMessage | None = None
        self.accepted = 0
        self.rejected: dict[str, int] = {}

    @property
    def last_key(self) -> tuple[int, int] | None:
        """``(epoch, seq)`` of the newest accepted message."""
        return self._last

    def offer(self, message: ParameterMessage, now: float) -> str:
        """Offer a decoded message received at ``now``; returns ``"accepted"`` or the reason."""
        reason = self._judge(message, now)
        if reason == "accepted":
            self._last = (message.epoch, message.seq)
            self._last_time = now
            if message.target < 0:
                self._broadcast = message
            else:
                self._own = message
            self.accepted += 1
        else:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return reason

    def _judge(self, message: ParameterMessage, now: float) -> str:
        if message.target >= 0 and message.target != self.vehicle:
            return "other-target"
        age = now - message.send_time
        if age > self.settings.max_age:
            return "too-old"
        if age < -self.settings.max_age:
            return "from-future"
        lag = message.send_time - message.sample_time
        if lag > self.settings.max_sample_lag or lag < -self.settings.max_age:
            return "sample-time"
        if epoch_from_future(message.epoch, now, self.settings.max_age):
            return "epoch-future"
        if self._last is not None and (message.epoch, message.seq) <= self._last:
            return "not-newer"
        if seq_jumps(message.epoch, message.seq, self._last, self._last_time, now, self.settings):
            return "seq-jump"
        return "accepted"

    def current(self, now: float) -> FilterOutput:
        """The command in force at ``now`` (the last one held until ``hold_time``)."""
        msg = self._broadcast
        own = self._own
        if own is not None and (msg is None or own.sample_time >= msg.sample_time):
            msg = own
        if msg is None:
            return FilterOutput(None, True, math.inf, "no-parameters")
        age = now - msg.send_time
        if age > self.settings.hold_time:
            return FilterOutput(None, True, age, "hold-expired")
        return FilterOutput(msg, False, age, "ok")


def epoch_from_future(epoch: int, now: float, max_age: float) -> bool:
    """Whether an epoch (its sender's start, ms since the Unix epoch) lies more than ``max_age``
    ahead of the local clock ``now`` (s): no genuine sender can have started then."""
    return epoch > 1000.0 * (now + max_age)


def seq_jumps(
    epoch: int,
    seq: int,
    last: tuple[int, int] | None,
    last_time: float,
    now: float,
    settings: FilterSettings,
) -> bool:
    """Whether ``seq`` runs ahead of what its sender can have sent: ``max_seq_rate`` per second
    plus ``seq_slack`` since the last accepted ``(epoch, seq)`` (received at ``last_time``) of the
    same epoch, or since the epoch's start for a new epoch. The caller has checked that
    ``(epoch, seq)`` is newer than ``last``."""
    if last is not None and epoch == last[0]:
        ahead, since = seq - last[1], now - last_time
    else:
        ahead, since = seq, now - 1e-3 * epoch
    return bool(ahead > settings.seq_slack + settings.max_seq_rate * max(since, 0.0))


def judge_state(time: float, last_time: float, now: float, max_age: float, timeout: float) -> str:
    """A vehicle-state message's time against the local clock: ``"accepted"`` or the reason.

    Rejected: a time more than ``max_age`` ahead of ``now`` (clock skew bound), older than
    ``timeout``, or not newer than the last accepted one's.
    """
    if time > now + max_age:
        return "from-future"
    if now - time > timeout:
        return "too-old"
    if time <= last_time:
        return "not-newer"
    return "accepted"

"""Timed wheel schedules: what a vehicle process sends the plant stand-in (docs/runtime.md).

A vehicle switches its wheels at exact instants inside a tick (a period boundary, the entry stop
into Θ or the docking ball, the hold deadline). It therefore sends the plant, every tick, a short
**schedule**: the wheels from each switch time on, predicted from what it holds (the corner, its
entry stop, the held matrix's next corners, the formation wheels, the hold deadline), ending in
a stop at its horizon. The plant applies a schedule from its arrival on, every later switch at
its instant; when the schedule runs out the robot stands (a motor watchdog: a frozen or killed
vehicle process applies no command beyond its last schedule's horizon).

Schedule message (kind 3, 236 bytes; the header of :mod:`formation_mpc.onboard.messages`)::

    offset size   type      field
    0      32     header    magic b"FMPC", version 1, kind 3, flags, epoch, seq, send_time
    32     4      uint32    vehicle   column of the vehicle
    36     4      uint32    n         segments in use, 1..8
    40     192    8×3×f64   segments  (time, left wheel, right wheel); unused ones zero
    232    4      uint32    crc32     zlib.crc32 of bytes 0..231

Segment ``i`` holds from its time until the next one's; the last one's wheels are 0 (the stop at
the horizon). Flag 1 RELATIVE: the plant shifts every time by the schedule's lateness (its
arrival − its first switch), so each segment keeps its duration from the arrival on — a docking
follower's corner is held for its whole entry time from its receipt (a corner shorter than the
latency would otherwise never be applied); without it the times are absolute (the shared clock
of the reference's corners). Checked on decode (:class:`~formation_mpc.errors.InputError` naming
the field): times finite and strictly increasing, at most :data:`MAX_HORIZON` from the first to
the last, wheels finite and within the physical limit, the last segment a stop, zero padding.
The plant judges the times against its clock (:func:`judge_schedule`). Standard library + numpy
only.
"""

from __future__ import annotations

import itertools
import math
import struct
import zlib
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formation_mpc.errors import InputError
from formation_mpc.onboard.filter import FilterSettings, epoch_from_future, seq_jumps
from formation_mpc.onboard.messages import HEADER, MAGIC, VERSION

__all__ = [
    "KIND_SCHEDULE",
    "MAX_HORIZON",
    "MAX_SEGMENTS",
    "RELATIVE",
    "SCHEDULE_SIZE",
    "ScheduleMessage",
    "decode_schedule",
    "encode_schedule",
    "judge_schedule",
]

FloatArray = NDArray[np.float64]

KIND_SCHEDULE = 3
RELATIVE = 1  # flag: the times count from the arrival (see the module docstring)
MAX_SEGMENTS = 8
MAX_HORIZON = 1.0  # s from the first switch to the stop
_WHEEL_LIMIT = 1.0  # formation_mpc.vehicle.WHEEL_LIMIT (the commanded sum is saturated to it)
_BODY = struct.Struct(f"<II{3 * MAX_SEGMENTS}d")
_CRC = struct.Struct("<I")
SCHEDULE_SIZE = HEADER.size + _BODY.size + _CRC.size


@dataclass(frozen=True)
class ScheduleMessage:
    """Vehicle ``vehicle``'s wheels from ``times[i]`` on: ``wheels[i] = (left, right)``."""

    epoch: int
    seq: int
    send_time: float
    vehicle: int
    times: tuple[float, ...]
    wheels: tuple[tuple[float, float], ...]
    flags: int = 0

    def __post_init__(self) -> None:
        if self.flags not in (0, RELATIVE):
            raise InputError("schedule.flags", f"unknown bits {self.flags!r}")
        for name, bound in (("epoch", 2**64), ("seq", 2**64), ("vehicle", 2**32)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 0 <= v < bound:
                raise InputError(f"schedule.{name}", f"must be an integer in [0, {bound})")
        if not math.isfinite(self.send_time):
            raise InputError("schedule.send_time", "must be finite")
        n = len(self.times)
        if not 1 <= n <= MAX_SEGMENTS or len(self.wheels) != n:
            raise InputError("schedule.n", f"must be 1..{MAX_SEGMENTS} segments, got {n}")
        t = [float(v) for v in self.times]  # (plain Python: at most 8 segments, every tick)
        w = [float(v) for pair in self.wheels for v in pair]
        if len(w) != 2 * n:
            raise InputError("schedule.wheels", "must be (left, right) pairs")
        if not all(math.isfinite(v) for v in (*t, *w)):
            raise InputError("schedule.segments", "must be finite (NaN or inf found)")
        if any(b <= a for a, b in itertools.pairwise(t)):
            raise InputError("schedule.times", "must be strictly increasing")
        if t[-1] - t[0] > MAX_HORIZON:
            raise InputError("schedule.times", f"horizon beyond {MAX_HORIZON} s")
        if any(abs(v) > _WHEEL_LIMIT + 1e-12 for v in w):
            raise InputError("schedule.wheels", f"beyond the wheel limit {_WHEEL_LIMIT}")
        if w[-2] != 0.0 or w[-1] != 0.0:
            raise InputError("schedule.wheels", "the last segment must be a stop")

    @property
    def relative(self) -> bool:
        """The times count from the arrival (flag RELATIVE)."""
        return bool(self.flags & RELATIVE)

    def shifted(self, by: float) -> ScheduleMessage:
        """The same schedule ``by`` seconds later."""
        return ScheduleMessage(
            epoch=self.epoch, seq=self.seq, send_time=self.send_time, vehicle=self.vehicle,
            times=tuple(t + by for t in self.times), wheels=self.wheels, flags=self.flags,
        )  # fmt: skip

    @property
    def start(self) -> float:
        """The first switch time (the vehicle's clock when it sent the schedule)."""
        return float(self.times[0])

    @property
    def end(self) -> float:
        """The horizon: the robot stands from here on."""
        return float(self.times[-1])

    def wheels_at(self, t: float) -> FloatArray:
        """The wheels in force at ``t`` (0 before the first switch and after the horizon)."""
        i = int(np.searchsorted(np.asarray(self.times), t, side="right")) - 1
        return np.zeros(2) if i < 0 else np.asarray(self.wheels[i], dtype=float)

    def next_switch(self, t: float) -> float:
        """The first switch time after ``t`` (``inf``: none)."""
        for s in self.times:
            if s > t:
                return float(s)
        return math.inf


def encode_schedule(msg: ScheduleMessage) -> bytes:
    """The wire bytes of a schedule (validated on construction)."""
    n = len(msg.times)
    flat = [v for t, w in zip(msg.times, msg.wheels, strict=True) for v in (t, *w)]
    flat += [0.0] * (3 * (MAX_SEGMENTS - n))
    head = HEADER.pack(MAGIC, VERSION, KIND_SCHEDULE, msg.flags, msg.epoch, msg.seq, msg.send_time)
    body = head + _BODY.pack(msg.vehicle, n, *flat)
    return body + _CRC.pack(zlib.crc32(body))


def decode_schedule(data: bytes | bytearray | memoryview) -> ScheduleMessage:
    """Parse and check a schedule; bad input raises ``InputError`` naming the field."""
    raw = bytes(data)
    if len(raw) != SCHEDULE_SIZE:
        raise InputError("message.length", f"a schedule needs {SCHEDULE_SIZE} bytes")
    magic, version, kind, flags, epoch, seq, send_time = HEADER.unpack_from(raw)
    if magic != MAGIC or version != VERSION:
        raise InputError("message.magic", "not a formation-mpc version-1 message")
    if kind != KIND_SCHEDULE:
        raise InputError("message.kind", f"expected 3 (schedule), got {kind}")
    (crc,) = _CRC.unpack_from(raw, SCHEDULE_SIZE - _CRC.size)
    if crc != zlib.crc32(raw[: -_CRC.size]):
        raise InputError("message.crc", "checksum mismatch (corrupted message)")
    if flags & ~RELATIVE:
        raise InputError("schedule.flags", f"unknown bits {flags:#x}")
    values = _BODY.unpack_from(raw, HEADER.size)
    vehicle, n = values[0], values[1]
    if not 1 <= n <= MAX_SEGMENTS:
        raise InputError("schedule.n", f"must be 1..{MAX_SEGMENTS}, got {n}")
    seg = values[2:]
    if any(v != 0.0 for v in seg[3 * n :]):
        raise InputError("schedule.padding", "unused segments must be zero")
    return ScheduleMessage(
        epoch=epoch, seq=seq, send_time=send_time, vehicle=vehicle,
        times=tuple(seg[3 * i] for i in range(n)),
        wheels=tuple((seg[3 * i + 1], seg[3 * i + 2]) for i in range(n)), flags=flags,
    )  # fmt: skip


def judge_schedule(
    msg: ScheduleMessage,
    last: tuple[int, int] | None,
    now: float,
    max_age: float,
    *,
    last_time: float = -math.inf,
    bounds: FilterSettings | None = None,
) -> str:
    """A schedule against the plant's clock: ``"accepted"`` or the reason.

    Rejected: a first switch more than ``max_age`` ahead of ``now`` (``from-future``) or behind
    it (``too-old``); an epoch (the vehicle's start, ms) from the future; an ``(epoch, seq)``
    not newer than the last accepted one (``not-newer``; a restarted vehicle has a newer epoch);
    with ``bounds``, a seq further ahead of the last accepted one (received at ``last_time``)
    than the vehicle can have sent (``seq-jump``,
    :func:`~formation_mpc.onboard.filter.seq_jumps`): one stray schedule cannot become the
    newest and shut out the genuine ones.
    """
    if msg.start > now + max_age:
        return "from-future"
    if now - msg.start > max_age:
        return "too-old"
    if epoch_from_future(msg.epoch, now, max_age):
        return "epoch-from-future"
    if last is not None and (msg.epoch, msg.seq) <= last:
        return "not-newer"
    if bounds is not None and seq_jumps(msg.epoch, msg.seq, last, last_time, now, bounds):
        return "seq-jump"
    return "accepted"

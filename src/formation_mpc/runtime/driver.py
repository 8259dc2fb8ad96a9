"""A vehicle process's link to the plant stand-in (docs/runtime.md, "The plant stand-in").

On a robot, the driver replaces the vehicle's own plant (``VehicleNode._integrate``) and its
localisation (``_measure``). :class:`RemotePlant` is that driver for the plant process
(:mod:`formation_mpc.runtime.plant_node`):

- **out:** at a tick, a timed wheel schedule (:mod:`formation_mpc.runtime.schedule`) predicted
  from what the vehicle holds (:func:`build_schedule`): the corner until its entry stop, the held
  matrix's next corners from each period boundary on, the formation wheels, a stop at the hold
  deadline and at the horizon ``schedule_horizon`` (the robot's motor watchdog), sent only
  when the plant's wheels would differ from now on or less than half its horizon is left
  (:meth:`RemotePlant.offer`);
- **in:** the plant's measured pose of this vehicle (gated: the plant's identity and tag, this
  vehicle's column; judged against the local clock like a parent's state), waited for at most
  ``plant_wait`` at each tick, extrapolated to the vehicle's clock on the schedules it sent;
- **safe mode:** a vehicle whose last pose is older than ``pose_timeout`` stands (wheels 0) and
  publishes no state until poses come back (``lost_events``).

Numpy and the standard library only.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from formation_mpc.onboard.auth import KeyRing
from formation_mpc.onboard.controller import combine_wheels
from formation_mpc.onboard.filter import judge_state
from formation_mpc.runtime.bus import DEFAULT_RUN, PLANT, Bus, check_run, pose_key, schedule_key
from formation_mpc.runtime.gate import Gate
from formation_mpc.runtime.schedule import (
    MAX_SEGMENTS,
    RELATIVE,
    ScheduleMessage,
    encode_schedule,
)
from formation_mpc.runtime.settings import RuntimeSettings
from formation_mpc.runtime.tally import SeqTally
from formation_mpc.trajectory.feedback import hysteresis_wrap
from formation_mpc.vehicle import arc_step

if TYPE_CHECKING:
    from formation_mpc.runtime.vehicle_node import VehicleNode

__all__ = ["RemotePlant", "build_schedule", "send_schedule"]

FloatArray = NDArray[np.float64]
Wheels = tuple[float, float]
_EPS = 1e-9


class RemotePlant:
    """The vehicle side of the plant link: schedules out, measured poses in."""

    def __init__(
        self,
        bus: Bus,
        vehicle_id: str,
        index: int,
        settings: RuntimeSettings,
        keys: KeyRing | None = None,
        clock: Callable[[], float] = time.time,
        *,
        run: str = DEFAULT_RUN,
    ) -> None:
        self.run_id = check_run(run)
        self.bus, self.vehicle_id, self.index = bus, vehicle_id, index
        self.settings, self.keys, self.clock = settings, keys, clock
        gate = Gate("pose", keys, {PLANT: index}, run=run, bounds=settings.filter, clock=clock)
        self.inbox = bus.subscribe(pose_key(run, vehicle_id), gate=gate, loss=settings.loss_in)
        self.key = schedule_key(run, vehicle_id)
        # only the newest pose counts: a full queue drops its oldest, superseded, not lost
        self.pose_seqs = SeqTally(settings.filter)  # plant epoch -> lo, hi, n (queued)
        self.inbox.supersede(
            lambda msg: msg.vehicle,
            lambda msg: self.pose_seqs.note(PLANT, msg.epoch, msg.seq, self.clock(), True),
        )
        self.meas: tuple[float, FloatArray] | None = None  # (time, measured pose)
        self.sent: deque[ScheduleMessage] = deque(maxlen=32)
        self.seq = 0
        self.n_sent = self.dropped_out = 0
        self.dropped_seqs: list[int] = []
        self.rejected: dict[str, int] = {}
        self.lost_events = 0
        self._lost = False
        self._rng = np.random.default_rng(settings.loss_seed)
        self.periods: dict[tuple[int, int, int], Any] = {}  # build_schedule's propagations
        self.built: tuple[Any, ...] | None = None  # what the last offered schedule came from
        self.builds = 0

    # -- poses in ----------------------------------------------------------------------------
    def update(self) -> None:
        """Drain the plant's poses (gated in the callback); keep the newest judged fresh."""
        s = self.settings
        for r in self.inbox.drain():
            st = r.message
            self.pose_seqs.note(PLANT, st.epoch, st.seq, r.time)
            last = -math.inf if self.meas is None else self.meas[0]
            why = judge_state(st.time, last, r.time, s.filter.max_age, s.state_timeout)
            if why == "accepted":
                self.meas = (float(st.time), st.pose_array)
            else:
                self.rejected[why] = self.rejected.get(why, 0) + 1

    def await_pose(self, instant: float) -> None:
        """Wait at most ``plant_wait`` for the plant's pose of ``instant`` (real clock only)."""
        wait = self.settings.plant_wait
        if self.clock is not time.time or wait <= 0.0:
            return
        end = time.monotonic() + wait
        while self.meas is None or self.meas[0] < instant - 1e-6:
            left = end - time.monotonic()
            if left <= 0.0 or not self.inbox.wait(left):
                return
            self.update()

    def localised(self, now: float) -> bool:
        """A pose younger than ``pose_timeout``; counts each loss of the plant."""
        ok = self.meas is not None and now - self.meas[0] <= self.settings.pose_timeout
        if not ok and self.meas is not None and not self._lost:
            self.lost_events += 1
        self._lost = not ok and self.meas is not None
        return ok

    def estimate(self, t: float, goal_heading: float) -> FloatArray | None:
        """The measured pose carried to ``t`` on the wheels this vehicle commanded since."""
        if self.meas is None:
            return None
        t_m, pose = self.meas
        col = pose.reshape(3, 1).copy()
        for a, b, w in self._pieces(t_m, t):
            if np.any(w != 0.0):
                col = arc_step(col, w.reshape(2, 1), b - a)
        out = np.asarray(col, dtype=float)[:, 0]
        out[2] = float(goal_heading + hysteresis_wrap(out[2] - goal_heading))
        return out

    def _pieces(self, a: float, b: float) -> list[tuple[float, float, FloatArray]]:
        """``(from, to, wheels)`` in force over ``[a, b]``: each schedule until the next one."""
        out: list[tuple[float, float, FloatArray]] = []
        sch = list(self.sent)
        first = 0  # the last schedule sent at or before a (the earlier ones end before a)
        for k in range(len(sch) - 1, -1, -1):
            if sch[k].start <= a:
                first = k
                break
        for k in range(first, len(sch)):
            s = sch[k]
            lo = max(a, s.start)
            hi = min(b, sch[k + 1].start if k + 1 < len(sch) else math.inf)
            if hi <= lo:
                continue
            times = (*s.times, math.inf)
            for j, w in enumerate(s.wheels):
                l2, h2 = max(lo, times[j]), min(hi, times[j + 1])
                if h2 > l2:
                    out.append((l2, h2, np.asarray(w, dtype=float)))
        return out

    # -- schedules out -----------------------------------------------------------------------
    def offer(
        self,
        epoch: int,
        now: float,
        times: list[float],
        wheels: list[FloatArray],
        relative: bool = False,
    ) -> bool:
        """Send the schedule only if the plant's would differ from now on (``True``: sent).

        Unchanged: the last one sent (same epoch and flag) applies the same wheels as this one
        at ``now`` and at every switch of either up to its horizon, and at least half the
        horizon ``schedule_horizon`` of it is left (the watchdog: it is renewed before it runs
        out). A schedule that stands still from now on, after one that did, is never resent.
        """
        last = self.sent[-1] if self.sent else None
        if last is not None and last.epoch == epoch and last.relative == relative:
            w = [(float(a[0]), float(a[1])) for a in wheels]
            still = all(a == (0.0, 0.0) for a in w)
            lt, lw = last.times, last.wheels
            ahead = (now, *(t for t in lt if t > now))
            if still and all(_at(lt, lw, t) == (0.0, 0.0) for t in ahead):
                return False
            left = last.end - now
            if left >= 0.5 * self.settings.schedule_horizon - _EPS:
                cuts = [t for t in (*times[1:], *lt) if now < t < last.end]
                if all(_at(times, w, t) == _at(lt, lw, t) for t in (now, *cuts)):
                    return False
        self.send(epoch, times, wheels, relative)
        return True

    def send(
        self, epoch: int, times: list[float], wheels: list[FloatArray], relative: bool = False
    ) -> None:
        """Seal (with keys: one tag, the plant's) and publish one schedule (``relative``: its
        times count from its arrival, :data:`~formation_mpc.runtime.schedule.RELATIVE`)."""
        msg = ScheduleMessage(
            epoch=epoch, seq=self.seq, send_time=self.clock(), vehicle=self.index,
            times=tuple(times), wheels=tuple((float(w[0]), float(w[1])) for w in wheels),
            flags=RELATIVE if relative else 0,
        )  # fmt: skip
        self.seq += 1
        self.n_sent += 1
        self.sent.append(msg)
        if self.settings.loss_out > 0.0 and self._rng.random() < self.settings.loss_out:
            self.dropped_out += 1
            self.dropped_seqs.append(msg.seq)
            return
        frame = encode_schedule(msg)
        data = frame if self.keys is None else self.keys.seal(frame, (PLANT,))
        self.bus.publish(self.key, data)

    def counters(self, epoch: int) -> dict[str, Any]:
        """JSON-ready counts for the vehicle's report (``plant_link``)."""
        return {
            "epoch": epoch,
            "schedules_sent": self.n_sent,
            "schedules_dropped_out": self.dropped_out,
            "schedule_dropped_seqs": list(self.dropped_seqs),
            "pose_seqs": self.pose_seqs.rows(PLANT),
            "pose_superseded": self.pose_seqs.rows(PLANT, True),
            "pose_gate_rejected": dict(self.inbox.rejected),
            "pose_rejected": dict(self.rejected),
            "lost_events": self.lost_events,
        }


def _at(times: Sequence[float], wheels: Sequence[tuple[float, float]], t: float) -> Wheels:
    """The wheels a schedule applies at ``t`` (plain Python; 0 before it and past its stop)."""
    w = (0.0, 0.0)
    for s, pair in zip(times, wheels, strict=True):
        if s > t:
            break
        w = pair
    return (float(w[0]), float(w[1]))


def send_schedule(node: VehicleNode, now: float) -> None:
    """Offer ``node``'s schedule (:meth:`RemotePlant.offer`); not even built while what it is
    predicted from is the one the last offered came from and half its horizon is left.

    With evaluation ``"reference"`` a schedule depends only on the held message, its period,
    the corner and its stop, the formation wheels and ``now``; a later ``now`` gives the same
    wheels from then on up to the last one's horizon. ``"own"`` (the corners at the pose
    predicted along it) builds every tick. A docking manoeuvre's schedule is RELATIVE (its
    durations count from the robot's receipt).
    """
    rp = node.remote
    assert rp is not None
    msg = node.plan_msg
    relative = msg is not None and msg.docking
    key = (
        node.epoch, relative, None if msg is None else (msg.epoch, msg.seq), node.plan_key,
        node.period_start, node.traj_stop_at, *node.traj.tolist(), *node.form.tolist(),
    )  # fmt: skip
    last = rp.sent[-1] if rp.sent else None
    if (
        node.config.evaluation != "own"
        and key == rp.built
        and last is not None
        and last.end - now >= 0.5 * node.settings.schedule_horizon - _EPS
    ):
        return
    rp.builds += 1
    rp.offer(node.epoch, now, *build_schedule(node, now), relative=relative)
    rp.built = key


def build_schedule(node: VehicleNode, now: float) -> tuple[list[float], list[FloatArray]]:
    """The wheels ``node`` will apply from ``now`` if nothing new arrives, to the horizon.

    As :meth:`VehicleNode._advance` would: the corner until its entry stop, at each period
    boundary the held matrix's next corner (for evaluation ``"own"`` at the pose predicted on
    this schedule), the formation wheels held, a stop at the hold deadline and at ``now +
    schedule_horizon``. At most :data:`MAX_SEGMENTS` segments (the horizon shortens first).
    """
    s = node.settings
    end = now + s.schedule_horizon
    times: list[float] = []
    wheels: list[FloatArray] = []

    def add(t: float, w: FloatArray) -> None:
        if times and t <= times[-1] + 1e-9:  # a switch at the same instant replaces it
            t = times.pop()
            wheels.pop()
        if wheels and np.array_equal(wheels[-1], w):
            return
        times.append(t)
        wheels.append(w)

    msg, period = node.plan_msg, node.period
    if msg is not None and period is not None:
        end = min(end, msg.send_time + s.filter.hold_time)
        delta = node.controller.config.delta
        start, p = node.period_start, node.plan_key[2] if node.plan_key else 0
        traj, stop_at = node.traj.copy(), node.traj_stop_at
        t = now
        pose = node.pose.reshape(3, 1).copy()
        for _ in range(4 * MAX_SEGMENTS):  # bounded whatever the plan says
            if t >= end - _EPS or len(times) >= MAX_SEGMENTS - 1:
                break
            boundary = start + delta
            on = t < stop_at - _EPS
            w = combine_wheels(traj if on else np.zeros(2), node.form)[0]
            add(t, w)
            nxt = min(end, boundary, stop_at if on else math.inf)
            pose = arc_step(pose, w.reshape(2, 1), max(0.0, nxt - t))
            t = max(t, nxt)
            if boundary <= t + _EPS and boundary < end - _EPS:  # the next period's corner
                p += 1
                nper = _propagated(node, msg, p)
                start = boundary
                traj, stop_at = nper.corner.copy(), start + nper.stop_after
                if node.config.evaluation == "own" and not msg.docking and not msg.arrived:
                    traj, stop_after = node._own_corner(msg, pose[:, 0])
                    stop_at = start + stop_after
        if len(times) >= MAX_SEGMENTS - 1:
            end = min(end, t)
    zero = np.zeros(2)
    if not times:
        return [now], [zero]
    if np.array_equal(wheels[-1], zero):
        return times, wheels
    end = max(end, times[-1] + 1e-6)
    return [*times, end], [*wheels, zero]


def _propagated(node: VehicleNode, msg: Any, p: int) -> Any:
    """``node.controller.propagate`` of period ``p`` of ``msg``, kept while ``msg`` is in force
    (the schedule of every tick asks for the same next periods)."""
    assert node.remote is not None
    cache = node.remote.periods
    key = (msg.epoch, msg.seq, p)
    hit = cache.get(key)
    if hit is None:
        if len(cache) > 16:
            cache.clear()
        hit = cache[key] = node.controller.propagate(
            msg.matrix_array, msg.state_array, p, docking=msg.docking
        )
    return hit

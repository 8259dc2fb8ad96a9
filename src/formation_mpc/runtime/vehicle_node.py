"""A vehicle process (§5.3): its plant at wall-clock time and the onboard controller, no solver.

Every ``tick`` the vehicle advances its plant (:func:`formation_mpc.plant.plant_step`: the exact
arc, wheel noise on a moving vehicle, clipped to the physical limit, as simulated), drains its
inbox, passes the decoded parameters through its
:class:`~formation_mpc.onboard.filter.ParameterFilter`, and runs
:class:`~formation_mpc.onboard.controller.VehicleController` — the same step as every simulated
vehicle: ``k^{A}`` (19)-(24) at the broadcast state (for a docking message with the docking share
and ball, so a carried vehicle applies its carrier's corners), its formation control from the
explicit law (39) at every formation instant ``jh`` (parameter from its own measured pose and its
parent's: the reference's propagated pose for first-level vehicles, the parent's latest state
message otherwise), saturated (§5.3); then it publishes its measured pose.

While no newer message arrives the vehicle keeps the last matrix and propagates the sampled state
itself, period by period, with the same corners
(:meth:`~formation_mpc.onboard.controller.VehicleController.propagate`). Once the filter's hold
time after the last message has run out, it stands still (safe mode: both the trajectory and the
formation wheels are 0 from that instant on, also across a process freeze) and says so in its
state flags. This module imports no optimiser, no scenario file layer and no Zenoh.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from threading import Event
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

from formation_mpc.errors import InputError, NumericalError
from formation_mpc.onboard.auth import KeyRing
from formation_mpc.onboard.controller import (
    ModeLawTable,
    ReferencePeriod,
    VehicleController,
    combine_wheels,
    reference_at,
)
from formation_mpc.onboard.filter import ParameterFilter, judge_state
from formation_mpc.onboard.messages import ParameterMessage, StateMessage, encode
from formation_mpc.onboard.modes import ReferenceMode, StateFlag, reference_mode
from formation_mpc.plant import plant_step
from formation_mpc.runtime.bus import Bus
from formation_mpc.runtime.driver import RemotePlant, send_schedule
from formation_mpc.runtime.gate import COORDINATOR, Gate
from formation_mpc.runtime.reports import VehicleReport, VehicleTick, vehicle_report
from formation_mpc.runtime.settings import RuntimeSettings, VehicleConfig, new_epoch
from formation_mpc.runtime.topics import DEFAULT_RUN, alive_prefix, check_run, params_key, state_key
from formation_mpc.trajectory.feedback import rewrap_heading, to_goal_frame, to_world_frame

__all__ = ["VehicleNode", "VehicleReport", "VehicleTick"]

FloatArray = NDArray[np.float64]

_EPS = 1e-9
_GRID_EPS = 1e-6  # relative: an instant within 1e-6 h of a multiple of h is on it


class VehicleNode:
    """One vehicle process: exact plant at wall-clock time, lookups only (no optimiser)."""

    def __init__(
        self,
        config: VehicleConfig,
        laws: ModeLawTable,
        bus: Bus,
        *,
        settings: RuntimeSettings | None = None,
        initial_pose: FloatArray | None = None,
        epoch: int | None = None,
        clock: Callable[[], float] = time.time,
        keys: KeyRing | None = None,
        plant: str = "local",
        run: str = DEFAULT_RUN,
    ) -> None:
        self.run_id = check_run(run)
        if plant not in ("local", "remote"):
            raise InputError("plant", f"must be 'local' or 'remote', got {plant!r}")
        if keys is not None and keys.identity != config.vehicle_id:
            raise InputError("--keys", f"keys of {keys.identity!r}, not {config.vehicle_id!r}")
        self.keys = keys
        self.config = config
        self.controller = VehicleController(config.controller, laws)
        self.bus = bus
        self.settings = settings or RuntimeSettings()
        self.clock = clock
        self.vehicle_id = config.vehicle_id
        self.index = config.index
        self.epoch = new_epoch() if epoch is None else int(epoch)
        self.seq = 0
        self.goal = config.goal
        self.gh = float(config.goal[2])
        self.goal_slot = config.goal_slot.copy()
        self.edge = config.edge
        self.parent = config.parent
        pose = config.initial_pose if initial_pose is None else initial_pose
        p = np.asarray(pose, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InputError("initial_pose", "must be three finite numbers x, y, theta")
        self.pose = p.copy()
        self.pose[2] = rewrap_heading(self.pose[2], self.gh)
        self.filter = ParameterFilter(self.settings.filter, vehicle=self.index)
        rs = self.settings
        gate = Gate("params", keys, run=run, fleet=config.fleet_size, bounds=rs.filter, clock=clock)
        self.params = bus.subscribe(params_key(run), gate=gate, loss=rs.loss_in)
        # on overflow only the newest of a target counts (the filter keeps the newest broadcast
        # and the newest own docking message): an older one is superseded, not lost
        self._param_superseded: dict[int, list[int]] = {}  # epoch -> lo, hi, count
        self.params.supersede(lambda m: m.target, self._superseded)
        self.parent_inbox = (
            bus.subscribe(
                state_key(run, config.parent_id),
                gate=Gate(
                    "state",
                    keys,
                    {config.parent_id: config.parent},
                    run=run,
                    bounds=rs.filter,
                    clock=clock,
                ),
                loss=rs.loss_in,
            )
            if config.parent_id is not None
            else None
        )
        if self.parent_inbox is not None:  # only the parent's newest state counts
            self.parent_inbox.supersede(lambda msg: msg.vehicle)
        self.receivers = (COORDINATOR, *config.children)
        self._out_rng = np.random.default_rng(rs.loss_seed)
        self.sent = self.dropped_out = 0
        self.dropped_seqs: list[int] = []  # states dropped by the outgoing loss injection
        self.state_rejected: dict[str, int] = {}
        self.max_periods = rs.filter.max_periods(config.controller.delta)
        bus.declare_alive("vehicle", config.vehicle_id, run=run)
        self.coordinators = bus.watch_alive(f"{alive_prefix(run)}/coordinator/**")
        self.parent_state: StateMessage | None = None
        self.t: float | None = None
        self.traj = np.zeros(2)
        self.traj_stop_at = -math.inf
        self.form = np.zeros(2)
        self.next_formation = -math.inf
        self.plan_key: tuple[int, int, int] | None = None
        self.plan_msg: ParameterMessage | None = None
        self.period: ReferencePeriod | None = None
        self.period_start = 0.0
        self.plan_shift = 0.0
        self.formation_evaluations = 0
        self.outside_law = 0
        self.no_parent = 0
        self.applied_saturated = 0
        self.formation_saturated = 0
        self.physical_saturated = 0
        self.parent_stale_events = 0
        self.corner_disagreements = 0
        self._parent_stale = False
        self._param_seqs: dict[int, list[int]] = {}  # epoch -> lo, hi, count (queued)
        self._latency: list[float] = []
        self._log: list[VehicleTick] = []
        # the scenario's disturbances, drawn by this vehicle (its own streams)
        self.wheel_std = float(config.wheel_noise_std)
        self.meas_std = float(config.measurement_noise_std)
        self._rng_wheel, self._rng_meas = (
            np.random.default_rng(q)
            for q in np.random.SeedSequence([int(config.seed), self.index]).spawn(2)
        )
        self.noise = np.zeros(2)
        self._noise_slot: int | None = None
        # the plant stand-in's process instead of the plant here (runtime.driver): it draws the
        # disturbances, this vehicle sends its wheel schedules and uses the measured poses
        self.remote = (
            RemotePlant(bus, self.vehicle_id, self.index, self.settings, keys, clock, run=run)
            if plant == "remote"
            else None
        )
        if self.remote is not None:
            self.wheel_std = self.meas_std = 0.0

    # -- plant -------------------------------------------------------------------------------
    def _integrate(self, until: float) -> None:
        """Exact arcs from the last tick to ``until``: corner + formation, then formation only."""
        assert self.t is not None
        t = self.t
        if until <= t:
            return
        if self.remote is not None:  # the driver: the plant's measurement, carried to ``until``
            est = self.remote.estimate(until, self.gh)
            self.pose = self.pose if est is None else est
            self.t = until
            return
        cut = min(max(self.traj_stop_at, t), until)
        col = self.pose.reshape(3, 1)
        for t_a, t_b, with_traj in ((t, cut, True), (cut, until, False)):
            if t_b - t_a <= 0.0:
                continue
            traj = self.traj if with_traj else np.zeros(2)
            wheels, _ = combine_wheels(traj.reshape(2, 1), self.form.reshape(2, 1))
            col, _, clipped = plant_step(col, wheels, self.noise.reshape(2, 1), t_b - t_a)
            self.applied_saturated += int(clipped[0])
        pose = np.asarray(col, dtype=float)[:, 0]
        pose[2] = rewrap_heading(float(pose[2]), self.gh)
        if not np.all(np.isfinite(pose)):
            raise NumericalError(f"vehicle {self.vehicle_id}: non-finite pose")
        self.pose = pose
        self.t = until

    def _stand_still(self) -> None:
        """Safe mode, parked, or the hold ran out: no wheels at all, no plan."""
        self.traj, self.form = np.zeros(2), np.zeros(2)
        self.traj_stop_at = -math.inf
        self.plan_key, self.plan_msg, self.period = None, None, None

    def _advance(self, now: float) -> None:
        """The plant up to ``now``, switching to the held matrix's next corner at each ``kδ``.

        Between messages the vehicle keeps the last matrix and re-evaluates it at the
        reference's propagated sample (the same on every vehicle) from the period boundary
        on; the instant the hold time of that message runs out, it stands still (also when the
        process was frozen past it: the plant is integrated to the deadline, then stops).
        """
        if self.t is None:
            self.t = now
            return
        delta = self.controller.config.delta
        msg = self.plan_msg
        deadline = math.inf if msg is None else msg.send_time + self.settings.filter.hold_time
        while msg is not None and self.period is not None:
            boundary = self.period_start + delta
            if boundary >= min(now, deadline):
                break
            self._integrate(boundary)
            self._set_period(msg, self.plan_key[2] + 1 if self.plan_key else 0, self.plan_shift)
        if now > deadline:
            self._integrate(deadline)
            self._stand_still()
        self._integrate(now)

    def _set_period(self, msg: ParameterMessage, p: int, shift: float = 0.0) -> None:
        """Period ``p`` of ``msg``: the reference's, or (docking message) the docking follower's.

        A docking message carries the docking follower's sampled state relative to its goal
        slot; the follower and every vehicle it carries evaluate its matrix there with the
        docking share and ball, so they apply one corner. ``shift``: the periods of a docking
        message start this much after its sample time (see :meth:`_trajectory`).
        """
        self.period = self.controller.propagate(
            msg.matrix_array, msg.state_array, p, docking=msg.docking
        )
        self.period_start = msg.sample_time + shift + p * self.controller.config.delta
        self.traj = self.period.corner.copy()
        self.traj_stop_at = self.period_start + self.period.stop_after
        if self.config.evaluation == "own" and not msg.docking and not msg.arrived:
            # k^A at the vehicle's own measured state relative to its slot (the simulation's
            # Scheme.own_goal_frame), with its own entry stop; the reference keeps its corner
            self.traj, stop_after = self._own_corner(msg, self._measure())
            self.traj_stop_at = self.period_start + stop_after
            self.corner_disagreements += int(np.any(self.traj != self.period.corner))
        self.plan_key = (msg.epoch, msg.seq, p)
        self.plan_msg = msg
        self.plan_shift = shift

    def _own_corner(self, msg: ParameterMessage, own: FloatArray) -> tuple[FloatArray, float]:
        """``k^A`` of ``msg`` at the measured pose ``own`` relative to the slot; its stop."""
        own = np.asarray(own, dtype=float).copy()
        own[:2] -= self.goal_slot[:2] - self.goal[:2]
        rel = to_goal_frame(own.reshape(3, 1), self.goal)
        part = self.controller.trajectory(msg.matrix_array, rel)
        return part.wheels[:, 0].copy(), float(part.stop_after[0])

    # -- inputs ------------------------------------------------------------------------------
    def _superseded(self, msg: ParameterMessage) -> None:
        """Tally a parameter message the inbox dropped for a newer one of its target."""
        q = self._param_superseded.setdefault(msg.epoch, [msg.seq, msg.seq, 0])
        q[0], q[1], q[2] = min(q[0], msg.seq), max(q[1], msg.seq), q[2] + 1

    def _read(self) -> None:
        """Authenticated, decoded messages only (the gate ran in the callback); bounded count."""
        for r in self.params.drain():
            msg = r.message
            why = self.filter.offer(msg, r.time)
            if why not in ("not-newer", "seq-jump", "epoch-future"):  # stretches no seq range
                q = self._param_seqs.setdefault(msg.epoch, [msg.seq, msg.seq, 0])
                q[0], q[1], q[2] = min(q[0], msg.seq), max(q[1], msg.seq), q[2] + 1
            if why == "accepted":
                self._latency.append(r.time - msg.send_time)
        if self.parent_inbox is not None:
            s = self.settings
            for r in self.parent_inbox.drain():
                st = r.message
                last = -math.inf if self.parent_state is None else self.parent_state.time
                why = judge_state(st.time, last, r.time, s.filter.max_age, s.state_timeout)
                if why == "accepted":
                    self.parent_state = st
                else:
                    self.state_rejected[why] = self.state_rejected.get(why, 0) + 1

    # -- control -----------------------------------------------------------------------------
    def _trajectory(self, msg: ParameterMessage, now: float) -> FloatArray | None:
        """Set the corner and its stop for the current period; the reference's world pose now.

        Returns ``None`` for a docking message (no reference needed: the formation term is off).
        """
        delta = self.controller.config.delta
        if msg is self.plan_msg:
            shift = self.plan_shift
        else:
            # a docking follower's own manoeuvre, received within its first period: its corner
            # is held for its whole entry time from now (a corner shorter than the message's
            # latency would otherwise never be applied, and the follower would stand just
            # outside its docking ball for ever); the reference's corners keep the shared
            # clock (the formation term corrects their latency)
            late = now - msg.sample_time
            shift = late if msg.docking and 0.0 < late < delta else 0.0
        p = max(0, math.floor((now - msg.sample_time - shift) / delta + _EPS))
        # bounded work per tick whatever the message says (the filter bounds the sample time)
        p = min(p, self.max_periods)
        key = (msg.epoch, msg.seq, p)
        if key != self.plan_key:
            self._set_period(msg, p, shift)
        if msg.docking:
            return None
        assert self.period is not None
        ref_goal = reference_at(self.period, now - self.period_start)
        return np.asarray(to_world_frame(ref_goal, self.goal)[:, 0], dtype=float)

    def _measure(self) -> FloatArray:
        """The vehicle's measured pose (with the scenario's measurement noise; with the plant
        stand-in: the plant's measurement carried to now)."""
        if self.meas_std <= 0.0:
            return self.pose.copy()
        return np.asarray(self.pose + self._rng_meas.normal(0.0, self.meas_std, 3), dtype=float)

    def _draw_noise(self, now: float) -> None:
        """A new wheel-noise sample at every formation instant ``jh`` (as simulated)."""
        if self.wheel_std <= 0.0:
            return
        slot = math.floor(now / self.config.h + _EPS)
        if slot != self._noise_slot:
            self._noise_slot = slot
            self.noise = self._rng_wheel.normal(0.0, self.wheel_std, 2)

    def _formation(
        self, reference: FloatArray, own: FloatArray, now: float, instant: float = -math.inf
    ) -> bool:
        """Explicit law (39) at the formation instant; ``False`` if the parent is unknown."""
        if self.parent < 0:
            parent = reference
        else:
            self._await_parent(instant)
            st = self.parent_state
            if st is None or now - st.time > self.settings.state_timeout:
                self.form = np.zeros(2)
                self.no_parent += 1
                return False
            parent = st.pose_array
        # the reference's mode (its corner, its entry stop): with evaluation "own" the vehicle's
        # own corner may differ
        assert self.period is not None
        on = now < self.period_start + self.period.stop_after - _EPS
        mode = reference_mode(self.period.corner) if on else ReferenceMode.STOP
        fstep = self.controller.formation(
            mode, own.reshape(3, 1), parent.reshape(3, 1), self.edge, reference,
            np.ones(1, dtype=bool),
        )  # fmt: skip
        self.form = fstep.wheels[:, 0].copy()
        self.formation_evaluations += 1
        self.formation_saturated += int(fstep.saturated[0])
        self.outside_law += fstep.n_outside
        return True

    def _await_parent(self, instant: float) -> None:
        """At the formation instant ``instant``, wait (at most ``parent_wait``) for the parent's
        state of that instant, which it publishes at its own tick there."""
        wait = self.settings.parent_wait
        if (
            self.clock is not time.time
            or wait <= 0.0
            or self.parent_inbox is None
            or not math.isfinite(instant)
        ):
            return
        end = time.monotonic() + wait
        while self.parent_state is None or self.parent_state.time < instant - _EPS:
            left = end - time.monotonic()
            if left <= 0.0 or not self.parent_inbox.wait(left):
                return
            self._read()

    def step(self, now: float) -> VehicleTick:
        """One tick at wall time ``now``: plant, inbox, control, state publication."""
        rp = self.remote
        if rp is not None:  # the plant's latest pose, carried to now on the commanded wheels
            rp.update()  # (waiting for this tick's would delay every switch at jh: at most the
            tk = self.settings.tick  # previous tick's is waited for, when the plant lags)
            rp.await_pose((math.floor(now / tk + _GRID_EPS) - 1) * tk)
        self._advance(now)
        if rp is not None and self.t == now:
            est = rp.estimate(now, self.gh)
            self.pose = self.pose if est is None else est
        self._read()
        self._draw_noise(now)
        own = self._measure()
        out = self.filter.current(now)
        docking = parked = carried = False
        flags = 0
        localised = rp is None or rp.localised(now)
        if out.safe_mode or out.message is None or not localised:
            self._stand_still()
            flags |= StateFlag.SAFE_MODE
        else:
            msg = out.message
            if msg.docking:  # docking, or carried by a docking ancestor: no formation term
                carried, docking = msg.carried, not msg.carried
                self._trajectory(msg, now)
                self.form = np.zeros(2)
                flags |= StateFlag.CARRIED if carried else StateFlag.DOCKING
            elif msg.arrived:
                # stand still; PARKED only on the slot (a vehicle restarted off its slot waits
                # for the coordinator's docking message instead)
                self._stand_still()
                off = float(np.hypot(*(self.pose[:2] - self.goal_slot[:2])))
                parked = off <= self.config.slot_tolerance
                if parked:
                    flags |= StateFlag.PARKED
            else:
                reference = self._trajectory(msg, now)
                assert reference is not None
                h = self.config.h
                if now >= self.next_formation - _GRID_EPS * h:
                    if not self._formation(reference, own, now, self.next_formation):
                        flags |= StateFlag.NO_PARENT
                    # the formation instants jh are the multiples of h of the shared clock
                    # (the coordinator starts on one, as the simulation's t = 0)
                    self.next_formation = (math.floor(now / h + _GRID_EPS) + 1) * h
        if self.parent_state is not None:  # a parent seen once, now silent
            stale = now - self.parent_state.time > self.settings.state_timeout
            self.parent_stale_events += int(stale and not self._parent_stale)
            self._parent_stale = stale
        traj_now = self.traj if now < self.traj_stop_at - _EPS else np.zeros(2)
        self.physical_saturated += int(combine_wheels(traj_now, self.form)[1])
        if rp is not None:  # the schedule, sent when it changes (runtime.driver)
            send_schedule(self, now)
        if localised:  # without a pose from the plant, no state (the coordinator holds)
            self.publish_state(own, now, flags)
        tick = VehicleTick(
            now, self.pose.copy(), traj_now.copy(), self.form.copy(),
            bool(flags & StateFlag.SAFE_MODE), out.reason, docking, parked, flags, carried,
        )  # fmt: skip
        self._log.append(tick)
        return tick

    def publish_state(self, pose: FloatArray, now: float, flags: int) -> None:
        """Publish this vehicle's measured ``pose`` at ``now`` with its status ``flags``."""
        state = StateMessage(
            epoch=self.epoch, seq=self.seq, send_time=self.clock(), vehicle=self.index,
            pose=tuple(np.asarray(pose, dtype=float).reshape(3).tolist()), time=now, flags=flags,
        )  # fmt: skip
        self._send(encode(state))
        self.seq += 1

    def _send(self, frame: bytes) -> None:
        """Seal (with keys: one tag for the coordinator and each child) and publish."""
        self.sent += 1
        if self.settings.loss_out > 0.0 and self._out_rng.random() < self.settings.loss_out:
            self.dropped_out += 1
            self.dropped_seqs.append(self.seq)
            return
        data = frame if self.keys is None else self.keys.seal(frame, self.receivers)
        self.bus.publish(state_key(self.run_id, self.vehicle_id), data)

    @property
    def ticks(self) -> tuple[VehicleTick, ...]:
        """Every tick so far."""
        return tuple(self._log)

    def report(self) -> VehicleReport:
        """Every tick so far and the counters."""
        return vehicle_report(self)

    def run(
        self,
        duration: float,
        stop: Event | None = None,
        sleep: Callable[[float], None] = time.sleep,
        pose_file: Path | None = None,
        trace: TextIO | None = None,
    ) -> VehicleReport:
        """Tick at ``t0 + k·tick`` (wall clock) for ``duration`` seconds or until ``stop``
        (:func:`formation_mpc.runtime.vehicle_run.run_vehicle`: ``pose_file``, ``trace``)."""
        from formation_mpc.runtime.vehicle_run import run_vehicle

        run_vehicle(self, duration, stop, sleep, pose_file, trace)
        return self.report()

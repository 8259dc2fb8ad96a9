"""The coordinator process (§5.3, DESIGN.md "Communication").

**Coordinator** (:class:`Coordinator`): every sampling period ``δ`` it drains the vehicles'
state messages, solves the trajectory MPC (25)-(30) for the virtual reference with
:meth:`~formation_mpc.scheme.coordinator.Scheme.coordinator_step` (obstacles against every
slot's footprint), and publishes **one** ``2×4`` matrix ``A_1`` with the reference's sampled
goal-frame state. Once the reference has arrived, the docking statuses follow the simulation's
:func:`~formation_mpc.scheme.docking.docking_update` (top-down, carried subtrees, parked stays
parked) and each docking follower gets one more message, addressed to it, with its own parking
matrix and its sampled state relative to its goal slot — and the same message (flag
``CARRIED``) goes to every vehicle it carries. The coordinator then advances the virtual
reference exactly as every vehicle will: the corner ``k^{A_1}`` held for the period, cut at
the entry into Θ.

The vehicle processes are :mod:`formation_mpc.runtime.vehicle_node`.

Limits of this runtime (checked, :class:`InputError` naming the key otherwise): a virtual
reference, the world-fixed geometry, the nearest-region fallback outside the law's domain (a
lookup, never the online QP). Both evaluations of ``k^A`` (the reference's state, or each
vehicle's own) are supported: the coordinator's command is the same.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from threading import Event
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation_mpc.errors import InputError, NumericalError
from formation_mpc.formation.laws import ModeLaws
from formation_mpc.onboard.auth import KeyRing
from formation_mpc.onboard.filter import judge_state
from formation_mpc.onboard.messages import ParameterMessage, encode
from formation_mpc.onboard.modes import DockingStatus, ParameterFlag, ReferenceMode
from formation_mpc.runtime.bus import (
    DEFAULT_RUN,
    Bus,
    alive_prefix,
    check_run,
    params_key,
    state_keys,
)
from formation_mpc.runtime.config import _check_supported
from formation_mpc.runtime.gate import COORDINATOR, Gate
from formation_mpc.runtime.reports import CoordinatorReport
from formation_mpc.runtime.settings import RuntimeSettings, new_epoch
from formation_mpc.runtime.tally import SeqTally
from formation_mpc.scheme.config import Scenario, SchemeOptions
from formation_mpc.scheme.coordinator import CoordinatorCommand, Scheme
from formation_mpc.scheme.docking import docking_update
from formation_mpc.trajectory.feedback import rewrap_heading, to_goal_frame
from formation_mpc.trajectory.terminal import in_target
from formation_mpc.vehicle import arc_step

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_EPS = 1e-9


class Coordinator:
    """The coordinator process: one trajectory solve and one broadcast per period ``δ``."""

    def __init__(
        self,
        scenario: Scenario,
        laws: ModeLaws,
        bus: Bus,
        *,
        options: SchemeOptions | None = None,
        settings: RuntimeSettings | None = None,
        epoch: int | None = None,
        clock: Callable[[], float] = time.time,
        keys: KeyRing | None = None,
        resume: Mapping[str, Any] | None = None,
        run: str = DEFAULT_RUN,
    ) -> None:
        self.run_id = check_run(run)
        if keys is not None and keys.identity != COORDINATOR:
            raise InputError("--keys", f"keys of {keys.identity!r}, not of the coordinator")
        self.keys = keys
        self.scheme = Scheme(scenario, laws, options)
        _check_supported(scenario, self.scheme.options)
        self.scenario = scenario
        self.bus = bus
        self.settings = settings or RuntimeSettings()
        self.clock = clock
        self.epoch = new_epoch() if epoch is None else int(epoch)
        self.seq = 0
        m = self.scheme.n
        gh = float(self.scheme.goal[2])
        self.reference = np.array(scenario.reference_initial, dtype=float)
        self.reference[2] = rewrap_heading(self.reference[2], gh)
        self.measured = np.array(scenario.initial_poses, dtype=float)
        self.seen = np.full(m, -math.inf)  # time of each vehicle's latest state
        self.status = np.full(
            m, DockingStatus.FOLLOWING, dtype=np.int64
        )  # scheme.FOLLOWING ... PARKED
        self.carrier = np.full(m, -1, dtype=np.int64)  # docking ancestor of a CARRIED vehicle
        ids = scenario.tree.ids
        self.states = bus.subscribe(
            state_keys(self.run_id),
            capacity=64,
            gate=Gate(
                "state",
                keys,
                {v: i for i, v in enumerate(ids)},
                run=self.run_id,
                bounds=self.settings.filter,
                clock=clock,
            ),
            loss=self.settings.loss_in,
        )
        # the loop uses each vehicle's newest state only: a full queue (a stalled loop, the
        # start-up's compile) drops its oldest for the newer ones, superseded, not lost
        self.states.supersede(lambda msg: msg.vehicle, self._superseded)
        self.vehicle_epoch: list[int | None] = [None] * m  # a new one: the vehicle restarted
        self.restarts = np.zeros(m, dtype=np.int64)
        self.state_rejected: dict[str, int] = {}
        self._out_rng = np.random.default_rng(self.settings.loss_seed)
        self.dropped_out = 0
        bus.declare_alive("coordinator", "0", run=self.run_id)
        self.vehicles_alive = bus.watch_alive(f"{alive_prefix(self.run_id)}/vehicle/**")
        self.bad_messages = 0
        self.messages = 0
        self.scheme.reset()
        self._log: list[tuple[float, FloatArray, FloatArray, float, IntArray, float, bool]] = []
        self._docking_log: list[tuple[float, bool]] = []
        self._dropped_seqs: list[int] = []
        # (column, epoch) -> lo, hi, n: the run's states got (and those superseded)
        self._state_seqs = SeqTally(self.settings.filter)
        self._arrived_at = math.nan
        self.t_start = math.nan
        self._run_start = math.inf  # this incarnation's first period
        self.holds = 0  # periods held because a vehicle was lost
        self.lost_events = 0  # a vehicle became lost
        self._was_lost = np.zeros(m, dtype=bool)
        self.resumed = resume is not None
        if resume is not None:
            self._resume(resume)

    def checkpoint(self) -> dict[str, Any]:
        """What a restarted (or standby) coordinator needs to go on: the reference's pose, the
        docking statuses (``--state-file``, written after every period)."""
        return {
            "reference": [float(v) for v in self.reference],
            "status": [int(v) for v in self.status],
            "arrived": not math.isnan(self._arrived_at),
            "t_start": None if math.isnan(self.t_start) else float(self.t_start),
        }

    def _resume(self, state: Mapping[str, Any]) -> None:
        """Go on from :meth:`checkpoint` (checked: an ``InputError`` naming the field)."""
        m = self.scheme.n
        try:
            ref = np.asarray(state["reference"], dtype=float).reshape(3)
            status = np.asarray(state["status"], dtype=np.int64).reshape(m)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError("--state-file", f"not a coordinator checkpoint ({exc})") from None
        if not np.all(np.isfinite(ref)):
            raise InputError("--state-file", "reference: must be finite")
        if np.any((status < 0) | (status > int(max(DockingStatus)))):
            raise InputError("--state-file", "status: unknown docking status")
        t_start = state.get("t_start")
        if isinstance(t_start, int | float) and math.isfinite(t_start):
            self.t_start = float(t_start)
        self.reference = ref
        self.reference[2] = rewrap_heading(float(ref[2]), float(self.scheme.goal[2]))
        # a restarted coordinator judges the docking again from fresh measurements
        self.status = np.where(status == DockingStatus.PARKED, status, DockingStatus.FOLLOWING)

    def _read_states(self) -> None:
        """Authenticated state messages (gate), checked against the local clock.

        A vehicle whose state comes with a new epoch has restarted: it reports its true pose,
        and a parked (or carried) vehicle re-enters the docking step (status FOLLOWING, judged
        again by :func:`docking_update` against its measured slot error).
        """
        s = self.settings
        for r in self.states.drain():
            msg = r.message
            k = msg.vehicle
            if not 0 <= k < self.scheme.n:  # (the gate binds it to the key's vehicle)
                self.state_rejected["wrong-vehicle"] = (
                    self.state_rejected.get("wrong-vehicle", 0) + 1
                )
                continue
            if msg.time >= self._run_start:  # this run's messages (not the start-up's)
                self._state_seqs.note(k, msg.epoch, msg.seq, r.time)
            restarted = self.vehicle_epoch[k] not in (None, msg.epoch)
            last = -math.inf if restarted else self.seen[k]
            why = judge_state(msg.time, last, r.time, s.filter.max_age, s.state_timeout)
            if why != "accepted":
                self.state_rejected[why] = self.state_rejected.get(why, 0) + 1
                continue
            if restarted:
                self.restarts[k] += 1
                self.status[k] = DockingStatus.FOLLOWING
            self.vehicle_epoch[k] = msg.epoch
            self.seen[k] = msg.time
            self.measured[:, k] = msg.pose_array

    def _superseded(self, msg: Any) -> None:
        """A state the inbox dropped for a newer one of its vehicle (callback thread)."""
        if msg.time >= self._run_start:
            self._state_seqs.note(msg.vehicle, msg.epoch, msg.seq, self.clock(), True)

    def _docking_update(self) -> None:
        """After the reference's arrival: the simulation's transitions (:func:`docking_update`).

        Measurements are the vehicles' latest state messages (the initial pose before any).
        """
        scheme = self.scheme
        upd = docking_update(
            self.status,
            scheme.slot_error(self.measured),
            scheme.in_dock_ball(self.measured),
            scheme.parent_index,
            self.scenario.slot_tolerance,
            carry_subtree=scheme.options.carry_subtree,
        )
        self.status, self.carrier = upd.status, upd.carrier

    def _publish(self, cmd: CoordinatorCommand, sample_time: float) -> None:
        def send(matrix: FloatArray, state: FloatArray, target: int, flags: int) -> None:
            msg = ParameterMessage(
                epoch=self.epoch, seq=self.seq, send_time=self.clock(), sample_time=sample_time,
                matrix=tuple(matrix.reshape(-1).tolist()), state=tuple(state.tolist()),
                mode=cmd.mode, target=target, flags=flags,
            )  # fmt: skip
            frame = encode(msg)
            self.seq += 1
            self.messages += 1
            if self.settings.loss_out > 0.0 and self._out_rng.random() < self.settings.loss_out:
                self.dropped_out += 1
                self._dropped_seqs.append(msg.seq)
                return
            ids = self.scenario.tree.ids
            data = frame if self.keys is None else self.keys.seal(frame, ids)
            self.bus.publish(params_key(self.run_id), data)

        for d in cmd.docking:
            # the docking follower's sampled state relative to its goal slot: it and every
            # vehicle it carries evaluate k^A there (one corner for the whole subtree)
            k = d.vehicle
            rel = to_goal_frame(self.measured[:, k].reshape(3, 1), d.goal)[:, 0]
            send(d.matrix, rel, k, ParameterFlag.DOCKING | ParameterFlag.ARRIVED)
            for j in np.flatnonzero(self.carrier == k):
                carried = ParameterFlag.DOCKING | ParameterFlag.CARRIED | ParameterFlag.ARRIVED
                send(d.matrix, rel, int(j), carried)
        flags = ParameterFlag.ARRIVED if cmd.arrived else 0
        send(cmd.matrix, cmd.reference_goal_frame, -1, flags)

    def _await_states(self, sample_time: float) -> None:
        """Wait (at most ``sample_wait``) for the state of ``sample_time`` of every present
        vehicle: each publishes one at the sampling instant, so the docking step measures the
        poses of that instant (as the simulation does), not a tick earlier."""
        wait = self.settings.sample_wait
        if self.clock is not time.time or wait <= 0.0:
            return
        end = time.monotonic() + wait
        while True:
            self._read_states()
            present = self.clock() - self.seen <= self.settings.state_timeout
            if not np.any(present & (self.seen < sample_time - _EPS)):
                return
            left = end - time.monotonic()
            if left <= 0.0 or not self.states.wait(left):
                return

    def lost_vehicles(self) -> tuple[str, ...]:
        """Vehicles this coordinator has heard from whose states stopped for ``lost_after``."""
        silent = (self.seen > -math.inf) & (self.clock() - self.seen > self.settings.lost_after)
        self.lost_events += int(np.count_nonzero(silent & ~self._was_lost))
        self._was_lost = silent
        return tuple(v for v, x in zip(self.scenario.tree.ids, silent, strict=True) if x)

    def _hold(self, sample_time: float, rel: FloatArray) -> CoordinatorCommand:
        """The fleet hold while a vehicle is lost (frozen, killed, cut off): a broadcast that
        makes every vehicle stand still (ARRIVED: stand; never PARKED off its slot), the
        reference held, no docking transitions. A lost vehicle stands where it was (its own
        hold ran out), so the others must not drive into it; the run goes on once it is back.
        """
        self.holds += 1
        cmd = CoordinatorCommand(
            time=sample_time, matrix=np.zeros((2, 4)), reference_state=self.reference.copy(),
            reference_goal_frame=np.asarray(rel, dtype=float).reshape(3).copy(),
            corner=np.zeros(2), stop_after=0.0, mode=int(ReferenceMode.STOP), solve_time_s=0.0,
            feasible=True, cost=0.0, arrived=True,
        )  # fmt: skip
        self._publish(cmd, sample_time)
        self._log.append(
            (sample_time, self.reference.copy(), cmd.corner, 0.0, self.status.copy(), 0.0, True)
        )
        return cmd

    def step(self, sample_time: float) -> CoordinatorCommand:
        """One period at ``sample_time``: read states, solve, publish, advance the reference."""
        self._await_states(sample_time)
        self._read_states()
        scheme = self.scheme
        rel = scheme.goal_frame(self.reference)
        lost = self.lost_vehicles()
        if lost:
            return self._hold(sample_time, rel)
        if bool(in_target(rel, scheme.radius)[0]):
            if math.isnan(self._arrived_at):
                self._arrived_at = sample_time
            if scheme.options.docking:
                self._docking_update()
            else:
                self.status[:] = DockingStatus.PARKED
        docking = tuple(int(k) for k in np.flatnonzero(self.status == DockingStatus.DOCKING))
        cmd = scheme.coordinator_step(
            sample_time, self.reference, self.measured, 0.0, docking=docking, carrier=self.carrier
        )
        self._publish(cmd, sample_time)
        self._log.append(
            (sample_time, self.reference.copy(), cmd.corner, cmd.solve_time_s, self.status.copy(),
             float(cmd.stop_after), bool(cmd.feasible))
        )  # fmt: skip
        self._docking_log.extend((d.solve_time_s, bool(d.feasible)) for d in cmd.docking)
        corner = np.zeros(2) if cmd.arrived else cmd.corner
        nxt = arc_step(self.reference.reshape(3, 1), corner.reshape(2, 1), cmd.stop_after)[:, 0]
        nxt[2] = rewrap_heading(float(nxt[2]), float(scheme.goal[2]))
        if not np.all(np.isfinite(nxt)):
            raise NumericalError("coordinator: non-finite reference state")
        self.reference = np.asarray(nxt, dtype=float)
        return cmd

    def report(self, late_periods: int = 0) -> CoordinatorReport:
        """Summary of the periods run so far."""
        log = self._log
        ids = self.scenario.tree.ids
        return CoordinatorReport(
            epoch=self.epoch,
            periods=len(log),
            messages=self.messages,
            sample_times=np.array([e[0] for e in log], dtype=float),
            reference=np.array([e[1] for e in log], dtype=float).reshape(-1, 3),
            corners=np.array([e[2] for e in log], dtype=float).reshape(-1, 2),
            solve_ms=1e3 * np.array([e[3] for e in log], dtype=float),
            statuses=np.array([e[4] for e in log], dtype=np.int64).reshape(-1, self.scheme.n),
            ids=self.scenario.tree.ids,
            arrived_at=self._arrived_at,
            late_periods=late_periods,
            rejected={**self.states.rejected, **self.state_rejected},
            restarts=tuple(int(v) for v in self.restarts),
            dropped_out=self.dropped_out,
            stop_after=np.array([e[5] for e in log], dtype=float),
            feasible=np.array([e[6] for e in log], dtype=bool),
            docking_solve_ms=1e3 * np.array([d[0] for d in self._docking_log], dtype=float),
            docking_feasible=np.array([d[1] for d in self._docking_log], dtype=bool),
            dropped_seqs=tuple(self._dropped_seqs),
            state_seqs={ids[k]: self._state_seqs.rows(k) for k in range(len(ids))},
            state_superseded={ids[k]: self._state_seqs.rows(k, True) for k in range(len(ids))},
            resumed=self.resumed,
            t_start=self.t_start,
            holds=self.holds,
            lost_events=self.lost_events,
        )

    def missing_vehicles(self) -> tuple[str, ...]:
        """Scenario vehicles without a fresh authenticated state message.

        Liveliness tokens are not trusted for this (anyone on the network can declare one
        without Zenoh's access control); they are only logged.
        """
        self._read_states()
        fresh = self.clock() - self.seen <= self.settings.state_timeout
        return tuple(v for v, ok in zip(self.scenario.tree.ids, fresh, strict=True) if not ok)

    def wait_for_vehicles(
        self, timeout: float, stop: Event | None = None, poll: float = 0.05
    ) -> tuple[str, ...]:
        """Wait up to ``timeout`` seconds for every vehicle's authenticated state
        (:meth:`missing_vehicles`); returns those still missing."""
        end = time.monotonic() + timeout
        while self.missing_vehicles() and time.monotonic() < end:
            if stop is not None and stop.is_set():
                break
            time.sleep(poll)
        return self.missing_vehicles()

    def warm_up(self) -> None:
        """One solve before the first period, discarded (compiles the solver's kernels: the
        first solve of a process takes ~0.5 s, which would make the first period late)."""
        docking = tuple(int(k) for k in np.flatnonzero(self.status == DockingStatus.DOCKING))
        self.scheme.coordinator_step(
            0.0, self.reference, self.measured, 0.0, docking=docking, carrier=self.carrier
        )
        self.scheme.reset()

    def run(
        self,
        duration: float,
        stop: Event | None = None,
        sleep: Callable[[float], None] = time.sleep,
        state_file: Path | None = None,
    ) -> CoordinatorReport:
        """Run periods at ``t0 + kδ`` (wall clock) for ``duration`` seconds or until ``stop``.

        ``state_file``: :meth:`checkpoint` is written there (atomically) after every period, so
        a restarted coordinator (``formation-mpc coordinator --state-file``) goes on from the
        reference's pose instead of the scenario's start.
        """
        delta = self.scheme.delta
        self.warm_up()
        # the first period on a multiple of h: the vehicles' formation instants jh are the
        # multiples of h of the shared clock, so they fall where the simulation has them
        h = self.scheme.h
        t0 = math.ceil(self.clock() / h) * h
        if math.isnan(self.t_start):
            self.t_start = t0
        self._run_start = t0
        k = late = 0
        while k * delta < duration - _EPS and not (stop is not None and stop.is_set()):
            target = t0 + k * delta
            now = self.clock()
            if now < target:
                sleep(target - now)
            elif now - target > self.settings.tick:
                late += 1
            self.step(target)
            if state_file is not None:
                tmp = state_file.with_name(state_file.name + ".tmp")
                tmp.write_text(json.dumps(self.checkpoint()), encoding="utf-8")
                os.replace(tmp, state_file)
            k += 1
        return self.report(late)

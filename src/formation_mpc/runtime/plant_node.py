"""The plant stand-in: the robots of a distributed run, as one process (docs/runtime.md).

It is **clearly the stand-in for real robots**: it integrates every vehicle's exact nonlinear
plant (:func:`formation_mpc.plant.plant_step`: exact arcs, wheel noise redrawn at every
formation instant ``jh`` while a vehicle moves, clipped to the physical limit) in wall-clock
time, with the scenario's disturbances drawn here (the vehicles draw none), and publishes each
vehicle's measured pose (with the scenario's measurement noise) on
``formation/<run>/plant/<id>/pose``, tagged for that vehicle only, at every tick.

Each vehicle sends it timed wheel schedules (:mod:`formation_mpc.runtime.schedule`) on
``formation/<run>/vehicle/<id>/schedule``. The callback gates them (vehicle ``<id>``'s tag and
column, :class:`~formation_mpc.runtime.gate.Gate`) into one queue per vehicle; the loop judges each
against its clock (:func:`~formation_mpc.runtime.schedule.judge_schedule`: a first switch more
than ``max_age`` in the future or the past, an epoch from the future, not newer: rejected and
counted) and applies an accepted schedule from its arrival on, every later switch at its exact
instant (a RELATIVE schedule, a docking manoeuvre: shifted by its lateness, so every segment
keeps its duration). Past a schedule's horizon the robot stands: a frozen or killed vehicle
process's robot stops there (the motor watchdog). Work per tick is bounded: at most the inbox's
capacity per vehicle, and per vehicle at most the schedule's segments and the noise instants of
its horizon.

``state_file``: the true poses, written every tick (atomically) and read back by a restarted
plant; ``trace``: one line ``t`` + ``x y theta`` per vehicle per tick, flushed (what survives a
``kill -9``). The report has the true pose of every vehicle at every tick: the distributed run's
record (:mod:`formation_mpc.runtime.record`).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from threading import Event
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from formation_mpc.errors import InputError, NumericalError
from formation_mpc.onboard.auth import KeyRing
from formation_mpc.onboard.messages import StateMessage, encode
from formation_mpc.plant import plant_step
from formation_mpc.runtime.bus import DEFAULT_RUN, PLANT, Bus, check_run, pose_key, schedule_keys
from formation_mpc.runtime.gate import Gate
from formation_mpc.runtime.schedule import ScheduleMessage, judge_schedule
from formation_mpc.runtime.settings import RuntimeSettings, new_epoch
from formation_mpc.trajectory.feedback import hysteresis_wrap

__all__ = ["PlantConfig", "PlantNode", "plant_config", "read_plant_trace"]

FloatArray = NDArray[np.float64]
_EPS = 1e-9
_MAX_PIECES = 64  # per vehicle and step (a schedule has <= 8 segments, <= 1 s of noise instants)
_IMPLAUSIBLE = ("not-newer", "seq-jump", "epoch-from-future")  # kept out of the seq ranges


@dataclass(frozen=True, eq=False)
class PlantConfig:
    """The robots: ids in column order, start poses ``(3, m)``, goal heading (θ's wrap), the
    formation period ``h`` (wheel-noise instants) and the scenario's disturbances."""

    ids: tuple[str, ...]
    initial: FloatArray
    goal_heading: float
    h: float
    seed: int = 0
    wheel_noise_std: float = 0.0
    measurement_noise_std: float = 0.0


def plant_config(scenario: Any, no_noise: bool = False) -> PlantConfig:
    """The :class:`PlantConfig` of a scenario (``no_noise``: disturbances off)."""
    return PlantConfig(
        ids=tuple(scenario.tree.ids),
        initial=np.asarray(scenario.initial_poses, dtype=float).copy(),
        goal_heading=float(np.asarray(scenario.reference_goal, dtype=float)[2]),
        h=float(scenario.formation.h),
        seed=int(scenario.seed),
        wheel_noise_std=0.0 if no_noise else float(scenario.wheel_noise_std),
        measurement_noise_std=0.0 if no_noise else float(scenario.measurement_noise_std),
    )


class PlantNode:
    """Every vehicle's exact plant at wall-clock time, driven by the vehicles' schedules."""

    def __init__(
        self,
        config: PlantConfig,
        bus: Bus,
        *,
        settings: RuntimeSettings | None = None,
        keys: KeyRing | None = None,
        epoch: int | None = None,
        clock: Callable[[], float] = time.time,
        initial: Mapping[str, Sequence[float]] | None = None,
        run: str = DEFAULT_RUN,
    ) -> None:
        self.run_id = check_run(run)
        if keys is not None and keys.identity != PLANT:
            raise InputError("--keys", f"keys of {keys.identity!r}, not {PLANT!r}")
        self.config, self.bus, self.keys, self.clock = config, bus, keys, clock
        self.settings = rs = settings or RuntimeSettings()
        self.ids = config.ids
        m = len(self.ids)
        self.poses = np.asarray(config.initial, dtype=float).reshape(3, m).copy()
        for vid, pose in (initial or {}).items():
            if vid in self.ids:
                p = np.asarray(pose, dtype=float).reshape(-1)
                if p.shape != (3,) or not np.all(np.isfinite(p)):
                    raise InputError("--state-file", f"{vid}: expected three finite numbers")
                self.poses[:, self.ids.index(vid)] = p
        self.epoch = new_epoch() if epoch is None else int(epoch)
        columns = {vid: i for i, vid in enumerate(self.ids)}
        self.inbox = bus.subscribe(
            schedule_keys(run),
            gate=Gate("schedule", keys, columns, run=run, bounds=rs.filter, clock=clock),
            loss=rs.loss_in,
        )
        bus.declare_alive("plant", "0", run=run)
        self.schedules: list[ScheduleMessage | None] = [None] * m
        self.last: list[tuple[int, int] | None] = [None] * m
        self.last_time = [-math.inf] * m  # arrival of the last accepted schedule
        self.t: list[float | None] = [None] * m
        self.seq = [0] * m
        self.sent = self.dropped_out = 0
        self.dropped_seqs: dict[str, list[int]] = {vid: [] for vid in self.ids}
        self.rejected: dict[str, int] = {}
        self.schedule_seqs: dict[tuple[int, int], list[int]] = {}  # (col, epoch) -> lo, hi, n
        self.applied = [0] * m  # schedules accepted
        self.applied_saturated = [0] * m
        self.latency: list[float] = []  # schedule arrival - its first switch
        self._out_rng = np.random.default_rng(rs.loss_seed)
        streams = [np.random.SeedSequence([int(config.seed), i]).spawn(2) for i in range(m)]
        self._rng_wheel = [np.random.default_rng(q[0]) for q in streams]
        self._rng_meas = [np.random.default_rng(q[1]) for q in streams]
        self.noise = np.zeros((2, m))
        self._slot: list[int | None] = [None] * m
        self._times: list[float] = []
        self._log: list[FloatArray] = []

    # -- the plant ---------------------------------------------------------------------------
    def _move(self, i: int, until: float) -> None:
        """Vehicle ``i`` on exact arcs to ``until``: its schedule's switches, noise at ``jh``."""
        t = self.t[i]
        if t is None:
            self.t[i] = until
            return
        sch = self.schedules[i]
        col = self.poses[:, i : i + 1].copy()
        h, std = self.config.h, self.config.wheel_noise_std
        for _ in range(_MAX_PIECES):
            if t >= until - _EPS:
                break
            w = np.zeros(2) if sch is None else sch.wheels_at(t)
            nxt = min(until, math.inf if sch is None else sch.next_switch(t))
            noise = np.zeros(2)
            if std > 0.0 and np.any(w != 0.0):
                slot = math.floor(t / h + 1e-6)
                if slot != self._slot[i]:
                    self._slot[i] = slot
                    self.noise[:, i] = self._rng_wheel[i].normal(0.0, std, 2)
                noise = self.noise[:, i]
                nxt = min(nxt, (slot + 1) * h)
            col, _, clipped = plant_step(col, w.reshape(2, 1), noise.reshape(2, 1), nxt - t)
            self.applied_saturated[i] += int(clipped[0])
            t = nxt
        pose = np.asarray(col, dtype=float)[:, 0]
        gh = self.config.goal_heading
        pose[2] = float(gh + hysteresis_wrap(pose[2] - gh))
        if not np.all(np.isfinite(pose)):
            raise NumericalError(f"plant: non-finite pose of {self.ids[i]}")
        self.poses[:, i] = pose
        self.t[i] = max(t, until)

    def _read(self) -> None:
        """Schedules (gated in the callback), judged against the clock, each applied from its
        arrival on (the vehicle is integrated to that instant with the schedule before)."""
        bounds = self.settings.filter
        max_age = bounds.max_age
        for r in self.inbox.drain():
            msg: ScheduleMessage = r.message
            i = int(msg.vehicle)
            if not 0 <= i < len(self.ids):  # (the gate binds it to the key's vehicle)
                self.rejected["wrong-vehicle"] = self.rejected.get("wrong-vehicle", 0) + 1
                continue
            why = judge_schedule(
                msg, self.last[i], r.time, max_age, last_time=self.last_time[i], bounds=bounds
            )
            if why not in _IMPLAUSIBLE:  # (an implausible seq stretches no range)
                q = self.schedule_seqs.setdefault((i, msg.epoch), [msg.seq, msg.seq, 0])
                q[0], q[1], q[2] = min(q[0], msg.seq), max(q[1], msg.seq), q[2] + 1
            if why != "accepted":
                self.rejected[why] = self.rejected.get(why, 0) + 1
                continue
            t_i = self.t[i]
            self._move(i, r.time if t_i is None else max(r.time, t_i))
            self.latency.append(r.time - msg.start)  # (before a RELATIVE one's shift)
            if msg.relative and r.time > msg.start:  # durations from the arrival on
                msg = msg.shifted(r.time - msg.start)
            self.schedules[i] = msg
            self.last[i] = (msg.epoch, msg.seq)
            self.last_time[i] = r.time
            self.applied[i] += 1

    def step(self, now: float) -> None:
        """Apply what arrived (each schedule from its arrival on), integrate every vehicle to
        ``now``; publish the poses."""
        self._read()
        for i in range(len(self.ids)):
            self._move(i, now)
        self._times.append(now)
        self._log.append(self.poses.copy())
        std = self.config.measurement_noise_std
        for i, vid in enumerate(self.ids):
            meas = self.poses[:, i].copy()
            if std > 0.0:
                meas = meas + self._rng_meas[i].normal(0.0, std, 3)
            msg = StateMessage(
                epoch=self.epoch, seq=self.seq[i], send_time=self.clock(), vehicle=i,
                pose=tuple(meas.tolist()), time=now,
            )  # fmt: skip
            self.seq[i] += 1
            self.sent += 1
            if self.settings.loss_out > 0.0 and self._out_rng.random() < self.settings.loss_out:
                self.dropped_out += 1
                self.dropped_seqs[vid].append(msg.seq)
                continue
            frame = encode(msg)
            data = frame if self.keys is None else self.keys.seal(frame, (vid,))
            self.bus.publish(pose_key(self.run_id, vid), data)

    # -- the loop ----------------------------------------------------------------------------
    def run(
        self,
        duration: float,
        stop: Event | None = None,
        sleep: Callable[[float], None] = time.sleep,
        state_file: Path | None = None,
        trace: TextIO | None = None,
    ) -> dict[str, Any]:
        """Publish at ``t0 + k·tick`` (wall clock, the vehicles' ticks) for ``duration`` s or
        until ``stop``. A schedule need not wake the loop: it is applied from the arrival time
        its callback stamped (the vehicle is integrated to that instant first)."""
        tick = self.settings.tick
        t0 = math.ceil(self.clock() / tick) * tick
        k = 0
        while not (stop is not None and stop.is_set()):
            target = t0 + k * tick
            if target - t0 > duration + _EPS:
                break
            now = self.clock()
            if now < target:
                sleep(target - now)
                now = self.clock()
            self.step(now)
            if trace is not None:
                cells = " ".join(f"{v:.9f}" for v in self.poses.T.reshape(-1))
                trace.write(f"{now:.6f} {cells}\n")
                trace.flush()
            if state_file is not None:
                doc = {vid: self.poses[:, i].tolist() for i, vid in enumerate(self.ids)}
                tmp = state_file.with_name(state_file.name + ".tmp")
                tmp.write_text(json.dumps({"time": now, "poses": doc}), encoding="utf-8")
                os.replace(tmp, state_file)
            k = max(k + 1, int((now - t0) / tick + _EPS) + 1)
        return self.report()

    def report(self) -> dict[str, Any]:
        """Every tick's true poses and the counters (JSON-ready)."""
        lat = np.asarray(self.latency, dtype=float) * 1e3
        poses = np.asarray(self._log, dtype=float).reshape(-1, 3, len(self.ids))
        seqs: dict[str, list[list[int]]] = {vid: [] for vid in self.ids}
        for (i, e), (lo, hi, n) in sorted(self.schedule_seqs.items()):
            seqs[self.ids[i]].append([e, lo, hi, n])
        return {
            "plant": True,
            "epoch": self.epoch,
            "ids": list(self.ids),
            "ticks": len(self._times),
            "sent": self.sent,
            "pose_sent": dict(zip(self.ids, self.seq, strict=True)),  # seqs 0.. of each
            "dropped_out": self.dropped_out,
            "dropped_seqs": {k: list(v) for k, v in self.dropped_seqs.items()},
            "gate_rejected": dict(self.inbox.rejected),
            "rejected": dict(self.rejected),
            "schedule_seqs": seqs,
            "schedules_applied": dict(zip(self.ids, self.applied, strict=True)),
            "applied_saturated": dict(zip(self.ids, self.applied_saturated, strict=True)),
            "schedule_latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "schedule_latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "times": list(self._times),
            "poses": {vid: poses[:, :, i].tolist() for i, vid in enumerate(self.ids)},
        }


def read_plant_trace(text: str, ids: Sequence[str]) -> dict[str, Any]:
    """A plant ``--trace`` file as a report with times and poses only (a killed plant)."""
    m = len(ids)
    times: list[float] = []
    rows: list[list[float]] = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) != 1 + 3 * m:  # a line cut by a kill
            continue
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            continue
        times.append(vals[0])
        rows.append(vals[1:])
    arr = np.asarray(rows, dtype=float).reshape(-1, m, 3)
    return {
        "plant": True,
        "ids": list(ids),
        "times": times,
        "poses": {vid: arr[:, i, :].tolist() for i, vid in enumerate(ids)},
    }

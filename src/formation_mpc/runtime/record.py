"""A distributed run as a :class:`~formation_mpc.simulation.result.SimulationResult`.

``formation-mpc run --distributed`` collects the coordinator's and the vehicles' JSON reports
(``CoordinatorReport.to_dict``, ``VehicleReport.to_dict``; one file per process incarnation, a
restarted process adds one) and rebuilds the record ``simulate`` produces, so that
:func:`~formation_mpc.simulation.metrics.compute_metrics` computes the same ``metrics.json``.

Time base: ``t = 0`` is the first coordinator's first sample time (wall clock, every process on
one clock or NTP-synchronised); the record covers ``[0, duration]`` on a grid of ``step``
seconds. Vehicle poses are the true poses of the plant stand-in's ticks (its reports, or the
trace of a killed plant incarnation) when the run had one, else the vehicles' own per-tick true
poses, linearly interpolated onto the grid (across a frozen or killed process too); wheels and
flags are the vehicles' last tick's (held). The
reference's pose is exact: the coordinator's sampled pose moved on the corner's arc up to the
entry stop (what every vehicle propagates). Not measured by the processes, hence empty in the
record: the per-lookup timing (``formation_eval_s``) and the matrices of each period.

:func:`communication` (:mod:`formation_mpc.runtime.counts`) adds the counts of the messages
(:data:`COMM_KEYS`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation_mpc.errors import InputError
from formation_mpc.onboard.modes import DockingStatus, ReferenceMode, StateFlag, reference_mode
from formation_mpc.runtime.counts import COMM_KEYS, _t0, communication
from formation_mpc.scheme.config import Scenario
from formation_mpc.scheme.coordinator import Scheme
from formation_mpc.simulation.recorder import describe_run
from formation_mpc.simulation.result import Event, SimulationResult
from formation_mpc.vehicle import arc_step

__all__ = ["COMM_KEYS", "communication", "distributed_result", "read_trace"]

FloatArray = NDArray[np.float64]
Report = Mapping[str, Any]


def _periods(coordinators: Sequence[Report]) -> dict[str, FloatArray]:
    """Every period of every coordinator incarnation, in time order."""
    keys = ("sample_times", "reference", "corners", "stop_after", "feasible", "solve_ms")
    rows: dict[str, list[Any]] = {k: [] for k in (*keys, "statuses", "arrived")}
    for c in coordinators:
        log = c["log"]
        arrived_at = math.inf if c["arrived_at"] is None else float(c["arrived_at"])
        for k in keys:
            rows[k].extend(log[k])
        rows["statuses"].extend(log["statuses"])
        rows["arrived"].extend(t >= arrived_at for t in log["sample_times"])
    order = np.argsort(np.asarray(rows["sample_times"], dtype=float), kind="stable")
    return {k: np.asarray(v)[order] for k, v in rows.items()}


def _reference_at(
    p: Mapping[str, NDArray[Any]], t: FloatArray
) -> tuple[FloatArray, NDArray[np.int64]]:
    """The reference's world pose ``(T, 3)`` at wall times ``t``, and the mode on each."""
    s = p["sample_times"]
    k = np.clip(np.searchsorted(s, t, side="right") - 1, 0, s.size - 1)
    dt = np.clip(t - s[k], 0.0, None)
    on = (dt < p["stop_after"][k]) & ~p["arrived"][k].astype(bool)
    wheels = np.where(on[None, :], p["corners"][k].T, 0.0)
    pose = arc_step(p["reference"][k].T, wheels, np.minimum(dt, p["stop_after"][k])).T
    modes = np.array(
        [
            int(reference_mode(w)) if o else int(ReferenceMode.STOP)
            for w, o in zip(wheels.T, on, strict=True)
        ],
        dtype=np.int64,
    )
    return np.asarray(pose, dtype=float), modes


def _vehicle_rows(reports: Sequence[Report]) -> dict[str, NDArray[Any]]:
    """The ticks of every incarnation of one vehicle, in time order.

    A report without ``wheels`` is a trace (:func:`read_trace`: a process killed before it could
    write its report); its wheels count as 0.
    """
    cols = ("times", "poses", "wheels", "wheels_trajectory", "wheels_formation", "flags")
    rows: dict[str, list[Any]] = {k: [] for k in cols}
    for r in reports:
        n = len(r["times"])
        for k in cols:
            rows[k].extend(r[k] if k in r else [[0.0, 0.0]] * n)
    if not rows["times"]:
        raise InputError("vehicle", f"{reports[0]['vehicle'] if reports else '?'}: no ticks")
    order = np.argsort(np.asarray(rows["times"], dtype=float), kind="stable")
    return {k: np.asarray(v)[order] for k, v in rows.items()}


def _plant_rows(plants: Sequence[Report], ids: Sequence[str]) -> tuple[FloatArray, Any] | None:
    """Times ``(T,)`` and true poses ``(T, 3, m)`` of every plant incarnation, in time order."""
    times: list[float] = []
    rows: list[Any] = []
    for p in plants:
        n = len(p["times"])
        if n == 0:
            continue
        times.extend(p["times"])
        rows.append(np.stack([np.asarray(p["poses"][vid], dtype=float) for vid in ids], axis=2))
    if not times:
        return None
    order = np.argsort(np.asarray(times, dtype=float), kind="stable")
    return np.asarray(times, dtype=float)[order], np.concatenate(rows, axis=0)[order]


def distributed_result(
    scenario: Scenario,
    scheme: Scheme,
    coordinators: Sequence[Report],
    vehicles: Mapping[str, Sequence[Report]],
    duration: float,
    *,
    step: float = 0.02,
    wall_time_s: float = 0.0,
    plants: Sequence[Report] = (),
) -> SimulationResult:
    """The record of the run (module docstring); ``vehicles``: id -> its reports; ``plants``:
    the plant stand-in's reports (its true poses are the record's poses)."""
    ids = scenario.tree.ids
    m = len(ids)
    t0 = _t0(coordinators)
    rel = np.arange(0.0, duration + 0.5 * step, step)
    rel[-1] = min(rel[-1], duration)
    wall = t0 + rel
    per = _periods(coordinators)
    ref, modes_all = _reference_at(per, wall)
    poses = np.empty((rel.size, 3, m))
    n_int = rel.size - 1
    traj = np.zeros((n_int, 2, m))
    form = np.zeros((n_int, 2, m))
    cmd = np.zeros((n_int, 2, m))
    flags = np.zeros((n_int, m), dtype=np.int64)
    truth = _plant_rows(plants, ids)
    for i, vid in enumerate(ids):
        v = _vehicle_rows(vehicles.get(vid, ()))
        pt, pp = (v["times"], v["poses"]) if truth is None else (truth[0], truth[1][:, :, i])
        for c in range(3):
            poses[:, c, i] = np.interp(wall, pt, pp[:, c])
        k = np.clip(np.searchsorted(v["times"], wall[:-1], side="right") - 1, 0, None)
        cmd[:, :, i] = v["wheels"][k]
        traj[:, :, i] = v["wheels_trajectory"][k]
        form[:, :, i] = v["wheels_formation"][k]
        flags[:, i] = v["flags"][k]
    events = _events(per, ids, t0, duration)
    opts = scheme.options
    total = {
        k: sum(int(r.get(k, 0)) for rs in vehicles.values() for r in rs)
        for k in (
            "formation_evaluations", "outside_law", "applied_saturated", "formation_saturated",
            "physical_saturated", "corner_disagreements",
        )
    }  # fmt: skip
    in_run = (per["sample_times"] >= t0) & (per["sample_times"] <= t0 + duration)
    dock_ms = np.concatenate(
        [np.asarray(c["log"]["docking_solve_ms"], dtype=float) for c in coordinators]
    )
    dock_ok = np.concatenate(
        [np.asarray(c["log"]["docking_feasible"], dtype=bool) for c in coordinators]
    )
    return SimulationResult(
        **describe_run(scenario, scheme),
        duration=float(duration),
        times=rel,
        poses=poses,
        reference=ref,
        geometry_heading=np.zeros(rel.size),
        wheels_trajectory=traj,
        wheels_formation=form,
        wheels_commanded=cmd,
        wheels_applied=cmd.copy(),  # the noisy wheels stay inside the vehicle's plant
        reference_wheels=np.zeros((n_int, 2)),
        modes=modes_all[:-1],
        docking=(flags & StateFlag.DOCKING) != 0,
        parked=(flags & StateFlag.PARKED) != 0,
        carried=(flags & StateFlag.CARRIED) != 0,
        trajectory_times=per["sample_times"][in_run] - t0,
        trajectory_matrices=np.full((int(in_run.sum()), 2, 4), np.nan),
        trajectory_corners=per["corners"][in_run].astype(float).reshape(-1, 2),
        trajectory_states=np.full((int(in_run.sum()), 3), np.nan),
        trajectory_stop=per["stop_after"][in_run].astype(float),
        trajectory_solve_s=1e-3 * per["solve_ms"][in_run].astype(float),
        trajectory_feasible=per["feasible"][in_run].astype(bool),
        trajectory_arrived=per["arrived"][in_run].astype(bool),
        docking_solve_s=1e-3 * dock_ms,
        docking_feasible=dock_ok,
        formation_times=np.zeros(0),
        formation_modes=np.zeros(0, dtype=np.int64),
        formation_eval_s=np.zeros(0),
        formation_evaluated=np.zeros(0, dtype=np.int64),
        formation_parameters=None,
        n_outside_law=total["outside_law"],
        n_formation_saturated=total["formation_saturated"],
        n_physical_saturated=total["physical_saturated"],
        n_applied_saturated=total["applied_saturated"],
        n_formation_evaluations=total["formation_evaluations"],
        n_corner_disagreements=total["corner_disagreements"],
        events=events,
        wall_time_s=float(wall_time_s),
        law_load_s=float(scheme.laws.load_s),
        options={
            "geometry": opts.geometry,
            "evaluation": opts.evaluation,
            "docking": opts.docking,
            "dock_radius": scheme.dock_radius,
            "dock_alpha": scheme.dock_alpha,
            "carry_subtree": opts.carry_subtree,
            "fallback": opts.fallback,
            "max_step": step,
            "forbidden": [z.to_dict() for z in scheme.laws.settings[0].forbidden],
            "distributed": True,
        },
        transient_s=float(scenario.transient_s),
        hold_s=float(scenario.hold_s),
    )


def _events(
    per: Mapping[str, NDArray[Any]], ids: Sequence[str], t0: float, duration: float
) -> tuple[Event, ...]:
    """Arrival and docking transitions from the coordinators' period logs."""
    out: list[Event] = []
    s = per["sample_times"] - t0
    keep = s <= duration + 1e-9
    arrived = np.flatnonzero(per["arrived"].astype(bool) & keep)
    if arrived.size:
        out.append(Event(float(s[arrived[0]]), "arrived", ""))
    st = per["statuses"].astype(np.int64).reshape(s.size, -1)
    for k in range(1, s.size):
        if not keep[k]:
            break
        for i in np.flatnonzero(st[k] != st[k - 1]):
            a, b = int(st[k - 1, i]), int(st[k, i])
            if b == DockingStatus.DOCKING:
                out.append(Event(float(s[k]), "dock-start", ids[int(i)]))
            elif b == DockingStatus.PARKED and a == DockingStatus.DOCKING:
                out.append(Event(float(s[k]), "docked", ids[int(i)]))
            elif b == DockingStatus.PARKED:
                out.append(Event(float(s[k]), "parked", ids[int(i)]))
    return tuple(out)


def read_trace(text: str, vehicle_id: str) -> dict[str, Any]:
    """A vehicle's ``--trace`` file (one line ``t x y theta flags`` per tick) as a report."""
    times: list[float] = []
    poses: list[list[float]] = []
    flags: list[int] = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) != 5:  # a line cut by a kill
            continue
        try:
            t, x, y, th, f = (float(v) for v in parts)
        except ValueError:
            continue
        times.append(t)
        poses.append([x, y, th])
        flags.append(int(f))
    return {"vehicle": vehicle_id, "times": times, "poses": poses, "flags": flags}

"""What a vehicle process records: one :class:`VehicleTick` per tick, a :class:`VehicleReport`
per run (JSON-ready; ``formation-mpc vehicle --report`` and ``run --distributed`` read it)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation_mpc.onboard.controller import combine_wheels
from formation_mpc.onboard.modes import STATUS_NAMES, DockingStatus
from formation_mpc.trajectory.feedback import to_goal_frame

__all__ = ["CoordinatorReport", "VehicleReport", "VehicleTick", "vehicle_report"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class VehicleTick:
    """One tick of a vehicle: its pose, the wheels it now holds and its status."""

    time: float
    pose: FloatArray  # (3,) world
    trajectory_wheels: FloatArray  # (2,) corner (0 after the entry stop)
    formation_wheels: FloatArray  # (2,)
    safe_mode: bool
    status: str  # the filter's reason ("ok", "no-parameters", "hold-expired", ...)
    docking: bool
    parked: bool
    flags: int
    carried: bool = False  # applies a docking ancestor's corners


@dataclass(frozen=True)
class VehicleReport:
    """A vehicle run: one row per tick, plus counters (JSON-ready through :meth:`to_dict`)."""

    vehicle_id: str
    times: FloatArray
    poses: FloatArray  # (T, 3)
    wheels: FloatArray  # (T, 2) trajectory + formation wheels held after each tick (saturated)
    safe_mode: NDArray[np.bool_]
    statuses: tuple[str, ...]
    accepted: int
    rejected: dict[str, int]
    bad_messages: int
    formation_evaluations: int
    outside_law: int
    no_parent: int
    applied_saturated: int  # plant intervals whose noisy wheels were clipped to the limit
    latency_s: FloatArray  # receive time − send time of every accepted parameter message
    coordinator_log: tuple[tuple[float, bool], ...]  # (time, alive) liveliness changes
    goal: FloatArray
    sent: int = 0  # state messages sent (including those dropped by loss injection)
    dropped_out: int = 0  # state messages dropped by the outgoing loss injection
    dropped_seqs: tuple[int, ...] = ()  # their seqs
    gate_rejected: dict[str, int] | None = None  # parameter payloads rejected before queueing
    parent_gate_rejected: dict[str, int] | None = None  # parent states rejected before queueing
    flags: NDArray[np.int64] | None = None  # (T,) state flags of each tick
    wheels_trajectory: FloatArray | None = None  # (T, 2) corner held after each tick
    wheels_formation: FloatArray | None = None  # (T, 2)
    param_seqs: tuple[tuple[int, int, int, int], ...] = ()  # (epoch, lo, hi, count) queued
    param_superseded: tuple[tuple[int, int, int, int], ...] = ()  # (epoch, lo, hi, count)
    epoch: int = 0  # this process's state epoch
    formation_saturated: int = 0  # lookups clipped to the formation share
    physical_saturated: int = 0  # ticks whose commanded sum was clipped to the limit
    parent_stale_events: int = 0  # times the parent's state went stale (after it was seen)
    corner_disagreements: int = 0  # periods with an own corner other than the reference's
    plant_link: dict[str, Any] | None = None  # with the plant stand-in: runtime.driver counts

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary, with the trajectory (times, poses, safe-mode flags)."""

        def dist(p: FloatArray) -> float:
            return float(np.linalg.norm(to_goal_frame(p, self.goal)[:, 0]))

        safe_idx = np.flatnonzero(self.safe_mode)
        lat = self.latency_s.size > 0
        active = np.flatnonzero(~self.safe_mode)
        return {
            "vehicle": self.vehicle_id,
            "ticks": int(self.times.size),
            "initial_pose": [float(v) for v in self.poses[0]] if self.times.size else None,
            "final_pose": [float(v) for v in self.poses[-1]] if self.times.size else None,
            "initial_goal_distance": dist(self.poses[0]) if self.times.size else None,
            "final_goal_distance": dist(self.poses[-1]) if self.times.size else None,
            "first_active_time": float(self.times[active[0]]) if active.size else None,
            "last_active_time": float(self.times[active[-1]]) if active.size else None,
            "safe_mode_final": bool(self.safe_mode[-1]) if self.times.size else None,
            "safe_ticks": int(safe_idx.size),
            "accepted": self.accepted,
            "rejected": dict(self.rejected),
            "bad_messages": self.bad_messages,
            "gate_rejected": dict(self.gate_rejected or {}),
            "sent": self.sent,
            "dropped_out": self.dropped_out,
            "dropped_seqs": list(self.dropped_seqs),
            "formation_evaluations": self.formation_evaluations,
            "outside_law": self.outside_law,
            "no_parent": self.no_parent,
            "applied_saturated": self.applied_saturated,
            "latency_ms_median": float(1e3 * np.median(self.latency_s)) if lat else None,
            "latency_ms_max": float(1e3 * np.max(self.latency_s)) if lat else None,
            "coordinator_liveliness": [[float(t), bool(a)] for t, a in self.coordinator_log],
            "times": [float(t) for t in self.times],
            "poses": [[float(v) for v in p] for p in self.poses],
            "wheels": [[float(v) for v in w] for w in self.wheels],
            "safe_mode": [bool(s) for s in self.safe_mode],
            "statuses": list(self.statuses),
            "flags": [] if self.flags is None else [int(f) for f in self.flags],
            "wheels_trajectory": _rows(self.wheels_trajectory),
            "wheels_formation": _rows(self.wheels_formation),
            "latency_ms": [float(1e3 * v) for v in self.latency_s],
            "parent_gate_rejected": dict(self.parent_gate_rejected or {}),
            "param_seqs": [list(q) for q in self.param_seqs],
            "param_superseded": [list(q) for q in self.param_superseded],
            "epoch": self.epoch,
            "formation_saturated": self.formation_saturated,
            "physical_saturated": self.physical_saturated,
            "parent_stale_events": self.parent_stale_events,
            "corner_disagreements": self.corner_disagreements,
            "plant_link": self.plant_link,
        }


@dataclass(frozen=True)
class CoordinatorReport:
    """What a coordinator run did (JSON-ready through :meth:`to_dict`)."""

    epoch: int
    periods: int
    messages: int
    sample_times: FloatArray
    reference: FloatArray  # (K, 3) world pose of the reference at each sample
    corners: FloatArray  # (K, 2)
    solve_ms: FloatArray  # (K,)
    statuses: IntArray  # (K, M) scheme.FOLLOWING / DOCKING / CARRIED / PARKED in each period
    ids: tuple[str, ...]  # the vehicles' ids (columns of ``statuses``)
    arrived_at: float  # sample time of the first period with the reference in Θ (nan if never)
    late_periods: int  # periods started more than one tick late (machine overloaded)
    rejected: dict[str, int] | None = None  # state messages rejected, by reason
    restarts: tuple[int, ...] = ()  # vehicle restarts seen (new state epoch), per vehicle
    dropped_out: int = 0  # parameter messages dropped by the outgoing loss injection
    stop_after: FloatArray | None = None  # (K,) the reference's entry stop in each period
    feasible: NDArray[np.bool_] | None = None  # (K,) the reference's solve was feasible
    docking_solve_ms: FloatArray | None = None  # (D,) every docking solve
    docking_feasible: NDArray[np.bool_] | None = None  # (D,)
    dropped_seqs: tuple[int, ...] = ()  # seqs dropped by the outgoing loss injection
    state_seqs: dict[str, list[list[int]]] | None = None  # id -> [[epoch, lo, hi, count], ...]
    state_superseded: dict[str, list[list[int]]] | None = None  # dropped for a newer one, same
    resumed: bool = False  # started from a --state-file checkpoint
    t_start: float = math.nan  # first period of the first incarnation (carried by checkpoints)
    holds: int = 0  # periods of fleet hold (a vehicle lost)
    lost_events: int = 0  # times a vehicle became lost

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary."""
        solve = self.solve_ms if self.solve_ms.size else np.zeros(1)
        return {
            "epoch": self.epoch,
            "periods": self.periods,
            "messages": self.messages,
            "final_reference": [float(v) for v in self.reference[-1]] if self.periods else None,
            "arrived_at": None if math.isnan(self.arrived_at) else float(self.arrived_at),
            "solve_ms_median": float(np.median(solve)),
            "solve_ms_max": float(np.max(solve)),
            "late_periods": self.late_periods,
            "rejected": dict(self.rejected or {}),
            "restarts": dict(zip(self.ids, self.restarts, strict=False)),
            "dropped_out": self.dropped_out,
            "final_status": (
                {v: STATUS_NAMES[int(s)] for v, s in zip(self.ids, self.statuses[-1], strict=True)}
                if self.periods
                else None
            ),
            "dock_periods": {
                v: int(np.count_nonzero(self.statuses[:, i] == DockingStatus.DOCKING))
                for i, v in enumerate(self.ids)
            },
            "resumed": self.resumed,
            "holds": self.holds,
            "lost_events": self.lost_events,
            "t_start": None if math.isnan(self.t_start) else float(self.t_start),
            "dropped_seqs": list(self.dropped_seqs),
            "state_seqs": dict(self.state_seqs or {}),
            "state_superseded": dict(self.state_superseded or {}),
            "log": {  # one entry per period (run --distributed rebuilds the run from it)
                "sample_times": self.sample_times.tolist(),
                "reference": self.reference.tolist(),
                "corners": self.corners.tolist(),
                "stop_after": [] if self.stop_after is None else self.stop_after.tolist(),
                "feasible": [] if self.feasible is None else self.feasible.tolist(),
                "solve_ms": self.solve_ms.tolist(),
                "statuses": self.statuses.tolist(),
                "docking_solve_ms": []
                if self.docking_solve_ms is None
                else self.docking_solve_ms.tolist(),
                "docking_feasible": []
                if self.docking_feasible is None
                else self.docking_feasible.tolist(),
            },
        }


def _rows(a: FloatArray | None) -> list[list[float]]:
    return [] if a is None else [[float(v) for v in r] for r in a]


def vehicle_report(node: Any) -> VehicleReport:
    """The report of a :class:`~formation_mpc.runtime.vehicle_node.VehicleNode`: every tick so
    far and the counters."""
    log = node._log
    alive_log = tuple((t, a) for t, _, a in node.coordinators.log)
    return VehicleReport(
        vehicle_id=node.vehicle_id,
        times=np.array([x.time for x in log], dtype=float),
        poses=np.array([x.pose for x in log], dtype=float).reshape(-1, 3),
        wheels=np.array(
            [combine_wheels(x.trajectory_wheels, x.formation_wheels)[0] for x in log],
            dtype=float,
        ).reshape(-1, 2),
        safe_mode=np.array([x.safe_mode for x in log], dtype=bool),
        statuses=tuple(x.status for x in log),
        accepted=node.filter.accepted,
        rejected={
            **node.filter.rejected,
            **{f"state:{k}": v for k, v in node.state_rejected.items()},
        },
        bad_messages=sum(node.params.rejected.values())
        + sum(node.parent_inbox.rejected.values() if node.parent_inbox else ()),
        gate_rejected=dict(node.params.rejected),
        parent_gate_rejected=dict(node.parent_inbox.rejected) if node.parent_inbox else {},
        flags=np.array([x.flags for x in log], dtype=np.int64),
        wheels_trajectory=np.array([x.trajectory_wheels for x in log]).reshape(-1, 2),
        wheels_formation=np.array([x.formation_wheels for x in log]).reshape(-1, 2),
        param_seqs=tuple((e, *v) for e, v in sorted(node._param_seqs.items())),
        param_superseded=tuple((e, *v) for e, v in sorted(node._param_superseded.items())),
        epoch=node.epoch,
        formation_saturated=node.formation_saturated,
        physical_saturated=node.physical_saturated,
        parent_stale_events=node.parent_stale_events,
        corner_disagreements=node.corner_disagreements,
        plant_link=None if node.remote is None else node.remote.counters(node.epoch),
        sent=node.sent,
        dropped_out=node.dropped_out,
        dropped_seqs=tuple(node.dropped_seqs),
        formation_evaluations=node.formation_evaluations,
        outside_law=node.outside_law,
        no_parent=node.no_parent,
        applied_saturated=node.applied_saturated,
        latency_s=np.asarray(node._latency, dtype=float),
        coordinator_log=alive_log,
        goal=node.goal_slot.copy(),
    )

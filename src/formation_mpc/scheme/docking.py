"""The docking step (DESIGN.md, §5.3): after the reference's arrival, each follower outside its
docking ball parks with its own matrix, top-down, its subtree carried rigidly.

:func:`docking_update` is the status transition (shared by the simulation and the runtime's
coordinator), :func:`docking_command` one follower's own parking solve, and the defaults of
the ball and the docking share are derived here (:func:`default_dock_radius`,
:func:`default_dock_alpha`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from formation_mpc.onboard.modes import DockingStatus
from formation_mpc.trajectory.feedback import to_goal_frame
from formation_mpc.trajectory.mpc import TrajectoryMPC
from formation_mpc.trajectory.settings import CircleObstacle
from formation_mpc.trajectory.target import in_target

if TYPE_CHECKING:
    from formation_mpc.scheme.coordinator import Scheme

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


def default_dock_radius(target_radius: float, slot_tolerance: float) -> float:
    """The docking ball when none is given: ``min(ρ, 0.4·slot_tolerance)``.

    A docked follower is then within ``0.4·tol`` of its slot in ``(x, y, θ)`` (0.04 m and
    0.04 rad at the tolerance 0.1 m), so two docked neighbours are within ``0.8·tol`` of their
    relative slot, and a measurement error of up to ``0.1·tol`` still leaves every follower
    within half the tolerance.
    """
    return float(min(target_radius, 0.4 * slot_tolerance))


def default_dock_alpha(alpha: float) -> float:
    """A docking follower's wheel share when none is given: ``α/2``.

    The lattice effect (DESIGN.md): bang-bang motion comes in quanta of ``2α_dδ``; at α = 0.7,
    δ = π/24 that is 0.18 m, over four times the 0.04 m ball, and a 100-vehicle tree shuttles
    on the rim (measured in BENCHMARKS.md). Halving it (0.09 m) docks every shipped scenario;
    the formation layer is off while a follower docks, so nothing else needs the share.
    """
    return 0.5 * float(alpha)


@dataclass(frozen=True)
class DockingUpdate:
    """The followers' docking status after one trajectory instant (see :func:`docking_update`)."""

    status: IntArray  # (M,) FOLLOWING, DOCKING, CARRIED or PARKED
    carrier: IntArray  # (M,) the docking ancestor a CARRIED follower moves with, else −1
    started: IntArray  # followers that start docking now
    finished: IntArray  # followers whose docking ended now (docked: in the ball, settled)


def docking_update(
    status: IntArray,
    slot_error: FloatArray,
    in_dock_ball: BoolArray,
    parent_index: IntArray,
    tolerance: float,
    *,
    carry_subtree: bool = True,
) -> DockingUpdate:
    """Docking transitions at one trajectory instant once the reference is inside Θ.

    ``in_dock_ball``: docked (:meth:`Scheme.in_dock_ball
    <formation_mpc.scheme.coordinator.Scheme.in_dock_ball>`: inside the docking ball and
    settled along its heading). Vehicles are visited in tree (topological) order, parents
    first. A docking follower whose own slot-relative state is docked is parked. A following
    (or carried) follower with a docking ancestor is *carried* by the nearest one (it applies that
    ancestor's corners, so the subtree translates rigidly and its relative geometry is kept);
    otherwise it starts docking unless its slot-relative state ``(x, y, θ)`` is already docked
    (and within ``tolerance`` of its slot, which a ball no larger than the
    tolerance implies), else it is parked: every follower ends in its docking ball. Parked
    followers stay parked (they stand still, so nothing but measurement noise could change
    their error). Only the top-most vehicle of an off-slot subtree docks first; its children
    are judged again, relative to their goal slots, once it is parked.
    """
    new = np.asarray(status, dtype=np.int64).copy()
    in_ball = np.asarray(in_dock_ball, dtype=bool)
    finished = np.flatnonzero((new == DockingStatus.DOCKING) & in_ball)
    new[finished] = DockingStatus.PARKED
    carrier = np.full(new.shape[0], -1, dtype=np.int64)
    started: list[int] = []
    for k in range(new.shape[0]):
        if new[k] not in (DockingStatus.FOLLOWING, DockingStatus.CARRIED):
            continue
        p = int(parent_index[k])
        anc = -1
        if carry_subtree and p >= 0:
            anc = p if new[p] == DockingStatus.DOCKING else int(carrier[p])
        if anc >= 0:
            new[k] = DockingStatus.CARRIED
            carrier[k] = anc
        elif float(slot_error[k]) > tolerance or not bool(in_ball[k]):
            new[k] = DockingStatus.DOCKING
            started.append(k)
        else:
            new[k] = DockingStatus.PARKED
    return DockingUpdate(new, carrier, np.asarray(started, dtype=np.int64), finished)


@dataclass(frozen=True)
class DockingCommand:
    """One follower's own parking matrix (the docking step)."""

    vehicle: int  # column of the follower
    matrix: FloatArray  # (2, 4)
    goal: FloatArray  # (3,) world pose of its goal slot
    solve_time_s: float
    feasible: bool


def docking_command(
    scheme: Scheme,
    k: int,
    measured: FloatArray,
    reference: FloatArray,
    carried: IntArray | None = None,
) -> DockingCommand:
    """Follower ``k``'s own parking solve: goal = its slot, other vehicles as obstacles.

    ``carried``: the followers that apply ``k``'s corners (its subtree); they translate
    rigidly with it, so their offsets join its footprint (checked against the obstacles).
    """
    goal = scheme.goal_slots[:, k].copy()
    if bool(in_target(to_goal_frame(measured[:, k].reshape(3, 1), goal), scheme.dock_radius)[0]):
        # inside its docking ball the follower's law is the settle drive, whatever the matrix
        # (trajectory.target.settle_corners): no solve
        return DockingCommand(int(k), np.zeros((2, 4)), goal, 0.0, True)
    pos = measured[:2, k]
    sub = np.zeros(0, dtype=np.int64) if carried is None else np.asarray(carried, np.int64)
    footprint = np.column_stack([np.zeros(2), measured[:2, sub] - pos[:, None]])
    others = np.setdiff1d(np.arange(scheme.n), np.append(sub, k))
    d = np.hypot(*(measured[:2, others] - pos[:, None]))
    extent = float(np.max(np.hypot(*footprint)))
    reach = float(np.hypot(*(goal[:2] - pos))) + scheme.options.dock_obstacle_range + extent
    near = others[d <= reach]
    obstacles = scheme.trajectory_settings.obstacles + tuple(
        CircleObstacle(
            float(measured[0, j]), float(measured[1, j]), scheme.scenario.safety_distance
        )
        for j in near
    )
    if not scheme.scenario.reference_virtual:  # a real reference is one more vehicle
        r = CircleObstacle(
            float(reference[0]), float(reference[1]), scheme.scenario.safety_distance
        )
        obstacles = (*obstacles, r)
    settings = replace(
        scheme.trajectory_settings,
        obstacles=obstacles,
        box=None,
        target_radius=scheme.dock_radius,
        alpha=scheme.dock_alpha,
    )
    margin = scheme.options.dock_box_margin
    if margin is not None:
        # bound the excursion: every footprint point stays in the box spanned by its start
        # and its goal, grown by the margin (a clean manoeuvre, no swing-out)
        pts = pos[:, None] + footprint
        ends = np.column_stack([pts, goal[:2, None] + footprint])
        lo, hi = ends.min(axis=1) - margin, ends.max(axis=1) + margin
        boxed = replace(settings, box=(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])))
        cmd = TrajectoryMPC(boxed).solve(measured[:, k], goal, footprint=footprint)
        if not cmd.feasible:  # too tight for this start: the unboxed problem
            cmd = TrajectoryMPC(settings).solve(measured[:, k], goal, footprint=footprint)
    else:
        cmd = TrajectoryMPC(settings).solve(measured[:, k], goal, footprint=footprint)
    return DockingCommand(
        vehicle=int(k),
        matrix=np.asarray(cmd.matrices[0], dtype=float),
        goal=goal,
        solve_time_s=float(cmd.solve_time_s),
        feasible=bool(cmd.feasible),
    )

"""The two control layers together (§3, §5.3): a coordinator and the vehicles' control step.

**Coordinator** (runs at the trajectory rate ``δ``): solves the trajectory MPC (25)-(30) for the
reference vehicle (virtual by default) with the footprint of every vehicle's slot checked against
the obstacles (body geometry: the slots at every heading ψ can reach within the horizon,
:meth:`Scheme.obstacle_footprint`), and broadcasts one ``2×4`` matrix ``A_1`` plus the
reference's sampled state. Once the reference is inside its target Θ, each follower farther
than the slot tolerance from its goal slot is *docked*: the coordinator solves that follower's
own parking MPC (goal = its slot, the other vehicles as obstacles) and sends it its own matrix —
still no optimisation on any vehicle.
A docking follower is done once its own slot-relative state is inside the docking ball
(``SchemeOptions.dock_radius``, default ``min(ρ, 0.4·slot_tolerance)``, :func:`default_dock_radius`)
under the docking share (``dock_alpha``, default ``α/2``: the lattice effect,
:func:`default_dock_alpha`); it then stands still, as does every follower already inside its
docking ball when the reference arrives (every follower outside it docks).
With docking off, the simulation keeps each follower's formation law (stop mode, ``v_n = 0``)
running until it is within the tolerance, then parks it.
Docking goes top-down (:func:`docking_update`): only the top-most off-slot vehicle of a subtree
docks, and its descendants are *carried* — they apply its corners, so the subtree translates
rigidly and keeps its shape instead of being dragged out of it (their offsets join its footprint
in its parking MPC) — and are judged again once it is parked. Optionally (``dock_box_margin``,
off by default) a docking manoeuvre is bounded to the box spanned by its start and goal grown by
the margin (no swing-out), unbounded when that is infeasible; measured in docs/simulation.md, it
can also trap the follower turning in place when the docking ball is below the motion quantum.

**Vehicle step** (no optimiser anywhere): the trajectory part is ``k^{A_1}`` (19)-(24) evaluated
at the reference's sampled state (default, ``evaluation="reference"``: every vehicle applies the
same corner and a world-fixed formation is translated rigidly) or at the vehicle's own state
relative to its slot (``evaluation="own"``). The formation part is the explicit law (39) of the
current reference mode, a lookup, at the parameter ``e = z − z_parent − (z̃1, z̃2, 0)`` built from
the vehicle's and its parent's measured states and rotated into the reference's heading frame
(DESIGN.md, "Formation layer"). ``(v_l, v_w)`` become wheels with the map of (8)-(10)
(:func:`~formation_mpc.vehicle.speeds_to_wheels`), are clipped to the formation share ``1 − α``,
added to the trajectory corner (share ``α``) and saturated to the physical limit 1 (§5.3);
every clipping is counted.

**Reference modes**: under bang-bang control the reference's speed is ``+2α`` (forward), ``−2α``
(reverse) or 0 (turning in place, or stopped). One explicit law per distinct nominal speed is
compiled offline (:func:`compile_mode_laws`, cached on disk by a hash of its settings) and only
looked up at run time; the ``v_n = 0`` law acts on ``(e1, e3)`` with ``e2`` a bounded parameter.

**Geometries** (DESIGN.md, "Formation geometry under the two layers"): ``"world"`` (default) keeps
the offsets fixed in the world frame; ``"body"`` rotates them with the *geometry heading* ψ. With
``hold_heading_during_turns`` (default) ψ is held while the reference turns in place and slews
toward the reference heading at a bounded rate only while it drives — the trick that removes the
infeasible demands of a strictly body-fixed slot during turns. The formation error is reported
against the geometry actually commanded (ψ), and the lag ``|ψ − θ_ref|`` is recorded so a strict
body-frame error can be computed too. Both geometries end with the docking step (the final
re-forming manoeuvre of the body geometry).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation_mpc.errors import InputError
from formation_mpc.formation.laws import ModeLaws
from formation_mpc.onboard.controller import ControllerConfig, VehicleController
from formation_mpc.onboard.modes import reference_mode
from formation_mpc.scheme.config import Scenario, SchemeOptions
from formation_mpc.scheme.docking import (
    DockingCommand,
    default_dock_alpha,
    default_dock_radius,
    docking_command,
)
from formation_mpc.scheme.geometry import (
    default_slew_rate,
    frame_offsets,
    inflate,
    rotation_footprint,
    update_geometry_heading,
)
from formation_mpc.trajectory.feedback import to_goal_frame
from formation_mpc.trajectory.mpc import TrajectoryMPC
from formation_mpc.trajectory.settings import TrajectorySettings
from formation_mpc.trajectory.target import in_target, settled
from formation_mpc.vehicle import WHEEL_LIMIT

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


# Relative slack of the "docked" test. A docking follower whose period ends just after its
# entry into the ball stops on the rim (radius shrunk by 1e-9, trajectory.target.ENTRY_SHRINK),
# but a clock cannot resolve that instant: the simulation's event loop resolves time to 1e-9 s,
# and a distributed run's wall-clock seconds since the Unix epoch (float64 at ~1.8e9 s) to
# 2.4e-7 s, which at the largest wheel speeds (|v|, |w| ≤ 2) is up to 4.8e-7 m or rad. A
# follower stopped that far outside the ball faces a next entry stop (< 1e-6 s) too short for
# any clock to act on and stands there for ever (measured: 3.8e-8 m outside a 0.02 m ball in a
# distributed run). The slack, 2e-6 at a 0.02 m ball, covers it four times over.
DOCK_BALL_SLACK = 1e-4


def online_fallback(laws: ModeLaws) -> Callable[[int], Any]:
    """The softened online QP of each mode's law (``fallback = "online"``).

    An optimiser, so a simulation-only comparison, never on a vehicle.
    """
    from formation_mpc.formation.online import FormationController

    built: dict[int, Any] = {}

    def controller(mode: int) -> Any:
        i = laws.law_of_mode[int(mode)]
        if i not in built:
            built[i] = FormationController.from_law(laws.laws[i])
        return built[i]

    return controller


# ---------------------------------------------------------------------------------------------
# coordinator commands


@dataclass(frozen=True)
class CoordinatorCommand:
    """What the coordinator broadcasts in one trajectory period."""

    time: float
    matrix: FloatArray  # (2, 4) A_1 of the reference's problem
    reference_state: FloatArray  # (3,) world pose of the reference at the sample
    reference_goal_frame: FloatArray  # (3,) the same in the goal frame (what k^A is evaluated at)
    corner: FloatArray  # (2,) k^{A_1} at the reference's sampled state
    stop_after: float  # entry stop of the reference within the period (δ if none)
    mode: int  # reference mode of the corner
    solve_time_s: float
    feasible: bool
    cost: float
    arrived: bool  # the reference is inside its target Θ
    docking: tuple[DockingCommand, ...] = field(default_factory=tuple)


class Scheme:
    """The coordinator of one scenario: its trajectory and docking solves, the geometry.

    Holds no simulation state but the coordinator's warm start; the caller
    (:mod:`formation_mpc.simulation` or the runtime) keeps the poses, the geometry heading and
    the docking flags. :attr:`controller` is the vehicles' step
    (:class:`~formation_mpc.onboard.controller.VehicleController`) configured for this scheme:
    the coordinator evaluates the reference's corner with it, exactly as every vehicle does.
    """

    def __init__(
        self,
        scenario: Scenario,
        laws: ModeLaws,
        options: SchemeOptions | None = None,
    ) -> None:
        self.scenario = scenario
        self.options = options or SchemeOptions.from_scenario(scenario)
        self.laws = laws
        ts = scenario.trajectory
        self.trajectory_settings: TrajectorySettings = replace(
            ts, obstacles=inflate(ts.obstacles, scenario.vehicle_radius)
        )
        self.mpc = TrajectoryMPC(self.trajectory_settings)
        self.alpha = float(ts.alpha)
        self.delta = float(ts.delta)
        self.radius = float(ts.target_radius)
        self.h = float(scenario.formation.h)
        tree = scenario.tree
        self.parent_index = np.asarray(tree.parent_index, dtype=np.int64)
        self.edge_offsets = np.asarray(tree.offsets, dtype=float)
        self.slot_offsets = np.asarray(tree.slot_offsets(), dtype=float)
        self.goal = np.asarray(scenario.reference_goal, dtype=float)
        self.goal_slots = np.asarray(scenario.goal_slots(), dtype=float)
        self.n = tree.n_vehicles
        self.slew_rate = (
            self.options.slew_rate
            if self.options.slew_rate is not None
            else default_slew_rate(self.slot_offsets, scenario.formation.input_max)
        )
        self.dock_radius = (
            self.options.dock_radius
            if self.options.dock_radius is not None
            else default_dock_radius(self.radius, scenario.slot_tolerance)
        )
        self.dock_alpha = (
            self.options.dock_alpha
            if self.options.dock_alpha is not None
            else default_dock_alpha(self.alpha)
        )
        if self.options.fallback == "online" and laws.classes:
            raise InputError(
                "fallback", "'online' compares one law per mode; not with formation.zones = 'error'"
            )
        self.controller = VehicleController(
            ControllerConfig(
                self.alpha, self.delta, self.radius, self.dock_alpha, self.dock_radius
            ),
            laws,
            online=online_fallback(laws) if self.options.fallback == "online" else None,
        )
        self._warm: Any = None  # the coordinator's previous command (tie-breaking warm start)

    def reset(self) -> None:
        """Forget the coordinator's warm start (call before a new run)."""
        self._warm = None

    # --- geometry ---------------------------------------------------------------------------
    def initial_heading(self, reference: FloatArray) -> float:
        """Initial geometry heading ψ: the reference's heading (body) or 0 (world, unused)."""
        return float(reference[2]) if self.options.geometry == "body" else 0.0

    def edge_world(self, heading: float) -> FloatArray:
        """Desired world offsets ``(2, M)`` of every vehicle from its parent."""
        return frame_offsets(self.edge_offsets, self.options.geometry, heading)

    def slots_world(self, heading: float) -> FloatArray:
        """World offsets ``(2, M)`` of every slot from the reference."""
        return frame_offsets(self.slot_offsets, self.options.geometry, heading)

    def footprint_rotation(self) -> float:
        """Largest rotation Δ of ψ within the horizon ``Tp = Np·δ`` (0 in the world geometry).

        With the heading hold ψ slews at ``slew_rate``; strictly body-fixed ψ = θ_ref turns at
        most at the reference's turn rate ``2α`` (bang-bang corners, (8)).
        """
        if self.options.geometry != "body":
            return 0.0
        tp = self.trajectory_settings.n_predict * self.delta
        rate = (
            self.slew_rate
            if self.options.hold_heading_during_turns
            else 2.0 * self.alpha * WHEEL_LIMIT
        )
        return float(min(rate * tp, math.pi))

    def footprint_chord(self) -> float:
        """Largest distance of a slot from the sampled rotated footprint (bound of the sampling).

        Half the clearance margin ``trajectory.clearance`` (so at least half of it is kept), or
        1 % of the vehicle radius when the clearance is 0 (then a slot may come that close
        into contact; docs/simulation.md).
        """
        c = float(self.trajectory_settings.clearance)
        return 0.5 * c if c > 0.0 else 0.01 * float(self.scenario.vehicle_radius)

    def obstacle_footprint(self, heading: float) -> FloatArray:
        """The slots' footprint checked against the obstacles (world offsets ``(2, K)``).

        World geometry: the slot offsets. Body geometry: the offsets rotated at every heading
        ψ can reach within the horizon (:func:`rotation_footprint`, :meth:`footprint_rotation`).
        """
        if self.options.geometry != "body":
            return self.slots_world(heading)
        return rotation_footprint(
            self.slot_offsets, heading, self.footprint_rotation(), self.footprint_chord()
        )

    def next_heading(self, heading: float, reference: FloatArray, mode: int, dt: float) -> float:
        """ψ after ``dt`` (body geometry); constant in the world geometry."""
        if self.options.geometry != "body":
            return heading
        return update_geometry_heading(
            heading,
            float(reference[2]),
            mode,
            dt,
            slew_rate=self.slew_rate,
            hold_during_turns=self.options.hold_heading_during_turns,
        )

    # --- coordinator -----------------------------------------------------------------------
    def goal_frame(self, reference: FloatArray) -> FloatArray:
        """The reference's state in its goal frame ``(3,)`` (heading with hysteresis)."""
        return np.asarray(to_goal_frame(reference.reshape(3, 1), self.goal)[:, 0], dtype=float)

    def in_dock_ball(self, poses: FloatArray) -> BoolArray:
        """Whether each vehicle is docked: its state relative to its goal slot inside the docking
        ball and :func:`~formation_mpc.trajectory.target.settled` (at the foot of the
        perpendicular from the slot onto its heading, where the docking law drives it)."""
        # to_goal_frame wraps the heading with hysteresis (only beyond π + 0.5) instead of
        # wrap_angle: the two differ only where |θ| > π, far outside any docking ball (< π).
        g = self.goal_slots
        rel = np.column_stack(
            [to_goal_frame(poses[:, k].reshape(3, 1), g[:, k])[:, 0] for k in range(g.shape[1])]
        ).reshape(3, -1)
        inside = in_target(rel, self.dock_radius * (1.0 + DOCK_BALL_SLACK))
        return np.asarray(inside & settled(rel, self.dock_radius), dtype=bool)

    def slot_error(self, poses: FloatArray) -> FloatArray:
        """Distance ``(M,)`` of every vehicle from its goal slot."""
        return np.asarray(np.hypot(*(poses[:2] - self.goal_slots[:2])), dtype=float)

    def coordinator_step(
        self,
        t: float,
        reference: FloatArray,
        measured: FloatArray,
        heading: float,
        docking: Sequence[int] = (),
        carrier: IntArray | None = None,
    ) -> CoordinatorCommand:
        """Solve the reference's trajectory MPC (25)-(30), and each docking follower's own.

        ``reference`` is the reference's world pose (measured when it is a real vehicle); the
        caller keeps headings re-wrapped with the hysteresis of the feedback module.
        ``carrier`` ``(M,)``: the docking vehicle each follower is carried by (−1 if none); a
        docking follower's carried subtree is part of its footprint, not an obstacle to it.
        """
        rel = self.goal_frame(reference)
        arrived = bool(in_target(rel, self.radius)[0])
        footprint = self.obstacle_footprint(heading)
        if not self.scenario.reference_virtual:
            footprint = np.column_stack([footprint, np.zeros(2)])
        robust = None
        if self.trajectory_settings.mode == "robust":
            robust = self.own_goal_frame(measured, heading)
        if arrived:
            matrix = np.zeros((2, 4))
            solve_s, feasible, cost = 0.0, True, 0.0
        else:
            cmd = self.mpc.solve(
                reference, self.goal, footprint=footprint, robust_states=robust,
                warm_start=self._warm,
            )  # fmt: skip
            self._warm = cmd
            matrix = np.asarray(cmd.matrices[0], dtype=float)
            solve_s, feasible, cost = float(cmd.solve_time_s), bool(cmd.feasible), float(cmd.cost)
        part = self.controller.trajectory(matrix, rel.reshape(3, 1))
        corner, stop = part.wheels[:, 0], float(part.stop_after[0])
        docks: tuple[DockingCommand, ...] = ()
        if self.options.docking:
            car = np.full(self.n, -1, dtype=np.int64) if carrier is None else carrier
            docks = tuple(
                self._dock(k, measured, reference, np.flatnonzero(car == k)) for k in docking
            )
        return CoordinatorCommand(
            time=float(t),
            matrix=matrix,
            reference_state=np.asarray(reference, dtype=float).copy(),
            reference_goal_frame=rel.copy(),
            corner=corner,
            stop_after=stop,
            mode=reference_mode(corner),
            solve_time_s=solve_s,
            feasible=feasible,
            cost=cost,
            arrived=arrived,
            docking=docks,
        )

    def _member_states(self, measured: FloatArray, heading: float) -> FloatArray:
        """The members' estimates of the reference (own pose minus slot): robust state set."""
        est = measured.copy()
        est[:2] = measured[:2] - self.slots_world(heading)
        return est

    def _dock(
        self,
        k: int,
        measured: FloatArray,
        reference: FloatArray,
        carried: IntArray | None = None,
    ) -> DockingCommand:
        """Follower ``k``'s own parking solve (:func:`~.docking.docking_command`)."""
        return docking_command(self, k, measured, reference, carried)

    # --- vehicles --------------------------------------------------------------------------
    def corner_at(self, matrix: FloatArray, goal_frame_states: FloatArray) -> FloatArray:
        """``k^A`` (19)-(24) at goal-frame states ``(3, n)``: corners ``(2, n)`` (the vehicles')."""
        return self.controller.corner(matrix, goal_frame_states)

    def own_goal_frame(self, measured: FloatArray, heading: float) -> FloatArray:
        """Each vehicle's own state relative to its slot, in the reference's goal frame (3, M)."""
        est = self._member_states(measured, heading)
        return np.asarray(to_goal_frame(est, self.goal), dtype=float)

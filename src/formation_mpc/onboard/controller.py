"""The one vehicle step (§5.3): parameters, own state and parent's state in, wheels out.

Every vehicle of the scheme runs this and nothing else (no optimiser anywhere); the in-process
simulation calls it with every vehicle as a column, a vehicle process with one column, so a
difference between simulated and deployed behaviour is a transport question, never a second
implementation.

* **Trajectory part**: ``k^{A}`` (19)-(24) evaluated at a sampled goal-frame state (the
  reference's broadcast sample by default, DESIGN.md), the corner held over the period and cut
  at the entry into Θ (:meth:`VehicleController.trajectory`); between messages the vehicle
  propagates that sample itself with the same corners (:func:`propagate_reference`).
* **Formation part**: the explicit law (39) of the reference's current mode, a lookup, at the
  parameter ``e = R(−θ_ref)(p − p_parent − d)``, ``e3 = wrap(θ − θ_parent)``
  (:func:`formation_parameters`), ``(v_l, v_w)`` mapped to wheels with (8)-(10) and clipped to the
  formation share ``1 − α`` (:meth:`VehicleController.formation`).
* **Combination**: both parts summed and saturated to the physical limit (:func:`combine_wheels`);
  every clip is reported.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from formation_mpc.errors import InputError
from formation_mpc.trajectory.feedback import bang_bang, hysteresis_wrap
from formation_mpc.trajectory.target import corner_entry_time, corner_settle_time, settle_corners
from formation_mpc.vehicle import WHEEL_LIMIT, arc_step, rotation, speeds_to_wheels, wrap_angle

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

_WHEEL_TOL = 1e-12
_PROJECTED = 2  # explicit.law.STATUS_PROJECTED (onboard imports numpy and stdlib only)
_NEAREST = 4  # explicit.law.STATUS_NEAREST


class ModeLawTable(Protocol):
    """One law per reference mode (e.g. :class:`formation_mpc.formation.laws.ModeLaws`)."""

    @property
    def parameter_dim(self) -> int:
        """Parameter dimension (3, or 6 with forbidden zones)."""
        ...

    def law(self, mode: int) -> Any:
        """The law used in ``mode``."""
        ...


@dataclass(frozen=True)
class ControllerConfig:
    """What every vehicle knows of the trajectory layer: ``α``, ``δ``, Θ and the docking ball."""

    alpha: float
    delta: float
    target_radius: float
    dock_alpha: float
    dock_radius: float

    def __post_init__(self) -> None:
        for name in ("alpha", "delta", "target_radius", "dock_alpha", "dock_radius"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise InputError(name, f"must be a positive finite number, got {value!r}")

    @property
    def share(self) -> float:
        """The formation layer's wheel share ``(1 − α)`` of the limit (§5.3)."""
        return (1.0 - self.alpha) * WHEEL_LIMIT


@dataclass(frozen=True)
class TrajectoryPart:
    """Trajectory wheels of each column for one period: a corner held until ``stop_after``."""

    wheels: FloatArray  # (2, n) corners (±α, ±α) or 0
    stop_after: FloatArray  # (n,) seconds into the period after which the corner is 0


@dataclass(frozen=True)
class FormationStep:
    """The formation layer's contribution for every column at one formation instant."""

    speeds: FloatArray  # (2, n) (v_l, v_w) from the law (0 where inactive)
    wheels: FloatArray  # (2, n) after clipping to the share 1 − α
    inside: BoolArray  # (n,) parameter inside the law's domain
    saturated: BoolArray  # (n,) wheels clipped to the share
    n_outside: int  # columns outside the law's original (hard-feasible) domain
    eval_s: float  # wall time of the lookup
    thetas: FloatArray  # (p, n) the law's parameters
    status: IntArray | None = None  # (n,) the law's status bits (explicit.law.STATUS_*)
    n_projected: int = 0  # columns outside the law's box (evaluated at the projection)
    n_nonfinite: int = 0  # columns with a NaN/inf parameter (u = 0)


def parent_states(
    measured: FloatArray, reference: FloatArray, parent_index: IntArray
) -> FloatArray:
    """State ``(3, M)`` of each vehicle's parent: the reference's for first-level vehicles."""
    ref = np.asarray(reference, dtype=float).reshape(3, 1)
    out = np.where(parent_index[None, :] < 0, ref, measured[:, np.maximum(parent_index, 0)])
    return np.asarray(out, dtype=float)


def formation_parameters(
    measured: FloatArray,
    parents: FloatArray,
    edge_offsets: FloatArray,
    reference: FloatArray,
    parameter_dim: int = 3,
) -> FloatArray:
    """Parameters ``(parameter_dim, M)`` of the explicit law (DESIGN.md error coordinates).

    ``e = R(−θ_ref)(p_i − p_parent − d_i)`` and ``e3 = wrap(θ_i − θ_parent)``, where ``d_i`` is
    the desired world offset from the parent; with forbidden zones also ``z = (R(−θ_ref)(p_i −
    p_ref), wrap(θ_i − θ_ref))`` (the parameter ``(e(0), z(0))`` of the 6-D law).
    """
    ref = np.asarray(reference, dtype=float).reshape(3)
    rot = rotation(-float(ref[2]))
    e_xy = rot @ (measured[:2] - parents[:2] - edge_offsets)
    e3 = wrap_angle(measured[2] - parents[2])
    theta = np.vstack([e_xy, e3[None, :]])
    if parameter_dim == 6:
        z_xy = rot @ (measured[:2] - ref[:2, None])
        z3 = wrap_angle(measured[2] - ref[2])
        theta = np.vstack([theta, z_xy, z3[None, :]])
    elif parameter_dim != 3:
        raise InputError("law.parameter_dim", f"expected 3 or 6, got {parameter_dim}")
    return np.asarray(theta, dtype=float)


def formation_wheels(
    law: Any, thetas: FloatArray, share: float, active: BoolArray, *, online: Any = None
) -> FormationStep:
    """Explicit law (39) at every active column, ``(v_l, v_w)`` → wheels, clipped to ``share``.

    The law is evaluated as the exported C law does (``outside="project"``): θ projected onto the
    law's box, a NaN/inf θ gives 0; its status bits are kept (``status``) and counted: outside
    the original domain (``n_outside``), outside the box (``n_projected``), non-finite
    (``n_nonfinite``). ``online`` (an object with ``evaluate_batch``, the
    softened online QP) replaces the lookup — an optimisation, for comparison in simulation
    only. Either way a column outside is reported (``inside``) and counted (``n_outside``).
    """
    m = thetas.shape[1]
    speeds = np.zeros((2, m))
    inside = np.ones(m, dtype=bool)
    status = np.zeros(m, dtype=np.int64)
    t0 = time.perf_counter()
    idx = np.flatnonzero(active)
    if idx.size:
        every = idx.size == m  # all active: no gather/scatter (the same values)
        pick: Any = slice(None) if every else idx
        x = thetas if every else thetas[:, idx]
        ev = (
            online.evaluate_batch(x)
            if online is not None
            else law.evaluate_batch(x, outside="project")
        )
        speeds[:, pick] = ev.u
        inside[pick] = ev.inside
        st = getattr(ev, "status", None)
        status[pick] = np.where(ev.inside, 0, _NEAREST) if st is None else st
    eval_s = time.perf_counter() - t0
    raw = speeds_to_wheels(speeds[0], speeds[1])
    wheels = np.clip(raw, -share, share)
    saturated = np.any(np.abs(wheels - raw) > _WHEEL_TOL, axis=0)
    n_out = int(np.count_nonzero(~inside))
    n_proj = int(np.count_nonzero((status > 0) & ((status & _PROJECTED) != 0)))
    n_nonfinite = int(np.count_nonzero(status < 0))
    return FormationStep(
        speeds, wheels, inside, saturated, n_out, eval_s, thetas, status, n_proj, n_nonfinite
    )


def combine_wheels(
    trajectory: FloatArray, formation: FloatArray, limit: float = WHEEL_LIMIT
) -> tuple[FloatArray, BoolArray]:
    """Both layers' wheels summed and saturated to the physical limit (§5.3); where it clipped."""
    raw = trajectory + formation
    total = np.clip(raw, -limit, limit)
    return total, np.any(np.abs(total - raw) > _WHEEL_TOL, axis=0)


@dataclass(frozen=True)
class ReferencePeriod:
    """A sampled state over one period: goal-frame state at its start, corner, entry stop."""

    state: FloatArray  # (3,) goal frame, at the start of the period
    corner: FloatArray  # (2,) k^A at that state
    stop_after: float  # seconds into the period after which the corner is 0 (δ if no entry)


class VehicleController:
    """The vehicle step of :mod:`formation_mpc.onboard`: lookups only, vehicles as columns.

    ``laws`` gives the law of each reference mode; ``online`` (simulation only) replaces the
    lookup outside nothing but is an optimiser: see :func:`formation_wheels`.
    """

    def __init__(self, config: ControllerConfig, laws: ModeLawTable, online: Any = None) -> None:
        self.config = config
        self.laws = laws
        self.online = online

    def corner(
        self, matrix: FloatArray, states: FloatArray, *, docking: bool = False
    ) -> FloatArray:
        """``k^A`` (19)-(24) at goal-frame states ``(3, n)``: corners ``(2, n)``.

        ``docking``: a docking follower's own matrix, with the docking share and ball; inside
        the ball the follower drives along its heading to its nearest point
        (:func:`~formation_mpc.trajectory.target.settle_corners`) instead of standing.
        """
        c = self.config
        alpha, radius = (c.dock_alpha, c.dock_radius) if docking else (c.alpha, c.target_radius)
        u = bang_bang(matrix, states, alpha=alpha, target_radius=radius, delta=c.delta)
        if docking:
            u = settle_corners(u, states, alpha, radius)
        return np.asarray(u, dtype=float)

    def trajectory(
        self, matrix: FloatArray, states: FloatArray, *, docking: bool = False
    ) -> TrajectoryPart:
        """The corner at each sampled state ``(3, n)`` and its stop within ``δ``: the entry into
        Θ, or for ``docking`` the nearest point to the slot once inside the docking ball
        (:func:`~formation_mpc.trajectory.target.corner_settle_time`)."""
        c = self.config
        radius = c.dock_radius if docking else c.target_radius
        s = np.asarray(states, dtype=float).reshape(3, -1)
        wheels = self.corner(matrix, s, docking=docking)
        stop_time = corner_settle_time if docking else corner_entry_time
        stop = np.minimum(stop_time(s, wheels, c.delta, radius), c.delta)
        return TrajectoryPart(wheels, np.asarray(stop, dtype=float))

    def propagate(
        self, matrix: FloatArray, state: FloatArray, periods: int, *, docking: bool = False
    ) -> ReferencePeriod:
        """The sampled state ``periods`` periods after the broadcast one, holding the same ``A``.

        Each period evaluates ``k^A`` at the period's sampled state (29) and holds it on the
        exact arc with its stop (:meth:`trajectory`); ``periods = 0`` is the broadcast period.
        """
        s = np.asarray(state, dtype=float).reshape(3, 1).copy()
        a = np.asarray(matrix, dtype=float).reshape(2, 4)
        for _ in range(int(periods)):
            held = self.trajectory(a, s, docking=docking)
            s = arc_step(s, held.wheels, held.stop_after)
            s[2] = hysteresis_wrap(s[2])
        part = self.trajectory(a, s, docking=docking)
        return ReferencePeriod(s[:, 0].copy(), part.wheels[:, 0].copy(), float(part.stop_after[0]))

    def formation(
        self,
        mode: int,
        own: FloatArray,
        parents: FloatArray,
        edge_offsets: FloatArray,
        reference: FloatArray,
        active: BoolArray,
    ) -> FormationStep:
        """The formation wheels of every active column at one formation instant (§5.2)."""
        thetas = formation_parameters(
            own, parents, edge_offsets, reference, int(self.laws.parameter_dim)
        )
        online = None if self.online is None else self.online(mode)
        classes = np.asarray(getattr(self.laws, "vehicle_class", ()), dtype=np.int64)
        if classes.size == 0 or online is not None:
            law = self.laws.law(mode)
            return formation_wheels(law, thetas, self.config.share, active, online=online)
        # forbidden zones in the error coordinates: one law per zone class (slot offset)
        steps = [
            formation_wheels(
                self.laws.class_law(mode, int(c)),  # type: ignore[attr-defined]
                thetas, self.config.share, active & (classes == c),
            )
            for c in np.unique(classes)
        ]  # fmt: skip
        zeros = np.zeros(thetas.shape[1], dtype=np.int64)
        return FormationStep(
            np.sum([st.speeds for st in steps], axis=0),
            np.sum([st.wheels for st in steps], axis=0),
            np.logical_and.reduce([st.inside for st in steps]),
            np.logical_or.reduce([st.saturated for st in steps]),
            sum(st.n_outside for st in steps),
            sum(st.eval_s for st in steps),
            thetas,
            np.sum([zeros if st.status is None else st.status for st in steps], axis=0),
            sum(st.n_projected for st in steps),
            sum(st.n_nonfinite for st in steps),
        )


def reference_at(period: ReferencePeriod, elapsed: float) -> FloatArray:
    """Goal-frame state ``elapsed`` seconds into ``period`` (stopped after the entry)."""
    dt = min(max(elapsed, 0.0), period.stop_after)
    end = arc_step(period.state.reshape(3, 1), period.corner.reshape(2, 1), dt)
    return np.asarray(end[:, 0], dtype=float)

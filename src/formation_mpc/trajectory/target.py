"""The target set Θ of the trajectory layer and the held step with the entry stop (19), (29).

Θ is the closed ball ``x² + y² + θ² ≤ ρ²`` in the goal frame (goal at the origin, heading 0).
A vehicle holds its wheels over an interval on the exact arc (``vehicle.arc_step``) and stops
the instant it enters Θ; :func:`apply_held` is the one implementation of that step, used by the
prediction (:mod:`.mpc`, :mod:`.robust`), the auxiliary manoeuvre (:mod:`.terminal`) and the
plant (:mod:`.parking`). A docking follower (DESIGN.md, §5.3) holds its corner on through its
docking ball to the nearest point instead (:func:`corner_settle_time`) and, inside the ball,
drives along its heading to the foot of the perpendicular from its slot (:func:`settle_corners`).
Numpy only: this runs on a vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from formation_mpc.vehicle import FloatArray, arc_step, state_columns

__all__ = [
    "ENTRY_SHRINK",
    "SETTLE_FRACTION",
    "TARGET_TOLERANCE",
    "HeldStep",
    "along_offset",
    "apply_held",
    "corner_entry_time",
    "corner_exit_time",
    "corner_settle_time",
    "in_target",
    "settle_corners",
    "settled",
]

ENTRY_SHRINK = 1.0 - 1e-9
"""The entry stop fires on the ball of radius ``ρ·ENTRY_SHRINK``: a stopped state is inside Θ."""

TARGET_TOLERANCE = 1e-9
"""Relative slack of the ball test: a state that the entry stop put exactly on the sphere (up to
rounding) counts as inside, so that the test and the entry time never disagree."""


def in_target(states: ArrayLike, radius: float) -> np.ndarray:
    """Θ: the closed ball ``x² + y² + θ² ≤ ρ²`` in the goal frame; boolean ``(n,)``."""
    s = state_columns(states)
    bound = radius * (1.0 + TARGET_TOLERANCE)
    return np.asarray(s[0] ** 2 + s[1] ** 2 + s[2] ** 2 <= bound * bound)


def _corner_quadratic(s: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(w, a, b)`` of a held pure corner: the turn rate ``w = u_l − u_r`` and the squared
    distance ``|x(t)|² = a t² + b t + |x|²`` to the origin of ``(x, y, θ)`` (``v·w = 0``)."""
    v = u[0] + u[1]
    w = u[0] - u[1]
    a = v * v + w * w
    b = 2.0 * (v * (s[0] * np.cos(s[2]) + s[1] * np.sin(s[2])) + w * s[2])
    return w, a, b


def corner_entry_time(
    states: ArrayLike, wheels: ArrayLike, dt: ArrayLike, radius: float
) -> FloatArray:
    """First time in ``[0, dt]`` at which a held corner (pure drive or pure turn) enters Θ.

    Returns ``inf`` where it does not enter. With ``v·w = 0`` the squared distance to the origin
    of ``(x, y, θ)`` is the quadratic ``(v² + w²)t² + 2(v(x cosθ + y sinθ) + wθ)t + |x|² - ρ²``;
    its discriminant is evaluated as ``4a(ρ² - q)`` with ``q`` the squared miss distance (no
    cancellation). States already inside return 0.
    """
    return _entry(
        state_columns(states), np.asarray(wheels, dtype=float).reshape(2, -1), dt, radius
    )[0]


def _entry(
    s: FloatArray, u: FloatArray, dt: ArrayLike, radius: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`corner_entry_time` and the quadratic's ``(a, b)`` it was computed from."""
    w, a, b = _corner_quadratic(s, u)
    rho = radius * ENTRY_SHRINK
    c = s[0] ** 2 + s[1] ** 2 + s[2] ** 2 - rho * rho
    # discriminant b² - 4ac in its cancellation-free form 4a(ρ² - q), q = squared miss distance
    cross = s[0] * np.sin(s[2]) - s[1] * np.cos(s[2])
    miss = np.where(w == 0.0, cross * cross + s[2] ** 2, s[0] ** 2 + s[1] ** 2)
    disc = 4.0 * a * (rho * rho - miss)
    approach = (b < 0.0) & (disc >= 0.0) & (a > 0.0)
    root = np.sqrt(np.where(approach, disc, 0.0))
    denom = np.where(approach, -b + root, 1.0)
    tau = np.where(approach, 2.0 * c / denom, np.inf)
    tau = np.where(c <= 0.0, 0.0, tau)
    dt_arr = np.broadcast_to(np.asarray(dt, dtype=float), tau.shape)
    return np.asarray(np.where(tau <= dt_arr, tau, np.inf), dtype=float), a, b


def corner_exit_time(
    states: ArrayLike, wheels: ArrayLike, dt: ArrayLike, radius: float
) -> FloatArray:
    """First time in ``[0, dt]`` at which a held corner leaves the ball of ``radius``.

    The exit stop of the refinement inside Θ (:mod:`.refine`): the squared distance along a
    pure drive or turn is the convex quadratic ``a t² + b t + c`` of :func:`corner_entry_time`
    (``c = |x|² - R²``, ``R = radius·ENTRY_SHRINK``), so it leaves at its larger root. ``inf``
    where it stays inside for ``dt``; a state on the sphere (``c ≥ 0`` by rounding) that moves
    outward leaves at 0.
    """
    s = state_columns(states)
    u = np.asarray(wheels, dtype=float).reshape(2, -1)
    _, a, b = _corner_quadratic(s, u)
    r = radius * ENTRY_SHRINK
    c = np.minimum(s[0] ** 2 + s[1] ** 2 + s[2] ** 2 - r * r, 0.0)
    root = np.sqrt(b * b - 4.0 * a * c)  # ≥ |b|: c ≤ 0
    moving = a > 0.0
    # larger root (-b + √D)/(2a), in the form -2c/(b + √D) where b > 0 (no cancellation)
    den = np.where(b > 0.0, b + root, 1.0)
    big = np.where(b > 0.0, -2.0 * c / den, (-b + root) / np.where(moving, 2.0 * a, 1.0))
    tau = np.where(moving, big, np.inf)
    dt_arr = np.broadcast_to(np.asarray(dt, dtype=float), tau.shape)
    return np.asarray(np.where(tau < dt_arr, tau, np.inf), dtype=float)


def corner_settle_time(
    states: ArrayLike, wheels: ArrayLike, dt: ArrayLike, radius: float
) -> FloatArray:
    """The docking stop of a held corner: once inside the ball, at its nearest point.

    Where the corner is inside the ball of ``radius`` at some time in ``[0, dt]`` (it starts
    inside or enters, :func:`corner_entry_time`), it is held on to the instant of least
    ``x² + y² + θ²`` — the vertex ``t* = −b/(2a)`` of the convex quadratic, the foot of the
    perpendicular from the goal onto a drive, heading 0 on a turn — capped at ``dt``; ``inf``
    where it stays outside. The entry stop rests on the rim where the corner came in, so two
    runs a few milliseconds apart rest up to a ball's diameter apart; the nearest point of the
    same line is the same (docs/simulation.md, "Docking").
    """
    s = state_columns(states)
    u = np.asarray(wheels, dtype=float).reshape(2, -1)
    tau, a, b = _entry(s, u, dt, radius)
    dt_arr = np.broadcast_to(np.asarray(dt, dtype=float), tau.shape)
    moving = a > 0.0
    vertex = np.where(moving, -b / np.where(moving, 2.0 * a, 1.0), 0.0)
    settle = np.minimum(np.maximum(vertex, tau), dt_arr)
    return np.asarray(np.where(np.isfinite(tau), settle, np.inf), dtype=float)


SETTLE_FRACTION = 0.1
"""A docked state's largest offset along its heading from the goal, as a fraction of the
docking ball's radius (:func:`settled`): 4 mm in the default 0.04 m ball, twice the default
measurement noise (0.002 m), so a measurement of a vehicle settled at the foot is judged settled
about 95% of the time (a settle re-driven from a noisy measurement: about 5 in 6 at once)."""


def along_offset(states: ArrayLike) -> FloatArray:
    """``x cos θ + y sin θ`` ``(n,)``: the goal-frame position's offset along the heading."""
    s = state_columns(states)
    return np.asarray(s[0] * np.cos(s[2]) + s[1] * np.sin(s[2]), dtype=float)


def settled(states: ArrayLike, radius: float) -> np.ndarray:
    """Within ``SETTLE_FRACTION·radius`` of the goal along the heading; boolean ``(n,)``."""
    return np.asarray(np.abs(along_offset(states)) <= SETTLE_FRACTION * radius)


def settle_corners(
    corners: ArrayLike, states: ArrayLike, alpha: float, radius: float
) -> FloatArray:
    """The docking law inside the docking ball: drive along the heading toward the goal.

    ``corners`` ``(2, n)`` is ``k^A`` (0 inside the ball); a state inside the ball of
    ``radius`` that is not :func:`settled` gets the drive ``∓(α, α)`` toward the foot of the
    perpendicular from the goal (held to it by :func:`corner_settle_time`), the rest keep
    theirs. The lateral offset stays: a vehicle on wheels cannot move sideways (DESIGN.md).
    """
    s = state_columns(states)
    u = np.array(np.asarray(corners, dtype=float).reshape(2, -1))
    drive = in_target(s, radius) & ~settled(s, radius)
    u[:, drive] = -np.sign(along_offset(s)[drive]) * alpha
    return u


def _ball_samples(
    state: FloatArray, u: FloatArray, dt: float, sub: int
) -> tuple[FloatArray, FloatArray]:
    """``sub + 1`` equally spaced times over ``[0, dt]`` and ``|p(t)|²`` along the arc there."""
    times = np.linspace(0.0, dt, sub + 1)
    pts = arc_step(np.repeat(state.reshape(3, 1), sub + 1, axis=1), u.reshape(2, 1), times)
    return times, np.sum(pts * pts, axis=0)


def _bisect_rim(
    state: FloatArray, u: FloatArray, lo: float, hi: float, r2: float, inside_lo: bool
) -> float:
    """The crossing of ``|p|² = r2`` between ``lo`` and ``hi`` (``lo`` inside if ``inside_lo``,
    else ``hi``), after 60 halvings: the end that is inside."""
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        p = arc_step(state, u, mid)
        if (float(np.sum(p * p)) <= r2) == inside_lo:
            lo = mid
        else:
            hi = mid
    return lo if inside_lo else hi


def _arc_exit_time(state: FloatArray, u: FloatArray, dt: float, radius: float, sub: int) -> float:
    """First exit from the ball along a general arc (sub-sampled then bisected); ``inf`` if none.

    Returns the last time found inside (so the stopped state is in the ball); an excursion
    that leaves and comes back between two sub-samples is missed.
    """
    r2 = (radius * ENTRY_SHRINK) ** 2
    times, sq = _ball_samples(state, u, dt, sub)
    outside = np.flatnonzero(sq[1:] > r2)
    if outside.size == 0:
        return math.inf
    k = int(outside[0]) + 1
    return _bisect_rim(state, u, float(times[k - 1]), float(times[k]), r2, inside_lo=True)


def _arc_entry_time(state: FloatArray, u: FloatArray, dt: float, radius: float, sub: int) -> float:
    """First entry into Θ along a general arc (sub-sampled then bisected); ``inf`` if none."""
    rho2 = (radius * ENTRY_SHRINK) ** 2
    # lower bound over [0, dt]: |p(t)| ≥ |p0| − |v|t and θ(t) = θ0 + wt; far from Θ (with a
    # margin over rounding) no sub-sample can be inside, so the answer is inf as below
    x, y, th = (float(c) for c in state)
    v, w = float(u[0] + u[1]), float(u[0] - u[1])
    near = max(0.0, math.hypot(x, y) - abs(v) * dt)
    th_end = th + w * dt
    turn = 0.0 if th * th_end <= 0.0 else min(abs(th), abs(th_end))
    if near * near + turn * turn > rho2 * (1.0 + 1e-6) + 1e-12:
        return math.inf
    times, sq = _ball_samples(state, u, dt, sub)
    inside = np.flatnonzero(sq <= rho2)
    if inside.size == 0:
        return math.inf
    k = int(inside[0])
    if k == 0:
        return 0.0
    return _bisect_rim(state, u, float(times[k - 1]), float(times[k]), rho2, inside_lo=False)


@dataclass(frozen=True)
class HeldStep:
    """Result of holding wheels over an interval on the exact plant with the entry stop.

    ``states``: end states ``(3, n)``; ``moved``: time moved before stopping ``(n,)`` (0 for a
    column already stopped); ``entered``: Θ was entered during this interval (never for a column
    already stopped). The running cost (31) of the step is ``vehicle.arc_cost(start, wheels,
    moved)``, and nothing after the stop (the state stays, ``L = 0`` counted in Θ by the MPC).
    """

    states: FloatArray
    moved: FloatArray
    entered: np.ndarray


def apply_held(
    states: ArrayLike,
    wheels: ArrayLike,
    dt: ArrayLike,
    *,
    target_radius: float,
    stopped: ArrayLike | None = None,
    substeps: int = 64,
    keep_radius: float | None = None,
) -> HeldStep:
    """Hold ``wheels`` for ``dt`` on the exact arc, stopping the instant the state enters Θ.

    Pure corners (drive or turn in place, every wheel pair of ``k^A`` and ``k_aux``) get the
    exact entry time in closed form (:func:`corner_entry_time`); a general arc (e.g. a noisy
    wheel command) is sub-sampled at ``substeps`` points and bisected (an entry that grazes Θ
    between two sub-samples is missed). ``dt`` is one interval or one per column. Columns marked
    ``stopped`` (they entered Θ earlier) do not move. A state already in Θ does not move (19).
    ``keep_radius``: the exit stop of the refinement (:mod:`.refine`; ``target_radius`` is then
    the refinement ball): the state also stops the instant it would leave the ball of
    ``keep_radius`` (the outer Θ), exactly for corners (:func:`corner_exit_time`), sub-sampled
    and bisected for general arcs; ``entered`` is then the entry into the inner ball only.
    """
    s = state_columns(states)
    n = s.shape[1]
    u = np.broadcast_to(np.asarray(wheels, dtype=float).reshape(2, -1), (2, n))
    halt = np.zeros(n, dtype=bool) if stopped is None else np.asarray(stopped, dtype=bool)
    tau = corner_entry_time(s, u, dt, target_radius)
    pure = np.abs((u[0] + u[1]) * (u[0] - u[1])) <= 1e-300
    general = np.flatnonzero(~pure & ~halt)
    if general.size:
        dts = np.broadcast_to(np.asarray(dt, dtype=float), (n,))
        for j in general:
            tau[j] = _arc_entry_time(s[:, j], u[:, j], float(dts[j]), target_radius, substeps)
    if keep_radius is not None:
        out = corner_exit_time(s, u, dt, keep_radius)
        if general.size:
            dts = np.broadcast_to(np.asarray(dt, dtype=float), (n,))
            for j in general:
                out[j] = _arc_exit_time(s[:, j], u[:, j], float(dts[j]), keep_radius, substeps)
        tau = np.where(out < tau, np.inf, tau)  # left the outer ball first: no entry
        dt = np.minimum(np.asarray(dt, dtype=float), out)
    entered = np.isfinite(tau) & ~halt
    moved = np.where(halt, 0.0, np.where(entered, tau, dt))
    return HeldStep(arc_step(s, u, moved), np.asarray(moved, dtype=float), np.asarray(entered))

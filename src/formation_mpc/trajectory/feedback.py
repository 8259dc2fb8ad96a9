"""The bang-bang feedback family (19)-(24) of the trajectory layer and its exact plant step.

States are goal-frame columns ``(3, n)`` (goal at the origin, heading 0); see
:func:`to_goal_frame`. Wheels are ``(2, n)``; the trajectory layer uses the share ``α`` of the
wheel limits, so its corners are ``(±α, ±α)``: ``(α, α)`` drives forward, ``(-α, -α)`` backward,
``(α, -α)`` turns counter-clockwise and ``(-α, α)`` clockwise, each at rate or speed ``2α``.

* ``σ(x) = σ_aux(x) + A[1; x]`` (20)-(23) with ``A ∈ R^{2×4}``; ``σ_aux = k_aux/α ∈ {±1}²``
  (the fixed part is the sampled auxiliary law, so ``A = 0`` gives ``k^A = k_aux``).
* ``k^A_j(x) = 0`` in Θ, ``α`` if ``σ_j(x) ≥ 0``, ``-α`` otherwise (19), (24).
* The target set Θ is the ball of radius ``ρ`` (default 0.1) in ``(x, y, θ)``; the vehicle
  monitors it continuously and stops the instant it enters: the held step
  :func:`~formation_mpc.trajectory.target.apply_held` (re-exported here, the one copy).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from formation_mpc.trajectory.target import HeldStep, apply_held, corner_entry_time, in_target
from formation_mpc.trajectory.terminal import k_aux
from formation_mpc.vehicle import FloatArray, state_columns, wrap_angle

__all__ = [
    "HeldStep",
    "apply_held",
    "bang_bang",
    "corner_entry_time",
    "hysteresis_wrap",
    "in_target",
    "realise_matrix",
    "rewrap_heading",
    "sigma_aux",
    "switching_function",
    "to_goal_frame",
    "to_world_frame",
]

WRAP_BAND = 0.5
"""Heading-wrap hysteresis: a goal-frame heading is re-wrapped only once ``|θ| > π + WRAP_BAND``."""


def hysteresis_wrap(theta: ArrayLike, band: float = WRAP_BAND) -> FloatArray:
    """Wrap to ``(-π, π]`` only where ``|θ| > π + band`` (keeps the heading continuous near ±π)."""
    th = np.asarray(theta, dtype=float)
    far = np.abs(th) > math.pi + band
    if not far.any():  # nothing to wrap: the same values without the trigonometry
        return np.array(th, dtype=float)
    return np.asarray(np.where(far, wrap_angle(th), th), dtype=float)


def rewrap_heading(theta: float, goal_heading: float) -> float:
    """One heading kept within the hysteresis band around ``goal_heading`` (the runtime's
    nodes keep their poses' and the reference's headings so, as the simulation does)."""
    return float(goal_heading + hysteresis_wrap(theta - goal_heading))


def to_goal_frame(states: ArrayLike, goal: ArrayLike) -> FloatArray:
    """World states ``(3, n)`` to the frame of ``goal = (x_g, y_g, θ_g)`` (heading: hysteresis)."""
    s = state_columns(states)
    g = np.asarray(goal, dtype=float).reshape(3)
    c, sn = math.cos(g[2]), math.sin(g[2])
    dx, dy = s[0] - g[0], s[1] - g[1]
    return np.stack([c * dx + sn * dy, -sn * dx + c * dy, hysteresis_wrap(s[2] - g[2])])


def to_world_frame(states: ArrayLike, goal: ArrayLike) -> FloatArray:
    """Inverse of :func:`to_goal_frame` (the heading is returned unwrapped, ``θ + θ_g``)."""
    s = state_columns(states)
    g = np.asarray(goal, dtype=float).reshape(3)
    c, sn = math.cos(g[2]), math.sin(g[2])
    return np.stack([g[0] + c * s[0] - sn * s[1], g[1] + sn * s[0] + c * s[1], s[2] + g[2]])


def sigma_aux(states: ArrayLike, *, alpha: float, target_radius: float, delta: float) -> FloatArray:
    """Fixed part ``σ_aux(x) = k_aux(x)/α`` of the switching function (20); ``(2, n)``."""
    return k_aux(states, alpha=alpha, target_radius=target_radius, delta=delta) / alpha


def switching_function(
    matrix: ArrayLike, states: ArrayLike, *, alpha: float, target_radius: float, delta: float
) -> FloatArray:
    """``σ(x) = σ_aux(x) + A[1; x]`` (20), (23).

    ``matrix`` is one ``A`` of shape ``(2, 4)`` or one per column, ``(n, 2, 4)``.
    """
    s = state_columns(states)
    a = np.asarray(matrix, dtype=float)
    z = np.vstack([np.ones((1, s.shape[1])), s])
    affine = a @ z if a.ndim == 2 else np.einsum("nji,in->jn", a, z)
    return sigma_aux(s, alpha=alpha, target_radius=target_radius, delta=delta) + affine


def bang_bang(
    matrix: ArrayLike, states: ArrayLike, *, alpha: float, target_radius: float, delta: float
) -> FloatArray:
    """``k^A(x)`` (19), (24): wheels ``(2, n)``, ``±α`` by the sign of ``σ``, 0 inside Θ.

    This is what every vehicle evaluates with a broadcast matrix (at the broadcast state).
    """
    s = state_columns(states)
    sig = switching_function(matrix, s, alpha=alpha, target_radius=target_radius, delta=delta)
    u = np.where(sig >= 0.0, alpha, -alpha)
    return np.asarray(np.where(in_target(s, target_radius)[None, :], 0.0, u), dtype=float)


def realise_matrix(state: ArrayLike, corner: ArrayLike) -> FloatArray:
    """A matrix ``A`` whose law gives ``corner`` at the goal-frame ``state`` with maximal margin.

    Construction: with the paper's normalisation ``|λ_{j,0}| ≤ 1`` (21) and a unit gradient
    ``‖(λ_{j,1}, λ_{j,2}, λ_{j,3})‖ = 1``, row ``j`` is ``s_j·[1, x̂ᵀ/‖x̂‖]`` with ``s_j`` the sign
    of the wanted wheel. It maximises ``s_j·σ_j(x̂)`` — the Euclidean distance of ``x̂`` from the
    plane where ``σ_j`` changes sign, ``1 + ‖x̂‖ + s_j·σ_aux_j(x̂) ≥ ‖x̂‖ > 0`` outside Θ — and,
    since ``|σ_aux| ≤ 1``, it yields the corner on the whole half-space ``x̂ᵀx > 0`` whatever
    ``σ_aux`` does there. A zero corner (the stage starts in Θ) gives ``A = 0``.
    """
    x = np.asarray(state, dtype=float).reshape(3)
    c = np.asarray(corner, dtype=float).reshape(2)
    norm = float(np.linalg.norm(x))
    if not np.any(c) or norm == 0.0:
        return np.zeros((2, 4))
    row = np.concatenate([[1.0], x / norm])
    return np.asarray(np.sign(c)[:, None] * row[None, :], dtype=float)

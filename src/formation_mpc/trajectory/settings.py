"""Settings of the trajectory layer's problem (25)-(34): sampling, horizons, authority, ``X``."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Literal

import numpy as np

from formation_mpc.errors import InputError
from formation_mpc.vehicle import FloatArray

CORNER_SIGNS = np.array([[1.0, -1.0, 1.0, -1.0, 0.0], [1.0, -1.0, -1.0, 1.0, 0.0]])
"""Wheel signs of corners 0..3 (forward, backward, counter-clockwise, clockwise) and 4 (stop)."""

#: Upper limits of the search (docs/scenarios.md, "Limits"), checked before anything is built:
#: the enumeration holds ``5**max_exhaustive`` sequences, the beam ``5·beam_width`` prefixes per
#: level, the robust search ``robust_popsize·8·n_control`` members per generation.
MAX_N_CONTROL = 12
MAX_N_PREDICT = 512
MAX_BEAM_WIDTH = 4096
MAX_ROBUST_POPSIZE = 100
MAX_ROBUST_MAXITER = 1000
MAX_REFINE_LEVELS = 6


@dataclass(frozen=True)
class CircleObstacle:
    """A circular forbidden zone of the state constraints ``X`` (world frame)."""

    x: float
    y: float
    radius: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.x) and math.isfinite(self.y)):
            raise InputError("obstacle", "centre must be finite")
        if not (math.isfinite(self.radius) and self.radius > 0.0):
            raise InputError("obstacle", "radius must be a positive number")


@dataclass(frozen=True)
class TrajectorySettings:
    """Design parameters of (25)-(34); defaults are DESIGN.md's (``Tp = Np·δ = 2π/3``).

    ``alpha``: share of the wheel limits; ``target_radius``: ρ of Θ; ``obstacles``,
    ``clearance``, ``box`` (world ``xmin, xmax, ymin, ymax``, for the vehicle and its footprint
    points, no clearance): the state constraints ``X``; ``reverse_terminal``: two-way terminal set
    (module docstring); ``mode``/``robust_objective``: nominal enumeration, or the robust choice
    of the matrices (max or mean over the state set) by differential evolution with
    ``robust_maxiter``, ``robust_popsize``, entries in ``±robust_bound``, ``robust_seed``;
    ``max_exhaustive``: largest ``Nc`` enumerated exhaustively, beyond it a beam of
    ``beam_width`` prefixes per level. ``backend``: the compiled core (:mod:`.kernels`, numba)
    or the numpy reference (the beam always runs in numpy). ``robust_search``: the robust mode
    by enumeration of corner sequences (min-max over the state set, ``X`` for every member) or
    by differential evolution over the matrices.

    ``refine_levels``, ``refine_ratio``, ``refine_alpha_ratio``: the refinement inside Θ
    (:mod:`.refine`). The law (19) is 0 in Θ, so a vehicle that enters Θ on its rim rests there
    and keeps paying ``L ≈ ρ²`` (31); with ``refine_levels = n > 0`` a vehicle inside Θ re-solves
    (25)-(30) toward nested balls ``ρ_j = ρ·refine_ratio^j`` with wheel share
    ``α_j = α·refine_alpha_ratio^j`` (``j = 1..n``, the shrinking share keeps the lattice quanta
    ``2α_jδ`` in proportion to ``ρ_j``), never leaving Θ, and rests only in the innermost ball
    (or where no refinement step stays in Θ). ``refine_levels = 0`` is the paper's law.
    ``keep_radius``: one more state constraint of ``X`` (28) for the nominal problem, the
    goal-frame ball ``x² + y² + θ² ≤ R²`` checked at the samples of the control horizon (exact
    for corners: the squared distance is convex along each); the refinement sets it to ρ.
    """

    delta: float = math.pi / 24
    n_control: int = 6
    n_predict: int = 16
    alpha: float = 0.7
    target_radius: float = 0.1
    obstacles: tuple[CircleObstacle, ...] = ()
    clearance: float = 0.0
    box: tuple[float, float, float, float] | None = None
    reverse_terminal: bool = True
    mode: Literal["nominal", "robust"] = "nominal"
    robust_objective: Literal["max", "mean"] = "max"
    beam_width: int = 128
    max_exhaustive: int = 6
    robust_maxiter: int = 30
    robust_popsize: int = 6
    robust_bound: float = 3.0
    robust_seed: int = 0
    backend: Literal["compiled", "numpy"] = "compiled"
    robust_search: Literal["enumerate", "evolution"] = "enumerate"
    refine_levels: int = 2
    refine_ratio: float = 0.4
    refine_alpha_ratio: float = 0.5
    keep_radius: float | None = None

    def __post_init__(self) -> None:
        def positive(name: str, value: float) -> None:
            if not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
                raise InputError(name, f"must be a positive finite number, got {value!r}")

        positive("delta", self.delta)
        positive("target_radius", self.target_radius)
        positive("robust_bound", self.robust_bound)
        if not (isinstance(self.alpha, numbers.Real) and 0.0 < self.alpha <= 1.0):
            raise InputError("alpha", f"must be in (0, 1], got {self.alpha!r}")
        for name in ("n_control", "n_predict", "beam_width", "robust_maxiter", "robust_popsize"):
            value = getattr(self, name)
            if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 1:
                raise InputError(name, f"must be a positive integer, got {value!r}")
        if (
            not isinstance(self.max_exhaustive, numbers.Integral)
            or not 1 <= self.max_exhaustive <= 7
        ):
            raise InputError("max_exhaustive", "must be an integer in [1, 7]")
        if self.n_control > self.n_predict:
            raise InputError("n_control", "must not exceed n_predict")
        for name, limit in (
            ("n_control", MAX_N_CONTROL),
            ("n_predict", MAX_N_PREDICT),
            ("beam_width", MAX_BEAM_WIDTH),
            ("robust_popsize", MAX_ROBUST_POPSIZE),
            ("robust_maxiter", MAX_ROBUST_MAXITER),
        ):
            if getattr(self, name) > limit:
                raise InputError(name, f"must be ≤ the limit of {limit}, got {getattr(self, name)}")
        if not (math.isfinite(self.clearance) and self.clearance >= 0.0):
            raise InputError("clearance", "must be a non-negative finite number")
        if self.box is not None:
            if len(self.box) != 4 or not all(math.isfinite(b) for b in self.box):
                raise InputError("box", "must be four finite numbers xmin, xmax, ymin, ymax")
            if not (self.box[0] < self.box[1] and self.box[2] < self.box[3]):
                raise InputError("box", "needs xmin < xmax and ymin < ymax")
        if self.mode not in ("nominal", "robust"):
            raise InputError("mode", "must be 'nominal' or 'robust'")
        if self.backend not in ("compiled", "numpy"):
            raise InputError("backend", "must be 'compiled' or 'numpy'")
        if self.robust_search not in ("enumerate", "evolution"):
            raise InputError("robust_search", "must be 'enumerate' or 'evolution'")
        if self.robust_objective not in ("max", "mean"):
            raise InputError("robust_objective", "must be 'max' or 'mean'")
        levels = self.refine_levels
        if (
            not isinstance(levels, numbers.Integral)
            or isinstance(levels, bool)
            or not 0 <= levels <= MAX_REFINE_LEVELS
        ):
            raise InputError(
                "refine_levels", f"must be an integer in [0, {MAX_REFINE_LEVELS}], got {levels!r}"
            )
        if self.keep_radius is not None:
            positive("keep_radius", self.keep_radius)
            if self.mode == "robust":
                raise InputError("keep_radius", "is for the nominal mode only")
        for name in ("refine_ratio", "refine_alpha_ratio"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and 0.0 < value < 1.0):
                raise InputError(name, f"must be in (0, 1), got {value!r}")

    @property
    def corners(self) -> FloatArray:
        """Wheels of the corners 0..4, ``(2, 5)``."""
        return self.alpha * CORNER_SIGNS

    @property
    def refine_balls(self) -> tuple[tuple[float, float], ...]:
        """``(ρ_j, α_j)`` of the refinement levels ``j = 1..refine_levels``, outermost first."""
        return tuple(
            (
                float(self.target_radius * self.refine_ratio**j),
                float(self.alpha * self.refine_alpha_ratio**j),
            )
            for j in range(1, self.refine_levels + 1)
        )

    @property
    def tail_duration(self) -> float:
        """``Tp - Tc = (Np - Nc)·δ``."""
        return (self.n_predict - self.n_control) * self.delta

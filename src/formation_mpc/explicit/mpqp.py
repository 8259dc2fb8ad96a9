"""Multi-parametric quadratic programming: containers and our own exact solver.

The problem (standard form, Bemporad et al. 2002, with optional equality rows)::

    z*(θ) = argmin_z ½ zᵀ H z + (f + F θ)ᵀ z   s.t.   G z ≤ w + S θ,   G_eq z = w_eq + S_eq θ,
    θ ∈ Θ = {θ : A_theta θ ≤ b_theta}.

Its solution is a set of critical regions ``{θ : A_k θ ≤ b_k}`` on each of which
``z*(θ) = F_k θ + g_k`` is affine. This module is generic: it knows no application.

Algorithm (:func:`solve_mpqp`): exploration of the active-set graph by facet crossing (Tøndel,
Johansen, Bemporad 2003; Spjøtvold et al. 2006). For an active set ``𝒜`` with ``G_𝒜`` of full row
rank, with ``K = G H⁻¹ Gᵀ`` and the slack of the unconstrained optimum
``s(θ) = (w + G H⁻¹ f) + (S + G H⁻¹ F) θ``, the KKT conditions give the multipliers
``λ_𝒜(θ) = −K_𝒜𝒜⁻¹ s_𝒜(θ)``, the slacks of the other rows ``s_ℐ(θ) − K_ℐ𝒜 K_𝒜𝒜⁻¹ s_𝒜(θ)``
and ``z*(θ) = −H⁻¹(f + Fθ) + H⁻¹G_𝒜ᵀ K_𝒜𝒜⁻¹ s_𝒜(θ)``; the critical region is where
``λ_𝒜 ≥ 0``, the slacks are ``≥ 0`` and ``θ ∈ Θ``. Across a facet where a multiplier reaches 0 the
neighbour's active set drops that row; across a facet where a slack reaches 0 it adds it. Where
that combinatorial rule does not give a region holding the point just beyond the facet's centre
(linear independence fails, several rows define the facet, the facet-to-facet property fails),
the QP is solved there with daqp to get the neighbour's optimal active set (DESIGN.md).

Pre-processing (:func:`solve_mpqp`, in this order), so that every tolerance of
:class:`MPQPOptions` is relative to the problem's scale and no answer is silently empty:

* the cost is divided by ``max|H|`` (the optimiser is unchanged; multipliers scale back);
* the bounding box of the feasible parameter set is found (LPs); each dimension narrower than
  ``[−1, 1]`` is mapped onto it (wider ones keep their units, so the θ tolerances are relative to
  ``max(1, half-width)``: mapping a wide box onto ``[−1, 1]`` too would shrink its small regions
  below ``min_radius``). An empty set raises :class:`~formation_mpc.errors.InputError`, and so
  does a box of zero width (a lower-dimensional parameter set has no full-dimensional region);
* rows that hold with equality on the whole feasible set (an equality written as two
  inequalities) are found (one LP when the joint set has no interior, then one LP per candidate)
  and become equalities; such a row on ``θ`` alone means a lower-dimensional parameter set:
  :class:`~formation_mpc.errors.InputError`;
* the equalities are eliminated by a null-space substitution ``z = z₀ + Z θ + N y`` with
  ``G_eq N = 0`` (SVD). Chosen over keeping them always active because the explorer then sees a
  plain inequality mpQP with ``NᵀHN`` positive definite: its linear-independence test, its
  degeneracy handling and its facet rules apply unchanged, and an equality can never be
  "dropped" across a facet. A combination of equalities on ``θ`` alone is rejected
  (lower-dimensional) and an inconsistent one too (infeasible). Regions and laws are mapped back
  to ``z`` and ``θ`` before they are returned; rows found to be equalities are in every region's
  active set.

Degeneracy: (i) rows that are duplicate or weakly redundant in the joint ``(z, θ)`` space
(e.g. a polytope of input limits touching the input box's corners) are removed first
(:func:`prune_constraints`), else they make full-dimensional regions overlap; (ii) where more rows
than a basis stay tight on a full-dimensional set (primal degeneracy: several linearly independent
bases of one tight set ``𝒯``, each with its own multiplier region), the region is that of ``𝒯``:
``{θ : ∃ λ_𝒯 ≥ 0 stationary}``, obtained from one basis' multipliers plus the null space of
``G_𝒯ᵀ`` by Fourier–Motzkin elimination; every basis of ``𝒯`` then maps to that one region
(``stats["n_aliases"]``). Where the elimination would exceed
``MPQPOptions.max_elimination_rows`` the basis region is kept (``n_degenerate_unmerged``; such
regions may overlap with equal laws).

Sub-problems: all QPs, LPs (Chebyshev balls of regions and facets, redundancy in the joint
space) and the minimal representations (``daqp.minrep``, after the Chebyshev LP because it cannot
see empty sets) are solved by daqp.

The pieces, each a module of its own, re-exported here: :mod:`.problem` (the problem, its options,
results, errors and checks), :mod:`.qp` (the daqp sub-problems, pruning, blocks, the online
solve), :mod:`.explore` (the facet-crossing exploration), :mod:`.scaling` (the pre-processing);
this module is the driver (:func:`solve_mpqp`) and the coverage checks.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from formation_mpc.errors import InputError, NumericalError
from formation_mpc.explicit.explore import _Explorer
from formation_mpc.explicit.problem import (
    MPQP,
    CoverageReport,
    MPQPBlock,
    MPQPOptions,
    MPQPSolution,
    OnlineSolution,
    RegionLimitError,
    _check_problem,
)
from formation_mpc.explicit.qp import (
    _prune,
    chebyshev_ball,
    prune_constraints,
    solve_online,
    split_blocks,
)
from formation_mpc.explicit.region import CriticalRegion
from formation_mpc.explicit.scaling import (
    _fixed_region,
    _lift,
    _parameter_box,
    _scale_and_reduce,
    _Scaled,
)

__all__ = [
    "MPQP",
    "CoverageReport",
    "CriticalRegion",
    "MPQPBlock",
    "MPQPOptions",
    "MPQPSolution",
    "OnlineSolution",
    "RegionLimitError",
    "chebyshev_ball",
    "check_coverage",
    "feasible_box",
    "locate_all",
    "prune_constraints",
    "solve_mpqp",
    "solve_online",
    "split_blocks",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def solve_mpqp(
    problem: MPQP,
    options: MPQPOptions = MPQPOptions(),
    progress: Callable[[int], None] | None = None,
) -> MPQPSolution:
    """All critical regions of ``problem`` by facet crossing (see the module docstring).

    ``progress(n)`` is called with the number of regions found so far after each new region.
    Raises :class:`RegionLimitError` once more than ``options.max_regions`` regions are found,
    :class:`~formation_mpc.errors.InputError` for a malformed, infeasible or lower-dimensional
    problem and :class:`~formation_mpc.errors.NumericalError` if no region is found. The regions'
    active sets index the rows of ``problem.G`` (for a primal-degenerate region: all rows tight
    on it, which may be linearly dependent; rows that hold with equality on the whole feasible
    set are in every active set); their rows are of unit norm and irredundant.

    ``stats``: ``n_regions``, ``n_qp`` / ``n_lp`` / ``n_minrep`` (daqp calls), ``n_candidates``
    (active sets examined), ``n_facets`` (facet LPs), ``n_degenerate_steps`` (QPs beyond a facet),
    ``n_licq_fail``, ``n_lowdim``, ``n_degenerate_sets``, ``n_degenerate_unmerged``,
    ``n_aliases``, ``n_unresolved`` (facets beyond which no region was found: should be 0),
    ``n_gaps`` / ``max_gap`` (facet centres no region holds: a region thinner than ``min_radius``
    was skipped there; warned, should be 0),
    ``n_constraints`` / ``n_constraints_kept`` / ``n_parameter_rows`` (after pruning),
    ``n_equalities`` (given), ``n_implicit_equalities`` (inequality rows found to be
    equalities), ``cost_scale``, ``prune_time_s``, ``time_s``.
    """
    t0 = time.perf_counter()
    _check_problem(problem)
    sc = _scale_and_reduce(problem, options)
    n_y = sc.problem.n_z
    if n_y:
        reduced, kept = _prune(sc.problem, options)
    else:
        reduced, kept = sc.problem, np.arange(sc.problem.n_constraints, dtype=np.int64)
    sc = _Scaled(
        reduced,
        sc.kept[kept],
        sc.implicit,
        sc.z0,
        sc.Zt,
        sc.N,
        sc.centre,
        sc.scale,
        sc.cost_scale,
    )
    t_prune = time.perf_counter() - t0
    stats: dict[str, int | float] = {}
    if n_y:
        explorer = _Explorer(reduced, options)
        found = explorer.run(progress)
        stats.update(explorer.stats)
    else:
        found = _fixed_region(sc, options)
        if progress is not None:
            progress(1)
    if not found:
        raise NumericalError(
            "solve_mpqp: no critical region found although the feasible set is full-dimensional"
        )
    stats.setdefault("n_gaps", 0)
    stats.setdefault("max_gap", 0.0)
    if stats["n_gaps"]:
        warnings.warn(
            f"solve_mpqp: the partition has {stats['n_gaps']} gap(s) up to "
            f"{stats['max_gap']:.1e} wide (scaled parameter units): regions thinner than "
            f"min_radius = {options.min_radius:g} were skipped; lower min_radius to resolve them",
            RuntimeWarning,
            stacklevel=2,
        )
    regions = tuple(
        _lift(sc, R.A, R.b, R.F, R.g, R.active, R.center, R.radius, options.max_radius)
        for R in found
    )
    elapsed = time.perf_counter() - t0
    stats.update(
        n_regions=len(regions),
        n_constraints=problem.n_constraints,
        n_constraints_kept=reduced.n_constraints,
        n_parameter_rows=reduced.A_theta.shape[0],
        n_equalities=problem.n_equalities,
        n_implicit_equalities=len(sc.implicit),
        cost_scale=sc.cost_scale,
        prune_time_s=t_prune,
        time_s=elapsed,
    )
    return MPQPSolution(problem=problem, regions=regions, solve_time_s=elapsed, stats=stats)


# --------------------------------------------------------------------------------------------
# Verification
# --------------------------------------------------------------------------------------------


def feasible_box(problem: MPQP) -> tuple[FloatArray, FloatArray]:
    """Bounding box of the feasible parameter set (projection of the joint polytope), by LPs.

    Raises :class:`~formation_mpc.errors.InputError` if the set is empty or unbounded.
    """
    lo, hi = _parameter_box(problem)
    for k in range(problem.n_theta):
        if not np.isfinite(lo[k]):
            raise InputError("problem", f"parameter {k} is unbounded below")
        if not np.isfinite(hi[k]):
            raise InputError("problem", f"parameter {k} is unbounded above")
    return lo, hi


def locate_all(
    regions: Sequence[CriticalRegion], thetas: FloatArray, tol: float = 1e-9
) -> NDArray[np.bool_]:
    """Membership (n_regions, n_points): region k holds point j (points are columns θ)."""
    out = np.ones((len(regions), thetas.shape[1]), dtype=bool)
    sizes = np.array([r.A.shape[0] for r in regions], dtype=np.int64)
    has_rows = np.flatnonzero(sizes > 0)  # a region without rows is the whole space
    if has_rows.size == 0:
        return out
    A = np.vstack([regions[k].A for k in has_rows.tolist()])
    b = np.concatenate([regions[k].b for k in has_rows.tolist()])
    starts = np.concatenate([[0], np.cumsum(sizes[has_rows])[:-1]])
    viol = (A @ thetas - b[:, None]) > tol
    out[has_rows] = ~np.logical_or.reduceat(viol, starts, axis=0)
    return out


def check_coverage(
    problem: MPQP,
    regions: Sequence[CriticalRegion],
    n_samples: int = 5000,
    seed: int = 0,
    tol: float = 1e-9,
    law_tol: float = 1e-6,
) -> CoverageReport:
    """Sample the feasible parameter set: points in no region, in regions with different laws.

    Points are drawn uniformly in :func:`feasible_box`; a point is feasible when daqp solves its
    QP and it lies in ``Θ``. ``max_error`` compares each covered point's affine law with daqp.
    """
    lo, hi = feasible_box(problem)
    rng = np.random.default_rng(seed)
    thetas = lo[:, None] + (hi - lo)[:, None] * rng.random((problem.n_theta, n_samples))
    inside = locate_all(regions, thetas, tol)
    n_feasible = n_uncovered = n_conflicting = n_outside = n_overlapping = 0
    max_error = 0.0
    for j in range(n_samples):
        t = thetas[:, j]
        in_theta = problem.A_theta.shape[0] == 0 or bool(
            np.all(problem.A_theta @ t <= problem.b_theta + tol)
        )
        sol = solve_online(problem, t)
        ks = np.flatnonzero(inside[:, j])
        if sol.status != "optimal" or not in_theta:
            n_outside += int(ks.size > 0)
            continue
        n_feasible += 1
        if ks.size == 0:
            n_uncovered += 1
            continue
        r0 = regions[ks[0]]
        n_overlapping += int(ks.size > 1)
        for k in ks[1:]:
            rk = regions[k]
            if np.abs(rk.F - r0.F).max(initial=0) > law_tol or np.abs(rk.g - r0.g).max() > law_tol:
                n_conflicting += 1
                break
        err = float(np.abs(r0.F @ t + r0.g - sol.z).max())
        max_error = max(max_error, err)
    return CoverageReport(
        n_samples, n_feasible, n_uncovered, n_conflicting, n_outside, max_error, n_overlapping
    )

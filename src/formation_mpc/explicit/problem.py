"""The mpQP of :mod:`.mpqp`: the problem, its options, results and errors, and its checks."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc.errors import InputError
from formation_mpc.explicit.region import CriticalRegion

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


_INF = 1e30  # daqp's "no bound"
_STEP_FACTORS = (1.0, 0.1, 10.0, 0.01, 100.0)  # facet steps tried, in units of facet_step


@dataclass(frozen=True)
class MPQP:
    """``min ½zᵀHz + (f + Fθ)ᵀz  s.t.  Gz ≤ w + Sθ,  G_eq z = w_eq + S_eq θ``, ``θ ∈ Θ``.

    ``Θ = {θ : A_theta θ ≤ b_theta}``. The equality rows are optional (``G_eq=None``: none);
    ``w_eq`` and ``S_eq`` default to zeros.
    """

    H: FloatArray  # (n_z, n_z), symmetric positive definite
    f: FloatArray  # (n_z,)
    F: FloatArray  # (n_z, n_theta)
    G: FloatArray  # (n_c, n_z)
    w: FloatArray  # (n_c,)
    S: FloatArray  # (n_c, n_theta)
    A_theta: FloatArray  # (n_p, n_theta)
    b_theta: FloatArray  # (n_p,)
    G_eq: FloatArray = None  # type: ignore[assignment]  # (n_e, n_z); None: no equality
    w_eq: FloatArray = None  # type: ignore[assignment]  # (n_e,)
    S_eq: FloatArray = None  # type: ignore[assignment]  # (n_e, n_theta)

    def __post_init__(self) -> None:
        nz = self.H.shape[0] if np.ndim(self.H) == 2 else 0
        nt = self.F.shape[-1] if np.ndim(self.F) == 2 else 0
        if self.G_eq is None:
            if self.w_eq is not None or self.S_eq is not None:
                raise InputError("G_eq", "w_eq or S_eq given without G_eq")
            G_eq = np.zeros((0, nz))
        else:
            G_eq = np.asarray(self.G_eq, dtype=float)
        ne = G_eq.shape[0] if G_eq.ndim == 2 else -1
        w_eq = np.zeros(max(ne, 0)) if self.w_eq is None else np.asarray(self.w_eq, dtype=float)
        S_eq = (
            np.zeros((max(ne, 0), nt)) if self.S_eq is None else np.asarray(self.S_eq, dtype=float)
        )
        object.__setattr__(self, "G_eq", G_eq)
        object.__setattr__(self, "w_eq", w_eq)
        object.__setattr__(self, "S_eq", S_eq)

    @property
    def n_z(self) -> int:
        """Number of decision variables."""
        return int(self.H.shape[0])

    @property
    def n_theta(self) -> int:
        """Parameter dimension."""
        return int(self.F.shape[1])

    @property
    def n_constraints(self) -> int:
        """Number of rows of ``G z ≤ w + Sθ``."""
        return int(self.G.shape[0])

    @property
    def n_equalities(self) -> int:
        """Number of rows of ``G_eq z = w_eq + S_eq θ``."""
        return int(self.G_eq.shape[0])


@dataclass(frozen=True)
class MPQPSolution:
    """All critical regions of an :class:`MPQP`, with solver statistics."""

    problem: MPQP
    regions: tuple[CriticalRegion, ...]
    solve_time_s: float
    stats: dict[str, int | float] = field(default_factory=dict)

    @property
    def n_regions(self) -> int:
        """Number of critical regions."""
        return len(self.regions)

    @property
    def active_sets(self) -> tuple[tuple[int, ...], ...]:
        """The optimal active set of every region, in region order."""
        return tuple(() if r.active is None else r.active for r in self.regions)

    def locate(self, theta: ArrayLike, tol: float = 1e-9) -> int | None:
        """Index of the first region containing ``θ`` (plain scan), ``None`` if none does."""
        t = np.asarray(theta, dtype=float)
        for k, r in enumerate(self.regions):
            if np.all(r.A @ t <= r.b + tol):
                return k
        return None


class RegionLimitError(RuntimeError):
    """The exploration found more regions than the configured limit."""


@dataclass(frozen=True)
class MPQPOptions:
    """Options and tolerances of :func:`solve_mpqp` (values from DESIGN.md).

    Every tolerance applies to the problem after its scaling (see the module docstring: cost
    divided by ``max|H|``, parameter dimensions narrower than ``[−1, 1]`` magnified to it,
    constraint rows of unit norm), so it is relative to the problem's scale. A set of rows is
    linearly dependent when the smallest Cholesky pivot² of ``G_𝒜 H⁻¹ G_𝒜ᵀ`` is below
    ``dependence_tol``; a region or facet whose Chebyshev radius is below ``min_radius`` is not
    full-dimensional;
    ``facet_step`` is the step beyond a facet's centre where a neighbour is looked for.
    Pruning and unit-norm rows are not options: without them the partition is wrong on
    degenerate problems (overlapping regions).
    """

    max_regions: int = 50_000
    dependence_tol: float = 1e-10  # smallest Cholesky pivot² below this: linearly dependent
    min_radius: float = 1e-6  # minimum Chebyshev radius of a region / facet
    facet_step: float = 1e-5  # step beyond a facet's centre
    zero_row_tol: float = 1e-12  # a row with a smaller norm is treated as zero
    redundancy_tol: float = 1e-9  # row redundant if its LP maximum ≤ rhs + this (unit rows)
    duplicate_tol: float = 1e-9  # two unit rows equal to within this are one facet
    tight_tol: float = 1e-10  # an inactive row with slack ≡ 0 (to this) is tight everywhere
    max_elimination_rows: int = 3000  # Fourier–Motzkin limit for a degenerate tight set
    max_radius: float = 1e4  # cap of the Chebyshev LPs (for unbounded regions)
    qp_primal_tol: float = 1e-10  # daqp primal tolerance of the QPs beyond facets
    implicit_tol: float = 1e-9  # a row whose largest slack is below this is an equality
    max_retries: int = 4  # extra tries (other step lengths) where a facet stays unresolved


@dataclass(frozen=True)
class MPQPBlock:
    """One independent block of a separable :class:`MPQP` (see :func:`split_blocks`)."""

    problem: MPQP
    z_index: IntArray  # decisions of the block, indices into the full z
    theta_index: IntArray  # parameters of the block, indices into the full θ
    constraint_index: IntArray  # rows of the full G in the block
    parameter_row_index: IntArray = field(
        default_factory=lambda: np.zeros(0, dtype=np.int64)
    )  # rows of the full A_theta in the block
    equality_index: IntArray = field(
        default_factory=lambda: np.zeros(0, dtype=np.int64)
    )  # rows of the full G_eq in the block


@dataclass(frozen=True)
class OnlineSolution:
    """The QP at one parameter solved online by daqp (the reference solution)."""

    z: FloatArray  # (n_z,), NaN if not optimal
    active: tuple[int, ...]  # rows with a positive multiplier
    status: str  # "optimal", "infeasible", "unbounded" or "error <daqp exit flag>[, non-finite …]"
    multipliers: FloatArray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class CoverageReport:
    """Sampled check that the regions partition the feasible parameter set."""

    n_samples: int  # points drawn in the bounding box of the feasible parameter set
    n_feasible: int  # of which the QP is feasible (daqp) and θ ∈ Θ
    n_uncovered: int  # feasible points in no region
    n_conflicting: int  # feasible points in two regions with different laws
    n_outside: int  # infeasible points that some region claims
    max_error: float  # largest |z_region(θ) − z_daqp(θ)|∞ over covered feasible points
    n_overlapping: int = 0  # feasible points in two or more regions (whatever their laws)

    @property
    def uncovered_fraction(self) -> float:
        """Share of the feasible samples in no region."""
        return self.n_uncovered / self.n_feasible if self.n_feasible else 0.0


# --------------------------------------------------------------------------------------------
# Validation and small helpers
# --------------------------------------------------------------------------------------------


def _check_problem(p: MPQP) -> None:
    nz, nt, nc = p.H.shape[0] if p.H.ndim == 2 else -1, p.F.shape[-1], p.G.shape[0]
    if p.H.ndim != 2 or p.H.shape != (nz, nz) or nz < 1:
        raise InputError("H", f"must be a square (n_z, n_z) matrix, got {p.H.shape}")
    ne = p.G_eq.shape[0] if p.G_eq.ndim == 2 else -1
    shapes = {
        "f": (p.f.shape, (nz,)),
        "F": (p.F.shape, (nz, nt)),
        "G": (p.G.shape, (nc, nz)),
        "w": (p.w.shape, (nc,)),
        "S": (p.S.shape, (nc, nt)),
        "A_theta": (p.A_theta.shape, (p.A_theta.shape[0], nt)),
        "b_theta": (p.b_theta.shape, (p.A_theta.shape[0],)),
        "G_eq": (p.G_eq.shape, (max(ne, 0), nz)),
        "w_eq": (p.w_eq.shape, (max(ne, 0),)),
        "S_eq": (p.S_eq.shape, (max(ne, 0), nt)),
    }
    for name, (got, want) in shapes.items():
        if got != want:
            raise InputError(name, f"shape {got} does not match {want}")
    for name in ("H", "f", "F", "G", "w", "S", "A_theta", "b_theta", "G_eq", "w_eq", "S_eq"):
        if not np.all(np.isfinite(getattr(p, name))):
            raise InputError(name, "must be finite")
    if not np.allclose(p.H, p.H.T, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(p.H).max())):
        raise InputError("H", "must be symmetric")
    try:
        np.linalg.cholesky(p.H)
    except np.linalg.LinAlgError as exc:
        raise InputError("H", "must be positive definite") from exc

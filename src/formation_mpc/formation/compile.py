"""Compiling the formation law (39): build the mpQP (35)-(38), solve it, check its health.

:func:`compile_law` returns an :class:`~formation_mpc.explicit.law.ExplicitLaw` (one block, or
one per independent block of the problem), with every setting, the solver's health and the cache
key (:func:`law_cache_key`, a hash of the built problem arrays) in ``law.problem``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from formation_mpc.errors import InputError, NumericalError
from formation_mpc.explicit.law import ExplicitLaw, LawBlock, input_bounds
from formation_mpc.explicit.lawfile import LAW_VERSION, jsonable, load_law
from formation_mpc.formation.settings import FormationSettings

if TYPE_CHECKING:
    from formation_mpc.explicit.mpqp import MPQP, MPQPOptions, MPQPSolution
    from formation_mpc.formation.problem import FormationProblem

#: Keys of a law's ``problem`` that are not :class:`FormationSettings` fields.
NOT_SETTINGS = (
    "digest",
    "parameter_names",
    "input_names",
    "solver",
    "merge",
    "projection_box",
    "relaxed_regions",
    "soft",
)
#: Points drawn (per block) by the compile-time coverage check (``mpqp.check_coverage``).
COVERAGE_SAMPLES = 1000
#: Largest |law − daqp| (all decisions) the compile-time coverage check accepts.
COVERAGE_MAX_ERROR = 1e-6


def law_problem_dict(settings: FormationSettings) -> dict[str, Any]:
    """The ``problem`` entry of a law file: every setting (``to_dict``) and the digest."""
    d = dict(settings.to_dict())
    d["digest"] = settings.digest()
    out: dict[str, Any] = jsonable(d)
    return out


def law_settings(law: ExplicitLaw) -> FormationSettings:
    """The :class:`FormationSettings` stored in ``law.problem`` (:class:`InputError` if absent)."""
    d = {k: v for k, v in law.problem.items() if k not in NOT_SETTINGS}
    return FormationSettings.from_dict(d, "problem")


def check_formation_law(law: ExplicitLaw) -> ExplicitLaw:
    """A law whose ``problem`` holds formation settings must have their shape: θ = e(0) (3), or
    (e(0), z(0)) (6) with joint forbidden zones, and 2 inputs (:class:`InputError` naming the
    field)."""
    problem = law.problem
    if "error_max" in problem:
        zones = problem.get("forbidden", [])
        if not isinstance(zones, list):
            raise InputError("problem.forbidden", "expected a list of zones")
        expected = 6 if zones and problem.get("zone_offset") is None else 3
        if law.parameter_dim != expected:
            raise InputError(
                "parameter_dim",
                f"the settings in problem give {expected} parameters "
                f"({'e(0), z(0)' if expected == 6 else 'e(0)'}), got {law.parameter_dim}",
            )
        if law.input_dim != 2:
            raise InputError(
                "input_dim", f"the settings in problem give 2 inputs, got {law.input_dim}"
            )
    return law


def load_formation_law(path: str | os.PathLike[str]) -> ExplicitLaw:
    """:func:`~formation_mpc.explicit.lawfile.load_law` plus :func:`check_formation_law`."""
    return check_formation_law(load_law(path))


#: ``min_radius`` of the formation laws' mpQP (the generic default is 1e-6): the shipped driving
#: law has real regions of Chebyshev radius 2.6e-7 (451 -> 453 regions per block, 0 gaps); every
#: compiled law's coverage and conflicts are checked at compile time (``solver`` health), which
#: is what makes the smaller radius safe here (on a random degenerate mpQP with an equality it
#: admitted a sliver region with a wrong law, hypothesis case seed 174 of tests/test_mpqp.py).
FORMATION_MIN_RADIUS = 1e-7

#: The modules whose code decides what a compiled law is (the problem's arrays are hashed apart).
SOLVER_MODULES = (
    "formation_mpc.explicit.mpqp",
    "formation_mpc.explicit.problem",
    "formation_mpc.explicit.qp",
    "formation_mpc.explicit.explore",
    "formation_mpc.explicit.scaling",
    "formation_mpc.explicit.region",
    "formation_mpc.explicit.law",
    "formation_mpc.explicit.pointloc",
    "formation_mpc.explicit.merge",
    "formation_mpc.formation.soft",
    "formation_mpc.formation.compile",
)


def solver_source_digest() -> str:
    """sha256 (hex) of the source files of :data:`SOLVER_MODULES`."""
    h = hashlib.sha256()
    for name in SOLVER_MODULES:
        spec = importlib.util.find_spec(name)
        origin = spec.origin if spec is not None else None
        h.update(name.encode())
        h.update(Path(origin).read_bytes() if origin else b"?")
    return h.hexdigest()


def law_cache_key(
    settings: FormationSettings,
    options: MPQPOptions | None = None,
    *,
    separate: bool = True,
    merge: bool = False,
    problem: FormationProblem | None = None,
) -> str:
    """sha256 (hex) of everything a compiled law depends on.

    The arrays of the built mpQP (``H, f, F, G, w, S, A_theta, b_theta`` and any other array
    field, dtype, shape and bytes), the number of inputs, the settings' digest, every
    :class:`MPQPOptions` field, ``separate``, ``merge``, the law file version, the package
    version ``formation_mpc.__version__`` and :func:`solver_source_digest` (so an edit of the
    solver, the law or the search tree invalidates cached laws even while the version number
    stays). ``problem`` saves rebuilding it.
    """
    from formation_mpc import __version__
    from formation_mpc.explicit.mpqp import MPQPOptions
    from formation_mpc.formation.problem import build_formation_problem

    if settings.soft:  # ρ_l is a function of the hard problem (and the digest has the rest)
        fp = build_formation_problem(dataclasses.replace(settings, constraints="hard"))
    else:
        fp = problem if problem is not None else build_formation_problem(settings)
    opts = options if options is not None else MPQPOptions(min_radius=FORMATION_MIN_RADIUS)
    payload = {
        "package_version": __version__,
        "solver_source": solver_source_digest(),
        "law_version": LAW_VERSION,
        "settings": settings.digest(),
        "n_inputs": int(fp.n_inputs),
        "options": jsonable(dataclasses.asdict(opts)),
        "separate": bool(separate),
        "merge": bool(merge),
    }
    h = hashlib.sha256(json.dumps(payload, sort_keys=True, separators=(",", ":")).encode())
    for f in dataclasses.fields(fp.mpqp):
        value = getattr(fp.mpqp, f.name)
        if isinstance(value, np.ndarray):
            a = np.ascontiguousarray(value, dtype=np.float64)
            h.update(f"{f.name}{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def solver_warnings(law: ExplicitLaw) -> tuple[str, ...]:
    """The health warnings recorded at compile time (``problem.solver.warnings``; empty when the
    solver found no hole, no unmerged degenerate set and the coverage check passed)."""
    solver = law.problem.get("solver")
    if not isinstance(solver, Mapping):
        return ()
    return tuple(str(w) for w in solver.get("warnings", []))


def _health(
    solutions: Sequence[tuple[MPQP, MPQPSolution]], coverage_samples: int
) -> dict[str, Any]:
    """Solver statistics and the sampled coverage check, summed over the blocks."""
    from formation_mpc.explicit.mpqp import check_coverage

    n_unresolved = sum(int(sol.stats.get("n_unresolved", 0)) for _, sol in solutions)
    n_unmerged = sum(int(sol.stats.get("n_degenerate_unmerged", 0)) for _, sol in solutions)
    keys = ("n_samples", "n_feasible", "n_uncovered", "n_conflicting", "n_overlapping")
    cov: dict[str, Any] = {k: 0 for k in (*keys, "n_outside")}
    cov["max_error"] = 0.0
    if coverage_samples > 0:
        for k, (mp, sol) in enumerate(solutions):
            rep = check_coverage(mp, sol.regions, n_samples=coverage_samples, seed=k)
            for key in (*keys, "n_outside"):
                cov[key] += int(getattr(rep, key))
            cov["max_error"] = max(float(cov["max_error"]), float(rep.max_error))
    found: list[str] = []
    if n_unresolved:
        found.append(
            f"{n_unresolved} unresolved facet(s): the solver found no region beyond them "
            "(possible holes in the law's domain)"
        )
    if n_unmerged:
        found.append(
            f"{n_unmerged} degenerate tight set(s) left unmerged (possibly overlapping regions; "
            "raise MPQPOptions.max_elimination_rows)"
        )
    if cov["n_uncovered"]:
        found.append(
            f"coverage check: {cov['n_uncovered']} of {cov['n_feasible']} feasible samples in "
            "no region (holes)"
        )
    if cov["n_conflicting"]:
        found.append(
            f"coverage check: {cov['n_conflicting']} samples in regions with different laws"
        )
    if cov["n_outside"]:
        found.append(
            f"coverage check: {cov['n_outside']} infeasible samples claimed by some region"
        )
    if float(cov["max_error"]) > COVERAGE_MAX_ERROR:
        found.append(
            f"coverage check: law differs from daqp by {cov['max_error']:.3g} "
            f"(> {COVERAGE_MAX_ERROR:g})"
        )
    return {
        "n_unresolved": n_unresolved,
        "n_degenerate_unmerged": n_unmerged,
        "coverage": cov,
        "warnings": found,
    }


def _projection_box(fp: FormationProblem) -> dict[str, list[float]]:
    """The law's box: the operating box (soft), the parameter box (hard); with zones, z's box."""
    s = fp.settings
    lo, hi = s.operating_bounds() if s.soft else (s.error_lower, s.error_max)
    if fp.mpqp.n_theta == 6:
        lo, hi = (*lo, *s.position_lower), (*hi, *s.position_max)
    return {"lo": [float(x) for x in lo], "hi": [float(x) for x in hi]}


def _relaxed(sol: MPQPSolution, z_index: Sequence[int], n_v: int) -> list[int]:
    """Regions of ``sol`` where some slack (decision ``z_index[j] ≥ n_v``) is not ≡ 0."""
    cols = [j for j, zi in enumerate(z_index) if zi >= n_v]
    if not cols:
        return []
    return [
        k
        for k, r in enumerate(sol.regions)
        if float(np.max(np.abs(r.F[cols]), initial=0.0) + np.max(np.abs(r.g[cols]))) > 1e-12
    ]


def compile_law(
    settings: FormationSettings,
    *,
    separate: bool = True,
    progress: Callable[..., Any] | None = None,
    options: MPQPOptions | None = None,
    coverage_samples: int = COVERAGE_SAMPLES,
    strict: bool = True,
    merge: bool = False,
) -> ExplicitLaw:
    """Build the formation mpQP (35)-(38), solve it, keep the first input: the law (39).

    With ``separate`` and a problem that splits into independent blocks (DESIGN.md), each block is
    solved apart (one :class:`~formation_mpc.explicit.law.LawBlock` each). With ``merge`` regions
    sharing one affine law are merged where their union is convex (``problem["merge"]``).

    Health: the solver's ``n_unresolved`` (holes) and ``n_degenerate_unmerged`` (possibly
    overlapping regions), and a sampled coverage check (``coverage_samples`` points per block, 0
    to skip) are stored in ``problem["solver"]`` with the options and the cache key. Any defect
    raises :class:`NumericalError` (``strict``), or with ``strict=False`` is recorded in
    ``problem["solver"]["warnings"]`` (:func:`solver_warnings`) and issued as a RuntimeWarning.
    """
    from formation_mpc.explicit import mpqp
    from formation_mpc.formation.problem import build_formation_problem

    opts = options if options is not None else mpqp.MPQPOptions(min_radius=FORMATION_MIN_RADIUS)
    if isinstance(coverage_samples, bool) or not isinstance(coverage_samples, int):
        raise InputError("coverage_samples", f"expected an integer, got {coverage_samples!r}")
    if coverage_samples < 0:
        raise InputError("coverage_samples", f"must be ≥ 0, got {coverage_samples}")

    def solve(mp: MPQP) -> MPQPSolution:
        if progress is not None:
            return mpqp.solve_mpqp(mp, opts, progress=progress)
        return mpqp.solve_mpqp(mp, opts)

    fp = build_formation_problem(settings)
    mp = fp.mpqp
    m = int(fp.n_inputs)
    n_v = m * settings.horizon  # decisions after these are the slacks of soft constraints
    problem = law_problem_dict(settings)
    problem["parameter_names"] = list(fp.parameter_names)
    problem["input_names"] = list(fp.input_names)
    problem["projection_box"] = _projection_box(fp)
    if fp.slack_names:
        from formation_mpc.formation.soft import SOFT_QUADRATIC

        problem["soft"] = {
            "penalty_linear": fp.penalty,
            "penalty_quadratic": SOFT_QUADRATIC,
            "slacks": list(fp.slack_names),
        }
    blocks = mpqp.split_blocks(mp) if separate else ()
    if len(blocks) <= 1:
        sol = solve(mp)
        solutions = [(mp, sol)]
        problem["relaxed_regions"] = [_relaxed(sol, list(range(mp.n_z)), n_v)]
        law = ExplicitLaw.from_solution(sol, m, problem)
    else:
        lo, hi = input_bounds(problem, m)
        out = []
        solutions = []
        problem["relaxed_regions"] = []
        for blk in blocks:
            z_index = [int(i) for i in blk.z_index]
            local = [j for j, zi in enumerate(z_index) if zi < m]
            in_index = tuple(z_index[j] for j in local)
            if not local:  # slacks of rows no input changes (e2 at v_n = 0): no law for u
                continue
            sol = solve(blk.problem)
            solutions.append((blk.problem, sol))
            problem["relaxed_regions"].append(_relaxed(sol, z_index, n_v))
            regions = tuple(r.first_rows(local) for r in sol.regions)
            sel = list(in_index)
            theta_index = tuple(int(i) for i in blk.theta_index)
            out.append(LawBlock(regions, theta_index, in_index, lo[sel], hi[sel]))
        if sorted(i for b in out for i in b.input_index) != list(range(m)):
            raise NumericalError("split_blocks: the blocks do not cover every first input once")
        law = ExplicitLaw(tuple(out), int(mp.n_theta), m, problem)
    health = _health(solutions, coverage_samples)
    from formation_mpc import __version__

    law.problem["solver"] = {
        "package_version": __version__,
        "options": jsonable(dataclasses.asdict(opts)),
        "cache_key": law_cache_key(settings, opts, separate=separate, merge=merge, problem=fp),
        **health,
    }
    if health["warnings"]:
        text = "; ".join(health["warnings"])
        if strict:
            raise NumericalError(f"explicit law failed its health checks: {text}")
        warnings.warn(f"explicit law failed its health checks: {text}", RuntimeWarning, 2)
    if merge:
        law, _ = law.merged()
    return law

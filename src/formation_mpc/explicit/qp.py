"""The sub-problems of :mod:`.mpqp` (daqp): QPs and LPs, Chebyshev balls, redundant rows in the
joint ``(z, θ)`` space, independent blocks, and the online solve of one parameter."""

from __future__ import annotations

import daqp
import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph
from numpy.typing import ArrayLike, NDArray

from formation_mpc.errors import InputError
from formation_mpc.explicit.problem import (
    _INF,
    MPQP,
    MPQPBlock,
    MPQPOptions,
    OnlineSolution,
    _check_problem,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def _mpqp(
    H: ArrayLike,
    f: ArrayLike,
    F: ArrayLike,
    G: ArrayLike,
    w: ArrayLike,
    S: ArrayLike,
    At: ArrayLike,
    bt: ArrayLike,
    eq: tuple[ArrayLike, ArrayLike, ArrayLike] | None = None,
) -> MPQP:
    extra: dict[str, FloatArray] = {}
    if eq is not None:
        extra = {
            k: np.asarray(v, dtype=float) for k, v in zip(("G_eq", "w_eq", "S_eq"), eq, strict=True)
        }
    return MPQP(
        H=np.asarray(H, dtype=float),
        f=np.asarray(f, dtype=float),
        F=np.asarray(F, dtype=float),
        G=np.asarray(G, dtype=float),
        w=np.asarray(w, dtype=float),
        S=np.asarray(S, dtype=float),
        A_theta=np.asarray(At, dtype=float),
        b_theta=np.asarray(bt, dtype=float),
        **extra,
    )


def _lp(
    c: FloatArray,
    A: FloatArray,
    b: FloatArray,
    A_eq: FloatArray | None = None,
    b_eq: FloatArray | None = None,
) -> tuple[FloatArray, int]:
    """``min cᵀx s.t. A x ≤ b, A_eq x = b_eq`` by daqp; (x, flag: 1 optimal, −1 infeasible, …)."""
    if A_eq is None or A_eq.shape[0] == 0:
        if A.shape[0] == 0:
            return np.zeros(c.shape[0]), (1 if not np.any(c) else -3)
        x, _, flag, _ = daqp.solve(None, c, np.array(A), np.array(b), np.full(b.shape[0], -_INF))
        return np.asarray(x, dtype=float), int(flag)
    M = np.vstack([A.reshape(-1, c.shape[0]), A_eq])
    upper = np.concatenate([b, b_eq])
    lower = np.concatenate([np.full(b.shape[0], -_INF), b_eq])
    sense = np.zeros(upper.shape[0], dtype=np.int32)
    sense[b.shape[0] :] = 5
    x, _, flag, _ = daqp.solve(None, c, M, upper, lower, sense)
    return np.asarray(x, dtype=float), int(flag)


def chebyshev_ball(A: ArrayLike, b: ArrayLike, max_radius: float = 1e4) -> tuple[FloatArray, float]:
    """Centre and radius of the largest ball in ``{x : A x ≤ b}`` (radius ``−inf`` if empty)."""
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    n = A.shape[1]
    norms = np.linalg.norm(A, axis=1)
    M = np.zeros((A.shape[0] + 1, n + 1))
    M[:-1, :n] = A
    M[:-1, n] = norms
    M[-1, n] = 1.0
    c = np.zeros(n + 1)
    c[n] = -1.0
    x, flag = _lp(c, M, np.append(b, max_radius))
    if flag != 1:
        return np.full(n, np.nan), -np.inf
    return x[:n], float(x[n])


def _joint(p: MPQP) -> tuple[FloatArray, FloatArray]:
    """Rows of the joint polytope ``{(z, θ) : Gz − Sθ ≤ w, A_theta θ ≤ b_theta}``."""
    nz, nt = p.n_z, p.n_theta
    top = np.hstack([p.G, -p.S])
    bottom = np.hstack([np.zeros((p.A_theta.shape[0], nz)), p.A_theta])
    return np.vstack([top, bottom]).reshape(-1, nz + nt), np.concatenate([p.w, p.b_theta])


def _joint_eq(p: MPQP) -> tuple[FloatArray, FloatArray]:
    """Equality rows of the joint polytope: ``G_eq z − S_eq θ = w_eq``."""
    return np.hstack([p.G_eq, -p.S_eq]).reshape(-1, p.n_z + p.n_theta), p.w_eq


# --------------------------------------------------------------------------------------------
# Pre-processing: pruning and separation
# --------------------------------------------------------------------------------------------


def _prune(p: MPQP, options: MPQPOptions) -> tuple[MPQP, IntArray]:
    """:func:`prune_constraints` plus the original indices of the kept rows of ``G``."""
    _check_problem(p)
    nz, nt = p.n_z, p.n_theta
    G, w, S = p.G.copy(), p.w.copy(), p.S.copy()
    At, bt = p.A_theta.copy(), p.b_theta.copy()
    gnorm = np.linalg.norm(G, axis=1)
    scale_ref = max(1.0, float(np.abs(G).max(initial=0.0)))
    zero = gnorm <= options.zero_row_tol * scale_ref
    # rows no decision can change: −S_r θ ≤ w_r belongs to the parameter set
    At = np.vstack([At, -S[zero]]).reshape(-1, nt)
    bt = np.concatenate([bt, w[zero]])
    kept = np.flatnonzero(~zero)
    G, w, S = G[kept], w[kept], S[kept]
    # parameter rows: drop 0 ≤ b, reject 0 ≤ b < 0
    tn = np.linalg.norm(At, axis=1)
    tz = tn <= options.zero_row_tol * max(1.0, float(np.abs(At).max(initial=0.0)))
    if np.any(bt[tz] < -options.redundancy_tol):
        raise InputError("problem", "a constraint reads 0 ≤ negative number: infeasible")
    At, bt, tn = At[~tz], bt[~tz], tn[~tz]
    jn = np.linalg.norm(np.hstack([G, S]), axis=1)
    G, w, S = G / jn[:, None], w / jn, S / jn[:, None]
    At, bt = At / tn[:, None], bt / tn
    # duplicates and (weakly) redundant rows in the joint (z, θ) space, removed one at a time
    M = np.vstack([np.hstack([G, -S]), np.hstack([np.zeros((At.shape[0], nz)), At])])
    M = M.reshape(-1, nz + nt)
    rhs = np.concatenate([w, bt])
    E, e = _joint_eq(p)
    alive = np.ones(M.shape[0], dtype=bool)
    if M.shape[0]:
        _, flag = _lp(np.zeros(nz + nt), M, rhs, E, e)
        if flag == -1:
            raise InputError("problem", "the joint (z, θ) feasible set is empty")
    for r in range(M.shape[0]):
        alive[r] = False
        if not np.any(alive) and E.shape[0] == 0:
            alive[r] = True
            continue
        x, flag = _lp(-M[r], M[alive], rhs[alive], E, e)
        if not (flag == 1 and float(M[r] @ x) <= rhs[r] + options.redundancy_tol):
            alive[r] = True
    nc = G.shape[0]
    keep_g = alive[:nc]
    keep_t = alive[nc:]
    out = _mpqp(
        p.H,
        p.f,
        p.F,
        G[keep_g],
        w[keep_g],
        S[keep_g],
        At[keep_t],
        bt[keep_t],
        (p.G_eq, p.w_eq, p.S_eq) if p.n_equalities else None,
    )
    return out, kept[keep_g].astype(np.int64)


def prune_constraints(problem: MPQP, options: MPQPOptions | None = None) -> MPQP:
    """Equivalent problem with fewer, scaled rows (equality rows kept as they are).

    Rows whose ``G`` row is zero move to the parameter set; rows are scaled to unit norm (the
    joint row ``[G_r, −S_r]``); duplicate and (weakly) redundant rows of the joint polytope
    ``{(z, θ) : Gz − Sθ ≤ w, G_eq z − S_eq θ = w_eq, A_theta θ ≤ b_theta}`` are removed one at a
    time, each by an LP (so of two duplicates one stays). The feasible set and every optimiser
    are unchanged.
    """
    return _prune(problem, options or MPQPOptions())[0]


def split_blocks(problem: MPQP, tol: float = 1e-12) -> tuple[MPQPBlock, ...]:
    """Independent blocks: the connected components of the coupling of decisions and parameters.

    Nodes are the decisions, the parameters, the rows of ``G``, ``A_theta`` and ``G_eq``; edges
    are the nonzeros of ``H`` (z–z), ``F`` (z–θ), ``G``/``G_eq`` (row–z), ``S``/``S_eq`` (row–θ)
    and ``A_theta`` (row–θ).
    Components without a decision or without a parameter are merged into the first block.
    Returns one block holding everything if the problem does not separate. The product of the
    blocks' region counts is the region count of the joint problem. An entry counts as zero when
    its magnitude is at most ``tol`` times the largest of its matrix (round-off of a Riccati
    solution, ~1e-15 here); such couplings are left out of the blocks.
    """
    _check_problem(problem)
    nz, nt, nc, npr = (
        problem.n_z,
        problem.n_theta,
        problem.n_constraints,
        problem.A_theta.shape[0],
    )
    ne = problem.n_equalities
    oz, ot, oc, op = 0, nz, nz + nt, nz + nt + nc
    oe = op + npr
    n = oe + ne
    rows: list[IntArray] = []
    cols: list[IntArray] = []

    def edges(M: FloatArray, r0: int, c0: int) -> None:
        i, j = np.nonzero(np.abs(M) > tol * float(np.abs(M).max(initial=0.0)))
        rows.append(i + r0)
        cols.append(j + c0)

    edges(problem.H, oz, oz)
    edges(problem.F, oz, ot)
    edges(problem.G, oc, oz)
    edges(problem.S, oc, ot)
    edges(problem.A_theta, op, ot)
    edges(problem.G_eq, oe, oz)
    edges(problem.S_eq, oe, ot)
    r = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, dtype=np.int64)
    adj = scipy.sparse.coo_matrix((np.ones(r.shape[0]), (r, c)), shape=(n, n))
    _, labels = scipy.sparse.csgraph.connected_components(adj, directed=False)
    comps: dict[int, dict[str, list[int]]] = {}
    for node, lab in enumerate(labels):
        d = comps.setdefault(int(lab), {"z": [], "t": [], "c": [], "p": [], "e": []})
        if node < ot:
            d["z"].append(node - oz)
        elif node < oc:
            d["t"].append(node - ot)
        elif node < op:
            d["c"].append(node - oc)
        elif node < oe:
            d["p"].append(node - op)
        else:
            d["e"].append(node - oe)
    proper = [d for d in comps.values() if d["z"] and d["t"]]
    rest = [d for d in comps.values() if not (d["z"] and d["t"])]
    if not proper:
        proper = [{"z": list(range(nz)), "t": list(range(nt)), "c": [], "p": [], "e": []}]
        proper[0]["c"] = list(range(nc))
        proper[0]["p"] = list(range(npr))
        proper[0]["e"] = list(range(ne))
        rest = []
    proper.sort(key=lambda d: min(d["z"]))
    for d in rest:
        for key in ("z", "t", "c", "p", "e"):
            proper[0][key].extend(d[key])
    blocks = []
    for d in proper:
        zi, ti, ci, pi, ei = (np.array(sorted(set(d[k])), dtype=np.int64) for k in "ztcpe")
        sub = _mpqp(
            problem.H[np.ix_(zi, zi)],
            problem.f[zi],
            problem.F[np.ix_(zi, ti)],
            problem.G[np.ix_(ci, zi)],
            problem.w[ci],
            problem.S[np.ix_(ci, ti)],
            problem.A_theta[np.ix_(pi, ti)],
            problem.b_theta[pi],
            (problem.G_eq[np.ix_(ei, zi)], problem.w_eq[ei], problem.S_eq[np.ix_(ei, ti)])
            if ne
            else None,
        )
        blocks.append(MPQPBlock(sub, zi, ti, ci, pi, ei))
    return tuple(blocks)


# --------------------------------------------------------------------------------------------
# The online reference
# --------------------------------------------------------------------------------------------


def _status(flag: int) -> str:
    if flag in (1, 2):
        return "optimal"
    if flag == -1:
        return "infeasible"
    if flag == -3:
        return "unbounded"
    return f"error {flag}"


def solve_online(problem: MPQP, theta: ArrayLike, primal_tol: float = 1e-10) -> OnlineSolution:
    """Solve the QP at one ``θ`` with daqp: the reference solution. Does not check ``θ ∈ Θ``.

    Equality rows are passed to daqp as equalities; ``active`` and ``multipliers`` refer to the
    inequality rows ``G`` only.
    """
    t = np.asarray(theta, dtype=float).reshape(problem.n_theta)
    # the cost divided by max|H| (as in solve_mpqp): the minimiser is the same, daqp's absolute
    # tolerances stay meaningful at any cost scale; multipliers are scaled back
    cost_scale = float(np.abs(problem.H).max(initial=0.0)) or 1.0
    H = np.array(problem.H) / cost_scale
    q = (problem.f + problem.F @ t) / cost_scale
    nc, ne = problem.n_constraints, problem.n_equalities
    if nc + ne == 0:
        z = -np.linalg.solve(H, q)
        return OnlineSolution(z, (), "optimal", np.zeros(0))
    upper = np.concatenate([problem.w + problem.S @ t, problem.w_eq + problem.S_eq @ t])
    lower = np.concatenate([np.full(nc, -_INF), upper[nc:]])
    sense = np.zeros(nc + ne, dtype=np.int32)
    sense[nc:] = 5
    x, _, flag, info = daqp.solve(
        H,
        q,
        np.vstack([problem.G, problem.G_eq]),
        upper,
        lower,
        sense,
        primal_tol=primal_tol,
    )
    status = _status(int(flag))
    lam = np.asarray(info["lam"], dtype=float)[:nc] * cost_scale
    if status == "optimal" and not np.all(np.isfinite(x)):
        status = f"error {int(flag)}, non-finite solution"
    if status != "optimal":
        return OnlineSolution(np.full(problem.n_z, np.nan), (), status, lam)
    active = tuple(int(i) for i in np.flatnonzero(lam > 0.0))
    return OnlineSolution(np.asarray(x, dtype=float), active, status, lam)


# --------------------------------------------------------------------------------------------
# The explorer
# --------------------------------------------------------------------------------------------

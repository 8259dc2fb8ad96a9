"""The pre-processing of :func:`.mpqp.solve_mpqp` (:mod:`.mpqp`'s docstring): scaling, the
feasible parameter box, implicit equalities, their null-space elimination and the lifting back."""

from __future__ import annotations

from dataclasses import dataclass

import daqp
import numpy as np
from numpy.typing import NDArray

from formation_mpc.errors import InputError
from formation_mpc.explicit.explore import _Region
from formation_mpc.explicit.problem import (
    MPQP,
    MPQPOptions,
)
from formation_mpc.explicit.qp import (
    _joint,
    _joint_eq,
    _lp,
    _mpqp,
    chebyshev_ball,
)
from formation_mpc.explicit.region import CriticalRegion

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class _Scaled:
    """The problem the explorer solves, in ``(y, θ̃)``, and the maps back to the given one.

    ``z = z0 + Zt θ̃ + N y`` (the equalities eliminated) and ``θ = centre + scale ⊙ θ̃``;
    ``kept[j]`` is the row of the given ``G`` behind row ``j`` of ``problem.G``; ``implicit``
    lists the given rows that hold with equality on the whole feasible set.
    """

    problem: MPQP
    kept: IntArray
    implicit: tuple[int, ...]
    z0: FloatArray
    Zt: FloatArray
    N: FloatArray
    centre: FloatArray
    scale: FloatArray
    cost_scale: float

    @property
    def identity_theta(self) -> bool:
        """θ̃ = θ (no parameter scaling)."""
        return bool(np.all(self.scale == 1.0) and np.all(self.centre == 0.0))


def _parameter_box(p: MPQP) -> tuple[FloatArray, FloatArray]:
    """Bounding box of the feasible parameter set by LPs; ±inf where unbounded.

    Raises :class:`InputError` if the joint feasible set is empty.
    """
    JA, Jb = _joint(p)
    E, e = _joint_eq(p)
    nz, nt = p.n_z, p.n_theta
    lo, hi = np.full(nt, -np.inf), np.full(nt, np.inf)
    if JA.shape[0] + E.shape[0] == 0:
        return lo, hi
    for k in range(nt):
        for sign, out in ((1.0, lo), (-1.0, hi)):
            c = np.zeros(nz + nt)
            c[nz + k] = sign
            x, flag = _lp(c, JA, Jb, E, e)
            if flag == -1:
                raise InputError("problem", "the feasible set is empty: no (z, θ) meets every row")
            if flag in (1, 2):
                out[k] = x[nz + k]
    return lo, hi


def _implicit_rows(
    M: FloatArray, rhs: FloatArray, E: FloatArray, e: FloatArray, tol: float
) -> IntArray:
    """Rows of ``M x ≤ rhs`` (unit rows) tight on the whole set ``{M x ≤ rhs, E x = e}``.

    One LP maximises the sum of slacks capped at 1; a row whose slack stays below ``tol`` there is
    a candidate, confirmed by an LP maximising its own slack (minimising its row).
    """
    n = M.shape[1]
    ok = np.linalg.norm(M, axis=1) > 0
    rows = np.flatnonzero(ok)
    if rows.size == 0:
        return rows
    k = rows.size
    A = np.zeros((2 * k, n + k))
    A[:k, :n] = M[rows]
    A[:k, n:] = np.eye(k)
    A[k:, n:] = np.eye(k)
    b = np.concatenate([rhs[rows], np.ones(k)])
    Ee = np.hstack([E, np.zeros((E.shape[0], k))]) if E.shape[0] else None
    c = np.concatenate([np.zeros(n), -np.ones(k)])
    A = np.vstack([A, np.hstack([np.zeros((k, n)), -np.eye(k)])])
    b = np.concatenate([b, np.zeros(k)])
    x, flag = _lp(c, A, b, Ee, e if Ee is not None else None)
    if flag not in (1, 2):
        return np.zeros(0, dtype=np.int64)
    out = []
    for j in rows[x[n:] <= tol].tolist():
        y, fl = _lp(M[j], M[rows], rhs[rows], E if E.shape[0] else None, e)
        if fl in (1, 2) and rhs[j] - float(M[j] @ y) <= tol:
            out.append(j)
    return np.array(out, dtype=np.int64)


def _scale_and_reduce(p: MPQP, o: MPQPOptions) -> _Scaled:
    """Scale the cost and the parameter, make implicit equalities explicit and eliminate them."""
    nz, nt, nc = p.n_z, p.n_theta, p.n_constraints
    cost_scale = float(np.abs(p.H).max())
    H, f, F = p.H / cost_scale, p.f / cost_scale, p.F / cost_scale
    lo, hi = _parameter_box(p)
    fin = np.isfinite(lo) & np.isfinite(hi)
    width = np.where(fin, np.where(fin, hi, 0.0) - np.where(fin, lo, 0.0), np.inf)
    size = np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
    flat = np.flatnonzero(fin & (width <= 1e-9 * np.where(fin, size, 1.0)))
    if flat.size:
        k = int(flat[0])
        raise InputError(
            "A_theta",
            f"the feasible parameter set is lower-dimensional: θ[{k}] is fixed to {lo[k]:.6g}",
        )
    # narrow dimensions are magnified to ±1; wide ones keep their units: small regions of a wide
    # box are real (PPOPT's generate_mpqp(6, 3, 20, seed=3): radii 1e-5 in a ±100 box)
    half = 0.5 * np.where(fin, width, 2.0)
    narrow = fin & (half < 1.0)
    centre = np.where(narrow, 0.5 * (np.where(fin, lo, 0.0) + np.where(fin, hi, 0.0)), 0.0)
    scale = np.where(narrow, half, 1.0)
    f = f + F @ centre
    F = F * scale
    w, S = p.w + p.S @ centre, p.S * scale
    At, bt = p.A_theta * scale, p.b_theta - p.A_theta @ centre
    w_eq, S_eq = p.w_eq + p.S_eq @ centre, p.S_eq * scale
    G, G_eq = p.G, p.G_eq
    # implicit equalities (e.g. an equality written as two rows): only if the joint set is flat
    M = np.vstack([np.hstack([G, -S]), np.hstack([np.zeros((At.shape[0], nz)), At])])
    M = M.reshape(-1, nz + nt)
    rhs = np.concatenate([w, bt])
    norms = np.linalg.norm(M, axis=1)
    nzr = norms > 0
    Mu, ru = M.copy(), rhs.copy()
    Mu[nzr] /= norms[nzr, None]
    ru[nzr] /= norms[nzr]
    E = np.hstack([G_eq, -S_eq]).reshape(-1, nz + nt)
    implicit = np.zeros(0, dtype=np.int64)
    if Mu.shape[0]:
        JA = Mu[nzr]
        if E.shape[0]:  # a ball inside the affine hull of the equalities
            _, sv, Vt = np.linalg.svd(E)
            B = Vt[int(np.sum(sv > 1e-9 * max(1.0, float(sv.max())))) :].T
            x0, flag = _lp(np.zeros(nz + nt), JA, ru[nzr], E, w_eq)
            radius = -np.inf
            if flag in (1, 2) and B.shape[1]:
                _, radius = chebyshev_ball(JA @ B, ru[nzr] - JA @ x0, o.max_radius)
        else:
            _, radius = chebyshev_ball(JA, ru[nzr], o.max_radius)
        if not radius > o.implicit_tol:
            implicit = _implicit_rows(Mu, ru, E, w_eq, o.implicit_tol)
    zero_g = np.linalg.norm(G, axis=1) == 0
    if any(j >= nc or zero_g[j] for j in implicit.tolist()):
        raise InputError(
            "A_theta",
            "the feasible parameter set is lower-dimensional (a row on θ alone holds with "
            "equality everywhere)",
        )
    imp = implicit[implicit < nc]
    if imp.size:
        G_eq = np.vstack([G_eq, G[imp]])
        w_eq = np.concatenate([w_eq, w[imp]])
        S_eq = np.vstack([S_eq, S[imp]])
    rest = np.setdiff1d(np.arange(nc), imp)
    G, w, S = G[rest], w[rest], S[rest]
    if G_eq.shape[0] == 0:
        z0, Zt, N = np.zeros(nz), np.zeros((nz, nt)), np.eye(nz)
        Hy, fy, Fy = H, f, F
    else:
        jn = np.linalg.norm(np.hstack([G_eq, S_eq]), axis=1)
        if np.any(jn == 0):
            if np.any(np.abs(w_eq[jn == 0]) > 1e-9 * max(1.0, float(np.abs(w_eq).max()))):
                raise InputError("G_eq", "an equality reads 0 = nonzero: infeasible")
            jn = np.where(jn == 0, 1.0, jn)
        Ge, we, Se = G_eq / jn[:, None], w_eq / jn, S_eq / jn[:, None]
        U, sv, Vt = np.linalg.svd(Ge)
        rank = int(np.sum(sv > 1e-9))
        Un = U[:, rank:]
        if np.abs(Un.T @ Se).max(initial=0.0) > 1e-9:
            raise InputError(
                "G_eq",
                "the equalities fix a combination of θ alone: the feasible parameter set is "
                "lower-dimensional",
            )
        if np.abs(Un.T @ we).max(initial=0.0) > 1e-9 * max(1.0, float(np.abs(we).max())):
            raise InputError("G_eq", "the equalities are inconsistent: infeasible")
        pinv = Vt[:rank].T @ (U[:, :rank].T / sv[:rank, None])
        z0, Zt, N = pinv @ we, pinv @ Se, Vt[rank:].T
        Hy = N.T @ H @ N
        Hy = 0.5 * (Hy + Hy.T)
        fy = N.T @ (H @ z0 + f)
        Fy = N.T @ (H @ Zt + F)
        w, S = w - G @ z0, S - G @ Zt
        G = G @ N
    red = _mpqp(Hy, fy, Fy, G, w, S, At, bt)
    return _Scaled(
        red,
        rest.astype(np.int64),
        tuple(int(j) for j in imp),
        z0,
        Zt,
        N,
        centre,
        scale,
        cost_scale,
    )


def _lift(
    sc: _Scaled,
    A: FloatArray,
    b: FloatArray,
    Fy: FloatArray,
    gy: FloatArray,
    active: tuple[int, ...],
    center: FloatArray,
    radius: float,
    max_radius: float,
) -> CriticalRegion:
    """A region of the scaled, reduced problem as a region of the problem as given."""
    Fz = sc.Zt + sc.N @ Fy
    gz = sc.z0 + sc.N @ gy
    act = tuple(sorted({*(int(sc.kept[j]) for j in active), *sc.implicit}))
    if not sc.identity_theta:
        A = A / sc.scale[None, :]
        b = b + A @ sc.centre
        n = np.linalg.norm(A, axis=1)
        A, b = A / n[:, None], b / n
        Fz = Fz / sc.scale[None, :]
        gz = gz - Fz @ sc.centre
        center, radius = chebyshev_ball(A, b, max_radius)
    return CriticalRegion(A=A, b=b, F=Fz, g=gz, active=act, center=center, radius=float(radius))


def _fixed_region(sc: _Scaled, o: MPQPOptions) -> list[_Region]:
    """The one region when the equalities fix every decision (no ``y`` left)."""
    p = sc.problem
    A = np.vstack([-p.S, p.A_theta]).reshape(-1, p.n_theta)
    b = np.concatenate([p.w, p.b_theta])
    n = np.linalg.norm(A, axis=1)
    zero = n <= o.zero_row_tol
    if np.any(b[zero] < -o.zero_row_tol):
        raise InputError("problem", "the equalities fix z, and z violates a row everywhere")
    A, b = A[~zero] / n[~zero, None], b[~zero] / n[~zero]
    center, radius = chebyshev_ball(A, b, o.max_radius)
    if not radius >= o.min_radius:
        raise InputError("problem", "the equalities fix z, and no full-dimensional θ set is left")
    if A.shape[0]:
        keep = np.flatnonzero(np.asarray(daqp.minrep(A, b)) == 0)
        A, b = A[keep], b[keep]
    nt = p.n_theta
    return [_Region((), A, b, (), np.zeros((0, nt)), np.zeros(0), center, radius)]

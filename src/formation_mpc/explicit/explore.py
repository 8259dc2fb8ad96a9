"""The exploration of the active-set graph by facet crossing (:func:`.mpqp.solve_mpqp`, the
algorithm in :mod:`.mpqp`'s docstring): regions, their facets and neighbours."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import daqp
import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph
from numpy.typing import NDArray

from formation_mpc.explicit.problem import (
    _INF,
    _STEP_FACTORS,
    MPQP,
    MPQPOptions,
    RegionLimitError,
)
from formation_mpc.explicit.qp import (
    _joint,
    _lp,
    chebyshev_ball,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class _Region:
    """A region in the scaled, pruned problem, with the source of every facet row."""

    active: tuple[int, ...]
    A: FloatArray
    b: FloatArray
    labels: tuple[tuple[int, ...], ...]  # per row: codes j (λ_j), nc + j (slack_j), 2nc + p (Θ)
    F: FloatArray
    g: FloatArray
    center: FloatArray
    radius: float


def _same_polytope(A1: FloatArray, b1: FloatArray, A2: FloatArray, b2: FloatArray) -> bool:
    """Equal irredundant unit-row representations (rows in any order), to 1e-8."""
    if A1.shape != A2.shape:
        return False
    M1 = np.column_stack([A1, b1])
    M2 = np.column_stack([A2, b2])
    d = np.abs(M1[:, None, :] - M2[None, :, :]).max(axis=2)
    return bool(np.all(d.min(axis=1) <= 1e-8) and np.all(d.min(axis=0) <= 1e-8))


class _Explorer:
    """State of one exploration (private; the public entry is :func:`solve_mpqp`)."""

    def __init__(self, p: MPQP, options: MPQPOptions) -> None:
        self.p = p
        self.o = options
        self.nc = p.n_constraints
        self.nt = p.n_theta
        self.deg_code = 2 * self.nc + p.A_theta.shape[0]  # label of a tight-set row
        self.stats: dict[str, int | float] = {
            "n_qp": 0,
            "n_lp": 0,
            "n_minrep": 0,
            "n_candidates": 0,
            "n_facets": 0,
            "n_degenerate_steps": 0,
            "n_licq_fail": 0,
            "n_lowdim": 0,
            "n_unresolved": 0,
            "n_aliases": 0,
            "n_degenerate_sets": 0,
            "n_degenerate_unmerged": 0,
        }
        cf = scipy.linalg.cho_factor(p.H, lower=True)
        self.Hif = scipy.linalg.cho_solve(cf, p.f)
        self.HiF = scipy.linalg.cho_solve(cf, p.F)
        self.HiGt = scipy.linalg.cho_solve(cf, p.G.T).reshape(p.n_z, self.nc)
        self.K = p.G @ self.HiGt
        # slack of the unconstrained optimum, s(θ) = s[:, 0] + s[:, 1:] θ
        self.s = np.column_stack([p.w + p.G @ self.Hif, p.S + p.G @ self.HiF]).reshape(
            self.nc, 1 + self.nt
        )
        self.model: daqp.Model | None = None
        self.unresolved: list[tuple[tuple[int, ...], tuple[int, ...], FloatArray, float]] = []
        if self.nc:
            self.model = daqp.Model()
            # daqp keeps views of these buffers: own writable copies
            self._qp_data = (np.array(p.H), np.array(p.f), np.array(p.G), np.array(p.w))
            H, f, G, w = self._qp_data
            self.model.setup(H, f, G, w, np.full(self.nc, -_INF))
            self.model.settings = {"primal_tol": options.qp_primal_tol}

    # -- sub-problems ----------------------------------------------------------------------
    def qp_active(self, theta: FloatArray) -> tuple[int, ...] | None:
        """Optimal active set at ``θ`` (daqp, model updated in place); ``None`` if infeasible."""
        self.stats["n_qp"] += 1
        if self.model is None:
            return ()
        p = self.p
        self.model.update(f=p.f + p.F @ theta, bupper=p.w + p.S @ theta)
        _, _, flag, info = self.model.solve()
        if int(flag) not in (1, 2):
            return None
        return tuple(int(i) for i in np.flatnonzero(np.asarray(info["lam"]) > 0.0))

    def cheb(self, A: FloatArray, b: FloatArray) -> tuple[FloatArray, float]:
        """Chebyshev ball of unit-norm rows."""
        self.stats["n_lp"] += 1
        n = self.nt
        M = np.empty((A.shape[0] + 1, n + 1))
        M[:-1, :n] = A
        M[:-1, n] = 1.0
        M[-1, :n] = 0.0
        M[-1, n] = 1.0
        c = np.zeros(n + 1)
        c[n] = -1.0
        x, flag = _lp(c, M, np.append(b, self.o.max_radius))
        if flag != 1:
            return x[:n], -np.inf
        return x[:n], float(x[n])

    def facet_ball(self, R: _Region, i: int) -> tuple[FloatArray, float]:
        """Chebyshev ball of facet ``i`` of ``R`` inside its hyperplane."""
        self.stats["n_lp"] += 1
        n = self.nt
        A, b = R.A, R.b
        ai = A[i]
        proj = A - np.outer(A @ ai, ai)
        M = np.empty((A.shape[0] + 1, n + 1))
        M[:-1, :n] = A
        M[:-1, n] = np.linalg.norm(proj, axis=1)
        M[i, n] = 0.0
        M[-1, :n] = 0.0
        M[-1, n] = 1.0
        upper = np.append(b, self.o.max_radius)
        lower = np.full(upper.shape[0], -_INF)
        lower[i] = b[i]
        sense = np.zeros(upper.shape[0], dtype=np.int32)
        sense[i] = 5
        c = np.zeros(n + 1)
        c[n] = -1.0
        x, _, flag, _ = daqp.solve(None, c, M, upper, lower, sense)
        if int(flag) != 1:
            return np.asarray(x[:n]), -np.inf
        return np.asarray(x[:n], dtype=float), float(x[n])

    # -- regions ---------------------------------------------------------------------------
    def region(self, active: tuple[int, ...]) -> _Region | str:
        """The critical region of an active set, or the reason it is none."""
        self.stats["n_candidates"] += 1
        p, nc, nt, o = self.p, self.nc, self.nt, self.o
        act = np.array(active, dtype=np.int64)
        mask = np.ones(nc, dtype=bool)
        mask[act] = False
        inact = np.flatnonzero(mask)
        blocks_A: list[FloatArray] = []
        blocks_b: list[FloatArray] = []
        codes: list[IntArray] = []
        if act.size:
            KAA = self.K[act][:, act]
            try:
                L = np.linalg.cholesky(KAA)
            except np.linalg.LinAlgError:
                self.stats["n_licq_fail"] += 1
                return "licq"
            if float(np.min(np.diag(L))) ** 2 < o.dependence_tol:
                self.stats["n_licq_fail"] += 1
                return "licq"
            T = np.linalg.solve(KAA, self.s[act])  # λ = −(T0 + T1 θ)
            blocks_A.append(T[:, 1:])
            blocks_b.append(-T[:, 0])
            codes.append(act)
            sl = self.s[inact] - self.K[inact][:, act] @ T
            Fz = -self.HiF + self.HiGt[:, act] @ T[:, 1:]
            gz = -self.Hif + self.HiGt[:, act] @ T[:, 0]
        else:
            T = np.zeros((0, 1 + nt))
            sl = self.s[inact]
            Fz, gz = -self.HiF, -self.Hif
        # rows tight on the whole region without being in the basis (primal degeneracy): the
        # region is that of the tight set, where any λ ≥ 0 of the tight rows may hold (below)
        always_tight = np.abs(sl).max(axis=1, initial=0.0) <= o.tight_tol
        if np.any(always_tight):
            self.stats["n_degenerate_sets"] += 1
            tight_rows = self._tight_rows(act, inact[always_tight], T)
            if tight_rows is None:  # too large to eliminate: keep the basis region (may overlap)
                self.stats["n_degenerate_unmerged"] += 1
            else:
                blocks_A, blocks_b, codes = tight_rows
                active = tuple(sorted((*active, *(int(j) for j in inact[always_tight]))))
            sl, inact = sl[~always_tight], inact[~always_tight]
        blocks_A.append(-sl[:, 1:])
        blocks_b.append(sl[:, 0])
        codes.append(inact + nc)
        blocks_A.append(p.A_theta)
        blocks_b.append(p.b_theta)
        codes.append(np.arange(p.A_theta.shape[0], dtype=np.int64) + 2 * nc)
        A = np.vstack(blocks_A).reshape(-1, nt)
        b = np.concatenate(blocks_b)
        code = np.concatenate(codes)
        norms = np.linalg.norm(A, axis=1)
        zero = norms <= o.zero_row_tol
        if np.any(b[zero] < -o.zero_row_tol):
            self.stats["n_lowdim"] += 1
            return "empty"
        nzr = ~zero
        A, b, code, norms = A[nzr], b[nzr], code[nzr], norms[nzr]
        A = A / norms[:, None]
        b = b / norms
        if A.shape[0] == 0:  # no constraint at all: the whole parameter space
            return _Region(active, A, b, (), Fz, gz, np.zeros(nt), np.inf)
        center, radius = self.cheb(A, b)
        if not radius >= o.min_radius:
            self.stats["n_lowdim"] += 1
            return "lowdim"
        self.stats["n_minrep"] += 1
        keep = np.flatnonzero(np.asarray(daqp.minrep(A, b)) == 0)
        A, b, code = A[keep], b[keep], code[keep]
        # merge duplicate rows (one facet defined by several constraints)
        labels: list[tuple[int, ...]] = []
        rows: list[int] = []
        if A.shape[0] > 1:
            same = (A @ A.T >= 1.0 - o.duplicate_tol) & (
                np.abs(b[:, None] - b[None, :]) <= o.duplicate_tol
            )
        else:
            same = np.ones((A.shape[0], A.shape[0]), dtype=bool)
        taken = np.zeros(A.shape[0], dtype=bool)
        for i in range(A.shape[0]):
            if taken[i]:
                continue
            group = np.flatnonzero(same[i] & ~taken)
            taken[group] = True
            rows.append(i)
            labels.append(tuple(int(c) for c in code[group]))
        return _Region(active, A[rows], b[rows], tuple(labels), Fz, gz, center, radius)

    def _tight_rows(
        self, act: IntArray, extra: IntArray, T: FloatArray
    ) -> tuple[list[FloatArray], list[FloatArray], list[IntArray]] | None:
        """Rows of ``{θ : ∃ λ_𝒯 ≥ 0 : Gᵀ_𝒯 λ_𝒯 = −(Hz + f + Fθ)}`` for the tight set 𝒯.

        The basis gives the particular solution ``λ = (−T(θ), 0)``; adding the null space of
        ``Gᵀ_𝒯`` (``λ + Nμ ≥ 0``) and eliminating ``μ`` by Fourier–Motzkin gives rows in θ.
        """
        nt = self.nt
        rows_t = np.concatenate([act, extra])
        lam = np.vstack([-T, np.zeros((extra.size, 1 + nt))])  # λ(θ) = lam[:, 0] + lam[:, 1:] θ
        _, sv, Vt = np.linalg.svd(self.p.G[rows_t].T)
        rank = int(np.sum(sv > 1e-9 * max(1.0, float(sv.max(initial=0.0)))))
        Nmat = Vt[rank:].T  # (|𝒯|, q)
        C = lam
        while Nmat.shape[1]:
            n = Nmat[:, 0]
            pos = np.flatnonzero(n > 1e-12)
            neg = np.flatnonzero(n < -1e-12)
            zer = np.flatnonzero(np.abs(n) <= 1e-12)
            rest = Nmat[:, 1:]
            if zer.size + pos.size * neg.size > self.o.max_elimination_rows:
                return None
            newC = [C[zer]]
            newN = [rest[zer]]
            if pos.size and neg.size:
                wi = 1.0 / n[pos]
                wj = 1.0 / -n[neg]
                newC.append((C[pos] * wi[:, None])[:, None, :] + (C[neg] * wj[:, None])[None, :, :])
                newN.append(
                    (rest[pos] * wi[:, None])[:, None, :] + (rest[neg] * wj[:, None])[None, :, :]
                )
            C = np.vstack([c.reshape(-1, 1 + nt) for c in newC])
            q = rest.shape[1]
            Nmat = np.vstack([m.reshape(-1, q) for m in newN]) if q else np.zeros((C.shape[0], 0))
            # scale rows, drop duplicates
            M = np.column_stack([C, Nmat])
            M = M / np.maximum(np.abs(M).max(axis=1, keepdims=True), 1e-300)
            M = np.unique(np.round(M, 12) + 0.0, axis=0)
            C, Nmat = M[:, : 1 + nt], M[:, 1 + nt :]
        # C[:, 0] + C[:, 1:] θ ≥ 0  ⇔  −C[:, 1:] θ ≤ C[:, 0]
        code = np.full(C.shape[0], self.deg_code, dtype=np.int64)
        return [-C[:, 1:]], [C[:, 0]], [code]

    # -- exploration -----------------------------------------------------------------------
    def neighbour_candidate(self, active: tuple[int, ...], label: tuple[int, ...]) -> tuple | None:
        """Combinatorial neighbour across a facet defined by one row, else ``None``."""
        nc = self.nc
        if len(label) != 1 or label[0] >= 2 * nc:
            return None  # several rows, a row of Θ or of a degenerate tight set
        code = label[0]
        if code < nc:
            return tuple(j for j in active if j != code)
        return tuple(sorted((*active, code - nc)))

    def run(self, progress: Callable[[int], None] | None) -> list[_Region]:
        o, p = self.o, self.p
        found: dict[tuple[int, ...], int] = {}
        failed: set[tuple[int, ...]] = set()
        by_law: dict[bytes, list[int]] = {}  # rounded (F, g) -> regions with that law
        regions: list[_Region] = []
        queue: deque[int] = deque()

        hit = [-1]  # the region the last successful try_active found θ in
        crossings: list[tuple[FloatArray, float]] = []  # (halfway point, distance) of facets
        # whose neighbour does not reach back to them

        def add(R: _Region) -> None:
            found[R.active] = len(regions)
            regions.append(R)
            queue.append(len(regions) - 1)
            if len(regions) > o.max_regions:
                raise RegionLimitError(
                    f"the exploration found more than max_regions = {o.max_regions} regions"
                )
            if progress is not None:
                progress(len(regions))

        def holds(k: int, theta: FloatArray | None) -> bool:
            R = regions[k]
            ok = theta is None or bool(np.all(R.A @ theta <= R.b + 1e-12))
            if ok:
                hit[0] = k
            return ok

        def try_active(act: tuple[int, ...], theta: FloatArray | None) -> bool:
            """Add the region of ``act`` if new and full-dimensional; True if it holds θ."""
            if act in found:
                return holds(found[act], theta)
            if act in failed:
                return False
            res = self.region(act)
            if isinstance(res, str):
                failed.add(act)
                return False
            if res.active != act and res.active in found:  # a basis of a known tight set
                k = found[res.active]
                found[act] = k
                self.stats["n_aliases"] += 1
                return holds(k, theta)
            # primal degeneracy: another basis of the same tight set may give the same region
            law = np.column_stack([res.F, res.g])
            key = (np.round(law, 6) + 0.0).tobytes()  # + 0.0: no −0.0
            for k in by_law.get(key, ()):
                old = regions[k]
                same_law = np.abs(np.column_stack([old.F, old.g]) - law).max() <= 1e-9
                if same_law and _same_polytope(old.A, old.b, res.A, res.b):
                    found[act] = k  # an alias of region k
                    self.stats["n_aliases"] += 1
                    return holds(k, theta)
            by_law.setdefault(key, []).append(len(regions))
            found[act] = len(regions)
            add(res)
            return holds(len(regions) - 1, theta)

        # start: the QP at the Chebyshev centre of the joint feasible set
        JA, Jb = _joint(p)
        jn = np.linalg.norm(JA, axis=1)
        ok = jn > 0
        xc, rc = chebyshev_ball(JA[ok], Jb[ok], o.max_radius)
        self.stats["n_lp"] += 1
        if not np.isfinite(rc) or rc < 0:
            return regions
        theta0 = xc[p.n_z :]
        rng = np.random.default_rng(0)
        for attempt in range(50):
            t = theta0 if attempt == 0 else theta0 + rng.normal(size=self.nt) * rc * 0.1
            act = self.qp_active(t)
            if act is not None and try_active(act, t):
                break
        while queue:
            R = regions[queue.popleft()]
            for i, label in enumerate(R.labels):
                if all(2 * self.nc <= c < self.deg_code for c in label):
                    continue  # a facet of Θ
                cand = self.neighbour_candidate(R.active, label)
                if cand is not None and cand in found:
                    continue
                self.stats["n_facets"] += 1
                fc, fr = self.facet_ball(R, i)
                if not fr >= o.min_radius:
                    continue  # weakly redundant row: no facet
                resolved = outside = False
                for k, factor in enumerate(_STEP_FACTORS[: 1 + o.max_retries]):
                    if outside and factor > 1.0:
                        continue  # beyond Θ / the feasible set: only shorter steps can help
                    ts = fc + (o.facet_step * factor) * R.A[i]
                    if p.A_theta.shape[0] and np.any(p.A_theta @ ts > p.b_theta + 1e-12):
                        outside = True  # beyond Θ
                        continue
                    if k == 0 and cand is not None and try_active(cand, ts):
                        resolved = True
                        break
                    self.stats["n_degenerate_steps"] += 1
                    act = self.qp_active(ts)
                    if act is None:
                        outside = True  # beyond the feasible set
                        continue
                    if try_active(act, ts):
                        resolved = True
                        break
                if not (resolved or outside):
                    self.stats["n_unresolved"] += 1
                    self.unresolved.append((R.active, label, fc, fr))
                elif resolved:
                    reach = float(np.max(regions[hit[0]].A @ fc - regions[hit[0]].b))
                    if reach > 1e-9:  # the region beyond does not reach back to the facet
                        mid = fc + 0.5 * min(reach, o.facet_step) * R.A[i]
                        crossings.append((mid, reach))
        self._count_gaps(regions, crossings)
        return regions

    def _count_gaps(
        self, regions: list[_Region], crossings: list[tuple[FloatArray, float]]
    ) -> None:
        """Points just beyond a facet that no region holds: a thin region was skipped there.

        Beyond a facet the explorer steps ``facet_step`` into the neighbour; where the region it
        lands in does not reach back to the facet's centre, the point halfway between is checked
        against every region. Held by none, the partition has a gap there (``n_gaps``;
        ``max_gap``: the widest one's width in scaled parameter units).
        """
        widths = []
        for mid, reach in crossings:
            if all(float(np.max(R.A @ mid - R.b, initial=-np.inf)) > 1e-12 for R in regions):
                widths.append(reach)
        self.stats["n_gaps"] = len(widths)
        self.stats["max_gap"] = max(widths, default=0.0)

"""The entry points of the compiled core (:mod:`.kernels`): one enumeration per solve.

* :func:`enumerate_nominal` — the nominal problem (25)-(30), in the numpy reference's order and
  with its tie rule (:meth:`.mpc.TrajectoryMPC._solve_numpy`), hence the same optimum;
* :func:`enumerate_robust` — min-max (or min-mean) over corner sequences of the costs of a set
  of member states, ``X`` required for every member: branch and bound from the nominal
  sequence, the exhaustive search's answer;
* :func:`warm_up` — compiles both (or loads them from numba's on-disk cache); its seconds.
"""

# mypy: disable-error-code="no-untyped-def"
from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

from formation_mpc.trajectory.kernels import (
    _both_tails,
    _hold,
    _in_target,
    _near_pairs,
    _samples,
    _seg_ok_pairs,
)

_SIGNS = np.array([[1.0, -1.0, 1.0, -1.0, 0.0], [1.0, -1.0, -1.0, 1.0, 0.0]])


@njit(cache=True)
def _to_go(x, y, th, t_rem, speed, ball, kappa):
    """A lower bound of the cost (25) still to come from ``(x, y, θ)`` (not in Θ) in ``t_rem``.

    Every corner and every leg of the tail moves ``|p|`` or ``|θ|`` (one of them) at most at
    ``speed = 2α``, and the running cost stops no earlier than at the ball (radius ``ball``
    ≥ the entry stop's and Θ's test radius), so ``L ≥ (|p| − speed·t)²`` and
    ``L ≥ (|p| + |θ| − speed·t)²/2`` until then; a state that cannot reach the ball within
    ``t_rem`` also pays ``κ·W ≥ κ·|p_end|³/3`` (32). Scaled by ``1 − 1e-6`` against rounding.
    """
    r = math.hypot(x, y)
    n = r + abs(th)
    best = 0.0
    if r > ball:
        tau = min(t_rem, (r - ball) / speed)
        e = r - speed * tau
        best = (r**3 - e**3) / (3.0 * speed)
        if tau == t_rem and e > ball:
            best += kappa * e**3 / 3.0
    lim = math.sqrt(2.0) * ball
    if n > lim:
        tau = min(t_rem, (n - lim) / speed)
        e = n - speed * tau
        best = max(best, (n**3 - e**3) / (6.0 * speed))
    return best * (1.0 - 1e-6)


@njit(cache=True)
def enumerate_nominal(
    x0, nc, n_p, delta, alpha, radius, ratio, kappa, two, offs, cen, r2, bh, bb, prune, warm_code,
    keep2,
):  # fmt: skip
    """The nominal enumeration of (25)-(30) in the numpy reference's order (module docstring).

    ``keep2``: the squared ``keep_radius`` ball of ``X`` (``inf``: none), pruned with ``X``.

    Returns (status, best total cost, feasible, codes ``(Nc,)``, goal-frame path
    ``(3, Nc+1)``, tail samples ``(3, Np-Nc)``); status 0 ok, 1 no prefix survived the pruning,
    2 a non-finite cost.
    """
    active = cen.shape[1] > 0 or bb.size > 0
    size = 1
    cap = 1
    for _ in range(nc):
        size *= 4
        cap += size
    xs, ys, ts = np.empty(cap), np.empty(cap), np.empty(cap)
    cs = np.empty(cap)
    fz = np.zeros(cap, dtype=np.bool_)
    par = np.empty(cap, dtype=np.int64)
    code = np.empty(cap, dtype=np.int64)
    seq = np.empty(cap, dtype=np.int64)
    xs[0], ys[0], ts[0], cs[0], seq[0], par[0], code[0] = x0[0], x0[1], x0[2], 0.0, 0, -1, 4
    fz[0] = _in_target(x0[0], x0[1], x0[2], radius)
    # the prefix stays within 2α·Nc·δ of the start: only the obstacles it can reach are tested
    pk, pm, n_pairs = _near_pairs(x0[0], x0[1], 2.0 * alpha * nc * delta, offs, cen, r2)
    lo, hi = 0, 1
    for _ in range(nc):
        n = hi
        for pass_frozen in (False, True):
            for p in range(lo, hi):
                if fz[p] != pass_frozen:
                    continue
                c_lo, c_hi = (4, 5) if pass_frozen else (0, 4)
                for cid in range(c_lo, c_hi):
                    u1, u2 = alpha * _SIGNS[0, cid], alpha * _SIGNS[1, cid]
                    xn, yn, tn, dc, _m, ent = _hold(
                        xs[p], ys[p], ts[p], u1, u2, delta, radius, fz[p]
                    )
                    if prune and xn * xn + yn * yn + tn * tn > keep2:
                        continue
                    if (
                        prune
                        and active
                        and not _seg_ok_pairs(
                            xs[p], ys[p], xn, yn, offs, cen, r2, bh, bb, pk, pm, n_pairs
                        )
                    ):
                        continue
                    xs[n], ys[n], ts[n], cs[n] = xn, yn, tn, cs[p] + dc
                    fz[n] = fz[p] or ent
                    par[n], code[n], seq[n] = p, cid, seq[p] * 5 + cid
                    n += 1
        lo, hi = hi, n
    codes = np.full(nc, 4, dtype=np.int64)
    path = np.zeros((3, nc + 1))
    tail = np.zeros((3, n_p - nc))
    if hi == lo:
        return 1, 0.0, False, codes, path, tail
    out = np.empty(13)
    tmp = np.empty(13)
    best, best_score, best_total, best_ok = -1, math.inf, 0.0, False
    hit, hit_score, hit_total, hit_ok = -1, 0.0, 0.0, False
    duration = (n_p - nc) * delta
    speed, ball = 2.0 * alpha, radius * (1.0 + 1e-6)
    for leaf in range(lo, hi):
        # a leaf whose running cost plus a lower bound of its tail (_to_go) already exceeds the
        # best score cannot be the first minimum (the margin covers rounding); the warm leaf is
        # always scored
        margin = 1e-9 * (1.0 + abs(best_score))
        if best >= 0 and seq[leaf] != warm_code:
            lower = cs[leaf]
            if not fz[leaf]:
                lower += _to_go(xs[leaf], ys[leaf], ts[leaf], duration, speed, ball, kappa)
            if lower > best_score + margin:
                continue
        tot, ok, _w = _both_tails(
            xs[leaf],
            ys[leaf],
            ts[leaf],
            fz[leaf],
            duration,
            alpha,
            radius,
            ratio,
            kappa,
            two,
            offs,
            cen,
            r2,
            bh,
            bb,
            active,
            out,
            tmp,
        )
        total = cs[leaf] + tot
        score = total if ok and prune else total + 1e6  # unpruned: X already violated
        if not math.isfinite(score):
            return 2, 0.0, False, codes, path, tail
        if best < 0 or score < best_score:
            best, best_score, best_total, best_ok = leaf, score, total, ok
        if hit < 0 and seq[leaf] == warm_code:
            hit, hit_score, hit_total, hit_ok = leaf, score, total, ok
    if hit >= 0 and hit_score <= best_score + 1e-9 * (1.0 + abs(best_score)):
        best, best_total, best_ok = hit, hit_total, hit_ok
    node = best
    for level in range(nc, 0, -1):
        path[0, level], path[1, level], path[2, level] = xs[node], ys[node], ts[node]
        codes[level - 1] = code[node]
        node = par[node]
    path[0, 0], path[1, 0], path[2, 0] = xs[0], ys[0], ts[0]
    _t, _ok, way = _both_tails(
        xs[best],
        ys[best],
        ts[best],
        fz[best],
        duration,
        alpha,
        radius,
        ratio,
        kappa,
        two,
        offs,
        cen,
        r2,
        bh,
        bb,
        active,
        out,
        tmp,
    )
    _samples(xs[best], ys[best], ts[best], fz[best], out, way, alpha, delta, n_p - nc, tail)
    return 0, best_total, best_ok, codes, path, tail


def warm_up() -> float:
    """Compile (or load from the cache) the kernels; the seconds it took."""
    t0 = time.perf_counter()
    e = np.zeros((2, 0))
    offs = np.zeros((2, 1))
    args = (np.pi / 24, 0.7, 0.1, 0.34, 1.0, True, offs, e, np.zeros(0), np.zeros((0, 2)))
    enumerate_nominal(np.array([1.0, 0.5, 0.2]), 2, 4, *args, np.zeros(0), True, -1, math.inf)
    enumerate_robust(np.array([[1.0], [0.5], [0.2]]), 2, 4, *args, np.zeros(0), True, -1)
    return time.perf_counter() - t0


@njit(cache=True)
def _robust_step(d, cid, xs, ys, ts, cs, fz, alpha, delta, radius, active, geo, pks, pms, n_pairs):
    """Every member holds corner ``cid`` from depth ``d`` into ``d + 1``; False if one leaves X."""
    offs, cen, r2, bh, bb = geo
    u1, u2 = alpha * _SIGNS[0, cid], alpha * _SIGNS[1, cid]
    for k in range(xs.shape[1]):
        x, y = xs[d, k], ys[d, k]
        xn, yn, tn, dc, _m, ent = _hold(x, y, ts[d, k], u1, u2, delta, radius, fz[d, k])
        if active and not _seg_ok_pairs(
            x, y, xn, yn, offs, cen, r2, bh, bb, pks[k], pms[k], n_pairs[k]
        ):
            return False
        xs[d + 1, k], ys[d + 1, k], ts[d + 1, k], cs[d + 1, k] = xn, yn, tn, cs[d, k] + dc
        fz[d + 1, k] = fz[d, k] or ent
    return True


@njit(cache=True)
def _robust_lower(xs, ys, ts, cs, fz, d, use_max, t_rem, speed, ball, kappa):
    """Lower bound of the objective of every sequence through the depth-``d`` prefix."""
    k_n = cs.shape[1]
    lower = 0.0
    for k in range(k_n):
        v = cs[d, k]
        if not fz[d, k]:
            v += _to_go(xs[d, k], ys[d, k], ts[d, k], t_rem, speed, ball, kappa)
        lower = max(lower, v) if use_max else lower + v / k_n
    return lower


@njit(cache=True)
def _robust_leaf(xs, ys, ts, cs, fz, nc, limit, bound, use_max, tails, geo, out, tmp):
    """(evaluated, objective, member 0's cost, its feasibility) of the depth-``nc`` leaf.

    With ``bound`` the max objective stops (not evaluated) once a member exceeds ``limit``.
    """
    duration, alpha, radius, ratio, kappa, two, active = tails
    offs, cen, r2, bh, bb = geo
    k_n = xs.shape[1]
    worst, mean, c0, ok0 = -math.inf, 0.0, 0.0, False
    for k in range(k_n):
        tot, ok, _w = _both_tails(
            xs[nc, k], ys[nc, k], ts[nc, k], fz[nc, k], duration, alpha, radius, ratio, kappa,
            two, offs, cen, r2, bh, bb, active, out, tmp,
        )  # fmt: skip
        j = cs[nc, k] + tot
        if k == 0:
            c0, ok0 = j, ok
        if not ok:
            j += 1e6
        worst = max(worst, j)
        mean += j / k_n
        if bound and use_max and worst > limit:
            return False, 0.0, 0.0, False
    return True, (worst if use_max else mean), c0, ok0


@njit(cache=True)
def _all_frozen(fz, d):
    out = True
    for k in range(fz.shape[1]):
        out = out and fz[d, k]
    return out


@njit(cache=True)
def enumerate_robust(
    x0s, nc, n_p, delta, alpha, radius, ratio, kappa, two, offs, cen, r2, bh, bb, use_max,
    nominal_code,
):  # fmt: skip
    """Min-max (or min-mean) over corner sequences of the members' costs (25), ``X`` for all.

    Every member ``x0s[:, k]`` holds the same corner sequence (the broadcast corner) with its
    own entry stop; a member that violates ``X`` on an interval prunes the sequence, a violated
    terminal condition costs :data:`~.prediction.PENALTY`. Member 0 is the measured state.
    The sequences are those of a tree whose prefixes branch into corners 0-3, or 4 once every
    member is in Θ; the answer is the first minimum in their lexicographic order (base-5 codes).

    Branch and bound, depth first: ``nominal_code``'s sequence is scored first, the incumbent;
    a prefix is dropped when a lower bound of every sequence through it (its running costs plus
    :func:`_to_go` per member, max or mean) exceeds the incumbent by more than 1e-9 relative, so
    no sequence at or below the incumbent is ever dropped and the answer is the exhaustive one.
    Returns (status, objective of the best sequence, objective of ``nominal_code`` (NaN if
    not a sequence of the tree), member 0's cost and feasibility, codes, member 0's path and
    tail samples); status 0 ok, 1 no sequence keeps every member in ``X``, 2 a non-finite cost.
    """
    active = cen.shape[1] > 0 or bb.size > 0
    geo = (offs, cen, r2, bh, bb)
    k_n = x0s.shape[1]
    xs, ys, ts = np.empty((nc + 1, k_n)), np.empty((nc + 1, k_n)), np.empty((nc + 1, k_n))
    cs = np.zeros((nc + 1, k_n))
    fz = np.zeros((nc + 1, k_n), dtype=np.bool_)
    n_all = offs.shape[1] * cen.shape[1]
    pks = np.empty((k_n, n_all), dtype=np.int64)
    pms = np.empty((k_n, n_all), dtype=np.int64)
    n_pairs = np.empty(k_n, dtype=np.int64)
    reach = 2.0 * alpha * nc * delta  # each member's prefix stays within it of its start
    for k in range(k_n):
        xs[0, k], ys[0, k], ts[0, k] = x0s[0, k], x0s[1, k], x0s[2, k]
        fz[0, k] = _in_target(x0s[0, k], x0s[1, k], x0s[2, k], radius)
        pk, pm, n_pairs[k] = _near_pairs(x0s[0, k], x0s[1, k], reach, offs, cen, r2)
        pks[k], pms[k] = pk, pm
    codes = np.full(nc, 4, dtype=np.int64)
    path = np.zeros((3, nc + 1))
    tail = np.zeros((3, n_p - nc))
    out = np.empty(13)
    tmp = np.empty(13)
    duration = (n_p - nc) * delta
    tails = (duration, alpha, radius, ratio, kappa, two, active)
    speed, ball = 2.0 * alpha, radius * (1.0 + 1e-6)
    best, best_obj, nominal_obj, best_c0, best_ok0, best_fz0 = (
        -1,
        math.inf,
        math.nan,
        0.0,
        False,
        False,
    )
    cur = np.full(nc, 4, dtype=np.int64)
    there = nominal_code >= 0  # the incumbent: the nominal sequence, if it is one of the tree
    c = nominal_code
    for i in range(nc - 1, -1, -1):
        cur[i] = c % 5
        c //= 5
    for d in range(nc):
        if there and (
            (cur[d] == 4) != _all_frozen(fz, d)
            or not _robust_step(d, cur[d], xs, ys, ts, cs, fz, alpha, delta, radius, active, geo,
                                pks, pms, n_pairs)
        ):  # fmt: skip
            there = False
    if there:
        _e, obj, c0, ok0 = _robust_leaf(
            xs, ys, ts, cs, fz, nc, 0.0, False, use_max, tails, geo, out, tmp
        )
        if not math.isfinite(obj):
            return 2, 0.0, math.nan, 0.0, False, codes, path, tail
        best, best_obj, nominal_obj, best_c0, best_ok0 = nominal_code, obj, obj, c0, ok0
        best_fz0 = fz[nc, 0]
        codes[:] = cur
        for i in range(nc + 1):
            path[0, i], path[1, i], path[2, i] = xs[i, 0], ys[i, 0], ts[i, 0]
    nxt = np.empty(nc, dtype=np.int64)  # next corner to try at each depth, and its end
    top = np.empty(nc, dtype=np.int64)
    seq = np.zeros(nc + 1, dtype=np.int64)
    d = 0
    nxt[0], top[0] = (4, 5) if _all_frozen(fz, 0) else (0, 4)
    while d >= 0:
        if nxt[d] >= top[d]:
            d -= 1
            continue
        cid = nxt[d]
        nxt[d] += 1
        if not _robust_step(
            d, cid, xs, ys, ts, cs, fz, alpha, delta, radius, active, geo, pks, pms, n_pairs
        ):
            continue
        cur[d] = cid
        s = seq[d] * 5 + cid
        seq[d + 1] = s
        limit = best_obj + 1e-9 * (1.0 + abs(best_obj))
        t_rem = (n_p - d - 1) * delta
        if best >= 0 and _robust_lower(xs, ys, ts, cs, fz, d + 1, use_max, t_rem, speed, ball,
                                       kappa) > limit:  # fmt: skip
            continue
        if d + 1 < nc:
            d += 1
            nxt[d], top[d] = (4, 5) if _all_frozen(fz, d) else (0, 4)
            continue
        if s == nominal_code:  # scored first
            continue
        ev, obj, c0, ok0 = _robust_leaf(
            xs, ys, ts, cs, fz, nc, limit, best >= 0, use_max, tails, geo, out, tmp
        )
        if not ev:
            continue
        if not math.isfinite(obj):
            return 2, 0.0, math.nan, 0.0, False, codes, path, tail
        if best < 0 or obj < best_obj or (obj == best_obj and s < best):
            best, best_obj, best_c0, best_ok0, best_fz0 = s, obj, c0, ok0, fz[nc, 0]
            codes[:] = cur
            for i in range(nc + 1):
                path[0, i], path[1, i], path[2, i] = xs[i, 0], ys[i, 0], ts[i, 0]
    if best < 0:
        return 1, 0.0, math.nan, 0.0, False, codes, path, tail
    xb, yb, tb = path[0, nc], path[1, nc], path[2, nc]
    _t, _ok, way = _both_tails(
        xb, yb, tb, best_fz0, duration, alpha, radius, ratio, kappa, two, offs, cen, r2, bh, bb,
        active, out, tmp,
    )  # fmt: skip
    _samples(xb, yb, tb, best_fz0, out, way, alpha, delta, n_p - nc, tail)
    return 0, best_obj, nominal_obj, best_c0, best_ok0, codes, path, tail

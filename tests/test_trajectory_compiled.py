"""The compiled core (numba) against the numpy reference and a plain-Python brute force.

The numpy solver (``backend="numpy"``) is the reference: on random states, obstacles,
footprints, boxes and warm starts the compiled solver returns the same corners, cost and
prediction; the whole 648-start grid at the old default (Nc = 4, α = 0.7) is compared corner by
corner at states of the compiled closed loops (every start's first solve, one later step of
every start, every step of 24 starts). The robust min-max enumeration is checked against a
brute force over every corner sequence in plain Python (the reference of the nominal tests).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from formation_mpc.trajectory.enumeration import warm_up
from formation_mpc.trajectory.feedback import apply_held, bang_bang
from formation_mpc.trajectory.mpc import TrajectoryMPC
from formation_mpc.trajectory.parking import run_parking
from formation_mpc.trajectory.settings import CircleObstacle, TrajectorySettings
from test_trajectory_grid import GRID
from test_trajectory_mpc import _py_sequence_cost

# two near the starts; one that only some prefixes can reach (the compiled core tests only the
# obstacles within reach of the start, 2α·Nc·δ)
OBSTACLES = (CircleObstacle(-0.4, 0.9, 0.25), CircleObstacle(1.0, -0.2, 0.3),
             CircleObstacle(3.2, 2.6, 0.4))  # fmt: skip


def _same(a, b) -> None:  # type: ignore[no-untyped-def]
    assert a.corner_index == b.corner_index
    assert a.feasible == b.feasible
    assert a.cost == pytest.approx(b.cost, rel=1e-12, abs=1e-15)
    np.testing.assert_allclose(a.predicted, b.predicted, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.matrices, b.matrices, rtol=0, atol=1e-12)


def test_warm_up_reports_a_time_and_the_kernels_then_run() -> None:
    first = warm_up()
    assert first >= 0.0
    assert warm_up() < 0.1  # compiled once per process: a second call does not compile


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-2.5, 2.5),
    y=st.floats(-2.5, 2.5),
    th=st.floats(-3.6, 3.6),
    nc=st.integers(1, 5),
    alpha=st.sampled_from([0.5, 0.7, 1.0]),
    reverse=st.booleans(),
    obstacles=st.booleans(),
    box=st.booleans(),
    footprint=st.booleans(),
)
def test_compiled_equals_numpy_reference(
    x: float, y: float, th: float, nc: int, alpha: float, reverse: bool, obstacles: bool,
    box: bool, footprint: bool,
) -> None:  # fmt: skip
    common = {
        "n_control": nc,
        "alpha": alpha,
        "reverse_terminal": reverse,
        "obstacles": OBSTACLES if obstacles else (),
        "clearance": 0.05,
        "box": (-2.2, 2.4, -2.6, 2.1) if box else None,
    }
    ref = TrajectoryMPC(TrajectorySettings(backend="numpy", **common))  # type: ignore[arg-type]
    fast = TrajectoryMPC(TrajectorySettings(**common))  # type: ignore[arg-type]
    fp = np.array([[0.0, -0.3], [0.4, 0.0]]) if footprint else None
    goal = (0.3, -0.2, 0.4)
    a = ref.solve((x, y, th), goal, footprint=fp)
    b = fast.solve((x, y, th), goal, footprint=fp)
    _same(a, b)
    nxt = a.predicted[:, 1]  # one step on: the warm start breaks ties the same way
    _same(ref.solve(nxt, goal, footprint=fp, warm_start=a),
          fast.solve(nxt, goal, footprint=fp, warm_start=b))  # fmt: skip


@pytest.mark.slow
def test_whole_grid_same_optimum_corner_by_corner_at_the_old_default() -> None:
    """The compiled closed loop of every grid start, checked against the numpy solver.

    Every one of the 648 starts runs its closed loop on the compiled core (Nc = 4, α = 0.7); the
    numpy reference is solved at states that loop visits, with the warm start the compiled loop
    had there (its previous command): the first solve of every start, one seeded random later
    step of every start, and every step of 24 seeded random starts. Corners must be identical
    and the cost equal to 1e-12 (the numpy closed loops of all 648 starts, ~14k solves, took
    ~2 minutes of CI).
    """
    old = {"alpha": 0.7, "n_control": 4}
    fast = TrajectorySettings(**old)  # type: ignore[arg-type]
    ref = TrajectoryMPC(TrajectorySettings(backend="numpy", **old))  # type: ignore[arg-type]
    rng = np.random.default_rng(2026)
    whole = set(rng.choice(len(GRID), 24, replace=False).tolist())
    compared = first = 0
    for i, start in enumerate(GRID):
        run = run_parking(start, fast, duration=10.0)
        assert run.converged, start
        steps = np.flatnonzero(run.active) if run.active.any() else np.zeros(1, dtype=int)
        later = steps[1:]
        picks = steps if i in whole else [steps[0], *rng.choice(later, min(1, later.size))]
        for k in picks:
            prev = run.commands[k - 1] if k > 0 else None
            got = ref.solve(run.states[:, k], warm_start=prev)
            cmd = run.commands[k]
            assert got.corner_index == cmd.corner_index, (start, int(k))
            assert got.cost == pytest.approx(cmd.cost, rel=1e-12, abs=1e-15), (start, int(k))
            np.testing.assert_allclose(got.predicted, cmd.predicted, rtol=0, atol=1e-12)
            compared += 1
            first += int(k == steps[0])
    assert first == len(GRID)
    assert compared > 2 * len(GRID) + 24 * 10


def _col(xs: np.ndarray, k: int) -> tuple[float, float, float]:
    return (float(xs[0, k]), float(xs[1, k]), float(xs[2, k]))


def _py_objective(
    xs: np.ndarray, seq: tuple[int, ...], st_: TrajectorySettings, obstacles: tuple = ()
) -> float | None:
    """Max (or mean) over members of the Python cost of ``seq``; None if one is infeasible."""
    costs = [_py_sequence_cost(_col(xs, k), seq, st_, obstacles) for k in range(xs.shape[1])]
    if any(c is None for c in costs):
        return None
    return max(costs) if st_.robust_objective == "max" else sum(costs) / len(costs)  # type: ignore


def _py_robust(
    xs: np.ndarray, st_: TrajectorySettings, obstacles: tuple = ()
) -> tuple[float, tuple[int, ...]]:
    """Min over sequences of the max (mean) over members of the Python cost (all feasible)."""
    best, arg = math.inf, ()
    for seq in itertools.product(range(4), repeat=st_.n_control):
        value = _py_objective(xs, seq, st_, obstacles)
        if value is not None and value < best:
            best, arg = value, seq
    return best, arg


@pytest.mark.parametrize("x0", [(0.0, 1.0, 0.0), (-1.0, -1.0, 0.0), (2.0, 0.5, math.pi / 2),
                                (-0.3, 0.8, -2.9)])  # fmt: skip
def test_robust_enumeration_is_the_min_max_of_a_python_brute_force(x0: tuple) -> None:
    st_ = TrajectorySettings(n_control=3, mode="robust")
    mpc = TrajectoryMPC(st_)
    rng = np.random.default_rng(11)
    extra = np.array(x0)[:, None] + rng.normal(0.0, [[0.08], [0.08], [0.12]], (3, 5))
    xs = np.hstack([np.array(x0)[:, None], extra])
    best, seq = _py_robust(xs, st_)
    cmd = mpc.solve(x0, robust_states=extra)
    assert math.isfinite(best)
    assert cmd.robust_cost == pytest.approx(best, rel=1e-9)
    assert cmd.robust_cost <= cmd.robust_nominal_cost + 1e-12
    nominal = TrajectoryMPC(TrajectorySettings(n_control=3)).solve(x0)
    worst_nominal = max(_py_sequence_cost(_col(xs, k), nominal.corner_index, st_) or math.inf
                        for k in range(xs.shape[1]))  # fmt: skip
    assert cmd.robust_nominal_cost == pytest.approx(worst_nominal, rel=1e-9)
    # the matrices give the chosen corners along the measured state's prediction
    x = np.array(x0).reshape(3, 1)
    for i in range(st_.n_control):
        u = bang_bang(cmd.matrices[i], x, alpha=0.7, target_radius=0.1, delta=st_.delta)
        np.testing.assert_array_equal(u[:, 0], cmd.corners[i])
        x = apply_held(x, u, st_.delta, target_radius=0.1).states
    assert cmd.cost == pytest.approx(_py_sequence_cost(x0, cmd.corner_index, st_), rel=1e-9)
    assert len(seq) == 3


def test_robust_enumeration_keeps_every_member_clear_of_the_obstacles() -> None:
    obs = (CircleObstacle(1.0, -0.15, 0.25),)
    st_ = TrajectorySettings(n_control=4, mode="robust", obstacles=obs, clearance=0.05)
    mpc = TrajectoryMPC(st_)
    x0 = np.array([2.0, 0.3, math.pi])
    extra = x0[:, None] + np.array([[0.0, 0.0, 0.05], [0.12, -0.12, 0.0], [0.0, 0.0, -0.05]])
    cmd = mpc.solve(x0, robust_states=extra)
    assert cmd.feasible
    # the nominal choice fails a member (X or the terminal condition: penalised), this does not
    assert cmd.robust_cost < 1e5 < cmd.robust_nominal_cost
    for k in range(extra.shape[1]):
        s = extra[:, k : k + 1]
        for i in range(st_.n_control):
            u = np.broadcast_to(cmd.corners[i][:, None], (2, 1)) if np.any(cmd.corners[i]) else \
                np.zeros((2, 1))  # fmt: skip
            nxt = apply_held(s, u, st_.delta, target_radius=0.1).states
            t = np.linspace(0.0, 1.0, 50)
            pts = s[:2] + (nxt[:2] - s[:2]) * t
            assert np.min(np.hypot(pts[0] - 1.0, pts[1] + 0.15)) >= 0.3 - 1e-9
            s = nxt


def test_robust_enumeration_with_near_and_far_obstacles_is_the_python_min_max() -> None:
    # eight posts: some within reach of the members' prefixes, some only of their tails, some
    # of neither (the compiled core skips those in the prefix tests; the answer is the same)
    posts = ((0.9, 0.45, 0.2), (0.2, -0.55, 0.15), (-0.6, 0.1, 0.1), (1.9, 1.6, 0.3),
             (-2.5, -1.5, 0.3), (3.0, -2.0, 0.5), (0.55, -0.1, 0.05), (-1.2, 2.4, 0.4))  # fmt: skip
    obs = tuple(CircleObstacle(*p) for p in posts)
    st_ = TrajectorySettings(n_control=3, mode="robust", obstacles=obs, clearance=0.0)
    mpc = TrajectoryMPC(st_)
    x0 = np.array([1.6, 0.2, 2.6])
    rng = np.random.default_rng(5)
    extra = x0[:, None] + rng.normal(0.0, [[0.06], [0.06], [0.1]], (3, 7))
    xs = np.hstack([x0[:, None], extra])
    py_obs = [(o.x, o.y, o.radius) for o in obs]
    best, seq = _py_robust(xs, st_, py_obs)  # type: ignore[arg-type]
    cmd = mpc.solve(x0, robust_states=extra)
    assert math.isfinite(best)
    assert cmd.robust_cost == pytest.approx(best, rel=1e-9)
    assert cmd.corner_index == seq


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-2.5, 2.5),
    y=st.floats(-2.5, 2.5),
    th=st.floats(-2.5, 2.5),
    spread=st.floats(0.0, 0.15),
    members=st.integers(0, 7),
    nc=st.integers(1, 4),
    objective=st.sampled_from(["max", "mean"]),
    obstacles=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_robust_branch_and_bound_is_the_python_min_max(
    x: float, y: float, th: float, spread: float, members: int, nc: int, objective: str,
    obstacles: bool, seed: int,
) -> None:  # fmt: skip
    """The pruned depth-first search returns the brute force's optimum (max and mean)."""
    x0 = np.array([x, y, th])
    assume(float(x0 @ x0) > 0.15**2)  # outside Θ: the robust enumeration runs
    # a position within 1e-6 of the goal sits at the auxiliary law's alignment thresholds
    # (terminal.ALIGN_TOL = 1e-7: "at the origin", the direction to the goal undefined), where the
    # compiled kernel's and this Python mirror's rounding take different branches: from
    # (0, 1e-8, 1) both the exhaustive kernel of before the pruning and today's give
    # 0.2378571476 for the best sequence, the mirror 0.2378571429 (found by CI)
    assume(math.hypot(x, y) > 1e-6)
    # and headings stay clear of ±π (|θ| ≤ 2.5, members within 4 standard deviations ≤ 0.6 of it):
    # the mirror does not wrap a member's heading as the solver's state set does
    rng = np.random.default_rng(seed)
    extra = x0[:, None] + rng.normal(0.0, spread, (3, members))
    xs = np.hstack([x0[:, None], extra])
    obs = OBSTACLES if obstacles else ()
    st_ = TrajectorySettings(n_control=nc, mode="robust", robust_objective=objective,  # type: ignore[arg-type]
                             obstacles=obs, clearance=0.0)  # fmt: skip
    py_obs = tuple((o.x, o.y, o.radius) for o in obs)
    best, _seq = _py_robust(xs, st_, py_obs)
    assume(math.isfinite(best))  # some sequence keeps every member feasible
    cmd = TrajectoryMPC(st_).solve(x0, robust_states=extra)
    # ties: the search (as the exhaustive kernel before it) takes a sequence within 1e-9 of the
    # best, relative to 1 + |best|, as equal (the first in lexicographic order); below the
    # brute force's minimum it cannot be (beyond rounding)
    tie = 1e-9 * (1.0 + abs(best))
    assert best - 1e-12 * (1.0 + abs(best)) <= cmd.robust_cost <= best + tie
    # the chosen corners (4 = rest once every member is in Θ, any corner in Python) are optimal
    # up to the same tie (from (0, 1e-9, 1) the kernel's and Python's arithmetic of one sequence
    # differ by 4.8e-10)
    chosen = tuple(0 if c == 4 else c for c in cmd.corner_index)
    assert best <= _py_objective(xs, chosen, st_, py_obs) <= best + tie

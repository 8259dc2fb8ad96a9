"""The docking stop and the settle drive (trajectory/target.py) against dense sampling.

A docking follower holds its corner on through its docking ball to the nearest point of the
corner (``corner_settle_time``) and, inside the ball, drives along its heading to the foot of
the perpendicular from its slot (``settle_corners``). References: ``|x(t)|²`` sampled at 20,001
instants of the exact arc, and the closed-form geometry of a straight drive.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from formation_mpc.onboard.controller import ControllerConfig, VehicleController
from formation_mpc.trajectory.feedback import to_goal_frame
from formation_mpc.trajectory.target import (
    SETTLE_FRACTION,
    along_offset,
    corner_settle_time,
    in_target,
    settle_corners,
    settled,
)
from formation_mpc.vehicle import arc_step

DELTA = math.pi / 24
RADIUS = 0.04
SHRINK = 1.0 - 1e-9  # the entry stop's ball, ρ·(1 − 1e-9)
SIGNS = ((1, 1), (-1, -1), (1, -1), (-1, 1))  # forward, backward, the two turns
GRID = 20_001

coord = st.floats(-0.12, 0.12, allow_nan=False)


def _dense_settle(s: np.ndarray, u: np.ndarray, dt: float, radius: float) -> float:
    """First sampled instant inside the ball, then the sampled instant of least ``|x(t)|²``
    from there to ``dt``; ``inf`` if no sample is inside."""
    times = np.linspace(0.0, dt, GRID)
    pts = arc_step(np.repeat(s.reshape(3, 1), GRID, axis=1), u.reshape(2, 1), times)
    sq = np.sum(pts * pts, axis=0)
    inside = np.flatnonzero(sq <= (radius * SHRINK) ** 2)
    if inside.size == 0:
        return math.inf
    k0 = int(inside[0])
    return float(times[k0 + int(np.argmin(sq[k0:]))])


@settings(max_examples=400, deadline=None)
@given(coord, coord, coord, st.integers(0, 3), st.floats(0.1, 1.0))
def test_settle_time_is_the_nearest_point_after_the_entry(
    x: float, y: float, th: float, k: int, alpha: float
) -> None:
    s = np.array([x, y, th])
    u = alpha * np.array(SIGNS[k], dtype=float)
    got = float(corner_settle_time(s, u, DELTA, RADIUS)[0])
    dense = _dense_settle(s, u, DELTA, RADIUS)
    step = DELTA / (GRID - 1)
    end = arc_step(s.reshape(3, 1), u.reshape(2, 1), got if math.isfinite(got) else 0.0)
    # no sample inside: the corner stays out (inf), or it grazes the ball between two samples
    grazes = math.isinf(dense) and (math.isinf(got) or bool(in_target(end, RADIUS)[0]))
    assert grazes or (got == pytest.approx(dense, abs=2.0 * step) and in_target(end, RADIUS)[0])


def test_a_drive_through_the_ball_stops_at_the_foot_of_the_perpendicular() -> None:
    """From (-0.1, 0.02, 0) driving forward at 0.35 the corner enters the 0.04 ball at
    x = -sqrt(0.04² - 0.02²) and its nearest point is (0, 0.02): reached after 0.1/0.7 s, so
    within δ = 0.1309 s it stops at δ, and from (-0.08, 0.02, 0) at the foot."""
    u = np.array([0.35, 0.35])
    t_far = float(corner_settle_time(np.array([-0.1, 0.02, 0.0]), u, DELTA, RADIUS)[0])
    assert t_far == pytest.approx(DELTA, abs=1e-15)
    s = np.array([-0.08, 0.02, 0.0])
    t = float(corner_settle_time(s, u, DELTA, RADIUS)[0])
    assert t == pytest.approx(0.08 / 0.7, rel=1e-12)
    np.testing.assert_allclose(arc_step(s, u, t), [0.0, 0.02, 0.0], atol=1e-15)
    # a turn through the ball stops at heading 0
    turn = np.array([-0.35, 0.35])
    s_turn = np.array([0.01, -0.02, 0.05])
    t_turn = float(corner_settle_time(s_turn, turn, DELTA, RADIUS)[0])
    assert t_turn == pytest.approx(0.05 / 0.7, rel=1e-12)
    np.testing.assert_allclose(arc_step(s_turn, turn, t_turn), [0.01, -0.02, 0.0], atol=1e-15)
    # a corner that misses the ball does not stop
    assert math.isinf(float(corner_settle_time(np.array([-0.1, 0.05, 0.0]), u, DELTA, RADIUS)[0]))


def _in_ball(r: float, bearing: float, th_frac: float) -> np.ndarray:
    pos = 0.04 * r * np.array([math.cos(bearing), math.sin(bearing)])
    room = math.sqrt(max(RADIUS**2 - float(pos @ pos), 0.0))
    return np.array([pos[0], pos[1], 0.999 * room * th_frac])


ball = (st.floats(0.0, 1.0), st.floats(-math.pi, math.pi), st.floats(-1.0, 1.0))


@settings(max_examples=400, deadline=None)
@given(*ball, st.floats(0.1, 1.0))
def test_the_settle_drive_keeps_the_lateral_offset_and_ends_settled(
    r: float, bearing: float, th_frac: float, alpha: float
) -> None:
    """Inside the ball and not settled: a drive toward the foot, held to its stop, ends settled
    (along offset 0 to rounding), inside the ball, with the same heading and lateral offset."""
    s = _in_ball(r, bearing, th_frac)
    along = float(along_offset(s)[0])
    assume(abs(along) > SETTLE_FRACTION * RADIUS)
    u = settle_corners(np.zeros((2, 1)), s, alpha, RADIUS)[:, 0]
    assert u[0] == u[1] == -math.copysign(alpha, along)
    t = float(corner_settle_time(s, u, 1.0, RADIUS)[0])
    assert t == pytest.approx(abs(along) / (2.0 * alpha), rel=1e-9)
    end = arc_step(s, u, t)
    assert abs(float(along_offset(end)[0])) <= 1e-15
    assert end[2] == s[2]
    cross = s[0] * math.sin(s[2]) - s[1] * math.cos(s[2])
    assert end[0] * math.sin(end[2]) - end[1] * math.cos(end[2]) == pytest.approx(cross, abs=1e-15)
    assert bool(in_target(end, RADIUS)[0]) and bool(settled(end, RADIUS)[0])


@settings(max_examples=200, deadline=None)
@given(st.floats(-0.999, 0.999), st.floats(-0.02, 0.02), st.floats(-0.03, 0.03))
def test_settled_states_and_states_outside_keep_their_corners(
    along_frac: float, lateral: float, th: float
) -> None:
    """A settled state in the ball keeps ``k^A`` (0 there); outside the ball, ``k^A`` stands."""
    a = along_frac * SETTLE_FRACTION * RADIUS
    pos = a * np.array([math.cos(th), math.sin(th)]) + lateral * np.array(
        [-math.sin(th), math.cos(th)]
    )
    s = np.array([pos[0], pos[1], th])
    assert bool(settled(s, RADIUS)[0]) and bool(in_target(s, RADIUS)[0])
    np.testing.assert_array_equal(settle_corners(np.zeros((2, 1)), s, 0.35, RADIUS), 0.0)
    corner = np.array([[0.35], [-0.35]])
    outside = s + np.array([0.08, 0.0, 0.0])
    assert not bool(in_target(outside, RADIUS)[0])
    np.testing.assert_array_equal(settle_corners(corner, outside, 0.35, RADIUS), corner)


def test_a_docking_vehicle_settles_and_stands_inside_its_ball() -> None:
    """The vehicle step with a docking message whose state is inside the ball, off the foot:
    period 0 drives to the foot, every later period stands (the corner is 0 there)."""
    cfg = ControllerConfig(0.7, DELTA, 0.1, 0.35, RADIUS)
    ctl = VehicleController(cfg, laws=None)  # type: ignore[arg-type]  # no formation lookup
    a = np.zeros((2, 4))
    s0 = np.array([-0.03, 0.02, 0.01])
    first = ctl.propagate(a, s0, 0, docking=True)
    np.testing.assert_array_equal(first.corner, [0.35, 0.35])
    later = [ctl.propagate(a, s0, p, docking=True) for p in (1, 2, 5)]
    for per in later:
        np.testing.assert_array_equal(per.corner, [0.0, 0.0])
        assert abs(float(along_offset(per.state)[0])) <= 1e-15
        np.testing.assert_array_equal(per.state, later[0].state)
    assert float(np.hypot(*later[0].state[:2])) == pytest.approx(
        abs(-0.03 * math.sin(0.01) - 0.02 * math.cos(0.01)), rel=1e-12
    )


@pytest.mark.parametrize("noise", [False, True])
def test_the_default_scenario_docks_every_follower_settled(noise: bool) -> None:
    """Every vehicle of the default scenario ends in its docking ball at the foot of the
    perpendicular from its slot (noise-free: within SETTLE_FRACTION·ρ_d along its heading;
    with noise the coordinator judges the measured state, 2 mm noise: 4σ more)."""
    from formation_mpc.scenario import default_scenario
    from formation_mpc.simulation import simulate

    sc = default_scenario()
    if not noise:
        sc = replace(sc, wheel_noise_std=0.0, measurement_noise_std=0.0)
    res = simulate(sc)
    goals = np.asarray(sc.goal_slots())
    rel = np.column_stack(
        [to_goal_frame(res.poses[-1, :, k].reshape(3, 1), goals[:, k])[:, 0]
         for k in range(goals.shape[1])]
    )  # fmt: skip
    radius = float(sc.dock_radius)
    assert radius == RADIUS
    # docked is judged on the measured state: with noise the true one may lie a few σ outside
    slack = 4.0 * math.sqrt(3.0) * sc.measurement_noise_std if noise else 0.0
    assert np.all(np.linalg.norm(rel, axis=0) <= radius * (1.0 + 1e-4) + slack)
    bound = SETTLE_FRACTION * radius + (4.0 * sc.measurement_noise_std if noise else 1e-9)
    assert np.max(np.abs(along_offset(rel))) <= bound, along_offset(rel)

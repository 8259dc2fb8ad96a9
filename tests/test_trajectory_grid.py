"""Issue 2's convergence grid: x, y ∈ {−2, −1.5, …, 2} × 8 headings (648 starts), α = 0.5, 0.7, 1.

All 648 starts, the pure sideways ones included, nominally and with wheel noise std 0.05, at the
default settings (the compiled core, Nc = 6): every start converges within 10 s, and with noise
within twice the nominal worst time of the same α (issue 11). Measured (``python
benchmarks/bench_grid.py``, BENCHMARKS.md): worst 6.91 / 7.13 s (nominal / noise) at α = 0.5,
4.96 / 5.45 s at α = 0.7, 3.75 / 7.01 s at α = 1 (Nc = 5: 6.56 / 6.87, 5.18 / 5.54, 3.75 / 3.97).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation_mpc.trajectory.parking import run_parking
from formation_mpc.trajectory.settings import TrajectorySettings

VALUES = np.arange(-2.0, 2.01, 0.5)
HEADINGS = [k * math.pi / 4 - math.pi for k in range(8)]
GRID = [(float(x), float(y), th) for x in VALUES for y in VALUES for th in HEADINGS]


def test_grid_has_648_starts_with_the_sideways_ones() -> None:
    assert len(GRID) == 648
    assert (0.0, 1.0, 0.0) in GRID and (0.0, -2.0, 0.0) in GRID


def _times(settings: TrajectorySettings, noise: float) -> list[float]:
    times = []
    for seed, start in enumerate(GRID):
        run = run_parking(start, settings, duration=10.0, wheel_noise_std=noise, seed=seed)
        assert run.converged, f"no convergence from {start} (α {settings.alpha}, noise {noise})"
        times.append(run.time_to_target_s)
    return times


@pytest.mark.slow
@pytest.mark.parametrize(("alpha", "nominal_bound"), [(0.5, 7.0), (0.7, 5.5), (1.0, 4.0)])
def test_full_grid_converges_nominally_and_with_noise_within_twice_the_nominal_worst(
    alpha: float, nominal_bound: float
) -> None:
    settings = TrajectorySettings(alpha=alpha)
    nominal = _times(settings, 0.0)
    noisy = _times(settings, 0.05)
    assert max(nominal) <= nominal_bound
    assert max(noisy) <= 2.0 * max(nominal)
    assert max(float(np.median(nominal)), float(np.median(noisy))) <= 3.5 / alpha

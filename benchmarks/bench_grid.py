"""Convergence of the trajectory layer at α = 0.5, 0.7 and 1: the 648-start grid and random starts.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_grid.py [--random 200] [--out FILE.md]

Default settings (the compiled core, Nc = 6), the exact plant, nominal and with wheel noise std
0.05 (seed = start index), as ``tests/test_trajectory_grid.py`` (same starts, same order, same
seeds): 10 s per grid start. Random starts (seeded, x, y uniform in [−2.5, 2.5], θ uniform in
[−π, π)) run 12 s: their headings are off the heading lattice θ0 + k·2αδ that the grid's
multiples of π/4 sit on, which matters at α = 1 (2αδ = π/12 > 2ρ; BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from pathlib import Path

import numpy as np

from formation_mpc.trajectory.parking import run_parking
from formation_mpc.trajectory.settings import TrajectorySettings

GRID = [
    (float(x), float(y), k * math.pi / 4 - math.pi)
    for x in np.arange(-2.0, 2.01, 0.5)
    for y in np.arange(-2.0, 2.01, 0.5)
    for k in range(8)
]
ALPHAS = (0.5, 0.7, 1.0)


def random_starts(n: int, seed: int = 11) -> list[tuple[float, float, float]]:
    """``n`` seeded uniform starts in [−2.5, 2.5]² × [−π, π)."""
    rng = np.random.default_rng(seed)
    return [
        (float(rng.uniform(-2.5, 2.5)), float(rng.uniform(-2.5, 2.5)),
         float(rng.uniform(-math.pi, math.pi)))
        for _ in range(n)
    ]  # fmt: skip


def times(
    starts: list[tuple[float, float, float]],
    alpha: float,
    noise: float,
    duration: float,
    final: list[float] | None = None,
) -> tuple[list[float], float]:
    """Time to target of every start (inf if it did not converge) and the wall seconds.

    ``final`` (if given) receives each run's final distance ``|(x, y, θ)|`` to the goal.
    """
    st = TrajectorySettings(alpha=alpha)
    t0 = time.perf_counter()
    out = []
    for i, s in enumerate(starts):
        run = run_parking(s, st, duration=duration, wheel_noise_std=noise, seed=i)
        out.append(run.time_to_target_s if run.converged else math.inf)
        if final is not None:
            final.append(float(np.linalg.norm(run.final_state)))
    return out, time.perf_counter() - t0


def rows(starts: list[tuple[float, float, float]], duration: float) -> list[str]:
    lines = [
        "| α | nominal converged | nominal worst / median [s] | noise 0.05 converged "
        "| noise worst / median [s] | noise worst / nominal worst | wall nominal + noise [s] "
        "| final distance median (max), nominal / noise |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for a in ALPHAS:
        f0: list[float] = []
        f1: list[float] = []
        nom, w0 = times(starts, a, 0.0, duration, f0)
        noi, w1 = times(starts, a, 0.05, duration, f1)
        fin_n = [t for t in nom if math.isfinite(t)]
        fin_z = [t for t in noi if math.isfinite(t)]
        lines.append(
            f"| {a:g} | {len(fin_n)}/{len(starts)} | {max(fin_n):.2f} / "
            f"{statistics.median(fin_n):.2f} | {len(fin_z)}/{len(starts)} | {max(fin_z):.2f} / "
            f"{statistics.median(fin_z):.2f} | {max(fin_z) / max(fin_n):.2f} | {w0 + w1:.0f} "
            f"| {statistics.median(f0):.3f} ({max(f0):.3f}) / {statistics.median(f1):.3f} "
            f"({max(f1):.3f}) |"
        )
        print(lines[-1], flush=True)
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--random", type=int, default=200)
    p.add_argument("--out", type=Path, default=Path(__file__).with_name("RESULTS_grid.md"))
    args = p.parse_args(argv)
    load0 = os.getloadavg()[0]
    grid = rows(GRID, 10.0)
    rand = rows(random_starts(args.random), 12.0) if args.random else []
    text = [
        "# Trajectory layer convergence: the 648-start grid and random starts (bench_grid.py)",
        "",
        f"Command: `python benchmarks/bench_grid.py --random {args.random}` — "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, 2 cores shared (load "
        f"{load0:.1f} before, {os.getloadavg()[0]:.1f} after). Default settings (compiled, "
        f"Nc = {TrajectorySettings().n_control}, refinement in Θ on); worst / median over the "
        "converged starts; final distance: "
        "|(x, y, θ)| to the goal at the end of the run (the paper's law rests on the rim, 0.1).",
        "",
        "## The grid (10 s, as tests/test_trajectory_grid.py)",
        "",
        *grid,
        "",
    ]
    if rand:
        text += [f"## {args.random} random starts (12 s)", "", *rand, ""]
    args.out.write_text("\n".join(text), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

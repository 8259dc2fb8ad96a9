"""The compiled trajectory core vs the numpy reference and the CasADi/IPOPT NMPC, per horizon.

    python benchmarks/bench_horizon.py [--repeats 3] [--grid] [--out benchmarks/RESULTS_horizon.md]

In one run, on :data:`bench_park.STARTS` at α = 1 and 0.7 for 10 s on the exact plant: the NMPC
baseline (``nmpc_casadi``) and our MPC with the numpy reference at ``Nc = 4`` and the compiled
core at ``Nc = 4, 5, 6``, each closed loop repeated (per-step minimum solve time, as
``bench_park``); solve medians over the steps outside the target ball, ∫L measured for both by
``trajectory_metrics``. Also the compile time of the kernels (a fresh process with an empty
numba cache, then one that loads the cache), the robust mode's solve time for 8 member states
and, with ``--grid``, the 648-start grid at α = 0.5, 0.7 and 1, nominal and with wheel noise
0.05 (default settings, 2 worker processes).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import math
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from multiprocessing import get_context
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_park import STARTS, _baseline_row, _markdown, _measure, _ours_row, grid_starts
from formation_mpc.trajectory.mpc import TrajectoryMPC
from formation_mpc.trajectory.parking import ParkingRun, run_parking
from formation_mpc.trajectory.settings import TrajectorySettings
from nmpc_casadi import NmpcRun, NmpcSettings, NmpcSolver, run_nmpc_parking

CONFIGS: tuple[tuple[str, str, int, int], ...] = (
    ("numpy Nc=4 (old default)", "numpy", 4, 2),
    ("compiled Nc=4", "compiled", 4, 2),
    ("compiled Nc=5, no refinement (rests on Θ's rim)", "compiled", 5, 0),
    ("compiled Nc=5 (previous default)", "compiled", 5, 2),
    ("compiled Nc=6 (default)", "compiled", 6, 2),
)
"""(name, backend, Nc, refine_levels): the refinement inside Θ (trajectory/refine.py) is on by
default (2 levels); the "no refinement" row is the paper's law, 0 in Θ."""
DURATION = 10.0


def compile_seconds() -> tuple[float, float]:
    """Kernel compile time in a fresh process with an empty cache, then loading that cache."""
    code = "from formation_mpc.trajectory.enumeration import warm_up; print(warm_up())"
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NUMBA_CACHE_DIR": tmp}
        out = []
        for _ in range(2):
            res = subprocess.run(
                [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
            )
            out.append(float(res.stdout.strip().splitlines()[-1]))
    return out[0], out[1]


def robust_ms(nc: int, repeats: int = 40) -> float:
    """Median robust solve (enumeration, max) for the measured state and 7 member states."""
    mpc = TrajectoryMPC(TrajectorySettings(n_control=nc, mode="robust", max_exhaustive=max(5, nc)))
    rng = np.random.default_rng(3)
    times = []
    for _ in range(repeats):
        x = rng.uniform([-2.0, -2.0, -3.0], [2.0, 2.0, 3.0])
        extra = x[:, None] + rng.normal(0.0, [[0.1], [0.1], [0.15]], (3, 7))
        times.append(mpc.solve(x, robust_states=extra).solve_time_s)
    return 1e3 * statistics.median(times)


def side_by_side(repeats: int) -> list[dict[str, object]]:
    records: list[dict[str, object]] = []
    for alpha in (1.0, 0.7):
        ns = NmpcSettings(delta=math.pi / 24, n_predict=16, alpha=alpha, target_radius=0.1)
        solver = NmpcSolver(ns)
        for start in STARTS:
            base: list[NmpcRun] = []
            ours: dict[str, list[ParkingRun]] = {c[0]: [] for c in CONFIGS}
            for _ in range(repeats):
                base.append(run_nmpc_parking(start, ns, duration=DURATION, solver=solver))
                for name, backend, nc, levels in CONFIGS:
                    ts = TrajectorySettings(
                        alpha=alpha, n_control=nc, backend=backend, max_exhaustive=max(5, nc),
                        refine_levels=levels,
                    )  # type: ignore[arg-type]  # fmt: skip
                    ours[name].append(run_parking(start, ts, duration=DURATION))
            rec: dict[str, object] = {
                "alpha": alpha,
                "start": start,
                "base": _baseline_row(base, 0.1),
            }
            for name, runs in ours.items():
                rec[name] = _ours_row(runs, 0.1)
                # the refinement's solves (inside Θ, not in the medians above)
                steps = [k for k, c in enumerate(runs[0].commands) if c.refine_level > 0]
                ms = np.min([[r.solve_ms[k] for k in steps] for r in runs], axis=0)
                rec[name + " refine"] = [float(v) for v in ms]
            records.append(rec)
    return records


def summary(records: list[dict[str, object]]) -> list[list[str]]:
    rows = []
    for alpha in (1.0, 0.7):
        recs = [r for r in records if r["alpha"] == alpha]
        base = [r["base"] for r in recs]
        b_ms = statistics.median(b.solve_median_ms for b in base)  # type: ignore[attr-defined]
        for name, _backend, _nc, _levels in CONFIGS:
            o = [r[name] for r in recs]
            ref_ms = [v for r in recs for v in r[name + " refine"]]  # type: ignore[attr-defined]
            ms = statistics.median(x.solve_median_ms for x in o)  # type: ignore[attr-defined]
            r_ms = [x.solve_median_ms / y.solve_median_ms for x, y in zip(o, base, strict=True)]  # type: ignore[attr-defined]
            r_cost = [x.cost / y.cost for x, y in zip(o, base, strict=True)]  # type: ignore[attr-defined]
            rows.append(
                [
                    f"{alpha:g}",
                    name,
                    f"{sum(x.converged for x in o)}/{len(o)}",  # type: ignore[attr-defined]
                    f"{ms:.3f}",
                    f"{b_ms:.3f}",
                    f"{ms / b_ms:.3f}",
                    f"{statistics.median(r_ms):.3f}",
                    f"{statistics.median(r_cost):.3f}",
                    f"{max(r_cost):.3f}",
                    f"{sum(v <= 1.1 for v in r_cost)}/{len(r_cost)}",
                    f"{len(ref_ms)} / {statistics.median(ref_ms):.3f}" if ref_ms else "0 / —",
                ]
            )
    return rows


HEADERS = (
    "α",
    "ours",
    "converged",
    "ours median ms",
    "NMPC median ms",
    "ms ratio (medians)",
    "ms ratio (median per start)",
    "∫L ratio median",
    "∫L ratio worst",
    "starts ∫L ≤ 1.1×",
    "refinement solves in Θ: count / median ms",
)


def _grid_job(job: tuple[int, tuple[float, float, float], float, float]) -> tuple[bool, float]:
    index, start, alpha, noise = job
    st = TrajectorySettings(alpha=alpha)
    run = run_parking(start, st, duration=DURATION, wheel_noise_std=noise, seed=index)
    row = _measure(run, st.target_radius)
    return row.converged, row.time_to_target_s


def grid() -> list[list[str]]:
    starts = grid_starts()
    rows = []
    with get_context("fork").Pool(2) as pool:
        for alpha in (0.5, 0.7, 1.0):
            nominal_worst = math.nan
            for noise in (0.0, 0.05):
                t0 = time.perf_counter()
                res = pool.map(
                    _grid_job, [(i, s, alpha, noise) for i, s in enumerate(starts)], chunksize=8
                )
                wall = time.perf_counter() - t0
                conv = [t for ok, t in res if ok]
                worst = max(conv) if conv else math.nan
                if noise == 0.0:
                    nominal_worst = worst
                failed = [s for s, (ok, _t) in zip(starts, res, strict=True) if not ok]
                rows.append(
                    [
                        f"{alpha:g}",
                        f"{noise:g}",
                        f"{len(conv)}/{len(starts)}",
                        f"{worst:.2f}",
                        f"{statistics.median(conv):.2f}",
                        f"{worst / nominal_worst:.2f}",
                        f"{wall:.0f}",
                        str(failed[:3]) if failed else "",
                    ]
                )
    return rows


GRID_HEADERS = (
    "α",
    "wheel noise std",
    "converged",
    "worst t (s)",
    "median t (s)",
    "worst / nominal worst",
    "wall (s)",
    "not converged (first 3)",
)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--grid", action="store_true")
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parent / "RESULTS_horizon.md"
    )
    args = parser.parse_args(argv)
    load0 = os.getloadavg()[0]
    cold, cached = compile_seconds()
    TrajectoryMPC(TrajectorySettings()).solve((1.0, 1.0, 0.0))  # load the kernels here
    t0 = time.perf_counter()
    records = side_by_side(args.repeats)
    wall = time.perf_counter() - t0
    rows = summary(records)
    rob = {nc: robust_ms(nc) for nc in (4, 5, 6)}
    grid_rows = grid() if args.grid else []
    load1 = os.getloadavg()[0]
    text = [
        "# Trajectory layer: compiled core, horizons, NMPC in the same run",
        "",
        f"Command: `python benchmarks/bench_horizon.py --repeats {args.repeats}"
        f"{' --grid' if args.grid else ''}` — {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
        f", {platform.machine()}, {os.cpu_count()} cores shared with other work (load "
        f"{load0:.1f} before, {load1:.1f} after), Python {platform.python_version()}. "
        f"Side-by-side part {wall:.0f} s wall.",
        "",
        f"Kernel compile (first call only): {cold:.1f} s in a fresh process with an empty numba "
        f"cache; {cached:.2f} s to load the on-disk cache in the next process.",
        "",
        "Starts: `bench_park.STARTS` (10), 10 s, exact plant, no noise; solve ms: median over "
        "the steps outside the ball of the per-step minimum over the repeats; 'ms ratio "
        "(medians)' = median over starts of ours / the same of the NMPC.",
        "",
        _markdown(HEADERS, rows),
        "",
        f"Robust mode (enumeration, max over 8 states: the measured one and 7 members around it, "
        f"random starts): median solve {rob[4]:.2f} ms at Nc = 4, {rob[5]:.2f} ms at Nc = 5, "
        f"{rob[6]:.2f} ms at Nc = 6.",
        "",
    ]
    if grid_rows:
        text += [
            "## The 648-start grid, default settings, nominal and wheel noise 0.05",
            "",
            _markdown(GRID_HEADERS, grid_rows),
            "",
        ]
    args.out.write_text("\n".join(text), encoding="utf-8")
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

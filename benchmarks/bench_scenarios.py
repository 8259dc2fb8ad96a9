"""The shipped scenarios as shipped: one `simulate` each, the headline metrics (docs/simulation.md).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_scenarios.py [--scenarios default ...]
        [--repeats 3] [--out benchmarks/RESULTS_scenarios.md]

For the built-in default and every ``examples/scenarios/*.toml``, with the scenario's own
disturbances and duration: vehicles, simulated time, ``time_to_target_s``, the reference's
arrival, ``final_slot_error_max``, ``formation_error_max_formation_phase``, minimum separation,
infeasible trajectory / docking solves; and the closed loop's wall time (``wall_time_s``, the
median over ``--repeats`` runs; the laws are in the cache beforehand), × real time, the median
trajectory solve and the median formation lookup per vehicle
(``formation_batch_us_median / vehicles``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from formation_mpc.scenario import default_scenario, load_scenario
from formation_mpc.simulation import simulate
from formation_mpc.simulation.metrics import compute_metrics

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import results_text

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ["default", *sorted(p.stem for p in (ROOT / "examples" / "scenarios").glob("*.toml"))]


def row(name: str, repeats: int) -> str:
    """One table row: the metrics of the last run, the median wall time of ``repeats``."""
    sc = (
        default_scenario()
        if name == "default"
        else load_scenario(ROOT / "examples" / "scenarios" / f"{name}.toml")
    )
    simulate(sc, duration=min(1.0, sc.duration))  # compiles or loads the laws into the cache
    walls = []
    for _ in range(repeats):
        m = compute_metrics(simulate(sc))
        walls.append(float(m.wall_time_s))  # the closed loop (the law load is law_load_s)
    wall = statistics.median(walls)
    n = int(m.vehicles)
    arrival = "–" if m.reference_arrival_s is None else f"{m.reference_arrival_s:.2f}"
    ttt = "–" if m.time_to_target_s is None else f"{m.time_to_target_s:.2f}"
    return (
        f"| {name} | {n} | {m.sim_time_s:g} | {ttt} | {arrival} | {m.final_slot_error_max:.3f} "
        f"| {m.formation_error_max_formation_phase:.3f} | {m.min_separation:.2f} "
        f"| {m.trajectory_infeasible_count} / {m.docking_infeasible_count} "
        f"| {'yes' if m.converged else 'no'} | {wall:.2f} | {m.sim_time_s / wall:.0f} "
        f"| {m.trajectory_solve_ms_median:.2f} | {m.formation_batch_us_median / n:.1f} |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=SHIPPED, choices=SHIPPED)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = ap.parse_args(argv)
    lines = [
        "| scenario | vehicles | sim. time [s] | `time_to_target_s` | reference arrival [s] "
        "| final slot error max [m] | formation error max, formation phase [m] "
        "| min. separation [m] | infeasible traj. / docking | converged | wall [s] "
        "| × real time | MPC solve median [ms] | law lookup [µs/vehicle] |",
        "|" + "---|" * 14,
    ]
    for name in args.scenarios:
        lines.append(row(name, args.repeats))
        print(lines[-1], flush=True)
    run = f"Each scenario as shipped, wall time the median of {args.repeats} runs; "
    text = results_text("The shipped scenarios (benchmarks/bench_scenarios.py)", run, lines)
    if args.out is not None:
        args.out.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

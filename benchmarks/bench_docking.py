"""Where docking leaves every follower: the shipped scenarios, with and without disturbances.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_docking.py [--scenarios default tree_100 ...]
        [--out benchmarks/RESULTS_docking.md]

For each scenario (the built-in default and ``examples/scenarios/*.toml``), as shipped (wheel
and measurement noise on) and with both off: ``simulate`` for the scenario's duration, then the
final state of every vehicle relative to its goal slot ``(x, y, θ)`` in the slot's frame, split
into the offset *along* the vehicle's heading (``x cos θ + y sin θ``) and *across* it (the
lateral offset a vehicle on wheels cannot remove without turning), the largest slot and heading
errors (``compute_metrics``) and the time of the last "docked" event. Only the package's public
API is used, so the same command measures an older checkout (``PYTHONPATH=<checkout>/src``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from formation_mpc.scenario import default_scenario, load_scenario
from formation_mpc.simulation import simulate
from formation_mpc.simulation.metrics import compute_metrics
from formation_mpc.trajectory.feedback import to_goal_frame

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import results_text

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ["default", *sorted(p.stem for p in (ROOT / "examples" / "scenarios").glob("*.toml"))]


def measure(name: str, noise: bool) -> dict[str, float]:
    """One closed-loop run of scenario ``name``: the final offsets and the docking time."""
    sc = (
        default_scenario()
        if name == "default"
        else load_scenario(ROOT / "examples" / "scenarios" / f"{name}.toml")
    )
    if not noise:
        sc = dataclasses.replace(sc, wheel_noise_std=0.0, measurement_noise_std=0.0)
    t0 = time.perf_counter()
    res = simulate(sc)
    wall = time.perf_counter() - t0
    goals = np.asarray(sc.goal_slots())
    rel = np.column_stack(
        [to_goal_frame(res.poses[-1, :, k].reshape(3, 1), goals[:, k])[:, 0]
         for k in range(goals.shape[1])]
    )  # fmt: skip
    along = rel[0] * np.cos(rel[2]) + rel[1] * np.sin(rel[2])
    across = rel[0] * np.sin(rel[2]) - rel[1] * np.cos(rel[2])
    m = compute_metrics(res)
    docked = [e.time for e in res.events if e.kind == "docked"]
    return {
        "slot": float(m.final_slot_error_max),
        "heading": float(m.final_heading_error_max),
        "along_max": float(np.max(np.abs(along))),
        "along_median": float(np.median(np.abs(along))),
        "across_max": float(np.max(np.abs(across))),
        "last_docked": max(docked) if docked else float("nan"),
        "converged": float(bool(m.converged)),
        "wall": wall,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=SHIPPED, choices=SHIPPED)
    ap.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = ap.parse_args(argv)
    head = (
        "| scenario | noise | final slot error max [m] | heading max [rad] "
        "| along max / median [m] | across max [m] | last docked [s] | converged | wall [s] |"
    )
    lines = [head, "|" + "---|" * 9]
    for name in args.scenarios:
        for noise in (True, False):
            r = measure(name, noise)
            lines.append(
                f"| {name} | {'on' if noise else 'off'} | {r['slot']:.4f} | {r['heading']:.4f} "
                f"| {r['along_max']:.4f} / {r['along_median']:.4f} | {r['across_max']:.4f} "
                f"| {r['last_docked']:.2f} | {'yes' if r['converged'] else 'no'} "
                f"| {r['wall']:.1f} |"
            )
            print(lines[-1], flush=True)
    title = "Docking: where every follower ends (benchmarks/bench_docking.py)"
    text = results_text(title, "", lines)
    if args.out is not None:
        args.out.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

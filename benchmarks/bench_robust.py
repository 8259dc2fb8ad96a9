"""Robust min-max vs nominal trajectory choice in closed loop: the V of 7 with wheel noise 0.1.

    python benchmarks/bench_robust.py [--seeds 0 1 2] [--out benchmarks/RESULTS_robust.md]

``examples/scenarios/v7_robust.toml`` (robust mode: corners by min-max over every member's
estimate of the reference, ``X`` for every member) and the same scenario with
``trajectory.mode = "nominal"``, each seed in both modes, in one run. Per run: converged,
smallest obstacle clearance of any vehicle (worst member), constraint violations, trajectory
infeasible solves, median / max trajectory solve ms.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import statistics
import time
from pathlib import Path

from formation_mpc.formation.laws import compile_mode_laws
from formation_mpc.scenario import load_scenario
from formation_mpc.simulation import simulate
from formation_mpc.simulation.metrics import compute_metrics
from formation_mpc.trajectory.enumeration import warm_up

SCENARIO = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "v7_robust.toml"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--out", type=Path, default=Path(__file__).with_name("RESULTS_robust.md"))
    args = p.parse_args(argv)
    load0 = os.getloadavg()[0]
    warm_up()
    base = load_scenario(SCENARIO)
    laws = compile_mode_laws(base.formation, base.trajectory.alpha, None)
    head = ("mode", "seed", "converged", "min obstacle clearance [m]", "violations",
            "infeasible solves", "solve ms median / max")  # fmt: skip
    rows = []
    for seed in args.seeds:
        for mode in ("nominal", "robust"):
            traj = dataclasses.replace(base.trajectory, mode=mode)
            sc = dataclasses.replace(base, trajectory=traj, seed=seed)
            m = compute_metrics(simulate(sc, laws=laws))
            rows.append([mode, str(seed), str(m.converged), f"{m.obstacle_clearance_min:.3f}",
                         str(m.constraint_violations), str(m.trajectory_infeasible_count),
                         f"{m.trajectory_solve_ms_median:.2f} / "
                         f"{m.trajectory_solve_ms_max:.2f}"])  # fmt: skip
            print(" | ".join(rows[-1]), flush=True)
    for mode in ("nominal", "robust"):
        r = [x for x in rows if x[0] == mode]
        print(mode, "median clearance", statistics.median(float(x[3]) for x in r))
    text = [
        "# Robust min-max vs nominal in closed loop (V of 7, wheel noise 0.1)",
        "",
        f"Command: `python benchmarks/bench_robust.py --seeds {' '.join(map(str, args.seeds))}` "
        f"— {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; scenario "
        "`examples/scenarios/v7_robust.toml`, nominal = the same with trajectory.mode nominal; "
        f"Nc = {base.trajectory.n_control}; 2 cores shared (load {load0:.1f} before, "
        f"{os.getloadavg()[0]:.1f} after).",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
        *("| " + " | ".join(r) + " |" for r in rows),
        "",
    ]
    args.out.write_text("\n".join(text), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

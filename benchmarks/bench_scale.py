"""Scale of the closed loop: 10, 100 and 1,000 vehicles in a tree for 10 s of simulated time.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_scale.py [--sizes 10 100 1000] [--duration 10]
        [--repeat 3] [--out benchmarks/RESULTS_scale.md]

Each formation is a tree of fan-out 3 (vehicle k follows vehicle (k-1)//3, the first follows the
virtual reference) on a 1 m grid of slots behind the reference, every vehicle 0-0.1 m off its
slot with a small heading error, wheel noise 0.05 and measurement noise 0.002 on, formation
R = 0.01·I as in the shipped scenarios. The reference drives from (-20, 0.5, 0) toward the
origin (it does not arrive within 10 s, so there is no docking phase; no obstacles, so the
trajectory MPC's cost does not grow with the footprint).
Wall time is the closed loop only (laws are loaded from the cache beforehand; metrics after).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from formation_mpc.formation.laws import compile_mode_laws
from formation_mpc.formation.tree import FormationTree
from formation_mpc.scenario import parse_scenario
from formation_mpc.scenario.schema import MAX_VEHICLES
from formation_mpc.scheme.config import Scenario
from formation_mpc.simulation import simulate
from formation_mpc.simulation.metrics import compute_metrics


def tree_scenario(n: int, duration: float, seed: int = 0) -> dict[str, Any]:
    """A fan-out-3 tree of ``n`` vehicles on a 1 m grid behind the reference."""
    side = math.ceil(math.sqrt(n))
    cells = [(-1.0 - i, (j - (side - 1) / 2.0)) for i in range(side) for j in range(side)]
    cells.sort(key=lambda c: (c[0] ** 2 + c[1] ** 2, c[1]))
    slots = np.array(cells[:n]).T
    rng = np.random.default_rng(seed)
    ref0 = np.array([-20.0, 0.5, 0.0])
    vehicles = []
    for k in range(n):
        parent = "reference" if k == 0 else f"v{(k - 1) // 3}"
        parent_slot = np.zeros(2) if k == 0 else slots[:, (k - 1) // 3]
        offset = slots[:, k] - parent_slot
        err = rng.uniform(-0.07, 0.07, 2)
        pose = [ref0[0] + slots[0, k] + err[0], ref0[1] + slots[1, k] + err[1],
                float(rng.uniform(-0.05, 0.05))]  # fmt: skip
        vehicles.append(
            {"id": f"v{k}", "parent": parent, "offset": offset.tolist(), "initial": pose}
        )
    return {
        "scenario": {"name": f"tree{n}", "duration": duration, "seed": seed},
        "reference": {"initial": ref0.tolist(), "goal": [0.0, 0.0, 0.0]},
        "vehicles": vehicles,
        "formation": {"R": [0.01, 0.01]},  # as the shipped scenarios (docs/simulation.md)
        "disturbances": {"wheel_noise_std": 0.05, "measurement_noise_std": 0.002},
    }


def build_scenario(n: int, duration: float, seed: int = 0) -> Scenario:
    """:func:`tree_scenario` as a :class:`Scenario`, past the scenario-file limit of vehicles.

    The file limit (``MAX_VEHICLES``, issue 10) guards files from outside; this benchmark builds
    its own trees: the first ``MAX_VEHICLES`` go through the parser (every table validated), the
    whole tree and its starts replace them (the same tree and starts the parser would build).
    """
    doc = tree_scenario(n, duration, seed)
    if n <= MAX_VEHICLES:
        return parse_scenario(doc, f"tree{n}")
    head = parse_scenario({**doc, "vehicles": doc["vehicles"][:MAX_VEHICLES]}, f"tree{n}")
    vehicles = doc["vehicles"]
    tree = FormationTree.from_edges(
        head.tree.root, [(v["id"], v["parent"], tuple(v["offset"])) for v in vehicles]
    )
    by_id = {v["id"]: v["initial"] for v in vehicles}
    poses = np.array([by_id[i] for i in tree.ids], dtype=float).T
    poses.setflags(write=False)
    return dataclasses.replace(head, name=f"tree{n}", tree=tree, initial_poses=poses)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 1000])
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--out", type=Path, default=Path(__file__).with_name("RESULTS_scale.md"))
    args = p.parse_args(argv)

    from formation_mpc.trajectory.enumeration import warm_up

    load0 = os.getloadavg()[0]
    compile_s = warm_up()  # numba import and kernel load: first call only, not the loop
    print(f"trajectory kernels ready in {compile_s:.2f} s (first call only)")
    rows = []
    for n in args.sizes:
        sc = build_scenario(n, args.duration)
        laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, args.cache_dir)
        walls, cpus = [], []
        res = None
        for _ in range(args.repeat):
            res = None  # free the previous run's recorded arrays (hundreds of MB at 10,000)
            t0, c0 = time.perf_counter(), time.process_time()
            res = simulate(sc, laws=laws)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        assert res is not None
        m = compute_metrics(res)
        wall = min(walls)
        rows.append(
            {
                "n": n,
                "depth": sc.tree.depth,
                "steps": res.n_steps,
                "wall": wall,
                "wall_median": statistics.median(walls),
                "rtf": args.duration / wall,
                "cpu": min(cpus),
                "traj_ms": m.trajectory_solve_ms_median,
                "eval_us": m.formation_eval_us_median,
                "batch_us": m.formation_batch_us_median,
                "err_max": m.formation_error_max_after_transient,
                "err_rms": m.formation_error_rms_after_transient,
                "outside": m.outside_law_domain_count,
                "violations": m.constraint_violations,
                "infeasible": m.trajectory_infeasible_count,
                "clipped": m.applied_saturation_count,
            }
        )
        print(
            f"{n:5d} vehicles: wall {wall:.3f} s (median {statistics.median(walls):.3f}), "
            f"real-time factor {args.duration / wall:.1f} (CPU {min(cpus):.3f} s: "
            f"{args.duration / min(cpus):.1f}), max error after 2 s "
            f"{m.formation_error_max_after_transient:.3f} m",
            flush=True,
        )
    base = rows[0]
    lines = [
        "# Scale of the closed loop (bench_scale.py)",
        "",
        f"Command: `OPENBLAS_NUM_THREADS=1 python benchmarks/bench_scale.py --sizes "
        f"{' '.join(map(str, args.sizes))} --duration {args.duration:g} --repeat {args.repeat}`  ",
        f"Machine: {platform.machine()}, {platform.processor() or 'cpu'}, Python "
        f"{sys.version.split()[0]}, numpy {np.__version__}; 2 cores shared with other jobs "
        f"(best of the repeats is reported; load {load0:.1f} before, {os.getloadavg()[0]:.1f} "
        f"after; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}).",
        "",
        f"{args.duration:g} s of simulated time; tree of fan-out 3; wheel noise 0.05, "
        "measurement noise 0.002; no obstacles, no docking phase (see the script's docstring).",
        "",
        "| vehicles | tree depth | recorded steps | wall [s] | real-time factor | CPU [s] "
        "| real-time factor by CPU | wall / wall(first) "
        "| vehicles / vehicles(first) | MPC solve median [ms] | law lookup [µs/vehicle] "
        "| lookup batch [µs] "
        "| max error after 2 s [m] | RMS after 2 s [m] | outside law | violations "
        "| infeasible MPC solves | noisy wheels clipped to ±1 |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['n']} | {r['depth']} | {r['steps']} | {r['wall']:.3f} | {r['rtf']:.1f} "
            f"| {r['cpu']:.3f} | {args.duration / r['cpu']:.1f} | {r['wall'] / base['wall']:.2f} "
            f"| {r['n'] / base['n']:.0f} | {r['traj_ms']:.2f} "
            f"| {r['eval_us']:.2f} | {r['batch_us']:.0f} | {r['err_max']:.3f} | {r['err_rms']:.3f} "
            f"| {r['outside']} | {r['violations']} | {r['infeasible']} | {r['clipped']} |"
        )
    lines += [
        "",
        "Growth: the wall time is a fixed cost per step (the reference's trajectory MPC once per "
        "δ, the event loop in Python) plus a per-vehicle cost (one vectorised arc step for all "
        "vehicles, one batched law lookup per formation instant, the recorded arrays), so it "
        "grows less than linearly (compare the columns wall / wall(first) and vehicles / "
        "vehicles(first)). CPU: the smallest process time over the repeats (about the wall "
        "time of a quiet machine; other jobs on the shared cores inflate the wall). Timings "
        "on this shared 2-core machine vary between runs. "
        "The last column counts vehicle-intervals whose wheels, wheel noise included, were "
        "clipped to the physical limit ±1 (the plant never receives more).",
        "",
    ]
    args.out.write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

"""How far `run --distributed` ends from `simulate`: the default scenario, processes vs in-process.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_distributed_match.py [--runs 3] [--no-noise]
        [--duration 15] [--out benchmarks/RESULTS_distributed.md]

Each run starts ``formation-mpc run --distributed`` on loopback (the coordinator, one process per
vehicle and the plant stand-in; keyed, as by default: its own fleet keys per run, TLS + mTLS +
access control + tags) for ``--duration`` seconds and compares every
vehicle's recorded final position with the in-process ``simulate`` of the same scenario and
duration. With noise (the default scenario as shipped) each side draws its own samples, so the
gap includes the noise's effect; ``--no-noise`` makes both sides deterministic (the setting of
``tests/test_distributed.py::test_run_distributed_matches_the_simulation``). Also reported: the
largest distance from the goal slot in the distributed run, messages lost, messages rejected
(every reason: a clean run must show 0), convergence.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from formation_mpc.scenario import default_scenario
from formation_mpc.scenario.dump import scenario_to_toml
from formation_mpc.simulation import simulate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import results_text


def final_positions(path: Path) -> tuple[float, dict[str, np.ndarray]]:
    """The last recorded instant of ``trajectories.csv`` and every vehicle's position there."""
    rows = list(csv.DictReader(path.open(encoding="utf-8")))
    t_end = max(float(r["t"]) for r in rows)
    pos = {r["vehicle"]: np.array([float(r["x"]), float(r["y"])]) for r in rows}
    last = {r["vehicle"]: pos[r["vehicle"]] for r in rows if float(r["t"]) == t_end}
    return t_end, last


def one_run(scenario: Path, duration: float, noise: bool, work: Path) -> dict[str, object]:
    """One distributed run; its final positions against ``simulate``'s."""
    out = work / "run"
    cmd = [sys.executable, "-m", "formation_mpc.cli", "run", "--distributed", str(scenario),
           "--out", str(out), "--json", "--wait", "90", "--duration", str(duration)]  # fmt: skip
    if not noise:
        cmd.append("--no-noise")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise SystemExit(f"run --distributed failed ({proc.returncode}): {proc.stderr[-400:]}")
    metrics = json.loads(proc.stdout)
    sc = default_scenario()
    if not noise:
        sc = dataclasses.replace(sc, wheel_noise_std=0.0, measurement_noise_std=0.0)
    sim = simulate(sc, duration=duration)
    t_end, last = final_positions(out / "trajectories.csv")
    slots = np.asarray(sc.goal_slots())
    ids = sim.vehicle_ids
    gaps = [float(np.hypot(*(last[v] - sim.poses[-1, :2, i]))) for i, v in enumerate(ids)]
    off = [float(np.hypot(*(last[v] - slots[:2, i]))) for i, v in enumerate(ids)]
    return {
        "t_end": t_end,
        "gap_max": max(gaps),
        "gap_min": min(gaps),
        "slot_max": max(off),
        "lost": int(metrics["messages_lost"]),
        "rejected": int(sum(metrics["messages_rejected"].values())),
        "reasons": ",".join(sorted(metrics["messages_rejected"])) or "-",
        "secure": bool(metrics["secure"]),
        "converged": bool(metrics["converged"]),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--no-noise", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = ap.parse_args(argv)
    noise = not args.no_noise
    lines = [
        "| run | recorded until [s] | final gap to simulate, min / max [m] "
        "| distributed: farthest from its slot [m] | messages lost | rejected (reasons) "
        "| keyed | converged |",
        "|---|---|---|---|---|---|---|---|",
    ]
    gaps: list[float] = []
    with tempfile.TemporaryDirectory(prefix="fmpc-match-") as tmp:
        scenario = Path(tmp) / "default.toml"
        scenario.write_text(scenario_to_toml(default_scenario()), encoding="utf-8")
        for k in range(args.runs):
            work = Path(tmp) / f"r{k}"
            work.mkdir()
            r = one_run(scenario, args.duration, noise, work)
            gaps.append(float(r["gap_max"]))  # type: ignore[arg-type]
            lines.append(
                f"| {k + 1} | {r['t_end']:.2f} | {r['gap_min']:.4f} / {r['gap_max']:.4f} "
                f"| {r['slot_max']:.4f} | {r['lost']} | {r['rejected']} ({r['reasons']}) "
                f"| {'yes' if r['secure'] else 'no'} | {'yes' if r['converged'] else 'no'} |"
            )
            print(lines[-1], flush=True)
    run = (
        f"Default scenario, noise {'on (as shipped)' if noise else 'off'}, {args.duration:g} s, "
        f"{args.runs} runs; "
    )
    body = [*lines, "", f"Largest final gap over the runs: {max(gaps):.4f} m."]
    text = results_text(
        "`run --distributed` vs `simulate` (benchmarks/bench_distributed_match.py)", run, body
    )
    if args.out is not None:
        args.out.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

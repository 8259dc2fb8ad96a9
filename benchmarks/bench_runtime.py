"""The runtime at fleet size: 1 coordinator, 20 vehicle processes and the plant stand-in (the
robots: every vehicle's exact plant, driven by the vehicles' timed wheel schedules) at δ for
30 s, with TLS + mTLS + access control + message tags, against the same run without security
(same scenario, same machine, one after the other in this one run).

Reports per configuration: the parameter latency (send -> the vehicle's receive callback)
p50/p99 over every vehicle, the schedule latency (a schedule's first switch -> its arrival at
the plant) p50/p99, CPU per process (share of one core over the run window: the coordinator,
the plant, and the vehicles' median and max), messages sent / lost (target 0) / rejected, the
application bytes per vehicle per period (the fleet's payloads incl. tags, schedules and poses
included / vehicles / periods)
and, when the processes run in a network namespace of their own (root, ``ip netns``; the
default where it works), the bytes on that namespace's loopback per vehicle per period (Zenoh
and TLS framing included).

Run::

    python benchmarks/bench_runtime.py [--rows 4] [--columns 5] [--duration 30] [--no-netns]
        [--out FILE]

``--rows`` × ``--columns``: the vehicles' tree (``examples/scenarios/make_tree_100.py``);
``--out``: where the results table (Markdown) is written, default
``<temp dir>/fmpc-bench-runtime.md`` — never into the checkout unless asked (e.g. ``--out
benchmarks/RESULTS_runtime.md``); the table and the figures are printed too. Takes about
3 minutes on 2 cores (two runs of 22 processes; start-up included).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
TICKS = os.sysconf("SC_CLK_TCK")
DEFAULT_OUT = Path(tempfile.gettempdir()) / "fmpc-bench-runtime.md"


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(") ", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / TICKS  # utime + stime


def _lo_tx(ns: str | None) -> int | None:
    if ns is None:
        return None
    out = subprocess.run(
        ["ip", "-n", ns, "-s", "-j", "link", "show", "lo"], capture_output=True, text=True
    )
    if out.returncode != 0:
        return None
    return int(json.loads(out.stdout)[0]["stats64"]["tx"]["bytes"])


def _netns() -> str | None:
    name = f"fmpc-bench{os.getpid()}"
    if shutil.which("ip") is None:
        return None
    if subprocess.run(["ip", "netns", "add", name], capture_output=True).returncode != 0:
        return None
    subprocess.run(["ip", "-n", name, "link", "set", "lo", "up"], check=True)
    return name


def run_once(
    secure: bool, scenario: Path, keys: Path, work: Path, duration: float, ns: str | None
) -> dict[str, Any]:
    """One fleet run; the figures of the module docstring."""
    from formation_mpc.formation.laws import compile_mode_laws
    from formation_mpc.runtime.launch import (
        COORDINATOR_NAME,
        PLANT_NAME,
        Fleet,
        FleetPlan,
        collect,
    )
    from formation_mpc.scenario import load_scenario
    from formation_mpc.scheme.config import SchemeOptions
    from formation_mpc.scheme.coordinator import Scheme

    sc = load_scenario(scenario)
    ids = tuple(sc.tree.ids)
    names = (*ids, COORDINATOR_NAME, PLANT_NAME)
    prefix = {n: ["ip", "netns", "exec", ns] for n in names} if ns else {}
    plan = FleetPlan(
        vehicle_ids=ids, workdir=work, duration=duration, port=7447, scenario_file=scenario,
        keys=keys if secure else None, wait=300.0, prefix=prefix, plant=True,
    )  # fmt: skip
    state = work / "coordinator.state.json"
    with Fleet(plan, env={"OPENBLAS_NUM_THREADS": "1"}) as fleet:
        fleet.start_all()
        end = time.monotonic() + 400.0
        while not state.exists() and time.monotonic() < end:
            time.sleep(0.05)
        if not state.exists():
            raise RuntimeError(
                "the coordinator never started: " + (work / "coordinator.log").read_text()
            )
        time.sleep(1.0)  # the first periods
        pids = {c.name: c.process.pid for c in fleet.children}
        cpu0 = {n: _cpu_s(p) for n, p in pids.items()}
        tx0, w0 = _lo_tx(ns), time.monotonic()
        time.sleep(max(duration - 3.0, 1.0))
        cpu1 = {n: _cpu_s(p) for n, p in pids.items()}
        tx1, w1 = _lo_tx(ns), time.monotonic()
        rc = fleet.wait_coordinator(120.0)
        codes = fleet.stop()
    if rc != 0:
        raise RuntimeError(
            f"coordinator exit {rc}: " + (work / "coordinator.log").read_text()[-2000:]
        )
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, None)
    _result, comm = collect(fleet, sc, Scheme(sc, laws, SchemeOptions.from_scenario(sc)))
    wall = w1 - w0
    share = {
        n: (cpu1[n] - cpu0[n]) / wall
        for n in pids
        if cpu0.get(n) is not None and cpu1.get(n) is not None
    }
    veh = [share[v] for v in ids if v in share]
    coord = json.loads(fleet.reports(COORDINATOR_NAME)[0].read_text())
    periods = int(coord["periods"])
    vehicles = [json.loads(fleet.reports(v)[0].read_text()) for v in ids]
    n = len(ids)
    tag = (lambda k: 8 + 18 * k) if secure else (lambda k: 0)
    children = {
        v: sum(1 for j in range(n) if sc.tree.parent_index[j] == i) for i, v in enumerate(ids)
    }
    app = int(coord["messages"]) * (140 + tag(n))
    app += sum(int(r["sent"]) * (80 + tag(1 + children[r["vehicle"]])) for r in vehicles)
    plant = json.loads(fleet.reports(PLANT_NAME)[0].read_text())
    app += sum(int(r["plant_link"]["schedules_sent"]) * (236 + tag(1)) for r in vehicles)
    app += int(plant["sent"]) * (80 + tag(1))
    periods_window = wall / sc.trajectory.delta
    return {
        "secure": secure,
        "vehicles": n,
        "periods": periods,
        "exit_codes_ok": set(codes.values()) == {0},
        "latency_ms_p50": comm["param_latency_ms_p50"],
        "latency_ms_p99": comm["param_latency_ms_p99"],
        "cpu_coordinator": share.get(COORDINATOR_NAME),
        "cpu_plant": share.get(PLANT_NAME),
        "schedule_latency_ms_p50": plant["schedule_latency_ms_p50"],
        "schedule_latency_ms_p99": plant["schedule_latency_ms_p99"],
        "cpu_vehicle_median": statistics.median(veh) if veh else None,
        "cpu_vehicle_max": max(veh) if veh else None,
        "messages_sent": comm["messages_sent"],
        "messages_lost": comm["messages_lost"],
        "messages_superseded_params": comm["messages_superseded_params"],
        "messages_superseded_states": comm["messages_superseded_states"],
        "schedules_per_vehicle_per_s": comm["messages_sent_schedules"] / n / duration,
        "messages_rejected": comm["messages_rejected"],
        "safe_mode_events": comm["safe_mode_events"],
        "late_periods": coord["late_periods"],
        "app_bytes_per_vehicle_per_period": app / n / periods,
        "wire_bytes_per_vehicle_per_period": None
        if tx0 is None or tx1 is None
        else (tx1 - tx0) / n / periods_window,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    ap.add_argument("--rows", type=int, default=4, help="rows of the vehicles' tree")
    ap.add_argument("--columns", type=int, default=5, help="columns of the vehicles' tree")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of each run")
    ap.add_argument("--no-netns", action="store_true", help="not in a network namespace of its own")
    ap.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"results table (default {DEFAULT_OUT})"
    )
    args = ap.parse_args()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from formation_mpc.formation.laws import compile_mode_laws
    from formation_mpc.runtime.keys import init_keys
    from formation_mpc.scenario import load_scenario

    tmp = Path(tempfile.mkdtemp(prefix="fmpc-bench-"))
    ns = None if args.no_netns else _netns()
    try:
        scenario = tmp / "fleet.toml"
        subprocess.run(
            [sys.executable, str(ROOT / "examples" / "scenarios" / "make_tree_100.py"),
             "--out", str(scenario), "--rows", str(args.rows), "--columns", str(args.columns)],
            check=True, capture_output=True,
        )  # fmt: skip
        sc = load_scenario(scenario)
        compile_mode_laws(sc.formation, sc.trajectory.alpha, None)  # the processes only load
        keys = tmp / "keys"
        init_keys(keys, sc.tree.ids)
        rows = [
            run_once(secure, scenario, keys, tmp / f"run-{secure}", args.duration, ns)
            for secure in (True, False)
        ]
    finally:
        if ns is not None:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(rows, indent=2))
    lines = [
        f"# bench_runtime: 1 coordinator + {rows[0]['vehicles']} vehicles + the plant stand-in,"
        f" {args.duration:.0f} s at δ, loopback{' (own network namespace)' if ns else ''}",
        "",
        "| security | latency p50 / p99 (ms) | schedule latency p50 / p99 (ms) "
        "| CPU coordinator | CPU plant | CPU vehicle median / max "
        "| sent | lost | rejected | app B / vehicle / period | wire B / vehicle / period "
        "| late periods |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        wire = r["wire_bytes_per_vehicle_per_period"]
        lines.append(
            f"| {'TLS + mTLS + ACL + tags' if r['secure'] else 'none'} "
            f"| {r['latency_ms_p50']:.2f} / {r['latency_ms_p99']:.2f} "
            f"| {r['schedule_latency_ms_p50']:.2f} / {r['schedule_latency_ms_p99']:.2f} "
            f"| {100 * r['cpu_coordinator']:.1f}% | {100 * r['cpu_plant']:.1f}% "
            f"| {100 * r['cpu_vehicle_median']:.1f}% / {100 * r['cpu_vehicle_max']:.1f}% "
            f"| {r['messages_sent']} | {r['messages_lost']} "
            f"| {sum(r['messages_rejected'].values())} "
            f"| {r['app_bytes_per_vehicle_per_period']:.0f} "
            f"| {'—' if wire is None else f'{wire:.0f}'} | {r['late_periods']} |"
        )
    text = "\n".join(lines) + "\n"
    args.out.write_text(text, encoding="utf-8")
    print(text)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()

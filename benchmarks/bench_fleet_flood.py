"""A keyed fleet started under a connection flood: how much later does it start, does it converge?

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_fleet_flood.py [--runs 3] [--connects 1200]
        [--out RESULTS.md]

Each repeat runs the default scenario as ``formation-mpc run --distributed --port P`` (keyed: the
run's own keys, TLS + mTLS) twice, in turn: once quietly, once while an outsider opens
``--connects`` TCP connections to ``P`` and closes them at once, spread over about one second,
starting the moment the coordinator claims the port (its ready file says ``listening``) — the
moment the plant and the vehicles connect. Reported per run: the start-up time (launch to the
coordinator's ``started``: every vehicle heard), its excess over the quiet run of the same
repeat, the outsider's connections made, convergence, the final slot error and the messages
lost. Medians over the repeats. The per-session figures (one valid peer against a flood, old
against new transport limits) are ``benchmarks/bench_connect_flood.py``'s.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from formation_mpc.runtime.launch import free_port
from formation_mpc.runtime.lifetime import WORKDIR_PREFIX

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import results_text


def flood(port: int, n: int, seconds: float) -> int:
    """``n`` TCP connect + close to 127.0.0.1:``port`` spread over ``seconds``; how many
    connected."""
    made = 0
    t0 = time.monotonic()
    for i in range(n):
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                made += 1
        except OSError:
            pass
        lag = t0 + seconds * (i + 1) / n - time.monotonic()
        if lag > 0:
            time.sleep(lag)
    return made


def one_run(work: Path, connects: int) -> dict[str, float | int | bool | str]:
    """One ``run --distributed``; with ``connects`` > 0 the flood at the coordinator's start."""
    tmp = work / "tmp"
    tmp.mkdir(parents=True)
    port = free_port()
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "TMPDIR": str(tmp)}
    cmd = [sys.executable, "-m", "formation_mpc.cli", "run", "--distributed", "--out",
           str(work / "out"), "--port", str(port), "--json", "--wait", "120"]  # fmt: skip
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stages: dict[str, float] = {}
    made: list[int] = []
    flooder: threading.Thread | None = None
    while proc.poll() is None and "started" not in stages:
        for ready in tmp.glob(f"{WORKDIR_PREFIX}*/coordinator.ready"):
            try:
                stage = json.loads(ready.read_text())["stage"]
            except (OSError, ValueError, KeyError):
                continue
            stages.setdefault("listening", time.monotonic() - t0)
            if stage == "started":
                stages["started"] = time.monotonic() - t0
        if "listening" in stages and connects > 0 and flooder is None:
            flooder = threading.Thread(target=lambda: made.append(flood(port, connects, 1.0)))
            flooder.start()
        time.sleep(0.02)
    out, err = proc.communicate(timeout=600)
    if flooder is not None:
        flooder.join()
    if proc.returncode != 0:  # a fleet that did not start: its one line is the result
        return {
            "start_s": float("nan"), "connected": made[0] if made else 0, "converged": False,
            "slot": float("nan"), "lost": -1, "error": err.strip().splitlines()[-1][:300],
        }  # fmt: skip
    m = json.loads(out)
    return {
        "start_s": stages.get("started", float("nan")),
        "connected": made[0] if made else 0,
        "converged": bool(m["converged"]),
        "slot": float(m["final_slot_error_max"]),
        "lost": int(m["messages_lost"]),
        "error": "",
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--connects", type=int, default=1200)
    ap.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = ap.parse_args(argv)
    lines = [
        "| repeat | flood | connections made | start-up [s] | excess over quiet [s] "
        "| converged | final slot error [m] | lost |",
        "|---|---|---|---|---|---|---|---|",
    ]
    excess: list[float] = []
    with tempfile.TemporaryDirectory(prefix="fmpc-flood-") as tmp:
        for k in range(args.runs):
            quiet = one_run(Path(tmp) / f"q{k}", 0)
            loud = one_run(Path(tmp) / f"f{k}", args.connects)
            excess.append(float(loud["start_s"]) - float(quiet["start_s"]))
            for name, r in (("none", quiet), (f"{args.connects} connects", loud)):
                extra = f"{excess[-1]:.2f}" if r is loud else "–"
                lines.append(
                    f"| {k + 1} | {name} | {r['connected']} | {r['start_s']:.2f} | {extra} "
                    f"| {'yes' if r['converged'] else 'no'} | {r['slot']:.4f} | {r['lost']} |"
                )
                if r["error"]:
                    lines.append(f"|  | did not start: `{r['error']}` |  |  |  |  |  |  |")
                print(lines[-1], flush=True)
    med = statistics.median(excess)  # nan where a flooded fleet did not start at all
    body = [*lines, "", f"Median start-up excess under the flood: {med:.2f} s (nan: none started)."]
    run = f"default scenario, keyed, {args.runs} repeats of quiet + flooded; "
    text = results_text("A keyed fleet started under a connection flood", run, body)
    if args.out is not None:
        args.out.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

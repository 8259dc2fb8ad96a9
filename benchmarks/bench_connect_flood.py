"""How long a burst of unauthenticated TCP connections keeps a valid peer out of a keyed fleet.

One command: ``python benchmarks/bench_connect_flood.py [--repeats N] [--cap S]``. A keyed
listener (the coordinator's TLS + mTLS + access control settings, in this process) is flooded
from a thread with 1,200 raw TCP connect+close in about 1 s (``close``), or 600 connections held
open for 1 s and then closed (``hold``); then a valid TLS peer (v1's keys) opens a session and
puts once every 20 ms until the listener's subscriber has one: the time from its open to that
delivery (capped at ``--cap`` s) is the lockout. ``old`` is the Zenoh defaults (as before
issue 18), ``new`` is ``ZenohSettings.config_entries()`` now. Medians over the repeats; writes
benchmarks/RESULTS_connect_flood.md.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from _results import results_text
from formation_mpc.runtime.keys import init_keys, tls_files
from formation_mpc.runtime.launch import free_port
from formation_mpc.runtime.security import access_control
from formation_mpc.runtime.zenoh_config import FLOOD_DEFAULTS, ZenohSettings

NOTE = [
    "",
    "Both settings lock a valid peer out for about 0.1 s per unauthenticated connection:",
    "Zenoh 1.10's TLS listener (zenoh-link-tls `accept_task`) sleeps `TLS_ACCEPT_THROTTLE_TIME`",
    "= 100 ms, fixed at build time, after every failed handshake, in its only accept loop. No",
    "configuration option reaches it; the fix is upstream (throttle only on the listener's own",
    "errors) or in front of the port (a per-source SYN rate limit; docs/security.md).",
]
OUT = Path(__file__).with_name("RESULTS_connect_flood.md")
IDS = ("coordinator", "v1", "plant")
KEY = "formation/bench/vehicle/v1/state"  # v1 may put it, the coordinator receives it


def config(settings: ZenohSettings, old: bool) -> Any:
    """``settings``' Zenoh config; ``old``: with Zenoh's defaults for the flood limits."""
    entries = settings.config_entries()
    if old:
        entries.update(FLOOD_DEFAULTS)
        entries["listen/endpoints"] = json.dumps(settings.listen_endpoints)
    c = zenoh.Config()
    for k, v in entries.items():
        c.insert_json5(k, v)
    return c


def flood(port: int, mode: str, n: int, seconds: float = 1.0) -> float:
    """``n`` connect+close (``close``) or held-then-closed (``hold``) connections in ~1 s."""
    held: list[socket.socket] = []
    t0 = time.monotonic()
    for i in range(n):
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        except OSError:
            continue
        if mode == "close":
            s.close()
        else:
            held.append(s)
        pause = t0 + (i + 1) * seconds / n - time.monotonic()
        if pause > 0:
            time.sleep(pause)
    if mode == "hold":
        time.sleep(max(0.0, t0 + seconds - time.monotonic()))
        for s in held:
            s.close()
    return time.monotonic() - t0


def lockout(keys: Path, mode: str, n: int, old: bool, cap: float) -> float:
    """Seconds from a valid peer's open, after the flood, to its first delivered put."""
    acl = access_control(IDS)
    port = free_port()
    lst = ZenohSettings(listen_ports=(port,), tls=tls_files(keys, "coordinator"), acl=acl)
    rx = zenoh.open(config(lst, old))
    got = threading.Event()
    sub = rx.declare_subscriber(KEY, lambda _s: got.set())
    try:
        worker = threading.Thread(target=flood, args=(port, mode, n))
        worker.start()
        worker.join()
        t0 = time.monotonic()
        peer = ZenohSettings(connect_ports=(port,), tls=tls_files(keys, "v1"), acl=acl)
        tx = zenoh.open(config(peer, old))
        try:
            while not got.is_set() and time.monotonic() - t0 < cap:
                tx.put(KEY, b"x")
                got.wait(0.02)
            return min(time.monotonic() - t0, cap)
        finally:
            tx.close()
    finally:
        sub.undeclare()
        rx.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cap", type=float, default=180.0)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        keys = Path(tmp) / "keys"
        init_keys(keys, ["v1"])
        for mode, n in (("none", 0), ("close", 1200), ("hold", 600)):
            for old in (True, False):
                runs = [
                    lockout(keys, "close" if mode == "none" else mode, n, old, args.cap)
                    for _ in range(args.repeats)
                ]
                rows.append((mode, n, "old" if old else "new", runs))
                print(mode, n, "old" if old else "new", [f"{r:.2f}" for r in runs], flush=True)
    body = [
        "A valid TLS peer's time from its session open to its first delivered put at a keyed",
        "listener, after a burst of unauthenticated TCP connections in about 1 s (`close`:",
        "connect then close; `hold`: held open for 1 s, then closed). `old`: Zenoh's defaults;",
        "`new`: `ZenohSettings.config_entries()` (" + ", ".join(sorted(FLOOD_DEFAULTS)) + "; and",
        f"the listen endpoints' `tls_handshake_timeout_ms`). Capped at {args.cap:.0f} s.",
        "",
        "| flood | connections | settings | median (s) | runs (s) |",
        "|---|---:|---|---:|---|",
    ]
    for mode, n, which, runs in rows:
        cells = ", ".join(f"{r:.2f}" for r in runs)
        body.append(f"| {mode} | {n} | {which} | {statistics.median(runs):.2f} | {cells} |")
    body += NOTE
    run = f"`python benchmarks/bench_connect_flood.py --repeats {args.repeats}`. "
    OUT.write_text(results_text("Connection floods at a keyed listener", run, body))
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()

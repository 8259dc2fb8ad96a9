"""Across hosts: the coordinator and the vehicles in two network namespaces the test creates
itself (``ip netns``, one veth pair, addresses only on those veths), with the fleet's keys
(Zenoh TLS with mutual authentication, access control, message tags).

Everything the test creates (namespaces, the veth pair) is deleted at the end, also on a
failure. Skipped with the reason where ``ip netns`` is refused (no root, no iproute2).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import REALTIME
from formation_mpc.formation.laws import compile_mode_laws
from formation_mpc.runtime.keys import init_keys
from formation_mpc.runtime.launch import COORDINATOR_NAME, Fleet, FleetPlan, collect
from formation_mpc.scenario import default_scenario
from formation_mpc.scheme.config import SchemeOptions
from formation_mpc.scheme.coordinator import Scheme
from formation_mpc.simulation import simulate
from formation_mpc.simulation.metrics import compute_metrics

HOST_C, HOST_V = "10.231.7.1", "10.231.7.2"


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture
def two_hosts() -> Iterator[tuple[str, str]]:
    """Namespaces ``(coordinator's, vehicles')`` joined by a veth pair, 10.231.7.1/.2/24."""
    if shutil.which("ip") is None:
        pytest.skip("iproute2 ('ip') is not installed")
    tag = f"{os.getpid() % 100000}"
    ns_c, ns_v = f"fmpc-c{tag}", f"fmpc-v{tag}"
    probe = _ip("netns", "add", ns_c)
    if probe.returncode != 0:
        pytest.skip(f"'ip netns add' refused here: {probe.stderr.strip()}")
    try:
        steps = [
            ("netns", "add", ns_v),
            ("link", "add", f"fc{tag}", "type", "veth", "peer", "name", f"fv{tag}"),
            ("link", "set", f"fc{tag}", "netns", ns_c),
            ("link", "set", f"fv{tag}", "netns", ns_v),
            ("-n", ns_c, "addr", "add", f"{HOST_C}/24", "dev", f"fc{tag}"),
            ("-n", ns_v, "addr", "add", f"{HOST_V}/24", "dev", f"fv{tag}"),
            ("-n", ns_c, "link", "set", f"fc{tag}", "up"),
            ("-n", ns_v, "link", "set", f"fv{tag}", "up"),
            ("-n", ns_c, "link", "set", "lo", "up"),
            ("-n", ns_v, "link", "set", "lo", "up"),
        ]
        for step in steps:
            done = _ip(*step)
            assert done.returncode == 0, (step, done.stderr)
        yield ns_c, ns_v
    finally:
        for ns in (ns_c, ns_v):  # deleting a namespace deletes its end of the veth pair
            _ip("netns", "del", ns)
        assert not ({ns_c, ns_v} & set(_ip("netns", "list").stdout.split()))


@pytest.mark.slow
def test_coordinator_and_vehicles_on_two_hosts_with_keys(
    two_hosts: tuple[str, str], tmp_path: Path
) -> None:
    """The default scenario (disturbances off) with the coordinator and the plant stand-in in
    one namespace and the five vehicles in another, over TLS + mTLS + access control + tags:
    every message authenticated (0 rejected, 0 lost), the parents' states reach their children
    and the wheel schedules and poses cross the link, and until the reference's arrival the
    fleet (the plant's true poses) follows the in-process simulation."""
    ns_c, ns_v = two_hosts
    sc = replace(default_scenario(), wheel_noise_std=0.0, measurement_noise_std=0.0)
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, None)
    keys = tmp_path / "keys"
    init_keys(keys, sc.tree.ids)
    exec_in = {
        COORDINATOR_NAME: ["ip", "netns", "exec", ns_c],
        "plant": ["ip", "netns", "exec", ns_c],
    }
    extra: dict[str, list[str]] = {"plant": ["--no-noise", "--listen", HOST_C]}
    for vid in sc.tree.ids:
        exec_in[vid] = ["ip", "netns", "exec", ns_v]
        extra[vid] = ["--no-noise", "--listen", HOST_V]
    plan = FleetPlan(
        vehicle_ids=tuple(sc.tree.ids), workdir=tmp_path / "work", duration=5.0, port=7447,
        host=HOST_C, keys=keys, wait=90.0, extra=extra, plant=True,
        prefix={name: [*argv, *REALTIME] for name, argv in exec_in.items()},
    )  # fmt: skip
    with Fleet(plan, env={"OPENBLAS_NUM_THREADS": "1"}) as fleet:
        fleet.start_all()
        rc = fleet.wait_coordinator(240.0)
        codes = fleet.stop()
    log = (plan.workdir / "coordinator.log").read_text(errors="replace")
    assert rc == 0, log[-2000:]
    assert set(codes.values()) == {0}, codes
    scheme = Scheme(sc, laws, SchemeOptions.from_scenario(sc))
    result, comm = collect(fleet, sc, scheme)
    assert comm["messages_lost"] == 0, comm
    assert comm["messages_rejected"] == {}, comm
    assert comm["stale_events"] == 0
    coord = json.loads(fleet.reports(COORDINATOR_NAME)[0].read_text())
    assert coord["missing_at_start"] == []
    for vid in sc.tree.ids:
        rep = json.loads(fleet.reports(vid)[0].read_text())
        assert rep["accepted"] > 0 and rep["gate_rejected"] == {}
        assert rep["no_parent"] == 0  # l2 and r2 got l1's and r1's states over the veth
        link = rep["plant_link"]  # the plant's poses reached every vehicle over the veth
        assert link["pose_seqs"] and link["pose_gate_rejected"] == {} and link["lost_events"] == 0
    (plant,) = [json.loads(p.read_text()) for p in fleet.reports("plant")]
    assert plant["gate_rejected"] == {} and plant["rejected"] == {}
    # every vehicle's schedules arrived (sent when its wheels change and renewed every half
    # horizon, 0.1 s, while it drives: over 2 s of driving at least 20)
    assert min(plant["schedules_applied"].values()) > 20
    sim = simulate(sc, laws=laws, duration=5.0)
    arrival = next(e.time for e in sim.events if e.kind == "arrived")
    k_sim = int(np.argmin(np.abs(sim.times - arrival)))
    k_run = int(np.argmin(np.abs(result.times - arrival)))
    gaps = np.hypot(*(result.poses[k_run, :2] - sim.poses[k_sim, :2]))
    assert float(gaps.max()) < 0.05, gaps
    assert compute_metrics(result).min_separation > 2 * sc.vehicle_radius
    print("two hosts:", json.dumps(comm), "gaps at arrival:", np.round(gaps, 4).tolist())


def test_non_loopback_listen_without_keys_is_refused() -> None:
    """No silent insecure mode: another interface needs --keys (one line, exit 2)."""
    proc = subprocess.run(
        [sys.executable, "-m", "formation_mpc.cli", "coordinator", "--listen", "0.0.0.0",
         "--insecure", "--wait", "0", "--duration", "1"],
        capture_output=True, text=True, timeout=120,
        env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1, proc.stderr
    assert "is not loopback: other interfaces need --keys" in proc.stderr

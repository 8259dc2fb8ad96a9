"""``formation-mpc run --distributed`` and the fault matrix, with real processes on loopback.

Every run is bounded (a wall-clock timeout on every wait, SIGTERM then SIGKILL on the way out)
and checks that no process it started is left. Figures are asserted against independent
references: the in-process simulation (``formation_mpc.simulation``, another code path) for the
final poses, the geometry (2 × vehicle radius) for collisions, the wheel limit for how far a
frozen vehicle may move.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import REALTIME, realtime_prefix
from formation_mpc.errors import InputError
from formation_mpc.formation.laws import compile_mode_laws
from formation_mpc.runtime.bus import wait_for
from formation_mpc.runtime.launch import (
    COORDINATOR_NAME,
    PLANT_NAME,
    Fleet,
    FleetPlan,
    collect,
    free_port,
)
from formation_mpc.scenario import default_scenario
from formation_mpc.scheme.config import SchemeOptions
from formation_mpc.scheme.coordinator import Scheme
from formation_mpc.simulation import simulate
from formation_mpc.simulation.metrics import compute_metrics

pytestmark = [
    pytest.mark.skipif(sys.platform != "linux", reason="process control is POSIX/Linux"),
    pytest.mark.slow,  # real fleets of processes in real time
]

ENV = {"OPENBLAS_NUM_THREADS": "1"}


def _alive_with(marker: str) -> list[int]:
    """PIDs of live processes whose command line holds ``marker`` (orphan check)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().split(") ", 1)[1][0]
        except (OSError, IndexError):
            continue
        if marker in cmd and "formation_mpc" in cmd and state != "Z":
            out.append(int(d.name))
    return out


def _with_port(port: int) -> list[int]:
    """PIDs of live formation_mpc processes of the run on ``port`` (launcher, coordinator
    ``--port P``, vehicles ``--connect HOST:P``)."""
    return sorted({*_alive_with(f" {port} "), *_alive_with(f":{port} ")})


def _poses_at(csv_path: Path, t: float) -> dict[str, np.ndarray]:
    """Every vehicle's position at the recorded instant nearest ``t`` (the run's record)."""
    rows = list(csv.DictReader(csv_path.open(encoding="utf-8")))
    times = np.unique([float(r["t"]) for r in rows])
    t_near = float(times[np.argmin(np.abs(times - t))])
    return {
        r["vehicle"]: np.array([float(r["x"]), float(r["y"])])
        for r in rows
        if float(r["t"]) == t_near
    }


@pytest.mark.parametrize("evaluation", ["reference", "own"])
def test_run_distributed_matches_the_simulation(tmp_path: Path, evaluation: str) -> None:
    """The default scenario (disturbances off: both sides deterministic, its first 10 s: the
    docking step is over by 6.2 s) as 6 processes follows the in-process simulation to 0.05 m
    up to the reference's arrival and ends within 0.05 m of its final poses, 0 messages lost;
    with k^A at the reference's state (default) and at each vehicle's own state ("own").

    It compares the control loop with the simulation, so it runs ``--insecure`` (plain, as it
    always did): with the keyed default the TLS latency (parameter p99 75 vs 52 ms plain,
    BENCHMARKS.md) enters the comparison, and a quiet CI run once saw 0.053 m at the arrival.
    The keyed default's own figures: ``benchmarks/bench_distributed_match.py`` (10 keyed runs:
    0 lost, 0 rejected, final gap 0.010-0.049 m with noise) and
    ``test_launch_safety.py::test_a_second_fleet_on_a_taken_port_starts_nothing``."""
    from formation_mpc.scenario import load_scenario
    from formation_mpc.scenario.dump import scenario_to_toml

    text = scenario_to_toml(default_scenario())
    assert text.count('evaluation = "reference"') == 1
    scenario = tmp_path / "scenario.toml"
    own = text.replace('evaluation = "reference"', f'evaluation = "{evaluation}"')
    scenario.write_text(own, encoding="utf-8")
    sc = replace(load_scenario(scenario), wheel_noise_std=0.0, measurement_noise_std=0.0)
    assert sc.evaluation == evaluation
    port = free_port()
    out = tmp_path / "run"
    proc = subprocess.run(
        [*REALTIME, sys.executable, "-m", "formation_mpc.cli", "run", "--distributed",
         str(scenario), "--insecure", "--no-noise", "--out", str(out), "--json",
         "--port", str(port), "--wait", "90", "--duration", "10"],
        env={**os.environ, **ENV}, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    metrics = json.loads(proc.stdout)
    assert _with_port(port) == []  # nothing left running
    assert set(metrics["exit_codes"].values()) == {0}
    sim = simulate(sc, duration=10.0)
    ref_keys = set(compute_metrics(sim).to_dict())
    assert ref_keys <= set(metrics)  # the same metrics.json as simulate, plus the counts
    for key in ("messages_sent", "messages_lost", "messages_rejected", "param_latency_ms_p50",
                "param_latency_ms_p99", "safe_mode_events", "stale_events"):  # fmt: skip
        assert key in metrics
    # up to the reference's arrival (the formation phase) the processes follow the simulation
    arrival = next(e.time for e in sim.events if e.kind == "arrived")
    at_arrival = _poses_at(out / "trajectories.csv", arrival)
    k = int(np.argmin(np.abs(sim.times - arrival)))
    gaps = {
        vid: float(np.hypot(*(at_arrival[vid] - sim.poses[k, :2, i])))
        for i, vid in enumerate(sim.vehicle_ids)
    }
    assert max(gaps.values()) < 0.05, gaps
    # at the end every vehicle of both runs is docked at the foot of the perpendicular from
    # its slot onto its heading (the docking stop: docs/simulation.md, "Docking"), 0.05 m apart
    final = _poses_at(out / "trajectories.csv", 10.0)
    final_gaps = {
        vid: float(np.hypot(*(final[vid] - sim.poses[-1, :2, i])))
        for i, vid in enumerate(sim.vehicle_ids)
    }
    assert max(final_gaps.values()) < 0.05, final_gaps
    print("gaps at arrival:", gaps, "final:", final_gaps)
    assert metrics["messages_lost"] == 0
    assert metrics["messages_rejected"] == {}
    # (safe_mode_events is reported, not asserted: a coordinator stalled > 0.3 s by a loaded
    # machine stops the fleet for a moment, as designed)
    assert metrics["converged"] is True
    assert json.loads((out / "metrics.json").read_text())["messages_lost"] == 0
    # the same number of trajectory solves before the arrival as simulated
    assert metrics["trajectory_solves"] == int(np.count_nonzero(~sim.trajectory_arrived))


def test_run_refuses_a_foreign_out_folder_and_unsupported_scenarios(tmp_path: Path) -> None:
    from formation_mpc.cli.run import run

    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match=r"did not write"):
        run(None, distributed=True, out=foreign)
    assert (foreign / "notes.txt").read_text() == "keep me"
    with pytest.raises(InputError, match=r"^--distributed"):
        run(None, distributed=False, out=tmp_path / "x")
    body = tmp_path / "body.toml"
    from formation_mpc.scenario.dump import scenario_to_toml

    sc = default_scenario()
    text = scenario_to_toml(sc)
    body.write_text(text.replace('geometry = "world"', 'geometry = "body"'))
    assert 'geometry = "body"' in body.read_text()
    with pytest.raises(InputError) as exc:
        run(body, distributed=True, out=tmp_path / "y")
    assert exc.value.field == "scenario.geometry"
    assert not (tmp_path / "y").exists()


def _fleet_run(
    tmp_path: Path, duration: float, extra: dict[str, list[str]] | None = None
) -> tuple[Fleet, FleetPlan]:
    sc = default_scenario()
    names = (*sc.tree.ids, COORDINATOR_NAME, PLANT_NAME)
    plan = FleetPlan(
        vehicle_ids=tuple(sc.tree.ids), workdir=tmp_path / "work", duration=duration,
        port=free_port(), wait=90.0, kill_after=5.0, extra=extra or {}, plant=True,
        prefix=realtime_prefix(names),
    )  # fmt: skip
    return Fleet(plan, env=ENV), plan


def _collect(fleet: Fleet, duration: float | None = None) -> tuple[Any, dict[str, Any]]:
    sc = default_scenario()
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, None)
    scheme = Scheme(sc, laws, SchemeOptions.from_scenario(sc))
    result, comm = collect(fleet, sc, scheme, duration=duration)
    return compute_metrics(result).to_dict(), comm


def test_ten_percent_loss_in_both_directions(tmp_path: Path) -> None:
    """10% of the messages dropped on receipt and 10% on sending, in every process: the fleet
    still arrives, nobody collides, and the drops are counted (not as network loss).

    20 s of run: every fleet hold (a process stalled > ``lost_after`` by a loaded machine stops
    the fleet, as designed) lengthens the manoeuvre; on this machine with two busy cores beside
    it the fleet arrived at 7.9-9.5 s, and a CI run with 10 s once ended mid-docking (0.199 m)."""
    sc = default_scenario()
    compile_mode_laws(sc.formation, sc.trajectory.alpha, None)  # the processes load, not build
    loss = ["--loss", "0.1", "0.1"]
    fleet, plan = _fleet_run(
        tmp_path, 20.0, {name: loss for name in (*sc.tree.ids, COORDINATOR_NAME, PLANT_NAME)}
    )
    with fleet:
        fleet.start_all()
        rc = fleet.wait_coordinator(240.0)
        time.sleep(0.3)
        codes = fleet.stop()
    assert rc == 0
    assert set(codes.values()) == {0}
    assert _alive_with(str(plan.workdir)) == []
    metrics, comm = _collect(fleet)
    n = comm["messages_sent"]
    dropped = comm["messages_dropped_injected"]
    # ~19% of the sent messages (out 10%, then in 10% of each copy); wide bounds, not a timing
    assert 0.05 * n < dropped < 0.6 * n, comm
    assert comm["messages_lost"] == 0, comm
    assert metrics["min_separation"] > 2 * sc.vehicle_radius
    assert metrics["final_slot_error_max"] <= sc.slot_tolerance, metrics
    assert metrics["converged"] is True, metrics
    shown = {**comm, **{k: metrics[k] for k in ("min_separation", "time_to_target_s")}}
    print("loss 10%:", json.dumps(shown))


def test_fault_matrix_kill_restart_and_freeze(tmp_path: Path) -> None:
    """kill -9 + restart of the coordinator (it resumes from its checkpoint), SIGSTOP of r1
    for 2 s (its child r2 loses its parent; r1's robot, in the plant stand-in, runs out its
    last wheel schedule and stands: it moves at most top speed × the schedule's horizon),
    kill -9 + restart of l1 (it comes back at its true pose, the plant's): while a vehicle is
    lost the fleet stands (the coordinator's hold), so nobody drives into it; everybody ends in
    their slot, nobody collides, the events are counted."""
    sc = default_scenario()
    compile_mode_laws(sc.formation, sc.trajectory.alpha, None)
    fleet, plan = _fleet_run(tmp_path, 15.0)
    state = plan.workdir / "coordinator.state.json"
    with fleet:
        fleet.start_all()
        assert wait_for(state.exists, 120.0, poll=0.05)
        time.sleep(1.0)  # mid-manoeuvre
        fleet.kill9(COORDINATOR_NAME)
        killed_at = time.time()
        fleet.start(COORDINATOR_NAME, ["--duration", "20"])
        # the new coordinator is running once it rewrote its checkpoint
        assert wait_for(lambda: state.stat().st_mtime > killed_at + 0.5, 120.0, poll=0.05)
        time.sleep(0.5)
        fleet.signal("r1", signal.SIGSTOP)
        frozen_at = time.time()
        time.sleep(2.0)
        fleet.signal("r1", signal.SIGCONT)
        time.sleep(1.0)
        fleet.kill9("l1")
        fleet.start("l1")
        rc = fleet.wait_coordinator(240.0)
        time.sleep(0.3)
        codes = fleet.stop()
    assert rc == 0
    assert codes["coordinator"] == 0 and codes["l1"] == 0 and codes["r1"] == 0
    assert _alive_with(str(plan.workdir)) == []
    coords = [json.loads(p.read_text()) for p in fleet.reports(COORDINATOR_NAME)]
    assert len(coords) == 1 and coords[0]["resumed"] is True  # the killed one wrote nothing
    t0 = coords[0]["t_start"]
    assert t0 < coords[0]["log"]["sample_times"][0] - 1.0  # the killed one's start, kept
    t_end = coords[0]["log"]["sample_times"][-1] + default_scenario().trajectory.delta
    metrics, comm = _collect(fleet, duration=t_end - t0)
    # r1 frozen: its robot (the plant's true pose) between r1's last tick before the freeze
    # and its first after moved at most 2 m/s (|u| <= 1) for the schedule's horizon (0.2 s;
    # plus a tick) -- not the 2 s of the freeze -- and stood still from then on
    r1 = json.loads(fleet.reports("r1")[0].read_text())
    times = np.asarray(r1["times"])
    gap = int(np.argmax(np.diff(times)))
    assert times[gap] < frozen_at + 0.1 < times[gap + 1]
    (plant,) = [json.loads(p.read_text()) for p in fleet.reports(PLANT_NAME)]
    pt = np.asarray(plant["times"])
    true_r1 = np.asarray(plant["poses"]["r1"])
    during = np.flatnonzero((pt >= times[gap]) & (pt <= times[gap + 1]))
    assert during.size > 50  # the plant went on ticking through the 2 s freeze
    moved = float(np.hypot(*(true_r1[during[-1], :2] - true_r1[during[0], :2])))
    assert moved <= 2.0 * (0.2 + 0.02), moved
    standing = during[pt[during] > times[gap] + 0.2 + 0.02]
    assert standing.size > 40
    assert np.ptp(true_r1[standing], axis=0).max() == 0.0  # the watchdog: it stands
    assert r1["safe_mode"][gap + 1] is True
    # l1 restarted: its first state is the plant's true pose (measurement noise 0.002 m)
    l1_new = json.loads(fleet.reports("l1")[-1].read_text())
    t_back = l1_new["times"][0]
    k_back = int(np.searchsorted(pt, t_back))
    start_err = np.hypot(*(np.asarray(l1_new["poses"][0][:2]) - plant["poses"]["l1"][k_back][:2]))
    assert start_err < 0.05, start_err
    assert plant["rejected"] == {} and plant["gate_rejected"] == {}
    # r1 frozen and l1 killed: their children lost their parent, the coordinator lost each
    # of them (and held the fleet still until they were back); the coordinator's loss
    # stopped everybody (hold expired)
    # r1's 2 s freeze is always seen (>> lost_after 0.25 s + a period); l1's restart may be
    # back before a period finds it silent for lost_after (a bundled vehicle restarts in about
    # 0.5 s; CI saw 1 lost event once), so its restart is asserted by its new epoch instead
    assert coords[0]["lost_events"] >= 1  # (a process starved > 0.25 s by load adds one)
    assert coords[0]["holds"] >= 1
    assert comm["stale_events"] >= 4
    # while the coordinator was gone every vehicle stood in safe mode: checked per vehicle on
    # the ticks of each full report (l1's killed incarnation left only its trace), from the
    # hold's end after the kill to the restarted coordinator's first period. (An aggregate
    # safe_mode_events >= 5 here relied on an extra event of r1's or l1's: CI saw 4 twice.)
    gone = (killed_at + 0.3 + 0.1, coords[0]["log"]["sample_times"][0] - 0.1)
    assert gone[1] - gone[0] > 0.5  # the restart took longer than the hold
    for vid in ("lead", "r1", "l2", "r2"):
        rep = json.loads(fleet.reports(vid)[0].read_text())
        t_v, safe_v = np.asarray(rep["times"]), np.asarray(rep["safe_mode"], dtype=bool)
        during_gone = (t_v > gone[0]) & (t_v < gone[1])
        assert during_gone.sum() > 10 and safe_v[during_gone].all(), vid
    assert comm["safe_mode_events"] >= len(sc.tree.ids) - 1
    assert coords[0]["restarts"]["l1"] == 1
    assert metrics["min_separation"] > 2 * sc.vehicle_radius
    assert metrics["final_slot_error_max"] <= sc.slot_tolerance, metrics
    print(
        "fault matrix:",
        json.dumps(
            {
                **comm,
                "min_separation": metrics["min_separation"],
                "final_slot_error_max": metrics["final_slot_error_max"],
            }
        ),
    )


def test_fleet_stop_escalates_to_sigkill_and_leaves_nothing(tmp_path: Path) -> None:
    """A process that ignores SIGTERM (and the child it forked, same process group) is
    SIGKILLed after ``kill_after``; every PID the fleet started is gone afterwards."""
    stubborn = (
        "import os, signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
        "os.fork() or None; time.sleep(120)"
    )
    marker = f"fmpc-stubborn-{os.getpid()}"
    plan = FleetPlan(
        vehicle_ids=("v",), workdir=tmp_path, duration=1.0, kill_after=0.5,
        prefix={"v": [sys.executable, "-c", stubborn, marker, "formation_mpc"]},
    )  # fmt: skip
    fleet = Fleet(plan)
    with fleet:
        fleet.start("v")
        assert wait_for(lambda: len(_alive_with(marker)) == 2, 30.0)  # it and its fork
    assert fleet.current("v").returncode == -signal.SIGKILL
    assert _alive_with(marker) == []


def test_message_accounting_against_hand_counted_reports() -> None:
    """``communication`` on reports written by hand: the counts are those of the definitions
    (docs/runtime.md), not of the code that produced real reports."""
    from formation_mpc.runtime.record import communication

    coord = {
        "epoch": 7, "messages": 10, "dropped_out": 1, "dropped_seqs": [4],
        "rejected": {"injected-loss": 2, "bad-mac": 3},
        "state_seqs": {"a": [[1, 0, 9, 7]], "b": [[2, 5, 14, 10]]},
        "log": {"sample_times": [100.0]}, "t_start": 100.0, "lost_events": 1,
    }  # fmt: skip

    def vehicle(
        name: str, seqs: list[list[int]], inj: int, sent: int, out: list[int], epoch: int
    ) -> dict:
        return {
            "vehicle": name, "epoch": epoch, "sent": sent, "dropped_out": len(out),
            "dropped_seqs": out, "param_seqs": seqs,
            "gate_rejected": {"injected-loss": inj, "wrong-sender": 1},
            "parent_gate_rejected": {}, "rejected": {"other-target": 5, "too-old": 2},
            "latency_ms": [1.0, 2.0, 3.0], "parent_stale_events": 1,
            "flags": [1, 0, 0, 1, 0], "times": [99.0, 100.5, 101.0, 101.5, 102.0],
        }  # fmt: skip

    # a: got seqs 0..9 except 4 (dropped at the sender) and one more (lost): 8 of 9 expected
    # b: got 2..9 with one injected drop: 8 - 1 = 7 expected, 7 got
    a = vehicle("a", [[7, 0, 9, 8]], inj=0, sent=10, out=[3], epoch=1)
    b = vehicle("b", [[7, 2, 9, 6]], inj=1, sent=15, out=[], epoch=2)
    comm = communication([coord], {"a": [a], "b": [b]}, duration=5.0)
    assert comm["messages_sent"] == 10 + 10 + 15
    assert comm["messages_lost_params"] == 1  # a: 9 expected - 8 got; b: 7 - 6 - 1 = 0
    # states: a 10 in range, 7 got, 1 dropped at the sender (seq 3) -> 2; b 10 in range (of
    # 15 sent), 10 got -> 0; less the coordinator's 2 injected incoming drops -> 0
    assert comm["messages_lost_states"] == 0
    assert comm["messages_lost"] == 1
    assert comm["messages_dropped_injected"] == 1 + 1 + 0 + 1 + 2
    assert comm["messages_rejected"] == {
        "params:wrong-sender": 2, "filter:too-old": 4, "state:bad-mac": 3,
    }  # fmt: skip
    assert comm["param_latency_ms_p50"] == 2.0
    assert comm["safe_mode_events"] == 2  # each: active at 100.5, safe again at 101.5
    assert comm["stale_events"] == 1 + 1 + 1


def test_sigterm_of_run_distributed_stops_every_process(tmp_path: Path) -> None:
    """``run --distributed`` terminated (SIGTERM) while its fleet runs: it stops every process
    it started before it exits, and writes no --out folder."""
    port = free_port()
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation_mpc.cli", "run", "--distributed", "--no-noise",
         "--out", str(out), "--port", str(port), "--duration", "60"],
        env={**os.environ, **ENV}, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        # the launcher, the coordinator, five vehicles and the plant stand-in
        assert wait_for(lambda: len(_with_port(port)) == 8, 120.0, poll=0.1)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60.0) == 128 + signal.SIGTERM
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert _with_port(port) == []
    assert not out.exists()


def test_a_sigterm_while_a_process_starts_leaves_no_orphan(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A SIGTERM whose handler raises (``run --distributed``'s) that lands inside ``Popen``,
    after the fork: the child is still registered before the handler runs, so the fleet's
    stop reaps it (CI once found one process left after such a SIGTERM)."""
    import formation_mpc.runtime.launch as launch

    plan = FleetPlan(
        vehicle_ids=("v",), workdir=tmp_path / "work", duration=1.0, port=free_port(),
        prefix={COORDINATOR_NAME: [sys.executable, "-c", "import time; time.sleep(60)"]},
    )  # fmt: skip
    fleet = Fleet(plan, env=ENV)
    real = subprocess.Popen

    def popen_then_term(*args: Any, **kwargs: Any) -> Any:
        proc = real(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGTERM)  # delivered before Popen returns
        return proc

    def on_term(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        monkeypatch.setattr(launch.subprocess, "Popen", popen_then_term)
        with pytest.raises(SystemExit) as exc:
            fleet.start(COORDINATOR_NAME)
        monkeypatch.undo()
    finally:
        signal.signal(signal.SIGTERM, old)
    assert exc.value.code == 128 + signal.SIGTERM
    assert [c.name for c in fleet.children] == [COORDINATOR_NAME]
    pid = fleet.children[0].process.pid
    # running (after its exec: before it, the fork still shows this process's command line)
    assert wait_for(lambda: _alive_with(str(plan.workdir)) == [pid], 30.0, poll=0.01)
    assert fleet.stop() == {COORDINATOR_NAME: -signal.SIGTERM}
    assert _alive_with(str(plan.workdir)) == []


def test_a_full_parameter_queue_drops_superseded_messages_first() -> None:
    """Capacity 3, one sender, grouped by target (the filter keeps only the newest of each): a
    full queue drops the oldest message a newer one of its target replaces (superseded, not
    lost); only a queue of distinct targets drops its oldest (overflow, a genuine loss). The
    accounting counts the superseded ones apart: seqs 0..5 sent, 3 queued, 2 superseded, 1 lost.
    """
    from types import SimpleNamespace

    from formation_mpc.runtime.bus import Inbox
    from formation_mpc.runtime.record import communication

    def gate(key: str, payload: bytes) -> tuple[str, Any]:
        seq, target = payload
        return "coordinator", SimpleNamespace(epoch=7, seq=seq, target=target - 1)

    gone: list[int] = []
    inbox = Inbox(3, clock=lambda: 100.0, gate=gate)
    inbox.supersede(lambda m: m.target, lambda m: gone.append(m.seq))
    # targets by seq: 0 broadcast, 1 vehicle 3, 2 broadcast, 3 broadcast, 4 vehicle 5, 5 vehicle 7
    for seq, target in ((0, -1), (1, 3), (2, -1), (3, -1), (4, 5), (5, 7)):
        inbox.put("formation/fleet/params", bytes((seq, target + 1)))
    # at seq 3: 0 superseded by 2; at seq 4: 2 by 3; at seq 5 targets 3, -1, 5, 7: 1 overflows
    assert [r.message.seq for r in inbox.drain()] == [3, 4, 5]
    assert gone == [0, 2] and inbox.superseded == 2
    assert inbox.rejected == {"overflow": 1}
    coord = {
        "epoch": 7, "messages": 6, "dropped_out": 0, "dropped_seqs": [], "rejected": {},
        "state_seqs": {}, "log": {"sample_times": [100.0]}, "t_start": 100.0,
    }  # fmt: skip
    veh = {
        "vehicle": "a", "sent": 0, "dropped_out": 0, "param_seqs": [[7, 3, 5, 3]],
        "param_superseded": [[7, 0, 2, 2]], "gate_rejected": dict(inbox.rejected),
        "parent_gate_rejected": {}, "rejected": {}, "latency_ms": [], "flags": [], "times": [],
    }  # fmt: skip
    comm = communication([coord], {"a": [veh]}, duration=5.0)
    assert comm["messages_lost_params"] == 1  # seqs 0..5: 6 - 3 queued - 2 superseded
    assert comm["messages_superseded_params"] == 2
    assert comm["messages_rejected"] == {"params:overflow": 1}

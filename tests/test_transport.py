"""The deployment path: Zenoh over loopback, the in-process bus, coordinator and vehicle loops.

Loopback only (127.0.0.1, free ports), every wait bounded by a timeout, subprocesses ended by
their PID in ``finally``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from formation_mpc.errors import InputError
from formation_mpc.formation.laws import ModeLaws, compile_mode_laws
from formation_mpc.onboard.controller import (
    ControllerConfig,
    ReferencePeriod,
    VehicleController,
    reference_at,
)
from formation_mpc.onboard.filter import FilterSettings, ParameterFilter
from formation_mpc.onboard.messages import ParameterMessage, decode_parameters, decode_state, encode
from formation_mpc.onboard.modes import StateFlag
from formation_mpc.runtime.bus import (
    InProcessBus,
    LocalHub,
    ZenohBus,
    ZenohSettings,
    alive_key,
    alive_prefix,
    key_matches,
    params_key,
    state_key,
    state_keys,
    wait_for,
)
from formation_mpc.runtime.config import vehicle_config
from formation_mpc.runtime.coordinator_node import Coordinator
from formation_mpc.runtime.settings import RuntimeSettings
from formation_mpc.runtime.vehicle_node import VehicleNode
from formation_mpc.scenario import parse_scenario
from formation_mpc.scheme.config import Scenario
from formation_mpc.simulation import simulate
from formation_mpc.trajectory.feedback import to_goal_frame
from formation_mpc.trajectory.mpc import TrajectoryMPC
from formation_mpc.trajectory.settings import TrajectorySettings
from formation_mpc.trajectory.terminal import in_target
from formation_mpc.vehicle import dynamics


def propagate_reference(
    matrix: np.ndarray,
    state: np.ndarray,
    periods: int,
    *,
    alpha: float,
    target_radius: float,
    delta: float,
) -> ReferencePeriod:
    """The vehicles' own propagation of a broadcast sample (the onboard controller's)."""
    config = ControllerConfig(alpha, delta, target_radius, alpha, target_radius)
    return VehicleController(config, laws=None).propagate(matrix, state, periods)  # type: ignore[arg-type]


WAIT = 5.0  # s, bound of every network wait


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _msg(epoch: int, seq: int, now: float | None = None) -> ParameterMessage:
    t = time.time() if now is None else now
    return ParameterMessage(
        epoch=epoch, seq=seq, send_time=t, sample_time=t, matrix=(0.5,) * 8,
        state=(0.0, 0.5, 0.0), mode=2,
    )  # fmt: skip


@contextmanager
def zenoh_pair() -> Iterator[tuple[ZenohBus, ZenohBus]]:
    """Two peers on loopback: one listens, the other connects."""
    port = free_port()
    with (
        ZenohBus(ZenohSettings(listen_ports=(port,))) as a,
        ZenohBus(ZenohSettings(listen_ports=(0,), connect_ports=(port,))) as b,
    ):
        yield a, b


def _until_received(bus: ZenohBus, key: str, payload: bytes, inbox: Any) -> bool:
    """Publish ``payload`` until the inbox sees it (the subscription propagates asynchronously)."""

    def sent() -> bool:
        bus.publish(key, payload)
        return inbox.wait(0.05)

    return wait_for(sent, WAIT, poll=0.0)


def single_vehicle_scenario(start: tuple[float, float, float] = (0.0, 0.5, 0.0)) -> Scenario:
    doc = {
        "scenario": {"name": "one"},
        "reference": {"initial": list(start)},
        "vehicles": [{"id": "v1", "parent": "reference", "offset": [0.0, 0.0]}],
    }
    return parse_scenario(doc, "one")


SCENARIO_TOML = """
[scenario]
name = "runtime-test"
[reference]
initial = [0.0, 0.5, 0.0]
[[vehicles]]
id = "v1"
parent = "reference"
offset = [0.0, 0.0]
"""


@pytest.fixture(scope="module")
def law_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("laws")


@pytest.fixture(scope="module")
def one_laws(law_cache: Path) -> ModeLaws:
    sc = single_vehicle_scenario()
    return compile_mode_laws(sc.formation, sc.trajectory.alpha, law_cache)


# ---------------------------------------------------------------------------------------------
# Zenoh


def test_zenoh_settings_loopback_only_and_config() -> None:
    s = ZenohSettings(listen_ports=(7447,), connect_ports=(7448,))
    cfg = s.config_entries()
    assert json.loads(cfg["mode"]) == "peer"
    assert json.loads(cfg["listen/endpoints"]) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg["connect/endpoints"]) == ["tcp/127.0.0.1:7448"]
    assert cfg["scouting/multicast/enabled"] == "false"
    assert cfg["transport/link/tx/lease"] == "1000"
    with pytest.raises(InputError, match="loopback"):
        ZenohSettings(listen_ports=(7447,), host="10.1.2.3")
    with pytest.raises(InputError, match=r"^listen_ports"):
        ZenohSettings()
    with pytest.raises(InputError, match=r"^connect_ports"):
        ZenohSettings(connect_ports=(0,))


def test_zenoh_parameter_message_between_sessions() -> None:
    with zenoh_pair() as (a, b):
        inbox = b.subscribe(params_key("fleet"))
        msg = _msg(7, 0)
        assert _until_received(a, params_key("fleet"), encode(msg), inbox), "no message within 5 s"
        got = inbox.drain()
        assert got and all(r.key == params_key("fleet") for r in got)
        assert decode_parameters(got[-1].payload) == msg
        np.testing.assert_array_equal(decode_parameters(got[-1].payload).matrix_array, 0.5)


def test_zenoh_filter_rejects_old_seq_and_accepts_new_epoch() -> None:
    with zenoh_pair() as (a, b):
        inbox = b.subscribe(params_key("fleet"))
        assert _until_received(a, params_key("fleet"), encode(_msg(1, 0)), inbox)
        time.sleep(0.05)
        inbox.drain()  # warm-up messages
        sent = [_msg(10, 5), _msg(10, 3), _msg(10, 5), _msg(11, 0), _msg(11, 1)]
        for m in sent:
            a.publish(params_key("fleet"), encode(m))
        got: list[Any] = []
        assert wait_for(lambda: len(got.__iadd__(inbox.drain())) >= len(sent), WAIT)
        f = ParameterFilter(FilterSettings(max_age=2.0, hold_time=2.0), vehicle=0)
        verdicts = [f.offer(decode_parameters(r.payload), r.time) for r in got]
        assert verdicts == ["accepted", "not-newer", "not-newer", "accepted", "accepted"]
        assert f.last_key == (11, 1)


def test_zenoh_liveliness_token_appears_and_disappears() -> None:
    port = free_port()
    with ZenohBus(ZenohSettings(listen_ports=(port,))) as watcher:
        live = watcher.watch_alive(f"{alive_prefix('r7')}/coordinator/**")
        coord = ZenohBus(ZenohSettings(listen_ports=(0,), connect_ports=(port,)))
        try:
            coord.declare_alive("coordinator", "0", run="r7")
            key = "formation/r7/alive/coordinator/0"
            assert alive_key("r7", "coordinator", "0") == key
            assert wait_for(lambda: key in live.alive(), WAIT)
        finally:
            coord.close()
        assert wait_for(lambda: key not in live.alive(), WAIT)
        assert [a for _, k, a in live.log if k == key] == [True, False]


# ---------------------------------------------------------------------------------------------
# pieces


def test_key_matching_and_in_process_bus() -> None:
    assert state_keys("fleet") == "formation/fleet/vehicle/*/state"
    assert key_matches(state_keys("fleet"), "formation/fleet/vehicle/v1/state")
    assert not key_matches(state_keys("fleet"), "formation/fleet/vehicle/a/b/state")
    assert not key_matches(state_keys("fleet"), "formation/other/vehicle/v1/state")
    assert key_matches("formation/*/alive/**", "formation/fleet/alive/vehicle/v1")
    assert key_matches("formation/**", "formation")
    assert not key_matches("formation/fleet/params", "formation/fleet/params/x")
    hub = LocalHub()
    a, b = hub.connect(), hub.connect()
    inbox = b.subscribe(state_keys("fleet"), capacity=2)
    live = b.watch_alive(f"{alive_prefix('fleet')}/**")
    a.declare_alive("vehicle", "v1")
    for i in range(3):
        a.publish(state_key("fleet", "v1"), bytes([i]))
    a.publish(params_key("fleet"), b"other key")
    assert [r.payload for r in inbox.drain()] == [b"\x01", b"\x02"]  # bounded: oldest dropped
    assert live.alive() == {"formation/fleet/alive/vehicle/v1"}
    a.close()
    assert live.alive() == frozenset()
    with pytest.raises(InputError):
        a.publish(params_key("fleet"), b"")
    with pytest.raises(InputError, match="vehicle id"):
        state_key("fleet", "bad/id")
    for bad in ("", "a/b", "x" * 33, "run.1"):
        with pytest.raises(InputError, match="run"):
            params_key(bad)
    assert params_key("x" * 32) == "formation/" + "x" * 32 + "/params"
    assert isinstance(b, InProcessBus)


def test_propagated_reference_matches_the_planner_and_an_ode_solution() -> None:
    st = TrajectorySettings()
    x0 = np.array([0.0, 0.5, 0.0])
    cmd = TrajectoryMPC(st).solve(x0)
    kw: dict[str, float] = {
        "alpha": st.alpha, "target_radius": st.target_radius, "delta": st.delta
    }  # fmt: skip
    per0 = propagate_reference(cmd.matrices[0], cmd.state_goal_frame, 0, **kw)
    np.testing.assert_array_equal(per0.corner, cmd.applied)
    assert per0.stop_after == st.delta
    # three periods holding A_1: compare with DOP853 on the dynamics, corners re-evaluated
    a = cmd.matrices[0]
    s = x0.copy()
    for p in range(3):
        per = propagate_reference(a, x0, p, **kw)
        np.testing.assert_allclose(per.state, s, atol=1e-10)
        sol = solve_ivp(
            lambda t, z, u=per.corner: dynamics(z, u), (0.0, st.delta), s,
            method="DOP853", rtol=1e-12, atol=1e-12,
        )  # fmt: skip
        s = sol.y[:, -1]
        np.testing.assert_allclose(reference_at(per, st.delta), s, atol=1e-10)
    # a sample next to Θ, driving straight in: the corner is cut at the entry (19)
    near = np.array([0.15, 0.0, 0.0])
    back = np.array([[-3.0, 0.0, 0.0, 0.0], [-3.0, 0.0, 0.0, 0.0]])  # σ ≤ -2: (-α, -α)
    per = propagate_reference(back, near, 0, **kw)
    np.testing.assert_array_equal(per.corner, [-st.alpha, -st.alpha])
    expected = (0.15 - st.target_radius) / (2 * st.alpha)
    assert per.stop_after == pytest.approx(expected, rel=1e-6)
    assert in_target(reference_at(per, st.delta), st.target_radius)[0]
    inside = propagate_reference(back, reference_at(per, st.delta), 0, **kw)
    np.testing.assert_array_equal(inside.corner, [0.0, 0.0])


def test_runtime_settings_validated() -> None:
    with pytest.raises(InputError, match=r"^tick"):
        RuntimeSettings(tick=0.0)
    with pytest.raises(InputError, match=r"^state_timeout"):
        RuntimeSettings(state_timeout=-1.0)


# ---------------------------------------------------------------------------------------------
# the loops in one process (fake clock, in-process bus)


def _raise(*args: object, **kwargs: object) -> None:
    raise AssertionError("an optimisation solver was called on a vehicle's path")


@contextmanager
def solvers_forbidden(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    import daqp
    import scipy.optimize

    import formation_mpc.explicit.mpqp as mpqp_module
    import formation_mpc.formation.compile as law_module
    import formation_mpc.trajectory.robust as mpc_module
    from formation_mpc.formation.online import FormationController

    with monkeypatch.context() as m:
        m.setattr(TrajectoryMPC, "solve", _raise)
        m.setattr(mpc_module, "differential_evolution", _raise)
        m.setattr(mpqp_module, "solve_mpqp", _raise)
        m.setattr(law_module, "compile_law", _raise)
        for name in ("solve", "Model", "minrep"):
            m.setattr(daqp, name, _raise)
        for name in ("linprog", "minimize", "differential_evolution", "milp", "minimize_scalar"):
            m.setattr(scipy.optimize, name, _raise)
        m.setattr(FormationController, "evaluate_batch", _raise)
        m.setattr(FormationController, "evaluate", _raise)
        yield


def _two_vehicle_scenario() -> Scenario:
    doc = {
        "reference": {"initial": [0.0, 0.6, 0.0]},
        "vehicles": [
            {"id": "lead", "parent": "reference", "offset": [0.0, 0.0]},
            {"id": "f1", "parent": "lead", "offset": [-0.8, 0.0], "initial": [-0.85, 0.55, 0.05]},
        ],
    }
    return parse_scenario(doc, "two")


def _run_in_process(
    sc: Scenario,
    laws: ModeLaws,
    duration: float,
    vehicle_guard: Callable[[], Any],
) -> tuple[Coordinator, list[VehicleNode]]:
    clock = [0.0]

    def now() -> float:
        return clock[0]

    hub = LocalHub(now)
    coord = Coordinator(sc, laws, hub.connect(), epoch=1, clock=now)
    nodes = [
        VehicleNode(vehicle_config(sc, v), laws, hub.connect(), epoch=1, clock=now)
        for v in sc.tree.ids
    ]
    tick, delta = nodes[0].settings.tick, coord.scheme.delta
    k = j = 0
    while j * tick <= duration + 1e-9:
        t = j * tick
        while k * delta <= t + 1e-9:
            clock[0] = k * delta
            coord.step(k * delta)
            k += 1
        clock[0] = t
        with vehicle_guard():
            for node in nodes:
                node.step(t)
        j += 1
    return coord, nodes


def test_vehicles_never_optimise_and_track_the_simulation(
    monkeypatch: pytest.MonkeyPatch, law_cache: Path
) -> None:
    sc = _two_vehicle_scenario()
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, law_cache)
    coord, nodes = _run_in_process(sc, laws, 6.0, lambda: solvers_forbidden(monkeypatch))
    lead, follower = nodes[0].report(), nodes[1].report()
    assert follower.formation_evaluations > 20 and follower.no_parent == 0
    assert lead.accepted > 20 and lead.bad_messages == 0 and not np.any(lead.safe_mode[1:])
    # every vehicle parks near its slot
    for node, rep in zip(nodes, (lead, follower), strict=True):
        err = float(np.hypot(*(rep.poses[-1, :2] - node.goal_slot[:2])))
        assert err < 0.1, (node.vehicle_id, err)
    # against the in-process simulation (exact event times there; 20 ms ticks here)
    sim = simulate(sc, laws=laws, duration=6.0)
    cr = coord.report()
    moving = cr.sample_times < (cr.arrived_at if math.isfinite(cr.arrived_at) else 6.0)
    for ts in cr.sample_times[moving]:
        i_sim = int(np.argmin(np.abs(sim.times - ts)))
        for col, rep in enumerate((lead, follower)):
            i_rt = int(np.argmin(np.abs(rep.times - ts)))
            gap = np.hypot(*(rep.poses[i_rt, :2] - sim.poses[i_sim, :2, col]))
            assert gap < 0.06, (ts, col, gap)
    np.testing.assert_allclose(cr.reference[-1], sim.reference[-1], atol=1e-9)


def test_lost_coordinator_in_process_holds_then_stops(one_laws: ModeLaws) -> None:
    sc = single_vehicle_scenario()
    clock = [0.0]
    hub = LocalHub(lambda: clock[0])
    settings = RuntimeSettings(filter=FilterSettings(max_age=0.3, hold_time=0.5))
    coord = Coordinator(sc, one_laws, hub.connect(), epoch=1, clock=lambda: clock[0])
    node = VehicleNode(
        vehicle_config(sc, "v1"),
        one_laws,
        hub.connect(),
        settings=settings,
        epoch=1,
        clock=lambda: clock[0],
    )
    delta, tick = coord.scheme.delta, settings.tick
    last_sent = 0.0
    k = 0
    ticks = []
    for j in range(int(3.0 / tick)):
        t = j * tick
        while k * delta <= t + 1e-9 and k * delta < 1.2:  # the coordinator dies at 1.2 s
            clock[0] = last_sent = k * delta
            coord.step(k * delta)
            k += 1
        clock[0] = t
        ticks.append(node.step(t))
    safe = np.array([x.safe_mode for x in ticks])
    times = np.array([x.time for x in ticks])
    poses = np.array([x.pose for x in ticks])
    first_safe = times[np.flatnonzero(safe & (times > 0.0))[0]]
    assert last_sent + 0.5 < first_safe <= last_sent + 0.5 + tick + 1e-9
    held = (times > last_sent + delta) & (times < last_sent + 0.5)
    assert np.ptp(poses[held], axis=0).max() > 0.05  # kept moving on the held matrix
    after = times >= first_safe
    np.testing.assert_array_equal(poses[after], np.repeat(poses[after][:1], after.sum(), 0))
    assert ticks[-1].status == "hold-expired" and ticks[-1].flags & StateFlag.SAFE_MODE


def test_unsupported_runtime_options_rejected(one_laws: ModeLaws) -> None:
    sc = single_vehicle_scenario()
    from dataclasses import replace

    hub = LocalHub()
    with pytest.raises(InputError, match=r"^scenario\.geometry"):
        Coordinator(replace(sc, geometry="body"), one_laws, hub.connect())
    with pytest.raises(InputError, match=r"^reference\.virtual"):
        vehicle_config(replace(sc, reference_virtual=False), "v1")
    with pytest.raises(InputError):
        vehicle_config(sc, "nosuch")
    from formation_mpc.scheme.config import SchemeOptions

    online = SchemeOptions(fallback="online")
    with pytest.raises(InputError, match=r"^fallback"):
        Coordinator(sc, one_laws, hub.connect(), options=online)
    with pytest.raises(InputError, match=r"^fallback"):
        vehicle_config(sc, "v1", online)


def test_vehicle_draws_the_scenario_disturbances(one_laws: ModeLaws) -> None:
    """Measurement noise on the published pose, wheel noise only while the wheels turn."""
    from dataclasses import replace

    sc = replace(single_vehicle_scenario(), measurement_noise_std=0.01, wheel_noise_std=0.05)
    hub = LocalHub(lambda: 0.0)
    node = VehicleNode(
        vehicle_config(sc, "v1"), one_laws, hub.connect(), epoch=1, clock=lambda: 0.0
    )
    inbox = hub.connect().subscribe(state_key("fleet", "v1"), capacity=1024)
    ticks = [node.step(0.02 * j) for j in range(400)]  # no coordinator: standing, safe mode
    sent = np.array([decode_state(r.payload).pose for r in inbox.drain()])
    true = np.array([x.pose for x in ticks])
    np.testing.assert_array_equal(true, np.repeat(true[:1], len(ticks), 0))  # wheels 0: still
    noise = sent - true
    assert noise.shape == (400, 3)
    np.testing.assert_allclose(noise.std(axis=0), 0.01, rtol=0.2)
    assert np.all(np.abs(noise.mean(axis=0)) < 0.003)
    # wheel noise moves a driving vehicle off the noise-free path, by a bounded amount
    from contextlib import nullcontext

    quiet = single_vehicle_scenario()
    _, (clean,) = _run_in_process(quiet, one_laws, 1.0, nullcontext)
    _, (noisy,) = _run_in_process(replace(quiet, wheel_noise_std=0.05), one_laws, 1.0, nullcontext)
    gap = np.hypot(*(noisy.ticks[-1].pose[:2] - clean.ticks[-1].pose[:2]))
    assert 1e-4 < gap < 0.1, gap


def test_cli_vehicle_rejects_unknown_id(tmp_path: Path, law_cache: Path) -> None:
    from formation_mpc.cli.runtime import vehicle

    path = tmp_path / "s.toml"
    path.write_text(SCENARIO_TOML, encoding="utf-8")
    with pytest.raises(InputError):
        vehicle("nosuch", scenario=path, cache_dir=law_cache, duration=1.0)
    with pytest.raises(InputError, match="--duration"):
        vehicle("v1", scenario=path, cache_dir=law_cache, duration=-1.0)


# ---------------------------------------------------------------------------------------------
# a coordinator here and a vehicle process, over Zenoh


def test_coordinator_and_vehicle_process_park_then_safe_mode(
    tmp_path: Path, one_laws: ModeLaws, law_cache: Path
) -> None:
    scenario_file = tmp_path / "one.toml"
    scenario_file.write_text(SCENARIO_TOML, encoding="utf-8")
    report = tmp_path / "v1.json"
    c_port = free_port()
    v_port = free_port()
    cmd = [
        sys.executable, "-m", "formation_mpc.cli.runtime", "vehicle", "v1",
        "--scenario", str(scenario_file), "--cache-dir", str(law_cache),
        "--port", str(v_port), "--connect", str(c_port), "--duration", "25",
        "--hold-time", "0.4", "--max-age", "0.3", "--report", str(report), "--insecure",
    ]  # fmt: skip
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        sc = single_vehicle_scenario()
        with ZenohBus(ZenohSettings(listen_ports=(c_port,))) as bus:
            states = bus.subscribe(state_key("fleet", "v1"), capacity=4096)
            coord = Coordinator(sc, one_laws, bus)
            # the vehicle is up once its state arrives (it waits in safe mode, standing)
            assert wait_for(lambda: states.received > 0 or proc.poll() is not None, 20.0)
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            first = decode_state(states.drain()[-1].payload)
            assert first.safe_mode
            rep = coord.run(2.0)  # mid-manoeuvre; then the coordinator is lost (no STOP)
            last_sent = time.time()
        assert rep.periods >= 10
        # watch the vehicle's state over a second session until it reports its safe mode
        with ZenohBus(ZenohSettings(listen_ports=(0,), connect_ports=(v_port,))) as watch:
            seen = watch.subscribe(state_key("fleet", "v1"), capacity=4096)

            n_safe = [0]

            def stopped() -> bool:  # ten state messages in safe mode
                n_safe[0] += sum(decode_state(r.payload).safe_mode for r in seen.drain())
                return n_safe[0] >= 10

            assert wait_for(stopped, WAIT), "vehicle never entered its safe mode"
            assert time.time() - last_sent >= 0.2  # it held the last matrix first
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
        assert proc.returncode == 0, proc.stderr.read().decode() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    data = json.loads(report.read_text(encoding="utf-8"))
    times = np.array(data["times"])
    poses = np.array(data["poses"])
    safe = np.array(data["safe_mode"])
    start = np.linalg.norm(to_goal_frame(poses[0], sc.reference_goal)[:, 0])
    assert start == pytest.approx(0.5)
    active = np.flatnonzero(~safe)
    assert active.size > 50 and data["accepted"] >= 10
    # it moved toward the goal by a real amount while commanded
    commanded = active[times[active] <= last_sent]
    closest = float(np.min(np.hypot(poses[commanded, 0], poses[commanded, 1])))
    assert closest < 0.5 - 0.2, closest
    # then it stopped in its safe mode and stayed there
    tail = np.arange(active[-1] + 1, times.size)
    assert tail.size > 5 and np.all(safe[tail])
    np.testing.assert_array_equal(poses[tail], np.repeat(poses[tail][:1], tail.size, axis=0))
    assert data["statuses"][-1] == "hold-expired"
    assert data["coordinator_liveliness"] and data["coordinator_liveliness"][-1][1] is False


def test_coordinator_waits_for_fresh_vehicle_states_not_tokens(one_laws: ModeLaws) -> None:
    """Present = a fresh state message (authenticated with keys); a liveliness token is not
    enough (anyone may declare one: the issue's fake-liveliness attack)."""
    sc = single_vehicle_scenario()
    now = [1000.0]
    hub = LocalHub(clock=lambda: now[0])
    coord = Coordinator(sc, one_laws, hub.connect(), clock=lambda: now[0])
    assert coord.missing_vehicles() == ("v1",)
    fake = hub.connect()
    fake.declare_alive("vehicle", "v1")  # a token without any state message
    assert coord.wait_for_vehicles(0.05) == ("v1",)
    bus = hub.connect()
    node = VehicleNode(vehicle_config(sc, "v1"), one_laws, bus, clock=lambda: now[0])
    node.step(now[0])  # publishes its state
    assert coord.wait_for_vehicles(1.0) == ()
    now[0] += 0.6  # older than state_timeout = 0.5 s: missing again
    assert coord.missing_vehicles() == ("v1",)


# ---------------------------------------------------------------------------------------------
# docking: the simulation's transitions (scheme.docking_update), carried subtrees, dock_alpha


def _docking_scenario() -> Scenario:
    """The reference starts in Θ; ``lead`` 0.3 m and its child 0.55 m behind their slots."""
    doc = {
        "reference": {"initial": [0.0, 0.0, 0.0]},
        "safety": {"slot_tolerance": 0.1},
        "docking": {"alpha": 0.5},
        "vehicles": [
            {"id": "lead", "parent": "reference", "offset": [0.0, 0.0], "initial": [-0.3, 0, 0]},
            {"id": "f1", "parent": "lead", "offset": [-0.8, 0.0], "initial": [-1.35, 0, 0]},
        ],
    }
    return parse_scenario(doc, "dock")


def test_docking_top_down_with_carried_subtree_as_simulated(
    monkeypatch: pytest.MonkeyPatch, law_cache: Path
) -> None:
    from formation_mpc.onboard.modes import DockingStatus

    sc = _docking_scenario()
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, law_cache)
    coord, nodes = _run_in_process(sc, laws, 2.0, lambda: solvers_forbidden(monkeypatch))
    st = coord.report().statuses
    sim = simulate(sc, laws=laws, duration=0.2)
    # the first period as simulated: the parent docks, its child is carried (not docking too)
    np.testing.assert_array_equal(st[0], [DockingStatus.DOCKING, DockingStatus.CARRIED])
    np.testing.assert_array_equal(sim.docking[0], st[0] == DockingStatus.DOCKING)
    np.testing.assert_array_equal(sim.carried[0], st[0] == DockingStatus.CARRIED)
    # never a parent and its child docking at once; the child docks once the parent is parked
    assert not np.any((st[:, 0] == DockingStatus.DOCKING) & (st[:, 1] == DockingStatus.DOCKING))
    first_dock_f1 = int(np.flatnonzero(st[:, 1] == DockingStatus.DOCKING)[0])
    assert st[first_dock_f1, 0] == DockingStatus.PARKED
    assert np.all(st[:first_dock_f1, 1] == DockingStatus.CARRIED)
    # a parked vehicle stays parked
    for col in range(2):
        parked = np.flatnonzero(st[:, col] == DockingStatus.PARKED)
        assert parked.size and np.all(st[parked[0] :, col] == DockingStatus.PARKED)
    # on the vehicles: while carried, f1 applies lead's corner and keeps its offset exactly;
    # the docking corners have the docking share dock_alpha = 0.5 (not α = 0.7)
    lead_ticks, f1_ticks = nodes[0].ticks, nodes[1].ticks
    carried = [i for i, x in enumerate(f1_ticks) if x.carried]
    assert len(carried) > 5
    for i in carried:
        np.testing.assert_array_equal(
            f1_ticks[i].trajectory_wheels, lead_ticks[i].trajectory_wheels
        )
        gap = f1_ticks[i].pose - lead_ticks[i].pose
        np.testing.assert_allclose(gap, [-1.05, 0.0, 0.0], atol=1e-9)
    moving = [x.trajectory_wheels for x in lead_ticks + f1_ticks if np.any(x.trajectory_wheels)]
    assert moving
    np.testing.assert_allclose(np.abs(moving), 0.5, atol=1e-12)
    # both end docked: within the docking ball plus the motion of one tick of staleness
    for node in nodes:
        err = float(np.hypot(*(node.ticks[-1].pose[:2] - node.goal_slot[:2])))
        assert err < coord.scheme.dock_radius + 0.02, (node.vehicle_id, err)


def test_parked_vehicle_stays_parked_when_its_error_grows(law_cache: Path) -> None:
    from formation_mpc.onboard.messages import StateMessage
    from formation_mpc.onboard.modes import DockingStatus

    doc = {
        "reference": {"initial": [0.0, 0.0, 0.0]},
        "vehicles": [{"id": "v1", "parent": "reference", "offset": [0.0, 0.0]}],
    }
    sc = parse_scenario(doc, "parked")
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, law_cache)
    hub = LocalHub(lambda: 0.0)
    coord = Coordinator(sc, laws, hub.connect(), epoch=1, clock=lambda: 0.0)
    coord.step(0.0)
    assert coord.status[0] == DockingStatus.PARKED  # in its slot when the reference arrives
    bus = hub.connect()
    pushed = StateMessage(1, 0, 0.0, 0, (0.5, 0.0, 0.0), 0.1)  # now 0.5 m off its slot
    bus.publish(state_key("fleet", "v1"), encode(pushed))
    cmd = coord.step(coord.scheme.delta)
    assert coord.status[0] == DockingStatus.PARKED and cmd.docking == ()


# ---------------------------------------------------------------------------------------------
# the command line: every option checked before the run, one error handler


@pytest.mark.parametrize(
    ("command", "kwargs", "option"),
    [
        ("coordinator", {"wait": -1.0}, "--wait"),
        ("coordinator", {"wait": math.nan}, "--wait"),
        ("coordinator", {"duration": math.inf}, "--duration"),
        ("coordinator", {"port": 0}, "--port"),
        ("coordinator", {"port": 70000}, "--port"),
        ("coordinator", {"connect": ["0"]}, "--connect"),
        ("coordinator", {"epoch": -5}, "--epoch"),
        ("vehicle", {"tick": 0.0}, "--tick"),
        ("vehicle", {"tick": math.nan}, "--tick"),
        ("vehicle", {"max_age": -0.1}, "--max-age"),
        ("vehicle", {"hold_time": math.inf}, "--hold-time"),
        ("vehicle", {"port": -1}, "--port"),
        ("vehicle", {"connect": ["7447", "65536"]}, "--connect"),
        ("vehicle", {"duration": 0.0}, "--duration"),
    ],
)
def test_cli_numeric_options_validated_before_anything_loads(
    monkeypatch: pytest.MonkeyPatch, command: str, kwargs: dict[str, Any], option: str
) -> None:
    import formation_mpc.cli.runtime as cli_runtime

    monkeypatch.setattr(cli_runtime, "_load", _raise)  # nothing is loaded or opened first
    args: tuple[str, ...] = ("v1",) if command == "vehicle" else ()
    with pytest.raises(InputError, match=f"^{option}: "):
        getattr(cli_runtime, command)(*args, **kwargs)


def test_cli_report_path_checked_before_the_run(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import formation_mpc.cli.runtime as cli_runtime

    monkeypatch.setattr(cli_runtime, "_load", _raise)
    bad = (tmp_path / "missing" / "r.json", tmp_path)  # no such directory; a directory
    for path in bad:
        with pytest.raises(InputError, match=r"^--report: "):
            cli_runtime.vehicle("v1", report=path, duration=1.0)
        with pytest.raises(InputError, match=r"^--report: "):
            cli_runtime.coordinator(report=path, duration=1.0)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if not os.access(locked, os.W_OK):  # (root may write anyway)
            with pytest.raises(InputError, match=r"^--report: .*not writable"):
                cli_runtime.vehicle("v1", report=locked / "r.json", duration=1.0)
    finally:
        locked.chmod(0o700)
    # a good path passes the checks (and reaches the loading step)
    with pytest.raises(AssertionError, match="optimisation solver"):
        cli_runtime.vehicle("v1", report=tmp_path / "r.json", duration=1.0, insecure=True)


def test_run_cli_error_lines_and_exit_status(capsys: pytest.CaptureFixture[str]) -> None:
    from formation_mpc.cli._errors import run_cli
    from formation_mpc.errors import NumericalError

    def raises(error: BaseException) -> Callable[[], None]:
        def app() -> None:
            raise error

        return app

    cases = [
        (InputError("--wait", "must be >= 0"), 2, "error: --wait: must be >= 0\n"),
        (FileNotFoundError(2, "No such file or directory", "/x/y"), 2,
         "error: /x/y: No such file or directory\n"),
        (PermissionError("denied\nsecond line"), 2, "error: denied second line\n"),
        (NumericalError("QP infeasible\nat t = 1"), 1, "error: QP infeasible at t = 1\n"),
    ]  # fmt: skip
    for error, status, line in cases:
        with pytest.raises(SystemExit) as exc:
            run_cli(raises(error))
        assert exc.value.code == status
        assert capsys.readouterr().err == line
    run_cli(lambda: None)  # no error: returns
    with pytest.raises(KeyError):  # anything else is a bug: not turned into a message
        run_cli(raises(KeyError("k")))


def test_cli_process_rejects_negative_wait_with_status_2() -> None:
    code = "from formation_mpc.cli.runtime import main; main()"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-c", code, "coordinator", "--wait", "-1"],
        env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == "error: --wait: must be a finite number >= 0, got -1.0\n"


def test_frozen_vehicle_stops_at_the_hold_deadline(one_laws: ModeLaws) -> None:
    """A vehicle process frozen (SIGSTOP) past the hold time moves at most hold × top speed:
    the plant is integrated to the hold deadline with the held wheels, then stands still (the
    formation wheels included), however long the freeze."""
    sc = single_vehicle_scenario()
    clock = [0.0]
    hub = LocalHub(lambda: clock[0])
    hold = 0.3
    settings = RuntimeSettings(filter=FilterSettings(max_age=0.25, hold_time=hold))
    coord = Coordinator(sc, one_laws, hub.connect(), epoch=1, clock=lambda: clock[0])
    node = VehicleNode(
        vehicle_config(sc, "v1"), one_laws, hub.connect(), settings=settings, epoch=1,
        clock=lambda: clock[0], initial_pose=np.array([0.15, 0.65, 0.1]),
    )  # fmt: skip
    delta, tick = coord.scheme.delta, settings.tick
    k, t = 0, 0.0
    while t < 1.0:
        while k * delta <= t + 1e-9:
            clock[0] = k * delta
            coord.step(k * delta)
            k += 1
        clock[0] = t
        node.step(t)
        t += tick
    last_sent = (k - 1) * delta
    before = node.pose.copy()
    assert np.any(node.form != 0.0)  # the formation layer is correcting the initial error
    clock[0] = t_resume = t + 10.0  # frozen for 10 s, no coordinator message in between
    after = node.step(t_resume)
    assert after.safe_mode
    # wheels |u| ≤ 1 give |v| ≤ 2 (8): at most 2·(deadline − last tick) metres
    budget = 2.0 * (last_sent + hold - (t - tick))
    assert 0.0 < budget < 2.0 * hold + 1e-9
    assert float(np.hypot(*(after.pose[:2] - before[:2]))) <= budget + 1e-9
    assert np.all(after.formation_wheels == 0.0) and np.all(after.trajectory_wheels == 0.0)

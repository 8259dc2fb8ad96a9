"""The plant stand-in (``runtime.plant_node``) and its wire (``runtime.schedule``, poses).

Figures are checked against independent references: closed-form arcs computed by hand for the
exact switch instants, the in-vehicle plant (another integration path) for the closed loop,
the wheel limit for how far a robot without schedules may move; the attacks count every
forged message by reason and check that no state moved.
"""

from __future__ import annotations

import json
import math
import random
import signal
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from tests.test_transport import _two_vehicle_scenario

from conftest import realtime_prefix
from formation_mpc.errors import InputError
from formation_mpc.formation.laws import ModeLaws, compile_mode_laws
from formation_mpc.onboard.auth import KeyRing, load_keyring
from formation_mpc.onboard.messages import StateMessage, encode
from formation_mpc.runtime.bus import (
    DEFAULT_RUN,
    PLANT,
    LocalHub,
    ZenohBus,
    ZenohSettings,
    pose_key,
    schedule_key,
    wait_for,
)
from formation_mpc.runtime.config import vehicle_config
from formation_mpc.runtime.coordinator_node import Coordinator
from formation_mpc.runtime.driver import RemotePlant
from formation_mpc.runtime.gate import Gate
from formation_mpc.runtime.keys import init_keys, tls_files
from formation_mpc.runtime.launch import PLANT_NAME, Fleet, FleetPlan, free_port
from formation_mpc.runtime.plant_node import PlantConfig, PlantNode
from formation_mpc.runtime.schedule import (
    RELATIVE,
    SCHEDULE_SIZE,
    ScheduleMessage,
    decode_schedule,
    encode_schedule,
)
from formation_mpc.runtime.security import access_control
from formation_mpc.runtime.settings import RuntimeSettings
from formation_mpc.runtime.vehicle_node import VehicleNode
from formation_mpc.scenario import default_scenario, parse_scenario
from formation_mpc.scheme.config import Scenario

IDS = ("v1", "v2")


class Clock:
    """A fake wall clock."""

    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def keydir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("keys") / "fleet"
    init_keys(d, list(IDS))
    return d


def sk(vehicle_id: str) -> str:
    """Vehicle ``vehicle_id``'s schedule key in the default run."""
    return schedule_key(DEFAULT_RUN, vehicle_id)


def pk(vehicle_id: str) -> str:
    """The plant's pose key of ``vehicle_id`` in the default run."""
    return pose_key(DEFAULT_RUN, vehicle_id)


def schedule(
    times: list[float], wheels: list[tuple[float, float]], *, seq: int = 0, vehicle: int = 0,
    epoch: int = 1,
) -> ScheduleMessage:  # fmt: skip
    return ScheduleMessage(
        epoch=epoch, seq=seq, send_time=times[0], vehicle=vehicle, times=tuple(times),
        wheels=tuple(wheels),
    )  # fmt: skip


def plant_at(clock: Clock, hub: LocalHub, keys: KeyRing | None = None) -> PlantNode:
    config = PlantConfig(IDS, np.zeros((3, 2)), goal_heading=0.0, h=0.1)
    return PlantNode(config, hub.connect(), keys=keys, epoch=7, clock=clock)


# ---------------------------------------------------------------------------------------------
# the wire


segments = st.integers(1, 8).flatmap(
    lambda n: st.tuples(
        st.lists(st.floats(1e-3, 0.1), min_size=n, max_size=n),
        st.lists(st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)), min_size=n, max_size=n),
    )
)


@settings(max_examples=60, deadline=None)
@given(seg=segments, t0=st.floats(1e9, 2e9), seq=st.integers(0, 2**64 - 1))
def test_schedule_round_trip_and_every_byte_flip_rejected(
    seg: tuple[list[float], list[tuple[float, float]]], t0: float, seq: int
) -> None:
    steps, wheels = seg
    times = [t0 + sum(steps[: i + 1]) for i in range(len(steps))]
    wheels = [*wheels[:-1], (0.0, 0.0)]
    msg = replace(schedule(times, wheels, seq=seq, vehicle=3, epoch=12), flags=seq % 2)
    raw = encode_schedule(msg)
    assert len(raw) == SCHEDULE_SIZE == 236
    assert decode_schedule(raw) == msg
    for i in range(len(raw)):
        bad = bytearray(raw)
        bad[i] ^= 0x5A
        with pytest.raises(InputError):
            decode_schedule(bytes(bad))
    with pytest.raises(InputError, match="length"):
        decode_schedule(raw[:-1])


def test_schedule_fields_are_checked() -> None:
    ok = ([1.0, 1.1], [(0.5, 0.5), (0.0, 0.0)])
    schedule(*ok)
    bad = [
        (([1.0, 1.0], ok[1]), "schedule.times"),  # not increasing
        (([1.0, 2.5], ok[1]), "schedule.times"),  # horizon beyond 1 s
        ((ok[0], [(0.5, 0.5), (0.1, 0.0)]), "schedule.wheels"),  # no stop at the end
        ((ok[0], [(1.5, 0.5), (0.0, 0.0)]), "schedule.wheels"),  # beyond the wheel limit
        ((ok[0], [(math.nan, 0.5), (0.0, 0.0)]), "schedule.segments"),
        (([1.0 + 0.01 * i for i in range(9)], [(0.0, 0.0)] * 9), "schedule.n"),
    ]
    for (times, wheels), field in bad:
        with pytest.raises(InputError) as exc:
            schedule(times, wheels)
        assert exc.value.field == field


# ---------------------------------------------------------------------------------------------
# the plant: exact switch instants inside a tick, the watchdog


def test_plant_switches_at_the_schedule_instants_whatever_its_wake_times() -> None:
    """A straight 13 ms at v = 1 m/s, a turn in place 37 ms at w = 0.6 rad/s, then the stop:
    by hand (x, y, θ) = (0.013, 0, 0.0222), reached wherever the plant wakes; it stays there."""
    for wakes in ([0.02, 0.04, 0.06], [0.007, 0.02, 0.031, 0.04, 0.049, 0.06], [0.5]):
        clock = Clock(100.0)
        hub = LocalHub(clock)
        plant = plant_at(clock, hub)
        plant.step(100.0)
        sched = schedule([100.0, 100.013, 100.05], [(0.5, 0.5), (0.3, -0.3), (0.0, 0.0)])
        hub.connect().publish(sk("v1"), encode_schedule(sched))
        for w in wakes:
            clock.t = 100.0 + w
            plant.step(clock.t)
            if math.isclose(w, 0.02):  # inside the turn: 7 ms of it
                np.testing.assert_allclose(plant.poses[:, 0], [0.013, 0.0, 0.6 * 0.007], atol=1e-12)
        np.testing.assert_allclose(plant.poses[:, 0], [0.013, 0.0, 0.6 * 0.037], atol=1e-12)
        clock.t = 101.0
        plant.step(clock.t)  # past the horizon: the robot stands
        np.testing.assert_allclose(plant.poses[:, 0], [0.013, 0.0, 0.0222], atol=1e-12)
        np.testing.assert_array_equal(plant.poses[:, 1], 0.0)  # v2 never had a schedule
        assert plant.report()["schedules_applied"] == {"v1": 1, "v2": 0}


def test_a_schedule_applies_from_its_arrival_and_replaces_the_last() -> None:
    """A schedule arriving 5 ms after its first switch drives from its arrival (a robot cannot
    act in the past); the next one replaces it from its own arrival."""
    clock = Clock(50.0)
    hub = LocalHub(clock)
    plant = plant_at(clock, hub)
    plant.step(50.0)
    tx = hub.connect()
    clock.t = 50.005
    tx.publish(sk("v1"), encode_schedule(schedule([50.0, 50.2], [(0.5, 0.5), (0, 0)])))
    clock.t = 50.02
    plant.step(clock.t)
    np.testing.assert_allclose(plant.poses[0, 0], 0.015, atol=1e-12)  # v = 1 m/s for 15 ms
    tx.publish(sk("v1"), encode_schedule(schedule([50.02, 50.2], [(0.25, 0.25), (0, 0)], seq=1)))
    clock.t = 50.04
    plant.step(clock.t)
    np.testing.assert_allclose(plant.poses[0, 0], 0.015 + 0.5 * 0.02, atol=1e-12)


def test_a_relative_schedule_keeps_its_durations_from_its_arrival() -> None:
    """A docking corner of 10 ms (RELATIVE) arriving 5 ms late is driven for its whole 10 ms
    (x = 1 m/s × 0.01 s); the same schedule with absolute times for the 5 ms left."""
    for flags, want in ((RELATIVE, 0.01), (0, 0.005)):
        clock = Clock(50.0)
        hub = LocalHub(clock)
        plant = plant_at(clock, hub)
        plant.step(50.0)
        msg = ScheduleMessage(
            epoch=1, seq=0, send_time=50.0, vehicle=0, times=(50.0, 50.01),
            wheels=((0.5, 0.5), (0.0, 0.0)), flags=flags,
        )  # fmt: skip
        clock.t = 50.005
        hub.connect().publish(sk("v1"), encode_schedule(msg))
        clock.t = 50.1
        plant.step(clock.t)
        np.testing.assert_allclose(plant.poses[:, 0], [want, 0.0, 0.0], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# attacks: outsiders without keys, a vehicle forging another, out-of-window times


def _forger(keydir: Path, ident: str) -> KeyRing:
    """``ident``'s identity with made-up keys (an outsider who knows the fleet's names)."""
    real = load_keyring(keydir, ident)
    fake = {k: b"\x07" * 32 for k in real.send}
    return KeyRing(real.fleet, ident, real.identities, fake, {})


def test_forged_replayed_and_out_of_window_schedules_rejected(keydir: Path) -> None:
    clock = Clock(100.0)
    hub = LocalHub(clock)
    plant = plant_at(clock, hub, load_keyring(keydir, PLANT))
    plant.step(100.0)
    v1, v2 = (load_keyring(keydir, v) for v in IDS)
    tx = hub.connect()
    drive = [(1.0, 1.0), (0.0, 0.0)]  # 2 m/s: a forgery that got through would show

    def sealed(ring: KeyRing, msg: ScheduleMessage) -> bytes:
        return ring.seal(encode_schedule(msg), (PLANT,))

    good = sealed(v1, schedule([100.0, 100.1], [(0.25, 0.25), (0.0, 0.0)], epoch=5))
    tx.publish(sk("v1"), good)
    attacks = [
        (sk("v1"), encode_schedule(schedule([100.0, 100.5], drive, seq=9))),
        (sk("v1"), sealed(_forger(keydir, "v1"), schedule([100.0, 100.5], drive, seq=9))),
        (sk("v1"), sealed(v2, schedule([100.0, 100.5], drive, seq=9))),  # v2 as v1
        (sk("v2"), sealed(v2, schedule([100.0, 100.5], drive, seq=9))),  # v1's column
        (sk("v1"), good),  # verbatim replay
        (sk("v2"), b"\x00" * 5000),
    ]
    for key, payload in attacks:
        tx.publish(key, payload)
    window = [  # authentic (v1's keys), judged by the plant's clock
        schedule([101.0, 101.5], drive, seq=10, epoch=5),  # from the future
        schedule([99.0, 99.5], drive, seq=11, epoch=5),  # too old
    ]
    for msg in window:
        tx.publish(sk("v1"), sealed(v1, msg))
    clock.t = 100.2
    plant.step(clock.t)
    rep = plant.report()
    assert rep["gate_rejected"] == {
        "unauthenticated": 1, "bad-mac": 1, "wrong-sender": 1, "wrong-vehicle": 1, "replay": 1,
        "oversize": 1,
    }  # fmt: skip
    assert rep["rejected"] == {"from-future": 1, "too-old": 1}
    assert rep["schedules_applied"] == {"v1": 1, "v2": 0}
    # only the genuine schedule moved v1 (0.5 m/s for 0.1 s); v2 never moved
    np.testing.assert_allclose(plant.poses[:, 0], [0.05, 0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(plant.poses[:, 1], 0.0)
    # and the genuine stream goes on (nothing poisoned): v1's next schedule is applied
    tx.publish(sk("v1"), sealed(v1, schedule([100.2, 100.3], drive, seq=12, epoch=5)))
    clock.t = 100.25
    plant.step(clock.t)
    np.testing.assert_allclose(plant.poses[0, 0], 0.05 + 2.0 * 0.05, atol=1e-12)


def test_without_keys_old_seqs_and_future_epochs_do_not_poison_the_plant() -> None:
    """Loopback without keys: a schedule not newer, or with an epoch (ms) from the future, is
    rejected by the plant's loop without being remembered, so the genuine stream goes on."""
    clock = Clock(100.0)
    hub = LocalHub(clock)
    plant = plant_at(clock, hub)
    plant.step(100.0)
    tx = hub.connect()
    for seq, epoch in ((3, 1), (2, 1), (3, 1), (9, 2**63)):
        msg = schedule([100.0, 100.1], [(0.5, 0.5), (0.0, 0.0)], seq=seq, epoch=epoch)
        tx.publish(sk("v1"), encode_schedule(msg))
    clock.t = 100.02
    plant.step(clock.t)
    msg = schedule([100.02, 100.1], [(0.25, 0.25), (0.0, 0.0)], seq=4)
    tx.publish(sk("v1"), encode_schedule(msg))
    clock.t = 100.04
    plant.step(clock.t)
    assert plant.report()["rejected"] == {"not-newer": 2, "epoch-from-future": 1}
    assert plant.report()["schedules_applied"] == {"v1": 2, "v2": 0}
    np.testing.assert_allclose(plant.poses[0, 0], 1.0 * 0.02 + 0.5 * 0.02, atol=1e-12)


def test_forged_replayed_and_out_of_window_poses_rejected(keydir: Path) -> None:
    clock = Clock(100.0)
    hub = LocalHub(clock)
    v1 = load_keyring(keydir, "v1")
    link = RemotePlant(hub.connect(), "v1", 0, RuntimeSettings(), v1, clock)
    plant_ring, v2 = load_keyring(keydir, PLANT), load_keyring(keydir, "v2")
    tx = hub.connect()

    def pose(t: float, xy: float, *, vehicle: int = 0, seq: int = 0) -> bytes:
        return encode(
            StateMessage(epoch=3, seq=seq, send_time=t, vehicle=vehicle, pose=(xy, xy, 0.0), time=t)
        )

    good = plant_ring.seal(pose(100.0, 1.0), ("v1",))
    tx.publish(pk("v1"), good)
    for payload in (
        pose(100.0, 9.0, seq=5),  # an outsider: no tag
        _forger(keydir, PLANT).seal(pose(100.0, 9.0, seq=5), ("v1",)),  # made-up keys
        v2.seal(pose(100.0, 9.0, seq=5), ("v1",)),  # v2 forging the plant
        plant_ring.seal(pose(100.0, 9.0, vehicle=1, seq=5), ("v1",)),  # v2's pose on v1's key
        good,  # replay
    ):
        tx.publish(pk("v1"), payload)
    tx.publish(pk("v1"), plant_ring.seal(pose(101.0, 9.0, seq=6), ("v1",)))  # future
    tx.publish(pk("v1"), plant_ring.seal(pose(99.0, 9.0, seq=7), ("v1",)))  # too old
    link.update()
    counts = link.counters(epoch=1)
    assert counts["pose_gate_rejected"] == {
        "unauthenticated": 1, "bad-mac": 1, "wrong-sender": 1, "wrong-vehicle": 1, "replay": 1,
    }  # fmt: skip
    assert counts["pose_rejected"] == {"from-future": 1, "too-old": 1}
    assert link.meas is not None
    assert link.meas[0] == 100.0 and link.meas[1].tolist() == [1.0, 1.0, 0.0]


def test_flood_of_50000_junk_schedules_loses_no_genuine_schedule(keydir: Path) -> None:
    """≥ 50,000 junk packets in 3 s on v1's schedule key from one peer (random bytes, untagged
    schedules, v2's tag on v1's key, replays of a genuine one): every schedule v1 tags for the
    plant, sent from another peer every tick meanwhile, is queued at the plant's gate, once."""
    from tests.test_security import flood  # (imported here: that module's own keys)

    plant, v1, v2 = (load_keyring(keydir, i) for i in (PLANT, *IDS))
    port = free_port()
    with (
        ZenohBus(ZenohSettings(listen_ports=(port,))) as rx,
        ZenohBus(ZenohSettings(listen_ports=(0,), connect_ports=(port,))) as good,
        ZenohBus(ZenohSettings(listen_ports=(0,), connect_ports=(port,))) as bad,
    ):
        key = sk("v1")
        inbox = rx.subscribe(key, gate=Gate("schedule", plant, {"v1": 0, "v2": 1}))
        epoch = time.time_ns() // 1_000_000

        def tagged(ring: KeyRing, seq: int) -> bytes:
            now = time.time()
            msg = schedule([now, now + 0.1], [(0.25, 0.25), (0.0, 0.0)], seq=seq, epoch=epoch)
            return ring.seal(encode_schedule(msg), (PLANT,))

        probe = tagged(v1, 0)
        assert wait_for(lambda: (good.publish(key, probe), inbox.wait(0.05))[1], 10.0)
        assert wait_for(lambda: (bad.publish(key, b"x"), inbox.rejected)[1], 10.0)
        inbox.drain()
        rng = random.Random(11)
        kinds = [
            lambda: rng.randbytes(SCHEDULE_SIZE + 26),
            lambda: encode_schedule(schedule([1.0, 1.1], [(1.0, 1.0), (0.0, 0.0)], seq=5)),
            lambda: tagged(v2, rng.randrange(10**6)),
            lambda: probe,
        ]
        junk = [kinds[i % 4]() for i in range(4000)]
        flood(inbox, bad, good, key, junk, lambda k: tagged(v1, k), 0.02, min_genuine=100)


def test_tls_and_access_control_stop_forged_schedules_and_poses(keydir: Path) -> None:
    """Over Zenoh with mTLS and the fleet's ACL: v2 cannot publish on v1's schedule key nor a
    pose key, an outsider (no certificate) reaches nobody; the genuine messages all arrive."""
    acl = access_control(load_keyring(keydir, PLANT).identities)
    port = free_port()

    def peer(ident: str | None) -> ZenohBus:
        if ident is None:
            return ZenohBus(ZenohSettings(listen_ports=(0,), connect_ports=(port,)))
        tls = tls_files(keydir, ident)
        lp, cp = ((port,), ()) if ident == PLANT else ((0,), (port,))
        return ZenohBus(ZenohSettings(listen_ports=lp, connect_ports=cp, tls=tls, acl=acl))

    with peer(PLANT) as p, peer("v1") as v1, peer("v2") as v2, peer(None) as out:
        schedules = p.subscribe("formation/fleet/vehicle/*/schedule", capacity=1000)
        poses = v1.subscribe("formation/fleet/plant/**", capacity=1000)

        def genuine_arrives() -> bool:  # the links are up (warm-up payloads, not counted)
            v1.publish(sk("v1"), b"warm-up")
            p.publish(pk("v1"), b"warm-up")
            return schedules.wait(0.05) and poses.wait(0.05)

        assert wait_for(genuine_arrives, 10.0, poll=0.0)
        schedules.drain()
        poses.drain()
        genuine = [f"genuine-{i}".encode() for i in range(20)]
        for g in genuine:
            for bus in (v2, out):
                bus.publish(sk("v1"), b"forged")
                bus.publish(pk("v1"), b"forged")
            v1.publish(sk("v1"), g)
            p.publish(pk("v1"), g)
            time.sleep(0.02)
        time.sleep(0.3)
        for inbox in (schedules, poses):
            got = [r.payload for r in inbox.drain() if r.payload != b"warm-up"]
            assert got == genuine  # every genuine one, in order, and nothing forged


# ---------------------------------------------------------------------------------------------
# the closed loop in one process: the plant stand-in equals the in-vehicle plant


@pytest.fixture(scope="module")
def two_laws(tmp_path_factory: pytest.TempPathFactory) -> ModeLaws:
    sc = _two_vehicle_scenario()
    return compile_mode_laws(sc.formation, sc.trajectory.alpha, tmp_path_factory.mktemp("laws"))


def _closed_loop(sc: Scenario, laws: ModeLaws, remote: bool, duration: float) -> dict:
    clock = Clock(0.0)
    hub = LocalHub(clock)
    coord = Coordinator(sc, laws, hub.connect(), epoch=1, clock=clock)
    mode = "remote" if remote else "local"
    nodes = [
        VehicleNode(vehicle_config(sc, v), laws, hub.connect(), epoch=1, clock=clock, plant=mode)
        for v in sc.tree.ids
    ]
    plant = None
    if remote:
        config = PlantConfig(
            tuple(sc.tree.ids), np.asarray(sc.initial_poses, dtype=float),
            float(sc.reference_goal[2]), float(sc.formation.h),
        )  # fmt: skip
        plant = PlantNode(config, hub.connect(), epoch=2, clock=clock)
    tick, delta = nodes[0].settings.tick, coord.scheme.delta
    k = j = 0
    while j * tick <= duration + 1e-9:
        t = j * tick
        while k * delta <= t + 1e-9:
            clock.t = k * delta
            coord.step(k * delta)
            k += 1
        clock.t = t
        if plant is not None:
            plant.step(t)
        for node in nodes:
            node.step(t)
        j += 1
    return {
        "vehicles": [n.report() for n in nodes],
        "plant": None if plant is None else plant.report(),
    }


@pytest.mark.slow
def test_vehicles_driving_the_plant_stand_in_equal_the_in_vehicle_plant(
    two_laws: ModeLaws,
) -> None:
    """Fake clock, disturbances off: every tick's pose of the plant stand-in (driven by the
    schedules) equals the in-vehicle plant's to 1e-9 m, through corners switching inside ticks,
    entry stops and the formation law; the schedules' switch times are what do it, with a
    schedule sent only when the plant's wheels would change (or its horizon half run out)."""
    sc = _two_vehicle_scenario()
    local = _closed_loop(sc, two_laws, False, 6.0)
    remote = _closed_loop(sc, two_laws, True, 6.0)
    plant = remote["plant"]
    assert plant is not None and plant["rejected"] == {} and plant["gate_rejected"] == {}
    for i, vid in enumerate(sc.tree.ids):
        lp = local["vehicles"][i].poses
        truth = np.asarray(plant["poses"][vid])
        assert truth.shape == lp.shape
        gap = float(np.max(np.abs(truth - lp)))
        assert gap < 1e-9, (vid, gap)
        assert float(np.ptp(lp[:, 0])) > 0.5  # it did drive
    assert local["vehicles"][1].formation_evaluations > 20
    # sent only when the wheels change: at most once per formation instant jh, per parameter
    # message and per half horizon (the watchdog's renewal), not once per tick (301 ticks)
    rs = RuntimeSettings()
    per_s = 1.0 / sc.formation.h + 1.0 / sc.trajectory.delta + 2.0 / rs.schedule_horizon
    bound = math.ceil(6.0 * per_s) + 1
    assert bound < 6.0 / rs.tick  # the bound is tighter than one per tick
    for vid in sc.tree.ids:
        assert 0 < plant["schedules_applied"][vid] <= bound, (vid, bound)


# ---------------------------------------------------------------------------------------------
# real processes: the plant killed


def _plant_fleet(tmp_path: Path, duration: float) -> tuple[Scenario, FleetPlan, Path]:
    """The default scenario's fleet with the plant stand-in; its coordinator's checkpoint."""
    sc = default_scenario()
    compile_mode_laws(sc.formation, sc.trajectory.alpha, None)
    plan = FleetPlan(
        vehicle_ids=tuple(sc.tree.ids), workdir=tmp_path / "work", duration=duration,
        port=free_port(), wait=90.0, plant=True,
        prefix=realtime_prefix((*sc.tree.ids, "coordinator", "plant")),
    )  # fmt: skip
    return sc, plan, plan.workdir / "coordinator.state.json"


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="process control is POSIX/Linux")
def test_kill_9_of_the_plant_puts_every_vehicle_in_safe_mode(tmp_path: Path) -> None:
    """The plant stand-in killed mid-manoeuvre: every vehicle, without a fresh pose for
    ``pose_timeout`` (0.3 s, the hold), stands in safe mode and publishes no state (so the
    coordinator holds the fleet); no vehicle tick past that bound is active; counted."""
    sc, plan, state = _plant_fleet(tmp_path, 6.0)
    with Fleet(plan, env={"OPENBLAS_NUM_THREADS": "1"}) as fleet:
        fleet.start_all()
        assert wait_for(state.exists, 120.0, poll=0.05)
        time.sleep(1.0)
        fleet.kill9(PLANT_NAME)
        rc = fleet.wait_coordinator(120.0)
        codes = fleet.stop()
    assert rc == 0 and codes[PLANT_NAME] == -signal.SIGKILL
    assert {codes[v] for v in sc.tree.ids} == {0}
    lines = (plan.workdir / "plant-0.trace").read_text().splitlines()
    cells = 1 + 3 * len(sc.tree.ids)  # (the last line may be cut by the kill)
    last_pose = max(float(x.split()[0]) for x in lines if len(x.split()) == cells)
    safe_settings = RuntimeSettings()
    for vid in sc.tree.ids:
        rep = json.loads(fleet.reports(vid)[0].read_text())
        times = np.asarray(rep["times"])
        safe = np.asarray(rep["safe_mode"], dtype=bool)
        after = times > last_pose + 0.02 + safe_settings.pose_timeout
        assert after.sum() > 50, vid  # the vehicle went on ticking
        assert safe[after].all(), vid  # and stood in safe mode
        assert rep["plant_link"]["lost_events"] == 1, vid
        assert np.any(~safe[times < last_pose]), vid  # it was driving before


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="process control is POSIX/Linux")
def test_kill_9_and_restart_of_the_plant_resumes_from_its_checkpoint(tmp_path: Path) -> None:
    """The plant stand-in killed mid-manoeuvre and restarted 1 s later: it goes on from its
    checkpoint (the true poses of its last tick, not the scenario's start), every vehicle stands
    in safe mode while it is gone and drives again once its poses are back, and the fleet still
    docks: every vehicle ends within its slot tolerance, nobody collides, every process exits
    0 (the killed plant: SIGKILL)."""
    sc, plan, state = _plant_fleet(tmp_path, 20.0)
    checkpoint = plan.workdir / "plant.state.json"
    with Fleet(plan, env={"OPENBLAS_NUM_THREADS": "1"}) as fleet:
        fleet.start_all()
        assert wait_for(state.exists, 120.0, poll=0.05)
        time.sleep(1.0)  # mid-manoeuvre
        fleet.kill9(PLANT_NAME)
        saved = json.loads(checkpoint.read_text())
        time.sleep(1.0)
        fleet.start(PLANT_NAME)
        rc = fleet.wait_coordinator(240.0)
        time.sleep(0.3)
        codes = fleet.stop()
    assert rc == 0 and {codes[v] for v in (*sc.tree.ids, PLANT_NAME)} == {0}
    reports = [json.loads(p.read_text()) for p in fleet.reports(PLANT_NAME)]
    assert len(reports) == 1  # the killed plant wrote none
    (plant,) = reports
    start = np.asarray(sc.initial_poses, dtype=float)
    moved = 0.0
    for k, vid in enumerate(sc.tree.ids):
        first = np.asarray(plant["poses"][vid][0], dtype=float)
        np.testing.assert_array_equal(first, saved["poses"][vid])  # from the checkpoint
        moved = max(moved, float(np.hypot(*(first[:2] - start[:2, k]))))
        rep = json.loads(fleet.reports(vid)[0].read_text())
        times = np.asarray(rep["times"])
        safe = np.asarray(rep["safe_mode"], dtype=bool)
        gone = (times > saved["time"] + 0.02 + RuntimeSettings().pose_timeout) & (
            times < plant["times"][0] - 0.05
        )
        assert gone.sum() > 20 and safe[gone].all(), vid  # safe mode while it was gone
        assert not safe[times > plant["times"][0] + 1.0].all(), vid  # driving again after
    assert moved > 0.05  # the checkpoint is not the scenario's start: the fleet had moved
    final = np.array([plant["poses"][v][-1][:2] for v in sc.tree.ids]).T
    slots = np.asarray(sc.goal_slots(), dtype=float)[:2]
    assert np.hypot(*(final - slots)).max() <= sc.slot_tolerance
    poses = np.array([plant["poses"][v] for v in sc.tree.ids])  # (M, T, 3)
    gaps = [
        np.hypot(*(poses[i, :, :2] - poses[j, :, :2]).T).min()
        for i in range(len(sc.tree.ids))
        for j in range(i)
    ]
    assert min(gaps) > 2 * sc.vehicle_radius


# ---------------------------------------------------------------------------------------------
# the accounting, the checkpoint, the command line


def test_schedule_and_pose_accounting_against_hand_counted_reports() -> None:
    """``communication`` with a plant report and vehicles' ``plant_link`` written by hand: the
    counts follow the definitions (docs/runtime.md), not the code that writes real reports."""
    from formation_mpc.runtime.record import communication

    coord = {
        "epoch": 7, "messages": 0, "dropped_out": 0, "dropped_seqs": [], "rejected": {},
        "state_seqs": {}, "log": {"sample_times": [100.0]}, "t_start": 100.0,
    }  # fmt: skip

    def vehicle(name: str, epoch: int, pose_seqs: list[list[int]], inj: int) -> dict:
        return {
            "vehicle": name, "sent": 0, "dropped_out": 0, "param_seqs": [],
            "gate_rejected": {}, "parent_gate_rejected": {}, "rejected": {},
            "latency_ms": [], "flags": [], "times": [],
            "plant_link": {
                "epoch": epoch, "schedules_sent": 12, "schedules_dropped_out": 2,
                "schedule_dropped_seqs": [3, 8], "pose_seqs": pose_seqs,
                "pose_gate_rejected": {"injected-loss": inj, "bad-mac": 4},
                "pose_rejected": {"too-old": 1}, "lost_events": 1,
            },
        }  # fmt: skip

    # plant: 30 poses sent, 2 dropped at the sender (a's seqs 5 and 6); schedules of a: seqs
    # 0..11 in range, 3 and 8 dropped at a, 9 queued -> 1 lost; of b: 0..11, 3 and 8 dropped,
    # 10 queued -> 0; the plant's 1 injected incoming drop -> 1 - 1 = 0 lost
    plant = {
        "epoch": 9, "sent": 30, "dropped_out": 2, "dropped_seqs": {"a": [5, 6], "b": []},
        "gate_rejected": {"injected-loss": 1, "wrong-sender": 3}, "rejected": {"too-old": 2},
        "schedule_seqs": {"a": [[1, 0, 11, 9]], "b": [[2, 0, 11, 10]]},
    }  # fmt: skip
    # a got poses 0..14 except 5, 6 (dropped) and one more (lost): 13 expected, 12 got
    # b got 0..14 with 2 injected drops at b: 15 expected, 13 got, 2 injected -> 0 lost
    a = vehicle("a", 1, [[9, 0, 14, 12]], inj=0)
    b = vehicle("b", 2, [[9, 0, 14, 13]], inj=2)
    comm = communication([coord], {"a": [a], "b": [b]}, 5.0, [plant])
    assert comm["messages_sent_schedules"] == 24 and comm["messages_sent_poses"] == 30
    assert comm["messages_sent"] == 24 + 30
    assert comm["messages_lost_schedules"] == 0
    assert comm["messages_lost_poses"] == 1
    assert comm["messages_lost"] == 1
    # the plant's 2 out and 1 in, a's 2 and b's 2 schedules out, b's 2 poses in
    assert comm["messages_dropped_injected"] == 2 + 1 + 2 + 2 + 2
    assert comm["messages_rejected"] == {
        "schedule:wrong-sender": 3, "schedule:too-old": 2, "pose:bad-mac": 8, "pose:too-old": 2,
    }  # fmt: skip
    assert comm["stale_events"] == 2  # each vehicle lost the plant once


def test_the_plant_checkpoint_is_the_truth_across_its_restart(tmp_path: Path) -> None:
    """A plant run (fake clock) writes its true poses every tick; a new plant started from the
    file goes on from them exactly."""
    clock = Clock(10.0)
    hub = LocalHub(clock)
    plant = plant_at(clock, hub)
    plant.step(10.0)
    msg = schedule([10.0, 10.3], [(0.5, 0.5), (0.0, 0.0)])
    hub.connect().publish(sk("v1"), encode_schedule(msg))

    def sleep(dt: float) -> None:
        clock.t += dt

    state = tmp_path / "plant.json"
    plant.run(0.2, sleep=sleep, state_file=state)
    saved = json.loads(state.read_text())
    assert saved["poses"]["v1"][0] == pytest.approx(1.0 * (saved["time"] - 10.0), abs=1e-12)
    again = PlantNode(
        plant.config, LocalHub(clock).connect(), epoch=8, clock=clock, initial=saved["poses"]
    )
    np.testing.assert_array_equal(again.poses, plant.poses)


@pytest.mark.parametrize(
    ("args", "field"),
    [(["--tick", "-1"], "--tick"), (["--connect", "70000"], "--connect")],
)
def test_plant_command_rejects_bad_options_in_one_line(args: list[str], field: str) -> None:
    import subprocess

    proc = subprocess.run(
        [sys.executable, "-m", "formation_mpc.cli", "plant", *args, "--duration", "1"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith(f"error: {field}:"), proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="process control is POSIX/Linux")
def test_plant_process_with_keys_under_attack_exits_on_sigterm(
    tmp_path: Path, keydir: Path
) -> None:
    """A keyed plant process (TLS + ACL + tags): v2's schedules on v1's key (ACL) and with v1's
    column (gate), v1's own from the future and 1 s old, are never applied; v1's genuine ones
    are; v2's robot never moves; SIGTERM ends it within 1 s with its report written."""
    import os
    import subprocess

    from formation_mpc.scenario.dump import scenario_to_toml

    doc = {
        "scenario": {"name": "pair"},
        "reference": {"initial": [0.0, 0.5, 0.0]},
        "vehicles": [
            {"id": "v1", "parent": "reference", "offset": [0.0, 0.0]},
            {"id": "v2", "parent": "v1", "offset": [-0.8, 0.0], "initial": [-0.8, 0.5, 0.0]},
        ],
    }
    scenario = tmp_path / "pair.toml"
    scenario.write_text(scenario_to_toml(parse_scenario(doc, "pair")), encoding="utf-8")
    report, port = tmp_path / "plant.json", free_port()
    cmd = [
        sys.executable, "-m", "formation_mpc.cli", "plant", "--scenario", str(scenario),
        "--keys", str(keydir), "--port", str(port), "--connect", str(free_port()),
        "--duration", "60", "--no-noise", "--report", str(report),
    ]  # fmt: skip
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    acl = access_control(load_keyring(keydir, PLANT).identities)
    v1, v2 = (load_keyring(keydir, v) for v in IDS)
    genuine = 0
    try:
        peers = [
            ZenohBus(ZenohSettings(connect_ports=(port,), tls=tls_files(keydir, v), acl=acl))
            for v in IDS
        ]
        with peers[0] as b1, peers[1] as b2:
            poses = b1.subscribe(pk("v1"), gate=Gate("pose", v1, {PLANT: 0}))
            poses2 = b2.subscribe(pk("v2"), gate=Gate("pose", v2, {PLANT: 1}))

            def linked() -> bool:  # both peers hear the plant (their links are up)
                return (poses.received > 0 and poses2.received > 0) or proc.poll() is not None

            assert wait_for(linked, 60.0)
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            drive = [(1.0, 1.0), (0.0, 0.0)]
            for k in range(10):
                now = time.time()
                ok = replace(
                    schedule([now, now + 0.05], [(0.25, 0.25), (0.0, 0.0)], seq=2 * k, epoch=5),
                    flags=RELATIVE,
                )
                b1.publish(sk("v1"), v1.seal(encode_schedule(ok), (PLANT,)))
                genuine += 1
                bad = schedule([now, now + 0.5], drive, seq=2 * k + 1, epoch=5)
                b2.publish(sk("v1"), v2.seal(encode_schedule(bad), (PLANT,)))  # ACL
                forged = schedule([now, now + 0.5], drive, seq=k, vehicle=0, epoch=6)
                b2.publish(sk("v2"), v2.seal(encode_schedule(forged), (PLANT,)))
                time.sleep(0.06)
            now = time.time()
            for seq, t0 in ((100, now + 1.0), (101, now - 1.0)):  # v1's own, out of window
                msg = schedule([t0, t0 + 0.5], drive, seq=seq, epoch=5)
                b1.publish(sk("v1"), v1.seal(encode_schedule(msg), (PLANT,)))
            time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=1.0)  # the bound: exit on SIGTERM within 1 s
        assert proc.returncode == 0, proc.stderr.read().decode() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    rep = json.loads(report.read_text(encoding="utf-8"))
    assert rep["schedules_applied"] == {"v1": genuine, "v2": 0}
    assert rep["gate_rejected"] == {"wrong-vehicle": 10}
    assert rep["rejected"] == {"from-future": 1, "too-old": 1}
    v2_poses = np.asarray(rep["poses"]["v2"])
    np.testing.assert_allclose(v2_poses, np.tile([-0.8, 0.5, 0.0], (len(v2_poses), 1)), atol=1e-12)
    # v1 moved by its genuine schedules only (0.5 m/s for at most 50 ms each; one forged
    # schedule applied would add up to 2 m/s for 0.5 s)
    v1_x = np.asarray(rep["poses"]["v1"])[:, 0]
    assert 0.0 < v1_x[-1] - v1_x[0] <= genuine * 0.5 * 0.05 + 1e-9

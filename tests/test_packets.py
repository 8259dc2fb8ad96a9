"""Packets that crashed or hung a process (issue 18 item 2): never trust a field from the wire.

The three defects: a state message from an unknown sender id with column 99 (the coordinator
died with IndexError); a schedule with column 99 (the plant died with IndexError); a parameter
message with the coordinator's epoch and seq + 2**40 (rejected by the filter, but the record's
loss count then looped over 2**40 numbers). Each at the gate or record level (fast) and sent
into a running fleet, plain and keyed (an insider with a vehicle's own keys and certificate):
every process keeps running and the run is collected within its duration + 5 s.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from tests.test_transport import _two_vehicle_scenario

from formation_mpc.errors import InputError
from formation_mpc.formation.laws import compile_mode_laws
from formation_mpc.onboard.auth import KeyRing, load_keyring
from formation_mpc.onboard.messages import (
    ParameterMessage,
    StateMessage,
    decode_parameters,
    decode_state,
    encode,
)
from formation_mpc.runtime.bus import (
    PLANT,
    LocalHub,
    ZenohBus,
    ZenohSettings,
    params_key,
    schedule_key,
    state_key,
)
from formation_mpc.runtime.config import vehicle_config
from formation_mpc.runtime.coordinator_node import Coordinator
from formation_mpc.runtime.gate import Gate, parse_key
from formation_mpc.runtime.keys import init_keys, tls_files
from formation_mpc.runtime.launch import (
    COORDINATOR_NAME,
    PLANT_NAME,
    Fleet,
    FleetPlan,
    collect,
    free_port,
)
from formation_mpc.runtime.plant_node import PlantNode, plant_config
from formation_mpc.runtime.record import communication
from formation_mpc.runtime.schedule import ScheduleMessage, encode_schedule
from formation_mpc.runtime.security import access_control
from formation_mpc.runtime.vehicle_node import VehicleNode
from formation_mpc.scheme.config import SchemeOptions
from formation_mpc.scheme.coordinator import Scheme

RUN = "t1"
IDS = ("lead", "f1")


def state(epoch: int, seq: int, vehicle: int, t: float) -> StateMessage:
    return StateMessage(epoch, seq, t, vehicle, (0.0, 0.6, 0.0), t)


def schedule(epoch: int, seq: int, vehicle: int, t: float) -> ScheduleMessage:
    return ScheduleMessage(
        epoch=epoch, seq=seq, send_time=t, vehicle=vehicle, times=(t, t + 0.1),
        wheels=((0.5, 0.5), (0.0, 0.0)),
    )  # fmt: skip


def params(epoch: int, seq: int, t: float, target: int = -1) -> ParameterMessage:
    return ParameterMessage(
        epoch=epoch, seq=seq, send_time=t, sample_time=t, matrix=(0.0,) * 8, state=(0.0,) * 3,
        mode=3, target=target, flags=4 if target >= 0 else 0,
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# the gate


def test_keys_of_another_run_are_rejected_as_wrong_run() -> None:
    assert parse_key("formation/r9/vehicle/v1/state") == ("r9", "state", "v1")
    assert parse_key("formation/r9/params") == ("r9", "params", "coordinator")
    assert parse_key("formation/params") is None  # the old layout is not a fleet key
    assert parse_key("formation/" + "x" * 33 + "/params") is None
    gate = Gate("state", None, {"v1": 0}, run=RUN)
    frame = encode(state(1, 0, 0, 1.0))
    assert gate(state_key("other", "v1"), frame) == "wrong-run"
    assert gate(params_key(RUN), frame) == "wrong-key"
    assert gate(state_key(RUN, "v1"), frame)[0] == "v1"
    with pytest.raises(InputError, match=r"^run: "):
        Gate("params", run="a/b")
    with pytest.raises(InputError, match=r"^columns: "):
        Gate("state", None)  # a state gate without the senders' columns would bind nothing


@pytest.fixture(scope="module")
def keydir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("keys") / "fleet"
    init_keys(d, list(IDS))
    return d


@pytest.mark.parametrize("keyed", [False, True])
def test_unknown_sender_and_foreign_columns_rejected_at_the_gate(keyed: bool, keydir: Path) -> None:
    """A state or schedule on an unknown vehicle's key (column 99) is ``unknown-sender``
    (before any HMAC), one with column 99 on a known vehicle's key ``wrong-vehicle``; a
    parameter message for vehicle 5 of a fleet of 2 ``wrong-target``."""
    lead: KeyRing | None = load_keyring(keydir, "lead") if keyed else None

    def seal(frame: bytes, to: str) -> bytes:
        return frame if lead is None else lead.seal(frame, (to,))

    ring = (lambda who: load_keyring(keydir, who)) if keyed else (lambda who: None)
    columns = {"lead": 0, "f1": 1}
    sgate = Gate("state", ring("coordinator"), columns, run=RUN)
    pgate = Gate("schedule", ring(PLANT), columns, run=RUN)
    t = time.time()
    bad_state = seal(encode(state(1, 0, 99, t)), "coordinator")
    bad_sched = seal(encode_schedule(schedule(1, 0, 99, t)), PLANT)
    assert sgate(state_key(RUN, "zz"), bad_state) == "unknown-sender"
    assert sgate(state_key(RUN, "lead"), bad_state) == "wrong-vehicle"
    assert pgate(schedule_key(RUN, "zz"), bad_sched) == "unknown-sender"
    assert pgate(schedule_key(RUN, "lead"), bad_sched) == "wrong-vehicle"
    good = seal(encode(state(1, 1, 0, t)), "coordinator")
    assert sgate(state_key(RUN, "lead"), good)[0] == "lead"  # nothing poisoned
    vgate = Gate("params", None, run=RUN, fleet=2)
    assert vgate(params_key(RUN), encode(params(1, 0, t, target=5))) == "wrong-target"
    assert vgate(params_key(RUN), encode(params(1, 1, t, target=1)))[0] == "coordinator"


# ---------------------------------------------------------------------------------------------
# the loops (in process, fake clock)


def test_coordinator_survives_an_unknown_sender_with_column_99() -> None:
    sc = _two_vehicle_scenario()
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, None)
    now = [1000.0]
    hub = LocalHub(clock=lambda: now[0])
    coord = Coordinator(sc, laws, hub.connect(), epoch=1, clock=lambda: now[0], run=RUN)
    tx = hub.connect()
    tx.publish(state_key(RUN, "zz"), encode(state(1, 0, 99, now[0])))  # was: IndexError
    tx.publish(state_key(RUN, "lead"), encode(state(1, 0, 99, now[0])))
    tx.publish(state_key(RUN, "lead"), encode(state(1, 1, 0, now[0])))  # genuine
    coord.step(now[0])
    rep = coord.report()
    assert rep.rejected == {"unknown-sender": 1, "wrong-vehicle": 1}
    assert coord.seen[0] == now[0] and coord.seen[1] == -np.inf


def test_plant_survives_a_schedule_with_column_99_and_a_seq_jump() -> None:
    sc = _two_vehicle_scenario()
    now = [1000.0]
    hub = LocalHub(clock=lambda: now[0])
    plant = PlantNode(plant_config(sc, no_noise=True), hub.connect(), epoch=1,
                      clock=lambda: now[0], run=RUN)  # fmt: skip
    plant.step(now[0])
    tx = hub.connect()
    tx.publish(schedule_key(RUN, "zz"), encode_schedule(schedule(1, 0, 99, now[0])))
    tx.publish(schedule_key(RUN, "lead"), encode_schedule(schedule(1, 0, 99, now[0])))
    tx.publish(schedule_key(RUN, "lead"), encode_schedule(schedule(1, 0, 0, now[0])))
    tx.publish(schedule_key(RUN, "lead"), encode_schedule(schedule(1, 2**40, 0, now[0])))
    now[0] += 0.02
    plant.step(now[0])
    tx.publish(schedule_key(RUN, "lead"), encode_schedule(schedule(1, 1, 0, now[0])))
    now[0] += 0.02
    plant.step(now[0])
    rep = plant.report()
    assert rep["gate_rejected"] == {"unknown-sender": 1, "wrong-vehicle": 1}
    assert rep["rejected"] == {"seq-jump": 1}  # and it did not become the newest:
    assert rep["schedules_applied"] == {"lead": 2, "f1": 0}  # seq 1 after it was applied
    assert rep["schedule_seqs"] == {"lead": [[1, 0, 1, 2]], "f1": []}  # 2**40: in no range


def test_a_parameter_seq_plus_2_40_is_rejected_and_counted_in_bounded_time() -> None:
    """The filter rejects it (``seq-jump``), it enters no sequence range, and the record's
    counts of the run come out at once, with nothing lost."""
    sc = _two_vehicle_scenario()
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, None)
    now = [1000.0]
    hub = LocalHub(clock=lambda: now[0])
    node = VehicleNode(vehicle_config(sc, "lead"), laws, hub.connect(), epoch=1,
                       clock=lambda: now[0], run=RUN)  # fmt: skip
    tx = hub.connect()
    for seq in (0, 1):
        tx.publish(params_key(RUN), encode(params(1, seq, now[0])))
        node.step(now[0])
        now[0] += 0.02
    tx.publish(params_key(RUN), encode(params(1, 1 + 2**40, now[0])))
    tx.publish(params_key(RUN), encode(params(1, 2, now[0])))
    node.step(now[0])
    rep = node.report().to_dict()
    assert rep["rejected"] == {"seq-jump": 1}
    assert rep["accepted"] == 3  # seq 2 after it: not poisoned
    assert rep["param_seqs"] == [[1, 0, 2, 3]]
    coord = {
        "epoch": 1, "messages": 3, "dropped_out": 0, "dropped_seqs": [], "rejected": {},
        "state_seqs": {}, "log": {"sample_times": [999.0]}, "t_start": 999.0,
    }  # fmt: skip
    start = time.perf_counter()
    comm = communication([coord], {"lead": [rep]}, duration=5.0)
    assert time.perf_counter() - start < 0.5
    assert comm["messages_lost_params"] == 0
    assert comm["messages_rejected"] == {"filter:seq-jump": 1}


def test_the_loss_count_never_walks_a_range() -> None:
    """Reports whose ranges reach 2**40 (as an older receiver recorded an implausible seq):
    clipped to what the sender says it published, counted in bounded time; an epoch no sender
    reported counts nothing as lost."""
    coord = {
        "epoch": 7, "messages": 10, "dropped_out": 1, "dropped_seqs": [4], "rejected": {},
        "state_seqs": {"a": [[3, 0, 2**40, 12], [99, 0, 2**41, 2]]},
        "state_superseded": {"a": [[3, 12, 14, 3]]},
        "log": {"sample_times": [100.0]}, "t_start": 100.0,
    }  # fmt: skip
    vehicle = {
        "vehicle": "a", "epoch": 3, "sent": 16, "dropped_out": 1, "dropped_seqs": [15],
        "param_seqs": [[7, 0, 2**40, 9], [8, 0, 2**42, 2]], "gate_rejected": {},
        "parent_gate_rejected": {}, "rejected": {}, "latency_ms": [], "flags": [], "times": [],
    }  # fmt: skip
    start = time.perf_counter()
    comm = communication([coord], {"a": [vehicle]}, duration=5.0)
    assert time.perf_counter() - start < 0.5
    # params: epoch 7's seqs 0..9 less 4 (dropped at the coordinator) = 9, 9 got; epoch 8: no
    # coordinator had it (forged): nothing lost. States: 0..14 of epoch 3 (15 dropped at the
    # vehicle), 12 queued + 3 superseded; epoch 99 was never sent
    assert comm["messages_lost_params"] == 0
    assert comm["messages_lost_states"] == 0
    assert comm["messages_superseded_states"] == 3
    coord["state_seqs"] = {"a": [[3, 0, 2**40, 10]]}  # two of 0..14 missing
    assert communication([coord], {"a": [vehicle]}, duration=5.0)["messages_lost_states"] == 2


def test_a_full_state_queue_supersedes_its_oldest_not_an_overflow() -> None:
    """The coordinator uses each vehicle's newest state only: a burst beyond the queue (a
    stalled loop, the start-up's compile, an insider's own authentic flood) drops the oldest
    for newer ones, counted as superseded, not as ``overflow`` (lost)."""
    sc = _two_vehicle_scenario()
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, None)
    now = [1000.0]
    hub = LocalHub(clock=lambda: now[0])
    coord = Coordinator(sc, laws, hub.connect(), epoch=1, clock=lambda: now[0], run=RUN)
    coord._run_start = 0.0
    tx = hub.connect()
    for seq in range(200):
        tx.publish(state_key(RUN, "lead"), encode(state(5, seq, 0, now[0] - 0.2 + 1e-3 * seq)))
    coord.step(now[0])
    rep = coord.report()
    assert coord.states.rejected == {}
    assert coord.states.superseded == 200 - 64
    assert rep.state_seqs == {"lead": [[5, 136, 199, 64]], "f1": []}
    assert rep.state_superseded == {"lead": [[5, 0, 135, 136]], "f1": []}
    assert coord.measured[:, 0].tolist() == [0.0, 0.6, 0.0]


# ---------------------------------------------------------------------------------------------
# real processes: the packets sent into a running fleet


class Injector:
    """Sends the crash and hang packets into a fleet every 0.1 s, from its own session on the
    fleet's port: plain (anyone on loopback) or keyed (an insider: ``lead``'s own keys and
    certificate). Learns the genuine epochs and seqs from the traffic it hears."""

    def __init__(self, bus: ZenohBus, ring: KeyRing | None) -> None:
        self.bus, self.ring = bus, ring
        self.params = bus.subscribe(params_key(RUN), capacity=4096)
        self.states = bus.subscribe(state_key(RUN, "lead"), capacity=4096)
        self.sent: dict[str, int] = {}
        self.stop = threading.Event()
        self.last: dict[str, Any] = {}

    def _hear(self) -> None:
        rows = self.params.drain()
        if rows:  # (a sealed payload: the frame, then the tags)
            self.last["params"] = decode_parameters(rows[-1].payload[:140])
        rows = self.states.drain()
        if rows:
            self.last["state"] = decode_state(rows[-1].payload[:80])

    def put(self, what: str, key: str, frame: bytes, to: tuple[str, ...]) -> None:
        data = frame if self.ring is None else self.ring.seal(frame, to)
        self.bus.publish(key, data)
        self.sent[what] = self.sent.get(what, 0) + 1

    def run(self, seconds: float) -> None:
        """Inject for ``seconds`` (or until :attr:`stop`)."""
        end = time.monotonic() + seconds
        while not self.stop.wait(0.1) and time.monotonic() < end:
            self._hear()
            t = time.time()
            # (1) an unknown sender's state with column 99; column 99 on lead's own key
            zz = encode(state(1, 0, 99, t))
            self.put("state-zz", state_key(RUN, "zz"), zz, ("coordinator",))
            self.put("state-99", state_key(RUN, "lead"), zz, ("coordinator", "f1"))
            # (2) a schedule with column 99: on an unknown vehicle's key and on lead's own
            sched = encode_schedule(schedule(1, 0, 99, t))
            self.put("schedule-zz", schedule_key(RUN, "zz"), sched, (PLANT,))
            self.put("schedule-99", schedule_key(RUN, "lead"), sched, (PLANT,))
            # (3) seq + 2**40 on a genuine epoch: the coordinator's parameters (plain: anyone;
            # keyed: under the insider's own tag), lead's own state and schedule (its schedules'
            # epoch is its states')
            if "params" in self.last:
                m = self.last["params"]
                jump = ParameterMessage(
                    epoch=m.epoch, seq=m.seq + 2**40, send_time=t, sample_time=t,
                    matrix=m.matrix, state=m.state, mode=m.mode, target=-1, flags=m.flags & 2,
                )  # fmt: skip
                self.put("params-jump", params_key(RUN), encode(jump), ("f1",))
            if "state" in self.last:
                s = self.last["state"]
                own = StateMessage(s.epoch, s.seq + 2**40, t, 0, s.pose, t, s.flags)
                self.put("state-jump", state_key(RUN, "lead"), encode(own), ("coordinator", "f1"))
                q = ScheduleMessage(
                    epoch=s.epoch, seq=s.seq + 2**40, send_time=t, vehicle=0,
                    times=(t, t + 0.05), wheels=((0.0, 0.0), (0.0, 0.0)),
                )  # fmt: skip
                self.put("schedule-jump", schedule_key(RUN, "lead"), encode_schedule(q), (PLANT,))


# where each packet ends, by mode: (report, its counter, reason, packet); and the reasons that
# must not appear at all (keyed: the ACL admits an insider's puts on its own keys only)
PLAIN = (
    [
        ("coordinator", "rejected", "unknown-sender", "state-zz"),
        ("coordinator", "rejected", "wrong-vehicle", "state-99"),
        ("plant", "gate_rejected", "unknown-sender", "schedule-zz"),
        ("plant", "gate_rejected", "wrong-vehicle", "schedule-99"),
        ("plant", "rejected", "seq-jump", "schedule-jump"),
        ("lead", "rejected", "seq-jump", "params-jump"),
        ("f1", "rejected", "seq-jump", "params-jump"),
    ],
    [],
)
KEYED = (
    [
        ("coordinator", "rejected", "wrong-vehicle", "state-99"),
        ("coordinator", "rejected", "seq-jump", "state-jump"),
        ("f1", "parent_gate_rejected", "seq-jump", "state-jump"),
        ("plant", "gate_rejected", "wrong-vehicle", "schedule-99"),
        ("plant", "gate_rejected", "seq-jump", "schedule-jump"),
    ],
    [
        ("coordinator", "rejected", "unknown-sender"),
        ("plant", "gate_rejected", "unknown-sender"),
        ("lead", "rejected", "seq-jump"),
        ("lead", "gate_rejected", "wrong-sender"),
    ],
)


@pytest.mark.skipif(sys.platform != "linux", reason="process control is POSIX/Linux")
@pytest.mark.parametrize(
    ("keyed", "expect"), [(False, PLAIN), (True, KEYED)], ids=["plain", "keyed"]
)
@pytest.mark.slow
def test_a_fleet_under_the_crash_packets_keeps_running(
    tmp_path: Path, keydir: Path, keyed: bool, expect: tuple[list[Any], list[Any]]
) -> None:
    """The two-vehicle fleet with the plant stand-in, 4 s, under every packet above 10 times a
    second for 3 s: every process runs to the end and exits 0 on SIGTERM, the coordinator ends
    within its duration + 5 s of the start, the run is collected in under 5 s, every packet
    that reached a gate or filter is rejected and counted there, no genuine message is lost."""
    from formation_mpc.scenario.dump import scenario_to_toml

    sc = _two_vehicle_scenario()
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, None)  # (the processes' cache)
    scenario = tmp_path / "two.toml"
    scenario.write_text(scenario_to_toml(sc), encoding="utf-8")
    duration = 4.0
    plan = FleetPlan(
        vehicle_ids=IDS, workdir=tmp_path / "work", duration=duration, port=free_port(),
        scenario_file=scenario, keys=keydir if keyed else None, wait=90.0, plant=True, run=RUN,
    )  # fmt: skip
    ring = load_keyring(keydir, "lead") if keyed else None
    acl = access_control(load_keyring(keydir, PLANT).identities) if keyed else None
    settings = ZenohSettings(
        listen_ports=(0,), connect_ports=(plan.port,),
        tls=tls_files(keydir, "lead") if keyed else None, acl=acl,
    )  # fmt: skip
    with Fleet(plan) as fleet:
        fleet.start_all()
        started = time.monotonic()
        with ZenohBus(settings) as bus:
            inj = Injector(bus, ring)  # while the coordinator runs its periods
            thread = threading.Thread(target=inj.run, args=(duration - 1.0,), daemon=True)
            thread.start()
            rc = fleet.wait_coordinator(duration + 5.0)
            ended = time.monotonic()
            running = set(fleet.running())
            inj.stop.set()
            thread.join(5.0)
        codes = fleet.stop()
        t0 = time.monotonic()
        _, comm = collect(fleet, sc, Scheme(sc, laws, SchemeOptions.from_scenario(sc)))
        collected = time.monotonic() - t0
    assert rc == 0, (plan.workdir / "coordinator.log").read_text(errors="replace")[-2000:]
    assert ended - started < duration + 5.0
    assert running == {PLANT_NAME, *IDS}  # every other process was still up at the end
    assert codes == {PLANT_NAME: 0, "lead": 0, "f1": 0, COORDINATOR_NAME: 0}
    assert collected < 5.0
    n = inj.sent
    # 10 a second for 3 s; the parameter jump once the first period's message was heard (after
    # the coordinator's warm-up solve)
    assert len(n) == 7 and 20 <= min(v for k, v in n.items() if k != "params-jump")
    assert max(n.values()) <= 31 and n["params-jump"] >= 5
    reports = {name: json.loads(fleet.reports(name)[0].read_text()) for name in plan.names}
    counted = {(w, f, r): reports[w][f].get(r, 0) for w, f, r, _ in expect[0]}
    print("sent", n, "counted", counted, "comm", json.dumps(comm))
    for (where, field, reason, what), got in zip(expect[0], counted.values(), strict=True):
        # rejected where it arrived, every one: at most those sent, all but the few published
        # before this session's routes were up
        assert n[what] - 5 <= got <= n[what], (where, field, reason, got, n[what])
    for where, field, reason in expect[1]:
        assert reason not in reports[where][field], (where, field, reports[where][field])
    assert reports[PLANT_NAME]["schedules_applied"]["lead"] > 20  # lead's genuine stream
    assert comm["messages_lost"] == 0, comm

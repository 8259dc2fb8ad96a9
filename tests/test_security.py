"""The deployment path against an outsider and a forging vehicle (issue 9, docs/security.md).

Loopback only, free ports, every wait bounded, subprocesses ended by their PID in ``finally``.
"""

from __future__ import annotations

import json
import os
import random
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from tests.test_transport import SCENARIO_TOML, free_port

from formation_mpc.errors import InputError
from formation_mpc.formation.laws import ModeLaws, compile_mode_laws
from formation_mpc.onboard.auth import AuthError, KeyRing, load_keyring
from formation_mpc.onboard.filter import FilterSettings, ParameterFilter
from formation_mpc.onboard.messages import PARAMETER_SIZE, ParameterMessage, StateMessage, encode
from formation_mpc.runtime.bus import (
    DEFAULT_RUN,
    LocalHub,
    ZenohBus,
    ZenohSettings,
    params_key,
    state_key,
    state_keys,
    wait_for,
)
from formation_mpc.runtime.config import vehicle_config
from formation_mpc.runtime.coordinator_node import Coordinator
from formation_mpc.runtime.gate import Gate
from formation_mpc.runtime.keys import init_keys, tls_files
from formation_mpc.runtime.security import access_control
from formation_mpc.runtime.vehicle_node import VehicleNode
from formation_mpc.scenario import parse_scenario
from formation_mpc.scheme.config import Scenario

IDS = ("coordinator", "v1", "v2")
PARAMS = params_key(DEFAULT_RUN)


@pytest.fixture(scope="module")
def keydir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("keys") / "fleet"
    init_keys(d, ["v1", "v2"])
    return d


@pytest.fixture(scope="module")
def laws(tmp_path_factory: pytest.TempPathFactory) -> ModeLaws:
    sc = one()
    return compile_mode_laws(sc.formation, sc.trajectory.alpha, tmp_path_factory.mktemp("l"))


def one() -> Scenario:
    doc = {
        "scenario": {"name": "one"},
        "reference": {"initial": [0.0, 0.5, 0.0]},
        "vehicles": [{"id": "v1", "parent": "reference", "offset": [0.0, 0.0]}],
    }
    return parse_scenario(doc, "one")


def ring(keydir: Path, ident: str) -> KeyRing:
    return load_keyring(keydir, ident)


def params(epoch: int, seq: int, t: float, **kw: object) -> ParameterMessage:
    base: dict[str, object] = {
        "epoch": epoch, "seq": seq, "send_time": t, "sample_time": t - 0.01,
        "matrix": (0.5,) * 8, "state": (0.0, 0.5, 0.0), "mode": 2,
    }  # fmt: skip
    base.update(kw)
    return ParameterMessage(**base)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# tags


def test_keys_init_layout_and_permissions(keydir: Path) -> None:
    for ident in (*IDS, "plant"):  # the plant stand-in is an identity of its own
        for name in ("auth.json", "key.pem"):
            assert (keydir / ident / name).stat().st_mode & 0o777 == 0o600
        assert (keydir / ident / "cert.pem").is_file()
    assert not (keydir / "ca-key.pem").exists()  # no CA key kept (tests/test_keys.py)
    doc = json.loads((keydir / "v1" / "auth.json").read_text())
    assert sorted(doc["send"]) == ["coordinator", "plant", "v2"] == sorted(doc["receive"])
    assert json.loads((keydir / "fleet.json").read_text())["identities"] == [*IDS, "plant"]
    # a vehicle holds no key between two other identities
    assert doc["send"]["coordinator"] != doc["receive"]["coordinator"]
    with pytest.raises(InputError, match=r"^DIR: .* not an empty directory"):
        init_keys(keydir, ["v1"])
    os.chmod(keydir / "v2" / "auth.json", 0o644)
    try:
        with pytest.raises(InputError, match=r"^--keys: .*readable by others"):
            load_keyring(keydir, "v2")
    finally:
        os.chmod(keydir / "v2" / "auth.json", 0o600)


def test_tags_reject_outsiders_forgers_and_every_byte_flip(keydir: Path) -> None:
    coord, v1, v2 = (ring(keydir, i) for i in IDS)
    frame = encode(params(time.time_ns() // 1_000_000, 0, time.time()))
    sealed = coord.seal(frame, ["v1", "v2"])
    assert len(sealed) == PARAMETER_SIZE + 8 + 2 * 18
    assert v1.open(sealed, PARAMETER_SIZE, "coordinator") == (frame, "coordinator")
    assert v2.open(sealed, PARAMETER_SIZE, "coordinator") == (frame, "coordinator")

    def reason(data: bytes, who: KeyRing = v1, sender: str | None = "coordinator") -> str:
        with pytest.raises(AuthError) as exc:
            who.open(data, PARAMETER_SIZE, sender)
        return exc.value.reason

    assert reason(frame) == "unauthenticated"  # no trailer (an outsider's plain message)
    # v2 forges the coordinator: it can only tag with its own keys K[v2→·]
    forged = v2.seal(frame, ["v1"])
    assert reason(forged) == "wrong-sender"  # its own index in the trailer
    idx = struct.pack("<H", 0)
    relabelled = forged[: PARAMETER_SIZE + 4] + idx + forged[PARAMETER_SIZE + 6 :]
    assert reason(relabelled) == "bad-mac"  # claims index 0 with v2's tag
    assert reason(coord.seal(frame, ["v2"])) == "no-tag"  # not addressed to v1
    # an outsider with random keys of the right form
    fake = KeyRing("x", "coordinator", IDS, {"v1": b"\x00" * 32}, {})
    assert reason(fake.seal(frame, ["v1"])) == "bad-mac"
    # every single-byte change of the frame or the trailer's head is rejected by both
    # receivers; one in a receiver's own entry by that receiver (v1's is first, v2's second)
    own_entry = [
        (v1, range(PARAMETER_SIZE + 8, PARAMETER_SIZE + 26)),
        (v2, range(PARAMETER_SIZE + 26, len(sealed))),
    ]
    for i in range(len(sealed)):
        bad = bytearray(sealed)
        bad[i] ^= 0x01
        for who, entry in own_entry:
            if i < PARAMETER_SIZE + 8 or i in entry:
                with pytest.raises(AuthError):
                    who.open(bytes(bad), PARAMETER_SIZE, "coordinator")


# ---------------------------------------------------------------------------------------------
# no single message poisons the state


def test_filter_bounds_epoch_seq_and_sample_time() -> None:
    now = 1.7e9
    epoch = int(now * 1000) - 5000  # started 5 s ago
    f = ParameterFilter(FilterSettings(), vehicle=0)
    assert f.offer(params(epoch, 10, now), now) == "accepted"
    # the one-packet attacks (with a valid tag they would come from the coordinator)
    assert f.offer(params(2**64 - 1, 2**64 - 1, now), now) == "epoch-future"
    assert f.offer(params(epoch, 2**64 - 1, now), now) == "seq-jump"
    assert f.offer(params(epoch + 1, 10**9, now), now) == "seq-jump"  # 1e9 messages in 5 s
    assert f.offer(params(epoch, 11, now, sample_time=now - 1e7), now) == "sample-time"
    assert f.offer(params(epoch, 11, now, sample_time=now + 1.0), now) == "sample-time"
    # genuine traffic goes on: nothing above moved the last key
    assert f.last_key == (epoch, 10)
    assert f.offer(params(epoch, 11, now + 0.1), now + 0.1) == "accepted"
    # a restart (new epoch = its start time, seq from 0) is accepted
    assert f.offer(params(epoch + 6000, 0, now + 1.0), now + 1.0) == "accepted"
    assert FilterSettings().max_periods(0.25) == 8  # ceil((1.0 + 0.3) / 0.25) + 2 = 6 + 2


def test_gate_does_not_record_an_implausible_authentic_message(keydir: Path) -> None:
    """A key holder's one packet with epoch or seq 2**64 - 1 (a clock jump, a stray packet)
    is rejected by the receive gate before it becomes the sender's newest (epoch, seq): the
    genuine messages after it are queued, not rejected as replays (they would be for good)."""
    coord, v1 = ring(keydir, "coordinator"), ring(keydir, "v1")
    clock = [1.7e9]
    gate = Gate("params", v1, clock=lambda: clock[0])
    epoch = int(clock[0] * 1000) - 5000  # started 5 s ago

    def offer(e: int, seq: int) -> object:
        got = gate(PARAMS, coord.seal(encode(params(e, seq, clock[0])), ["v1", "v2"]))
        return got if isinstance(got, str) else "queued"

    assert offer(epoch, 10) == "queued"
    assert offer(2**64 - 1, 2**64 - 1) == "epoch-future"
    assert offer(epoch, 2**64 - 1) == "seq-jump"
    assert offer(epoch + 1, 10**9) == "seq-jump"  # a new epoch: 1e9 messages in 5 s
    clock[0] += 0.13
    assert offer(epoch, 11) == "queued"
    assert offer(epoch, 11) == "replay"
    clock[0] += 1.0  # 2,000 per second plus 1,000: seq 11 + 3,000 is the most after 1 s
    assert offer(epoch, 11 + 3001) == "seq-jump"
    assert offer(epoch, 11 + 3000) == "queued"
    # a parent's state gate (a vehicle key holder) likewise
    sgate = Gate("state", coord, {"v1": 0}, clock=lambda: clock[0])
    frame = encode(StateMessage(2**64 - 1, 0, clock[0], 0, (0.0, 0.0, 0.0), clock[0]))
    assert sgate(state_key(DEFAULT_RUN, "v1"), v1.seal(frame, ["coordinator"])) == "epoch-future"
    frame = encode(StateMessage(epoch, 0, clock[0], 0, (0.0, 0.0, 0.0), clock[0]))
    assert not isinstance(sgate(state_key(DEFAULT_RUN, "v1"), v1.seal(frame, ["coordinator"])), str)


def test_sample_time_attack_does_bounded_work(laws: ModeLaws) -> None:
    """sample_time = now − 1e7 hung the vehicles; now it is rejected and propagation bounded."""
    sc = one()
    t = [1.7e9]
    hub = LocalHub(clock=lambda: t[0])
    node = VehicleNode(vehicle_config(sc, "v1"), laws, hub.connect(), clock=lambda: t[0])
    attacker = hub.connect()
    epoch = int(t[0] * 1000) - 1000
    attacker.publish(PARAMS, encode(params(epoch, 0, t[0], sample_time=t[0] - 1e7)))
    start = time.process_time()
    tick = node.step(t[0])
    assert time.process_time() - start < 5.0  # a bound against the hang, not a timing figure
    assert tick.safe_mode and node.filter.rejected == {"sample-time": 1}
    assert node.max_periods == FilterSettings().max_periods(sc.trajectory.delta)


def test_forged_parent_states_and_foreign_vehicles_rejected(keydir: Path, laws: ModeLaws) -> None:
    """The coordinator keeps only v1's own, fresh, tagged states; time 1e15 is never kept."""
    sc = one()
    t = [1.7e9]
    hub = LocalHub(clock=lambda: t[0])
    coord = Coordinator(
        sc, laws, hub.connect(), keys=ring(keydir, "coordinator"), clock=lambda: t[0]
    )
    v1, v2 = ring(keydir, "v1"), ring(keydir, "v2")
    bus = hub.connect()

    def state(time_: float, x: float, seq: int = 0) -> bytes:
        return encode(StateMessage(1, seq, t[0], 0, (x, 0.5, 0.0), time_))

    bus.publish(state_key(DEFAULT_RUN, "v1"), state(t[0], 9.0))  # plain: an outsider
    bus.publish(
        state_key(DEFAULT_RUN, "v1"), v2.seal(state(t[0], 9.0), ["coordinator"])
    )  # v2 forging v1
    bus.publish(
        state_key(DEFAULT_RUN, "v1"), v1.seal(state(1e15, 9.0), ["coordinator"])
    )  # far future
    bus.publish(
        state_key(DEFAULT_RUN, "v1"), v1.seal(state(1e15, 9.0), ["coordinator"])
    )  # replayed
    assert coord.missing_vehicles() == ("v1",)
    assert float(coord.measured[0, 0]) == sc.initial_poses[0, 0]
    bus.publish(
        state_key(DEFAULT_RUN, "v1"), v1.seal(state(t[0], 0.25, 1), ["coordinator"])
    )  # genuine
    assert coord.missing_vehicles() == ()
    assert float(coord.measured[0, 0]) == 0.25
    rej = coord.report().rejected
    assert rej == {"unauthenticated": 1, "wrong-sender": 1, "from-future": 1, "replay": 1}


def test_per_sender_inbox_keeps_every_genuine_message() -> None:
    """A flood on one sender's key fills only its own queue (64), never another's."""
    hub = LocalHub()
    inbox = hub.connect().subscribe(
        state_keys(DEFAULT_RUN), gate=Gate("state", None, {"a": 0, "b": 1})
    )
    pub = hub.connect()
    for i in range(5):
        pub.publish(
            state_key(DEFAULT_RUN, "a"), encode(StateMessage(1, i, 1.0, 0, (0, 0, 0), 1.0 + i))
        )
    for i in range(10_000):
        pub.publish(state_key(DEFAULT_RUN, "b"), encode(StateMessage(1, i, 1.0, 1, (0, 0, 0), 1.0)))
        pub.publish(state_key(DEFAULT_RUN, "b"), bytes(random.Random(i).randbytes(80)))
    got = inbox.drain()
    assert [r.message.seq for r in got if r.sender == "a"] == [0, 1, 2, 3, 4]
    assert sum(r.sender == "b" for r in got) == 64
    assert inbox.rejected["overflow"] == 10_000 - 64
    assert sum(v for k, v in inbox.rejected.items() if k.startswith("malformed")) == 10_000


# ---------------------------------------------------------------------------------------------
# over Zenoh: TLS with mutual authentication, access control, the flood


# TLS + mTLS + the access control table (default deny) over real sessions: tests/test_acl.py


def flood(
    inbox: Any,
    bad: ZenohBus,
    good: ZenohBus,
    key: str,
    junk: list[bytes],
    genuine: Callable[[int], bytes],
    period: float,
    min_genuine: int,
) -> None:
    """``bad`` publishes ``junk`` round-robin on ``key`` in bursts of 200 for 3 s while ``good``
    publishes ``genuine(k)``, k = 1, 2, …, every ``period`` and drains ``inbox`` (as the
    receiver's loop does); every genuine message was queued once and in order, nothing else,
    and ≥ 50,000 junk packets were rejected (unauthenticated, wrong sender or replay)."""
    sent = n = 0
    queued: list[int] = []
    t0 = time.monotonic()
    next_genuine = t0
    while time.monotonic() - t0 < 3.0:
        for j in range(200):
            bad.publish(key, junk[(sent + j) % len(junk)])
        sent += 200
        if time.monotonic() >= next_genuine:
            n += 1
            good.publish(key, genuine(n))
            next_genuine += period
            queued += [r.message.seq for r in inbox.drain()]  # as the receiver's tick does
    time.sleep(1.0)
    queued += [r.message.seq for r in inbox.drain()]
    rej = inbox.rejected
    print(f"sent {sent}, rejected {rej}, genuine {n}")
    assert sent >= 50_000 and n >= min_genuine and sum(rej.values()) >= 50_000
    assert queued == list(range(1, n + 1))  # every genuine message queued, once; nothing else
    assert set(rej) == {"unauthenticated", "wrong-sender", "replay"}


def test_flood_of_50000_junk_packets_loses_no_genuine_parameter_message(keydir: Path) -> None:
    """≥ 50,000 junk packets (random bytes, untagged, forged tags, replays) in 3 s from one
    peer; every tagged message of the coordinator, sent from another peer meanwhile, is queued."""
    coord, v1, v2 = (ring(keydir, i) for i in IDS)
    port = free_port()
    settings = ZenohSettings(listen_ports=(port,))
    with (
        ZenohBus(settings) as rx,
        ZenohBus(ZenohSettings(listen_ports=(0,), connect_ports=(port,))) as good,
        ZenohBus(ZenohSettings(listen_ports=(0,), connect_ports=(port,))) as bad,
    ):
        inbox = rx.subscribe(PARAMS, gate=Gate("params", v1))
        epoch = time.time_ns() // 1_000_000
        probe = coord.seal(encode(params(epoch, 0, time.time())), ["v1"])
        assert wait_for(lambda: (good.publish(PARAMS, probe), inbox.wait(0.05))[1], 10.0)
        assert wait_for(lambda: (bad.publish(PARAMS, b"x"), inbox.rejected)[1], 10.0)
        inbox.drain()
        rng = random.Random(9)
        replay = probe
        kinds = [
            lambda: rng.randbytes(PARAMETER_SIZE + 44),
            lambda: encode(params(epoch, rng.randrange(10**6), time.time())),
            lambda: v2.seal(encode(params(epoch, rng.randrange(10**6), time.time())), ["v1"]),
            lambda: replay,
        ]
        junk = [kinds[i % 4]() for i in range(4000)]

        def genuine_payload(k: int) -> bytes:
            return coord.seal(encode(params(epoch, k, time.time())), ["v1"])

        flood(inbox, bad, good, PARAMS, junk, genuine_payload, 0.13, min_genuine=20)


def test_vehicle_process_with_keys_under_attack_exits_on_sigterm(
    tmp_path: Path, keydir: Path, laws: ModeLaws
) -> None:
    """A keyed vehicle process: an outsider's and v2's forged commands (epoch + 1, one packet
    of 2**64 − 1, sample time now − 1e7) are never accepted, every genuine one is, and SIGTERM
    ends it within 1 s with its report written."""
    scenario_file = tmp_path / "one.toml"
    scenario_file.write_text(SCENARIO_TOML, encoding="utf-8")
    report = tmp_path / "v1.json"
    c_port = free_port()
    cache = tmp_path / "cache"
    compile_mode_laws(one().formation, one().trajectory.alpha, cache)
    cmd = [
        sys.executable, "-m", "formation_mpc.cli.runtime", "vehicle", "v1",
        "--scenario", str(scenario_file), "--cache-dir", str(cache), "--keys", str(keydir),
        "--connect", str(c_port), "--duration", "60", "--report", str(report),
    ]  # fmt: skip
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    acl = access_control(IDS)
    v2 = ring(keydir, "v2")
    try:
        tls_c = tls_files(keydir, "coordinator")
        tls_2 = tls_files(keydir, "v2")
        with (
            ZenohBus(ZenohSettings(listen_ports=(c_port,), tls=tls_c, acl=acl)) as bus,
            ZenohBus(ZenohSettings(connect_ports=(c_port,), tls=tls_2, acl=acl)) as bus2,
        ):
            states = bus.subscribe(
                state_key(DEFAULT_RUN, "v1"),
                gate=Gate("state", ring(keydir, "coordinator"), {"v1": 0}),
            )
            coord = Coordinator(one(), laws, bus, keys=ring(keydir, "coordinator"))
            assert wait_for(lambda: states.received > 0 or proc.poll() is not None, 30.0)
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""

            def commanded() -> bool:  # until the vehicle has accepted a command (routes ready)
                coord.step(time.time())
                time.sleep(0.13)
                return any(not r.message.safe_mode for r in states.drain())

            assert wait_for(commanded, 20.0, poll=0.0)
            m0 = coord.messages
            now = time.time()
            attacks = [
                encode(params(coord.epoch + 1, 0, now)),
                encode(params(2**64 - 1, 2**64 - 1, now)),
                encode(params(coord.epoch, 1, now, sample_time=now - 1e7)),
            ]
            for a in attacks:  # v2 forges them; ACL drops its puts on formation/params
                bus2.publish(PARAMS, v2.seal(a, ["v1"]))
                bus2.publish(state_key(DEFAULT_RUN, "v1"), v2.seal(a[:80], ["coordinator"]))
            rep = coord.run(2.0)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=1.0)  # the bound: exit on SIGTERM within 1 s
        assert proc.returncode == 0, proc.stderr.read().decode() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    data = json.loads(report.read_text(encoding="utf-8"))
    assert rep.messages - m0 >= 15
    # every genuine message after the warm-up accepted, no forged one (it would add)
    assert rep.messages - m0 <= data["accepted"] <= rep.messages
    assert data["rejected"] == {} and data["gate_rejected"] == {}

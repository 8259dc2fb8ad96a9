"""Authentication cases for the C module's gate and their Python verdicts (runtime.gate.Gate).

A fleet of key rings as ``formation-mpc keys init`` lays them out (identities ``coordinator``
then the vehicles, a random 32-byte key per directed pair; deterministic here), the message
sequences a vehicle's two channels see (genuine, every single-byte corruption, wrong key, a tag
for another receiver only, forged senders, replays, oversize) and the verdict of the real
Python gate on the same sequence.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Any

import numpy as np

from formation_mpc.onboard.auth import KeyRing
from formation_mpc.onboard.messages import ParameterMessage, StateMessage, encode
from formation_mpc.runtime.bus import DEFAULT_RUN, params_key, state_key
from formation_mpc.runtime.gate import Gate
from onboard_c import records as rec

COORDINATOR = "coordinator"


def fleet(vehicle_ids: Sequence[str], seed: int) -> dict[str, KeyRing]:
    """One key ring per identity (keys.init_keys' layout, random keys from ``seed``)."""
    ids = (COORDINATOR, *vehicle_ids)
    rng = np.random.default_rng(seed)
    pair = {(a, b): rng.bytes(32) for a in ids for b in ids if a != b}
    return {
        me: KeyRing(
            fleet="test",
            identity=me,
            identities=ids,
            send={b: pair[(me, b)] for b in ids if b != me},
            receive={a: pair[(a, me)] for a in ids if a != me},
        )
        for me in ids
    }


def keys_record(ring: KeyRing, parent_id: str | None) -> bytes:
    """'K' with the receive keys a vehicle's firmware gets from its auth.json."""
    ids = ring.identities
    kp = ring.receive[parent_id] if parent_id else b""
    parent = ids.index(parent_id) if parent_id else 0xFFFF
    return rec.keys_record(
        True, len(ids), ring.index, ids.index(COORDINATOR), parent, ring.receive[COORDINATOR], kp
    )


def params(seq: int, epoch: int = 7, target: int = -1) -> bytes:
    return encode(
        ParameterMessage(
            epoch=epoch,
            seq=seq,
            send_time=1.5,
            sample_time=1.25,
            matrix=np.linspace(-1, 1, 8),
            state=(0.5, -0.25, 3.0),
            mode=1,
            target=target,
            flags=4 if target >= 0 else 0,
        )
    )


def state(seq: int, column: int, epoch: int = 9) -> bytes:
    return encode(
        StateMessage(
            epoch=epoch, seq=seq, send_time=2.0, vehicle=column, pose=(1, -2, 0.5), time=1.9
        )
    )


def _flips(sealed: bytes) -> list[bytes]:
    """Every single-byte corruption (three flips per byte)."""
    return [
        sealed[:i] + bytes([sealed[i] ^ b]) + sealed[i + 1 :]
        for i in range(len(sealed))
        for b in (0x01, 0x80, 0xFF)
    ]


def forged(ring: KeyRing, frame: bytes, receivers: Sequence[str], as_index: int) -> bytes:
    """``ring`` seals with its own keys but claims sender ``as_index`` in the trailer."""
    sealed = ring.seal(frame, receivers)
    n = len(frame)
    return sealed[: n + 4] + struct.pack("<H", as_index) + sealed[n + 6 :]


def channel_cases(
    rings: dict[str, KeyRing], me: str, parent: str, parent_column: int, sibling: str
) -> tuple[list[tuple[int, bytes]], list[str]]:
    """(channel, payload) in the order a vehicle receives them, and a label per case."""
    coord = rings[COORDINATOR]
    everyone = [v for v in coord.identities if v != COORDINATOR]
    others = [v for v in everyone if v != me]
    outsider = fleet(everyone, seed=999)  # another fleet's keys: the wrong key for every pair
    cases: list[tuple[int, bytes]] = []
    labels: list[str] = []

    def add(ch: int, data: bytes, label: str) -> None:
        cases.append((ch, data))
        labels.append(label)

    me_idx = coord.identities.index(me)
    good = coord.seal(params(3), [others[0], me, others[-1]])
    add(0, good, "genuine")
    for i, bad in enumerate(_flips(good)):
        add(0, bad, f"flip {i // 3}")
    add(0, good, "replay")
    add(0, outsider[COORDINATOR].seal(params(4), everyone), "wrong key")
    add(0, coord.seal(params(5), others), "tag for others only")
    add(0, forged(rings[sibling], params(6), [me], 0), "sibling as coordinator")
    add(0, rings[sibling].seal(params(7), [me]), "sibling's own tag")
    add(0, params(8), "unauthenticated")
    add(0, good[:-1], "truncated")
    add(0, good + bytes(4096), "oversize")
    tag_of_other = coord.seal(params(9), [others[0]])
    redirected = tag_of_other[:-18] + struct.pack("<H", me_idx) + tag_of_other[-16:]
    add(0, redirected, "another receiver's tag relabelled")
    add(0, coord.seal(params(10, target=me_idx - 1), everyone), "genuine, newer (docking)")
    add(0, coord.seal(params(2, epoch=8), everyone), "new epoch")
    add(0, coord.seal(params(1, epoch=7), everyone), "older epoch: replay")
    # one implausible authentic message is rejected and not recorded: later genuine ones pass
    add(0, coord.seal(params(4, epoch=10**12), everyone), "epoch from the future")
    add(0, coord.seal(params(3, epoch=8), everyone), "genuine after a future epoch")
    add(0, coord.seal(params(2**63, epoch=8), everyone), "sequence jump")
    add(0, coord.seal(params(4, epoch=8), everyone), "genuine after a sequence jump")
    st = rings[parent].seal(state(11, parent_column), [COORDINATOR, me])
    add(1, st, "parent genuine")
    for i, bad in enumerate(_flips(st)):
        add(1, bad, f"parent flip {i // 3}")
    add(1, st, "parent replay")
    add(1, rings[sibling].seal(state(12, parent_column), [COORDINATOR, me]), "sibling's state")
    add(1, forged(rings[sibling], state(13, parent_column), [me], coord.identities.index(parent)),
        "sibling as parent")  # fmt: skip
    add(1, rings[parent].seal(state(14, parent_column + 1), [me]), "wrong vehicle column")
    add(1, rings[parent].seal(params(15), [me]), "parameters on the state key")
    add(1, rings[parent].seal(state(16, parent_column), [me]), "parent genuine, newer")
    add(1, rings[parent].seal(state(17, parent_column, epoch=2**64 - 1), [me]),
        "parent epoch from the future")  # fmt: skip
    add(1, rings[parent].seal(state(5000, parent_column), [me]), "parent sequence jump")
    add(1, rings[parent].seal(state(18, parent_column), [me]), "parent genuine after both")
    return cases, labels


def python_verdicts(
    ring: KeyRing, parent: str, parent_column: int, cases: list[tuple[int, bytes]]
) -> list[Any]:
    """The real gates of a vehicle (runtime.gate.Gate) on the same sequence: the reason, or the
    decoded message as the harness prints it."""

    def now() -> float:
        return rec.GATE_NOW

    gates = (
        Gate("params", ring, clock=now),
        Gate("state", ring, {parent: parent_column}, clock=now),
    )
    keys = (params_key(DEFAULT_RUN), state_key(DEFAULT_RUN, parent))
    out: list[Any] = []
    for ch, data in cases:
        got = gates[ch](keys[ch], data)
        if isinstance(got, str):
            out.append(got)
            continue
        m = got[1]
        if ch == 0:
            out.append((0, m.epoch, m.seq, m.send_time, m.sample_time, *m.matrix, *m.state,
                        m.mode, m.target, m.flags))  # fmt: skip
        else:
            out.append((0, m.epoch, m.seq, m.send_time, m.time, *m.pose, m.vehicle, m.flags))
    return out

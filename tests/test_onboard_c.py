"""The exported C vehicle module equals the Python vehicle step on host, aarch64 and Cortex-M4.

The module of the default scenario's deepest follower is built with ``-Wall -Wextra -Werror
-std=c99 -pedantic`` for every target and run by the harness (tests/onboard_c): natively,
under qemu-aarch64 and under qemu-system-arm (mps2-an386, semihosting). References are the
Python pieces the module mirrors: ``VehicleController.propagate`` / ``.formation``,
``messages.decode`` and the vehicle node's tick (tests/onboard_c/records.py), on a closed-loop
trace recorded from ``simulate`` and at 10,000 random inputs. Bounds: docs/onboard-c.md.
"""

from __future__ import annotations

import json
import math
import sys
import zlib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from formation_mpc.errors import InputError
from formation_mpc.onboard.messages import (
    ParameterMessage,
    StateMessage,
    decode,
    encode,
)
from formation_mpc.onboard.modes import ParameterFlag, StateFlag, reference_mode
from onboard_c import records as rec
from onboard_c import targets as tg

N_RANDOM = 5_000  # propagate records; as many formation records: 10,000 random inputs
# measured bounds (docs/onboard-c.md): |C - Python| of the continuous outputs
DOUBLE_LAW_BOUND = 1e-13  # the law's affine sum in codegen's order, numpy's einsum in its own
FLOAT_BOUND = 5e-5  # single precision, where no discrete decision flipped
FLOAT_FLIPS = 0.01  # at most this fraction of float outputs took another discrete branch


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from formation_mpc.formation.laws import compile_mode_laws
    from formation_mpc.onboard.export import export_onboard_c, generate_onboard_c
    from formation_mpc.runtime.config import vehicle_config
    from formation_mpc.runtime.settings import RuntimeSettings
    from formation_mpc.scenario import default_scenario

    sc = default_scenario()
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha)
    tree = sc.tree
    depth = [0] * len(tree.ids)
    for k, p in enumerate(tree.parent_index):
        depth[k] = 0 if p < 0 else depth[int(p)] + 1
    deepest = tree.ids[int(np.argmax(depth))]
    # measurement noise belongs to the plant, not to the step: the given pose is the measurement
    cfg = replace(vehicle_config(sc, deepest), measurement_noise_std=0.0, wheel_noise_std=0.0)
    rs = RuntimeSettings()
    out = tmp_path_factory.mktemp("onboard_c")
    mods = {}
    for prec in ("double", "float"):
        m = generate_onboard_c(
            cfg, laws, filter_settings=rs.filter, state_timeout=rs.state_timeout, precision=prec
        )
        _, c_path = export_onboard_c(out / prec, m)
        mods[prec] = (m, c_path)
    return {"sc": sc, "laws": laws, "cfg": cfg, "rs": rs, "mods": mods, "out": out}


def _trace(s: dict[str, Any]) -> tuple[list[tuple[float, Any, bytes | None, bytes | None]], int]:
    """Ticks of the deepest follower on a closed-loop run: its pose, the coordinator's
    broadcasts at every period, its parent's state at every tick (every 40th corrupted)."""
    from formation_mpc.simulation.loop import simulate

    res = simulate(s["sc"], laws=s["laws"], duration=4.0)
    cfg, tick = s["cfg"], s["rs"].tick
    k_par = s["sc"].tree.index(cfg.parent_id)
    ticks = []
    seq = 0
    sent = -1
    for j in range(int(3.9 / tick)):
        now = 0.3 + j * tick  # the vehicle starts late: safe mode until the first message
        i = int(np.searchsorted(res.times, now, side="right")) - 1
        pose = res.poses[i, :, cfg.index]
        kk = int(np.searchsorted(res.trajectory_times, now, side="right")) - 1
        params = None
        lost = kk % 7 == 5 or j < 3 or 100 <= j < 125  # lost broadcasts: hold, then safe mode
        if kk > sent and not lost:
            sent = kk
            corner = res.trajectory_corners[kk]
            flags = ParameterFlag.ARRIVED if res.trajectory_arrived[kk] else 0
            t_k = float(res.trajectory_times[kk])
            msg = ParameterMessage(
                epoch=1, seq=seq, send_time=max(t_k, now - 0.01), sample_time=t_k,
                matrix=res.trajectory_matrices[kk].reshape(8), state=res.trajectory_states[kk],
                mode=int(reference_mode(corner)), flags=int(flags),
            )  # fmt: skip
            params = encode(msg)
            seq += 1
        st = StateMessage(
            epoch=2, seq=j, send_time=now, vehicle=k_par, pose=res.poses[i, :, k_par], time=now
        )
        parent = encode(st)
        if j % 40 == 13:
            parent = parent[:50] + bytes([parent[50] ^ 0x10]) + parent[51:]
        if 60 <= j < 90:  # the parent falls silent: its state goes stale
            parent = None
        ticks.append((now, pose, params, parent))
    # then the docking step: its own docking messages (DOCKING, target = this vehicle, random
    # matrices) about once a period, at states outside, on the rim of and inside the docking
    # ball, some received late (periods propagated: the docking stop, the settle drive), every
    # third one lost; received within its first period or later
    rng = np.random.default_rng(5)
    t_dock = ticks[-1][0] + tick
    for j in range(150):
        now = t_dock + j * tick
        params = None
        if j % 7 == 0 and j % 21 != 14:
            scale = float(rng.choice([0.02, 0.04, 0.06, 0.15]))
            late = float(rng.choice([0.005, 0.05, 0.2]))
            msg = ParameterMessage(
                epoch=1, seq=seq, send_time=now - 0.005, sample_time=now - late,
                matrix=tuple(rng.normal(size=8)), state=tuple(rng.uniform(-1, 1, 3) * scale),
                target=cfg.index, flags=int(ParameterFlag.DOCKING),
            )  # fmt: skip
            params = encode(msg)
            seq += 1
        st = StateMessage(epoch=2, seq=1000 + j, send_time=now, vehicle=k_par, pose=pose, time=now)
        ticks.append((now, pose, params, encode(st)))
    return ticks, len(ticks)


def _random_inputs(s: dict[str, Any]) -> tuple[bytes, list[tuple[Any, ...]], list[str]]:
    """Random propagate and formation records with their Python results."""
    from formation_mpc.onboard.controller import VehicleController

    cfg, laws = s["cfg"], s["laws"]
    ctl = VehicleController(cfg.controller, laws)
    maxp = s["mods"]["double"][0].counts.max_periods
    rng = np.random.default_rng(12)
    data, expect, kinds = [], [], []
    for _ in range(N_RANDOM):
        a = rng.normal(size=8) * rng.choice([0.0, 0.3, 3.0])
        x = np.concatenate([rng.uniform(-2, 2, 2), rng.uniform(-3.8, 3.8, 1)])
        u = rng.random()
        if u < 0.2:
            x *= 0.05  # near and inside Θ
        elif u < 0.35:
            x *= 0.015  # docking: inside the approach ball, near and inside the docking ball
        p, dock = int(rng.integers(0, maxp + 1)), bool(rng.random() < 0.3)
        ref = ctl.propagate(a.reshape(2, 4), x, p, docking=dock)
        data.append(rec.propagate_record(a, x, p, dock))
        expect.append((0, *ref.state, *ref.corner, ref.stop_after))
        kinds.append("P")
    for _ in range(N_RANDOM):
        mode = int(rng.integers(0, 4))
        ref = np.concatenate([rng.uniform(-3, 3, 2), rng.uniform(-4, 4, 1)])
        parent = ref + rng.normal(0, 0.5, 3)
        own = parent + np.array([*cfg.edge[:, 0], 0.0]) + rng.normal(0, 0.3, 3)
        fs = ctl.formation(
            mode, own.reshape(3, 1), parent.reshape(3, 1), cfg.edge, ref, np.ones(1, bool)
        )
        data.append(rec.formation_record(mode, own, parent, ref))
        expect.append((fs.n_outside, *fs.wheels[:, 0]))
        kinds.append("F")
    return b"".join(data), expect, kinds


@pytest.fixture(scope="module")
def cases(setup: dict[str, Any]) -> dict[str, Any]:
    ticks, _ = _trace(setup)
    ref = rec.ReferenceVehicle(setup["cfg"], setup["laws"], setup["rs"])
    step_expect = [ref.step(*t) for t in ticks]
    step_data = b"".join(rec.step_record(*t) for t in ticks)
    rnd_data, rnd_expect, rnd_kinds = _random_inputs(setup)
    return {
        "data": step_data + rnd_data,
        "kinds": ["S"] * len(ticks) + rnd_kinds,
        "expect": step_expect + rnd_expect,
        "n_steps": len(ticks),
        "flags": sorted({int(e[0]) for e in step_expect}),
    }


def _run(target: tg.Target, setup: dict[str, Any], prec: str, data: bytes, kinds: list[str]):
    why = target.missing()
    if why is not None:
        pytest.skip(f"{target.name}: {why}")
    _, c_path = setup["mods"][prec]
    work = setup["out"] / f"{target.name}-{prec}"
    work.mkdir(exist_ok=True)
    exe = tg.build(target, c_path, work)
    return rec.parse(tg.run(target, exe, data, work, timeout=300), kinds)


def _split(got: list[tuple[Any, ...]], expect: list[tuple[Any, ...]], kinds: list[str]):
    """(discrete columns, continuous columns) of C and Python as arrays, per record kind."""
    out = {}
    for k in ("S", "P", "F"):
        idx = [i for i, kk in enumerate(kinds) if kk == k]
        g = np.array([got[i][:-1] if k == "S" else got[i] for i in idx], dtype=float)
        e = np.array([expect[i] for i in idx], dtype=float)
        out[k] = (g, e)
    return out


def test_the_trace_exercises_the_vehicle_step(cases: dict[str, Any]) -> None:
    """The trace has safe mode, normal ticks, a missing parent, parked and docking ticks
    (flags 1, 0, 8, 2, 4), so the equality below covers every branch of the broadcast path and
    the docking path (the docking stop and the settle drive)."""
    assert {0, 1, 2, 4, 8} <= set(cases["flags"])


@pytest.mark.parametrize("target", tg.TARGETS, ids=lambda t: t.name)
def test_double_module_equals_python(target: tg.Target, setup, cases) -> None:
    """Double: flags, corners, entry stops and the propagation bit-exact (host) or to libm's
    last bits (qemu targets, other libm); formation wheels to the law-order bound."""
    got = _run(target, setup, "double", cases["data"], cases["kinds"])
    parts = _split(got, cases["expect"], cases["kinds"])
    g, e = parts["S"]
    np.testing.assert_array_equal(g[:, 0], e[:, 0])  # state flags
    np.testing.assert_array_equal(g[:, 3:5], e[:, 3:5])  # the corner held
    np.testing.assert_allclose(g[:, 1:3], e[:, 1:3], rtol=0, atol=DOUBLE_LAW_BOUND)
    np.testing.assert_allclose(g[:, 5:8], e[:, 5:8], rtol=0, atol=DOUBLE_LAW_BOUND)
    g, e = parts["P"]
    np.testing.assert_array_equal(g[:, [0, 4, 5]], e[:, [0, 4, 5]])  # status and corners
    libm = 0.0 if target is tg.HOST else 1e-12
    np.testing.assert_allclose(g[:, 1:4], e[:, 1:4], rtol=0, atol=libm)
    # the entry stop of a state on the sphere of Θ (or of the docking ball) can flip with
    # libm's last bit (newlib: 1-2 of 5,000 measured); host glibc is bit-exact
    flips = np.flatnonzero(g[:, 6] != e[:, 6])
    assert flips.size <= (0 if target is tg.HOST else 3)
    r2 = np.sum(e[flips, 1:4] ** 2, axis=1)
    ctl = setup["cfg"].controller
    spheres = np.array([ctl.target_radius, ctl.dock_radius]) ** 2
    np.testing.assert_allclose(
        spheres[np.argmin(np.abs(r2[:, None] - spheres[None, :]), axis=1)], r2, rtol=1e-6
    )
    g, e = parts["F"]
    np.testing.assert_array_equal(g[:, 0] != 0, e[:, 0] != 0)  # outside the law's domain
    np.testing.assert_allclose(g[:, 1:], e[:, 1:], rtol=0, atol=DOUBLE_LAW_BOUND)


@pytest.mark.parametrize("target", tg.TARGETS, ids=lambda t: t.name)
def test_float_module_within_its_bound(target: tg.Target, setup, cases) -> None:
    """Single precision: the same branches except a measured few; continuous outputs within
    FLOAT_BOUND of double Python wherever the branch is the same."""
    got = _run(target, setup, "float", cases["data"], cases["kinds"])
    parts = _split(got, cases["expect"], cases["kinds"])
    g, e = parts["P"]  # the branch: status and the corner's signs (alpha itself is rounded)
    same = np.all(np.sign(g[:, [0, 4, 5]]) == np.sign(e[:, [0, 4, 5]]), axis=1)
    assert np.mean(~same) <= FLOAT_FLIPS
    np.testing.assert_allclose(g[same][:, 1:4], e[same][:, 1:4], rtol=0, atol=FLOAT_BOUND * 10)
    g, e = parts["F"]
    np.testing.assert_allclose(g[:, 1:], e[:, 1:], rtol=0, atol=FLOAT_BOUND)
    g, e = parts["S"]
    same = (g[:, 0] == e[:, 0]) & np.all(np.sign(g[:, 3:5]) == np.sign(e[:, 3:5]), axis=1)
    assert np.mean(~same) <= FLOAT_FLIPS * 5
    np.testing.assert_allclose(g[same][:, 1:3], e[same][:, 1:3], rtol=0, atol=FLOAT_BOUND)


def _valid_messages() -> list[bytes]:
    p = ParameterMessage(
        epoch=7, seq=3, send_time=1.5, sample_time=1.25, matrix=np.linspace(-1, 1, 8),
        state=(0.5, -0.25, 3.0), mode=1,
    )  # fmt: skip
    d = ParameterMessage(
        epoch=7, seq=4, send_time=1.5, sample_time=1.25, matrix=np.arange(8.0), state=(1, 2, 3),
        mode=2, target=4, flags=int(ParameterFlag.DOCKING | ParameterFlag.CARRIED),
    )  # fmt: skip
    s = StateMessage(epoch=9, seq=11, send_time=2.0, vehicle=3, pose=(1.0, -2.0, 0.5), time=1.9)
    return [encode(p), encode(d), encode(s)]


def _reseal(raw: bytes) -> bytes:
    """A frame with a fixed-up CRC: the field checks behind the CRC are reached."""
    return raw[:-4] + zlib.crc32(raw[:-4]).to_bytes(4, "little")


def _forgeries() -> list[bytes]:
    out: list[bytes] = []
    for raw in _valid_messages():
        out.append(raw)
        out += [raw[:i] + bytes([raw[i] ^ b]) + raw[i + 1 :] for i in range(len(raw))
                for b in (0x01, 0x80, 0xFF)]  # fmt: skip
        out += [raw[:-1], raw + b"\0", b"", raw[:35]]
        for off, val in (
            (0, b"XMPC"),
            (4, b"\x02\x00"),
            (6, b"\x00"),
            (6, b"\x03"),
            (7, b"\x01"),
            (7, b"\xf0"),
            (7, b"\x04"),
            (7, b"\x08"),
            (36, b"\x04"),
            (37, b"\x01"),
            (32, b"\xfe\xff\xff\xff"),
            (32, b"\x05\x00\x00\x00"),
            (73, b"\x01"),
        ):
            out.append(_reseal(raw[:off] + val + raw[off + len(val) :]))  # fmt: skip
        for off in range(24, len(raw) - 4, 8):  # NaN, inf and the largest double per float slot
            for bad in (math.nan, math.inf, -math.inf, 1e300):
                out.append(_reseal(raw[:off] + np.float64(bad).tobytes() + raw[off + 8 :]))
    return out


def _python_verdict(raw: bytes) -> tuple[Any, ...]:
    try:
        m = decode(raw)
    except InputError as err:
        return ("error", err.field)
    if isinstance(m, ParameterMessage):
        return (1, m.epoch, m.seq, m.send_time, m.sample_time, *m.matrix, *m.state, m.mode,
                m.target, m.flags)  # fmt: skip
    return (2, m.epoch, m.seq, m.send_time, m.time, *m.pose, m.vehicle, m.flags)


def _c_field(code: int, raw: bytes) -> str:
    name = rec.C_FIELDS[code]
    if name in ("padding", "send_time", "flags"):
        return ("params." if raw[6] == 1 else "state.") + name
    return name


@pytest.mark.parametrize("target", tg.TARGETS, ids=lambda t: t.name)
def test_decoder_rejects_exactly_what_python_rejects(target: tg.Target, setup) -> None:
    """Every single-byte corruption (3 flips per byte of each kind), truncation, wrong magic,
    version, kind, flags, target, mode, padding and non-finite floats: the C decoder rejects the
    same messages naming the same field, and accepts the rest with the same values."""
    msgs = _forgeries()
    got = _run(
        target, setup, "double", b"".join(rec.decode_record(m) for m in msgs), ["D"] * len(msgs)
    )
    n_rejected = 0
    for raw, g in zip(msgs, got, strict=True):
        py = _python_verdict(raw)
        if py[0] == "error":
            n_rejected += 1
            assert g[0] < 0 and _c_field(g[0], raw) == py[1], (raw.hex(), g[0], py)
        else:
            assert g == py, raw.hex()
    assert n_rejected > 0.9 * len(msgs)


def test_exporter_reports_a_bounded_worst_case(setup) -> None:
    """The worst step: max_periods held corners + a full law scan; counts grow linearly."""
    m = setup["mods"]["double"][0]
    c = m.counts
    fs, delta = setup["rs"].filter, setup["cfg"].controller.delta
    assert fs.hold_time / delta + 2 <= c.max_periods <= 20  # the hold and a clock margin
    assert c.flops > c.law_flops > 0 and c.comparisons > c.law_comparisons > 0
    # HMAC after the key blocks: parameters 140 + 6 signed bytes -> 3 inner + 1 outer, state
    # 80 + 6 -> 2 + 1 (FIPS 180-4 padding: + 0x80 + 8 length bytes, 64-byte blocks)
    assert c.sha256_blocks == 7
    assert "malloc" not in m.source and "#include <" not in m.source.replace(
        "#include <math.h>", ""
    )


# ---- authentication (onboard/_c_sha256.py against hashlib, hmac and runtime.gate.Gate) ----
FIPS_VECTORS = {  # FIPS 180-4 examples (NIST CSRC "SHA256.pdf"), digests as published
    b"abc": "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad",
    b"abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq": (
        "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1"
    ),
    b"a" * 1_000_000: "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0",
}
RFC4231 = [  # (key, data, HMAC-SHA-256) of test cases 1-4, 6, 7
    (b"\x0b" * 20, b"Hi There",
     "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7"),
    (b"Jefe", b"what do ya want for nothing?",
     "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"),
    (b"\xaa" * 20, b"\xdd" * 50,
     "773ea91e36800e46854db8ebd09181a72959098b3ef8c122d9635514ced565fe"),
    (bytes(range(1, 26)), b"\xcd" * 50,
     "82558a389a443c0ea4cc819899f2083a85f0faa3e578f8077a2e3ff46729665b"),
    (b"\xaa" * 131, b"Test Using Larger Than Block-Size Key - Hash Key First",
     "60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54"),
    (b"\xaa" * 131, b"This is a test using a larger than block-size key and a larger than "
     b"block-size data. The key needs to be hashed before being used by the HMAC algorithm.",
     "9b09ffa71b942fcb27635fbcd5b0e944bfdc63644f0713938a7f51535c3a35e2"),
]  # fmt: skip
N_HASH = 300  # random messages; lengths 0..300 cover every padding case (55, 56, 63, 64, ...)


@pytest.fixture(scope="module")
def auth(setup: dict[str, Any]) -> dict[str, Any]:
    """The records of the authentication tests, their references, and a per-target cache."""
    import hashlib
    import hmac

    from onboard_c import auth_cases as ac

    cfg = setup["cfg"]
    rings = ac.fleet(setup["sc"].tree.ids, seed=5)
    me, parent = cfg.vehicle_id, cfg.parent_id
    sibling = next(v for v in setup["sc"].tree.ids if v not in (me, parent))
    rng = np.random.default_rng(3)
    msgs = [rng.bytes(int(n)) for n in rng.integers(0, 301, N_HASH)] + list(FIPS_VECTORS)
    hmacs = [(k, d) for k, d, _ in RFC4231]
    hmacs += [(rng.bytes(int(rng.integers(0, 200))), rng.bytes(int(rng.integers(0, 300))))
              for _ in range(N_HASH)]  # fmt: skip
    cases, labels = ac.channel_cases(rings, me, parent, cfg.parent, sibling)
    ring = rings[me]
    data = b"".join(rec.hash_record(m) for m in msgs)
    data += b"".join(rec.hmac_record(k, d) for k, d in hmacs)
    data += ac.keys_record(ring, parent) + b"".join(rec.gate_record(c, d) for c, d in cases)
    kinds = ["H"] * len(msgs) + ["M"] * len(hmacs) + ["K"] + [f"G{c}" for c, _ in cases]
    return {
        "data": data, "kinds": kinds, "msgs": msgs, "hmacs": hmacs, "cases": cases,
        "labels": labels, "rings": rings,
        "sha": [hashlib.sha256(m).digest() for m in msgs],
        "mac": [hmac.new(k, d, hashlib.sha256).digest() for k, d in hmacs],
        "gate": ac.python_verdicts(ring, parent, cfg.parent, cases), "runs": {},
    }  # fmt: skip


def _auth_run(target: tg.Target, setup: dict[str, Any], auth: dict[str, Any]) -> dict[str, Any]:
    if target.name not in auth["runs"]:
        got = _run(target, setup, "double", auth["data"], auth["kinds"])
        n_h, n_m = len(auth["msgs"]), len(auth["hmacs"])
        auth["runs"][target.name] = {
            "sha": [g[0] for g in got[:n_h]],
            "mac": [g[0] for g in got[n_h : n_h + n_m]],
            "gate": got[n_h + n_m + 1 :],
        }
    return auth["runs"][target.name]


def test_reference_vectors_are_the_published_ones(auth) -> None:
    """The hard-coded FIPS 180-4 and RFC 4231 values are what hashlib and hmac give."""
    import hashlib
    import hmac

    for m, hexd in FIPS_VECTORS.items():
        assert hashlib.sha256(m).hexdigest() == hexd
    for k, d, hexd in RFC4231:
        assert hmac.new(k, d, hashlib.sha256).hexdigest() == hexd


@pytest.mark.parametrize("target", tg.TARGETS, ids=lambda t: t.name)
def test_sha256_and_hmac_equal_hashlib(target: tg.Target, setup, auth) -> None:
    """SHA-256 of 300 random messages (0-300 bytes) and the three FIPS 180-4 vectors ("abc",
    448 bits, a million 'a') equal hashlib; HMAC-SHA256 of RFC 4231 cases 1-4, 6, 7 and 300
    random (key, message) pairs (keys 0-199 bytes: shorter and longer than a block) equal hmac."""
    got = _auth_run(target, setup, auth)
    assert got["sha"] == auth["sha"]
    assert [g.hex() for g in got["sha"][-3:]] == list(FIPS_VECTORS.values())
    assert got["mac"] == auth["mac"]
    assert [g.hex() for g in got["mac"][:6]] == [h for _, _, h in RFC4231]


def _c_reason(code: int, raw: bytes) -> str:
    return (
        rec.GATE_REASONS[code] if code in rec.GATE_REASONS else f"malformed:{_c_field(code, raw)}"
    )


@pytest.mark.parametrize("target", tg.TARGETS, ids=lambda t: t.name)
def test_gate_rejects_exactly_what_python_rejects(target: tg.Target, setup, auth) -> None:
    """The C gate on the sequence of tests/onboard_c/auth_cases.py gives the Python gate's
    verdict for every message, naming the same reason: every single-byte corruption of a tagged
    parameter and state message (3 flips per byte), a wrong key, a tag for other receivers only,
    a sibling posing as the coordinator or the parent, a relabelled tag, replays, a wrong
    vehicle column, oversize, an authentic epoch from the future and sequence jump (rejected and
    not recorded: the genuine message after each passes); the genuine messages decode to the
    same values."""
    got = _auth_run(target, setup, auth)["gate"]
    py = auth["gate"]
    c = [
        g if g[0] == 0 else _c_reason(g[0], raw)
        for g, (_, raw) in zip(got, auth["cases"], strict=True)
    ]
    assert c == py
    accepted = [lab for lab, v in zip(auth["labels"], py, strict=True) if not isinstance(v, str)]
    assert accepted == ["genuine", "genuine, newer (docking)", "new epoch",
                        "genuine after a future epoch", "genuine after a sequence jump",
                        "parent genuine", "parent genuine, newer",
                        "parent genuine after both"]  # fmt: skip
    rejected = {lab: v for lab, v in zip(auth["labels"], py, strict=True) if isinstance(v, str)}
    assert rejected["epoch from the future"] == "epoch-future"
    assert rejected["parent epoch from the future"] == "epoch-future"
    assert rejected["sequence jump"] == "seq-jump"
    assert rejected["parent sequence jump"] == "seq-jump"
    flips = [v for lab, v in zip(auth["labels"], py, strict=True) if "flip" in lab]
    assert all(isinstance(v, str) for v in flips) and len(flips) == 3 * (
        140 + 8 + 3 * 18 + 80 + 8 + 2 * 18
    )
    reasons = {v for v in py if isinstance(v, str)}
    assert {"bad-mac", "no-tag", "wrong-sender", "unknown-sender", "unauthenticated",
            "bad-trailer", "replay", "oversize", "wrong-vehicle"} <= reasons  # fmt: skip


@pytest.mark.parametrize("target", tg.TARGETS, ids=lambda t: t.name)
def test_keyed_step_equals_the_keyed_python_vehicle(target: tg.Target, setup, auth) -> None:
    """With receive keys at fmpc_init, the closed-loop trace sealed as the runtime seals it,
    every 9th broadcast replaced by a sibling's forgery and every 11th by a replay, the parent's
    corrupted states corrupted after sealing: fmpc_step equals the VehicleNode with the same
    KeyRing (flags and corners exact, wheels to the law-order bound); the forgeries cost
    broadcasts (safe mode and hold show up as in Python)."""
    from onboard_c import auth_cases as ac

    rings, cfg = auth["rings"], setup["cfg"]
    me, parent = cfg.vehicle_id, cfg.parent_id
    coord = rings[ac.COORDINATOR]
    sib = rings[next(v for v in setup["sc"].tree.ids if v not in (me, parent))]
    everyone = [v for v in coord.identities if v != ac.COORDINATOR]
    ticks, _ = _trace(setup)
    sealed, last, n_params = [], None, 0
    for j, (now, pose, params, par) in enumerate(ticks):
        if params is not None:
            n_params += 1
            good = coord.seal(params, everyone)
            if n_params % 9 == 4:  # a sibling's tag under the coordinator's index: bad-mac
                params = ac.forged(sib, params, [me], 0)
            elif n_params % 11 == 6 and last is not None:  # the last genuine one again: replay
                params = last
            else:
                params = last = good
        if par is not None:
            par = rings[parent].seal(encode(decode(par)) if j % 40 != 13 else par, [me])
            if j % 40 == 13:
                par = par[:20] + bytes([par[20] ^ 1]) + par[21:]
        sealed.append((now, pose, params, par))
    ref = rec.ReferenceVehicle(cfg, setup["laws"], setup["rs"], keys=rings[me])
    expect = [ref.step(*t) for t in sealed]
    data = ac.keys_record(rings[me], parent) + b"".join(rec.step_record(*t) for t in sealed)
    got = _run(target, setup, "double", data, ["K"] + ["S"] * len(sealed))[1:]
    g = np.array([r[:-1] for r in got], dtype=float)
    e = np.array(expect, dtype=float)
    np.testing.assert_array_equal(g[:, 0], e[:, 0])
    np.testing.assert_array_equal(g[:, 3:5], e[:, 3:5])
    np.testing.assert_allclose(g[:, 1:3], e[:, 1:3], rtol=0, atol=DOUBLE_LAW_BOUND)
    np.testing.assert_allclose(g[:, 5:8], e[:, 5:8], rtol=0, atol=DOUBLE_LAW_BOUND)
    assert {0, 1, 8} <= {int(f) for f in e[:, 0]}
    params_rejected, parent_rejected = ref.node.params.rejected, ref.node.parent_inbox.rejected
    assert params_rejected["bad-mac"] >= 3 and params_rejected["replay"] >= 2
    corrupted = sum(1 for j, t in enumerate(ticks) if t[3] is not None and j % 40 == 13)
    assert corrupted == 9  # ticks 13, 53, 93, 133, 173 (broadcasts), 213 ... 333 (docking)
    assert parent_rejected == {"bad-mac": corrupted}


# ---- the example firmware loop (examples/firmware): a vehicle of the runtime driven by C ----
def _fleet_run(setup: dict[str, Any], rings: Any, duration: float, firmware: Path | None):
    """Coordinator and every vehicle on one in-process bus with a stepped clock (tagged
    messages); the deepest follower through the firmware loop when ``firmware`` is given."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "examples" / "firmware"))
    from shim import FirmwareVehicle

    from formation_mpc.runtime.bus import LocalHub
    from formation_mpc.runtime.config import vehicle_config
    from formation_mpc.runtime.coordinator_node import Coordinator
    from formation_mpc.runtime.vehicle_node import VehicleNode

    sc, laws, rs = setup["sc"], setup["laws"], setup["rs"]
    clock = [0.0]
    hub = LocalHub(lambda: clock[0])
    coord = Coordinator(sc, laws, hub.connect(), epoch=1, clock=lambda: clock[0],
                        keys=rings["coordinator"])  # fmt: skip
    nodes = []
    for v in sc.tree.ids:
        kw: dict[str, Any] = {"settings": rs, "epoch": 1, "clock": lambda: clock[0]}
        kw["keys"] = rings[v]
        if firmware is not None and v == setup["cfg"].vehicle_id:
            nodes.append(FirmwareVehicle(vehicle_config(sc, v), laws, hub.connect(),
                                         firmware=firmware, **kw))  # fmt: skip
        else:
            nodes.append(VehicleNode(vehicle_config(sc, v), laws, hub.connect(), **kw))
    tick, delta = rs.tick, coord.scheme.delta
    k = j = 0
    while j * tick <= duration + 1e-9:
        t = j * tick
        while k * delta <= t + 1e-9:
            clock[0] = k * delta
            coord.step(k * delta)
            k += 1
        clock[0] = t
        for node in nodes:
            node.step(t)
        j += 1
    for node in nodes:
        if isinstance(node, FirmwareVehicle):
            node.firmware.close()
    return nodes[list(sc.tree.ids).index(setup["cfg"].vehicle_id)]


def test_firmware_loop_drives_a_vehicle_of_the_runtime(setup, auth) -> None:
    """examples/firmware: firmware_loop.c (host build) behind shim.FirmwareVehicle drives the
    deepest follower among Python vehicles and the coordinator (tagged messages, the runtime's
    tick, the scenario's noise): it parks within the docking ball (slot tolerance) of its slot
    as the Python vehicle does in the same run, on the same path within 0.05 m up to the docking
    step and within 0.05 m of it at the end."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "examples" / "firmware"))
    from shim import build_firmware

    _, c_path = setup["mods"]["double"]
    exe = build_firmware(c_path, setup["out"] / "firmware")
    duration = 12.0
    py_node = _fleet_run(setup, auth["rings"], duration, None)
    fw_node = _fleet_run(setup, auth["rings"], duration, exe)
    py, fw = py_node.report(), fw_node.report()
    cfg = setup["cfg"]
    slot = np.asarray(cfg.goal_slot[:2])
    for rep in (py, fw):
        assert np.hypot(*(rep.poses[-1, :2] - slot)) <= cfg.slot_tolerance
    parked = [node.ticks[-1].flags & StateFlag.PARKED for node in (py_node, fw_node)]
    assert parked == [StateFlag.PARKED, StateFlag.PARKED]
    # the same path up to the corner switches: the Python plant switches at the exact kδ
    # inside a tick (δ = 0.1309 s, tick 0.02 s), the firmware at its next tick (measured
    # largest gap 0.029 m); in the docking step those few ms change the bang-bang docking path,
    # so there only the end is compared (both end at the foot of the perpendicular from the
    # slot onto nearly the same heading line: docs/simulation.md, "Docking")
    gap = np.hypot(*(fw.poses[:, :2] - py.poses[:, :2]).T)
    late = StateFlag.DOCKING | StateFlag.CARRIED | StateFlag.PARKED
    docking = [
        next(i for i, tk in enumerate(node.ticks) if tk.flags & late) for node in (py_node, fw_node)
    ]
    assert 100 < min(docking) < gap.size - 100  # the formation phase, then the docking step
    assert gap[: min(docking)].max() < 0.05
    assert gap[-1] < 0.05
    before, end = gap[: min(docking)].max(), gap[-1]
    print(f"firmware vs Python: {before:.4f} m to the docking step, {end:.4f} m at the end")


def test_firmware_vehicle_in_a_distributed_run(setup, tmp_path: Path) -> None:
    """``run --distributed``'s fleet (runtime.launch.Fleet: the coordinator and five vehicle
    processes over Zenoh on loopback) with the deepest follower's process replaced by the shim
    and its firmware (FleetPlan.prefix): the coordinator's run ends normally, every process
    exits 0, and the firmware-driven vehicle ends parked within the slot tolerance of its slot,
    as the Python vehicles do."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "examples" / "firmware"))
    from shim import build_firmware

    from formation_mpc.runtime.config import vehicle_config
    from formation_mpc.runtime.launch import Fleet, FleetPlan, free_port

    _, c_path = setup["mods"]["double"]
    exe = build_firmware(c_path, tmp_path / "firmware")
    shim = Path(__file__).parents[1] / "examples" / "firmware" / "shim.py"
    sc, cfg = setup["sc"], setup["cfg"]
    me = cfg.vehicle_id
    plan = FleetPlan(
        vehicle_ids=tuple(sc.tree.ids), workdir=tmp_path / "work", duration=14.0,
        port=free_port(), wait=60.0, kill_after=5.0,
        prefix={me: [sys.executable, str(shim), "--firmware", str(exe), "--"]},
    )  # fmt: skip
    with Fleet(plan, env={"OPENBLAS_NUM_THREADS": "1"}) as fleet:
        fleet.start_all()
        rc = fleet.wait_coordinator(120.0)
        codes = fleet.stop()
    assert rc == 0 and set(codes.values()) == {0}, (rc, codes)
    for vid in sc.tree.ids:
        rep = json.loads(fleet.reports(vid)[-1].read_text(encoding="utf-8"))
        slot = np.asarray(vehicle_config(sc, vid).goal_slot[:2])
        err = float(np.hypot(*(np.asarray(rep["poses"][-1][:2]) - slot)))
        assert err <= cfg.slot_tolerance, (vid, err)
        # the firmware's ticks are marked "firmware" (shim.FirmwareVehicle), the others not
        assert ("firmware" in rep["statuses"]) == (vid == me), vid
    assert "Traceback" not in (plan.workdir / f"{me}.log").read_text()


def test_parent_state_times_are_judged_as_in_python(setup: dict[str, Any]) -> None:
    """A parent state stamped ahead of the clock (by more than max_age) or older than the state
    timeout is ignored by the module exactly as by the Python vehicle (judge_state): the
    deepest follower's ticks with its parent's states re-stamped, host build, bit-equal."""
    ticks, _ = _trace(setup)
    bad = []
    for j, (now, pose, params, parent) in enumerate(ticks):
        if parent is not None and j % 5 in (1, 3):
            try:
                st = decode(parent)
            except InputError:
                bad.append((now, pose, params, parent))  # a corrupted one stays corrupted
                continue
            shift = 1.0 if j % 5 == 1 else -1.0  # ahead of the clock / older than the timeout
            parent = encode(replace(st, time=now + shift))
        bad.append((now, pose, params, parent))
    ref = rec.ReferenceVehicle(setup["cfg"], setup["laws"], setup["rs"])
    expect = [ref.step(*t) for t in bad]
    rejected = ref.node.state_rejected
    assert rejected.get("from-future", 0) > 10 and rejected.get("too-old", 0) > 10
    data = b"".join(rec.step_record(*t) for t in bad)
    got = _run(tg.HOST, setup, "double", data, ["S"] * len(bad))
    g = np.array([x[:-1] for x in got], dtype=float)
    e = np.array(expect, dtype=float)
    np.testing.assert_array_equal(g[:, 0], e[:, 0])  # flags (NO_PARENT where Python has it)
    np.testing.assert_array_equal(g[:, 3:5], e[:, 3:5])
    np.testing.assert_allclose(g[:, 1:3], e[:, 1:3], rtol=0, atol=DOUBLE_LAW_BOUND)
    np.testing.assert_allclose(g[:, 5:8], e[:, 5:8], rtol=0, atol=DOUBLE_LAW_BOUND)

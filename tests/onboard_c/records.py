"""Input records of the C harness (fmpc_test_main.c) and the Python reference of each record.

The reference of a step is the real :class:`formation_mpc.runtime.vehicle_node.VehicleNode` on an
in-process hub, with its plant pose set to the given pose before each tick (so it integrates
nothing): the composition of ParameterFilter, decode and VehicleController that a vehicle runs.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from formation_mpc.runtime.bus import DEFAULT_RUN, LocalHub, params_key, state_key

STEP_OUT = struct.Struct("<i2d2d2ddI")
PROP_OUT = struct.Struct("<i3d2dd")
FORM_OUT = struct.Struct("<i2d")
PARAM_OUT = struct.Struct("<QQdd8d3diii")
STATE_OUT = struct.Struct("<QQdd3dIi")

# the C decoder's codes and the field Python's InputError names (kind-specific where two)
C_FIELDS = {
    -1: "message.length", -2: "message.magic", -3: "message.version", -4: "message.kind",
    -5: "message.crc", -6: "padding", -7: "send_time", -8: "params.sample_time",
    -9: "params.matrix", -10: "params.state", -11: "params.mode", -12: "params.target",
    -13: "flags", -14: "state.pose", -15: "state.time",
}  # fmt: skip
# the gate's codes and runtime.gate.Gate's reasons (decoder codes: "malformed:<field>")
GATE_REASONS = {
    -16: "oversize", -17: "unauthenticated", -18: "bad-trailer", -19: "unknown-sender",
    -20: "wrong-sender", -21: "no-tag", -22: "bad-mac", -23: "wrong-vehicle", -24: "replay",
    -25: "wrong-key", -26: "epoch-future", -27: "seq-jump",
}  # fmt: skip

GATE_NOW = 1.5
"""The receive time (s) of the gate records: the auth cases' messages are sent at 1.5 s."""


def _msg(data: bytes | None) -> bytes:
    data = data or b""
    return struct.pack("<H", len(data)) + data


def step_record(now: float, pose: Any, params: bytes | None, parent: bytes | None) -> bytes:
    """'S': a tick."""
    return b"S" + struct.pack("<4d", now, *np.asarray(pose, float)) + _msg(params) + _msg(parent)


def propagate_record(a: Any, x: Any, periods: int, docking: bool) -> bytes:
    """'P': fmpc_propagate."""
    vals = [*np.asarray(a, float).reshape(8), *np.asarray(x, float).reshape(3)]
    return b"P" + struct.pack("<11diB", *vals, periods, int(docking))


def formation_record(mode: int, own: Any, parent: Any, ref: Any) -> bytes:
    """'F': fmpc_formation."""
    vals = [*np.asarray(own, float), *np.asarray(parent, float), *np.asarray(ref, float)]
    return b"F" + struct.pack("<B9d", mode, *vals)


def decode_record(data: bytes) -> bytes:
    """'D': fmpc_decode."""
    return b"D" + _msg(data)


def keys_record(
    keyed: bool, n_ids: int, me: int, coordinator: int, parent: int, kc: bytes, kp: bytes
) -> bytes:
    """'K': fmpc_init with these receive keys (``keyed`` False: without keys)."""
    return (
        b"K" + struct.pack("<B4H", int(keyed), n_ids, me, coordinator, parent) + _msg(kc) + _msg(kp)
    )


def gate_record(channel: int, data: bytes, timed: bool = False, now: float = GATE_NOW) -> bytes:
    """'G': fmpc_gate on channel 0 (parameters) or 1 (the parent's state) received at ``now``;
    'V': timed."""
    return (b"V" if timed else b"G") + struct.pack("<Bd", channel, now) + _msg(data)


def hash_record(data: bytes) -> bytes:
    """'H': SHA-256 of ``data`` (streamed through fmpc_sha256_update)."""
    return b"H" + struct.pack("<I", len(data)) + data


def hmac_record(key: bytes, data: bytes) -> bytes:
    """'M': HMAC-SHA256."""
    return b"M" + _msg(key) + _msg(data)


def parse(out: bytes, kinds: list[str]) -> list[tuple[Any, ...]]:
    """The output records, one per input record of the given kinds."""
    res: list[tuple[Any, ...]] = []
    pos = 0
    for k in kinds:
        if k == "K":
            res.append(())
            continue
        if k in "HM":
            res.append((out[pos : pos + 32],))
            pos += 32
            continue
        if k == "V":
            res.append(struct.unpack_from("<iI", out, pos))
            pos += 8
            continue
        if k in ("G0", "G1"):
            (code,) = struct.unpack_from("<i", out, pos)
            pos += 4
            body0: tuple[Any, ...] = ()
            if code == 0:
                fmt_ = PARAM_OUT if k == "G0" else STATE_OUT
                body0 = fmt_.unpack_from(out, pos)
                pos += fmt_.size
            res.append((code, *body0))
            continue
        if k == "D":
            (code,) = struct.unpack_from("<i", out, pos)
            pos += 4
            body: tuple[Any, ...] = ()
            if code == 1:
                body = PARAM_OUT.unpack_from(out, pos)
                pos += PARAM_OUT.size
            elif code == 2:
                body = STATE_OUT.unpack_from(out, pos)
                pos += STATE_OUT.size
            res.append((code, *body))
            continue
        fmt = {"S": STEP_OUT, "P": PROP_OUT, "F": FORM_OUT}[k]
        res.append(fmt.unpack_from(out, pos))
        pos += fmt.size
    assert pos == len(out), f"{len(out) - pos} bytes left over"
    return res


class ReferenceVehicle:
    """The Python vehicle step at given poses: VehicleNode ticks with its plant held still."""

    def __init__(self, config: Any, laws: Any, settings: Any, keys: Any = None) -> None:
        from formation_mpc.runtime.vehicle_node import VehicleNode

        self.now = 0.0
        self.hub = LocalHub(clock=lambda: self.now)
        self.coordinator = self.hub.connect()
        self.parent = self.hub.connect()
        self.node = VehicleNode(
            config,
            laws,
            self.hub.connect(),
            settings=settings,
            epoch=1,
            clock=lambda: self.now,
            keys=keys,
        )
        self.parent_key = state_key(DEFAULT_RUN, config.parent_id) if config.parent_id else None

    def step(
        self, now: float, pose: Any, params: bytes | None, parent: bytes | None
    ) -> tuple[float, ...]:
        """(flags, wheels 2, trajectory 2, formation 2, trajectory stop) after one tick."""
        self.now = now
        if params:
            self.coordinator.publish(params_key(DEFAULT_RUN), params)
        if parent and self.parent_key:
            self.parent.publish(self.parent_key, parent)
        n = self.node
        n.t = now
        n.pose = np.asarray(pose, dtype=float).copy()
        tick = n.step(now)
        wheels = np.clip(tick.trajectory_wheels + tick.formation_wheels, -1.0, 1.0)
        return (
            int(tick.flags), *wheels.tolist(), *n.traj.tolist(), *n.form.tolist(),
            float(n.traj_stop_at),
        )  # fmt: skip

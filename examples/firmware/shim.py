"""The thin Python bridge between the runtime's bus and the example firmware loop.

:class:`FirmwareVehicle` is a runtime vehicle (:class:`formation_mpc.runtime.vehicle_node.
VehicleNode`: the plant stand-in, the measurement, the state publication with its tags) whose
control is the C program ``firmware_loop.c`` over a pipe: every tick it hands the firmware the
measured pose and the *raw* payloads that arrived on ``formation/<run>/params`` and on the parent's
state key (tags and all; the firmware's own gate authenticates them) and applies the wheels the
firmware answers. Works on any :class:`~formation_mpc.runtime.bus.Bus` (Zenoh or in-process).

Build the firmware with :func:`build_firmware`; see docs/onboard-c.md ("Example firmware loop").
"""

from __future__ import annotations

import struct
import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from formation_mpc.onboard.auth import KeyRing
from formation_mpc.onboard.modes import StateFlag
from formation_mpc.runtime.bus import params_key, state_key
from formation_mpc.runtime.reports import VehicleTick
from formation_mpc.runtime.vehicle_node import VehicleNode

HERE = Path(__file__).resolve().parent
FLAGS = ["-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-O2", "-ffp-contract=off"]
_OUT = struct.Struct("<i2d2d2dd")


def build_firmware(module_c: Path, exe: Path, cc: str = "gcc") -> Path:
    """Compile the generated ``fmpc_<id>.c`` with ``firmware_loop.c`` into ``exe``."""
    name = module_c.stem
    cmd = [cc, *FLAGS, f'-DFMPC_MODULE_H="{name}.h"', f"-I{module_c.parent}", str(module_c),
           str(HERE / "firmware_loop.c"), "-lm", "-o", str(exe)]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=300)
    return exe


def _msg(data: bytes) -> bytes:
    return struct.pack("<H", len(data)) + data


def _msgs(payloads: list[bytes]) -> bytes:
    payloads = payloads[-255:]
    return struct.pack("<B", len(payloads)) + b"".join(_msg(p) for p in payloads)


class Firmware:
    """The firmware process and its pipe protocol (firmware_loop.c's header comment)."""

    def __init__(self, exe: Path, keys: KeyRing | None, parent_id: str | None) -> None:
        self.proc = subprocess.Popen(
            [str(exe)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            bufsize=0,
            start_new_session=True,  # a signal to the vehicle's group is the bridge's to handle;
        )  # the firmware ends when the pipe closes (also when the bridge is killed)
        if keys is None:
            head = struct.pack("<B4H", 0, 0, 0, 0, 0) + _msg(b"") + _msg(b"")
        else:
            ids = keys.identities
            parent = ids.index(parent_id) if parent_id else 0xFFFF
            kp = keys.receive[parent_id] if parent_id else b""
            head = struct.pack("<B4H", 1, len(ids), keys.index, ids.index("coordinator"), parent)
            head += _msg(keys.receive["coordinator"]) + _msg(kp)
        self._write(head)

    def _write(self, data: bytes) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(data)

    def tick(
        self, now: float, pose: Any, params: list[bytes], parent: list[bytes]
    ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, float]:
        """(flags, wheels, corner, formation wheels, the corner's stop time) of one step."""
        rec = struct.pack("<4d", now, *np.asarray(pose, float)) + _msgs(params) + _msgs(parent)
        self._write(rec)
        assert self.proc.stdout is not None
        out = self.proc.stdout.read(_OUT.size)
        if len(out) != _OUT.size:
            raise RuntimeError(f"firmware exited ({self.proc.poll()})")
        v = _OUT.unpack(out)
        return int(v[0]), np.array(v[1:3]), np.array(v[3:5]), np.array(v[5:7]), float(v[7])

    def close(self) -> None:
        """Close the pipe; the firmware loop ends by itself."""
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        self.proc.wait(timeout=10)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


class FirmwareVehicle(VehicleNode):
    """A runtime vehicle whose step is the C firmware's (same constructor + ``firmware``)."""

    def __init__(self, *args: Any, firmware: Path, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.firmware = Firmware(firmware, self.keys, self.config.parent_id)
        self.raw_params = self.bus.subscribe(params_key(self.run_id))
        pid = self.config.parent_id
        raw = None if pid is None else self.bus.subscribe(state_key(self.run_id, pid))
        self.raw_parent = raw

    def step(self, now: float) -> VehicleTick:
        """The plant to ``now``, the firmware's step on the raw payloads, the state message."""
        self._advance(now)
        params = [r.payload for r in self.raw_params.drain()]
        parent = [r.payload for r in self.raw_parent.drain()] if self.raw_parent else []
        self.params.drain()  # the Python gate's copies are not used
        if self.parent_inbox is not None:
            self.parent_inbox.drain()
        self._draw_noise(now)
        own = self._measure()
        flags, _, traj, form, stop = self.firmware.tick(now, own, params, parent)
        self.traj, self.form, self.traj_stop_at = traj, form, stop
        self.publish_state(own, now, flags)
        traj_now = traj if now < stop - 1e-9 else np.zeros(2)
        tick = VehicleTick(
            now, self.pose.copy(), traj_now, form.copy(), bool(flags & StateFlag.SAFE_MODE),
            "firmware", bool(flags & StateFlag.DOCKING), bool(flags & StateFlag.PARKED), flags,
            bool(flags & StateFlag.CARRIED),
        )  # fmt: skip
        self._log.append(tick)
        return tick


def main(argv: list[str]) -> None:
    """``python shim.py --firmware EXE -- PYTHON -m formation_mpc.cli vehicle ID [options]``.

    Runs the ``formation-mpc vehicle`` command (Zenoh, TLS and tags with ``--keys``, report,
    trace, signals) with its step done by the firmware: the form ``FleetPlan.prefix`` gives a
    vehicle of ``run --distributed`` (``prefix={"l2": [python, "shim.py", "--firmware", exe,
    "--"]}``).
    """
    import sys

    import formation_mpc.runtime.vehicle_node as vehicle_node
    from formation_mpc.cli import main as cli_main

    if (
        len(argv) < 6
        or argv[0] != "--firmware"
        or argv[2] != "--"
        or argv[4:6] != ["-m", "formation_mpc.cli"]
    ):
        sys.exit("usage: shim.py --firmware EXE -- PYTHON -m formation_mpc.cli vehicle ID ...")
    exe = Path(argv[1])

    class Bound(FirmwareVehicle):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, firmware=exe, **kwargs)

    vehicle_node.VehicleNode = Bound  # type: ignore[misc]  # the CLI imports it on use
    sys.argv = ["formation-mpc", *argv[6:]]
    cli_main()


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])

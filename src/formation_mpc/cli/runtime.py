"""``formation-mpc coordinator`` and ``formation-mpc vehicle``: the deployment path over Zenoh.

Both load the same scenario (the built-in default without ``--scenario``) and its explicit laws
(offline: compiled once and cached), open a Zenoh peer session on loopback and run their loop
for ``--duration`` seconds of wall-clock time (see docs/runtime.md)::

    formation-mpc coordinator --port 7447 --duration 20
    formation-mpc vehicle lead --connect 7447 --duration 20 --report lead.json

``--json`` prints the run's summary as one JSON object; ``--report FILE`` writes it (for a
vehicle with every tick's pose). Ctrl-C ends the loop cleanly (the session is closed).
Every option is checked before anything is loaded or opened (a bad number or an unwritable
``--report`` path is an :class:`~formation_mpc.errors.InputError` naming the option).
This module also runs as ``python -m formation_mpc.cli.runtime {coordinator,vehicle} ...``
(the ``formation-mpc`` app, with its error handling :func:`formation_mpc.cli._errors.run_cli`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import threading
from pathlib import Path
from typing import Annotated, Any

import typer

from formation_mpc.cli._options import CacheDirOpt, FolderForceOpt, NoNoiseOpt

ScenarioOpt = Annotated[
    Path | None,
    typer.Option("--scenario", help="Scenario TOML (default: the built-in default scenario)."),
]
CacheOpt = CacheDirOpt
DurationOpt = Annotated[float, typer.Option("--duration", help="Wall-clock seconds to run.")]
ReportOpt = Annotated[Path | None, typer.Option("--report", help="Write the summary JSON here.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option("--connect", help="Peer PORT (on 127.0.0.1) or HOST:PORT (repeatable)."),
]
KeysOpt = Annotated[
    Path | None,
    typer.Option("--keys", help="Fleet keys (formation-mpc keys init): TLS + message tags."),
]
ListenOpt = Annotated[
    str, typer.Option("--listen", help="Listen address (other than loopback needs --keys).")
]
LossOpt = Annotated[
    tuple[float, float],
    typer.Option("--loss", help="Injected loss probability: incoming, outgoing."),
]
InsecureOpt = Annotated[
    bool,
    typer.Option(
        "--insecure", help="No keys: unauthenticated messages, loopback only (anyone local "
        "can then command the fleet).",
    ),
]  # fmt: skip
RunOpt = Annotated[
    str,
    typer.Option("--run", help="Run identity: the second chunk of every key (one fleet per run)."),
]
ReadyOpt = Annotated[
    Path | None,
    typer.Option("--ready-file", help="Write the start-up progress here (the launcher reads it)."),
]


def _load(scenario: Path | None, cache_dir: Path | None) -> tuple[Any, Any]:
    from formation_mpc.formation.laws import compile_mode_laws
    from formation_mpc.scenario import default_scenario, load_scenario

    sc = default_scenario() if scenario is None else load_scenario(scenario)
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, cache_dir)
    return sc, laws


def _stop_on_signal() -> threading.Event:
    """The loop's stop: SIGINT, SIGTERM, or the launcher's death (runtime.lifetime)."""
    from formation_mpc.runtime.lifetime import watch_parent

    stop = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    watch_parent(stop)
    return stop


def _run_id(value: str) -> str:
    """``--run``, checked by the keys' own rule (``runtime.topics.check_run``)."""
    from formation_mpc.errors import InputError
    from formation_mpc.runtime.topics import check_run

    try:
        return check_run(value)
    except InputError as exc:
        raise InputError("--run", exc.problem) from None


def _ready(path: Path | None, stage: str, **info: Any) -> None:
    """Tell the launcher how far the start-up got (atomically: it never reads half a file)."""
    if path is None:
        return
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"stage": stage, **info}), encoding="utf-8")
    os.replace(tmp, path)


def _emit(summary: dict[str, Any], report: Path | None, json_output: bool) -> None:
    from formation_mpc.cli import _out

    text = json.dumps(summary)
    if report is not None:  # atomically, mode and link kept, listed as ours (cli/_out.py)
        _out.write_file(report, "--report", False, lambda p: p.write_text(text, "utf-8"),
                        _out.recorded, record=True)  # fmt: skip
    if json_output:
        typer.echo(text)


def _positive(option: str, value: float) -> None:
    from formation_mpc.errors import InputError

    if not (math.isfinite(value) and value > 0):
        raise InputError(option, f"must be a positive finite number, got {value}")


def _non_negative(option: str, value: float) -> None:
    from formation_mpc.errors import InputError

    if not (math.isfinite(value) and value >= 0):
        raise InputError(option, f"must be a finite number >= 0, got {value}")


def _port(option: str, value: int, *, lowest: int) -> None:
    from formation_mpc.errors import InputError

    if not lowest <= value <= 65535:
        raise InputError(option, f"must be a port in [{lowest}, 65535], got {value}")


def _zenoh(
    identity: str,
    listen: str,
    port: int,
    connect: list[str] | None,
    keys: Path | None,
    insecure: bool = False,
) -> tuple[Any, Any]:
    """Zenoh settings and the key ring of ``identity``. Keys are required unless ``insecure``
    (plain TCP, loopback only, warned)."""
    from formation_mpc.errors import InputError
    from formation_mpc.onboard.auth import load_keyring
    from formation_mpc.runtime.bus import ZenohSettings, parse_peer
    from formation_mpc.runtime.keys import tls_files
    from formation_mpc.runtime.security import access_control

    peers = tuple(parse_peer(c) for c in connect or ())
    if keys is not None and insecure:
        raise InputError("--insecure", "conflicts with --keys (choose one)")
    if keys is None and not insecure:
        raise InputError(
            "--keys", "required: the fleet's keys (formation-mpc keys init DIR), or --insecure "
            "for unauthenticated messages on loopback",
        )  # fmt: skip
    if keys is None:  # warned by _session_open (not before an error such as a port in use)
        return ZenohSettings(listen_ports=(port,), host=listen, peers=peers), None
    ring = load_keyring(keys, identity)
    tls = tls_files(keys, identity)
    acl = access_control(ring.identities)
    return ZenohSettings(listen_ports=(port,), host=listen, peers=peers, tls=tls, acl=acl), ring


def _session_open(ring: Any) -> None:
    """Called once the Zenoh session is open: warn if messages are not authenticated."""
    if ring is None:
        typer.echo("warning: --insecure: messages are not authenticated (loopback only)", err=True)


def _ports(option: str, values: list[str] | None) -> None:
    from formation_mpc.runtime.bus import parse_peer

    for v in values or ():
        parse_peer(v)


def _writable(option: str, path: Path | None) -> None:
    """A file we will write at the end of the run: fail now, not after ``--duration``."""
    from formation_mpc.errors import InputError

    if path is None:
        return
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise InputError(option, f"{path} is a directory")
    if not parent.is_dir():
        raise InputError(option, f"directory {parent} does not exist")
    if path.exists() and not os.access(path, os.W_OK):
        raise InputError(option, f"{path} is not writable")
    if not path.exists() and not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(option, f"directory {parent} is not writable")
    if option == "--report":  # never over a file formation-mpc did not write (cli/_out.py)
        from formation_mpc.cli import _out

        _out.check_file(path, option, False, _out.recorded, "remove it or choose another file")


def coordinator(
    scenario: ScenarioOpt = None,
    port: Annotated[int, typer.Option("--port", help="Listen port on 127.0.0.1.")] = 7447,
    connect: ConnectOpt = None,
    duration: DurationOpt = 15.0,
    epoch: Annotated[
        int | None, typer.Option("--epoch", help="Epoch (default: now in ms; a restart is newer).")
    ] = None,
    wait: Annotated[
        float,
        typer.Option(
            "--wait",
            help="Wait this long for every vehicle's authenticated state; one missing then is "
            "an error (0: start at once, for a restart).",
        ),
    ] = 30.0,
    cache_dir: CacheOpt = None,
    report: ReportOpt = None,
    json_output: JsonOpt = False,
    keys: KeysOpt = None,
    listen: ListenOpt = "127.0.0.1",
    loss: LossOpt = (0.0, 0.0),
    state_file: Annotated[
        Path | None,
        typer.Option("--state-file", help="Keep the reference's state here (resumed on restart)."),
    ] = None,
    insecure: InsecureOpt = False,
    run: RunOpt = "fleet",
    ready_file: ReadyOpt = None,
) -> None:
    """Run the coordinator: one trajectory solve and one 2×4 matrix broadcast per period δ.

    It drives nobody until every vehicle of the scenario has sent an authenticated state
    (``--wait`` > 0; a vehicle missing then is an error naming it); ``--wait 0`` starts at once
    without that check (a restart that resumes a fleet already running).
    """
    from formation_mpc.errors import InputError
    from formation_mpc.runtime.bus import ZenohBus
    from formation_mpc.runtime.coordinator_node import Coordinator
    from formation_mpc.runtime.settings import RuntimeSettings

    _port("--port", port, lowest=1)
    _ports("--connect", connect)
    _positive("--duration", duration)
    _non_negative("--wait", wait)
    if epoch is not None and not 0 <= epoch < 2**64:
        raise InputError("--epoch", f"must be an integer in [0, 2**64), got {epoch}")
    _writable("--report", report)
    _writable("--state-file", state_file)
    _writable("--ready-file", ready_file)
    _run_id(run)
    resume = _read_json("--state-file", state_file)
    rs = RuntimeSettings(loss_in=loss[0], loss_out=loss[1])
    settings, ring = _zenoh("coordinator", listen, port, connect, keys, insecure)
    sc, laws = _load(scenario, cache_dir)
    stop = _stop_on_signal()
    with ZenohBus(settings) as bus:  # a taken port ends the start here (the launcher waits)
        _session_open(ring)
        _ready(ready_file, "listening", pid=os.getpid())
        node = Coordinator(
            sc, laws, bus, epoch=epoch, keys=ring, settings=rs, resume=resume, run=run
        )
        missing = node.wait_for_vehicles(wait, stop) if wait > 0 else ()
        if missing and not stop.is_set():
            raise InputError(
                "vehicles", f"no authenticated state from {', '.join(missing)} within --wait "
                f"{wait:g} s: the fleet does not start without them (nothing was driven)",
            )  # fmt: skip
        if not stop.is_set():  # a stop during the wait: nothing was driven, nothing starts
            _ready(ready_file, "started", pid=os.getpid())
        rep = node.run(duration, stop, state_file=state_file)
    summary = rep.to_dict()
    summary["missing_at_start"] = list(missing)  # only with --wait 0 or a stop: see above
    _emit(summary, report, json_output)


def vehicle(
    vehicle_id: Annotated[str, typer.Argument(help="The vehicle's id in the scenario.")],
    scenario: ScenarioOpt = None,
    port: Annotated[int, typer.Option("--port", help="Listen port (0: any free).")] = 0,
    connect: ConnectOpt = None,
    duration: DurationOpt = 15.0,
    tick: Annotated[float, typer.Option("--tick", help="Loop period (s).")] = 0.02,
    max_age: Annotated[float, typer.Option("--max-age", help="Reject older messages (s).")] = 0.25,
    hold_time: Annotated[
        float, typer.Option("--hold-time", help="Keep the last matrix this long, then stop (s).")
    ] = 0.3,
    cache_dir: CacheOpt = None,
    report: ReportOpt = None,
    json_output: JsonOpt = False,
    keys: KeysOpt = None,
    listen: ListenOpt = "127.0.0.1",
    loss: LossOpt = (0.0, 0.0),
    pose_file: Annotated[
        Path | None,
        typer.Option("--pose-file", help="Keep the true pose here (read back on a restart)."),
    ] = None,
    trace: Annotated[
        Path | None,
        typer.Option("--trace", help="Append one line 't x y theta flags' per tick here."),
    ] = None,
    no_noise: NoNoiseOpt = False,
    bundle: Annotated[
        Path | None,
        typer.Option(
            "--bundle",
            help="This vehicle's bundle (formation-mpc bundle): no scenario file, no solver.",
        ),
    ] = None,
    plant: Annotated[
        bool,
        typer.Option("--plant", help="Drive the plant stand-in (formation-mpc plant): schedules."),
    ] = False,
    insecure: InsecureOpt = False,
    run: RunOpt = "fleet",
) -> None:
    """Run one vehicle: exact plant at wall-clock time, k^A and the explicit law (no optimiser)."""
    from formation_mpc.errors import InputError
    from formation_mpc.onboard.filter import FilterSettings
    from formation_mpc.runtime.bus import ZenohBus
    from formation_mpc.runtime.settings import RuntimeSettings
    from formation_mpc.runtime.vehicle_node import VehicleNode

    _port("--port", port, lowest=0)
    _ports("--connect", connect)
    _positive("--duration", duration)
    _positive("--tick", tick)
    _positive("--max-age", max_age)
    _positive("--hold-time", hold_time)
    _writable("--report", report)
    _writable("--trace", trace)
    _run_id(run)
    if bundle is not None:
        from formation_mpc.runtime.bundle import read_bundle

        if scenario is not None or cache_dir is not None:
            raise InputError("--bundle", "takes the place of --scenario and --cache-dir")
        config, laws = read_bundle(bundle)  # numpy + stdlib: no scenario layer, no solver
        if config.vehicle_id != vehicle_id:
            raise InputError("--bundle", f"{bundle} is vehicle {config.vehicle_id!r}'s")
    else:
        from formation_mpc.runtime.config import vehicle_config

        sc, laws = _load(scenario, cache_dir)
        config = vehicle_config(sc, vehicle_id)  # unknown id: InputError before any session
    if no_noise:
        config = dataclasses.replace(config, wheel_noise_std=0.0, measurement_noise_std=0.0)
    rs = RuntimeSettings(
        tick=tick,
        filter=FilterSettings(max_age=max_age, hold_time=hold_time),
        loss_in=loss[0],
        loss_out=loss[1],
    )
    settings, ring = _zenoh(vehicle_id, listen, port, connect or ["7447"], keys, insecure)
    initial = _read_pose(pose_file)
    stop = _stop_on_signal()
    with ZenohBus(settings) as bus, contextlib.ExitStack() as files:
        _session_open(ring)
        node = VehicleNode(
            config, laws, bus, settings=rs, keys=ring, initial_pose=initial,
            plant="remote" if plant else "local", run=run,
        )  # fmt: skip
        fh = None if trace is None else files.enter_context(trace.open("a", encoding="utf-8"))
        rep = node.run(duration, stop, pose_file=pose_file, trace=fh)
    summary = rep.to_dict()
    if report is None:  # the per-tick trajectory only goes to the file
        for key in ("times", "poses", "wheels", "safe_mode", "statuses"):
            summary.pop(key)
    _emit(summary, report, json_output)


def bundle(
    out: Annotated[Path, typer.Option("--out", help="Directory: one bundle per vehicle.")],
    scenario: ScenarioOpt = None,
    cache_dir: CacheOpt = None,
    force: FolderForceOpt = False,
) -> None:
    """Compile the laws and write each vehicle's bundle (its configuration and laws) for
    ``formation-mpc vehicle ID --bundle OUT/ID``: the vehicle process then loads no solver."""
    from formation_mpc.cli import _out

    _out.check_run_folder(out, "--out", force)
    sc, laws = _load(scenario, cache_dir)

    def write(tmp: Path) -> None:
        write_bundles(sc, laws, tmp)

    _out.publish_folder(out, write, "--out", force)
    typer.echo(f"{sc.tree.n_vehicles} vehicle bundles in {out}")


def write_bundles(sc: Any, laws: Any, out: Path) -> list[Path]:
    """One bundle per vehicle of ``sc`` under ``out/<id>`` (checked for the runtime first)."""
    from formation_mpc.runtime.bundle import write_bundle
    from formation_mpc.runtime.config import vehicle_config

    configs = [vehicle_config(sc, vid) for vid in sc.tree.ids]
    return [write_bundle(c, laws, out / c.vehicle_id) for c in configs]


def _read_json(option: str, path: Path | None) -> Any:
    """The JSON kept by a previous run (``None``: no file yet)."""
    from formation_mpc.errors import InputError

    if path is None or not path.exists():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(option, f"{path}: {exc}") from None


def _read_pose(path: Path | None) -> Any:
    """The pose kept by a previous run of this vehicle (``None``: none; the scenario's start)."""
    from formation_mpc.errors import InputError

    pose = _read_json("--pose-file", path)
    if pose is None:
        return None
    if not (isinstance(pose, list) and len(pose) == 3):
        raise InputError("--pose-file", f"{path}: expected [x, y, theta]")
    return pose


def main() -> None:
    """``python -m formation_mpc.cli.runtime``: the ``formation-mpc`` app and its error handling."""
    from formation_mpc.cli import app
    from formation_mpc.cli._errors import run_cli

    run_cli(app)


if __name__ == "__main__":
    main()

"""Starting, supervising and stopping a fleet of runtime processes on one machine.

:class:`Fleet` starts the coordinator and one process per vehicle (``formation-mpc coordinator``
/ ``vehicle``, run as ``python -m formation_mpc.cli``), each in its own session (process group),
with its output in ``workdir/<name>.log``, its report in ``workdir/<name>-<n>.json`` (``n``: the
incarnation, a restart adds one), a vehicle's true pose in ``workdir/<id>.pose.json`` and its
per-tick trace in ``workdir/<id>-<n>.trace``, the coordinator's checkpoint in
``workdir/coordinator.state.json`` (so a restarted process goes on from where it was). Every
child ever started is tracked by PID; :meth:`Fleet.stop` (and leaving the ``with`` block, also on
an exception) sends SIGTERM to every live process group, waits up to ``kill_after`` seconds, then
SIGKILLs what is left and reaps everything, so nothing is left running. Every child also
watches the launcher (:mod:`~formation_mpc.runtime.lifetime`), so none outlives a ``kill -9``
of it. :meth:`Fleet.start_all` starts the fleet whole or not at all: the coordinator first (it
claims the port), then the plant and the vehicles, until the coordinator has heard every
vehicle; a process that dies first is a :class:`StartError` naming it and its own error line.

The plant stand-in: with ``FleetPlan.plant`` (what ``run --distributed`` starts) one more
process, ``formation-mpc plant`` (:mod:`formation_mpc.runtime.plant_node`), integrates every
vehicle's exact nonlinear plant in real time with the scenario's disturbances, driven by the
vehicles' timed wheel schedules (``vehicle --plant``); its true poses are the run's record,
its checkpoint ``workdir/plant.state.json`` the truth across a restart of the plant, its trace
``workdir/plant-<n>.trace``. Without it each vehicle process integrates its own plant
(docs/runtime.md, "The plant stand-in").
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

from formation_mpc.errors import InputError
from formation_mpc.runtime.lifetime import PARENT_ENV, parent_token
from formation_mpc.runtime.record import communication, distributed_result, read_trace
from formation_mpc.scheme.config import Scenario
from formation_mpc.scheme.coordinator import Scheme
from formation_mpc.simulation.result import SimulationResult

__all__ = [
    "COORDINATOR_NAME",
    "PLANT_NAME",
    "Fleet",
    "FleetPlan",
    "StartError",
    "collect",
    "free_port",
    "keep_logs",
]

COORDINATOR_NAME = "coordinator"
PLANT_NAME = "plant"


@dataclass(frozen=True)
class FleetPlan:
    """What to start. ``duration``: the coordinator's run (s); vehicles run until stopped.

    ``host``: the coordinator's address the vehicles connect to (and it listens on);
    ``prefix``: argv put in front of a process's command, by name (e.g. ``ip netns exec NS``);
    ``extra``: more options for a process, by name; ``wait``: how long the coordinator waits
    for every vehicle's first state message; ``plant``: start the plant stand-in (the vehicles
    drive it instead of integrating their own plant); ``run``: the run identity. Without
    ``keys`` every process gets ``--insecure`` (plain, loopback only).
    """

    vehicle_ids: tuple[str, ...]
    workdir: Path
    duration: float
    port: int = 7447
    host: str = "127.0.0.1"
    scenario_file: Path | None = None
    keys: Path | None = None
    cache_dir: Path | None = None
    bundles: Path | None = None  # one bundle per vehicle (runtime.bundle): vehicles load no solver
    wait: float = 60.0
    kill_after: float = 5.0
    python: str = sys.executable
    prefix: Mapping[str, Sequence[str]] = field(default_factory=dict)
    extra: Mapping[str, Sequence[str]] = field(default_factory=dict)
    plant: bool = False
    run: str = "fleet"  # the run identity in every key (one fleet per run; cli.runtime --run)

    @property
    def names(self) -> tuple[str, ...]:
        """Every process of the plan in start order (the plant, the vehicles, the coordinator)."""
        first = (PLANT_NAME,) if self.plant else ()
        return (*first, *self.vehicle_ids, COORDINATOR_NAME)

    @property
    def ready_file(self) -> Path:
        """Where the coordinator reports its start-up (``listening``, then ``started``)."""
        return self.workdir / "coordinator.ready"

    def common(self, name: str = COORDINATOR_NAME) -> list[str]:
        """Options process ``name`` takes: a vehicle with a bundle reads no scenario file."""
        out: list[str] = []
        bundled = self.bundles is not None and name not in (COORDINATOR_NAME, PLANT_NAME)
        if bundled:
            assert self.bundles is not None
            out += ["--bundle", str(self.bundles / name)]
        if self.scenario_file is not None and not bundled:
            out += ["--scenario", str(self.scenario_file)]
        out += ["--keys", str(self.keys)] if self.keys is not None else ["--insecure"]
        out += ["--run", self.run]
        if self.cache_dir is not None and not bundled and name != PLANT_NAME:
            out += ["--cache-dir", str(self.cache_dir)]
        return out

    def argv(self, name: str, incarnation: int) -> list[str]:
        """The command line of process ``name`` (``coordinator`` or a vehicle id)."""
        cli = [self.python, "-m", "formation_mpc.cli"]
        report = self.workdir / f"{name}-{incarnation}.json"
        listen = "127.0.0.1" if self.host == "127.0.0.1" else "0.0.0.0"
        if name == PLANT_NAME:
            cmd = [
                "plant", "--connect", f"{self.host}:{self.port}", "--listen", listen,
                "--duration", repr(self.duration + self.wait + 3600.0),
                "--state-file", str(self.workdir / "plant.state.json"),
                "--trace", str(self.workdir / f"plant-{incarnation}.trace"),
            ]  # fmt: skip
        elif name == COORDINATOR_NAME:
            wait = self.wait if incarnation == 0 else 0.0  # a restart resumes a running fleet
            cmd = [
                "coordinator", "--port", str(self.port), "--listen", self.host,
                "--duration", repr(self.duration), "--wait", repr(wait),
                "--state-file", str(self.workdir / "coordinator.state.json"),
                "--ready-file", str(self.ready_file),
            ]  # fmt: skip
        else:
            if name not in self.vehicle_ids:
                raise InputError("vehicle", f"unknown vehicle id {name!r}")
            # vehicles run until the fleet stops them (SIGTERM: report written)
            cmd = [
                "vehicle", name, "--connect", f"{self.host}:{self.port}", "--listen", listen,
                "--duration", repr(self.duration + self.wait + 3600.0),
                "--trace", str(self.workdir / f"{name}-{incarnation}.trace"),
            ]  # fmt: skip
            # the true pose across a restart: the plant's, or (no plant) the vehicle's own
            pose_file = ["--pose-file", str(self.workdir / f"{name}.pose.json")]
            cmd += ["--plant"] if self.plant else pose_file
        return [
            *self.prefix.get(name, ()), *cli, *cmd, *self.common(name), "--report", str(report),
            *self.extra.get(name, ()),
        ]  # fmt: skip


@contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGTERM and SIGINT held back while a child is spawned and registered, then handled.

    A handler that raises (``run --distributed``'s SIGTERM, Ctrl-C) inside ``Popen`` (after the
    fork) or before the child is in :attr:`Fleet.children` would leave that child running: the
    fleet's stop could not see it (measured once in CI: one process left after a SIGTERM that
    came as the last process started). Only the main thread can swap handlers; elsewhere this
    is a no-op.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    kinds = (signal.SIGTERM, signal.SIGINT)
    old = {k: signal.signal(k, lambda signum, frame: caught.append(signum)) for k in kinds}
    try:
        yield
    finally:
        for k, handler in old.items():
            signal.signal(k, handler)
        for signum in caught:  # now the fleet knows the child: the old handler may raise
            handler = old[signal.Signals(signum)]
            if callable(handler):
                handler(signum, None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(signum)


class StartError(InputError):
    """A fleet that could not start whole: ``field`` names the process (``vehicle v3``,
    ``coordinator``, ``plant``), the message its cause."""

    def __init__(self, name: str, message: str) -> None:
        label = name if name in (COORDINATOR_NAME, PLANT_NAME) else f"vehicle {name}"
        super().__init__(label, message)
        self.process = name


@dataclass
class _Child:
    name: str
    incarnation: int
    process: subprocess.Popen[bytes]
    log_offset: int = 0


class Fleet:
    """The processes of one run (module docstring). Use as a context manager."""

    def __init__(self, plan: FleetPlan, env: Mapping[str, str] | None = None) -> None:
        self.plan = plan
        self.env = {
            **os.environ, "OPENBLAS_NUM_THREADS": "1", **(env or {}), PARENT_ENV: parent_token()
        }  # fmt: skip
        self.children: list[_Child] = []
        plan.workdir.mkdir(parents=True, exist_ok=True)

    # -- processes ---------------------------------------------------------------------------
    def start(self, name: str, extra: Sequence[str] = ()) -> int:
        """Start (or restart) process ``name`` (``extra``: more options, the last one counts);
        its PID."""
        n = sum(1 for c in self.children if c.name == name)
        argv = [*self.plan.argv(name, n), *extra]
        with (self.plan.workdir / f"{name}.log").open("ab") as log, _signals_deferred():
            offset = log.tell()  # this incarnation's part of the log starts here
            proc = subprocess.Popen(
                argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                env=self.env, start_new_session=True,
            )  # fmt: skip
            self.children.append(_Child(name, n, proc, offset))
        return proc.pid

    def start_all(self, timeout: float | None = None) -> None:
        """Start the fleet whole or not at all.

        The coordinator first: it claims the port (a taken one fails the start before anything
        else runs) and reports ``listening``; then the plant (if any) and the vehicles. Returns
        once the coordinator reports ``started`` (every vehicle sent an authenticated state;
        with ``wait`` 0 it does not wait, so that is at once). A process that exits first
        raises :class:`StartError` naming it and its own error line (from this incarnation's
        part of its log, which is kept); so does ``timeout`` (default: ``wait`` + 30 s). A
        restarted coordinator (incarnation > 0) gets ``--wait 0``: it resumes a running fleet.
        """
        bound = self.plan.wait + 30.0 if timeout is None else timeout
        end = time.monotonic() + bound
        self.plan.ready_file.unlink(missing_ok=True)
        self.start(COORDINATOR_NAME)
        self._await_stage("listening", end)
        for name in self.plan.names:
            if name != COORDINATOR_NAME:
                self.start(name)
        self._await_stage("started", end)

    def _await_stage(self, stage: str, end: float) -> None:
        stages = ("listening", "started")
        while True:
            for c in self.children:
                if c.process.poll() is not None:
                    raise StartError(c.name, self._cause(c))
            try:
                got = json.loads(self.plan.ready_file.read_text(encoding="utf-8"))["stage"]
            except (OSError, ValueError, KeyError, TypeError):
                got = None
            if got in stages and stages.index(got) >= stages.index(stage):
                return
            if time.monotonic() >= end:
                waiting = "the coordinator to listen" if stage == "listening" else "every vehicle"
                raise StartError(COORDINATOR_NAME, f"timed out waiting for {waiting}")
            time.sleep(0.05)

    def cause(self, name: str) -> str:
        """The latest incarnation of ``name``'s exit and its own error line (see ``_cause``)."""
        for c in reversed(self.children):
            if c.name == name:
                return self._cause(c)
        return "never started"

    def _cause(self, child: _Child) -> str:
        """A dead child's own error line (its log's last ``error:`` line) and exit status."""
        rc = child.process.returncode
        try:
            with (self.plan.workdir / f"{child.name}.log").open("rb") as f:
                f.seek(child.log_offset)  # this incarnation's lines only
                text = f.read().decode("utf-8", errors="replace")
        except OSError:
            text = ""
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        errors = [ln.removeprefix("error: ") for ln in lines if ln.startswith("error: ")]
        why = errors[-1] if errors else (lines[-1] if lines else "no output")
        return f"exit status {rc}: {why}"

    def current(self, name: str) -> subprocess.Popen[bytes]:
        """The latest incarnation of ``name``."""
        for c in reversed(self.children):
            if c.name == name:
                return c.process
        raise InputError("process", f"{name!r} was never started")

    def signal(self, name: str, sig: int) -> None:
        """Send ``sig`` to the latest incarnation of ``name`` (if it still runs)."""
        proc = self.current(name)
        if proc.poll() is None:
            os.kill(proc.pid, sig)

    def kill9(self, name: str) -> None:
        """``kill -9`` the latest incarnation of ``name`` and reap it."""
        proc = self.current(name)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()

    @property
    def pids(self) -> tuple[int, ...]:
        """Every PID this fleet started."""
        return tuple(c.process.pid for c in self.children)

    def running(self) -> tuple[str, ...]:
        """Names of the processes still running."""
        return tuple(c.name for c in self.children if c.process.poll() is None)

    def wait_coordinator(self, timeout: float) -> int | None:
        """Wait for the latest coordinator to exit (``None``: still running after ``timeout``)."""
        try:
            return self.current(COORDINATOR_NAME).wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, names: Sequence[str] | None = None) -> dict[str, int]:
        """SIGTERM, then SIGKILL after ``kill_after`` s; every child reaped. Exit codes by name
        (of the latest incarnation; −9 where SIGKILL was needed)."""
        targets = [c for c in self.children if names is None or c.name in names]
        for c in targets:
            if c.process.poll() is None:
                try:
                    os.killpg(c.process.pid, signal.SIGTERM)
                    os.killpg(c.process.pid, signal.SIGCONT)  # a frozen one must see it
                except ProcessLookupError:
                    continue
        end = time.monotonic() + self.plan.kill_after
        for c in targets:
            try:
                c.process.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(c.process.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                c.process.wait()
        return {c.name: int(c.process.returncode) for c in targets}

    def __enter__(self) -> Fleet:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- results -----------------------------------------------------------------------------
    def reports(self, name: str) -> list[Path]:
        """The report files of every incarnation of ``name`` that wrote one."""
        out = []
        for c in self.children:
            path = self.plan.workdir / f"{name}-{c.incarnation}.json"
            if c.name == name and path.exists():
                out.append(path)
        return out

    def plant_records(self) -> list[dict[str, object]]:
        """The plant's report of every incarnation, its trace where it wrote none (killed)."""
        from formation_mpc.runtime.plant_node import read_plant_trace

        done = {int(p.stem.rsplit("-", 1)[1]) for p in self.reports(PLANT_NAME)}
        out = [json.loads(p.read_text(encoding="utf-8")) for p in self.reports(PLANT_NAME)]
        for n, trace in self.traces(PLANT_NAME):
            if n not in done:
                text = trace.read_text(encoding="utf-8")
                out.append(read_plant_trace(text, self.plan.vehicle_ids))
        return out

    def traces(self, name: str) -> list[tuple[int, Path]]:
        """``(incarnation, trace file)`` of every incarnation of vehicle ``name``."""
        return [
            (c.incarnation, self.plan.workdir / f"{name}-{c.incarnation}.trace")
            for c in self.children
            if c.name == name and (self.plan.workdir / f"{name}-{c.incarnation}.trace").exists()
        ]


def keep_logs(workdir: Path) -> bool:
    """Keep ``workdir`` (its logs, reports and traces) for the user: marked so that the next
    launcher does not reclaim it (:mod:`~formation_mpc.runtime.lifetime`), its secrets (the
    run's keys) and bundles removed. Returns ``True``."""
    import shutil

    from formation_mpc.runtime.lifetime import KEEP_FILE

    for sub in ("keys", "bundles"):
        shutil.rmtree(workdir / sub, ignore_errors=True)
    (workdir / KEEP_FILE).write_text("logs of a run that did not finish\n", encoding="utf-8")
    return True


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on now (the OS's choice)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def collect(
    fleet: Fleet,
    scenario: Scenario,
    scheme: Scheme,
    *,
    wall_time_s: float = 0.0,
    duration: float | None = None,
) -> tuple[SimulationResult, dict[str, object]]:
    """The run's record and message counts from the fleet's report files (``record``).

    A vehicle incarnation that wrote no report (``kill -9``) contributes its trace.
    """
    coordinators = [
        json.loads(p.read_text(encoding="utf-8")) for p in fleet.reports(COORDINATOR_NAME)
    ]
    vehicles: dict[str, list[dict[str, object]]] = {}
    for vid in fleet.plan.vehicle_ids:
        reps = []
        done = {int(p.stem.rsplit("-", 1)[1]) for p in fleet.reports(vid)}
        for p in fleet.reports(vid):
            reps.append(json.loads(p.read_text(encoding="utf-8")))
        for n, trace in fleet.traces(vid):
            if n not in done:
                reps.append(read_trace(trace.read_text(encoding="utf-8"), vid))
        vehicles[vid] = reps
    duration = fleet.plan.duration if duration is None else duration
    plants = fleet.plant_records()
    result = distributed_result(
        scenario, scheme, coordinators, vehicles, duration, wall_time_s=wall_time_s,
        plants=plants,
    )  # fmt: skip
    full = {vid: [r for r in rs if "sent" in r] for vid, rs in vehicles.items()}
    comm = communication(coordinators, full, duration, [p for p in plants if "sent" in p])
    comm["processes_started"] = len(fleet.children)
    comm["reports_missing"] = sorted(
        f"{c.name}-{c.incarnation}"
        for c in fleet.children
        if not (fleet.plan.workdir / f"{c.name}-{c.incarnation}.json").exists()
    )
    return result, comm

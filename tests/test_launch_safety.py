"""``run --distributed`` is safe by default (issue 18), with real processes on loopback.

Keyed unless ``--insecure`` (warned on the terminal and in ``metrics.json``); a fleet starts
whole or not at all (a vehicle with a bad key file: one line naming it and its own error, exit
2, nothing driven, its log kept); no process outlives a ``kill -9`` of the launcher, whose work
folder the next start reclaims; a second fleet on a taken port starts nothing and leaves the
first one's run as it would have been. Every wait is bounded; every test checks that no process
it started is left.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REALTIME
from formation_mpc.runtime.bus import wait_for
from formation_mpc.runtime.keys import init_keys
from formation_mpc.runtime.lifetime import (
    KEEP_FILE,
    OWNER_FILE,
    WORKDIR_PREFIX,
    new_workdir,
    process_start,
    reclaim_workdirs,
)
from formation_mpc.scenario import default_scenario
from test_distributed import _alive_with  # live formation_mpc processes by command line

pytestmark = [
    pytest.mark.skipif(sys.platform != "linux", reason="process control is POSIX/Linux"),
    pytest.mark.slow,  # real fleets of processes in real time
]

CLI = [*REALTIME, sys.executable, "-m", "formation_mpc.cli"]  # nice execs: the PID is the CLI's
IDS = tuple(default_scenario().tree.ids)


def _env(tmp: Path) -> dict[str, str]:
    """The launcher's environment: its own temporary folder, so its work folders are seen."""
    tmp.mkdir(parents=True, exist_ok=True)
    return {**os.environ, "OPENBLAS_NUM_THREADS": "1", "TMPDIR": str(tmp), "NO_COLOR": "1"}


def _run(args: list[str], tmp: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CLI, "run", "--distributed", *args], env=_env(tmp), capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip


def test_default_run_is_keyed_and_insecure_is_warned(tmp_path: Path) -> None:
    """No option: the run makes its own keys (TLS + tags), keeps no secret in its output;
    ``--insecure`` prints its warning on the terminal and records it in ``metrics.json``."""
    out = tmp_path / "keyed"
    proc = _run(["--out", str(out), "--duration", "2", "--no-noise", "--json"], tmp_path / "t", 240)
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["secure"] is True and metrics["keys"] == "run" and metrics["warnings"] == []
    assert metrics["messages_lost"] == 0
    assert "warning" not in proc.stderr
    assert not (out / "processes" / "keys").exists()
    logs = (out / "processes" / "coordinator.log").read_text()
    assert "not authenticated" not in logs
    assert list((tmp_path / "t").glob(f"{WORKDIR_PREFIX}*")) == []  # the work folder is gone

    plain = tmp_path / "plain"
    proc = _run(["--out", str(plain), "--duration", "2", "--no-noise", "--insecure"], tmp_path, 240)
    assert proc.returncode == 0, proc.stderr
    warning = (
        "warning: --insecure: the fleet's messages are not authenticated; any process on this "
        "machine can command its vehicles"
    )
    assert proc.stderr.splitlines()[0] == warning
    metrics = json.loads((plain / "metrics.json").read_text())
    assert metrics["secure"] is False and metrics["keys"] == "none"
    assert metrics["warnings"] == [warning.removeprefix("warning: ")]


def test_insecure_and_keys_conflict_and_process_commands_need_one(tmp_path: Path) -> None:
    """``--insecure`` with ``--keys`` is refused; a process command with neither refuses to
    start (nothing moves unauthenticated unless asked)."""
    proc = _run(["--out", str(tmp_path / "o"), "--insecure", "--keys", str(tmp_path)], tmp_path, 60)
    assert (proc.returncode, proc.stderr) == (
        2, "error: --insecure: conflicts with --keys (choose one)\n"
    )  # fmt: skip
    for cmd in (["coordinator"], ["vehicle", "lead"], ["plant"]):
        p = subprocess.run(
            [*CLI, *cmd, "--duration", "1"], capture_output=True, text=True, timeout=60,
            env=_env(tmp_path),
        )  # fmt: skip
        assert p.returncode == 2, (cmd, p.stderr)
        assert p.stderr.startswith("error: --keys: required: the fleet's keys"), p.stderr
        assert len(p.stderr.splitlines()) == 1


def test_a_vehicle_with_a_bad_key_file_stops_the_start(tmp_path: Path) -> None:
    """One vehicle's ``auth.json`` made world-readable: the run refuses to start within 15 s
    with one line naming that vehicle and its own error, exit 2, no output folder, every
    process gone, the logs kept where the line says."""
    keys = tmp_path / "keys"
    init_keys(keys, IDS)
    victim = "l1"
    (keys / victim / "auth.json").chmod(0o644)
    out = tmp_path / "out"
    t0 = time.monotonic()
    proc = _run(["--out", str(out), "--keys", str(keys), "--duration", "10"], tmp_path / "t", 60)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"error: vehicle {victim}: exit status 2: --keys: "), lines[0]
    assert "auth.json" in lines[0] and "(logs kept in " in lines[0]
    kept = Path(lines[0].rsplit("(logs kept in ", 1)[1].rstrip(")"))
    assert (kept / f"{victim}.log").is_file() and (kept / KEEP_FILE).is_file()
    assert not (kept / "keys").exists()
    assert not out.exists()
    assert elapsed < 15.0 + 5.0, elapsed  # the start-up bound; 5 s for this test's own start
    assert _alive_with(str(kept)) == []
    # nothing was driven: the coordinator never started its run
    ready = json.loads((kept / "coordinator.ready").read_text())
    assert ready["stage"] == "listening"


def test_swapped_identities_are_refused(tmp_path: Path) -> None:
    """Two vehicles' certificate and key swapped: refused at start, naming one of them."""
    keys = tmp_path / "keys"
    init_keys(keys, IDS)
    for name in ("cert.pem", "key.pem"):
        a, b = (keys / "l1" / name), (keys / "r1" / name)
        da, db = a.read_bytes(), b.read_bytes()
        a.write_bytes(db)
        b.write_bytes(da)
    proc = _run(["--out", str(tmp_path / "o"), "--keys", str(keys)], tmp_path / "t", 60)
    assert proc.returncode == 2, proc.stderr
    line = proc.stderr.strip()
    assert line.startswith(("error: vehicle l1: ", "error: vehicle r1: ")), line
    assert "certificate" in line
    kept = Path(line.rsplit("(logs kept in ", 1)[1].rstrip(")"))
    assert _alive_with(str(kept)) == []


def test_kill_9_of_the_launcher_leaves_no_process_and_the_next_start_reclaims(
    tmp_path: Path,
) -> None:
    """``kill -9`` of ``run --distributed`` once its fleet runs: 2 s later no process of that
    fleet is alive (each watches its launcher); the next start removes its work folder."""
    tmp = tmp_path / "t"
    launcher = subprocess.Popen(
        [*CLI, "run", "--distributed", "--out", str(tmp_path / "o"), "--duration", "60"],
        env=_env(tmp), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:

        def started() -> bool:
            folders = list(tmp.glob(f"{WORKDIR_PREFIX}*"))
            if len(folders) != 1 or not (folders[0] / "coordinator.ready").is_file():
                return False
            return json.loads((folders[0] / "coordinator.ready").read_text())["stage"] == "started"

        assert wait_for(started, 120.0, poll=0.1), "the fleet did not start"
        work = next(tmp.glob(f"{WORKDIR_PREFIX}*"))
        assert len(_alive_with(str(work))) == len(IDS) + 2  # vehicles, plant, coordinator
        launcher.kill()
        launcher.wait(10)
        time.sleep(2.0)
        assert _alive_with(str(work)) == []
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(10)
    assert work.is_dir()  # nobody could clean up after a kill -9 ...
    proc = _run(["--out", str(tmp_path / "o2"), "--duration", "1", "--no-noise"], tmp, 240)
    assert proc.returncode == 0, proc.stderr
    assert not work.exists()  # ... the next start did


def _run_id_of(work: Path) -> str:
    """The ``--run`` of the coordinator started in ``work`` (from its command line)."""
    for pid in _alive_with(str(work)):
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
        if "coordinator" in argv and "--run" in argv:
            return argv[argv.index("--run") + 1]
    raise AssertionError(f"no coordinator runs in {work}")


def _outsider(port: int, run: str, n: int) -> int:
    """A plain-TCP Zenoh peer that knows the run's exact keys and publishes ``n`` forged
    parameter messages (a newer epoch, a matrix that drives away) on them, once a second plain
    peer beside it hears its probes; returns how many of the ``n`` (and of the fleet's traffic,
    which would come on top) that peer received on ``formation/**``: that it is ``n`` shows the
    puts were made."""
    import zenoh

    from formation_mpc.onboard.messages import ParameterMessage, encode
    from formation_mpc.runtime.bus import params_key
    from formation_mpc.runtime.launch import free_port

    def config(listen: list[str], connect: list[str]) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        conf.insert_json5("scouting/multicast/enabled", "false")
        return conf

    ear_at = f"tcp/127.0.0.1:{free_port()}"
    heard: list[int] = []
    probes: list[int] = []

    def hear(sample: zenoh.Sample) -> None:
        (heard if len(sample.payload.to_bytes()) != 5 else probes).append(1)

    with (
        zenoh.open(config([ear_at], [f"tcp/127.0.0.1:{port}"])) as ear,
        zenoh.open(config([], [f"tcp/127.0.0.1:{port}", ear_at])) as z,
    ):  # a listener apart from the forger, linked to it
        ear.declare_subscriber("formation/**", hear)
        end = time.monotonic() + 10.0
        while not probes and time.monotonic() < end:  # the forger's link to the ear is up
            z.put(params_key(run), b"probe")
            time.sleep(0.05)
        for seq in range(n):
            now = time.time()
            forged = ParameterMessage(
                epoch=int(now * 1000) + 1, seq=seq, send_time=now, sample_time=now,
                matrix=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0), state=(0.0, 0.0, 0.0),
                mode=0, target=-1, flags=0,
            )  # fmt: skip
            z.put(params_key(run), encode(forged))
            time.sleep(0.01)
        wait_for(lambda: len(heard) >= n, 5.0, poll=0.02)
    return len(heard)


def test_a_second_fleet_on_a_taken_port_starts_nothing(tmp_path: Path) -> None:
    """A second ``run --distributed`` on the first one's port: its coordinator finds the port
    taken before any other of its processes starts (exit 2, one line); an outsider on plain TCP
    with the first run's exact keys gets nothing in or out (the default run is TLS-only: the
    takeover, strand and hijack attacks of plain mode need ``--insecure``); the first fleet's
    run goes on untouched: every vehicle ends in its slot, nothing lost or rejected (the
    outsider's packets reach no gate)."""
    from formation_mpc.runtime.launch import free_port

    port = free_port()
    first = subprocess.Popen(
        [*CLI, "run", "--distributed", "--out", str(tmp_path / "first"), "--port", str(port),
         "--no-noise", "--json"],
        env=_env(tmp_path / "t1"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        work = tmp_path / "t1"
        assert wait_for(
            lambda: any(
                (f / "coordinator.ready").is_file() for f in work.glob(f"{WORKDIR_PREFIX}*")
            ),
            120.0,
            poll=0.1,
        )
        second = _run(
            ["--out", str(tmp_path / "second"), "--port", str(port)], tmp_path / "t2", 120
        )
        assert second.returncode == 2, second.stderr
        line = second.stderr.strip()
        assert line.startswith("error: coordinator: exit status 2: "), line
        assert "Address already in use" in line
        assert not (tmp_path / "second").exists()
        kept = Path(line.rsplit("(logs kept in ", 1)[1].rstrip(")"))
        assert sorted(p.name for p in kept.glob("*.log")) == ["coordinator.log"]  # nobody else
        first_work = next(work.glob(f"{WORKDIR_PREFIX}*"))
        assert _outsider(port, _run_id_of(first_work), 200) == 200  # its own, nothing of the fleet
        stdout, stderr = first.communicate(timeout=240)
    finally:
        if first.poll() is None:
            first.kill()
            first.communicate(timeout=30)
    assert first.returncode == 0, stderr
    metrics = json.loads(stdout)
    assert metrics["converged"] is True
    assert metrics["final_slot_error_max"] < default_scenario().slot_tolerance
    assert metrics["messages_lost"] == 0
    assert sum(metrics["messages_rejected"].values()) == 0, metrics["messages_rejected"]


def test_reclaim_removes_only_dead_unkept_work_folders(tmp_path: Path) -> None:
    """A folder whose launcher is gone goes; one whose launcher lives, one kept on purpose, one
    whose PID was reused by another process (other start time) and a stranger's stay or go as
    stated."""
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone_start = process_start(gone.pid)
    gone.wait()
    live = new_workdir(tmp_path)  # this process: alive
    dead = tmp_path / f"{WORKDIR_PREFIX}dead"
    kept = tmp_path / f"{WORKDIR_PREFIX}kept"
    reused = tmp_path / f"{WORKDIR_PREFIX}reused"
    stranger = tmp_path / f"{WORKDIR_PREFIX}stranger"
    own_start = process_start(os.getpid())
    assert gone_start is not None and own_start is not None
    for folder, pid, start in (
        (dead, gone.pid, gone_start), (kept, gone.pid, gone_start),
        (reused, os.getpid(), own_start + 1),
    ):  # fmt: skip
        folder.mkdir()
        (folder / OWNER_FILE).write_text(json.dumps({"pid": pid, "start": start}))
    (kept / KEEP_FILE).write_text("")
    stranger.mkdir()
    removed = reclaim_workdirs(tmp_path)
    assert sorted(removed) == sorted([dead, reused])
    assert live.is_dir() and kept.is_dir() and stranger.is_dir()
    assert not dead.exists() and not reused.exists()
    assert (live.stat().st_mode & 0o777) == 0o700


@pytest.mark.parametrize("wrapper", [[], ["timeout", "120"]], ids=["exec", "forking-wrapper"])
def test_a_process_whose_launcher_dies_stops(tmp_path: Path, wrapper: list[str]) -> None:
    """:func:`watch_parent` in a process whose launcher is SIGKILLed: its stop is set at once
    and it exits by itself (here its loop ends on the stop: exit 0) within 2 s; started through
    a wrapper that forks (``timeout``), it is not stopped while the launcher lives."""
    child_code = (
        "import threading, sys, time\n"
        "from formation_mpc.runtime.lifetime import watch_parent\n"
        "stop = threading.Event(); assert watch_parent(stop) is not None\n"
        "print('ready', flush=True)\n"
        "stop.wait(60); sys.exit(0 if stop.is_set() else 3)\n"
    )
    parent_code = (
        "import os, subprocess, sys, time\n"
        "from formation_mpc.runtime.lifetime import parent_token\n"
        "env = {**os.environ, 'FMPC_PARENT_PID': parent_token()}\n"
        f"c = subprocess.Popen([*{wrapper!r}, sys.executable, '-c', {child_code!r}], env=env)\n"
        "print(c.pid, flush=True); time.sleep(120)\n"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", parent_code], stdout=subprocess.PIPE, text=True
    )
    try:
        assert parent.stdout is not None
        first = int(parent.stdout.readline())  # the child, or the wrapper around it
        assert parent.stdout.readline().strip() == "ready"  # the child's watcher runs
        kids = Path(f"/proc/{first}/task/{first}/children").read_text().split()
        child = int(kids[0]) if wrapper else first
        time.sleep(1.5)
        assert process_start(child) is not None and not _zombie(child)  # not stopped early
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        t0 = time.monotonic()
        assert wait_for(lambda: process_start(child) is None or _zombie(child), 5.0, poll=0.02)
        assert time.monotonic() - t0 < 2.0
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(10)


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] == "Z"
    except OSError:
        return True

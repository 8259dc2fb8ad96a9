"""A fleet's processes live no longer than their launcher, and its work folders are reclaimed.

A launcher (:class:`~formation_mpc.runtime.launch.Fleet`) puts its PID and that PID's start
time in the environment of every child (:data:`PARENT_ENV`, :func:`parent_token`). A child
started that way watches it (:func:`watch_parent`): once the launcher is gone (no such process,
a zombie, or another process under a reused PID) — ``kill -9`` of ``run --distributed``
included, where no handler of the launcher runs — the child's stop event is set, so its loop
ends as on a SIGTERM (motors stopped, session closed, report written), and if it has not exited
``grace`` seconds later it ends itself with :data:`ORPHAN_EXIT`. Watching the launcher by PID
(not ``getppid``, not ``PR_SET_PDEATHSIG``) works from any thread of the launcher and through any
command prefix, one that execs (``ip netns exec``) or one that forks (``timeout``).

A launcher's work folder (:func:`new_workdir`) holds :data:`OWNER_FILE` (its PID and the
kernel's start time of that PID, so a reused PID is not mistaken for it); the next launcher
removes every such folder whose owner is gone (:func:`reclaim_workdirs`), unless the folder was
kept on purpose (:data:`KEEP_FILE`: the logs of a run that failed to start, named on the
terminal).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Mapping
from pathlib import Path

__all__ = [
    "KEEP_FILE",
    "ORPHAN_EXIT",
    "OWNER_FILE",
    "PARENT_ENV",
    "WORKDIR_PREFIX",
    "new_workdir",
    "parent_token",
    "process_start",
    "reclaim_workdirs",
    "watch_parent",
]

PARENT_ENV = "FMPC_PARENT_PID"
ORPHAN_EXIT = 70  # EX_SOFTWARE: the launcher vanished and the graceful stop did not finish
WORKDIR_PREFIX = "fmpc-run-"
OWNER_FILE = "launcher.json"
KEEP_FILE = "KEEP"


def parent_token(pid: int | None = None) -> str:
    """``"<pid>:<start time>"`` of ``pid`` (default: this process), the value of
    :data:`PARENT_ENV`."""
    pid = os.getpid() if pid is None else pid
    return f"{pid}:{process_start(pid)}"


def _alive(pid: int, start: int) -> bool:
    """``pid`` runs (not a zombie) and is the process that started at ``start``."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text(encoding="ascii", errors="replace")
    except OSError:
        return False
    fields = stat.rpartition(")")[2].split()
    return len(fields) > 19 and fields[0] != "Z" and fields[19] == str(start)


def watch_parent(
    stop: threading.Event,
    *,
    grace: float = 1.0,
    poll: float = 0.1,
    env: Mapping[str, str] | None = None,
) -> threading.Thread | None:
    """Set ``stop`` when the launcher named by ``$FMPC_PARENT_PID`` is gone; exit after ``grace``.

    Returns the watching (daemon) thread, or ``None`` when the variable is unset (a process
    started by hand) or malformed. A launcher already gone at the call stops at once.
    """
    raw = (os.environ if env is None else env).get(PARENT_ENV, "")
    pid_text, _, start_text = raw.partition(":")
    try:
        parent, start = int(pid_text), int(start_text)
    except ValueError:
        return None
    if parent <= 1:
        return None

    def watch() -> None:
        while _alive(parent, start):
            time.sleep(poll)
        stop.set()
        time.sleep(grace)
        os._exit(ORPHAN_EXIT)

    thread = threading.Thread(target=watch, name="parent-watch", daemon=True)
    thread.start()
    return thread


def process_start(pid: int) -> int | None:
    """The kernel's start time of ``pid`` (clock ticks since boot; ``None``: no such process)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text(encoding="ascii", errors="replace")
    except OSError:
        return None
    fields = stat.rpartition(")")[2].split()  # the command name may hold spaces and ')'
    try:
        return int(fields[19])  # field 22 of proc(5); fields[0] is field 3
    except (IndexError, ValueError):
        return None


def _owner_alive(folder: Path) -> bool:
    try:
        owner = json.loads((folder / OWNER_FILE).read_text(encoding="utf-8"))
        pid, start = int(owner["pid"]), int(owner["start"])
    except (OSError, ValueError, KeyError, TypeError):
        return True  # not ours to judge: left alone
    return process_start(pid) == start


def reclaim_workdirs(base: Path | None = None) -> list[Path]:
    """Remove the work folders under ``base`` (default: the temporary folder) whose launcher is
    gone and that are not kept; returns the removed ones."""
    root = Path(tempfile.gettempdir() if base is None else base)
    removed = []
    for folder in sorted(root.glob(f"{WORKDIR_PREFIX}*")):
        if folder.is_symlink() or not folder.is_dir():
            continue
        if not (folder / OWNER_FILE).is_file() or (folder / KEEP_FILE).exists():
            continue
        if folder.stat().st_uid != os.getuid() or _owner_alive(folder):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(folder)
    return removed


def new_workdir(base: Path | None = None) -> Path:
    """A fresh private (0700) work folder owned by this process, after reclaiming stale ones."""
    reclaim_workdirs(base)
    folder = Path(tempfile.mkdtemp(prefix=WORKDIR_PREFIX, dir=None if base is None else base))
    owner = {"pid": os.getpid(), "start": process_start(os.getpid())}
    (folder / OWNER_FILE).write_text(json.dumps(owner), encoding="utf-8")
    return folder

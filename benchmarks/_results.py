"""The results file of a benchmark: a title, the run and the machine, the table (shared)."""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path


def results_text(title: str, run: str, body: list[str]) -> str:
    """Markdown of one benchmark run: ``# title``, then ``run`` followed by the interpreter, the
    machine, the load average and the package the numbers come from, then ``body``'s lines."""
    src = Path(sys.modules["formation_mpc"].__file__ or "").resolve().parent
    machine = (
        f"Python {platform.python_version()}, {platform.machine()}, {os.cpu_count()} cores, "
        f"load {os.getloadavg()[0]:.1f}; package at {src}."
    )
    return "\n".join([f"# {title}", "", f"{run}{machine}", "", *body, ""])

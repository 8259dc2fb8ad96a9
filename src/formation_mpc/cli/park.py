"""``formation-mpc park``: park one vehicle at the origin with the bang-bang trajectory MPC.

Options are read as text and parsed here, so that every bad value (missing, not a number, out of
range) raises :class:`~formation_mpc.errors.InputError`: one line on stderr, exit status 2.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import numpy as np
import typer

from formation_mpc.cli import _out
from formation_mpc.cli._errors import sigterm_raises
from formation_mpc.errors import InputError

if TYPE_CHECKING:
    from formation_mpc.trajectory.parking import ParkingMetrics, ParkingRun


def _number(field: str, text: str | None, default: float | None = None) -> float:
    if text is None:
        if default is None:
            raise InputError(field, "is required")
        return default
    try:
        value = float(text)
    except ValueError:
        raise InputError(field, f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise InputError(field, f"must be finite, got {text!r}")
    return value


def _integer(field: str, text: str | None, default: int) -> int:
    if text is None:
        return default
    try:
        return int(text)
    except ValueError:
        raise InputError(field, f"not an integer: {text!r}") from None


Opt = typer.Option


def park(
    x: Annotated[str | None, Opt("--x", metavar="FLOAT", help="Start x [m] (required).")] = None,
    y: Annotated[str | None, Opt("--y", metavar="FLOAT", help="Start y [m] (required).")] = None,
    theta: Annotated[
        str | None, Opt("--theta", metavar="FLOAT", help="Start heading [rad] (required).")
    ] = None,
    alpha: Annotated[
        str | None, Opt("--alpha", metavar="FLOAT", help="Share of the wheel limits, (0, 1].")
    ] = None,
    delta: Annotated[
        str | None, Opt("--delta", metavar="FLOAT", help="Sampling interval [s] (default π/24).")
    ] = None,
    nc: Annotated[str | None, Opt("--nc", metavar="INT", help="Control horizon Nc (6).")] = None,
    np_: Annotated[
        str | None, Opt("--np", metavar="INT", help="Prediction horizon Np (16).")
    ] = None,
    duration: Annotated[
        str | None, Opt("--duration", metavar="FLOAT", help="Simulated time [s] (10).")
    ] = None,
    out: Annotated[
        Path | None, Opt("--out", help="Write metrics.json, trajectory.csv and park.png here.")
    ] = None,
    force: Annotated[
        bool, Opt("--force", help="Replace output files formation-mpc did not write.")
    ] = False,
    as_json: Annotated[bool, Opt("--json", help="Print the metrics as one JSON object.")] = False,
    reverse: Annotated[
        bool,
        Opt(
            "--reverse/--one-way",
            help="Two-way terminal set (default), or the paper's one-way S (34).",
        ),
    ] = True,
) -> None:
    """Park one vehicle at the origin with the bang-bang trajectory MPC (--x, --y, --theta
    are required)."""
    from formation_mpc.trajectory.parking import run_parking
    from formation_mpc.trajectory.settings import TrajectorySettings

    start = (_number("x", x), _number("y", y), _number("theta", theta))
    a = _number("alpha", alpha, 0.7)
    if not 0.0 < a <= 1.0:
        raise InputError("alpha", f"must be in (0, 1], got {a}")
    d = _number("delta", delta, math.pi / 24)
    if not 1e-3 <= d <= 1.0:
        raise InputError("delta", f"must be in [0.001, 1] s, got {d}")
    n_c = _integer("nc", nc, 6)
    n_p = _integer("np", np_, 16)
    if not 1 <= n_c <= 8:
        raise InputError("nc", f"must be in [1, 8], got {n_c}")
    if not n_c <= n_p <= 200:
        raise InputError("np", f"must be in [nc, 200], got {n_p}")
    t_end = _number("duration", duration, 10.0)
    if not 0.0 < t_end <= 3600.0:
        raise InputError("duration", f"must be in (0, 3600] s, got {t_end}")
    if t_end < d:
        raise InputError("duration", "must be at least one sampling interval")
    settings = TrajectorySettings(
        delta=d, n_control=n_c, n_predict=n_p, alpha=a, reverse_terminal=reverse
    )
    if out is not None:
        _prepare(out, force)  # a bad --out fails now, not after the run
    with sigterm_raises():  # SIGTERM: no temporary file left in --out
        run = run_parking(start, settings, duration=t_end)
        metrics = run.metrics()
        if out is not None:
            _write(out, run, metrics, force)
    if as_json:
        typer.echo(json.dumps(metrics.to_dict()))
        return
    status = "converged" if metrics.converged else "did NOT converge"
    fs = ", ".join(f"{v:.3f}" for v in run.final_state)
    typer.echo(
        f"park from ({start[0]:g}, {start[1]:g}, {start[2]:g}): {status}"
        + (f" in {run.time_to_target_s:.2f} s" if run.converged else "")
        + f"; final state ({fs}); cost {run.closed_loop_cost:.3f}; "
        f"solve median {metrics.solve_ms_median:.2f} ms, max {metrics.solve_ms_max:.2f} ms"
        + (f"; files in {out}" if out is not None else "")
    )


_OUTPUTS = ("metrics.json", "trajectory.csv", "park.png")


def _prepare(out: Path, force: bool) -> None:
    """Refuse ``--out`` now (not after the run) if the files cannot be written there or one of
    them is a file formation-mpc did not write (:mod:`formation_mpc.cli._out`)."""
    _out.check_folder_files(out, list(_OUTPUTS), "--out", force)


def _write(out: Path, run: ParkingRun, metrics: ParkingMetrics, force: bool) -> None:
    """``metrics.json``, ``trajectory.csv`` (t, x, y, theta, u1, u2, moved) and ``park.png``.

    Each file is written under a temporary name in ``out`` and renamed into place, and recorded
    in the folder's manifest; other files in ``out`` are never touched.
    """
    from formation_mpc.plots.park import plot_parking

    def csv(path: Path) -> None:
        steps = run.wheels.shape[1]
        u = np.hstack([run.wheels, np.full((2, 1), np.nan)])
        moved = np.concatenate([run.moved, [np.nan]])
        table = np.column_stack([run.times, run.states.T, u.T, moved])
        np.savetxt(path, table[: steps + 1], delimiter=",", header="t,x,y,theta,u1,u2,moved",
                   comments="", fmt="%.10g")  # fmt: skip

    text = json.dumps(metrics.to_dict(), indent=2) + "\n"
    _out.write_folder_files(
        out,
        {
            "metrics.json": lambda p: p.write_text(text, encoding="utf-8"),
            "trajectory.csv": csv,
            "park.png": lambda p: plot_parking(run, p),
        },
        "--out",
        force,
    )

"""``formation-mpc run --distributed [SCENARIO] --out DIR [--keys DIR | --insecure] [--json]``.

Starts the coordinator, one process per vehicle and the plant stand-in (``formation-mpc plant``:
the robots, every vehicle's exact plant in real time with the scenario's disturbances, driven by
the vehicles' timed wheel schedules) on this machine (loopback), over TLS with mutual
authentication, access control and message tags: with the run's own new keys unless ``--keys``
names a fleet's, plain only with ``--insecure`` (warned); the fleet starts whole or not at all
(:meth:`~formation_mpc.runtime.launch.Fleet.start_all`). It runs the scenario for
its duration (or ``--duration``) in real time, stops every process (SIGTERM, SIGKILL after
``--kill-after`` s; nothing is left running) and writes into ``DIR`` the ``metrics.json`` of
``simulate`` (the same keys, computed by the same function from the processes' records) plus
the message counts, ``trajectories.csv`` and ``processes/`` (every process's report, trace and
log). ``--out`` follows the rules of every command (:mod:`formation_mpc.cli._out`): a folder
holding files formation-mpc did not write is refused unless ``--force``. The poses of the record
are the plant's true poses (docs/runtime.md, "The plant stand-in"). ``--mcap FILE``
also writes the run as an MCAP log (the rules of ``simulate --mcap``: :mod:`formation_mpc.logs`),
with the runtime's events (safe mode, stale parent, lost coordinator, restarts) on ``/log``.
"""

from __future__ import annotations

import json
import secrets
import shutil
import signal
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import typer

from formation_mpc.cli import _out
from formation_mpc.cli._options import (
    CacheDirOpt,
    FolderForceOpt,
    McapOpt,
    NoNoiseOpt,
    OverwriteMcapOpt,
)
from formation_mpc.errors import InputError

__all__ = ["INSECURE_WARNING", "run"]

INSECURE_WARNING = (
    "--insecure: the fleet's messages are not authenticated; any process on this machine can "
    "command its vehicles"
)


def run(
    scenario: Annotated[
        Path | None, typer.Argument(help="Scenario TOML file (default: the built-in scenario).")
    ] = None,
    distributed: Annotated[
        bool,
        typer.Option(
            "--distributed", help="One process per vehicle + the coordinator + the plant."
        ),
    ] = False,
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/distributed"),
    keys: Annotated[
        Path | None,
        typer.Option(
            "--keys", help="Fleet keys (formation-mpc keys init); default: new keys for this run."
        ),
    ] = None,
    insecure: Annotated[
        bool,
        typer.Option(
            "--insecure", help="No keys at all: unauthenticated messages on loopback (warned)."
        ),
    ] = False,
    json_output: Annotated[bool, typer.Option("--json", help="Print the metrics as JSON.")] = False,
    duration: Annotated[
        float | None, typer.Option("--duration", help="Seconds to run (default: the scenario's).")
    ] = None,
    port: Annotated[int, typer.Option("--port", help="Coordinator port (0: a free one).")] = 0,
    no_noise: NoNoiseOpt = False,
    wait: Annotated[
        float, typer.Option("--wait", help="Start-up bound: every vehicle's first state (s).")
    ] = 60.0,
    kill_after: Annotated[
        float, typer.Option("--kill-after", help="SIGKILL this long after SIGTERM (s).")
    ] = 5.0,
    cache_dir: CacheDirOpt = None,
    force: FolderForceOpt = False,
    mcap: McapOpt = None,
    overwrite_mcap: OverwriteMcapOpt = False,
) -> None:
    """Run a scenario as separate processes over Zenoh and write its metrics."""
    from formation_mpc.cli.runtime import _non_negative, _port, _positive
    from formation_mpc.formation.laws import compile_mode_laws
    from formation_mpc.runtime.config import vehicle_config
    from formation_mpc.runtime.launch import (
        COORDINATOR_NAME,
        Fleet,
        FleetPlan,
        StartError,
        collect,
        free_port,
        keep_logs,
    )
    from formation_mpc.runtime.lifetime import new_workdir
    from formation_mpc.scenario import default_scenario, load_scenario
    from formation_mpc.scheme.config import SchemeOptions
    from formation_mpc.scheme.coordinator import Scheme
    from formation_mpc.simulation.metrics import compute_metrics

    if not distributed:
        raise InputError(
            "--distributed", "required (the in-process run is 'formation-mpc simulate')"
        )
    _port("--port", port, lowest=0)
    _positive("--wait", wait)
    _non_negative("--kill-after", kill_after)
    if duration is not None:
        _positive("--duration", duration)
    if keys is not None and insecure:
        raise InputError("--insecure", "conflicts with --keys (choose one)")
    if keys is not None and not (keys / "ca.pem").is_file():
        raise InputError("--keys", f"{keys}: no ca.pem (create the keys: formation-mpc keys init)")
    sc = default_scenario() if scenario is None else load_scenario(scenario)
    if no_noise:
        sc = replace(sc, wheel_noise_std=0.0, measurement_noise_std=0.0)
    for vid in sc.tree.ids:  # what the runtime does not support: one line, before any process
        vehicle_config(sc, vid)
    _out.check_run_folder(out, "--out", force)
    overwrite_mcap = overwrite_mcap or force
    if mcap is not None:  # the rules of simulate --mcap, checked before any process starts
        from formation_mpc.cli.simulate import check_outputs

        if check_outputs(out, mcap, force, overwrite_mcap) is not None:
            raise InputError(
                "--mcap", f"{mcap} is inside the --out folder; run --distributed writes the log "
                f"beside the run: choose a path outside {out}",
            )  # fmt: skip
    t_run = float(sc.duration if duration is None else duration)
    laws = compile_mode_laws(sc.formation, sc.trajectory.alpha, cache_dir)  # fills the cache
    scheme = Scheme(sc, laws, SchemeOptions.from_scenario(sc))
    warnings: list[str] = []
    if insecure:
        warnings.append(INSECURE_WARNING)
        typer.echo(f"warning: {INSECURE_WARNING}", err=True)
    work = new_workdir()  # private; a dead launcher's ones are reclaimed first
    kept = False
    try:
        from formation_mpc.cli.runtime import write_bundles

        write_bundles(sc, laws, work / "bundles")  # the vehicles load these: no solver on them
        if keys is None and not insecure:  # secure by default: this run's own fleet keys
            from formation_mpc.runtime.keys import init_keys

            init_keys(work / "keys", sc.tree.ids)  # no CA key kept: nobody can add to them
            keys = work / "keys"
        plan = FleetPlan(
            vehicle_ids=tuple(sc.tree.ids),
            workdir=work,
            duration=t_run,
            port=port or free_port(),
            run=secrets.token_hex(8),
            scenario_file=None if scenario is None else scenario.resolve(),
            keys=None if keys is None else keys.resolve(),
            cache_dir=None if cache_dir is None else cache_dir.resolve(),
            bundles=work / "bundles",
            wait=wait,
            kill_after=kill_after,
            extra={n: ["--no-noise"] for n in (*sc.tree.ids, "plant")} if no_noise else {},
            plant=True,
        )
        wall0 = time.monotonic()

        def on_term(signum: int, frame: Any) -> None:  # SIGTERM of this command: clean up too
            raise SystemExit(128 + signum)

        signal.signal(signal.SIGTERM, on_term)
        try:
            with Fleet(plan) as fleet:
                fleet.start_all()
                rc = fleet.wait_coordinator(wait + t_run + 60.0)
                time.sleep(0.3)  # the vehicles' last ticks of the final period
                codes = fleet.stop()
            if rc is None:
                bound = wait + t_run + 60.0
                raise StartError(COORDINATOR_NAME, f"did not finish within {bound:g} s")
            if rc != 0:
                raise StartError(COORDINATOR_NAME, fleet.cause(COORDINATOR_NAME))
        except StartError as exc:  # the processes' logs stay for the user, the keys do not
            kept = keep_logs(work)
            raise InputError(exc.field, f"{exc.problem} (logs kept in {work})") from None
        result, comm = collect(fleet, sc, scheme, wall_time_s=time.monotonic() - wall0)
        metrics: dict[str, Any] = compute_metrics(result).to_dict()
        metrics.update(comm)
        metrics["exit_codes"] = codes
        metrics["secure"] = keys is not None
        metrics["keys"] = "none" if keys is None else ("run" if keys == work / "keys" else "given")
        metrics["warnings"] = warnings

        def write(folder: Path) -> None:
            from formation_mpc.cli.simulate import write_trajectories

            text = json.dumps(metrics, indent=2) + "\n"
            (folder / "metrics.json").write_text(text, encoding="utf-8")
            write_trajectories(result, folder / "trajectories.csv")
            shutil.copytree(work, folder / "processes", ignore=shutil.ignore_patterns("keys"))

        _out.publish_folder(out, write, "--out", force)
        if mcap is not None:
            _write_mcap(mcap, overwrite_mcap, result, work, sc.tree.ids, comm, json_output)
    finally:
        if not kept:
            shutil.rmtree(work, ignore_errors=True)
    if json_output:
        sys.stdout.write(json.dumps(metrics, indent=2) + "\n")
    else:
        typer.echo(
            f"{sc.name}: {len(sc.tree.ids)} vehicles, final slot error "
            f"{metrics['final_slot_error_max']:.3f} m, min separation "
            f"{metrics['min_separation']:.3f} m, {metrics['messages_sent']} messages sent, "
            f"{metrics['messages_lost']} lost; wrote {out}/"
        )


def _write_mcap(
    path: Path, overwrite: bool, result: Any, work: Path, ids: Any, comm: Any, quiet: bool
) -> None:
    """``--mcap``: the run's record plus the runtime's log events from the processes' reports
    in ``work`` (:mod:`formation_mpc.logs.runtime`), atomically by the rules of ``--out``."""
    from formation_mpc.logs.mcap import write_mcap
    from formation_mpc.logs.runtime import read_reports, runtime_logs

    coords, vehicles = read_reports(work, ids)
    entries = runtime_logs(coords, vehicles, result.duration, comm)
    sizes: list[Any] = []

    def produce(tmp: Path) -> None:
        sizes.append(write_mcap(result, tmp, extra_logs=entries, metadata={"distributed": "true"}))

    _out.write_file(path, "--mcap", overwrite, produce, _out.recorded, record=True)
    if not quiet:
        n = sum(sizes[0].messages.values())
        typer.echo(f"wrote {path} ({sizes[0].size_bytes:,} bytes, {n:,} messages)", err=True)

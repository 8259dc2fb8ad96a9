"""``formation-mpc plant``: the plant stand-in process of a distributed run (docs/runtime.md).

It integrates every vehicle's exact plant in real time with the scenario's disturbances and
publishes their measured poses; the vehicles (``formation-mpc vehicle ID --plant``) send it
their timed wheel schedules. It is the stand-in for real robots::

    formation-mpc plant --connect 7447 --duration 20 --state-file plant.json --report plant.json
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Annotated

import typer

from formation_mpc.cli._options import NoNoiseOpt
from formation_mpc.cli.runtime import (
    ConnectOpt,
    DurationOpt,
    InsecureOpt,
    JsonOpt,
    KeysOpt,
    ListenOpt,
    LossOpt,
    ReportOpt,
    RunOpt,
    ScenarioOpt,
    _emit,
    _port,
    _ports,
    _positive,
    _read_json,
    _run_id,
    _session_open,
    _stop_on_signal,
    _writable,
    _zenoh,
)

__all__ = ["plant"]


def plant(
    scenario: ScenarioOpt = None,
    port: Annotated[int, typer.Option("--port", help="Listen port (0: any free).")] = 0,
    connect: ConnectOpt = None,
    duration: DurationOpt = 15.0,
    tick: Annotated[float, typer.Option("--tick", help="Pose publication period (s).")] = 0.02,
    report: ReportOpt = None,
    json_output: JsonOpt = False,
    keys: KeysOpt = None,
    listen: ListenOpt = "127.0.0.1",
    loss: LossOpt = (0.0, 0.0),
    state_file: Annotated[
        Path | None,
        typer.Option("--state-file", help="Keep the true poses here (read back on a restart)."),
    ] = None,
    trace: Annotated[
        Path | None,
        typer.Option("--trace", help="Append one line 't x y theta ...' per tick here."),
    ] = None,
    no_noise: NoNoiseOpt = False,
    insecure: InsecureOpt = False,
    run: RunOpt = "fleet",
) -> None:
    """Run the plant stand-in: every vehicle's exact plant at wall-clock time (the robots)."""
    from formation_mpc.errors import InputError
    from formation_mpc.runtime.bus import ZenohBus
    from formation_mpc.runtime.plant_node import PlantNode, plant_config
    from formation_mpc.runtime.settings import RuntimeSettings
    from formation_mpc.scenario import default_scenario, load_scenario

    _port("--port", port, lowest=0)
    _ports("--connect", connect)
    _positive("--duration", duration)
    _positive("--tick", tick)
    _writable("--report", report)
    _writable("--state-file", state_file)
    _writable("--trace", trace)
    _run_id(run)
    saved = _read_json("--state-file", state_file)
    if saved is not None and not (isinstance(saved, dict) and isinstance(saved.get("poses"), dict)):
        raise InputError("--state-file", f"{state_file}: expected {{'poses': {{id: pose}}}}")
    sc = default_scenario() if scenario is None else load_scenario(scenario)
    config = plant_config(sc, no_noise)
    rs = RuntimeSettings(tick=tick, loss_in=loss[0], loss_out=loss[1])
    settings, ring = _zenoh("plant", listen, port, connect or ["7447"], keys, insecure)
    stop = _stop_on_signal()
    with ZenohBus(settings) as bus, contextlib.ExitStack() as files:
        _session_open(ring)
        initial = None if saved is None else saved["poses"]
        node = PlantNode(config, bus, settings=rs, keys=ring, initial=initial, run=run)
        fh = None if trace is None else files.enter_context(trace.open("a", encoding="utf-8"))
        rep = node.run(duration, stop, state_file=state_file, trace=fh)
    if report is None:
        rep.pop("times")
        rep.pop("poses")
    _emit(rep, report, json_output)

"""``formation-mpc keys init|rotate DIR``: fleet CA, certificates, HMAC keys (docs/security.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(help="Fleet keys and certificates.", no_args_is_help=True)

CaDirOpt = Annotated[
    Path | None,
    typer.Option(
        "--ca-dir",
        help="Directory for the CA's private key, apart from DIR (default: DIR.ca beside DIR).",
    ),
]


def _ca_dir(directory: Path, ca_dir: Path | None) -> Path:
    if ca_dir is not None:
        return ca_dir
    d = directory.absolute()  # "." has no name to put ".ca" after
    return d.with_name(d.name + ".ca")


@app.command("init")
def init(
    directory: Annotated[Path, typer.Argument(help="New (or empty) directory for the keys.")],
    scenario: Annotated[
        Path | None, typer.Option("--scenario", help="Scenario TOML whose vehicles get keys.")
    ] = None,
    fleet: Annotated[
        str, typer.Option("--fleet", help="Fleet name (certificate O).")
    ] = "formation",
    ca_dir: CaDirOpt = None,
    no_ca_key: Annotated[
        bool,
        typer.Option("--no-ca-key", help="Keep no CA key (nothing can be issued later)."),
    ] = False,
) -> None:
    """Create the CA, one TLS certificate and one HMAC key file per identity (mode 0600).

    The CA's private key goes to ``--ca-dir`` (default ``DIR.ca``), never into DIR.
    """
    from formation_mpc.runtime.keys import CA_KEY_FILE, init_keys
    from formation_mpc.scenario import default_scenario, load_scenario

    sc = default_scenario() if scenario is None else load_scenario(scenario)
    ca = None if no_ca_key else _ca_dir(directory, ca_dir)
    init_keys(directory, sc.tree.ids, fleet, ca_key_dir=ca)
    typer.echo(f"keys for coordinator, {', '.join(sc.tree.ids)}, plant in {directory}")
    typer.echo("no CA key kept" if ca is None else f"CA key in {ca / CA_KEY_FILE}: keep it offline")


@app.command("rotate")
def rotate(
    directory: Annotated[Path, typer.Argument(help="The fleet's keys directory.")],
    ca_dir: CaDirOpt = None,
    certificates: Annotated[
        bool,
        typer.Option("--certificates", help="Also new TLS keys and certificates (CA key needed)."),
    ] = False,
) -> None:
    """New HMAC keys for every pair (and with --certificates new certificates), swapped in whole.

    The old keys are moved to ``DIR.old-<UTC time>`` (delete them once the fleet runs on the
    new ones); redeploy every identity's directory.
    """
    from formation_mpc.runtime.keys import rotate_keys

    old = rotate_keys(directory, _ca_dir(directory, ca_dir) if certificates else None, certificates)
    what = "HMAC keys and certificates" if certificates else "HMAC keys"
    typer.echo(f"new {what} in {directory}; the old ones in {old} (delete after redeploying)")

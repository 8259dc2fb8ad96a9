"""The key expressions of a run (docs/runtime.md, "Zenoh set-up"): one fleet per run.

``formation/<run>/params`` (the coordinator's parameter messages),
``formation/<run>/vehicle/<id>/state`` (each vehicle's pose),
``formation/<run>/vehicle/<id>/schedule`` (its wheel schedule to the plant stand-in),
``formation/<run>/plant/<id>/pose`` (the plant's measured pose of vehicle ``<id>``) and liveliness
tokens ``formation/<run>/alive/<role>/<id>``. ``<run>`` is the run identity (``--run``; default
:data:`DEFAULT_RUN` for processes started by hand): processes of different runs never read each
other's messages. :func:`formation_mpc.runtime.gate.parse_key` reads a key back.
"""

from __future__ import annotations

import re

from formation_mpc.errors import InputError

__all__ = [
    "DEFAULT_RUN",
    "MAX_RUN",
    "PLANT",
    "ROOT",
    "alive_key",
    "alive_prefix",
    "check_run",
    "key_matches",
    "params_key",
    "pose_key",
    "schedule_key",
    "schedule_keys",
    "state_key",
    "state_keys",
]

DEFAULT_RUN = "fleet"  # the run of processes started by hand
PLANT = "plant"  # the plant stand-in's identity (runtime.plant_node)
ROOT = "formation"
MAX_RUN = 32
_CHUNK = re.compile(r"^[A-Za-z0-9_\-]+$")


def _chunk(value: str, field: str) -> str:
    if not isinstance(value, str) or not _CHUNK.fullmatch(value):
        raise InputError(field, f"must be letters, digits, '_' or '-', got {value!r}")
    return value


def check_run(run: str) -> str:
    """``run`` if it is a run id: 1..32 letters, digits, ``_`` or ``-`` (else ``InputError``)."""
    _chunk(run, "run")
    if len(run) > MAX_RUN:
        raise InputError("run", f"must be at most {MAX_RUN} characters, got {len(run)}")
    return run


def params_key(run: str) -> str:
    """``formation/<run>/params``: the coordinator's parameter messages."""
    return f"{ROOT}/{check_run(run)}/params"


def state_key(run: str, vehicle_id: str) -> str:
    """``formation/<run>/vehicle/<id>/state``."""
    return f"{ROOT}/{check_run(run)}/vehicle/{_chunk(vehicle_id, 'vehicle id')}/state"


def state_keys(run: str) -> str:
    """``formation/<run>/vehicle/*/state``: every vehicle's state of the run."""
    return f"{ROOT}/{check_run(run)}/vehicle/*/state"


def schedule_key(run: str, vehicle_id: str) -> str:
    """``formation/<run>/vehicle/<id>/schedule``: vehicle ``<id>``'s schedule to the plant."""
    return f"{ROOT}/{check_run(run)}/vehicle/{_chunk(vehicle_id, 'vehicle id')}/schedule"


def schedule_keys(run: str) -> str:
    """``formation/<run>/vehicle/*/schedule``: every vehicle's wheel schedule of the run."""
    return f"{ROOT}/{check_run(run)}/vehicle/*/schedule"


def pose_key(run: str, vehicle_id: str) -> str:
    """``formation/<run>/plant/<id>/pose``: the plant's measured pose of vehicle ``<id>``."""
    return f"{ROOT}/{check_run(run)}/plant/{_chunk(vehicle_id, 'vehicle id')}/pose"


def alive_prefix(run: str) -> str:
    """``formation/<run>/alive``: the liveliness tokens of the run live under it."""
    return f"{ROOT}/{check_run(run)}/alive"


def alive_key(run: str, role: str, ident: str) -> str:
    """``formation/<run>/alive/<role>/<id>``."""
    return f"{alive_prefix(run)}/{_chunk(role, 'role')}/{_chunk(ident, 'id')}"


def key_matches(expr: str, key: str) -> bool:
    """Zenoh-style key-expression match with ``*`` (one chunk) and ``**`` (any chunks)."""
    e, k = expr.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(e):
            return j == len(k)
        if e[i] == "**":
            return any(match(i + 1, jj) for jj in range(j, len(k) + 1))
        if j == len(k):
            return False
        return (e[i] == "*" or e[i] == k[j]) and match(i + 1, j + 1)

    return match(0, 0)

"""Shared fixtures of the two-layer tests: the 3-vehicle scenario and one law cache per session."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator

import pytest

# The command prefix of the real-time fleets in the tests: nice -10, as a control loop beside
# batch work on a shared machine should run (docs/runtime.md, "On a loaded machine"). At the
# same niceness as three busy loops (load 9) the distributed-vs-simulation gap at the arrival
# reached 0.055 m against its 0.05 m bound: the processes were starved, not wrong. GNU nice
# warns and runs the command unchanged where raising the priority is not permitted.
REALTIME = ("nice", "-n", "-10")


def realtime_prefix(names: Iterable[str]) -> dict[str, list[str]]:
    """``FleetPlan.prefix`` running every process in ``names`` under :data:`REALTIME`."""
    return {n: list(REALTIME) for n in names}


def make_small_scenario(**over: object) -> dict:
    """A 3-vehicle tree of depth 2 (reference -> a -> c, reference -> b), as a scenario dict.

    Keyword arguments override whole tables (dicts are merged into the table).
    """
    doc: dict = {
        "scenario": {"name": "three", "duration": 3.0, "seed": 4},
        "reference": {"initial": [-3.0, 0.6, 0.3], "goal": [0.0, 0.0, 0.0]},
        "vehicles": [
            {
                "id": "a",
                "parent": "reference",
                "offset": [0.0, 0.6],
                "initial": [-2.93, 1.25, 0.35],
            },
            {
                "id": "b",
                "parent": "reference",
                "offset": [0.0, -0.6],
                "initial": [-3.05, -0.1, 0.25],
            },
            {"id": "c", "parent": "a", "offset": [-0.8, 0.0], "initial": [-3.85, 1.17, 0.3]},
        ],
        "trajectory": {"delta": math.pi / 24},
        "formation": {"h": 0.1},
        "disturbances": {"wheel_noise_std": 0.0, "measurement_noise_std": 0.0},
    }
    for key, value in over.items():
        doc[key] = {**doc.get(key, {}), **value} if isinstance(value, dict) else value
    return doc


@pytest.fixture(scope="session", autouse=True)
def temporary_law_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Every test compiles into a session temporary cache, never the user's ``~/.cache``."""
    mp = pytest.MonkeyPatch()
    path = str(tmp_path_factory.mktemp("law-cache"))
    mp.setenv("FORMATION_MPC_CACHE", path)
    yield path
    mp.undo()


@pytest.fixture(scope="session")
def small_scenario() -> Callable[..., dict]:
    """The builder of the 3-vehicle scenario dict (:func:`make_small_scenario`)."""
    return make_small_scenario


@pytest.fixture(scope="session")
def law_cache(tmp_path_factory: pytest.TempPathFactory) -> str:
    """One fresh explicit-law cache for the whole session (laws compile once)."""
    return str(tmp_path_factory.mktemp("laws"))

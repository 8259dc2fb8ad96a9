"""The scenario file's layout as pydantic models, with the file's defaults and bounds.

One model per TOML table, strict (no silent conversion of strings to numbers), frozen, and
closed (unknown keys are errors). ``docs/scenarios.md`` documents every key. The models only
check each value on its own; the checks across tables, and the building of the
:mod:`formation_mpc.scheme.config` objects, are in :mod:`formation_mpc.scenario.load`.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from formation_mpc.scheme.config import Evaluation, Geometry
from formation_mpc.trajectory.settings import (
    MAX_BEAM_WIDTH,
    MAX_N_CONTROL,
    MAX_N_PREDICT,
    MAX_ROBUST_MAXITER,
    MAX_ROBUST_POPSIZE,
)

DEFAULT_SCENARIO_RESOURCE = "default.toml"  # the package file formation_mpc/data/default.toml
# Formation-layer defaults filled into [formation] before FormationSettings.from_dict (DESIGN.md,
# "Reference setup"); input_max and the nominal-speed template depend on the trajectory share α.
FORMATION_DEFAULTS: dict[str, Any] = {
    "h": 0.1,
    "horizon": 10,
    "Q": [1.0, 1.0, 1.0],
    "R": [1.0, 1.0],
    "error_max": [0.5, 0.5, math.pi / 6],
    "constraints": "soft",  # exact-penalty soft state constraints (issue 8); "hard" as printed
}
# Bounds of the time settings (docs/scenarios.md): periods a vehicle can sample, a run of at most
# an hour and at most MAX_STEPS periods of the faster layer (memory and wall time stay bounded).
DELTA_RANGE = (1e-3, 1.0)  # s, trajectory.delta
H_RANGE = (1e-3, 10.0)  # s, formation.h
MAX_DURATION = 3600.0  # s, scenario.duration
MAX_STEPS = 50_000  # scenario.duration / min(trajectory.delta, formation.h)
# Resource limits of a file (docs/scenarios.md, "Limits"), each checked before the value is used
# to allocate anything: a breach is one InputError naming the key and the limit.
MAX_FILE_BYTES = 1 << 20  # bytes of a scenario file (read at most this much + 1)
MAX_DEPTH = 8  # nesting of tables and arrays (the deepest valid key, forbidden[].D[i], is 6)
MAX_VEHICLES = 1000  # [[vehicles]] entries
MAX_OBSTACLES = 1000  # [[obstacles]] entries
MAX_VEHICLE_STEPS = 10_000_000  # vehicles × periods of the run (the recorded arrays)
MAX_NAME = 256  # characters of scenario.name
MAX_COORD = 1e6  # m: |x|, |y| of poses, offsets, obstacle centres and radii, box corners

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(allow_inf_nan=False, gt=0.0)]
NonNegative = Annotated[float, Field(allow_inf_nan=False, ge=0.0)]
Share = Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=1.0)]
Coord = Annotated[float, Field(allow_inf_nan=False, ge=-MAX_COORD, le=MAX_COORD)]
Length = Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=MAX_COORD)]
Distance = Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=MAX_COORD)]
Pose = Annotated[list[Coord], Field(min_length=3, max_length=3)]
Offset = Annotated[list[Coord], Field(min_length=2, max_length=2)]
Box = Annotated[list[Coord], Field(min_length=4, max_length=4)]
Ident = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-]+$")]


class Table(BaseModel):
    """A TOML table: strict types, no unknown keys, immutable."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class ScenarioTable(Table):
    """``[scenario]``: name, duration, seed, geometry and evaluation."""

    name: Annotated[str, Field(min_length=1, max_length=MAX_NAME)] | None = None
    duration: Positive = 15.0
    seed: Annotated[int, Field(ge=0, lt=2**63)] = 0
    geometry: Geometry = "world"
    evaluation: Evaluation = "reference"
    hold_heading_during_turns: bool = True
    slew_rate: Positive | None = None


class ReferenceTable(Table):
    """``[reference]``: the root of the tree, its start and goal."""

    id: Ident = "reference"
    initial: Pose
    goal: Pose = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    virtual: bool = True


class VehicleTable(Table):
    """One ``[[vehicles]]`` entry: a node of the tree and its offset from its parent."""

    id: Ident
    parent: Ident
    offset: Offset
    initial: Pose | None = None


class ObstacleTable(Table):
    """One ``[[obstacles]]`` entry: a disc in the world frame."""

    x: Coord
    y: Coord
    radius: Length


class TrajectoryTable(Table):
    """``[trajectory]``: the trajectory layer's settings (§5.1)."""

    delta: Positive = math.pi / 24
    n_control: Annotated[int, Field(ge=1, le=MAX_N_CONTROL)] = 6
    n_predict: Annotated[int, Field(ge=1, le=MAX_N_PREDICT)] = 16
    alpha: Share = 0.7
    target_radius: Length = 0.1
    clearance: Distance = 0.0
    box: Box | None = None
    mode: Literal["nominal", "robust"] = "nominal"
    robust_objective: Literal["max", "mean"] = "max"
    reverse_terminal: bool = True
    # None: TrajectorySettings' own default (documented in docs/scenarios.md).
    beam_width: Annotated[int, Field(ge=1, le=MAX_BEAM_WIDTH)] | None = None
    max_exhaustive: Annotated[int, Field(ge=1, le=7)] | None = None
    robust_maxiter: Annotated[int, Field(ge=1, le=MAX_ROBUST_MAXITER)] | None = None
    robust_popsize: Annotated[int, Field(ge=1, le=MAX_ROBUST_POPSIZE)] | None = None
    robust_bound: Length | None = None
    robust_seed: Annotated[int, Field(ge=0, lt=2**32)] | None = None


# The [trajectory] keys whose None means "TrajectorySettings' default".
TRAJECTORY_OPTIONAL = (
    "beam_width",
    "max_exhaustive",
    "robust_maxiter",
    "robust_popsize",
    "robust_bound",
    "robust_seed",
)


class DisturbancesTable(Table):
    """``[disturbances]``: wheel and measurement noise."""

    wheel_noise_std: Distance = 0.0
    measurement_noise_std: Distance = 0.0


class SafetyTable(Table):
    """``[safety]``: footprints, separation and the docking tolerance."""

    vehicle_radius: Length = 0.15
    safety_distance: Distance = 0.4
    slot_tolerance: Length = 0.1


class DockingTable(Table):
    """``[docking]``: the final docking step."""

    enabled: bool = True
    radius: Length | None = None
    alpha: Share | None = None
    carry_subtree: bool = True
    bounded: bool = False
    box_margin: Distance = 0.05


class MetricsTable(Table):
    """``[metrics]``: the windows of the metrics."""

    # None: 2 s and 0.5 s (not checked against the duration, so short runs keep the defaults)
    transient_s: NonNegative | None = None
    hold_s: NonNegative | None = None


class ScenarioFile(Table):
    """A whole scenario file; ``[formation]`` is checked by FormationSettings, not here."""

    scenario: ScenarioTable = Field(default_factory=ScenarioTable)
    reference: ReferenceTable
    vehicles: Annotated[list[VehicleTable], Field(min_length=1, max_length=MAX_VEHICLES)]
    obstacles: Annotated[list[ObstacleTable], Field(max_length=MAX_OBSTACLES)] = Field(
        default_factory=list
    )
    trajectory: TrajectoryTable = Field(default_factory=TrajectoryTable)
    formation: dict[str, Any] = Field(default_factory=dict)
    disturbances: DisturbancesTable = Field(default_factory=DisturbancesTable)
    safety: SafetyTable = Field(default_factory=SafetyTable)
    docking: DockingTable = Field(default_factory=DockingTable)
    metrics: MetricsTable = Field(default_factory=MetricsTable)

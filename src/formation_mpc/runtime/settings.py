"""Timing of the runtime processes and what a vehicle process is told of the scheme (light)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from formation_mpc.errors import InputError
from formation_mpc.onboard.controller import ControllerConfig
from formation_mpc.onboard.filter import FilterSettings

FloatArray = NDArray[np.float64]


def new_epoch() -> int:
    """A coordinator epoch: wall-clock milliseconds since the Unix epoch (a restart is newer)."""
    return time.time_ns() // 1_000_000


@dataclass(frozen=True)
class RuntimeSettings:
    """Timing of the processes.

    ``tick``: the vehicle's loop period (plant step, inbox, state publication);
    ``state_timeout``: a parent's (or, for the coordinator, a vehicle's) state older than this is
    ignored; ``filter``: the parameter filter's age limit and hold time; ``loss_in`` /
    ``loss_out``: application-level loss injection (probability of dropping a received / a sent
    message; the kernel here has no netem), drawn from ``loss_seed``; ``parent_wait``: at a
    formation instant a vehicle waits at most this long for its parent's state of that instant;
    ``sample_wait``: at a sampling instant the coordinator waits at most this long for the
    vehicles' states of that instant; ``lost_after``: a vehicle the coordinator has heard from
    whose states stopped this long is lost, and the fleet holds (stands) until it is back.
    With the plant stand-in (``runtime.plant_node``): ``plant_wait``: at each tick a vehicle
    waits at most this long for the plant's pose of that tick; ``pose_timeout``: a vehicle whose
    last pose is older stands in safe mode and publishes no state; ``schedule_horizon``: each
    wheel schedule ends in a stop this long after it was sent (the motor watchdog).
    """

    tick: float = 0.02
    state_timeout: float = 0.5
    filter: FilterSettings = field(default_factory=FilterSettings)
    loss_in: float = 0.0
    loss_out: float = 0.0
    loss_seed: int | None = None
    parent_wait: float = 0.005
    sample_wait: float = 0.01
    lost_after: float = 0.25
    plant_wait: float = 0.01
    pose_timeout: float = 0.3
    schedule_horizon: float = 0.2

    def __post_init__(self) -> None:
        sh = self.schedule_horizon
        if not (isinstance(sh, int | float) and 0 < sh <= 1):
            raise InputError("schedule_horizon", f"must be in (0, 1] s, got {sh!r}")
        for name in ("tick", "state_timeout", "lost_after", "pose_timeout"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise InputError(name, f"must be a positive finite number, got {v!r}")
        for name in ("parent_wait", "sample_wait", "plant_wait"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v < 1.0):
                raise InputError(name, f"must be in [0, 1) s, got {v!r}")
        for name in ("loss_in", "loss_out"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v < 1.0):
                raise InputError(name, f"must be a probability in [0, 1), got {v!r}")


@dataclass(frozen=True, eq=False)
class VehicleConfig:
    """Everything one vehicle process needs of the scheme (plain data, no solver).

    ``edge``: the desired world offset from the parent (world geometry); ``parent``: the
    parent's column (−1: the reference); ``goal``: the reference's goal pose; ``goal_slot``: this
    vehicle's; ``h``: the formation period; the disturbances are drawn by the vehicle itself.
    """

    vehicle_id: str
    index: int
    parent: int
    parent_id: str | None
    controller: ControllerConfig
    h: float
    goal: FloatArray
    goal_slot: FloatArray
    edge: FloatArray
    initial_pose: FloatArray
    seed: int = 0
    wheel_noise_std: float = 0.0
    measurement_noise_std: float = 0.0
    children: tuple[str, ...] = ()  # the children's ids (they read this vehicle's state)
    slot_tolerance: float = math.inf  # farther from its goal slot it never reports PARKED
    evaluation: str = "reference"  # k^A at the reference's state, or "own": at its own
    fleet_size: int | None = None  # vehicles in the fleet (a parameter's target is below it)

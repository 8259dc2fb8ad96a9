"""The scheme's whole configuration as frozen dataclasses (no file format here).

:class:`Scenario` describes one run: the formation tree, the reference's start and goal, both
layers' settings, disturbances and metrics windows. :class:`SchemeOptions` are the scheme's
choices (geometry, evaluation, docking). The file layer (:mod:`formation_mpc.scenario`) builds
them from TOML; scripts may build them directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc.errors import InputError
from formation_mpc.formation.settings import FormationSettings
from formation_mpc.formation.tree import FormationTree
from formation_mpc.scheme.geometry import slot_poses, zone_offsets
from formation_mpc.trajectory.settings import TrajectorySettings

FloatArray = NDArray[np.float64]

Geometry = Literal["world", "body"]
Evaluation = Literal["reference", "own"]
Fallback = Literal["nearest", "online"]


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario; arrays are read-only, vehicles are columns in ``tree.ids`` order.

    ``trajectory.obstacles`` are in the world frame with their own radii (not inflated) and
    ``trajectory.clearance`` is the file's margin beyond contact: the coordinator inflates the
    obstacles by ``vehicle_radius`` and passes the slot offsets as the planner's footprint, so
    every vehicle's disc keeps ``clearance`` from every obstacle.
    ``formation.nominal_speed`` is a template: the simulation builds one law per reference mode
    (speeds ``±2α`` and 0, DESIGN.md) from these settings with ``nominal_speed`` replaced.
    """

    name: str
    tree: FormationTree
    initial_poses: FloatArray  # (3, M) world poses (x, y, θ) of the vehicles
    reference_initial: FloatArray  # (3,) world pose of the reference vehicle at t = 0
    reference_goal: FloatArray  # (3,) world pose the reference vehicle must reach
    reference_virtual: bool
    trajectory: TrajectorySettings
    formation: FormationSettings
    geometry: Geometry  # "world": offsets fixed in the world; "body": in the reference's frame
    evaluation: Evaluation  # state fed into k^{A_i}: the reference's ("reference") or own slot's
    duration: float  # simulated time [s]
    seed: int
    wheel_noise_std: float  # additive wheel-input noise (wheel units, |u| ≤ 1 scale)
    measurement_noise_std: float  # additive noise on measured x, y [m] and θ [rad]
    vehicle_radius: float  # footprint radius of every vehicle [m]
    safety_distance: float  # smallest allowed centre-to-centre distance of two vehicles [m]
    slot_tolerance: float  # docking threshold: distance from the slot [m]
    hold_heading_during_turns: bool = True  # body geometry: hold ψ while the reference turns
    slew_rate: float | None = None  # body geometry: ψ slew rate [rad/s]; None → derived
    docking: bool = True  # the final docking step
    dock_radius: float | None = None  # docking ball [m, rad]; None → min(ρ, 0.4·slot_tolerance)
    dock_alpha: float | None = None  # docking follower's wheel share; None → trajectory.alpha / 2
    dock_carry_subtree: bool = True  # a docking follower's subtree moves rigidly with it
    dock_box_margin: float | None = None  # bounded docking box margin [m]; None: unbounded
    transient_s: float = 2.0  # metrics: the initial transient excluded from *_after_transient
    hold_s: float = 0.5  # metrics: how long every slot must be held for ``converged``

    def __post_init__(self) -> None:
        f = self.formation
        if not f.forbidden:
            return
        # each slot's offset in the goal frame: a vehicle parked in its slot has z = (c, 0)
        offsets = zone_offsets(
            np.asarray(self.tree.slot_offsets(), dtype=float),
            self.geometry,
            float(self.reference_goal[2]),
        )
        _check_goal_slots_outside_zones(f, self.tree, np.array(offsets).T)
        if f.zones == "error" and not f.zone_offsets:
            # zones in the error coordinates: one law per slot offset (formation.settings)
            object.__setattr__(self, "formation", replace(f, zone_offsets=offsets))

    @property
    def n_vehicles(self) -> int:
        """``M``, the number of vehicles (the reference excluded)."""
        return self.tree.n_vehicles

    def slot_poses(self, reference_pose: ArrayLike) -> FloatArray:
        """World poses ``(3, M)`` of the vehicles' slots for a reference pose ``(3,)``.

        Position: reference position plus the summed offsets along the tree path (§4.3), rotated
        by the reference heading in the body geometry; heading: the reference's.
        """
        return slot_poses(self.tree, reference_pose, self.geometry)

    def goal_slots(self) -> FloatArray:
        """World poses ``(3, M)`` of the goal slots (the slots at ``reference_goal``)."""
        return self.slot_poses(self.reference_goal)


@dataclass(frozen=True)
class SchemeOptions:
    """Choices of the scheme (defaults: the scenario's geometry and evaluation)."""

    geometry: Geometry = "world"
    evaluation: Evaluation = "reference"
    hold_heading_during_turns: bool = True
    slew_rate: float | None = None  # rad/s for the body geometry; None → default_slew_rate
    docking: bool = True
    fallback: Fallback = "nearest"
    dock_obstacle_range: float = 2.5  # m beyond the slot distance; farther vehicles are ignored
    dock_radius: float | None = None  # docking target ball; None → min(ρ, 0.4·slot_tolerance)
    dock_alpha: float | None = None  # wheel share of a docking follower; None → α / 2
    carry_subtree: bool = True  # a docking follower's subtree applies its corners (moves rigidly)
    dock_box_margin: float | None = None  # m: docking stays in its start-goal box grown by this

    @classmethod
    def from_scenario(cls, scenario: Scenario, **overrides: Any) -> SchemeOptions:
        """The options a scenario file sets (``[scenario]``, ``[docking]``), then ``overrides``.

        An override of ``None`` keeps the scenario's value (use :func:`dataclasses.replace` to
        switch an optional setting such as ``dock_box_margin`` off).
        """
        values: dict[str, Any] = {
            "geometry": scenario.geometry,
            "evaluation": scenario.evaluation,
            "hold_heading_during_turns": scenario.hold_heading_during_turns,
            "slew_rate": scenario.slew_rate,
            "docking": scenario.docking,
            "dock_radius": scenario.dock_radius,
            "dock_alpha": scenario.dock_alpha,
            "carry_subtree": scenario.dock_carry_subtree,
            "dock_box_margin": scenario.dock_box_margin,
        }
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)

    def __post_init__(self) -> None:
        if self.geometry not in ("world", "body"):
            raise InputError("geometry", f"expected 'world' or 'body', got {self.geometry!r}")
        if self.evaluation not in ("reference", "own"):
            raise InputError(
                "evaluation", f"expected 'reference' or 'own', got {self.evaluation!r}"
            )
        if self.fallback not in ("nearest", "online"):
            raise InputError("fallback", f"expected 'nearest' or 'online', got {self.fallback!r}")
        if self.dock_box_margin is not None and not (
            math.isfinite(self.dock_box_margin) and self.dock_box_margin >= 0
        ):
            raise InputError(
                "dock_box_margin", f"must be finite and ≥ 0, got {self.dock_box_margin!r}"
            )
        if self.slew_rate is not None and not (
            math.isfinite(self.slew_rate) and self.slew_rate > 0
        ):
            raise InputError("slew_rate", f"must be finite and > 0, got {self.slew_rate!r}")


def _check_goal_slots_outside_zones(
    formation: FormationSettings, tree: FormationTree, c: FloatArray
) -> None:
    """No goal slot inside a forbidden zone: at rest a vehicle has ``z = (c, 0)``, ``c`` its slot
    in the goal frame ``(3, M)``, where ``D z ≤ d`` (38) must hold, or it could never end in its
    slot."""
    for j, zone in enumerate(formation.forbidden):
        dz = zone.D @ c  # (rows, M)
        r, k = np.unravel_index(int(np.argmax(dz - zone.d[:, None])), dz.shape)
        if dz[r, k] > zone.d[r]:
            raise InputError(
                f"formation.forbidden[{j}]",
                f"row {r} puts the goal slot of {tree.ids[k]!r} inside the zone: D z = "
                f"{dz[r, k]:.4g} > d = {zone.d[r]:.4g} at z = ({c[0, k]:.4g}, {c[1, k]:.4g}, 0)",
            )

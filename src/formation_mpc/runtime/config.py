"""What a runtime process is built from: a scenario's configuration, checked for the runtime."""

from __future__ import annotations

import numpy as np

from formation_mpc.errors import InputError
from formation_mpc.onboard.controller import ControllerConfig
from formation_mpc.runtime.settings import VehicleConfig
from formation_mpc.scheme.config import Scenario, SchemeOptions


def _check_supported(scenario: Scenario, options: SchemeOptions) -> None:
    """Reject what the processes do not implement (the simulation does), naming the key.

    Implemented as in the simulation: the trajectory MPC (nominal or robust), the obstacles,
    forbidden zones, both disturbances (each vehicle draws its own noise), the docking step
    with every ``[docking]`` setting (carried subtrees, ``alpha``, ``radius``, the box), both
    evaluations of ``k^A`` (``"reference"``, ``"own"``). ``hold_heading_during_turns`` and
    ``slew_rate`` only act in the body geometry (docs/runtime.md: why not the body geometry
    and a real reference).
    """
    if not scenario.reference_virtual:
        raise InputError("reference.virtual", "the runtime supports a virtual reference only")
    if options.geometry != "world":
        raise InputError("scenario.geometry", "the runtime supports the 'world' geometry only")
    if options.fallback != "nearest":
        raise InputError(
            "fallback", "the runtime supports 'nearest' only (no online QP on a vehicle)"
        )
    if scenario.formation.forbidden and scenario.formation.zones == "error":
        raise InputError(
            "formation.zones",
            "the runtime supports 'joint' only (one law per slot is simulation-only so far)",
        )


def vehicle_config(
    scenario: Scenario, vehicle_id: str, options: SchemeOptions | None = None
) -> VehicleConfig:
    """The :class:`VehicleConfig` of ``vehicle_id`` in ``scenario`` (checked: see below)."""
    from formation_mpc.scheme.docking import default_dock_alpha, default_dock_radius
    from formation_mpc.scheme.geometry import frame_offsets

    opts = options or SchemeOptions.from_scenario(scenario)
    _check_supported(scenario, opts)
    tree = scenario.tree
    k = tree.index(vehicle_id)
    parent = int(tree.parent_index[k])
    ts = scenario.trajectory
    radius = float(ts.target_radius)
    dock_radius = (
        opts.dock_radius if opts.dock_radius is not None
        else default_dock_radius(radius, scenario.slot_tolerance)
    )  # fmt: skip
    dock_alpha = opts.dock_alpha if opts.dock_alpha is not None else default_dock_alpha(ts.alpha)
    edges = frame_offsets(np.asarray(tree.offsets, dtype=float), opts.geometry, 0.0)
    return VehicleConfig(
        vehicle_id=vehicle_id,
        index=k,
        parent=parent,
        parent_id=tree.ids[parent] if parent >= 0 else None,
        controller=ControllerConfig(
            float(ts.alpha), float(ts.delta), radius, float(dock_alpha), float(dock_radius)
        ),
        h=float(scenario.formation.h),
        goal=np.asarray(scenario.reference_goal, dtype=float).copy(),
        goal_slot=np.asarray(scenario.goal_slots()[:, k], dtype=float).copy(),
        edge=edges[:, [k]].copy(),
        initial_pose=np.asarray(scenario.initial_poses[:, k], dtype=float).copy(),
        seed=int(scenario.seed),
        wheel_noise_std=float(scenario.wheel_noise_std),
        measurement_noise_std=float(scenario.measurement_noise_std),
        children=tuple(tree.ids[j] for j in range(len(tree.ids)) if tree.parent_index[j] == k),
        slot_tolerance=float(scenario.slot_tolerance),
        evaluation=opts.evaluation,
        fleet_size=len(tree.ids),
    )

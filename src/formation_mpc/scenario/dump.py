"""Writing a resolved scenario (e.g. next to a simulation's results) in the file layout.

``parse_scenario(scenario_to_dict(s), s.name)`` gives back an equal scenario, and so does
loading the text of :func:`scenario_to_toml`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from formation_mpc.scenario.schema import TRAJECTORY_OPTIONAL
from formation_mpc.scheme.config import Scenario

_TRAJECTORY_KEYS = (
    "delta",
    "n_control",
    "n_predict",
    "alpha",
    "target_radius",
    "mode",
    "robust_objective",
    "reverse_terminal",
    "clearance",
    *TRAJECTORY_OPTIONAL,
)


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """The scenario as a TOML-ready dict in the file layout, every key resolved.

    ``parse_scenario(scenario_to_dict(s), s.name)`` gives back an equal scenario.
    """
    tree, traj = scenario.tree, scenario.trajectory
    vehicles = [
        {
            "id": vid,
            "parent": parent,
            "offset": [float(v) for v in tree.offsets[:, k]],
            "initial": [float(v) for v in scenario.initial_poses[:, k]],
        }
        for k, (vid, parent) in enumerate(zip(tree.ids, tree.parents, strict=True))
    ]
    trajectory: dict[str, Any] = {key: getattr(traj, key) for key in _TRAJECTORY_KEYS}
    if traj.box is not None:
        trajectory["box"] = [float(v) for v in traj.box]
    return {
        "scenario": {
            "name": scenario.name,
            "duration": scenario.duration,
            "seed": scenario.seed,
            "geometry": scenario.geometry,
            "evaluation": scenario.evaluation,
            "hold_heading_during_turns": scenario.hold_heading_during_turns,
            "slew_rate": scenario.slew_rate,
        },
        "reference": {
            "id": tree.root,
            "initial": [float(v) for v in scenario.reference_initial],
            "goal": [float(v) for v in scenario.reference_goal],
            "virtual": scenario.reference_virtual,
        },
        "vehicles": vehicles,
        "obstacles": [
            {"x": float(o.x), "y": float(o.y), "radius": float(o.radius)} for o in traj.obstacles
        ],
        "trajectory": trajectory,
        "formation": scenario.formation.to_dict(),
        "disturbances": {
            "wheel_noise_std": scenario.wheel_noise_std,
            "measurement_noise_std": scenario.measurement_noise_std,
        },
        "safety": {
            "vehicle_radius": scenario.vehicle_radius,
            "safety_distance": scenario.safety_distance,
            "slot_tolerance": scenario.slot_tolerance,
        },
        "docking": {
            "enabled": scenario.docking,
            "radius": scenario.dock_radius,
            "alpha": scenario.dock_alpha,
            "carry_subtree": scenario.dock_carry_subtree,
            "bounded": scenario.dock_box_margin is not None,
            "box_margin": 0.05 if scenario.dock_box_margin is None else scenario.dock_box_margin,
        },
        "metrics": {"transient_s": scenario.transient_s, "hold_s": scenario.hold_s},
    }


def _toml_value(value: object) -> str:
    """One TOML value (inline tables and arrays included); non-finite numbers are refused."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        if not math.isfinite(value):
            raise ValueError(f"cannot write the non-finite number {value!r} to a scenario file")
        return repr(float(value))
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, Sequence | np.ndarray):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to a scenario file")


def scenario_to_toml(scenario: Scenario) -> str:
    """The resolved scenario as the text of a scenario file (see :func:`scenario_to_dict`)."""
    lines = [f"# Scenario {scenario.name!r}, every key resolved (formation-mpc).", ""]
    for table, content in scenario_to_dict(scenario).items():
        if isinstance(content, list):
            for item in content:
                lines.append(f"[[{table}]]")
                lines.extend(f"{k} = {_toml_value(v)}" for k, v in item.items() if v is not None)
                lines.append("")
        else:
            lines.append(f"[{table}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in content.items() if v is not None)
            lines.append("")
    return "\n".join(lines)

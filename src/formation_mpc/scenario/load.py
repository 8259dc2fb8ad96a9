"""Scenario files -> validated :class:`~formation_mpc.scheme.config.Scenario`.

:func:`load_scenario` reads a TOML file, :func:`default_scenario` the package's
``data/default.toml``, :func:`parse_scenario` an already parsed document. The tables are checked
by the models of :mod:`formation_mpc.scenario.schema`, then across tables here (time bounds,
horizons, the formation layer's wheel share, separation of the starts and goal slots, obstacles
clear of them). The first problem is raised as an :class:`~formation_mpc.errors.InputError`
with the dotted, indexed key path (:func:`key_path`) and one line.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import ValidationError

from formation_mpc.errors import InputError
from formation_mpc.files import read_limited
from formation_mpc.formation.settings import FormationSettings
from formation_mpc.formation.tree import FormationTree
from formation_mpc.scenario.schema import (
    DEFAULT_SCENARIO_RESOURCE,
    DELTA_RANGE,
    FORMATION_DEFAULTS,
    H_RANGE,
    MAX_DEPTH,
    MAX_DURATION,
    MAX_FILE_BYTES,
    MAX_OBSTACLES,
    MAX_STEPS,
    MAX_VEHICLE_STEPS,
    MAX_VEHICLES,
    TRAJECTORY_OPTIONAL,
    ObstacleTable,
    ReferenceTable,
    SafetyTable,
    ScenarioFile,
    TrajectoryTable,
)
from formation_mpc.scheme.config import Scenario
from formation_mpc.scheme.geometry import slot_poses
from formation_mpc.trajectory.settings import CircleObstacle, TrajectorySettings
from formation_mpc.vehicle import WHEEL_LIMIT, wrap_angle

FloatArray = NDArray[np.float64]

_SHARE_TOL = 1e-9

# --------------------------------------------------------------------------------------------
# Errors.


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def key_path(loc: Sequence[int | str]) -> str:
    """``("vehicles", 2, "parent")`` -> ``"vehicles[2].parent"``; a key that is not a TOML bare
    key is quoted with its control characters escaped (``vehicles[0]."a\\nb"``): one line."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            name = str(part) if _BARE_KEY.fullmatch(str(part)) else json.dumps(str(part))
            out += f".{name}" if out else name
    return out or "scenario file"


def _short(value: object, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _first_error(error: ValidationError) -> InputError:
    """The first pydantic error as an :class:`InputError` with the key path and one line."""
    first = error.errors(include_url=False)[0]
    kind, msg = first["type"], first["msg"]
    if kind == "extra_forbidden":
        problem = "unknown key"
    elif kind == "missing":
        problem = "missing required key"
    elif kind in ("model_type", "dict_type"):
        problem = f"expected a table, got {_short(first.get('input'))}"
    elif kind == "list_type":
        problem = f"expected an array, got {_short(first.get('input'))}"
    elif kind in ("too_short", "too_long"):
        problem = "l" + msg.replace(" after validation", "")[1:]
    elif kind == "string_pattern_mismatch":
        problem = f"ids use only letters, digits, '_' and '-', got {_short(first.get('input'))}"
    else:
        problem = f"{msg[0].lower()}{msg[1:]}, got {_short(first.get('input'))}"
    return InputError(key_path(first["loc"]), problem.replace("\n", "\\n"))


def _toml_error(source: str, error: tomllib.TOMLDecodeError) -> InputError:
    """A TOML syntax error as ``<file>: TOML syntax error at line L, column C: <message>``."""
    text = str(error)
    match = re.search(r"^(.*) \(at line (\d+), column (\d+)\)$", text)
    if match:
        problem = f"TOML syntax error at line {match[2]}, column {match[3]}: {match[1]}"
    else:
        problem = f"TOML syntax error: {text}"
    return InputError(source, problem)


# --------------------------------------------------------------------------------------------
# Reading.


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; the name defaults to the file's stem."""
    p = Path(path)
    raw = read_limited(p, MAX_FILE_BYTES, "scenario file")  # /dev/zero is refused too
    return parse_scenario(_parse_toml(raw, str(p)), name=p.stem)


def default_scenario() -> Scenario:
    """The built-in default scenario (package data ``formation_mpc/data/default.toml``)."""
    resource = resources.files("formation_mpc").joinpath("data", DEFAULT_SCENARIO_RESOURCE)
    raw = resource.read_bytes()
    return parse_scenario(_parse_toml(raw, f"<built-in {DEFAULT_SCENARIO_RESOURCE}>"), "default")


def _parse_toml(raw: bytes, source: str) -> dict[str, Any]:
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(source, f"not UTF-8 text (byte {exc.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _toml_error(source, exc) from None
    except RecursionError:  # tomllib recurses per nested array or inline table
        raise InputError(source, f"nested deeper than the limit of {MAX_DEPTH} levels") from None


def check_depth(data: object, source: str = "scenario file", limit: int = MAX_DEPTH) -> None:
    """Refuse a document whose tables and arrays nest deeper than ``limit`` (iteratively)."""
    stack: list[tuple[object, int, str]] = [(data, 1, "")]
    while stack:
        value, depth, where = stack.pop()
        children: list[tuple[object, str]]
        if isinstance(value, Mapping):
            children = [(v, f"{where}.{k}" if where else str(k)) for k, v in value.items()]
        elif isinstance(value, list | tuple):
            children = [(v, f"{where}[{i}]") for i, v in enumerate(value)]
        else:
            continue
        if depth > limit:
            raise InputError(where or source, f"nested deeper than the limit of {limit} levels")
        stack.extend((v, depth + 1, w) for v, w in children)


def _check_counts(data: Mapping[str, Any]) -> None:
    """The number of vehicles and obstacles, before any entry is validated or allocated."""
    for key, limit in (("vehicles", MAX_VEHICLES), ("obstacles", MAX_OBSTACLES)):
        value = data.get(key)
        if isinstance(value, list) and len(value) > limit:
            raise InputError(key, f"{len(value):,} entries, more than the limit of {limit:,}")


# --------------------------------------------------------------------------------------------
# Building the Scenario.


def parse_scenario(data: Mapping[str, Any], name: str) -> Scenario:
    """Validate a scenario dict (a parsed TOML document); ``[scenario].name`` overrides ``name``."""
    if not isinstance(data, Mapping):
        raise InputError("scenario file", f"expected a table of tables, got {_short(data)}")
    check_depth(data)
    _check_counts(data)
    try:
        doc = ScenarioFile.model_validate(dict(data))
    except ValidationError as exc:
        raise _first_error(exc) from None
    s, ref, traj, safety = doc.scenario, doc.reference, doc.trajectory, doc.safety
    dock, met = doc.docking, doc.metrics
    _check_tables(doc)
    formation = _formation_settings(doc.formation, traj.alpha)
    _check_periods(s.duration, traj.delta, formation.h, len(doc.vehicles))

    tree = FormationTree.from_edges(
        ref.id, [(v.id, v.parent, tuple(v.offset)) for v in doc.vehicles], field="vehicles"
    )
    poses = _Poses.build(doc, tree)
    trajectory = _trajectory_settings(
        traj, tuple(CircleObstacle(o.x, o.y, o.radius) for o in doc.obstacles)
    )
    _check_separation(tree, poses, ref, safety)
    _check_obstacles(
        doc.obstacles, tree, poses, ref.id, safety.vehicle_radius + trajectory.clearance
    )
    return Scenario(
        name=s.name if s.name is not None else name,
        tree=tree,
        initial_poses=_readonly(poses.initial),
        reference_initial=_readonly(poses.reference_initial),
        reference_goal=_readonly(poses.reference_goal),
        reference_virtual=ref.virtual,
        trajectory=trajectory,
        formation=formation,
        geometry=s.geometry,
        evaluation=s.evaluation,
        duration=s.duration,
        seed=s.seed,
        wheel_noise_std=doc.disturbances.wheel_noise_std,
        measurement_noise_std=doc.disturbances.measurement_noise_std,
        vehicle_radius=safety.vehicle_radius,
        safety_distance=safety.safety_distance,
        slot_tolerance=safety.slot_tolerance,
        hold_heading_during_turns=s.hold_heading_during_turns,
        slew_rate=s.slew_rate,
        docking=dock.enabled,
        dock_radius=dock.radius,
        dock_alpha=dock.alpha,
        dock_carry_subtree=dock.carry_subtree,
        dock_box_margin=dock.box_margin if dock.bounded else None,
        transient_s=2.0 if met.transient_s is None else met.transient_s,
        hold_s=0.5 if met.hold_s is None else met.hold_s,
    )


def _wrapped(angle: ArrayLike) -> FloatArray:
    """Headings wrapped to (-π, π]; values already inside are kept bit for bit."""
    a = np.asarray(angle, dtype=float)
    return np.where((a > math.pi) | (a <= -math.pi), wrap_angle(a), a)


def _readonly(values: ArrayLike) -> FloatArray:
    array = np.array(values, dtype=float)
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class _Poses:
    """World poses of a file: the reference's start and goal, starts and goal slots ``(3, M)``.

    Columns follow ``tree.ids`` (topological) order; ``file_index`` maps an id to its index in
    ``[[vehicles]]`` and ``given[k]`` says whether vehicle ``k``'s start is in the file (else it
    starts in its slot).
    """

    reference_initial: FloatArray
    reference_goal: FloatArray
    initial: FloatArray
    given: NDArray[np.bool_]
    goal_slots: FloatArray
    file_index: Mapping[str, int]

    @classmethod
    def build(cls, doc: ScenarioFile, tree: FormationTree) -> _Poses:
        geometry = doc.scenario.geometry
        file_index = {v.id: i for i, v in enumerate(doc.vehicles)}
        reference_initial = np.array(doc.reference.initial, dtype=float)
        reference_initial[2] = _wrapped(reference_initial[2])
        reference_goal = np.array(doc.reference.goal, dtype=float)
        reference_goal[2] = _wrapped(reference_goal[2])
        initial = slot_poses(tree, reference_initial, geometry).copy()
        given = np.zeros(tree.n_vehicles, dtype=bool)
        for k, vid in enumerate(tree.ids):
            pose = doc.vehicles[file_index[vid]].initial
            if pose is not None:
                initial[:, k] = pose
                given[k] = True
        initial[2] = _wrapped(initial[2])
        goal_slots = slot_poses(tree, reference_goal, geometry)
        return cls(reference_initial, reference_goal, initial, given, goal_slots, file_index)


def _check_tables(doc: ScenarioFile) -> None:
    """The checks across keys that need no built settings: docking, metrics, time, horizons."""
    s, traj, safety, dock, met = doc.scenario, doc.trajectory, doc.safety, doc.docking, doc.metrics
    if dock.radius is not None and dock.radius > safety.slot_tolerance:
        raise InputError(
            "docking.radius",
            f"must be ≤ safety.slot_tolerance = {safety.slot_tolerance:g} (a docked vehicle "
            f"must be within the tolerance), got {dock.radius:g}",
        )
    for key, value in (("transient_s", met.transient_s), ("hold_s", met.hold_s)):
        if value is not None and value >= s.duration:
            raise InputError(
                f"metrics.{key}", f"must be < scenario.duration = {s.duration:g}, got {value:g}"
            )
    lo, hi = DELTA_RANGE
    if not lo <= traj.delta <= hi:
        raise InputError("trajectory.delta", f"must be in [{lo:g}, {hi:g}] s, got {traj.delta:g}")
    if s.duration > MAX_DURATION:
        raise InputError("scenario.duration", f"must be ≤ {MAX_DURATION:g} s, got {s.duration:g}")
    if traj.n_control > traj.n_predict:
        raise InputError(
            "trajectory.n_control",
            f"must be ≤ trajectory.n_predict ({traj.n_control} > {traj.n_predict})",
        )
    if traj.box is not None:
        x_min, x_max, y_min, y_max = traj.box
        if not (x_min < x_max and y_min < y_max):
            raise InputError(
                "trajectory.box", f"need x_min < x_max and y_min < y_max, got {traj.box}"
            )


def _check_periods(duration: float, delta: float, h: float, n_vehicles: int = 1) -> None:
    """``formation.h`` in :data:`H_RANGE`, at most :data:`MAX_STEPS` periods in the run and at
    most :data:`MAX_VEHICLE_STEPS` vehicle-periods (the recorded arrays)."""
    lo, hi = H_RANGE
    if not lo <= h <= hi:
        raise InputError("formation.h", f"must be in [{lo:g}, {hi:g}] s, got {h:g}")
    steps = duration / min(delta, h)
    if steps > MAX_STEPS:
        raise InputError(
            "scenario.duration",
            f"{duration:g} s is {steps:.3g} periods of min(trajectory.delta, formation.h) "
            f"= {min(delta, h):g} s, more than the limit of {MAX_STEPS:,}",
        )
    if steps * n_vehicles > MAX_VEHICLE_STEPS:
        raise InputError(
            "scenario.duration",
            f"{n_vehicles} vehicles × {steps:.3g} periods is more than the limit of "
            f"{MAX_VEHICLE_STEPS:,} vehicle-periods (recorded arrays)",
        )


def _formation_settings(table: Mapping[str, Any], alpha: float) -> FormationSettings:
    """``[formation]`` with the scenario defaults filled in, validated by FormationSettings.

    Defaults: those of :data:`FORMATION_DEFAULTS`, ``nominal_speed = 2α`` (a template) and
    ``input_max = (1 − α, 1 − α)``, so the formation layer's added wheel speed
    ``|(v_l ± v_w)/2|`` never exceeds its share ``1 − α`` of the wheel limit (§5.3).
    """
    share = (1.0 - alpha) * WHEEL_LIMIT
    values = dict(FORMATION_DEFAULTS)
    values["nominal_speed"] = 2.0 * alpha * WHEEL_LIMIT
    values["input_max"] = [share, share]
    values.update(table)
    settings = FormationSettings.from_dict(values, field="formation")
    lo, hi = settings.input_lower, settings.input_max
    box_share = 0.5 * (max(abs(lo[0]), abs(hi[0])) + max(abs(lo[1]), abs(hi[1])))
    wheel = settings.wheel_limit
    used = box_share if wheel is None else min(box_share, wheel)
    if used > share + _SHARE_TOL:
        key = "formation.input_max" if wheel is None else "formation.wheel_limit"
        raise InputError(
            key,
            f"the formation layer could add {used:g} to a wheel, more than its share "
            f"1 − trajectory.alpha = {share:g} of the wheel limit (§5.3)",
        )
    return settings


def _trajectory_settings(
    table: TrajectoryTable, obstacles: tuple[CircleObstacle, ...]
) -> TrajectorySettings:
    """``[trajectory]`` and the obstacles as TrajectorySettings (key paths prefixed)."""
    kwargs: dict[str, Any] = {
        "delta": table.delta,
        "n_control": table.n_control,
        "n_predict": table.n_predict,
        "alpha": table.alpha,
        "target_radius": table.target_radius,
        "obstacles": obstacles,
        "clearance": table.clearance,
        "box": None if table.box is None else tuple(table.box),
        "mode": table.mode,
        "robust_objective": table.robust_objective,
        "reverse_terminal": table.reverse_terminal,
    }
    for key in TRAJECTORY_OPTIONAL:
        value = getattr(table, key)
        if value is not None:
            kwargs[key] = value
    try:
        return TrajectorySettings(**kwargs)
    except InputError as exc:
        raise InputError(f"trajectory.{exc.field}", exc.problem) from None


def _check_separation(
    tree: FormationTree, poses: _Poses, ref: ReferenceTable, safety: SafetyTable
) -> None:
    """Every two vehicles (a real reference included) ≥ ``safety_distance`` apart, at the start
    and in their goal slots."""
    ids = list(tree.ids)
    starts, goals = poses.initial[:2], poses.goal_slots[:2]
    if not ref.virtual:
        ids.append(ref.id)
        starts = np.column_stack([starts, poses.reference_initial[:2]])
        goals = np.column_stack([goals, poses.reference_goal[:2]])
    limit = safety.safety_distance
    file_index = poses.file_index
    for label, points in (("start", starts), ("goal slot", goals)):
        d, i, j = _closest_pair(points)
        if d < limit:
            # Name the vehicle that comes later in the file (the reference counts as first).
            order = [file_index.get(v, -1) for v in ids]
            a, b = (i, j) if order[i] > order[j] else (j, i)
            if ids[a] == ref.id:
                where = "reference.initial" if label == "start" else "reference.goal"
            elif label == "start" and poses.given[a]:
                where = f"vehicles[{file_index[ids[a]]}].initial"
            else:
                where = f"vehicles[{file_index[ids[a]]}].offset"
            raise InputError(
                where,
                f"{label} of {ids[a]!r} is {d:.3g} m from that of {ids[b]!r}, "
                f"below safety.safety_distance = {limit:g} m",
            )


def _closest_pair(points: FloatArray) -> tuple[float, int, int]:
    """The closest pair of the columns of ``points (2, M)``: ``(distance, i, j)``, ``i < j``.

    A k-d tree (O(M log M) time, O(M) memory; no M×M matrix). Ties go to the lowest ``(i, j)``.
    """
    from scipy.spatial import cKDTree

    m = points.shape[1]
    if m < 2:
        return math.inf, 0, 0
    dist, nearest = cKDTree(points.T).query(points.T, k=2)
    d = dist[:, 1]
    best = float(np.min(d))
    candidates: list[tuple[int, int]] = []
    for k in np.flatnonzero(d == best).tolist():
        other = int(nearest[k, 1])
        candidates.append((min(k, other), max(k, other)))
    a, b = min(candidates)
    return float(np.hypot(*(points[:, a] - points[:, b]))), a, b


def _check_obstacles(
    obstacles: Sequence[ObstacleTable],
    tree: FormationTree,
    poses: _Poses,
    reference_id: str,
    margin: float,
) -> None:
    """No obstacle within ``radius + vehicle_radius + clearance`` of a start or goal slot.

    The reference's own start and goal count too, even when it is virtual: the trajectory layer
    plans its path, and a slot may sit on it (a vehicle with offset (0, 0)).
    """
    if not obstacles:
        return
    names = [*tree.ids, reference_id]
    for label, points in (
        ("start", np.column_stack([poses.initial[:2], poses.reference_initial[:2]])),
        ("goal slot", np.column_stack([poses.goal_slots[:2], poses.reference_goal[:2]])),
    ):
        for j, o in enumerate(obstacles):
            need = o.radius + margin
            d = np.hypot(points[0] - o.x, points[1] - o.y)
            k = int(np.argmin(d))
            if d[k] < need:
                raise InputError(
                    f"obstacles[{j}]",
                    f"overlaps the {label} of {names[k]!r}: centre {d[k]:.3g} m away, needs ≥ "
                    f"{need:.3g} m (radius + safety.vehicle_radius + trajectory.clearance)",
                )

"""Scenario files: the default and shipped scenarios load, values round-trip, bad input is named."""

from __future__ import annotations

import math
import runpy
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation_mpc.errors import InputError
from formation_mpc.scenario import (
    default_scenario,
    key_path,
    load_scenario,
    parse_scenario,
    scenario_to_dict,
    scenario_to_toml,
)
from formation_mpc.scheme.config import Scenario

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "scenarios"
SHIPPED = ["parking_in_formation", "v7_obstacle_field", "convoy_body_fixed", "tree_100"]

MINIMAL = """\
[reference]
initial = [0.0, 1.0, 0.0]

[[vehicles]]
id = "a"
parent = "reference"
offset = [-1.0, 0.5]

[[vehicles]]
id = "b"
parent = "a"
offset = [-1.0, 0.0]
"""


def minimal() -> dict[str, Any]:
    return tomllib.loads(MINIMAL)


def error_of(data: dict[str, Any]) -> InputError:
    with pytest.raises(InputError) as info:
        parse_scenario(data, "t")
    return info.value


def check_geometry(s: Scenario) -> None:
    """Starts and goal slots clear of each other and of every obstacle (independent check)."""
    m = s.n_vehicles
    assert s.initial_poses.shape == (3, m)
    goals = s.goal_slots()
    for points in (s.initial_poses[:2], goals[:2]):
        d = np.hypot(*(points[:, :, None] - points[:, None, :])) + np.eye(m) * 1e9
        assert d.min() >= s.safety_distance
        for o in s.trajectory.obstacles:
            gap = np.hypot(points[0] - o.x, points[1] - o.y) - o.radius - s.vehicle_radius
            assert gap.min() > 0.0


# ------------------------------------------------------------------------------------------
# The default and the shipped scenarios.


def test_default_scenario_meets_the_brief() -> None:
    s = default_scenario()
    assert s.name == "default"
    assert s.n_vehicles >= 4 and s.tree.depth >= 2
    assert s.reference_virtual and s.geometry == "world" and s.evaluation == "reference"
    # A pure sideways start: same heading and x as the goal, offset only in y.
    np.testing.assert_allclose(s.reference_initial, [0.0, 1.0, 0.0])
    np.testing.assert_allclose(s.reference_goal, [0.0, 0.0, 0.0])
    assert len(s.trajectory.obstacles) >= 1
    # DESIGN.md defaults: δ = π/24, Nc = 4, Np = 16, α = 0.7, target 0.1, h = 0.1.
    t = s.trajectory
    assert t.delta == pytest.approx(math.pi / 24, rel=1e-15)
    assert (t.n_control, t.n_predict, t.alpha, t.target_radius) == (4, 16, 0.7, 0.1)
    assert s.formation.h == 0.1
    # The formation share 1 − α of each wheel is respected by the input box.
    v_l, v_w = s.formation.input_max
    assert (abs(v_l) + abs(v_w)) / 2 <= 1 - t.alpha + 1e-12
    # Initial formation errors (relative to the parent's actual position) of 0.1–0.2 m.
    tree = s.tree
    parent_xy = np.where(
        tree.parent_index >= 0,
        s.initial_poses[:2, tree.parent_index],
        s.reference_initial[:2, None],
    )
    err = np.hypot(*(s.initial_poses[:2] - parent_xy - tree.offsets))
    assert np.all((err >= 0.1) & (err <= 0.2))
    # Slots ≥ 0.8 m apart, starts too.
    for points in (s.goal_slots()[:2], s.initial_poses[:2]):
        d = np.hypot(*(points[:, :, None] - points[:, None, :])) + np.eye(s.n_vehicles) * 1e9
        assert d.min() >= 0.8
    assert s.wheel_noise_std > 0.0
    check_geometry(s)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_example_loads(name: str) -> None:
    s = load_scenario(EXAMPLES / f"{name}.toml")
    assert s.name == name
    check_geometry(s)


def test_shipped_examples_are_what_the_brief_names() -> None:
    v7 = load_scenario(EXAMPLES / "v7_obstacle_field.toml")
    assert v7.n_vehicles == 7 and len(v7.trajectory.obstacles) >= 5
    convoy = load_scenario(EXAMPLES / "convoy_body_fixed.toml")
    assert convoy.geometry == "body"
    tree = load_scenario(EXAMPLES / "tree_100.toml")
    assert tree.n_vehicles == 100 and tree.tree.depth >= 2


def test_tree_100_is_regenerated_by_its_script() -> None:
    """The shipped file is exactly the script's output, byte for byte."""
    script = runpy.run_path(str(EXAMPLES / "make_tree_100.py"))
    assert script["render"]() == (EXAMPLES / "tree_100.toml").read_text(encoding="utf-8")


def test_docs_name_every_key() -> None:
    """docs/scenarios.md documents every key of the file layout (by a resolved dump)."""
    docs = (ROOT / "docs" / "scenarios.md").read_text(encoding="utf-8")
    data = scenario_to_dict(default_scenario())
    for table, content in data.items():
        assert f"[{table}]" in docs
        items = content[0] if isinstance(content, list) else content
        for key in items:
            assert f"`{key}`" in docs, f"{table}.{key} undocumented"


# ------------------------------------------------------------------------------------------
# Values.


def test_round_trip_of_values(tmp_path: Path) -> None:
    text = """\
[scenario]
name = "rt"
duration = 7.5
seed = 42
geometry = "body"
evaluation = "own"

[reference]
id = "lead"
initial = [1.0, -2.0, 0.25]
goal = [3.0, 4.0, -0.5]
virtual = false

[[vehicles]]
id = "f2"
parent = "f1"
offset = [-0.8, 0.3]
initial = [-0.7, -1.2, 0.2]

[[vehicles]]
id = "f1"
parent = "lead"
offset = [-1.0, -0.5]

[[obstacles]]
x = 8.0
y = 9.0
radius = 0.75

[trajectory]
delta = 0.05
n_control = 3
n_predict = 20
alpha = 0.6
target_radius = 0.08
clearance = 0.02
box = [-10.0, 10.0, -8.0, 12.0]
mode = "robust"
robust_objective = "mean"
beam_width = 32

[formation]
h = 0.2
horizon = 8
Q = [2.0, 3.0, 4.0]
R = [0.5, 0.25]
input_max = [0.2, 0.15]
error_max = [0.4, 0.3, 0.5]

[disturbances]
wheel_noise_std = 0.03
measurement_noise_std = 0.01

[safety]
vehicle_radius = 0.2
safety_distance = 0.5
slot_tolerance = 0.07
"""
    path = tmp_path / "rt.toml"
    path.write_text(text, encoding="utf-8")
    s = load_scenario(path)
    assert (s.name, s.duration, s.seed, s.geometry, s.evaluation) == ("rt", 7.5, 42, "body", "own")
    assert s.tree.root == "lead" and s.tree.ids == ("f1", "f2")
    assert s.tree.parents == ("lead", "f1")
    np.testing.assert_array_equal(s.tree.offsets, [[-1.0, -0.8], [-0.5, 0.3]])
    np.testing.assert_array_equal(s.reference_initial, [1.0, -2.0, 0.25])
    np.testing.assert_array_equal(s.reference_goal, [3.0, 4.0, -0.5])
    assert s.reference_virtual is False
    # f1 has no initial pose: it starts in its slot, offset rotated by the reference heading.
    c, sn = math.cos(0.25), math.sin(0.25)
    f1 = [1.0 + c * -1.0 - sn * -0.5, -2.0 + sn * -1.0 + c * -0.5, 0.25]
    np.testing.assert_allclose(s.initial_poses[:, 0], f1, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(s.initial_poses[:, 1], [-0.7, -1.2, 0.2])
    t = s.trajectory
    assert (t.delta, t.n_control, t.n_predict, t.alpha) == (0.05, 3, 20, 0.6)
    assert (t.target_radius, t.mode, t.robust_objective) == (0.08, "robust", "mean")
    assert t.clearance == 0.02  # the margin beyond contact; obstacles are not inflated here
    assert t.beam_width == 32
    assert tuple(t.box) == (-10.0, 10.0, -8.0, 12.0)
    assert [(o.x, o.y, o.radius) for o in t.obstacles] == [(8.0, 9.0, 0.75)]
    f = s.formation
    assert (f.h, f.horizon, f.Q, f.R) == (0.2, 8, (2.0, 3.0, 4.0), (0.5, 0.25))
    assert f.input_max == (0.2, 0.15) and f.error_max == (0.4, 0.3, 0.5)
    assert f.nominal_speed == pytest.approx(2 * 0.6)  # the template default 2α
    assert (s.wheel_noise_std, s.measurement_noise_std) == (0.03, 0.01)
    assert (s.vehicle_radius, s.safety_distance, s.slot_tolerance) == (0.2, 0.5, 0.07)
    # Dump and read back: every value survives.
    again = parse_scenario(tomllib.loads(scenario_to_toml(s)), "other")
    assert_same(s, again)


def assert_same(a: Scenario, b: Scenario) -> None:
    assert scenario_to_dict(a) == scenario_to_dict(b)
    np.testing.assert_array_equal(a.initial_poses, b.initial_poses)
    assert a.tree.ids == b.tree.ids and a.formation == b.formation


@pytest.mark.parametrize("name", ["default", *SHIPPED])
def test_dump_round_trip(name: str) -> None:
    s = default_scenario() if name == "default" else load_scenario(EXAMPLES / f"{name}.toml")
    assert_same(s, parse_scenario(tomllib.loads(scenario_to_toml(s)), "x"))


def test_defaults_of_a_minimal_file() -> None:
    s = parse_scenario(minimal(), "minimal")
    assert s.name == "minimal" and s.duration == 15.0 and s.seed == 0
    assert (s.geometry, s.evaluation, s.reference_virtual) == ("world", "reference", True)
    np.testing.assert_array_equal(s.reference_goal, [0.0, 0.0, 0.0])
    # Vehicles start in their slots; world geometry: summed offsets from the reference.
    np.testing.assert_array_equal(s.initial_poses, [[-1.0, -2.0], [1.5, 1.5], [0.0, 0.0]])
    np.testing.assert_array_equal(s.goal_slots(), [[-1.0, -2.0], [0.5, 0.5], [0.0, 0.0]])
    assert s.trajectory.delta == math.pi / 24 and s.trajectory.alpha == 0.7
    assert s.formation.input_max == pytest.approx((0.3, 0.3), abs=1e-15)
    assert s.formation.error_max == (0.5, 0.5, math.pi / 6)
    assert (s.wheel_noise_std, s.measurement_noise_std) == (0.0, 0.0)
    assert not s.initial_poses.flags.writeable


def test_formation_share_follows_alpha() -> None:
    data = minimal()
    data["trajectory"] = {"alpha": 0.8}
    s = parse_scenario(data, "t")
    assert s.formation.input_max == pytest.approx((0.2, 0.2), abs=1e-15)
    data["formation"] = {"input_max": [0.3, 0.2]}
    e = error_of(data)
    assert e.field == "formation.input_max" and "share" in e.problem
    data["formation"] = {"input_max": [0.3, 0.2], "wheel_limit": 0.2}
    assert parse_scenario(data, "t").formation.wheel_limit == 0.2


# ------------------------------------------------------------------------------------------
# One test per kind of error, with the exact key path.


def test_unknown_key() -> None:
    data = minimal()
    data["vehicles"][1]["colour"] = "red"
    e = error_of(data)
    assert (e.field, e.problem) == ("vehicles[1].colour", "unknown key")
    data = minimal()
    data["trajectory"] = {"horizon": 3}
    assert error_of(data).field == "trajectory.horizon"
    data = minimal()
    data["formation"] = {"gain": 3}
    assert error_of(data).field == "formation.gain"
    data = minimal()
    data["extras"] = {}
    assert error_of(data).field == "extras"


def test_wrong_type() -> None:
    data = minimal()
    data["trajectory"] = {"n_control": 2.5}
    assert error_of(data).field == "trajectory.n_control"
    data = minimal()
    data["reference"]["initial"] = [0.0, "1", 0.0]
    e = error_of(data)
    assert e.field == "reference.initial[1]" and "'1'" in e.problem
    data = minimal()
    data["scenario"] = {"duration": "10"}
    assert error_of(data).field == "scenario.duration"
    data = minimal()
    data["vehicles"][0]["id"] = 7
    assert error_of(data).field == "vehicles[0].id"


def test_negative_radius() -> None:
    data = minimal()
    data["obstacles"] = [{"x": 5.0, "y": 5.0, "radius": 0.5}, {"x": 9.0, "y": 9.0, "radius": -1.0}]
    e = error_of(data)
    assert e.field == "obstacles[1].radius" and "greater than 0" in e.problem


def test_unknown_parent() -> None:
    data = minimal()
    data["vehicles"].append({"id": "c", "parent": "v9", "offset": [0.0, 1.0]})
    e = error_of(data)
    assert e.field == "vehicles[2].parent" and "'v9'" in e.problem


def test_cycle() -> None:
    data = minimal()
    data["vehicles"] += [
        {"id": "c", "parent": "d", "offset": [0.0, 1.0]},
        {"id": "d", "parent": "c", "offset": [0.0, 1.0]},
    ]
    e = error_of(data)
    assert e.field == "vehicles[2].parent" and "cycle" in e.problem


def test_duplicate_id() -> None:
    data = minimal()
    data["vehicles"].append({"id": "a", "parent": "b", "offset": [0.0, 1.0]})
    e = error_of(data)
    assert e.field == "vehicles[2].id" and "duplicate" in e.problem


def test_offset_of_wrong_length() -> None:
    data = minimal()
    data["vehicles"][1]["offset"] = [1.0, 2.0, 3.0]
    e = error_of(data)
    assert e.field == "vehicles[1].offset" and "at most 2" in e.problem


def test_nan() -> None:
    data = tomllib.loads(MINIMAL.replace("offset = [-1.0, 0.0]", "offset = [-1.0, nan]"))
    e = error_of(data)
    assert e.field == "vehicles[1].offset[1]" and "finite" in e.problem
    data = minimal()
    data["trajectory"] = {"delta": math.inf}
    assert error_of(data).field == "trajectory.delta"
    data = minimal()
    data["formation"] = {"h": math.nan}
    assert error_of(data).field == "formation.h"


def test_bad_geometry_literal() -> None:
    data = minimal()
    data["scenario"] = {"geometry": "globe"}
    e = error_of(data)
    assert e.field == "scenario.geometry" and "'world' or 'body'" in e.problem


def test_toml_syntax_error_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(MINIMAL.replace('id = "b"', 'id = "b'), encoding="utf-8")
    with pytest.raises(InputError) as info:
        load_scenario(path)
    assert info.value.field == str(path)
    assert "TOML syntax error at line 10," in info.value.problem
    assert "\n" not in str(info.value)


def test_missing_file_and_missing_table(tmp_path: Path) -> None:
    with pytest.raises(InputError) as info:
        load_scenario(tmp_path / "none.toml")
    assert "no such" in info.value.problem
    data = minimal()
    del data["reference"]
    e = error_of(data)
    assert (e.field, e.problem) == ("reference", "missing required key")


def test_not_a_table() -> None:
    with pytest.raises(InputError) as info:
        parse_scenario([1, 2], "t")  # type: ignore[arg-type]
    assert info.value.field == "scenario file"


def test_obstacle_over_a_start_or_goal_slot() -> None:
    data = minimal()
    # Vehicle b starts at (-2, 1.5): an obstacle 0.3 m away, radius 0.1 (+ 0.15 footprint) fits.
    data["obstacles"] = [{"x": -2.0, "y": 1.8, "radius": 0.1}]
    parse_scenario(data, "t")
    data["obstacles"] = [{"x": 9.0, "y": 9.0, "radius": 0.1}, {"x": -2.0, "y": 1.7, "radius": 0.1}]
    e = error_of(data)
    assert e.field == "obstacles[1]" and "start of 'b'" in e.problem
    # a's goal slot is (-1, 0.5).
    data["obstacles"] = [{"x": -1.2, "y": 0.5, "radius": 0.1}]
    e = error_of(data)
    assert e.field == "obstacles[0]" and "goal slot of 'a'" in e.problem
    # The clearance adds to the footprint.
    data["obstacles"] = [{"x": -2.0, "y": 1.8, "radius": 0.1}]
    data["trajectory"] = {"clearance": 0.1}
    assert error_of(data).field == "obstacles[0]"


def test_vehicles_too_close() -> None:
    data = minimal()
    data["vehicles"][1]["offset"] = [-0.3, 0.0]  # goal slots 0.3 m apart < 0.4
    e = error_of(data)
    assert e.field == "vehicles[1].offset" and "safety_distance" in e.problem
    data = minimal()
    data["vehicles"][1]["initial"] = [-1.1, 1.6, 0.0]  # 0.14 m from a's start
    assert error_of(data).field == "vehicles[1].initial"


def test_horizons_and_box() -> None:
    data = minimal()
    data["trajectory"] = {"n_control": 5, "n_predict": 4}
    assert error_of(data).field == "trajectory.n_control"
    data["trajectory"] = {"box": [1.0, -1.0, 0.0, 1.0]}
    assert error_of(data).field == "trajectory.box"


def test_key_path() -> None:
    assert key_path(("vehicles", 2, "parent")) == "vehicles[2].parent"
    assert key_path(("reference", "initial", 0)) == "reference.initial[0]"
    assert key_path(()) == "scenario file"


def test_docking_heading_hold_and_metrics_keys() -> None:
    """The options that were code-only: defaults, values, validation, and SchemeOptions."""
    from formation_mpc.scheme.config import SchemeOptions

    s = parse_scenario(minimal(), "minimal")
    assert (s.docking, s.dock_radius, s.dock_alpha, s.dock_carry_subtree) == (
        True,
        None,
        None,
        True,
    )
    assert (s.hold_heading_during_turns, s.slew_rate, s.transient_s, s.hold_s) == (
        True, None, 2.0, 0.5,
    )  # fmt: skip
    doc = minimal()
    doc["scenario"] = {"hold_heading_during_turns": False, "slew_rate": 0.4}
    doc["docking"] = {"enabled": False, "radius": 0.05, "alpha": 0.5, "carry_subtree": False}
    doc["metrics"] = {"transient_s": 3.0, "hold_s": 1.0}
    t = parse_scenario(doc, "t")
    assert (t.docking, t.dock_radius, t.dock_alpha, t.dock_carry_subtree) == (
        False,
        0.05,
        0.5,
        False,
    )
    assert (t.hold_heading_during_turns, t.slew_rate, t.transient_s, t.hold_s) == (
        False, 0.4, 3.0, 1.0,
    )  # fmt: skip
    o = SchemeOptions.from_scenario(t, geometry="body")
    assert (o.geometry, o.docking, o.dock_radius, o.dock_alpha) == ("body", False, 0.05, 0.5)
    assert (o.hold_heading_during_turns, o.slew_rate, o.carry_subtree) == (False, 0.4, False)
    assert_same(parse_scenario(tomllib.loads(scenario_to_toml(t)), "t"), t)
    bad = minimal()
    bad["docking"] = {"radius": 0.2}  # above slot_tolerance 0.1
    assert error_of(bad).field == "docking.radius"
    bad = minimal()
    bad["metrics"] = {"transient_s": 15.0}  # = duration
    assert error_of(bad).field == "metrics.transient_s"
    bad = minimal()
    bad["docking"] = {"on": True}
    assert error_of(bad).field == "docking.on"
    bad = minimal()
    bad["docking"] = {"alpha": 1.5}
    assert error_of(bad).field == "docking.alpha"


@pytest.mark.parametrize(
    ("table", "key", "value"),
    [
        ("trajectory", "delta", 5e-4),
        ("trajectory", "delta", 1.5),
        ("formation", "h", 5e-4),
        ("formation", "h", 11.0),
        ("scenario", "duration", 3600.5),
    ],
)
def test_time_settings_are_bounded(table: str, key: str, value: float) -> None:
    """delta in [1e-3, 1] s, h in [1e-3, 10] s, duration ≤ 3600 s (docs/scenarios.md)."""
    data = minimal()
    data[table] = {key: value}
    e = error_of(data)
    assert e.field == f"{table}.{key}", e
    for ok in (1e-3, 1.0) if key == "delta" else (1e-3, 10.0) if key == "h" else (3600.0,):
        data[table] = {key: ok}
        if key != "duration":  # keep the step count within the bound for the extreme periods
            data["scenario"] = {"duration": 10.0}
        parse_scenario(data, "t")


def test_step_count_is_bounded() -> None:
    """duration / min(delta, h) ≤ 50,000: 3600 s at h = 1e-3 s is 3.6e6 formation periods."""
    data = minimal()
    data["scenario"] = {"duration": 3600.0}
    data["formation"] = {"h": 1e-3}
    e = error_of(data)
    assert e.field == "scenario.duration" and "the limit of 50,000" in e.problem
    data["formation"] = {"h": 0.08}  # 3600 / 0.08 = 45,000 steps: accepted
    parse_scenario(data, "t")


def test_default_toml_is_package_data() -> None:
    """The default scenario ships as package data (pyproject) and importlib.resources finds it."""
    from importlib import resources

    from formation_mpc.scenario import DEFAULT_SCENARIO_RESOURCE

    resource = resources.files("formation_mpc").joinpath("data", DEFAULT_SCENARIO_RESOURCE)
    assert resource.is_file()
    assert (ROOT / "src" / "formation_mpc" / "data" / DEFAULT_SCENARIO_RESOURCE).is_file()
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    assert "data/*" in pyproject["tool"]["setuptools"]["package-data"]["formation_mpc"]


def test_only_the_faces_import_the_scenario_files() -> None:
    """The file layer sits above the scheme: below the CLI and the runtime nothing imports it.

    The package root (``formation_mpc/__init__.py``, which may export ``load_scenario``) counts as
    a face.
    """
    import ast

    src = ROOT / "src" / "formation_mpc"
    # the sweep is a face too: it reads plan files (and through them scenario files) like the
    # CLI, and sits above the scenario layer in tests/test_package.py's LAYERS
    allowed = {"cli", "runtime", "scenario", "sweep", "__init__.py", "__main__.py"}
    offenders = []
    for path in sorted(src.rglob("*.py")):
        rel = path.relative_to(src)
        if rel.parts[0] in allowed:
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
                if node.module == "formation_mpc":
                    names = [f"formation_mpc.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            if any(n == "formation_mpc.scenario" or n.startswith("formation_mpc.scenario.")
                   for n in names):  # fmt: skip
                offenders.append(f"{rel}:{node.lineno}")
    assert offenders == []

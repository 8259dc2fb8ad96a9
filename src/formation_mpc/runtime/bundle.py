"""A vehicle's bundle: its configuration and its explicit laws as files, read with no solver.

``formation-mpc bundle SCENARIO --out DIR`` (or ``run --distributed``) compiles the laws where
the solver lives and writes one directory per vehicle: ``vehicle.json`` (the
:class:`~formation_mpc.runtime.settings.VehicleConfig` and which law each reference mode uses)
and the law files (docs/law-file.md). ``formation-mpc vehicle --bundle DIR`` then reads them
with numpy and the standard library only: no scenario file layer, no mpQP solver, no QP, so a
vehicle process never optimises, also on a cold cache.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from formation_mpc.errors import InputError
from formation_mpc.explicit.law import ExplicitLaw
from formation_mpc.explicit.lawfile import atomic_write_text, load_law, save_law
from formation_mpc.onboard.controller import ControllerConfig
from formation_mpc.onboard.modes import ReferenceMode
from formation_mpc.runtime.settings import VehicleConfig

BUNDLE_FORMAT = "formation-mpc/vehicle-bundle"
BUNDLE_VERSION = 1
MANIFEST = "vehicle.json"
_MAX_MANIFEST_BYTES = 1 << 20


@dataclass(frozen=True, eq=False)
class LawTable:
    """One explicit law per reference mode, as read from a bundle (what a vehicle looks up)."""

    laws: tuple[ExplicitLaw, ...]
    law_of_mode: tuple[int, ...]  # index into ``laws`` for FORWARD, REVERSE, TURN, STOP

    @property
    def parameter_dim(self) -> int:
        """Parameter dimension (3, or 6 with forbidden zones)."""
        return int(self.laws[0].parameter_dim)

    def law(self, mode: int) -> ExplicitLaw:
        """The law of ``mode``."""
        return self.laws[self.law_of_mode[int(mode)]]


def _config_dict(c: VehicleConfig) -> dict[str, Any]:
    ctl = c.controller
    return {
        "vehicle_id": c.vehicle_id,
        "index": c.index,
        "parent": c.parent,
        "parent_id": c.parent_id,
        "controller": {
            "alpha": ctl.alpha, "delta": ctl.delta, "target_radius": ctl.target_radius,
            "dock_alpha": ctl.dock_alpha, "dock_radius": ctl.dock_radius,
        },
        "h": c.h,
        "goal": c.goal.tolist(),
        "goal_slot": c.goal_slot.tolist(),
        "edge": np.asarray(c.edge, dtype=float).reshape(2).tolist(),
        "initial_pose": c.initial_pose.tolist(),
        "seed": c.seed,
        "wheel_noise_std": c.wheel_noise_std,
        "measurement_noise_std": c.measurement_noise_std,
        "children": list(c.children),
        "slot_tolerance": None if math.isinf(c.slot_tolerance) else c.slot_tolerance,
        "evaluation": c.evaluation,
        "fleet_size": c.fleet_size,
    }  # fmt: skip


def write_bundle(config: VehicleConfig, laws: Any, directory: str | os.PathLike[str]) -> Path:
    """Write ``config`` and ``laws`` (``.laws`` and ``.law_of_mode``, e.g. ``ModeLaws``) to
    ``directory`` (created; law files first, the manifest last, each written atomically)."""
    if getattr(laws, "classes", ()):
        raise InputError("formation.zones", "per-slot zone laws cannot be bundled (runtime)")
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for k, law in enumerate(laws.laws):
        name = f"law-{k}.json"
        save_law(law, out / name)
        files.append(name)
    doc = {
        "format": BUNDLE_FORMAT,
        "version": BUNDLE_VERSION,
        "vehicle": _config_dict(config),
        "laws": files,
        "law_of_mode": [int(i) for i in laws.law_of_mode],
    }
    atomic_write_text(out / MANIFEST, json.dumps(doc, indent=1, allow_nan=False) + "\n")
    return out


def _get(d: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise InputError(f"{where}{key}", "missing")
    return d[key]


def _number(d: Mapping[str, Any], key: str, where: str) -> float:
    v = _get(d, key, where)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise InputError(f"{where}{key}", f"expected a finite number, got {v!r}")
    return float(v)


def _integer(d: Mapping[str, Any], key: str, where: str, low: int) -> int:
    v = _get(d, key, where)
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise InputError(f"{where}{key}", f"expected an integer ≥ {low}, got {v!r}")
    return v


def _vector(d: Mapping[str, Any], key: str, where: str, n: int) -> np.ndarray:
    v = _get(d, key, where)
    ok = isinstance(v, list) and len(v) == n
    if not ok or any(isinstance(x, bool) or not isinstance(x, int | float) for x in v):
        raise InputError(f"{where}{key}", f"expected {n} numbers")
    a = np.asarray(v, dtype=float)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}{key}", "expected finite numbers")
    return a


def _text(d: Mapping[str, Any], key: str, where: str, optional: bool = False) -> str | None:
    v = _get(d, key, where)
    if v is None and optional:
        return None
    if not isinstance(v, str) or not 0 < len(v) <= 256:
        raise InputError(f"{where}{key}", f"expected a name, got {v!r}")
    return v


def _vehicle(d: Any) -> VehicleConfig:
    w = "vehicle."
    if not isinstance(d, Mapping):
        raise InputError("vehicle", "expected an object")
    ctl = _get(d, "controller", w)
    if not isinstance(ctl, Mapping):
        raise InputError("vehicle.controller", "expected an object")
    cw = "vehicle.controller."
    children = _get(d, "children", w)
    if not isinstance(children, Sequence) or not all(isinstance(c, str) for c in children):
        raise InputError("vehicle.children", "expected a list of names")
    tolerance = _get(d, "slot_tolerance", w)
    evaluation = _text(d, "evaluation", w)
    if evaluation not in ("reference", "own"):
        raise InputError("vehicle.evaluation", f"expected 'reference' or 'own', got {evaluation!r}")
    fleet = d.get("fleet_size")  # older bundles have none: the target is then not bounded
    fleet_size = None if fleet is None else _integer(d, "fleet_size", w, 1)
    index = _integer(d, "index", w, 0)
    if fleet_size is not None and index >= fleet_size:
        raise InputError("vehicle.index", f"must be below fleet_size {fleet_size}, got {index}")
    return VehicleConfig(
        vehicle_id=str(_text(d, "vehicle_id", w)),
        index=index,
        parent=_integer(d, "parent", w, -1),
        parent_id=_text(d, "parent_id", w, optional=True),
        controller=ControllerConfig(
            *(_number(ctl, k, cw) for k in ("alpha", "delta", "target_radius")),
            *(_number(ctl, k, cw) for k in ("dock_alpha", "dock_radius")),
        ),
        h=_number(d, "h", w),
        goal=_vector(d, "goal", w, 3),
        goal_slot=_vector(d, "goal_slot", w, 3),
        edge=_vector(d, "edge", w, 2).reshape(2, 1),
        initial_pose=_vector(d, "initial_pose", w, 3),
        seed=_integer(d, "seed", w, 0),
        wheel_noise_std=_number(d, "wheel_noise_std", w),
        measurement_noise_std=_number(d, "measurement_noise_std", w),
        children=tuple(children),
        slot_tolerance=math.inf if tolerance is None else _number(d, "slot_tolerance", w),
        evaluation=evaluation,
        fleet_size=fleet_size,
    )


def read_bundle(directory: str | os.PathLike[str]) -> tuple[VehicleConfig, LawTable]:
    """The configuration and laws of a bundle (:class:`InputError` naming the field)."""
    base = Path(directory)
    path = base / MANIFEST
    try:
        raw = path.read_bytes()[: _MAX_MANIFEST_BYTES + 1]
    except OSError as exc:
        raise InputError(str(path), exc.strerror or "cannot be read") from None
    if len(raw) > _MAX_MANIFEST_BYTES:
        raise InputError(str(path), f"larger than {_MAX_MANIFEST_BYTES} bytes")
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise InputError(str(path), f"not a JSON document ({exc})") from None
    if not isinstance(doc, Mapping):
        raise InputError(str(path), "expected a JSON object")
    if doc.get("format") != BUNDLE_FORMAT:
        raise InputError("format", f"expected {BUNDLE_FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") != BUNDLE_VERSION:
        raise InputError("version", f"expected {BUNDLE_VERSION}, got {doc.get('version')!r}")
    config = _vehicle(_get(doc, "vehicle", ""))
    files = _get(doc, "laws", "")
    if not isinstance(files, list) or not 1 <= len(files) <= len(ReferenceMode):
        raise InputError("laws", f"expected 1 to {len(ReferenceMode)} law file names")
    for name in files:
        if not isinstance(name, str) or Path(name).name != name or not name.endswith(".json"):
            raise InputError("laws", f"expected plain file names in the bundle, got {name!r}")
    modes = _get(doc, "law_of_mode", "")
    if (
        not isinstance(modes, list)
        or len(modes) != len(ReferenceMode)
        or any(isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < len(files)
               for i in modes)
    ):  # fmt: skip
        raise InputError("law_of_mode", f"expected {len(ReferenceMode)} indices into laws")
    laws = tuple(load_law(base / name) for name in files)
    if len({law.parameter_dim for law in laws}) != 1 or any(law.input_dim != 2 for law in laws):
        raise InputError("laws", "every law must have the same parameters and 2 inputs")
    return config, LawTable(laws, tuple(modes))

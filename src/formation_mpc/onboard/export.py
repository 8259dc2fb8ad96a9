"""One vehicle's onboard step as a self-contained C99 module (``fmpc_<id>.h`` / ``fmpc_<id>.c``).

The module holds everything :class:`~formation_mpc.onboard.controller.VehicleController`, the
:class:`~formation_mpc.onboard.filter.ParameterFilter`, :func:`~formation_mpc.onboard.messages.
decode` and the vehicle node's step do for this vehicle: the explicit law (39) of every reference
mode (from :func:`formation_mpc.explicit.codegen.generate_c`), ``k^A`` (19)-(24) with the held
corner and the entry stop, the reference propagation (29), the formation parameters and the
wheel combination with the share ``1 − α`` and the clip (§5.3), the filter and the decoder with
its CRC check, and the receive gate with SHA-256 / HMAC-SHA256 (:mod:`._c_sha256`, keys given
at ``fmpc_init``). No allocation, ``<math.h>`` only, a bounded worst case (:class:`OpCounts`).

Numpy, the standard library and :mod:`formation_mpc.explicit.codegen` only at module level.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from string import Template
from typing import Any

import numpy as np

from formation_mpc.errors import InputError
from formation_mpc.explicit.codegen import generate_c
from formation_mpc.onboard import _c_control, _c_sha256, _c_wire
from formation_mpc.onboard.modes import ReferenceMode

__all__ = ["OnboardC", "OpCounts", "export_onboard_c", "generate_onboard_c", "module_name"]

_N_MODES = len(ReferenceMode)
_FLOAT_MAX = "3.4028234663852886e38"

# Hand counts of the generated functions (flops: + - * /; cmp: comparisons; fn: libm calls).
_CORNER = (51, 20, 4)  # fmpc_corner: k_aux (hypot, atan2), sigma, the ball, settle (cos, sin)
_HELD = (65, 11, 6)  # stop: entry and vertex (cos, sin, sqrt); arc (cos, sin, sin)
_WRAP = (4, 5, 1)  # hysteresis wrap (fmod)
_ENTRY = (34, 10, 3)  # the last period's stop: entry and vertex
_ARC = (31, 1, 3)
_FORMATION = (15, 4, 3)  # parameters (cos, sin, fmod), wheels, clip; without the law
_STEP = (24, 40, 2)  # times, filter, hold, world frame, combination (floor x2)


@dataclass(frozen=True)
class OpCounts:
    """Worst-case operations of one ``fmpc_step`` (the exporter's bound, per its parts).

    ``flops``: ``+ − × ÷``; ``comparisons``; ``libm``: calls of sin, cos, atan2, hypot, sqrt,
    fmod, floor; ``crc_bytes``: bytes through the CRC table (two messages); ``sha256_blocks``:
    SHA-256 compressions of the two HMAC checks with keys (the key blocks are precomputed at
    ``fmpc_init``; one tag verified per message, the trailer scan is comparisons). The worst step
    propagates ``max_periods`` periods and evaluates the law by a full scan and the nearest
    region (every constraint row twice).
    """

    max_periods: int
    law_flops: int
    law_comparisons: int
    flops: int
    comparisons: int
    libm: int
    crc_bytes: int
    sha256_blocks: int = 0

    def to_dict(self) -> dict[str, int]:
        """JSON-ready."""
        return {k: int(v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class OnboardC:
    """The generated pair, its name and the worst-case counts."""

    name: str
    header: str
    source: str
    precision: str
    counts: OpCounts
    law_bytes: int


def module_name(vehicle_id: str) -> str:
    """``fmpc_<id>`` with every character that is not a C identifier character as ``_``."""
    return "fmpc_" + re.sub(r"[^A-Za-z0-9_]", "_", str(vehicle_id))


def _d(x: float) -> str:
    """A C double literal that round-trips (17 significant digits)."""
    v = float(x)
    if not math.isfinite(v):
        raise InputError("export", f"constant {v!r} is not finite")
    text = f"{v:.17g}"
    return text if any(c in text for c in ".en") else text + ".0"


def _float_law(code: str) -> str:
    """The law's C in single precision: ``float`` arrays and ``f`` literals (±1e308 → ±FLT_MAX)."""
    code = re.sub(r"\bdouble\b", "float", code)
    code = code.replace("1e308", "3.0e38")
    lit = re.compile(r"(?<![\w.])(\d+\.\d*(?:[eE][-+]?\d+)?|\d+[eE][-+]?\d+)(?![\w.])")
    return lit.sub(lambda m: m.group(1) + "f", code)


def _no_empty_arrays(code: str) -> str:
    """A block without inputs (the ``v_n = 0`` law) gets zero-size arrays, not C99: size 1."""
    code = re.sub(r"\[0\] = \{\}", "[1] = {0}", code)
    return re.sub(r"\b(x|v)\[0\]([,;])", r"\1[1]\2", code)


def _tree_depth(tree: Any) -> int:
    """Internal nodes on the longest root-to-leaf path (leaves are negative indices)."""
    left, right = np.asarray(tree.left), np.asarray(tree.right)
    depth, stack = 0, [(int(tree.root), 0)]
    while stack:
        node, d = stack.pop()
        if node < 0:
            depth = max(depth, d)
            continue
        stack += [(int(left[node]), d + 1), (int(right[node]), d + 1)]
    return depth


def _law_counts(law: Any) -> tuple[int, int]:
    """Worst case of one law lookup: tree path, full scan, nearest region, affine law, clip."""
    flops = cmps = 0
    for blk in law.blocks:
        p, m = int(blk.parameter_dim), int(blk.input_dim)
        rows = sum(int(r.b.shape[0]) for r in blk.regions)
        depth = _tree_depth(blk.tree)
        flops += depth * 2 * p + 2 * rows * 2 * p + m * 2 * p
        cmps += depth * 3 + 2 * rows + blk.n_regions + 2 * m + 1
    return flops, cmps


def _laws_c(laws: Any, precision: str) -> tuple[str, str, int, tuple[int, int]]:
    """The C of every distinct mode law, the mode switch, their data bytes, the worst counts."""
    distinct: list[Any] = []
    of_mode: list[int] = []
    for mode in range(_N_MODES):
        law = laws.law(mode)
        idx = next((i for i, d in enumerate(distinct) if d is law), None)
        if idx is None:
            distinct.append(law)
            idx = len(distinct) - 1
        of_mode.append(idx)
    parts, nbytes, worst = [], 0, (0, 0)
    for i, law in enumerate(distinct):
        src = generate_c(law, prefix=f"fmpc_law{i}")
        include = f'#include "{src.prefix}.h"\n'
        body = (
            src.source.replace(include, src.header)
            if include in src.source
            else (src.header + src.source)
        )
        body += "#undef TOL\n#undef BAND\n#undef TIE\n"
        body = _no_empty_arrays(body)
        parts.append(_float_law(body) if precision == "float" else body)
        nbytes += src.data_bytes // (2 if precision == "float" else 1)
        worst = max(worst, _law_counts(law))
    cases = "\n".join(
        f"    case {m}: return fmpc_law{i}_evaluate(theta, v);" for m, i in enumerate(of_mode)
    )
    return "\n".join(parts), cases, nbytes, worst


def _max_periods(filter_settings: Any, delta: float) -> int:
    """The most periods one accepted message is propagated by (the filter's own bound if any)."""
    if hasattr(filter_settings, "max_periods"):
        return int(filter_settings.max_periods(delta))
    return (
        math.ceil((float(filter_settings.max_age) + float(filter_settings.hold_time)) / delta) + 2
    )


def _counts(max_periods: int, law: tuple[int, int]) -> OpCounts:
    period = [a + b + c for a, b, c in zip(_CORNER, _HELD, _WRAP, strict=True)]
    last = [a + b for a, b in zip(_CORNER, _ENTRY, strict=True)]
    fixed = [a + b + c + d for a, b, c, d in zip(last, _ARC, _FORMATION, _STEP, strict=True)]
    flops = max_periods * period[0] + fixed[0] + law[0]
    cmps = max_periods * period[1] + fixed[1] + law[1]
    libm = max_periods * period[2] + fixed[2]
    return OpCounts(max_periods, law[0], law[1], flops, cmps, libm, 2 * 136, _hmac_blocks())


def _hmac_blocks() -> int:
    """Compressions of one parameter and one state HMAC after the precomputed key blocks."""
    from formation_mpc.onboard.messages import PARAMETER_SIZE, STATE_SIZE

    def after_key(n: int) -> int:  # 64 key bytes + n + 0x80 + 8 length bytes, key block done
        return -(-(64 + n + 9) // 64) - 1

    return sum(after_key(frame + 6) + after_key(32) for frame in (PARAMETER_SIZE, STATE_SIZE))


def generate_onboard_c(
    config: Any,
    laws: Any,
    *,
    filter_settings: Any,
    state_timeout: float,
    precision: str = "double",
    dot_fma: bool = True,
) -> OnboardC:
    """The C module of one vehicle.

    ``config``: a :class:`formation_mpc.runtime.settings.VehicleConfig`; ``laws``: the mode laws
    (``laws.law(mode)``, e.g. :class:`formation_mpc.formation.laws.ModeLaws`);
    ``filter_settings`` / ``state_timeout``: the runtime's (``RuntimeSettings``). ``precision``
    ``"float"`` makes ``fmpc_real`` a ``float`` (times stay double); ``dot_fma``: the 2×2
    rotation of the formation parameters as ``fma(a, b, c·d)``, numpy's order on an FMA machine.
    """
    if precision not in ("double", "float"):
        raise InputError("precision", f"expected 'double' or 'float', got {precision!r}")
    if getattr(config, "evaluation", "reference") != "reference":
        raise InputError("scenario.evaluation", "the C vehicle module supports 'reference' only")
    c = config.controller
    pdim = int(laws.parameter_dim)
    if pdim not in (3, 6):
        raise InputError("law.parameter_dim", f"expected 3 or 6, got {pdim}")
    name = module_name(config.vehicle_id)
    delta = float(c.delta)
    max_periods = _max_periods(filter_settings, delta)
    law_code, cases, law_bytes, law_worst = _laws_c(laws, precision)
    # the reference's own constants (numpy-only modules, imported on use)
    from formation_mpc.trajectory.feedback import WRAP_BAND
    from formation_mpc.trajectory.target import ENTRY_SHRINK, SETTLE_FRACTION, TARGET_TOLERANCE
    from formation_mpc.trajectory.terminal import ALIGN_TOL
    from formation_mpc.vehicle import _SINC_HALF, WHEEL_LIMIT

    edge = np.asarray(config.edge, dtype=float).reshape(2)
    goal = np.asarray(config.goal, dtype=float).reshape(3)

    def bound2(radius: float) -> float:
        b = float(radius) * (1.0 + TARGET_TOLERANCE)
        return b * b

    def rho2(radius: float) -> float:
        r = float(radius) * ENTRY_SHRINK
        return r * r

    real = "float" if precision == "float" else "double"
    macros = _c_control.FLOAT_MACROS if precision == "float" else _c_control.DOUBLE_MACROS
    values = {
        "VEHICLE_ID": str(config.vehicle_id),
        "INDEX": str(int(config.index)),
        "PARENT": str(int(config.parent)),
        "PRECISION": f"{real} (fmpc_real); times in double",
        "GUARD": name.upper() + "_H",
        "REAL": real,
        "NAME": name,
        "MAX_PERIODS": str(max_periods),
        "PDIM": str(pdim),
        "MATH_MACROS": Template(macros).substitute(DOT_FMA="1" if dot_fma else "0"),
        "SINC_HALF": ", ".join(f"(fmpc_real){_d(v)}" for v in _SINC_HALF),
        "PI": _d(math.pi),
        "TWO_PI": _d(2.0 * math.pi),
        "WRAP_LIMIT": _d(math.pi + WRAP_BAND),
        "ALPHA": _d(c.alpha),
        "DOCK_ALPHA": _d(c.dock_alpha),
        "IN_BOUND2": _d(bound2(c.target_radius)),
        "DOCK_IN_BOUND2": _d(bound2(c.dock_radius)),
        "RHO2": _d(rho2(c.target_radius)),
        "DOCK_RHO2": _d(rho2(c.dock_radius)),
        "DOCK_SETTLE": _d(SETTLE_FRACTION * c.dock_radius),
        "DELTA": _d(delta),
        "TWO_DELTA": _d(2.0 * delta),
        "ALIGN_TOL": _d(ALIGN_TOL),
        "SHARE": _d(float(c.share)),
        "LIMIT": _d(WHEEL_LIMIT),
        "EDGE0": _d(edge[0]),
        "EDGE1": _d(edge[1]),
        "GOAL0": _d(goal[0]),
        "GOAL1": _d(goal[1]),
        "GOAL2": _d(goal[2]),
        "GOAL_COS": _d(math.cos(goal[2])),
        "GOAL_SIN": _d(math.sin(goal[2])),
        "SLOT0": _d(float(config.goal_slot[0])),
        "SLOT1": _d(float(config.goal_slot[1])),
        "SLOT_TOL": _d(min(float(config.slot_tolerance), 1e300)),  # PARKED only on the slot
        "H": _d(config.h),
        "MAX_AGE": _d(filter_settings.max_age),
        "HOLD_TIME": _d(filter_settings.hold_time),
        "STATE_TIMEOUT": _d(state_timeout),
        "LAWS": law_code,
        "LAW_CASES": cases,
        "THETA6": _c_control.THETA6 if pdim == 6 else "",
        "CRC_TABLE": _crc_table(),
        "RANGE_CHECK": f"(*out <= {_FLOAT_MAX} && *out >= -{_FLOAT_MAX})"
        if precision == "float"
        else "1",
        "EXTRA_JUDGE": "",
        "SEQ_JUDGE": "",
    }
    # the sequence bound of the receive gate (always) and of the filter (with max_seq_rate)
    rate = getattr(filter_settings, "max_seq_rate", 1e300)
    slack = getattr(filter_settings, "seq_slack", 1e300)
    extra = f"static const double MAX_SEQ_RATE = {_d(rate)};\n"
    extra += f"static const double SEQ_SLACK = {_d(slack)};\n" + _c_wire.BOUNDS
    if hasattr(filter_settings, "max_sample_lag"):
        values["EXTRA_JUDGE"] = _c_wire.EXTRA_JUDGE
        extra += f"static const double MAX_SAMPLE_LAG = {_d(filter_settings.max_sample_lag)};\n"
    if hasattr(filter_settings, "max_seq_rate"):
        values["SEQ_JUDGE"] = _c_wire.SEQ_JUDGE
    header = Template(_c_control.HEADER).substitute(values)
    source = Template(_c_control.CONTROL).substitute(values)
    source += extra + _c_sha256.SHA256 + Template(_c_wire.WIRE).substitute(values)
    source += _c_sha256.GATE
    counts = _counts(max_periods, law_worst)
    return OnboardC(name, header, source, precision, counts, law_bytes)


def _crc_table() -> str:
    """The reflected CRC-32 table of zlib (polynomial 0xEDB88320)."""
    entries = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        entries.append(c)
    return ", ".join(f"0x{e:08X}UL" for e in entries)


def export_onboard_c(out_dir: str | os.PathLike[str], module: OnboardC) -> tuple[Path, Path]:
    """Write ``out_dir/<name>.h`` and ``.c`` (the directory is created)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError("--out", f"{out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    h, c = out / f"{module.name}.h", out / f"{module.name}.c"
    for path, text in ((h, module.header), (c, module.source)):
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    return h, c

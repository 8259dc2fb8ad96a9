"""Regression tests of every input case of issue 10 (tracebacks, MemoryErrors, hangs, user files
lost or changed, lies and validation gaps), run through the ``formation-mpc`` command line.

The cases and the harness are ``fuzz/cases.py`` (``python fuzz/cases.py`` re-measures them one
process per case). Here they run grouped, one worker process per group (law files, scenario
files, whole runs), the workers in parallel, each under a 3 GB address-space limit
(``RLIMIT_AS``: a case that used to allocate gigabytes fails as a MemoryError line) and a 30 s
alarm per case; each case has its own working folder, and the user files it names are compared
byte for byte, with their mode and link target, before and after. Every refused case must give
exactly the expected single stderr line and exit status 2; every accepted one its documented
result.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import socket
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "fuzz"))
import cases  # noqa: E402

OVER = "exists and was not written by formation-mpc; use --force to replace it"
REFUSED: dict[str, str] = {
    # tracebacks (non-UTF-8, nesting, integers)
    "law info non-UTF-8": "bin.json: not UTF-8 text (byte 0)",
    "law eval non-UTF-8": "bin.json: not UTF-8 text (byte 0)",
    "law plot non-UTF-8": "bin.json: not UTF-8 text (byte 0)",
    "law export-c non-UTF-8": "bin.json: not UTF-8 text (byte 0)",
    "law compile non-UTF-8": "bin.toml: not UTF-8 text (byte 0)",
    "law info 100,000 nested lists": "deep.json: nested deeper than the limit of 16 levels",
    "scenario Q 5,000 arrays deep": "deepq.toml: nested deeper than the limit of 8 levels",
    "scenario inline tables 3,000 deep": "deept.toml: nested deeper than the limit of 8 levels",
    "regions[].b 400-digit integer": "bigint.json: integer of 401 digits (more than 18)",
    # MemoryErrors
    "horizon = 1000000": "formation.horizon: must be ≤ the limit of 30, got 1,000,000",
    "law compile horizon = 1000000": "formation.horizon: must be ≤ the limit of 30, got 1,000,000",
    "law plot --resolution 1000000": "--resolution: must be in [2, 2000], got 1000000",
    "n_control = 12, beam_width = 1e9": (
        "trajectory.beam_width: input should be less than or equal to 4096, got 1000000000"
    ),
    "robust_popsize = 1e8": (
        "trajectory.robust_popsize: input should be less than or equal to 100, got 100000000"
    ),
    "10^5 vehicles": "v1e5.toml: larger than the limit of 1,048,576 bytes",
    "simulate /dev/zero": "/dev/zero: larger than the limit of 1,048,576 bytes",
    "law eval problem.horizon = 1e7 --fallback qp": (
        "problem.horizon: must be ≤ the limit of 30, got 10,000,000"
    ),
    "obstacle radius 1e308": (
        "obstacles[0].radius: input should be less than or equal to 1000000, got 1e+308"
    ),
    "formation h = 1e300": "formation.h: must be ≤ the limit of 10 s, got 1e+300",
    "simulate ../s.toml --out .": "--out: . holds the current folder; choose another",
    # hangs
    "law file of 2.1 GB": "big.json: larger than the limit of 67,108,864 bytes",
    "law file of 100,001 copies of one region": (
        "regions: {n} regions, more than the limit of 100,000"
    ),
    "horizon = 200": "formation.horizon: must be ≤ the limit of 30, got 200",
    "10^4 vehicles": "vehicles: 10,000 entries, more than the limit of 1,000",
    "duration 1000, delta 0.001": (
        "scenario.duration: 1000 s is 1e+06 periods of min(trajectory.delta, formation.h) = "
        "0.001 s, more than the limit of 50,000"
    ),
    # user files
    "park --out DIR with metrics.json": f"--out: pk/metrics.json {OVER}",
    "law compile --out existing.json": f"--out: mine.json {OVER}",
    "law compile --out link": f"--out: link.json {OVER}",
    "law plot --out mine.png": f"--out: mine.png {OVER}",
    "law export-c into folder with user .c": f"--out: cu/formation_law.c {OVER}",
    "simulate --out earlier run with notes.txt": (
        "--out: run holds 1 file(s) formation-mpc did not write ('notes.txt'); use --force to "
        "replace it or choose another folder"
    ),
    "simulate --mcap over the user's file": (
        "--mcap: mine.mcap exists and was not written by formation-mpc; use --force (or "
        "--overwrite-mcap) to replace it"
    ),
    "onboard export-c into folder with user .c": f"--out: oc/fmpc_lead.c {OVER}",
    "vehicle --report over the user's file": (
        "--report: mine.json exists and was not written by formation-mpc; remove it or choose "
        "another file"
    ),
    "sweep --out onto a user's folder": (
        "--out: mine exists and is not a formation-mpc sweep folder (not empty, no "
        ".formation-mpc-sweep); choose another folder or empty it"
    ),
    # lies and validation gaps
    'Q = ["1","1","1"]': "formation.Q: must be numbers, not strings, got ['1', '1', '1']",
    'input_max = ["0.3","0.3"]': (
        "formation.input_max: must be numbers, not strings, got ['0.3', '0.3']"
    ),
    "scenario Q = 1.0 (found by fuzzing)": "formation.Q: must be a list of 3 numbers, got 1.0",
    "law compile Q = true (found by fuzzing)": (
        "formation.Q: must be a list of 3 numbers, got True"
    ),
    "scenario key with a newline (found by fuzzing)": 'metrics."a\\nb": unknown key',
    "--prefix 'abc\\n'": "prefix: must be a C identifier of at most 63 characters, got 'abc\\n'",
    "law file version-true": "version: unsupported version True (expected 1 or 2)",
    "law file version-1.0": "version: unsupported version 1.0 (expected 1 or 2)",
    "law file digest": "problem.digest: does not match the settings stored in problem",
    "law file overlap": (
        "blocks[1].parameter_index: parameter 0 is also in blocks[0] (blocks must not overlap)"
    ),
    "law file empty-region": "blocks[0].regions[0]: region is empty (largest ball radius -1)",
    "law file unbounded-region": "blocks[0].regions[0]: region is unbounded",
    "law file wrong-law": (
        "blocks[0].regions[0]: the law differs from its own problem's QP by 0.25 at the region's "
        "centre (edited or wrong law)"
    ),
    "law file without problem, --fallback qp": (
        "--fallback: qp needs the formation settings in the law file's problem (none stored); "
        "use --fallback project, nearest or none"
    ),
    "usage error (unknown option)": "formation-mpc law info: No such option: --bogus",
}
ACCEPTED = {
    "law compile --out existing.json --force (mode kept)",
    "law compile --out link --force (link kept)",
    "simulate --out L (symlink)",
    "binary files in the law cache",
    "huge value --theta 1e308",
}


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("limits")
    cases.setup_root(path)
    return path


@pytest.fixture(scope="module")
def outcome(root: Path) -> dict[str, dict[str, Any]]:
    results = cases.run_groups(cases.build_cases(root), root, timeout=30.0, memory_gb=3.0)
    return {r["name"]: r for r in results}


def test_every_case_has_its_expected_result(outcome: dict[str, dict[str, Any]]) -> None:
    assert sorted(outcome) == sorted([*REFUSED, *ACCEPTED])
    assert {n: r["kind"] for n, r in outcome.items() if r["kind"] in cases.FAILING} == {}


def _copies_total(root: Path) -> int:
    """Regions of the file with blocks[0]'s replaced by 100,001 copies of its first one."""
    law = json.loads((root / "law.json").read_text())
    return 100_001 + sum(len(b["regions"]) for b in law["blocks"][1:])


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_refused_with_one_line_and_exit_2(
    name: str, outcome: dict[str, dict[str, Any]], root: Path
) -> None:
    r = outcome[name]
    line = "error: " + REFUSED[name].format(n=f"{_copies_total(root):,}")
    assert (r["exit"], r["stderr"]) == (2, [line])
    assert r["lost"] == []  # the user's files: same bytes, mode and link target
    assert r["after"] == []


def test_force_keeps_the_mode_of_the_replaced_file(outcome: dict[str, dict[str, Any]]) -> None:
    r = outcome["law compile --out existing.json --force (mode kept)"]
    mine = Path(r["dir"]) / "mine.json"
    assert (r["exit"], r["stderr"]) == (0, [])
    assert stat.S_IMODE(mine.stat().st_mode) == 0o640  # was 0o600 before the fix
    assert json.loads(mine.read_text())["format"] == "formation-mpc/explicit-law"


def test_force_keeps_a_symbolic_link(outcome: dict[str, dict[str, Any]]) -> None:
    r = outcome["law compile --out link --force (link kept)"]
    d = Path(r["dir"])
    assert (r["exit"], r["stderr"]) == (0, [])
    assert os.readlink(d / "link.json") == "target.json"  # still a link, to the same file
    assert stat.S_IMODE((d / "target.json").stat().st_mode) == 0o640
    assert json.loads((d / "target.json").read_text())["format"] == "formation-mpc/explicit-law"


def test_simulate_out_symlink_stays_a_link(outcome: dict[str, dict[str, Any]]) -> None:
    """Was: the link renamed to a hidden ``.L.<hex>.old``, then 'Cannot call rmtree on a
    symbolic link', exit 2, after the run had been written."""
    r = outcome["simulate --out L (symlink)"]
    d = Path(r["dir"])
    assert r["exit"] == 0
    assert [x for x in r["stderr"] if not x.startswith("simulating s ")] == []  # progress only
    assert os.readlink(d / "L") == "Ldir"
    assert sorted(p.name for p in d.iterdir()) == ["L", "Ldir", "law.json", "s.toml"]
    marker = json.loads((d / "Ldir" / ".formation-mpc-run").read_text())
    files = {p.name for p in (d / "Ldir").iterdir()} - {".formation-mpc-run"}
    assert {"metrics.json", "trajectories.csv"} <= files == set(marker)
    for name, digest in marker.items():
        assert hashlib.sha256((d / "Ldir" / name).read_bytes()).hexdigest() == digest


def test_binary_law_cache_entries_are_recompiled_and_reported(
    outcome: dict[str, dict[str, Any]], root: Path
) -> None:
    """Was: UnicodeDecodeError. The run goes on with recompiled laws, one warning per entry."""
    r = outcome["binary files in the law cache"]
    entries = sorted((root / "cache").glob("law-*.json"))
    assert r["exit"] == 0
    assert len(r["stderr"]) == len(entries) >= 1
    for line in r["stderr"]:
        assert re.fullmatch(
            r"warning: law cache: law-[0-9a-f]{64}\.json: not UTF-8 text \(byte 0\); recompiled",
            line,
        )
    for p in entries:  # rewritten as law files
        assert json.loads(p.read_text())["format"] == "formation-mpc/explicit-law"
    assert json.loads(r["stdout_text"])["vehicles"] == 2


def test_huge_theta_is_the_saturated_input_without_warnings(
    outcome: dict[str, dict[str, Any]],
) -> None:
    """Was: 5-23 RuntimeWarning lines. docs/law-file.md: an absurd θ is clamped into the widened
    box and gets the saturated input; here the FORMATION bound input_max = 0.3."""
    r = outcome["huge value --theta 1e308"]
    assert (r["exit"], r["stderr"]) == (0, [])
    got = json.loads(r["stdout_text"])
    assert (got["inside"], got["region"]) == (False, -1)
    assert got["u"] == pytest.approx([-0.3, -0.3], abs=1e-6)  # the QP solver's tolerance


def test_port_in_use_is_one_line_and_exit_2(tmp_path: Path) -> None:
    """Was: a zenoh.ZError traceback with exit 1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen(1)
        port = sock.getsockname()[1]
        done = subprocess.run(
            [sys.executable, "-c", "from formation_mpc.cli import main; main()",
             "coordinator", "--port", str(port), "--duration", "5", "--insecure"],
            capture_output=True, text=True, timeout=120, cwd=tmp_path,
            env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
        )  # fmt: skip
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2
    assert len(lines) == 1
    assert lines[0].startswith("error: zenoh: ")
    assert f"127.0.0.1:{port}" in lines[0] and "Address already in use" in lines[0]
    assert ".rs:" not in lines[0]  # no Rust source locations


def test_written_files_are_known_as_ours_until_edited(tmp_path: Path) -> None:
    """cli/_out.py: a file written with ``record=True`` is replaced without --force (it is the
    package's); once edited it is the user's again."""
    from formation_mpc.cli import _out
    from formation_mpc.errors import InputError

    path = tmp_path / "r.json"
    _out.write_file(path, "--report", False, lambda p: p.write_text("1"), _out.recorded, True)
    assert _out.recorded(path)
    _out.write_file(path, "--report", False, lambda p: p.write_text("2"), _out.recorded, True)
    assert path.read_text() == "2"
    path.write_text("edited")
    assert not _out.recorded(path)
    with pytest.raises(InputError, match=r"^--report: .*r\.json exists and was not written"):
        _out.write_file(path, "--report", False, lambda p: p.write_text("3"), _out.recorded)
    assert path.read_text() == "edited"

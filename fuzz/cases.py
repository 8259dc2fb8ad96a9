"""Re-measure every input case of issue 10 through the installed ``formation-mpc`` command.

Each case runs in its own process with a wall-clock limit (``--timeout``, default 30 s) and an
address-space limit (``--memory``, default 3 GB), and is classified: ``ok`` (the documented
result), ``error`` (exit 2 or 1 with exactly one stderr line), ``TRACEBACK``, ``HANG``,
``MEMORY`` (killed by the limit), ``FILE LOST`` (a user file changed) or ``BAD`` (more than
one stderr line). Usage: ``python fuzz/cases.py [--timeout S] [--only SUBSTRING] [--grouped]``
(``--grouped``: one process per group of cases, as tests/test_limits.py runs them).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SCENARIO = """
[scenario]
duration = 1.0
[reference]
initial = [-3.0, 0.6, 0.3]
[[vehicles]]
id = "a"
parent = "reference"
offset = [0.0, 0.6]
[[vehicles]]
id = "b"
parent = "reference"
offset = [0.0, -0.6]
[disturbances]
wheel_noise_std = 0.0
"""
FORMATION = """
[formation]
h = 0.5
nominal_speed = 0.7
horizon = 6
Q = [1.0, 1.0, 1.0]
R = [0.1, 1.0]
input_max = [0.3, 0.3]
error_max = [1.0, 1.0, 0.5]
"""


def _scenario(extra: str = "", replace: tuple[str, str] | None = None) -> str:
    text = SCENARIO if replace is None else SCENARIO.replace(*replace)
    return text + extra


def _vehicles(n: int) -> str:
    rows = [f'[[vehicles]]\nid = "v{k}"\nparent = "reference"\noffset = [{k}.0, 0.0]\n'
            for k in range(n)]  # fmt: skip
    return "[scenario]\nduration = 1.0\n[reference]\ninitial = [0.0, 0.0, 0.0]\n" + "".join(rows)


def _law_edit(law: dict, how: str) -> dict:
    d = json.loads(json.dumps(law))
    if how == "version-true":
        d["version"] = True
    elif how == "version-1.0":
        d["version"] = 1.0
    elif how == "digest":
        d["problem"]["digest"] = "0" * 64
    elif how == "overlap":
        d["blocks"][1]["parameter_index"] = d["blocks"][0]["parameter_index"]
    elif how == "empty-region":
        r = d["blocks"][0]["regions"][0]
        r["A"] = [[1.0] + [0.0] * (len(r["A"][0]) - 1), [-1.0] + [0.0] * (len(r["A"][0]) - 1)]
        r["b"] = [-1.0, -1.0]
    elif how == "unbounded-region":
        r = d["blocks"][0]["regions"][0]
        r["A"] = [[1.0] + [0.0] * (len(r["A"][0]) - 1)]
        r["b"] = [1.0]
    elif how == "wrong-law":
        r = d["blocks"][0]["regions"][0]
        r["g"] = [v + 0.25 for v in r["g"]]
    elif how == "no-problem":
        del d["problem"]
    elif how == "horizon-1e7":
        d["problem"]["horizon"] = 10**7
    elif how == "bigint":
        d["blocks"][0]["regions"][0]["b"][0] = 10**400
    from formation_mpc.explicit.lawfile import content_digest

    d.pop("content_sha256", None)
    d["content_sha256"] = content_digest(d)  # a consistent file: only the edit is wrong
    return d


def build_cases(d: Path) -> list[dict]:
    """(name, argv, files to create, user files to protect)."""
    law = json.loads((d / "law.json").read_text())
    c: list[dict] = []

    def add(name: str, argv: list[str], files: dict | None = None, keep: list | None = None,
            expect: str = "error", group: str = "", **extra: object) -> None:  # fmt: skip
        group = group or ("law" if argv[0] == "law" else "scenario")
        c.append({"name": name, "argv": argv, "files": files or {}, "keep": keep or [],
                  "expect": expect, "group": group, **extra})  # fmt: skip

    binary = b"\xff\xfe\x00\x81binary"
    for cmd, extra in (("info", []), ("eval", ["--theta", "0,0,0"]),
                       ("plot", ["--out", "p.png"]), ("export-c", ["--out", "cdir"])):  # fmt: skip
        add(f"law {cmd} non-UTF-8", ["law", cmd, "bin.json", *extra], {"bin.json": binary})
    add("law compile non-UTF-8", ["law", "compile", "bin.toml", "--out", "n.json"],
        {"bin.toml": binary})  # fmt: skip
    add("law info 100,000 nested lists", ["law", "info", "deep.json"],
        {"deep.json": "[" * 100_000 + "]" * 100_000})  # fmt: skip
    add(
        "scenario Q 5,000 arrays deep",
        ["simulate", "deepq.toml", "--out", "r1"],
        {"deepq.toml": _scenario("[formation]\nQ = " + "[" * 5000 + "1" + "]" * 5000 + "\n")},
    )
    add(
        "scenario inline tables 3,000 deep",
        ["simulate", "deept.toml", "--out", "r1"],
        {"deept.toml": _scenario("[metrics]\nx = " + "{a=" * 3000 + "1" + "}" * 3000 + "\n")},
    )
    add("regions[].b 400-digit integer", ["law", "info", "bigint.json"],
        {"bigint.json": json.dumps(_law_edit(law, "bigint"))})  # fmt: skip
    add(
        "horizon = 1000000",
        ["simulate", "h1e6.toml", "--out", "r1"],
        {"h1e6.toml": _scenario("[formation]\nhorizon = 1000000\n")},
    )
    add(
        "law compile horizon = 1000000",
        ["law", "compile", "h1e6f.toml", "--out", "n.json"],
        {"h1e6f.toml": FORMATION.replace("horizon = 6", "horizon = 1000000")},
    )
    add(
        "law plot --resolution 1000000",
        ["law", "plot", "law.json", "--out", "p.png", "--resolution", "1000000"],
    )
    add(
        "n_control = 12, beam_width = 1e9",
        ["simulate", "beam.toml", "--out", "r1"],
        {"beam.toml": _scenario("[trajectory]\nn_control = 12\nbeam_width = 1000000000\n")},
    )
    add(
        "robust_popsize = 1e8",
        ["simulate", "pop.toml", "--out", "r1"],
        {"pop.toml": _scenario('[trajectory]\nmode = "robust"\nrobust_popsize = 100000000\n')},
    )
    add(
        "10^5 vehicles", ["simulate", "v1e5.toml", "--out", "r1"], {"v1e5.toml": _vehicles(100_000)}
    )
    add("10^4 vehicles", ["simulate", "v1e4.toml", "--out", "r1"], {"v1e4.toml": _vehicles(10_000)})
    add("simulate /dev/zero", ["simulate", "/dev/zero", "--out", "r1"])
    add("law eval problem.horizon = 1e7 --fallback qp",
        ["law", "eval", "h1e7.json", "--theta", "5,5,5", "--fallback", "qp"],
        {"h1e7.json": json.dumps(_law_edit(law, "horizon-1e7"))})  # fmt: skip
    add(
        "obstacle radius 1e308",
        ["simulate", "obst.toml", "--out", "r1"],
        {"obst.toml": _scenario("[[obstacles]]\nx = 50.0\ny = 50.0\nradius = 1e308\n")},
    )
    add(
        "formation h = 1e300",
        ["law", "compile", "h300.toml", "--out", "n.json"],
        {"h300.toml": FORMATION.replace("h = 0.5", "h = 1e300")},
    )
    add(
        "simulate ../s.toml --out .",
        ["simulate", "../s.toml", "--out", "."],
        {"../s.toml": _scenario()},
        expect="error",
    )
    add("law file of 2.1 GB", ["law", "info", "big.json"], {"big.json": "SPARSE:2100000000"})
    add("law file of 100,001 copies of one region", ["law", "info", "copies.json"],
        {"copies.json": "COPIES:100001"})  # fmt: skip
    add(
        "horizon = 200",
        ["simulate", "h200.toml", "--out", "r1"],
        {"h200.toml": _scenario("[formation]\nhorizon = 200\n")},
    )
    add("duration 1000, delta 0.001", ["simulate", "dur.toml", "--out", "r1"],
        {"dur.toml": _scenario("[trajectory]\ndelta = 0.001\n",
                               ("duration = 1.0", "duration = 1000.0"))})  # fmt: skip
    add(
        "park --out DIR with metrics.json",
        ["park", "--x", "-0.3", "--y", "0.1", "--theta", "0", "--duration", "0.5", "--out", "pk"],
        {"pk/metrics.json": "mine"},
        ["pk/metrics.json"],
        group="run",
    )
    add("law compile --out existing.json --force (mode kept)",
        ["law", "compile", "f.toml", "--out", "mine.json", "--force", "--quiet"],
        {"f.toml": FORMATION, "mine.json": "mine"}, expect="ok", modes={"mine.json": 0o640},
        after={"mine.json": {"mode": 0o640, "law": True}})  # fmt: skip
    add("law compile --out link --force (link kept)",
        ["law", "compile", "f.toml", "--out", "link.json", "--force", "--quiet"],
        {"f.toml": FORMATION, "target.json": "mine", "link.json": "->target.json"},
        expect="ok", modes={"target.json": 0o640},
        after={"link.json": {"link": "target.json"},
               "target.json": {"mode": 0o640, "law": True}})  # fmt: skip
    add(
        "law compile --out existing.json",
        ["law", "compile", "f.toml", "--out", "mine.json"],
        {"f.toml": FORMATION, "mine.json": "mine"},
        ["mine.json"],
    )
    add("law compile --out link", ["law", "compile", "f.toml", "--out", "link.json"],
        {"f.toml": FORMATION, "target.json": "mine", "link.json": "->target.json"},
        ["target.json", "link.json"])  # fmt: skip
    add(
        "law plot --out mine.png",
        ["law", "plot", "law.json", "--out", "mine.png"],
        {"mine.png": "mine"},
        ["mine.png"],
    )
    add(
        "law export-c into folder with user .c",
        ["law", "export-c", "law.json", "--out", "cu"],
        {"cu/formation_law.c": "mine"},
        ["cu/formation_law.c"],
    )
    add("simulate --out earlier run with notes.txt", ["simulate", "s.toml", "--out", "run"],
        {"s.toml": _scenario(), "run/.formation-mpc-run": "", "run/notes.txt": "mine"},
        ["run/notes.txt"], group="run")  # fmt: skip
    add(
        "simulate --out L (symlink)",
        ["simulate", "s.toml", "--out", "L"],
        {"s.toml": _scenario(), "Ldir/.formation-mpc-run": "", "L": "->Ldir"},
        ["L"],
        expect="ok",
        group="run",
        entries=["L", "Ldir", "law.json", "s.toml"],
    )
    add(
        "binary files in the law cache",
        ["simulate", "s.toml", "--out", "r2", "--json"],
        {"s.toml": _scenario()},
        expect="ok",
        group="run",
        corrupt_cache=True,  # after the run above: the same laws, every entry made binary
    )
    add("simulate --mcap over the user's file", ["simulate", "s.toml", "--out", "r", "--mcap",
        "mine.mcap"], {"s.toml": _scenario(), "mine.mcap": b"my data"}, ["mine.mcap"])  # fmt: skip
    add("onboard export-c into folder with user .c",
        ["onboard", "export-c", "default", "lead", "--out", "oc"],
        {"oc/fmpc_lead.c": "mine"}, ["oc/fmpc_lead.c"])  # fmt: skip
    add("vehicle --report over the user's file",
        ["vehicle", "lead", "--report", "mine.json", "--duration", "1", "--insecure"],
        {"mine.json": "mine"}, ["mine.json"])  # fmt: skip
    add("sweep --out onto a user's folder", ["sweep", "plan.toml", "--out", "mine", "--inline"],
        {"plan.toml": '[sweep]\nscenario = "default"\n[grid]\n"trajectory.alpha" = [0.7]\n',
         "mine/notes.txt": "mine"}, ["mine/notes.txt"])  # fmt: skip
    add(
        'Q = ["1","1","1"]',
        ["simulate", "qs.toml", "--out", "r1"],
        {"qs.toml": _scenario('[formation]\nQ = ["1", "1", "1"]\n')},
    )
    add(
        'input_max = ["0.3","0.3"]',
        ["simulate", "ims.toml", "--out", "r1"],
        {"ims.toml": _scenario('[formation]\ninput_max = ["0.3", "0.3"]\n')},
    )
    add("scenario Q = 1.0 (found by fuzzing)", ["simulate", "qf.toml", "--out", "r1"],
        {"qf.toml": _scenario("[formation]\nQ = 1.0\n")})  # fmt: skip
    add("law compile Q = true (found by fuzzing)", ["law", "compile", "qt.toml", "--out", "n.json"],
        {"qt.toml": FORMATION.replace("Q = [1.0, 1.0, 1.0]", "Q = true")})  # fmt: skip
    add("scenario key with a newline (found by fuzzing)", ["simulate", "kn.toml", "--out", "r1"],
        {"kn.toml": _scenario('[metrics]\n"a\\nb" = 1\n')})  # fmt: skip
    add("--prefix 'abc\\n'", ["law", "export-c", "law.json", "--out", "cp", "--prefix", "abc\n"])
    for how in ("version-true", "version-1.0", "digest", "overlap", "empty-region",
                "unbounded-region", "wrong-law"):  # fmt: skip
        add(f"law file {how}", ["law", "info", f"{how}.json"],
            {f"{how}.json": json.dumps(_law_edit(law, how))})  # fmt: skip
    add("law file without problem, --fallback qp",
        ["law", "eval", "nop.json", "--theta", "5,5,5", "--fallback", "qp"],
        {"nop.json": json.dumps(_law_edit(law, "no-problem"))})  # fmt: skip
    add("usage error (unknown option)", ["law", "info", "--bogus"])
    add(
        "huge value --theta 1e308",
        ["law", "eval", "law.json", "--theta", "1e308,1e308,1e308"],
        expect="ok",
    )
    return c


# --------------------------------------------------------------------------------------------
# Running the cases. Each case gets its own folder ``ROOT/<n>/w`` (with ``law.json``); the user
# files named in ``keep`` are compared byte for byte, with their mode and link target.

LIMIT_S = 30.0  # wall-clock limit per case
LIMIT_GB = 3.0  # address-space limit per process


def setup_root(root: Path) -> None:
    """The shared law file ``ROOT/law.json`` (the FORMATION settings, compiled by the CLI)."""
    (root / "f.toml").write_text(FORMATION)
    subprocess.run([sys.executable, "-c", "from formation_mpc.cli import main; main()", "law",
                    "compile", "f.toml", "--out", "law.json", "--quiet"], cwd=root, check=True,
                   capture_output=True, env=case_env(root))  # fmt: skip


def case_env(root: Path) -> dict[str, str]:
    return {**os.environ, "OPENBLAS_NUM_THREADS": "1", "MPLBACKEND": "Agg",
            "FORMATION_MPC_CACHE": str(root / "cache")}  # fmt: skip


def prepare(case: dict, root: Path, index: int) -> Path:
    """Create the case's folder and files; return the folder (the command's working folder)."""
    d = root / f"{index:03d}" / "w"
    d.mkdir(parents=True)
    shutil.copy(root / "law.json", d / "law.json")
    for rel, content in case["files"].items():
        p = d / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, str) and content.startswith("COPIES:"):
            law = json.loads((root / "law.json").read_text())
            blk = law["blocks"][0]
            blk["regions"] = blk["regions"][:1] * int(content[7:])
            blk.pop("tree", None)
            law.pop("content_sha256")
            p.write_text(json.dumps(law))
        elif isinstance(content, str) and content.startswith("SPARSE:"):
            with p.open("wb") as fh:
                fh.truncate(int(content[7:]))  # holes: no disk used
        elif isinstance(content, str) and content.startswith("->"):
            p.symlink_to(content[2:])
        else:
            (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
    for rel, mode in case.get("modes", {}).items():
        os.chmod(d / rel, mode)
    return d


def snapshot(d: Path, names: list[str]) -> dict[str, tuple[int, object] | None]:
    """Mode and content (a link: its target) of each named file; None if missing."""
    out: dict[str, tuple[int, object] | None] = {}
    for k in names:
        p = d / k
        if p.is_symlink():
            out[k] = (p.lstat().st_mode, os.readlink(p))
        elif p.exists():
            out[k] = (p.lstat().st_mode, p.read_bytes())
        else:
            out[k] = None
    return out


def _after_problems(case: dict, d: Path) -> list[str]:
    from formation_mpc.cli._out import is_law_file

    bad = []
    for rel, want in case.get("after", {}).items():
        p = d / rel
        if "link" in want and (not p.is_symlink() or os.readlink(p) != want["link"]):
            bad.append(f"{rel}: not a link to {want['link']}")
        if "mode" in want and (
            p.is_symlink() or not p.exists() or stat.S_IMODE(p.stat().st_mode) != want["mode"]
        ):
            bad.append(f"{rel}: mode is not {want['mode']:o}")
        if want.get("law") and not is_law_file(p):
            bad.append(f"{rel}: not a law file written by formation-mpc")
    if "entries" in case and sorted(x.name for x in d.iterdir()) != sorted(case["entries"]):
        bad.append(f"folder holds {sorted(x.name for x in d.iterdir())}")
    return bad


def classify(case: dict, d: Path, before: dict, code: int | str, out: str, err: str) -> dict:
    """The outcome of one case (module doc: ok, exit N, TRACEBACK, HANG, MEMORY, FILE LOST,
    BAD) with its full stderr lines."""
    lines = err.strip().splitlines()
    res = {"name": case["name"], "exit": code, "stderr": lines, "dir": str(d),
           "stdout": out.strip().splitlines()[-1:] or [""], "stdout_text": out}  # fmt: skip
    lost = [k for k, v in snapshot(d, list(before)).items() if v != before[k]]
    res["lost"] = lost
    res["after"] = _after_problems(case, d)
    if code == "HANG":
        kind, text = "HANG", "over the time limit"
    elif lost:
        kind, text = "FILE LOST", f"{lost[0]} changed"
    elif "Traceback" in err:
        last = lines[-1] if lines else ""
        kind, text = ("MEMORY" if "MemoryError" in last else "TRACEBACK"), last
    elif (isinstance(code, int) and code < 0) or code == "KILLED":
        kind, text = "MEMORY", f"killed ({code})"
    elif code == 0:
        kind, text = "ok", res["stdout"][0]
        if res["after"]:
            kind, text = "FILE LOST", res["after"][0]
    elif len(lines) != 1:
        kind, text = "BAD", f"exit {code}, {len(lines)} stderr lines: {lines[:1]}"
    else:
        kind, text = f"exit {code}", lines[0]
    res["kind"], res["text"] = kind, text
    return res


def _limit(memory: int) -> None:
    resource.setrlimit(resource.RLIMIT_AS, (memory, memory))


def run_case(case: dict, root: Path, index: int, timeout: float, memory: int) -> dict:
    """One case in its own ``formation-mpc`` process (``python fuzz/cases.py``)."""
    d = prepare(case, root, index)
    before = snapshot(d, case["keep"])
    if case.get("corrupt_cache"):
        _corrupt_cache(root / "cache")
    exe = [sys.executable, "-c", "import sys; sys.argv[0] = 'formation-mpc'; "
           "from formation_mpc.cli import main; main()"]  # fmt: skip
    t0 = time.perf_counter()
    try:
        done = subprocess.run(exe + case["argv"], cwd=d, capture_output=True, text=True,
                              timeout=timeout, env=case_env(root),
                              preexec_fn=lambda: _limit(memory))  # fmt: skip
        code: int | str = done.returncode
        out, err = done.stdout, done.stderr
    except subprocess.TimeoutExpired:
        code, out, err = "HANG", "", ""
    res = classify(case, d, before, code, out, err)
    res["seconds"] = time.perf_counter() - t0
    return res


def _corrupt_cache(cache: Path) -> None:
    for p in sorted(cache.glob("law-*.json")):
        p.write_bytes(b"\xff\xfe\x00\x81binary")


class _Hang(BaseException):
    """Raised by the alarm in a worker (a BaseException: the CLI's handler does not catch it)."""


def _worker(spec_path: str) -> None:
    """Run a group's cases in this one process, each through ``formation_mpc.cli.main`` with
    its own working folder, stdout/stderr (file descriptors) and a wall-clock alarm; append one
    JSON line per case to the spec's results file."""
    import signal
    import traceback

    from formation_mpc.cli import main as cli_main

    spec = json.loads(Path(spec_path).read_text())

    def alarm(*_: object) -> None:
        raise _Hang

    signal.signal(signal.SIGALRM, alarm)
    saved = os.dup(1), os.dup(2)
    for job in spec["jobs"]:
        if job.get("corrupt_cache"):
            _corrupt_cache(Path(spec["root"]) / "cache")
        os.chdir(job["dir"])
        cap = {k: os.open(job[k], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
               for k in ("out", "err")}  # fmt: skip
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(cap["out"], 1)
        os.dup2(cap["err"], 2)
        sys.argv = ["formation-mpc", *job["argv"]]
        t0 = time.perf_counter()
        code: int | str = 0
        signal.setitimer(signal.ITIMER_REAL, spec["timeout"])
        try:
            cli_main()
        except SystemExit as done:
            code = done.code if isinstance(done.code, int) else (0 if done.code is None else 1)
        except _Hang:
            code = "HANG"
        except BaseException:  # what the real process would print as a traceback
            traceback.print_exc()
            code = 1
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in cap.values():
                os.close(fd)
        with open(spec["results"], "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"i": job["i"], "exit": code,
                                 "seconds": time.perf_counter() - t0}) + "\n")  # fmt: skip


def run_groups(cases: list[dict], root: Path, timeout: float = LIMIT_S,
               memory_gb: float = LIMIT_GB) -> list[dict]:  # fmt: skip
    """Run ``cases`` with one worker process per ``group``, the workers in parallel, each under
    ``memory_gb`` of address space and ``timeout`` s per case; a case whose worker died or ran
    out of time is a HANG (or MEMORY if the worker was killed by a signal)."""
    groups: dict[str, list[int]] = {}
    dirs, befores = {}, {}
    for i, case in enumerate(cases):
        groups.setdefault(case["group"], []).append(i)
        dirs[i] = prepare(case, root, i)
        befores[i] = snapshot(dirs[i], case["keep"])
    procs = []
    mem = int(memory_gb * 2**30)

    def limit() -> None:
        _limit(mem)

    for g, idx in groups.items():
        jobs = [{"i": i, "dir": str(dirs[i]), "argv": cases[i]["argv"],
                 "corrupt_cache": bool(cases[i].get("corrupt_cache")),
                 "out": str(root / f"{i:03d}" / "stdout"),
                 "err": str(root / f"{i:03d}" / "stderr")} for i in idx]  # fmt: skip
        spec = {"root": str(root), "jobs": jobs, "timeout": timeout,
                "results": str(root / f"results-{g}.jsonl")}  # fmt: skip
        (root / f"spec-{g}.json").write_text(json.dumps(spec))
        spec_path = str(root / f"spec-{g}.json")
        proc = subprocess.Popen([sys.executable, __file__, "--worker", spec_path],
                                cwd=root, env=case_env(root), stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, preexec_fn=limit)  # fmt: skip
        procs.append((g, proc, len(idx)))
    worker_status = {}
    for g, proc, n in procs:
        try:
            _, tail = proc.communicate(timeout=timeout * n + 30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, tail = proc.communicate()
        worker_status[g] = (proc.returncode, tail.decode(errors="replace")[-2000:])
    codes: dict[int, tuple[int | str, float]] = {}
    for g in groups:
        path = root / f"results-{g}.jsonl"
        for line in path.read_text().splitlines() if path.exists() else []:
            r = json.loads(line)
            codes[r["i"]] = (r["exit"], r["seconds"])
    results = []
    for i, case in enumerate(cases):
        code, seconds = codes.get(i, ("KILLED" if worker_status[case["group"]][0] else "HANG",
                                      float("nan")))  # fmt: skip
        base = root / f"{i:03d}"
        out = (base / "stdout").read_text(errors="replace") if (base / "stdout").exists() else ""
        err = (base / "stderr").read_text(errors="replace") if (base / "stderr").exists() else ""
        res = classify(case, dirs[i], befores[i], code, out, err)
        res["seconds"] = seconds
        res["worker"] = worker_status[case["group"]]
        results.append(res)
    return results


FAILING = ("HANG", "TRACEBACK", "MEMORY", "FILE LOST", "BAD")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--timeout", type=float, default=LIMIT_S)
    ap.add_argument("--memory", type=float, default=LIMIT_GB, help="GB")
    ap.add_argument("--only", default="")
    ap.add_argument("--grouped", action="store_true", help="one process per group (faster)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args.worker)
        return 0
    root = Path(tempfile.mkdtemp(prefix="fmpc-cases-"))
    setup_root(root)
    cases = [c for c in build_cases(root) if args.only in c["name"]]
    if args.grouped:
        results = run_groups(cases, root, args.timeout, args.memory)
    else:
        results = [run_case(c, root, i, args.timeout, int(args.memory * 2**30))
                   for i, c in enumerate(cases)]  # fmt: skip
    bad = 0
    for r in results:
        bad += r["kind"] in FAILING
        text = r["text"][:110].replace("|", "/")
        print(f"| {r['name']} | {r['kind']} | {r['seconds']:.1f} s | {text} |", flush=True)
    shutil.rmtree(root, ignore_errors=True)
    print(f"{len(cases)} cases, {bad} failing")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())

"""What a process's start-up checks of its keys cost (docs/security.md, "Keys").

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_startup_checks.py [--repeats 9]

Each repeat is a fresh interpreter that first imports what a runtime process has loaded anyway
(numpy, zenoh, typer, the Zenoh configuration), then times one identity's checks —
``load_keyring`` (modes, identity, 32-byte keys) and ``tls_files`` (modes, the certificate's CN,
its CA signature and dates, the key matching it), imports included — against the time of
importing ``cryptography.x509`` alone in the same kind of interpreter (the peer the DER walker
replaced). Medians over the repeats.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from formation_mpc.runtime.keys import init_keys

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import results_text

PRE = "import numpy, zenoh, typer, formation_mpc.runtime.zenoh_config\nimport time, sys\n"
CHECKS = (
    "t = time.perf_counter()\n"
    "from formation_mpc.onboard.auth import load_keyring\n"
    "from formation_mpc.runtime.keys import tls_files\n"
    "load_keyring(sys.argv[1], 'v1'); tls_files(sys.argv[1], 'v1')\n"
    "print(time.perf_counter() - t)\n"
)
X509 = "t = time.perf_counter()\nimport cryptography.x509\nprint(time.perf_counter() - t)\n"


def timed(code: str, keys: Path) -> float:
    """Seconds the timed part of ``code`` took in a fresh interpreter."""
    return float(subprocess.check_output([sys.executable, "-c", PRE + code, str(keys)]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="fmpc-checks-") as tmp:
        keys = Path(tmp) / "keys"
        init_keys(keys, ["v1", "v2"])
        checks, x509 = [], []
        for _ in range(args.repeats):  # in turn, so the machine's load hits both alike
            checks.append(timed(CHECKS, keys))
            x509.append(timed(X509, keys))
    med_c, med_x = statistics.median(checks), statistics.median(x509)
    body = [
        "| what | median [ms] | min / max [ms] |",
        "|---|---:|---|",
        f"| the start-up checks of one identity | {1e3 * med_c:.1f} "
        f"| {1e3 * min(checks):.1f} / {1e3 * max(checks):.1f} |",
        f"| `import cryptography.x509` alone | {1e3 * med_x:.1f} "
        f"| {1e3 * min(x509):.1f} / {1e3 * max(x509):.1f} |",
        "",
        f"Ratio checks / x509 import: {med_c / med_x:.2f}.",
    ]
    print("\n".join(body))
    text = results_text(
        "Start-up checks of a process's keys", f"{args.repeats} repeats each; ", body
    )
    if args.out is not None:
        args.out.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

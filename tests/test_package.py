"""The package's house rules, checked on the code: the public names, imports only downwards,
no module over 500 lines, nothing below the CLI and the runtime reading scenario files."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import formation_mpc

SRC = Path(formation_mpc.__file__).parent

# Layers, bottom first: a module may import its own layer or a lower one, never a higher one.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("errors", "files", "vehicle"),
    ("explicit", "plant"),
    ("trajectory",),
    ("onboard",),
    ("formation",),
    ("scheme",),
    ("simulation", "runtime"),
    ("scenario",),
    ("plots", "logs"),
    ("sweep",),
    ("cli",),
)


def _layer(module: str) -> int:
    part = module.split(".")[1] if module.count(".") else ""
    for rank, names in enumerate(LAYERS):
        if part in names:
            return rank
    raise AssertionError(f"{module}: no layer")


def _modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC.parent).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        if len(parts) > 1:
            out.append((".".join(parts), path))
    return out


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
        elif isinstance(node, ast.Import):
            names.extend(a.name for a in node.names)
    return [n for n in names if n.startswith("formation_mpc.")]


def test_imports_run_only_downwards() -> None:
    wrong = [
        f"{mod} imports {dep}"
        for mod, path in _modules()
        for dep in _imports(path)
        if _layer(dep) > _layer(mod)
    ]
    assert wrong == []


def test_no_module_over_500_lines() -> None:
    long = {
        mod: n
        for mod, path in _modules()
        if (n := len(path.read_text(encoding="utf-8").splitlines())) > 500
    }
    assert long == {}


@pytest.mark.parametrize("name", sorted(formation_mpc._NAMES))
def test_public_names_resolve(name: str) -> None:
    value = getattr(formation_mpc, name)
    assert getattr(value, "__name__", name) == name


def test_top_level_import_is_light() -> None:
    heavy = ("scipy", "daqp", "pydantic", "matplotlib", "zenoh")
    code = (
        f"import sys, formation_mpc; print(sorted(m for m in sys.modules if m.startswith({heavy})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"

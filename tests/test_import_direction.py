"""Imports point down the layers (DESIGN section 2, docs/architecture.md); every import counts, also one
inside a function.

schemas imports no project package; the core runtime imports schemas only; the services import nothing from
training/ or the world; scoring does not import the world; nothing outside tests/ imports tests/.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("schemas", "runtime", "perception", "slow_guidance", "fast_planner", "world", "scoring", "datasources",
           "training", "deploy", "tests")
# layer -> the project packages it may import (besides itself). The tools wing and the CLI may import all.
ALLOWED: dict[str, set[str]] = {
    "schemas": set(),
    "runtime": {"schemas"},  # the core runtime (runtime/ without runtime/tools/ and runtime/cli.py)
    "perception": {"schemas"},
    "slow_guidance": {"schemas", "runtime", "perception"},
    "fast_planner": {"schemas", "runtime", "perception"},
    "scoring": {"schemas"},
    "world": {"schemas", "runtime", "scoring"},
    "datasources": {"schemas", "runtime", "scoring", "world"},  # adapters of outside datasets, beside world/
    "training": {"schemas", "runtime", "perception", "slow_guidance", "fast_planner", "world", "scoring",
                 "datasources"},
    "runtime.tools": set(PROJECT) - {"tests"},
    "runtime.cli": set(PROJECT) - {"tests"},
    "deploy": set(),
}


def layer_of(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts
    if parts[0] == "runtime" and len(parts) > 1 and parts[1] in ("tools", "cli"):
        return f"runtime.{parts[1]}"
    return parts[0]


def imported_packages(path: Path) -> list[tuple[int, str]]:
    """(line, top-level project package) of every absolute import in the file, at any depth."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            names = [node.module]
        for name in names:
            top = name.split(".")[0]
            if top == "runtime" and name.split(".")[1:2] in (["tools"], ["cli"]):
                top = f"runtime.{name.split('.')[1]}"
            if top.split(".")[0] in PROJECT:
                out.append((node.lineno, top))
    return out


def product_files() -> list[Path]:
    return sorted(p for pkg in ALLOWED if "." not in pkg for p in (ROOT / pkg).rglob("*.py"))


def test_every_product_file_has_a_layer() -> None:
    assert product_files(), "no source files found"
    assert {layer_of(p) for p in product_files()} <= set(ALLOWED)


@pytest.mark.parametrize("path", product_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_point_down(path: Path) -> None:
    layer = layer_of(path)
    own = {layer, layer.split(".")[0]} if layer != "runtime" else {"runtime"}
    bad = []
    for line, pkg in imported_packages(path):
        if pkg in own and not (layer == "runtime" and pkg.startswith("runtime.")):
            continue
        if pkg not in ALLOWED[layer]:
            bad.append(f"{path.relative_to(ROOT)}:{line} ({layer}) imports {pkg}")
    assert not bad, "imports pointing up the layers:\n" + "\n".join(bad)


def test_the_checker_sees_a_violation(tmp_path: Path) -> None:
    """A core file that imports a service inside a function is caught (the test can fail)."""
    f = tmp_path / "x.py"
    f.write_text("def f():\n    from fast_planner.step import plan_frame\n    import tests.procs\n")
    assert [pkg for _, pkg in imported_packages(f)] == ["fast_planner", "tests"]

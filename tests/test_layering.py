"""The dependency direction of docs/architecture.md, read off every module's imports (top level and
inside functions): base knows nothing of evmap, data knows no map, the map knows no network, only
the application layer knows the application, and the lab is imported by no product code."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("base", "datasets", "mapping", "perception", "tools")
#: package → the evmap packages it may import (besides itself)
ALLOWED = {
    "base": set(),
    "datasets": {"base"},
    "mapping": {"base"},
    "perception": {"base", "datasets", "mapping"},
    "tools": {"base", "datasets", "mapping", "perception"},
}


def module_name(path: Path, root: Path = REPO) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return "evmap." + ".".join(parts)


def imports_of(path: Path, root: Path = REPO) -> set[str]:
    """Every ``evmap.…`` module ``path`` imports, relative imports resolved."""
    here = module_name(path, root).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("evmap."))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.startswith("evmap."):
                out.add(mod)
                out.update(f"{mod}.{a.name}" for a in node.names)
    return out


def product_modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py"))


#: the commands over the lab: map-eval runs its experiments, map-bench its benchmarks, map-train
#: fits the map calibration on labelled frames with map-eval semantic's scorer
LAB_COMMANDS = ("evmap.tools.cli.evaluate", "evmap.tools.cli.bench", "evmap.tools.cli.train")


def breaks(paths: list[Path], root: Path = REPO) -> list[str]:
    """``module → imported`` pairs that break :data:`ALLOWED` or import the lab from outside it."""
    bad = []
    for path in paths:
        me = module_name(path, root)
        pkg = me.split(".")[1]
        for mod in sorted(imports_of(path, root)):
            other = mod.split(".")[1]
            if other != pkg and other not in ALLOWED[pkg]:
                bad.append(f"{me} → {mod}")
            lab_side = me.startswith("evmap.tools.lab") or me in LAB_COMMANDS
            if mod.startswith("evmap.tools.lab") and not lab_side:
                bad.append(f"{me} → {mod} (the lab)")
    return bad


def test_no_module_breaks_the_dependency_direction():
    assert breaks(product_modules()) == []


def test_config_imports_no_other_tools_module():
    """The config is read by every command and imports none of them (no cycle with the loader)."""
    mods = {m for m in imports_of(REPO / "tools" / "config.py") if m.startswith("evmap.tools")}
    assert mods == set()


@pytest.mark.parametrize(
    "pkg, line",
    [
        ("datasets", "from evmap.mapping.map_files import MapFileError\n"),
        ("mapping", "def f():\n    from ..perception import alpha_net\n"),
        ("perception", "from evmap.tools.config import AUTO\n"),
        ("tools", "from .lab import plots\n"),
    ],
)
def test_the_check_finds_a_planted_break(tmp_path, pkg, line):
    (tmp_path / pkg).mkdir()
    planted = tmp_path / pkg / "planted.py"
    planted.write_text(line)
    found = breaks([planted], tmp_path)
    assert found and all(b.startswith(f"evmap.{pkg}.planted → ") for b in found)

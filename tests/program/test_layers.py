"""The layering of DESIGN.md, enforced: certificates < guard < sim.vehicle, sim.agents < sim.program.

Every module's imports (top-level and inside functions) are read with ``ast``; an import of a
higher layer, or any loading of modules by name (importlib.import_module, __import__), fails.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: layer of a package prefix -> rank; a module may import ranks <= its own.
RANKS = {"certificates": 0, "guard": 1, "sim.vehicle": 2, "sim.agents": 2, "sim.program": 3, "sim": 3}
#: Stand-ins are peers only of themselves: sim.vehicle and sim.agents do not import each other.
PEERS_FORBIDDEN = {("sim.vehicle", "sim.agents"), ("sim.agents", "sim.vehicle")}


def layer(module: str) -> str | None:
    for prefix in sorted(RANKS, key=len, reverse=True):
        if module == prefix or module.startswith(prefix + "."):
            return prefix
    return None


def modules() -> list[tuple[str, Path]]:
    out = []
    for pkg in ("certificates", "guard", "sim"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out.append((".".join(parts), path))
    return out


def imports(path: Path, module: str) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found = []
    pkg = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            found.append((name, node.lineno))
            found += [(f"{name}.{a.name}", node.lineno) for a in node.names if layer(f"{name}.{a.name}")]
    return found


ALL = modules()


def test_the_packages_are_found() -> None:
    names = {m for m, _ in ALL}
    assert {"guard.supervisor", "guard.process", "sim.program.cli", "sim.vehicle.vehicle", "sim.agents.cli"} <= names


@pytest.mark.parametrize(("module", "path"), ALL, ids=[m for m, _ in ALL])
def test_no_module_imports_a_layer_above_its_own(module: str, path: Path) -> None:
    own = layer(module)
    assert own is not None
    for name, line in imports(path, module):
        other = layer(name)
        if other is None:
            continue
        assert RANKS[other] <= RANKS[own], f"{path.name}:{line}: {module} ({own}) imports {name} ({other})"
        assert (own, other) not in PEERS_FORBIDDEN, f"{path.name}:{line}: stand-ins {own} and {other} are separate"


@pytest.mark.parametrize(("module", "path"), ALL, ids=[m for m, _ in ALL])
def test_no_module_loads_modules_by_name(module: str, path: Path) -> None:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr == "import_module":
            pytest.fail(f"{module}:{node.lineno} loads a module by name (importlib.import_module)")
        if isinstance(node, ast.Name) and node.id == "__import__":
            pytest.fail(f"{module}:{node.lineno} loads a module by name (__import__)")


def test_the_checker_catches_an_upward_import(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from sim.program import demo\n", encoding="utf-8")
    names = [n for n, _ in imports(bad, "guard.bad")]
    assert "sim.program" in names and RANKS[layer("sim.program") or ""] > RANKS["guard"]

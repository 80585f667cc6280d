"""The layering of DESIGN.md, enforced: certificates < guard < sim.vehicle, sim.agents < sim.program,
and inside guard its rooms by job: ports (the values that cross boundaries) < decide (the pure core)
< trust < vehicle, ai < log < view < run (the process and its command line).

Every module's imports (top-level, inside functions and under TYPE_CHECKING) are read with ``ast``;
an import of a higher layer, an import circle between modules, or any loading of modules by name
(importlib.import_module, __import__), fails.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: layer of a package prefix -> rank; a module may import ranks <= its own. ``guard`` itself (its
#: ``__init__``, the Supervisor API of DESIGN.md) is a facade over the core: nothing inside guard uses it.
RANKS = {
    "certificates": 0,
    "guard.ports": 1,
    "guard.decide": 2,
    "guard.trust": 3,
    "guard.vehicle": 4,
    "guard.ai": 4,
    "guard.log": 5,
    "guard.view": 6,
    "guard.run": 7,
    "guard": 7,
    "sim.vehicle": 8,
    "sim.agents": 8,
    "sim.program": 9,
    "sim": 9,
}
#: Peers that do not import each other: the two stand-ins, and the vehicle and AI sides of the guard.
PEERS_FORBIDDEN = {
    ("sim.vehicle", "sim.agents"),
    ("sim.agents", "sim.vehicle"),
    ("guard.vehicle", "guard.ai"),
    ("guard.ai", "guard.vehicle"),
}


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
    assert {"guard.decide.supervisor", "guard.run.process", "sim.program.cli", "sim.vehicle.vehicle"} <= names
    assert {layer(m) for m in names if m.startswith("guard.")} == {p for p in RANKS if p.startswith("guard.")}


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


def _module_graph() -> dict[str, set[str]]:
    names = {m for m, _ in ALL}
    graph: dict[str, set[str]] = {m: set() for m in names}
    for module, path in ALL:
        for name, _ in imports(path, module):
            if name in names and name != module and not module.startswith(name + "."):
                graph[module].add(name)
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every import circle found by a depth-first walk (each as the modules along it)."""
    state: dict[str, int] = {}
    path: list[str] = []
    found: list[list[str]] = []

    def walk(u: str) -> None:
        state[u] = 1
        path.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                found.append([*path[path.index(v) :], v])
            elif v not in state:
                walk(v)
        path.pop()
        state[u] = 2

    for u in sorted(graph):
        if u not in state:
            walk(u)
    return found


def test_no_import_circles() -> None:
    assert circles(_module_graph()) == []


def test_the_circle_finder_finds_one() -> None:
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c", "a"]]


def test_the_checker_catches_an_upward_import(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from sim.program import demo\n", encoding="utf-8")
    names = [n for n, _ in imports(bad, "guard.bad")]
    assert "sim.program" in names and RANKS[layer("sim.program") or ""] > RANKS["guard"]
    inner = tmp_path / "inner.py"
    inner.write_text("from guard.run.process import GuardProcess\n", encoding="utf-8")
    names = [n for n, _ in imports(inner, "guard.decide.inner")]
    assert RANKS[layer(names[0]) or ""] > RANKS["guard.decide"]

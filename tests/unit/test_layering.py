"""The layers depend only downward: common/ <- services/<stage>/ <- rws/ (read from the imports with ast).

- common/ is the ground floor: it imports nothing from services/ or rws/;
- services import nothing from rws/, and no two stages import each other, directly or around a circle;
- a stage's logic modules do not import Zenoh: only its service.py (the wiring) talks to the network.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def imported_modules(path: Path) -> set[str]:
    """Every module a file imports, at any depth (function-level imports count too)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
    return found


def python_files(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def top(module: str) -> str:
    return module.split(".")[0]


def stage_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "services" and len(parts) > 1 else None


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed graph ``edges`` as a list of nodes, or None."""
    state: dict[str, int] = {}   # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(edges):
        if start not in state and (cycle := visit(start)):
            return cycle
    return None


def test_the_cycle_finder_finds_a_circle_and_passes_a_chain():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_the_import_reader_sees_imports_inside_functions(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("import os\n\ndef f():\n    from services.grapher import builder\n")
    assert imported_modules(source) == {"os", "services.grapher"}


@pytest.mark.parametrize("path", python_files("common"), ids=lambda p: str(p.relative_to(ROOT)))
def test_common_imports_nothing_above_it(path):
    upward = sorted(m for m in imported_modules(path) if top(m) in ("services", "rws"))
    assert not upward, f"{path.relative_to(ROOT)} imports {upward}: common/ is the ground floor"


@pytest.mark.parametrize("path", python_files("services"), ids=lambda p: str(p.relative_to(ROOT)))
def test_services_do_not_import_the_application(path):
    upward = sorted(m for m in imported_modules(path) if top(m) == "rws")
    assert not upward, f"{path.relative_to(ROOT)} imports {upward}: rws/ sits above the services"


def test_no_two_stages_import_each_other_around_a_circle():
    edges: dict[str, set[str]] = {}
    for path in python_files("services"):
        stage = path.relative_to(ROOT / "services").parts[0]
        edges.setdefault(stage, set()).update(
            s for m in imported_modules(path) if (s := stage_of(m)) is not None and s != stage)
    assert find_cycle(edges) is None, f"stages import each other in a circle: {' -> '.join(find_cycle(edges))}"


@pytest.mark.parametrize("path", [p for p in python_files("services") if p.name not in ("service.py", "__main__.py")],
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_stage_logic_does_not_touch_the_network(path):
    assert not any(top(m) == "zenoh" for m in imported_modules(path)), \
        f"{path.relative_to(ROOT)} imports zenoh: only a stage's service.py is wiring"

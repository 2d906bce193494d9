"""The package map of docs/architecture.md, checked on the source: who may import whom.

Every import counts, the lazy ones inside functions too (they are still dependencies). The rules:
no cycles between modules; ``render`` imports no SUMO and no torch; the model imports no
simulator; a stage never imports a later one.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("risk_plugin", "render", "sumo_nets")
# Each room and the rooms it may import (besides itself and the foundation modules).
FOUNDATION = {"risk_plugin", "risk_plugin.errors", "risk_plugin.config", "risk_plugin.files", "risk_plugin.plots"}
MAY_IMPORT = {
    "render": set(),
    "sumo_nets": set(),
    "risk_plugin.sim": {"render", "sumo_nets"},
    "risk_plugin.data": {"render", "sumo_nets", "risk_plugin.sim"},
    "risk_plugin.model": set(),
    "risk_plugin.learn": {"risk_plugin.data", "risk_plugin.model", "risk_plugin.sim"},
    "risk_plugin.plugin": {"render", "sumo_nets", "risk_plugin.sim", "risk_plugin.data", "risk_plugin.model"},
    "risk_plugin.judge": {"render", "sumo_nets", "risk_plugin.sim", "risk_plugin.data", "risk_plugin.model",
                          "risk_plugin.plugin"},
    "risk_plugin.bench": {"render", "sumo_nets", "risk_plugin.sim", "risk_plugin.data", "risk_plugin.model",
                          "risk_plugin.learn", "risk_plugin.plugin"},
    "risk_plugin.cli": {"render", "sumo_nets", "risk_plugin.sim", "risk_plugin.data", "risk_plugin.model",
                        "risk_plugin.learn", "risk_plugin.plugin", "risk_plugin.judge", "risk_plugin.bench"},
}
SIMULATORS = ("libsumo", "traci", "sumolib", "sumo", "pybullet", "render")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Absolute names of every module ``path`` imports (relative imports resolved)."""
    me = _module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)  # `from pkg import module`
    return out


def _graph() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    modules = {_module_name(p): p for p in files}
    return {m: {i for i in _imports(p) if i in modules and i != m} for m, p in modules.items()}


def _room(module: str) -> str:
    if module in FOUNDATION:
        return "foundation"
    for room in sorted(MAY_IMPORT, key=len, reverse=True):
        if module == room or module.startswith(room + "."):
            return room
    raise AssertionError(f"module {module} belongs to no room of the package map; add it to docs/architecture.md")


def test_every_module_has_a_room_and_imports_only_what_its_room_may():
    bad = []
    for module, deps in _graph().items():
        room = _room(module)
        allowed = set() if room == "foundation" else MAY_IMPORT[room]
        for dep in deps:
            dep_room = _room(dep)
            if dep_room in ("foundation", room) or dep_room in allowed:
                continue
            if room == "foundation" and dep_room == "foundation":
                continue
            bad.append(f"{module} ({room}) imports {dep} ({dep_room})")
    assert not bad, "\n".join(sorted(bad))


def test_no_import_cycles():
    graph = _graph()
    # Package __init__ modules are containers; an edge to one is an edge to nothing.
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(m: str, stack: list[str]) -> bool:
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycle.extend([*stack[stack.index(d):], d] if d in stack else [m, d])
                return True
            if d not in state and visit(d, [*stack, d]):
                return True
        state[m] = 2
        return False

    for m in sorted(graph):
        if m not in state and visit(m, [m]):
            break
    assert not cycle, " -> ".join(cycle)


@pytest.mark.parametrize("room, forbidden", [
    ("render", ("libsumo", "traci", "sumolib", "sumo", "torch", "risk_plugin")),
    ("risk_plugin.model", SIMULATORS),
])
def test_rooms_that_must_not_touch_a_simulator_or_torch(room, forbidden):
    files = [p for p in (ROOT / room.replace(".", "/")).rglob("*.py")]
    assert files
    bad = sorted(f"{_module_name(p)} imports {i}" for p in files for i in _imports(p)
                 if i.split(".")[0] in forbidden or i in forbidden)
    assert not bad, "\n".join(bad)


def test_the_import_scanner_sees_lazy_imports():
    """The checker itself: the plugin listener imports the uncertainty summary inside a method."""
    found = _imports(ROOT / "risk_plugin" / "plugin" / "listener.py")
    assert {"risk_plugin.model.uncertainty", "risk_plugin.model.uncertainty.summarize", "traci.step"} <= found
    assert "risk_plugin.model.uncertainty" in _graph()["risk_plugin.plugin.listener"]

"""The rooms' import rules (docs/architecture.md, "Rooms and who may import whom"), and
no import circle among the project's modules — run-time imports, module level or
inside functions; imports only for type checking (``if TYPE_CHECKING:``) don't count."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("plant", "firmware_py", "bus", "host_pc", "hil_tests", "lucy_hil")
#: room -> the project modules (prefixes) it may import besides its own and lucy_hil.
ALLOWED: dict[str, tuple[str, ...]] = {
    "lucy_hil": (),
    "plant": (),
    # the firmware sees the word map, the DPRAM chip and its parameters (what it shares
    # with the bus), nothing of the host or the plant
    "firmware_py": ("bus.regmap", "bus.dpram", "bus.params"),
    "bus": (),
    # the host's nominal model of the robot is pure model code from plant
    "host_pc": ("bus", "plant.params", "plant.mechanics", "plant.joints", "plant.muscle"),
    "hil_tests": ("plant", "firmware_py", "bus", "host_pc"),
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST, module: str, is_package: bool, known: set[str],
             ) -> Iterator[str]:
    """Every module a run-time import of ``tree`` names (absolute, dotted): ``from p
    import m`` names the module ``p.m`` when there is one, else ``p``."""
    def walk(node: ast.AST) -> Iterator[ast.AST]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                yield from (n for c in child.orelse for n in [c, *walk(c)])
                continue
            yield child
            yield from walk(child)

    for node in walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            names = [f"{prefix}.{a.name}" for a in node.names]
            submodules = [n for n in names if n in known]
            yield from submodules if submodules else [prefix]


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        tree = ast.parse(path.read_text(), str(path))
        targets = {t for t in _imports(tree, name, path.name == "__init__.py", set(mods))
                   if t in mods}
        graph[name] = targets - {name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circle_among_the_projects_modules() -> None:
    assert _cycles(_graph()) == []


def test_the_cycle_finder_finds_a_circle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


@pytest.mark.parametrize("room", list(ALLOWED))
def test_each_room_imports_only_what_it_may(room: str) -> None:
    bad = []
    for module, targets in _graph().items():
        if module.split(".")[0] != room:
            continue
        for t in targets:
            top = t.split(".")[0]
            if top in (room, "lucy_hil"):
                continue
            if not any(t == a or t.startswith(a + ".") for a in ALLOWED[room]):
                bad.append(f"{module} imports {t}")
    assert bad == []

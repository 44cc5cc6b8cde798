"""The walls between the rooms (docs/architecture.md): no module of mocapd is in an import cycle, function-level and
type-checking imports included, and no two packages import each other. The layers themselves are import-linter's
contract in pyproject.toml, checked by .ci/run; this test checks what a layers contract does not: the cycles
inside one layer, and within one package."""

from __future__ import annotations

import itertools

import grimp
import pytest

ROOTS = ("mocapd.daemon", "mocapd.drivers", "mocapd.sim")
BY_DESIGN = {frozenset({"mocapd.daemon", "mocapd.drivers"}), frozenset({"mocapd.daemon", "mocapd.sim"})}
"""The three installed packages as wholes: daemon/ holds the layers below the drivers and the simulator (core, rig,
stages, ...) and those above them (service, cli), as docs/architecture.md draws them."""


@pytest.fixture(scope="module")
def graph() -> grimp.ImportGraph:
    return grimp.build_graph(*ROOTS)


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []
    counter = itertools.count()

    def visit(v: str) -> None:
        index[v] = low[v] = next(counter)
        stack.append(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle_and_only_one():
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"d"}}
    assert cycles(edges) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_is_in_an_import_cycle(graph):
    edges = {m: set(graph.find_modules_directly_imported_by(m)) for m in graph.modules}
    assert cycles(edges) == []


def test_no_two_packages_of_one_parent_import_each_other(graph):
    """Siblings (two children of one package) do not import each other, through any of their modules."""
    imports: set[tuple[str, str]] = set()
    for module in graph.modules:
        for imported in graph.find_modules_directly_imported_by(module):
            a, b = module.split("."), imported.split(".")
            common = next((k for k, (x, y) in enumerate(zip(a, b)) if x != y), None)
            if common is None or common >= min(len(a), len(b)):
                continue
            sides = (".".join(a[: common + 1]), ".".join(b[: common + 1]))
            imports.add(sides)
    mutual = sorted(
        tuple(sorted(pair))
        for pair in imports
        if pair[::-1] in imports and pair[0] < pair[1] and frozenset(pair) not in BY_DESIGN
    )
    assert mutual == []

"""The layout's import rules, read from the source with ast (imports inside functions count,
imports under ``if TYPE_CHECKING:`` do not).

- no import cycle between modules;
- ``master`` and ``slave`` never import each other; ``common`` and ``netem`` import neither
  (a side's pieces reach the shared code through ``common.parts``);
- the lower rooms of ``common`` stay below: ``plant``, ``control`` and ``wire`` import only
  the base modules (errors, jit, dataclass_io, seeds, quantiles, kinds) and what is below them;
  nothing but the tools imports ``common.tools``;
- no module branches on a kind's name (``kind == "wave"``) but the kind's own module: the rest
  asks the kind (``common.kinds``).
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "master", "slave", "netem")
BASE = {"common.errors", "common.jit", "common.dataclass_io", "common.seeds", "common.quantiles", "common.kinds"}
# room -> the modules (prefixes) it may import from the project besides BASE and itself
BELOW = {
    "common.plant": (),
    "common.control": ("common.plant",),
    "common.wire": (),
    "common.metrics": (),
}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def imports_of(path: Path, name: str, modules: set[str]) -> set[str]:
    """The project modules that module ``name`` (file ``path``) imports, anywhere in it."""
    is_pkg = path.name == "__init__.py"
    tree = ast.parse(path.read_text(), str(path))
    typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If)
                   and ast.unparse(block.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING")
                   for stmt in block.body for n in ast.walk(stmt)}
    out = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:  # annotations only: no import at run time
            continue
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative import
                anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                anchor = anchor[:len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            # `from pkg import mod` imports the module pkg.mod; `from mod import name`, mod
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:  # `import a.b.c` of a name inside a module
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def import_graph() -> dict[str, set[str]]:
    mods = project_modules()
    names = set(mods)
    return {name: imports_of(path, name, names) for name, path in mods.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle (its modules in order, first repeated at the end), or None."""
    colour = dict.fromkeys(graph, 0)  # 0 new, 1 on the stack, 2 done
    stack: list[str] = []

    def visit(n: str):
        colour[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if colour.get(m, 2) == 1:
                return stack[stack.index(m):] + [m]
            if colour.get(m) == 0:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        colour[n] = 2
        return None

    for n in sorted(graph):
        if colour[n] == 0:
            found = visit(n)
            if found:
                return found
    return None


def violations(graph: dict[str, set[str]]) -> list[str]:
    """Every import that breaks a rule of the module docstring, as 'a -> b: why'."""
    def room(mod: str) -> str:
        return mod.split(".")[0]

    def under(mod: str, prefix: str) -> bool:
        return mod == prefix or mod.startswith(prefix + ".")

    bad = []
    for a, targets in sorted(graph.items()):
        for b in sorted(targets):
            if {room(a), room(b)} == {"master", "slave"}:
                bad.append(f"{a} -> {b}: the sides never import each other")
            elif room(a) in ("common", "netem") and room(b) in ("master", "slave"):
                bad.append(f"{a} -> {b}: {room(a)} imports no side (inject through common.parts)")
            elif under(b, "common.tools") and not under(a, "common.tools"):
                bad.append(f"{a} -> {b}: only the tools use common.tools")
            for lower, allowed in BELOW.items():
                if under(a, lower) and not (under(b, lower) or b in BASE or any(under(b, x) for x in allowed)):
                    bad.append(f"{a} -> {b}: {lower} may import only {', '.join(allowed) or 'the base modules'}")
    return bad


def test_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_rooms_keep_their_import_rules():
    assert violations(import_graph()) == []


def test_graph_sees_the_imports_that_matter():
    g = import_graph()
    assert "common.parts" in g["master.parts"]             # a module-level import
    assert "common.runtime.shell" in g["master.process"]   # `from common.runtime import shell`
    assert "common.runtime.recording" in g["common.runtime.shell"]
    # function-level imports count too (the shell imports zenoh-facing code lazily)
    assert "common.runtime.transport" in g["common.runtime.shell"]


@pytest.mark.parametrize("graph, expected", [
    ({"a": {"b"}, "b": {"c"}, "c": {"a"}}, ["a", "b", "c", "a"]),
    ({"a": {"b"}, "b": set(), "c": {"c2"}, "c2": {"c"}}, ["c", "c2", "c"]),
    ({"a": {"b", "c"}, "b": {"c"}, "c": set()}, None),
])
def test_find_cycle_on_known_graphs(graph, expected):
    assert find_cycle(graph) == expected


def test_violations_name_each_broken_rule():
    graph = {"master.x": {"slave.y"}, "common.runtime.z": {"master.x", "common.tools.sim"},
             "common.plant.arm": {"common.wire.packet", "common.errors"},
             "common.control.side": {"common.plant.arm"}, "slave.y": set(), "common.tools.sim": set(),
             "common.wire.packet": set(), "common.errors": set()}
    found = violations(graph)
    assert found == [
        "common.plant.arm -> common.wire.packet: common.plant may import only the base modules",
        "common.runtime.z -> common.tools.sim: only the tools use common.tools",
        "common.runtime.z -> master.x: common imports no side (inject through common.parts)",
        "master.x -> slave.y: the sides never import each other",
    ]


def kind_modules() -> dict[str, str]:
    """Each registered kind's name -> the module that defines it (its entry point's)."""
    from importlib.metadata import entry_points

    from common.kinds import ARCHITECTURES, CONTROLLERS, ENVIRONMENTS

    return {ep.name: ep.value.partition(":")[0] for reg in (CONTROLLERS, ARCHITECTURES, ENVIRONMENTS)
            for ep in entry_points(group=reg.group)}


def kind_branches(tree: ast.AST, names: set[str]) -> list[tuple[int, str]]:
    """(line, name) of every comparison of something with a string that is a kind's name
    (``x == "pd"``, ``kind in ("wave", "free")``)."""
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Compare):
            continue
        for side in (node.left, *node.comparators):
            items = side.elts if isinstance(side, (ast.Tuple, ast.List, ast.Set)) else [side]
            strings = [i.value for i in items if isinstance(i, ast.Constant) and isinstance(i.value, str)]
            # a set of names to branch on is all kinds (a tuple of field names that holds one is not)
            if strings and all(v in names for v in strings):
                found += [(node.lineno, v) for v in strings]
    return found


def test_no_module_branches_on_a_kind_name_but_its_own():
    owners = kind_modules()
    assert {"dsmc", "pd", "position-position", "position-force", "wave", "free", "wall"} <= set(owners)
    bad = []
    for name, path in project_modules().items():
        for line, kind in kind_branches(ast.parse(path.read_text()), set(owners)):
            if owners[kind] != name:
                bad.append(f"{name}:{line} compares with {kind!r} (ask common.kinds; {owners[kind]} is its module)")
    assert bad == []


def test_kind_branches_are_found():
    tree = ast.parse("if a.kind == 'wave': pass\nb = x in ('pd', 'wave')\nc = y == 'other'\n"
                     "d = names == ('force', 'wave')\n")
    assert kind_branches(tree, {"wave", "pd"}) == [(1, "wave"), (2, "pd"), (2, "wave")]

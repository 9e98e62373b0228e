"""The core modules keep numpydoc docstrings: every public function and method with
parameters has a ``Parameters`` section naming each of them, and every one that returns
something has a ``Returns`` (or, for a generator, ``Yields``) section.

Read from the source with ``ast`` (nothing is imported, so no numba compilation, DART or
zenoh). Rules, as numpydoc has them:

- private names (a leading underscore) are exempt, and so is everything inside a private
  class; dunder methods are exempt except ``__init__``, whose parameters may be documented
  in the class docstring (or in its own);
- ``self`` and ``cls`` are not parameters (``cls`` of a classmethod, the first argument
  of any method that is not a staticmethod);
- properties (and their setters) are documented as attributes: no sections needed;
- "returns something": a return annotation other than ``None``, or a ``return <value>``
  in the function's own body (not in a nested function).

To hold another module to this, add it to ``CORE_MODULES``.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: dotted names of the modules whose public API must carry numpydoc sections
CORE_MODULES = [
    "common.wire.packet",
    "common.wire.link",
    "common.wire.sender",
    "common.wire.limiter",
    "common.control.architecture",
    "common.control.law",
    "common.control.observer",
    "common.control.passivity",
    "common.control.pd",
    "common.control.position_force",
    "common.control.position_position",
    "common.control.side",
    "common.control.sliding_mode",
    "common.control.wave",
    "common.control.model_mediated",
    "common.kinds",
    "common.metrics",
    "netem.core",
    "netem.distributions",
    "netem.impairment",
    "netem.network",
    "netem.timeline",
    "slave.free_space",
    "slave.wall",
]

_PROPERTY_DECORATORS = {"property", "cached_property", "functools.cached_property"}
_SECTION_RE = re.compile(r"^([A-Z][A-Za-z ]+)\n-{3,}[ \t]*$", re.M)


def _sections(doc: str | None) -> dict[str, str]:
    """A numpydoc docstring's sections: {title: body} (a title underlined with dashes)."""
    if not doc:
        return {}
    marks = list(_SECTION_RE.finditer(doc))
    out = {}
    for i, m in enumerate(marks):
        end = marks[i + 1].start() if i + 1 < len(marks) else len(doc)
        out[m.group(1).strip()] = doc[m.end():end]
    return out


def _documented_names(body: str) -> set[str]:
    """The names of a Parameters section's entries (``name : type``, ``a, b : type``, ``*args``)."""
    names = set()
    for line in body.splitlines():
        if not line.strip() or line[:1].isspace():
            continue
        head = line.split(" : ", 1)[0].rstrip(" :")
        names.update(n.strip().lstrip("*") for n in head.split(","))
    return names


def _decorator_name(d: ast.expr) -> str:
    if isinstance(d, ast.Call):
        d = d.func
    return ast.unparse(d)


def _is_property(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    for d in fn.decorator_list:
        name = _decorator_name(d)
        if name in _PROPERTY_DECORATORS or name.endswith((".setter", ".deleter", ".getter")):
            return True
    return False


def _is_overload(fn) -> bool:
    return any(_decorator_name(d) in ("overload", "typing.overload") for d in fn.decorator_list)


def _parameters(fn, method: bool) -> list[str]:
    a = fn.args
    positional = [x.arg for x in a.posonlyargs + a.args]
    is_static = any(_decorator_name(d) in ("staticmethod",) for d in fn.decorator_list)
    if method and not is_static and positional:
        positional = positional[1:]   # self, or cls of a classmethod
    names = positional + [x.arg for x in a.kwonlyargs]
    names += [x.arg for x in (a.vararg, a.kwarg) if x is not None]
    return names


def _own_nodes(fn):
    """The nodes of ``fn``'s body, not descending into nested functions, lambdas or classes."""
    nested = (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef)
    stack = [n for n in fn.body if not isinstance(n, nested)]
    while stack:
        node = stack.pop()
        yield node
        stack.extend(c for c in ast.iter_child_nodes(node) if not isinstance(c, nested))


def _returns_something(fn) -> tuple[bool, bool]:
    """(returns a value, is a generator)."""
    gen = any(isinstance(n, (ast.Yield, ast.YieldFrom)) for n in _own_nodes(fn))
    ann = fn.returns
    if ann is not None:
        text = ast.unparse(ann).strip("'\"")
        return text not in ("None", "NoReturn", "typing.NoReturn"), gen
    value = any(isinstance(n, ast.Return) and n.value is not None
                and not (isinstance(n.value, ast.Constant) and n.value.value is None)
                for n in _own_nodes(fn))
    return value or gen, gen


def _check_function(qualname: str, fn, method: bool, class_doc: str | None = None) -> list[str]:
    if _is_property(fn) or _is_overload(fn):
        return []
    problems = []
    doc = ast.get_docstring(fn)
    secs = _sections(doc)
    params = _parameters(fn, method)
    if fn.name == "__init__":
        if params:
            documented = set()
            for d in (class_doc, doc):
                documented |= _documented_names(_sections(d).get("Parameters", ""))
            if not ("Parameters" in _sections(class_doc) or "Parameters" in secs):
                problems.append(f"{qualname}: no 'Parameters' section (in the class docstring or __init__'s) "
                                f"for {', '.join(params)}")
            else:
                missing = [p for p in params if p not in documented]
                if missing:
                    problems.append(f"{qualname}: 'Parameters' does not document {', '.join(missing)}")
        return problems
    if params:
        if "Parameters" not in secs:
            problems.append(f"{qualname}: no 'Parameters' section for {', '.join(params)}")
        else:
            missing = [p for p in params if p not in _documented_names(secs["Parameters"])]
            if missing:
                problems.append(f"{qualname}: 'Parameters' does not document {', '.join(missing)}")
    returns, gen = _returns_something(fn)
    if returns and not ("Returns" in secs or (gen and "Yields" in secs)):
        problems.append(f"{qualname}: returns a value but has no '{'Yields' if gen else 'Returns'}' section")
    return problems


def check_source(source: str, module: str) -> list[str]:
    """Every problem of ``source`` (the text of module ``module``), one line each, naming the function."""
    tree = ast.parse(source)
    problems = []
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and not node.name.startswith("_"):
            problems += _check_function(f"{module}.{node.name}", node, method=False)
        elif isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
            class_doc = ast.get_docstring(node)
            for item in node.body:
                if not isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    continue
                if item.name.startswith("_") and item.name != "__init__":
                    continue
                problems += _check_function(f"{module}.{node.name}.{item.name}", item, method=True,
                                            class_doc=class_doc)
    return problems


def _path(module: str) -> Path:
    base = ROOT.joinpath(*module.split("."))
    return base / "__init__.py" if base.is_dir() else base.with_suffix(".py")


@pytest.mark.parametrize("module", CORE_MODULES)
def test_core_module_has_numpydoc_sections(module):
    path = _path(module)
    problems = check_source(path.read_text(), module)
    assert not problems, f"{len(problems)} docstring problem(s) in {path.relative_to(ROOT)}:\n" + "\n".join(problems)


# -- the checker itself --------------------------------------------------------------------
_GOOD = '''
def f(a, b=1, *rest, k, **kw):
    """Summary.

    Parameters
    ----------
    a, b : int
        Two numbers.
    *rest : float
        More.
    k : str
        A key.
    **kw
        Options.

    Returns
    -------
    int
        The sum.
    """
    return a + b

def g() -> None:
    """Nothing in, nothing out."""

def _private(x):
    return x

class C:
    """A class.

    Parameters
    ----------
    h_s : float
        Period (s).
    """

    def __init__(self, h_s):
        self.h_s = h_s

    @property
    def period(self):
        return self.h_s

    @classmethod
    def make(cls):
        """No parameters besides cls, nothing returned."""

    def __repr__(self):
        return "C"

    def gen(self):
        """A generator.

        Yields
        ------
        int
            Numbers.
        """
        yield 1

    def inner(self):
        """Only a nested function returns."""
        def h():
            return 1
        h()
'''

_BAD = '''
def f(a):
    """No sections."""
    return a

def g(x, y):
    """Only one name.

    Parameters
    ----------
    x : float
        A value.
    """

def h() -> int:
    """Annotated, no Returns."""
    ...

class D:
    """No Parameters for __init__."""

    def __init__(self, n):
        self.n = n

    @staticmethod
    def s(v):
        """v is a parameter of a staticmethod."""
'''


def test_checker_accepts_numpydoc_and_exemptions():
    assert check_source(_GOOD, "m") == []


def test_checker_names_each_problem():
    problems = check_source(_BAD, "m")
    assert problems == [
        "m.f: no 'Parameters' section for a",
        "m.f: returns a value but has no 'Returns' section",
        "m.g: 'Parameters' does not document y",
        "m.h: returns a value but has no 'Returns' section",
        "m.D.__init__: no 'Parameters' section (in the class docstring or __init__'s) for n",
        "m.D.s: no 'Parameters' section for v",
    ]

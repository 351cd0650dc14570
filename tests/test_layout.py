"""The shape of the house, checked: no import circle, no oversized module without a stated reason,
every package folder installed, and gkdata free of torch (by its imports, not only at run time).

The import graph is read from the source with ``ast`` (every ``import`` and ``from ... import``,
at module level and inside functions alike: a circle through a function-level import is still a
circle). An import of ``a.b.c`` is an edge to the module ``a.b.c``; ``from a.b import c`` is an edge
to ``a.b.c`` when that is a module, else to ``a.b``.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import tomllib

REPO = Path(__file__).resolve().parent.parent
ROOTS = {"gkdata": REPO / "gkdata", "gknet": REPO / "gknet", "gkcli": REPO / "cli"}
MAX_LINES = 600
# the reason a long module gives at its top, e.g. "Longer than 600 lines because ..."
REASON = re.compile(r"(longer|over|more) than (~\s*)?600 lines", re.IGNORECASE)


def modules() -> dict[str, Path]:
    """Every module of our three packages by dotted name (a package by its ``__init__``)."""
    out: dict[str, Path] = {}
    for top, root in ROOTS.items():
        for path in root.rglob("*.py"):
            rel = path.relative_to(root).with_suffix("")
            parts = [top, *rel.parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod for a in node.names]
        else:
            continue
        for t in targets:
            if t.split(".")[0] == "cli":
                t = "gkcli" + t[3:]
            while t and t not in known:  # import gkdata.store.reader.X -> the module it names
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def import_graph() -> dict[str, set[str]]:
    known = modules()
    return {n: _imports(n, p, known) for n, p in known.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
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
        for w in graph.get(v, ()):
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


def test_the_cycle_finder_finds_a_planted_circle() -> None:
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(g) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_relative_and_function_level_imports() -> None:
    g = import_graph()
    assert "gkcli.common" in g["gkcli.ingest_cli"]  # from .common import ... (relative)
    assert "gkdata.store" in g["gkdata.viz"] or any(m.startswith("gkdata") for m in g["gkdata.viz"])
    assert any(m.startswith("gknet") for m in g["gkcli.train_cli"])  # function-level imports


def test_no_import_circle_in_the_tree() -> None:
    assert cycles(import_graph()) == []


def test_gkdata_never_imports_torch() -> None:
    known = modules()
    bad = []
    for name, path in known.items():
        if not name.startswith("gkdata"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            mods = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            bad += [
                f"{path.relative_to(REPO)}:{node.lineno} imports {m}"
                for m in mods
                if m.split(".")[0] in ("torch", "gknet")
            ]
    assert bad == []


def test_long_modules_state_why_at_their_top() -> None:
    long = []
    for path in modules().values():
        text = path.read_text()
        n = text.count("\n")
        if n > MAX_LINES and not REASON.search("\n".join(text.splitlines()[:40])):
            long.append(f"{path.relative_to(REPO)}: {n} lines")
    assert long == []


def test_every_package_folder_is_installed() -> None:
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {n for n, p in modules().items() if p.name == "__init__.py"}
    assert listed == folders
    for path in modules().values():  # a folder of modules without an __init__ would be left out
        assert (path.parent / "__init__.py").exists(), path


def test_cli_modules_stay_thin() -> None:
    """The command layer parses, calls and prints: it never opens HDF5 or builds tensors itself."""
    for path in ROOTS["gkcli"].glob("*.py"):
        text = path.read_text()
        assert "import h5py" not in text and "h5py.File" not in text, path
        assert "torch.tensor(" not in text and "torch.from_numpy(" not in text, path

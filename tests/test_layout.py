"""The shape of the house, checked: no import circle, no oversized module without a stated reason,
every package folder installed, gkdata free of torch (by its imports, not only at run time), and
no module taking another module's private names (:func:`private_uses` states the rule).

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


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _from_target(name: str, path: Path, node: ast.ImportFrom) -> str:
    """The module a ``from ... import`` names, relative imports resolved, ``cli`` read as ``gkcli``."""
    if node.level:
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        base = package.split(".")
        base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
        mod = ".".join(base + ([node.module] if node.module else []))
    else:
        mod = node.module or ""
    return "gkcli" + mod[3:] if mod.split(".")[0] == "cli" else mod


def private_uses() -> list[str]:
    """Every use of another module's private name in gkdata / gknet / gkcli, as ``file:line module.name``.

    The rule (STYLE.md 12, "seams are public or absent"): a name that starts with one underscore
    (dunders excepted) belongs to the module that defines it. Another module of ours may not take
    it, neither by ``from X import _name`` (relative imports included) nor by ``X._name`` through a
    name bound to module ``X`` (``import a.b as X``, ``from a import b``); nor may it import a
    private module (``from a import _mod``). A name shared between modules is public in the module
    that owns it, or moves to where it is used. A module's use of its own privates is its business,
    and tests/ (which may reach into a module to swap a step) are not checked.
    """
    known = modules()
    found: list[str] = []
    for name, path in sorted(known.items()):
        tree = ast.parse(path.read_text(), str(path))
        where = str(path.relative_to(REPO))
        bound: dict[str, str] = {}  # local name -> module of ours it stands for
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                mod = _from_target(name, path, node)
                if mod not in known or mod == name:
                    continue
                if any(_is_private(part) for part in mod.split(".")):
                    found.append(f"{where}:{node.lineno} {mod}")
                for a in node.names:
                    if f"{mod}.{a.name}" in known:
                        bound[a.asname or a.name] = f"{mod}.{a.name}"
                    if _is_private(a.name):
                        found.append(f"{where}:{node.lineno} {mod}.{a.name}")
            elif isinstance(node, ast.Import):
                for a in node.names:
                    mod = "gkcli" + a.name[3:] if a.name.split(".")[0] == "cli" else a.name
                    if mod in known:
                        bound[a.asname or mod.split(".")[0]] = mod if a.asname else mod.split(".")[0]
                    if any(_is_private(part) for part in mod.split(".")):
                        found.append(f"{where}:{node.lineno} {mod}")
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Attribute) and _is_private(node.attr)):
                continue
            chain, v = [], node.value
            while isinstance(v, ast.Attribute):
                chain.append(v.attr)
                v = v.value
            if isinstance(v, ast.Name) and v.id in bound:
                mod = ".".join([bound[v.id], *reversed(chain)])
                if mod in known and mod != name:
                    found.append(f"{where}:{node.lineno} {mod}.{node.attr}")
    return found


def test_the_private_name_finder_finds_planted_uses(tmp_path: Path, monkeypatch) -> None:
    """A planted tree: every form the rule forbids is found once, the allowed forms not at all."""
    pkg = tmp_path / "gkdata"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "own.py").write_text("_x = 1\n\ndef _f():\n    return _x\n\n__version__ = '1'\n")
    (pkg / "sub" / "_hidden.py").write_text("y = 2\n")
    (pkg / "user.py").write_text(
        "from gkdata.own import _f, __version__\n"  # 1: _f (a dunder is fine)
        "from .own import _x as x\n"  # 2: relative
        "import gkdata.own as own\n"
        "from gkdata import own as o2\n"
        "from gkdata.sub._hidden import y\n"  # 3: a private module
        "def g():\n"
        "    return own._x + o2._f() + gkdata.own._x\n"  # 4, 5: through bound names; gkdata unbound
        "import gkdata.own\n"
        "z = gkdata.own._f\n"  # 6
    )
    monkeypatch.setitem(ROOTS, "gkdata", pkg)
    monkeypatch.delitem(ROOTS, "gknet")
    monkeypatch.delitem(ROOTS, "gkcli")
    monkeypatch.setitem(globals(), "REPO", tmp_path)
    got = sorted(private_uses())
    assert got == sorted(
        [
            "gkdata/user.py:1 gkdata.own._f",
            "gkdata/user.py:2 gkdata.own._x",
            "gkdata/user.py:5 gkdata.sub._hidden",
            "gkdata/user.py:7 gkdata.own._x",
            "gkdata/user.py:7 gkdata.own._f",
            "gkdata/user.py:7 gkdata.own._x",
            "gkdata/user.py:9 gkdata.own._f",
        ]
    )


def test_no_module_takes_another_modules_private_names() -> None:
    assert private_uses() == []

"""The README stays true: every import its Python examples show resolves, and its set-up and test
commands are the ones CI runs."""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
README = (REPO / "README.md").read_text()


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README, flags=re.S)


def _imports(block: str) -> list[ast.stmt]:
    try:
        tree = ast.parse(block)
    except SyntaxError:  # an example with "..." placeholders: take its import statements alone
        stmts = re.findall(r"^(?:from \S+ import \([^)]*\)|from \S+ import .+|import .+)$", block, flags=re.M)
        tree = ast.parse("\n".join(stmts))
    return [n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom)]


def test_the_readme_has_python_examples_with_our_imports() -> None:
    mods = {
        (n.module if isinstance(n, ast.ImportFrom) else n.names[0].name).split(".")[0]
        for b in _python_blocks()
        for n in _imports(b)
    }
    assert {"gkdata", "gknet"} <= mods


def test_every_import_the_readme_shows_resolves() -> None:
    missing = []
    for block in _python_blocks():
        for node in _imports(block):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] in ("gkdata", "gknet", "gkcli"):
                        importlib.import_module(a.name)
                continue
            if (node.module or "").split(".")[0] not in ("gkdata", "gknet", "gkcli"):
                continue
            mod = importlib.import_module(node.module)
            missing += [f"{node.module}.{a.name}" for a in node.names if not hasattr(mod, a.name)]
    assert missing == []


def test_ci_runs_the_readme_commands() -> None:
    first = re.search(r"```bash\n(.*?)```", README, flags=re.S).group(1).strip().splitlines()
    assert len(first) == 4  # two set-up commands, the main job, the tests
    ci = (REPO / ".ci" / "run").read_text()
    for line in (first[0], first[1], first[3]):
        assert line in ci, line

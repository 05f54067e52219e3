"""No function in saar_mj is longer than LIMIT lines (from its ``def`` to its last line, read with ast),
so that each can be read on a screen or two.

ALLOWED names the few longer functions that are being split, each with its present length: the entry
fails when its function grows, and when it has shrunk to the limit (then the entry goes)."""

from __future__ import annotations

import ast
from pathlib import Path

import saar_mj

PACKAGE = Path(saar_mj.__file__).parent
LIMIT = 70

ALLOWED: dict[str, int] = {}


def function_lengths(package: Path) -> dict[str, int]:
    """'module.py:function' (nested and method names dotted) -> lines from def to last line."""
    lengths = {}
    for path in sorted(package.rglob("*.py")):
        rel = path.relative_to(package).as_posix()

        def visit(node: ast.AST, prefix: str) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    name = prefix + child.name
                    lengths[f"{rel}:{name}"] = child.end_lineno - child.lineno + 1
                    visit(child, name + ".")
                elif isinstance(child, ast.ClassDef):
                    visit(child, prefix + child.name + ".")
                else:
                    visit(child, prefix)

        visit(ast.parse(path.read_text(), str(path)), "")
    return lengths


def test_no_function_is_longer_than_the_limit():
    lengths = function_lengths(PACKAGE)
    too_long = {name: n for name, n in lengths.items() if n > LIMIT and name not in ALLOWED}
    assert too_long == {}, f"functions longer than {LIMIT} lines (split them): {too_long}"


def test_each_allowed_function_exists_and_has_not_grown():
    lengths = function_lengths(PACKAGE)
    stale = {name: (n, lengths.get(name)) for name, n in ALLOWED.items()
             if lengths.get(name) is None or lengths[name] > n or lengths[name] <= LIMIT}
    assert stale == {}, ("allow-list entries whose function is gone, has grown, or fits the limit now "
                         f"(name: (allowed, now)): {stale}")


def test_the_count_runs_from_def_to_the_last_line(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "m.py").write_text("def f():\n    x = 1\n\n    return x\n\n\nclass C:\n    def g(self):\n"
                              "        def h():\n            pass\n        return h\n")
    assert function_lengths(pkg) == {"m.py:f": 4, "m.py:C.g": 4, "m.py:C.g.h": 2}

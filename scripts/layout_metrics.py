"""Print the layout figures issue 22 asks for: modules per package folder, and every function
over 60 lines outside the tests (a function's lines from its ``def`` to its last line).

Usage: ``python scripts/layout_metrics.py [--limit 60] [--list]``
"""

from __future__ import annotations

import argparse
import ast
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ROOT / "ros2_ws" / "src"


def shipped_modules() -> list[Path]:
    """The packages' Python modules, tests excluded."""
    return sorted(p for p in SOURCES.glob("*/*/**/*.py")
                  if "test" not in p.relative_to(SOURCES).parts[1:-1]
                  and p.parts[-3:-1] != ("test",) and "/test/" not in str(p)
                  and p.name != "setup.py")


def _code_lines(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Lines of ``fn`` without its docstring."""
    n = fn.end_lineno - fn.lineno + 1
    body = fn.body
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
            and isinstance(body[0].value.value, str):
        n -= body[0].end_lineno - body[0].lineno + 1
    return n


def long_functions(paths: list[Path], limit: int, docstrings: bool = True
                   ) -> list[tuple[int, str]]:
    """(lines, qualified name) of every function longer than ``limit`` lines (without their
    docstrings when ``docstrings`` is False)."""
    out = []
    for path in paths:
        tree = ast.parse(path.read_text(), str(path))
        stack: list[tuple[ast.AST, str]] = [(tree, path.relative_to(SOURCES).as_posix())]
        while stack:
            node, prefix = stack.pop()
            for child in ast.iter_child_nodes(node):
                if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                    name = f"{prefix}:{child.name}" if ":" not in prefix else \
                        f"{prefix}.{child.name}"
                    if not isinstance(child, ast.ClassDef):
                        n = child.end_lineno - child.lineno + 1 if docstrings \
                            else _code_lines(child)
                        if n > limit:
                            out.append((n, name))
                    stack.append((child, name))
    return sorted(out, reverse=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=60)
    ap.add_argument("--list", action="store_true", help="name the long functions")
    args = ap.parse_args()
    mods = shipped_modules()
    folders = Counter(p.parent.relative_to(SOURCES).as_posix() for p in mods
                      if p.name != "__init__.py")
    print("modules per folder:")
    for folder, n in sorted(folders.items()):
        print(f"  {n:3d}  {folder}")
    for docstrings in (True, False):
        longs = long_functions(mods, args.limit, docstrings)
        what = "" if docstrings else " without their docstrings"
        print(f"functions over {args.limit} lines{what}: {len(longs)}")
        if args.list:
            for n, name in longs:
                print(f"  {n:4d}  {name}")


if __name__ == "__main__":
    main()

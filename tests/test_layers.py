"""The package's layering: library code returns data and raises FeedvibErrors; only
``feedvib/cli/`` (and ``feedvib/demo.py``, which drives the CLI) touches the console.

Every module under ``feedvib/`` is parsed (not imported, so a lazy import inside a function
counts as much as one at the top) and its imports resolved to absolute module names.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE_DIR = Path(__file__).resolve().parents[1] / "feedvib"

#: Modules outside feedvib/cli/ allowed to import the CLI: the demo runs the commands.
MAY_IMPORT_CLI = {"feedvib.demo"}
#: Modules outside feedvib/cli/ allowed to import rich (none: the CLI renders library data).
MAY_IMPORT_RICH: set[str] = set()


def module_name(path: Path) -> str:
    """``feedvib/recording/inspect.py`` → ``feedvib.recording.inspect`` (packages by their
    ``__init__``)."""
    parts = list(path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path, source: str | None = None) -> set[str]:
    """Absolute names of everything ``path`` imports, relative imports resolved; for
    ``from X import Y`` both ``X`` and ``X.Y`` (Y may be a submodule).

    :param source: parse this text as if it were the file's (default: read the file).
    """
    text = path.read_text(encoding="utf-8") if source is None else source
    tree = ast.parse(text, filename=str(path))
    name = module_name(path)
    # The package a relative import starts from: the module's own for an __init__.
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)]
                parent = ".".join([*base, *([node.module] if node.module else [])])
            else:
                parent = node.module or ""
            out.add(parent)
            out.update(f"{parent}.{alias.name}" for alias in node.names)
    return out


def library_modules() -> list[Path]:
    """Every module of the package outside ``feedvib/cli/``."""
    return sorted(p for p in PACKAGE_DIR.rglob("*.py")
                  if p.relative_to(PACKAGE_DIR).parts[0] != "cli")


def _is_under(module: str, root: str) -> bool:
    return module == root or module.startswith(root + ".")


def test_the_walk_sees_the_package() -> None:
    # Guards the tests below against passing by finding nothing (e.g. a moved package).
    names = {module_name(p) for p in library_modules()}
    assert {"feedvib.recording.recorder", "feedvib.train.callbacks", "feedvib.demo",
            "feedvib"} <= names
    assert not any(_is_under(n, "feedvib.cli") for n in names)


@pytest.mark.parametrize(("source", "module", "expected"), [
    ("from feedvib.cli._common import console", "feedvib.recording.inspect",
     "feedvib.cli._common"),
    ("from ..cli import main", "feedvib.recording.inspect", "feedvib.cli.main"),
    ("from .. import cli", "feedvib.train.callbacks", "feedvib.cli"),
    ("from . import cli", "feedvib", "feedvib.cli"),
    ("import feedvib.cli.live as live", "feedvib.train.ppo_lstm", "feedvib.cli.live"),
    ("def f():\n    from rich.table import Table\n", "feedvib.evaluate.report",
     "rich.table"),
])
def test_imports_are_resolved(source: str, module: str, expected: str) -> None:
    # The checker itself must see absolute, relative and function-local imports.
    parts = module.split(".")
    is_package = module == "feedvib"
    path = PACKAGE_DIR.parent.joinpath(*parts, "__init__.py") if is_package else \
        PACKAGE_DIR.parent.joinpath(*parts).with_suffix(".py")
    found = imported_modules(path, source)
    assert expected in found


def importers_of(root: str, allowed: set[str]) -> dict[str, list[str]]:
    """Library modules (except ``allowed``) that import ``root`` or a module under it, with
    what they import."""
    found = {module_name(p): sorted(m for m in imported_modules(p) if _is_under(m, root))
             for p in library_modules() if module_name(p) not in allowed}
    return {name: imports for name, imports in found.items() if imports}


def test_library_code_does_not_import_the_cli() -> None:
    offenders = importers_of("feedvib.cli", MAY_IMPORT_CLI)
    assert not offenders, (f"library modules import the CLI (return data or take a hook "
                           f"instead): {offenders}")


def test_library_code_does_not_import_rich() -> None:
    offenders = importers_of("rich", MAY_IMPORT_RICH)
    assert not offenders, (f"library modules import rich (render in feedvib/cli/ "
                           f"instead): {offenders}")

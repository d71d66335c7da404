"""Helpers shared by the command modules: JSON output, the rich console, common options."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click
from rich.console import Console, ConsoleDimensions

from feedvib.config import RigConfig, load_rig
from feedvib.jsonsafe import to_jsonable

LOG_WIDTH = 1000
"""Columns of human output that does not go to a terminal (a pipe, a log file)."""


class WideWhenNotTerminal(Console):
    """A rich console that does not cut tables to 80 columns when nobody sees its width.

    Rich lays out for 80 columns when the output is not a terminal, and a table wider than
    that loses the ends of its headers and cells ("met…"); in a pipe or a log there is no
    screen edge to respect, so the width is then :data:`LOG_WIDTH` (tables still take only
    the width they need). A terminal's width, ``COLUMNS`` from the environment and a width
    given to the constructor are kept.
    """

    @property
    def size(self) -> ConsoleDimensions:
        size = super().size
        if self._width is None and "COLUMNS" not in self._environ and not self.is_terminal:
            return ConsoleDimensions(max(size.width, LOG_WIDTH), size.height)
        return size

    @size.setter
    def size(self, new_size: tuple[int, int]) -> None:
        Console.size.fset(self, new_size)  # type: ignore[attr-defined]


#: Human output goes to stderr so that ``--json`` output on stdout stays machine-readable.
console = WideWhenNotTerminal(stderr=True)


def emit_json(data: Any) -> None:
    """Print ``data`` as JSON on stdout (NaN/inf become null, numpy becomes lists)."""
    click.echo(json.dumps(to_jsonable(data), indent=2))


def rig_option(func: Any) -> Any:
    """``--rig FILE``: the rig file (default: the embedded reference rig)."""
    return click.option(
        "--rig", "rig_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
        help="Rig TOML file (default: the embedded reference rig).")(func)


def json_option(func: Any) -> Any:
    """``--json``: machine-readable output on stdout."""
    return click.option("--json", "as_json", is_flag=True,
                        help="Print machine-readable JSON on stdout.")(func)


def load_rig_option(rig_path: Path | None) -> RigConfig:
    """The rig named by ``--rig``, or the reference rig."""
    return load_rig(rig_path)

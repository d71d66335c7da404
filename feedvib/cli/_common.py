"""Helpers shared by the command modules: JSON output, the rich console, common options."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click
from rich.console import Console

from feedvib.config import RigConfig, load_rig
from feedvib.jsonsafe import to_jsonable

#: Human output goes to stderr so that ``--json`` output on stdout stays machine-readable.
console = Console(stderr=True)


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

"""Human output that is not a terminal (a pipe, a log) keeps full tables."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from click.testing import CliRunner
from rich.table import Table

from feedvib.cli import cli
from feedvib.cli._common import LOG_WIDTH, WideWhenNotTerminal

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "recordings" / "sample-virtual-rig.mcap"


def test_inspect_table_headers_survive_a_pipe() -> None:
    # CliRunner's streams are not terminals, like `make demo`'s log. The table is wider than
    # 80 columns (its notes column alone is ~60), so an 80-column layout cuts headers.
    result = CliRunner().invoke(cli, ["inspect", str(SAMPLE)], env={"COLUMNS": None},
                                catch_exceptions=False)
    assert result.exit_code == 0, result.output
    header = next(line for line in result.stderr.splitlines() if "topic" in line)
    for name in ("topic", "messages", "rate Hz", "span s", "gaps", "dropped", "notes"):
        assert f" {name} " in header, header
    assert "…" not in result.stderr
    assert "move_start×29, target×28, recording_start×1, program_end×1" in result.stderr


def _render(console: WideWhenNotTerminal, columns: int) -> str:
    table = Table(*(f"column number {i}" for i in range(columns)))
    table.add_row(*(str(i) for i in range(columns)))
    console.print(table)
    return console.file.getvalue()  # type: ignore[attr-defined]


def test_console_width_rules(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("COLUMNS", raising=False)
    wide = WideWhenNotTerminal(file=io.StringIO())
    assert wide.width == LOG_WIDTH
    # Ten 16-character headers need ~190 columns: all of them whole, none cut.
    out = _render(wide, 10)
    assert all(f"column number {i} " in out for i in range(10)) and "…" not in out
    # An explicit width or COLUMNS is the user's choice, and a terminal keeps its own.
    assert WideWhenNotTerminal(file=io.StringIO(), width=60).width == 60
    narrow = WideWhenNotTerminal(file=io.StringIO(), width=80)
    monkeypatch.setenv("COLUMNS", "70")
    assert WideWhenNotTerminal(file=io.StringIO()).width == 70
    monkeypatch.delenv("COLUMNS")
    assert WideWhenNotTerminal(file=io.StringIO(), force_terminal=True).width < LOG_WIDTH
    # The layout we replace: an 80-column console cuts those headers.
    assert "…" in _render(narrow, 10)

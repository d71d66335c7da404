"""Docs that cannot drift: references, cited paths and every command line shown to users.

Command lines from README.md and from every command's ``--help`` example are parsed by the
real click commands (options, arguments, choices, numbers, required options; nested groups
resolved), without running them: a renamed or removed option fails here.
"""

from __future__ import annotations

import re
import shlex
import subprocess
from collections.abc import Iterator
from pathlib import Path

import click
import pytest

from feedvib.cli import cli

REPO = Path(__file__).resolve().parents[1]
CITING_DOCS = ("README.md", "docs/design.md")
"""Documents whose relative paths to repository files must exist."""
OLD_REFERENCE = "DESIGN" + ".md"  # spelled in two parts, so that this file does not cite it
HELP_WIDTH = 80


def tracked_files() -> list[str]:
    out = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout
    return [line for line in out.splitlines() if line]


# --- references and paths ---------------------------------------------------------------------


def test_no_file_cites_the_old_design_reference() -> None:
    offenders = []
    for name in tracked_files():
        path = REPO / name
        if path.is_file() and OLD_REFERENCE.encode() in path.read_bytes():
            offenders.append(name)
    assert offenders == [], f"cite docs/design.md §N instead of {OLD_REFERENCE} in {offenders}"


_CODE_SPAN = re.compile(r"`([^`\n]+)`")
_LINK = re.compile(r"\]\(([^)\s]+)\)")
_PATHLIKE = re.compile(r"[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*/?")


def cited_paths(text: str, top_level: set[str]) -> set[str]:
    """Relative repository paths cited in Markdown: code spans and link targets whose first
    component is a tracked top-level file or folder (globs, URLs and module names are not)."""
    found = set()
    for candidate in _CODE_SPAN.findall(text) + _LINK.findall(text):
        candidate = candidate.removeprefix("./")
        if not _PATHLIKE.fullmatch(candidate) or candidate.startswith("."):
            continue
        # A file has an extension, a folder a trailing slash (so the env id
        # ``feedvib/FeedDrive-v0`` is no path); a top-level name stands for itself.
        last = candidate.rstrip("/").split("/")[-1]
        if candidate.split("/")[0] in top_level and (
                candidate.endswith("/") or "." in last or candidate in top_level):
            found.add(candidate)
    return found


def _ignored(path: str) -> bool:
    """Generated places (benchmarks/results/, demo-out/) that .gitignore names."""
    return subprocess.run(["git", "check-ignore", "-q", path], cwd=REPO).returncode == 0


@pytest.mark.parametrize("doc", CITING_DOCS)
def test_cited_repository_paths_exist(doc: str) -> None:
    top_level = {name.split("/")[0] for name in tracked_files()}
    text = (REPO / doc).read_text(encoding="utf-8")
    paths = cited_paths(text, top_level)
    assert paths, f"{doc} cites no repository path: is the pattern still right?"
    missing = sorted(p for p in paths if not (REPO / p).exists() and not _ignored(p))
    assert missing == [], f"{doc} cites paths that do not exist: {missing}"


def test_cited_paths_finds_what_it_should() -> None:
    text = ("see `feedvib/task.py`, ![x](docs/eval-traces.png), `recordings/*.mcap`, "
            "`feedvib.task`, `feedvib train`, [link](https://example.com/a.md), `Makefile`, "
            "`feedvib/FeedDrive-v0`, `plc/`, `benchmarks/results/`")
    assert cited_paths(text, {"feedvib", "docs", "recordings", "Makefile", "plc"}) == {
        "feedvib/task.py", "docs/eval-traces.png", "Makefile", "plc/"}


# --- command lines ------------------------------------------------------------------------------


def parse_command_line(line: str) -> click.Context:
    """Parse one ``feedvib ...`` line with the real commands, down to the leaf; run nothing.

    :raises click.UsageError: an unknown command or option, a missing argument, a bad value.
    """
    argv = shlex.split(line, comments=True)
    assert argv[0] == "feedvib", line
    ctx = cli.make_context("feedvib", argv[1:])
    command: click.Command = cli
    while isinstance(command, click.Group):
        # A group's context keeps the subcommand and its arguments for the subcommand.
        rest = [*ctx._protected_args, *ctx.args]  # noqa: SLF001 - click has no public view
        name, sub, rest = command.resolve_command(ctx, rest)
        assert sub is not None and name is not None, line
        ctx = sub.make_context(name, rest, parent=ctx)
        command = sub
    return ctx


COMMAND_DOCS = ("README.md", "docs/design.md", "plc/README.md", "recordings/README.md")
"""Documents whose ``feedvib ...`` command lines must parse."""
SHELL_LANGUAGES = ("", "sh", "bash", "shell", "console")


def code_blocks(text: str) -> Iterator[tuple[str, str]]:
    """``(language, body)`` of every fenced code block of Markdown text."""
    language, body = None, []
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            if language is None:
                language, body = line.lstrip()[3:].strip(), []
            else:
                yield language, "\n".join(body)
                language = None
        elif language is not None:
            body.append(line)


def readme_command_lines(doc: str = "README.md") -> list[str]:
    """``feedvib ...`` lines of a Markdown file: in shell (or unlabelled) code blocks, with
    ``\\`` continuations joined, and in inline code (which may run over a line break)."""
    text = (REPO / doc).read_text(encoding="utf-8")
    lines = []
    for language, body in code_blocks(text):
        if language not in SHELL_LANGUAGES:
            continue
        for line in body.replace("\\\n", " ").splitlines():
            line = line.strip().removeprefix("$ ")
            if line.startswith("feedvib "):
                lines.append(" ".join(line.split()))
    outside_blocks = re.sub(r"^ *```.*?^ *```", "", text, flags=re.S | re.M)
    for span in re.findall(r"`([^`]+)`", outside_blocks):
        span = " ".join(span.split())
        if span.startswith("feedvib "):
            lines.append(span)
    return lines


def check_command_line(line: str) -> None:
    """Parse a command line; a bare command name (``feedvib rig serve``, as prose names a
    command) only has to exist."""
    words = line.split()
    command: click.Command = cli
    ctx = click.Context(cli, info_name="feedvib")
    for word in words[1:]:
        sub = command.get_command(ctx, word) if isinstance(command, click.Group) else None
        if sub is None:
            break
        command, ctx = sub, click.Context(sub, info_name=word, parent=ctx)
    else:
        return  # only command names
    try:
        parse_command_line(line)
    except click.exceptions.Exit as done:  # --help and --version end parsing early
        assert done.exit_code == 0, line


def test_readme_has_command_lines() -> None:
    assert "feedvib record --sim --program moves --duration 60 --axis-rate 500 --seed 7 " \
        "-o recordings/sample-virtual-rig.mcap --force" in readme_command_lines(
            "recordings/README.md")
    lines = readme_command_lines()
    # The command table alone names a dozen commands; fewer means the extraction broke.
    assert len(lines) >= 12, lines
    named = {shlex.split(line)[1] for line in lines}
    assert {"calibrate", "record", "fit", "train", "eval"} <= named


@pytest.mark.parametrize("line", sorted({line for doc in COMMAND_DOCS
                                         for line in readme_command_lines(doc)}))
def test_readme_command_line_parses(line: str) -> None:
    check_command_line(line)


def all_commands() -> Iterator[tuple[str, click.Command]]:
    """Every command and group, with its full name (``feedvib rig serve``)."""
    ctx = click.Context(cli, info_name="feedvib")

    def walk(command: click.Command, name: str, ctx: click.Context
             ) -> Iterator[tuple[str, click.Command]]:
        yield name, command
        if isinstance(command, click.Group):
            for sub_name in command.list_commands(ctx):
                sub = command.get_command(ctx, sub_name)
                assert sub is not None, sub_name
                yield from walk(sub, f"{name} {sub_name}",
                                click.Context(sub, info_name=sub_name, parent=ctx))

    yield from walk(cli, "feedvib", ctx)


COMMANDS = dict(all_commands())


def help_examples(command: click.Command) -> list[str]:
    """The example lines of a command's help text: lines that start with ``feedvib ``."""
    return [line.strip() for line in (command.help or "").splitlines()
            if line.strip().startswith("feedvib ")]


def test_every_command_is_walked() -> None:
    assert {"feedvib", "feedvib rig serve", "feedvib camera check", "feedvib sim compare",
            "feedvib export-policy"} <= set(COMMANDS)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help_example_parses_and_survives_width_80(name: str) -> None:
    command = COMMANDS[name]
    examples = help_examples(command)
    assert examples, f"`{name} --help` shows no example (docs/design.md §8)"
    *parents, leaf = name.split()
    ctx = None
    for i, part in enumerate(parents):
        ctx = click.Context(COMMANDS[" ".join(parents[: i + 1])], info_name=part, parent=ctx,
                            terminal_width=HELP_WIDTH, max_content_width=HELP_WIDTH)
    ctx = click.Context(command, info_name=leaf, parent=ctx, terminal_width=HELP_WIDTH,
                        max_content_width=HELP_WIDTH)
    rendered = [line.strip() for line in command.get_help(ctx).splitlines()]
    for example in examples:
        parse_command_line(example)
        # Whole, on a line of its own: not rewrapped into a paragraph (click's \b marker).
        assert example in rendered, (
            f"`{name} --help` rewraps its example {example!r}; put \\b before the block")
        assert len(example) + 4 <= HELP_WIDTH, f"example longer than the help width: {example}"


def test_parse_command_line_catches_drift() -> None:
    """The parser above is strict: a wrong option, choice or missing argument fails."""
    parse_command_line("feedvib rig jog --ads 127.0.0.1.1.1 --velocity 5 --duration 1")
    check_command_line("feedvib rig serve")
    check_command_line("feedvib --help")
    with pytest.raises(click.UsageError):
        check_command_line("feedvib rig walk")  # a bare name must exist
    for bad in ("feedvib calibrate IMAGES --board chessboard",  # --source is required
                "feedvib record --sim --program sweep",  # not a program
                "feedvib sim compare --moves many",  # not a number
                "feedvib rig walk",  # no such command
                "feedvib fit -o surrogate.json"):  # no recordings
        with pytest.raises(click.UsageError):
            parse_command_line(bad)

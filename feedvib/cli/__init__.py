"""The ``feedvib`` command line: a thin layer over the library.

Subcommands live in sibling modules and are imported only when used, so ``feedvib --help``
stays fast and a command's heavy dependencies (torch, cv2, pyads) load only for that command.
Every :class:`~feedvib.errors.FeedvibError` ends the program with one line on stderr and exit
code 2.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys

import click

from feedvib import __version__
from feedvib.errors import FeedvibError

#: command name -> "module:attribute" of its click command.
COMMANDS: dict[str, str] = {
    "shaper": "feedvib.cli.control_cmds:shaper",
    "sim": "feedvib.cli.control_cmds:sim",
    "calibrate": "feedvib.cli.vision_cmds:calibrate",
    "camera": "feedvib.cli.vision_cmds:camera",
    "rig": "feedvib.cli.rig_cmds:rig",
    "record": "feedvib.cli.record_cmds:record",
    "recover": "feedvib.cli.record_cmds:recover",
    "inspect": "feedvib.cli.record_cmds:inspect",
    "export": "feedvib.cli.record_cmds:export",
    "fit": "feedvib.cli.fit_cmds:fit",
    "train": "feedvib.cli.train_cmds:train",
    "tune": "feedvib.cli.tune_cmds:tune",
    "export-policy": "feedvib.cli.tune_cmds:export_policy",
    "eval": "feedvib.cli.eval_cmds:eval_cmd",
}


class LazyGroup(click.Group):
    """A group whose subcommands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        available = []
        for name, target in COMMANDS.items():
            module = target.split(":")[0]
            if importlib.util.find_spec(module) is not None:
                available.append(name)
        return sorted(available)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        target = COMMANDS.get(cmd_name)
        if target is None:
            return None
        module_name, attr = target.split(":")
        if importlib.util.find_spec(module_name) is None:
            return None
        return getattr(importlib.import_module(module_name), attr)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="feedvib")
def cli() -> None:
    """Vibration-free fast moves of feed axes: calibrate, record, fit, train, eval.

    \b
    Example:
      feedvib sim compare --moves 20
    """


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``feedvib`` console script."""
    _interrupt_on_sigint()
    try:
        cli.main(args=argv, prog_name="feedvib", standalone_mode=False)
    except FeedvibError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(exc.exit_code)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(2 if exc.exit_code == 1 else exc.exit_code)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)


def _interrupt_on_sigint() -> None:
    """Make SIGINT raise KeyboardInterrupt even where the parent ignored it.

    A shell script starts its background jobs with SIGINT ignored, and Python then keeps it
    ignored: ``kill -INT`` (how a supervisor or a test stops a jog, a recording or a
    training run) would leave the axis moving. Every command that drives an axis stops it on
    KeyboardInterrupt, so the interrupt must arrive. (Only the main thread may do this.)
    """
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)

"""``feedvib rig``: show a rig file, serve the virtual PLC, jog an axis, read its status."""

from __future__ import annotations

import json
from pathlib import Path

import click
from rich.table import Table

from feedvib.cli._common import console, emit_json, json_option, load_rig_option, rig_option


@click.group()
def rig() -> None:
    """The axis: rig files, the virtual PLC, and the smallest hardware commands.

    \b
    Example:
      feedvib rig serve --port 48898
    """


@rig.command()
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@json_option
def show(file: Path, as_json: bool) -> None:
    """Validate a rig file and print it with every default filled in.

    \b
    Example:
      feedvib rig show feedvib/rigs/reference.toml
    """
    from feedvib.config import load_rig, to_toml

    config = load_rig(file)
    if as_json:
        emit_json(config.to_dict())
    else:
        click.echo(to_toml(config))
    console.print(f"[green]{file}: valid rig file[/green] ({config.name})")


@rig.command("plc-settings")
@rig_option
def plc_settings(rig_path: Path | None) -> None:
    """Print the PLC program's limit variables with this rig file's values, to paste into
    MAIN's VAR PERSISTENT (feedvib refuses a PLC whose limits are looser than the rig's).

    \b
    Example:
      feedvib rig plc-settings --rig my-axis.toml
    """
    from feedvib.plc.settings import plc_declarations

    click.echo("\n".join(plc_declarations(load_rig_option(rig_path))))


def _plc_options(func: object) -> object:
    func = click.option("--ip", default=None,
                        help="IP (or host:port) of the PLC; default from the rig file or NETID.")(
        func)
    func = click.option("--ads", "net_id", default=None, metavar="NETID",
                        help="AMS Net ID of the PLC, e.g. 5.12.34.56.1.1.")(func)
    return rig_option(func)


@rig.command()
@rig_option
@click.option("--port", type=click.IntRange(0, 65535), default=48898, show_default=True,
              help="TCP port of the ADS server (0: a free one, printed once it listens).")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to bind (loopback unless you mean otherwise).")
@click.option("--mjpeg-port", type=click.IntRange(0, 65535), default=None,
              help="Also serve the virtual camera as MJPEG on this HTTP port (0: a free one).")
@click.option("--seed", default=0, show_default=True,
              help="Seed of the sensor noise (and of the plant with --randomize).")
@click.option("--randomize", is_flag=True,
              help="Draw the plant from the rig's [randomize] ranges instead of nominal.")
@click.option("--duration", type=float, default=None, help="Stop after this many seconds.")
@click.option("--rt-priority", type=click.IntRange(1, 99), default=None,
              help="Run the PLC task under SCHED_FIFO at this priority (root/CAP_SYS_NICE).")
@click.option("--no-sample-buffer", "no_sample_buffer", is_flag=True,
              help="Serve a PLC without the sample buffer (MAIN.aSamples): recordings then "
                   "hold one sample per control step.")
@click.option("--no-command-cycle", "no_command_cycle", is_flag=True,
              help="Serve a PLC without the command cycle (MAIN.nCommandCycle): commands then "
                   "apply when their write arrives, with its jitter.")
@json_option
def serve(rig_path: Path | None, port: int, host: str, mjpeg_port: int | None, seed: int,
          randomize: bool, duration: float | None, rt_priority: int | None,
          no_sample_buffer: bool, no_command_cycle: bool, as_json: bool) -> None:
    """Run the virtual PLC: the simulated rig behind a real ADS server, in real time.

    \b
    Example:
      feedvib rig serve --port 48898 --mjpeg-port 8090
    """
    from feedvib.rig.plc import VirtualPlc
    from feedvib.rig.plc import serve as serve_plc

    def ready(plc: VirtualPlc) -> None:
        info = plc.info()
        if as_json:
            click.echo(json.dumps(info))  # one line: scripts wait for it
        else:
            console.print(f"virtual PLC {info['net_id']}:{info['ams_port']} serving ADS on "
                          f"{info['ads']}; camera: {info['mjpeg'] or 'off'} (Ctrl-C stops)")

    serve_plc(load_rig_option(rig_path), port=port, host=host, mjpeg_port=mjpeg_port, seed=seed,
              duration_s=duration, on_ready=ready, rt_priority=rt_priority, randomize=randomize,
              sample_buffer=not no_sample_buffer, command_cycle=not no_command_cycle)


@rig.command()
@_plc_options
@click.option("--velocity", type=float, required=True, help="Velocity, mm/s (signed).")
@click.option("--duration", type=float, required=True, help="How long to move, s.")
@json_option
def jog(rig_path: Path | None, net_id: str | None, ip: str | None, velocity: float,
        duration: float, as_json: bool) -> None:
    """Move the axis at a constant velocity, then stop, through the safety envelope.

    \b
    Example:
      feedvib rig jog --ads 127.0.0.1.1.1 --velocity 50 --duration 1
    """
    from feedvib.ads.commands import jog as jog_axis
    from feedvib.ads.commands import resolve_plc

    config = resolve_plc(load_rig_option(rig_path), net_id, ip, rig_path is not None, True)
    result = jog_axis(config, velocity, duration)
    if as_json:
        emit_json(result)
        return
    console.print(
        f"{result['plc']}: moved {result['moved_mm']:.3f} mm, now at "
        f"{result['state']['position_mm']:.3f} mm; loop p99 jitter "
        f"{result['loop']['jitter_p99_ms']:.2f} ms, {result['loop']['missed_steps']} missed")


@rig.command()
@_plc_options
@json_option
def status(rig_path: Path | None, net_id: str | None, ip: str | None, as_json: bool) -> None:
    """Read the axis state once (does not enable or move anything).

    \b
    Example:
      feedvib rig status --ads 127.0.0.1.1.1 --ip 127.0.0.1:48898
    """
    from feedvib.ads.commands import resolve_plc
    from feedvib.ads.commands import status as read_status

    result = read_status(resolve_plc(load_rig_option(rig_path), net_id, ip,
                                     rig_path is not None, False))
    if as_json:
        emit_json(result)
        return
    table = Table(title=result["plc"], show_header=False)
    for key, value in result["state"].items():
        table.add_row(key, f"{value:.4f}" if isinstance(value, float) else str(value))
    console.print(table)

"""``feedvib calibrate`` and ``feedvib camera check|render-calibration``."""

from __future__ import annotations

from pathlib import Path

import click

from feedvib.cli._common import console, emit_json, json_option, load_rig_option, rig_option

_PATH = click.Path(dir_okay=False, path_type=Path)


def _board_options(func: object) -> object:
    """--board, --cols, --rows, --square-mm, --marker-mm, --dictionary."""
    options = [
        click.option("--board", "kind", type=click.Choice(["chessboard", "charuco"]),
                     default="chessboard", show_default=True, help="Calibration board type."),
        click.option("--cols", type=int, default=9, show_default=True,
                     help="Chessboard: inner corners along X; ChArUco: squares along X."),
        click.option("--rows", type=int, default=6, show_default=True,
                     help="Chessboard: inner corners along Y; ChArUco: squares along Y."),
        click.option("--square-mm", type=float, default=25.0, show_default=True,
                     help="Side of one square, mm."),
        click.option("--marker-mm", type=float, default=None,
                     help="ChArUco: side of the markers, mm (default 0.75 × square)."),
        click.option("--dictionary", default="DICT_5X5_100", show_default=True,
                     help="ChArUco: ArUco dictionary."),
        click.option("--legacy", is_flag=True,
                     help="ChArUco: a board made with OpenCV before 4.6."),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def _board(kind: str, cols: int, rows: int, square_mm: float, marker_mm: float | None,
           dictionary: str, legacy: bool) -> object:
    from feedvib.vision.boards import Board

    return Board(kind, cols, rows, square_mm, marker_mm, dictionary,  # type: ignore[arg-type]
                 legacy)


@click.command()
@click.option("--source", required=True,
              help="Folder of board images, video file, camera index or stream URL.")
@_board_options
@click.option("--out", "out_path", type=_PATH, default=Path("camera.yaml"), show_default=True,
              help="Camera model to write (OpenCV FileStorage YAML).")
@click.option("--preview", "preview_path", type=_PATH, default=None,
              help="Write a view as taken and undistorted side by side (PNG).")
@click.option("--plane-image", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Image of the board (or of a marker) lying on the measurement plane.")
@click.option("--plane-marker-mm", type=float, default=None,
              help="Side of the ArUco marker in --plane-image, mm (default: use the board).")
@click.option("--plane-marker-id", type=int, default=None, help="Id of that marker.")
@click.option("--min-views", type=int, default=5, show_default=True,
              help="Fewest views that must show the board.")
@click.option("--max-views", type=int, default=60, show_default=True,
              help="Most views used.")
@click.option("--interval", "interval_s", type=float, default=0.5, show_default=True,
              help="Camera or video: seconds between two views taken (move the board).")
@click.option("--seconds", type=float, default=60.0, show_default=True,
              help="Camera: stop collecting views after this long.")
@click.option("--k3", "fit_k3", is_flag=True, help="Also fit the k3 distortion term.")
@click.option("--force", is_flag=True, help="Overwrite --out.")
@json_option
def calibrate(source: str, kind: str, cols: int, rows: int, square_mm: float,
              marker_mm: float | None, dictionary: str, legacy: bool, out_path: Path,
              preview_path: Path | None, plane_image: Path | None,
              plane_marker_mm: float | None, plane_marker_id: int | None, min_views: int,
              max_views: int, interval_s: float, seconds: float, fit_k3: bool, force: bool,
              as_json: bool) -> None:
    """Calibrate a camera (intrinsics, distortion, mm per pixel) from views of a board.

    \b
    Example:
      feedvib calibrate --source calib/ --square-mm 25 --out camera.yaml
    """
    from feedvib.vision.calibrate import run_calibration

    board = _board(kind, cols, rows, square_mm, marker_mm, dictionary, legacy)
    result = run_calibration(source, board, out_path, preview_path=preview_path,  # type: ignore[arg-type]
                             plane_image=plane_image, plane_marker_mm=plane_marker_mm,
                             plane_marker_id=plane_marker_id, min_views=min_views,
                             max_views=max_views, interval_s=interval_s, seconds=seconds,
                             fix_k3=not fit_k3, force=force)
    for warning in result.warnings:
        console.print(f"[yellow]warning:[/] {warning}")
    if as_json:
        emit_json(result.to_dict() | {"out": str(out_path)})
        return
    from rich.table import Table

    table = Table("view", "corners", "RMS px", "", title="views")
    for view in result.views:
        table.add_row(view.name, str(view.corners) if view.used else "-",
                      f"{view.rms_px:.3f}" if view.used else "-",
                      "" if view.used else f"[yellow]rejected: {view.reason}[/]")
    console.print(table)
    m = result.model
    console.print(f"RMS {result.rms_px:.3f} px from {result.views_used} views "
                  f"({result.views_rejected} rejected), coverage {result.coverage:.0%}")
    console.print(f"fx {m.fx:.2f}  fy {m.fy:.2f}  cx {m.cx:.2f}  cy {m.cy:.2f}  "
                  f"dist {', '.join(f'{v:.4f}' for v in m.distortion)}")
    if m.mm_per_px is not None:
        console.print(f"measurement plane: {m.mm_per_px * 1000:.1f} µm per pixel")
    console.print(f"wrote {out_path}" + (f" and {preview_path}" if preview_path else ""))


@click.group()
def camera() -> None:
    """Camera tools: check a source, render synthetic calibration images.

    \b
    Example:
      feedvib camera check --source virtual --seconds 2
    """


@camera.command()
@click.option("--source", default="virtual", show_default=True,
              help="Camera index, video, URL, image folder or 'virtual[?amp_mm=..&freq_hz=..]'.")
@click.option("--seconds", type=float, default=2.0, show_default=True,
              help="How long to track, s.")
@click.option("--camera-model", "model_path", type=_PATH, default=None,
              help="Camera model YAML from feedvib calibrate (not needed for 'virtual').")
@click.option("--plot", "plot_path", type=_PATH, default=None,
              help="Write the deflection trace (PNG).")
@rig_option
@json_option
def check(source: str, seconds: float, model_path: Path | None, plot_path: Path | None,
          rig_path: Path | None, as_json: bool) -> None:
    """Track the markers for a while: frame rate, dropped frames, noise floor at rest.

    \b
    Example:
      feedvib camera check --source virtual --seconds 2 --plot trace.png
    """
    from feedvib.vision.check import check_camera

    report = check_camera(source, seconds, model_path=model_path, plot_path=plot_path,
                          rig=load_rig_option(rig_path))
    if as_json:
        emit_json(report.to_dict())
        return
    console.print(f"{report.frames} frames in {report.seconds:.2f} s: {report.fps:.1f} fps, "
                  f"{report.dropped_frames} dropped, {report.lost_samples} lost")
    console.print(f"noise floor {report.noise_floor_um:.2f} µm RMS at rest, peak-to-peak "
                  f"{report.peak_to_peak_um:.1f} µm; tracker {report.tracking_fps:.0f} frames/s")
    if report.plot:
        console.print(f"wrote {report.plot}")


@camera.command("render-calibration")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              required=True, help="Folder for the images and truth.yaml.")
@_board_options
@click.option("--views", type=int, default=20, show_default=True, help="Views with the board.")
@click.option("--blank", "blank_views", type=int, default=0, show_default=True,
              help="Extra views without a board.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@json_option
def render_calibration(out_dir: Path, kind: str, cols: int, rows: int, square_mm: float,
                       marker_mm: float | None, dictionary: str, legacy: bool, views: int,
                       blank_views: int, seed: int, as_json: bool) -> None:
    """Render board images seen by the virtual camera (known intrinsics in truth.yaml).

    \b
    Example:
      feedvib camera render-calibration --out calib/ --views 20
    """
    from feedvib.vision.render import render_calibration_set

    board = _board(kind, cols, rows, square_mm, marker_mm, dictionary, legacy)
    info = render_calibration_set(out_dir, board, views=views, seed=seed,  # type: ignore[arg-type]
                                  blank_views=blank_views)
    if as_json:
        emit_json(info)
        return
    console.print(f"wrote {len(info['files'])} images of a {info['board']} to {out_dir} "  # type: ignore[arg-type]
                  f"(truth: {info['truth']})")

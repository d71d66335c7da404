"""Export a recording as tables: ``feedvib export FILE --format parquet|csv [-o DIR]``.

One table per channel (``axis``, ``deflection``, ``events``, ``policy``), every one with the
recording's common ``time_s`` column, plus ``aligned``: each axis sample with the newest
deflection measured at or before it and that measurement's age, the table most analyses want.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pandas as pd

from feedvib.errors import ConfigError, OutputError
from feedvib.recording.reader import Recording, load_recording

FORMATS = ("parquet", "csv")


def aligned_table(rec: Recording) -> pd.DataFrame:
    """Axis samples joined with the newest valid deflection at or before each (as-of join)."""
    out = rec.axis.copy()
    out["deflection_mm"], out["deflection_age_s"] = rec.deflection_on_axis_time()
    return out


def _flat(frame: pd.DataFrame) -> pd.DataFrame:
    """Columns of lists/dicts/arrays as JSON text, so that CSV and Parquet both take them."""
    out = frame.copy()
    for name in out.columns:
        if out[name].dtype == object and len(out) and not isinstance(out[name].iloc[0], str):
            out[name] = [json.dumps(v.tolist() if hasattr(v, "tolist") else v)
                         for v in out[name]]
    return out


def export_recording(path: str | Path, fmt: str = "parquet", out_dir: str | Path | None = None,
                     force: bool = False) -> dict[str, Any]:
    """Write the tables of a recording; return what was written.

    :param path: the recording.
    :param fmt: ``parquet`` or ``csv``.
    :param out_dir: output directory (default: ``<recording stem>-tables`` next to it).
    :param force: overwrite existing tables.
    :raises InputError: the recording cannot be read.
    :raises OutputError: a table exists without ``force`` or cannot be written.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    rec = load_recording(path)
    path = Path(path)
    out = Path(out_dir) if out_dir is not None else path.with_name(path.stem + "-tables")
    tables = {"axis": rec.axis, "deflection": rec.deflection, "events": rec.events,
              "policy": rec.policy, "aligned": aligned_table(rec)}
    targets = {name: out / f"{path.stem}_{name}.{fmt}" for name in tables}
    existing = [str(p) for p in targets.values() if p.exists()]
    if existing and not force:
        raise OutputError(f"{existing[0]} already exists; pass --force to overwrite or choose "
                          f"another -o directory")
    written = {}
    try:
        out.mkdir(parents=True, exist_ok=True)
        for name, frame in tables.items():
            frame = _flat(frame)
            if fmt == "parquet":
                frame.to_parquet(targets[name], index=False)
            else:
                frame.to_csv(targets[name], index=False, float_format=None)
            written[name] = {"path": str(targets[name]), "rows": len(frame)}
    except OSError as exc:
        raise OutputError(f"cannot write tables to {out}: {exc.strerror or exc}") from None
    return {"recording": str(path), "format": fmt, "tables": written}

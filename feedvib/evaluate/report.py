"""The evaluation report: tables (terminal, Markdown, JSON) and plots (PNG).

:func:`write_report` fills a folder::

    report.md          the tables and the pictures, readable on GitHub
    results.json       every number of every table (what ``--json`` prints)
    moves.csv          one row per move and method: settling, residual, peak, error, fault
    traces_<method>.png  typical (median settling) and worst move: position, command, deflection
    settling.png       settling-time distribution per method (nominal plant)
    robustness.png     residual vibration and settling time per method and detuning

:func:`table_rows`, :func:`table_title` and the ``*_line`` functions give the cells and the
lines the terminal shows (the CLI renders them, ``feedvib.cli.eval_cmds``).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from feedvib.errors import OutputError
from feedvib.evaluate.compare import BEST_CLASSICAL_MIN_SUCCESS, versus_best_classical
from feedvib.evaluate.records import MoveRecord
from feedvib.evaluate.session import EvalResult, Table
from feedvib.jsonsafe import to_jsonable
from feedvib.plotting import pyplot

#: (column title, summary key, format) of the tables.
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("ok", "success_rate", "pct"),
    ("t50 s", "settling_median_s", ".2f"),
    ("t90 s", "settling_p90_s", ".2f"),
    ("×ref", "settling_ratio_to_limit", ".2f"),
    ("resid mm", "residual_mean_mm", ".3f"),
    ("peak mm", "peak_deflection_mean_mm", ".3f"),
    ("err mm", "final_error_abs_mean_mm", ".3f"),
    ("flt", "faults", "d"),
    ("inf50 ms", "inference_p50_ms", ".3f"),
    ("inf99 ms", "inference_p99_ms", ".3f"),
)
LEGEND = ("ok = success rate; t50/t90 = settling time median/p90 over settled moves; "
          "×limit, ×optimal = median settling time ÷ that of the optimal move solved on the true "
          "plant (limit) or on the model (optimal); resid = residual vibration (peak |deflection| "
          "once the commanded motion has come to rest), mean; peak = peak |deflection|, mean; "
          "err = |final position error|, mean; flt = faulted moves; inf50/inf99 = policy "
          "inference time per step, p50/p99.")


def _fmt(value: Any, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if fmt == "pct":
        return f"{100.0 * value:.0f} %"
    if fmt == "d":
        return str(int(value))
    return format(value, fmt)


def column_titles(table: Table) -> list[str]:
    """The column titles of one table after ``method``: the ratio column is named after the
    table's reference (``×limit`` in simulation, ``×optimal`` over ADS, where the true plant
    is unknown)."""
    ratio = f"×{table.reference}" if table.reference else "×ref"
    return [ratio if title == "×ref" else title for title, _, _ in COLUMNS]


def table_rows(table: Table) -> list[list[str]]:
    """The formatted cells of one table, one row per method."""
    return [[method, *(_fmt(stats.get(key), fmt) for _, key, fmt in COLUMNS)]
            for method, stats in table.summary.items()]


def table_title(result: EvalResult, table: Table) -> str:
    """The heading of one table: the plant it ran on, the moves and the target."""
    plant = "true frequency = model" if table.detuning.shift == 0 else \
        f"true frequency {table.label} from the model"
    return f"{table.label} ({plant}; {result.options.n_moves} moves, {result.options.target})"


def timing_line(result: EvalResult) -> str:
    """One line of loop timing over every move of the nominal table."""
    stats = [s for s in result.nominal.summary.values()]
    steps = sum(s.get("steps", 0) for s in stats)
    late = sum(s.get("late_steps", 0) for s in stats)
    missed = sum(s.get("missed_steps", 0) for s in stats)
    jitter = max((s.get("jitter_p99_ms", math.nan) for s in stats), default=math.nan)
    retimed = sum(s.get("retimed_steps", 0) for s in stats)
    waits = sum(s.get("plc_waits", 0) for s in stats)
    where = "simulated clock" if result.options.target == "sim" else "wall clock"
    line = (f"loop ({where}): {steps} steps, {late} late, {missed} missed, "
            f"jitter p99 {_fmt(jitter, '.3f')} ms")
    if retimed or waits:
        line += (f"; moved to the PLC's clock {retimed} times (it ran off the PC's), "
                 f"{waits} reads repeated while the PLC was behind")
    return line


def best_classical_line(table: Table) -> str:
    """Per table: the fastest classical method settling ≥ 98 % and how ``rl`` compares."""
    return versus_best_classical(table.summary)["text"]


def summary_line(result: EvalResult) -> str:
    """The policy against the best classical bar in every condition, on one line."""
    parts = []
    for table in result.tables:
        v = versus_best_classical(table.summary)
        if v["best"] is None:
            parts.append(f"{table.label}: no classical method settles ≥ "
                         f"{100 * BEST_CLASSICAL_MIN_SUCCESS:.0f} %")
        elif "ratio" not in v:
            parts.append(f"{table.label}: best classical {v['best']} {v['best_median_s']:.2f} s")
        elif not math.isfinite(v["ratio"]):
            parts.append(f"{table.label}: rl settles no move (best classical {v['best']})")
        else:
            word = "beats" if v["ratio"] < 1 else "trails" if v["ratio"] > 1 else "ties"
            parts.append(f"{table.label}: rl {word} {v['best']} (×{v['ratio']:.2f})")
    return "policy vs best classical — " + "; ".join(parts)


def markdown(result: EvalResult, images: dict[str, str]) -> str:
    """The report as Markdown (tables, faults, pictures)."""
    o = result.options
    lines = [
        "# feedvib evaluation",
        "",
        f"- target: **{o.target}**, model of the baselines: {result.model_source}",
        f"- methods: {', '.join(o.methods)}; {o.n_moves} moves, seed {o.seed}",
        f"- policy: {o.policy or '—'}; recording: {result.recording or '—'}",
        f"- {timing_line(result)}; wall time {result.wall_time_s:.0f} s",
        f"- **{summary_line(result)}**",
    ]
    if result.aborted:
        lines.append(f"- **run ended early**: {result.aborted}")
    lines.append("")
    for table in result.tables:
        lines += [f"## {table_title(result, table)}", ""]
        if table.reference:
            lines.append(f"Settling ratio relative to `{table.reference}`"
                         + (" (the optimal move solved on the true plant)."
                            if table.reference == "limit" else " (the model's optimal move)."))
            lines.append("")
        header = ["method", *column_titles(table)]
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "|".join("---" if i == 0 else "---:" for i in range(len(header)))
                     + "|")
        for row in table_rows(table):
            lines.append("| " + " | ".join(row) + " |")
        lines += ["", best_classical_line(table) + ".", ""]
    lines += [LEGEND, ""]
    faults = result.faults()
    if faults:
        lines += ["## Faults", ""]
        lines += [f"- {f['table']} / {f['method']} move {f['move']}: {f['fault']}"
                  for f in faults]
        lines.append("")
    if images:
        lines += ["## Plots", ""]
        lines += [f"![{name}]({file})" for name, file in images.items()]
        lines.append("")
    return "\n".join(lines)


# --- plots -----------------------------------------------------------------------------------


def typical_and_worst(records: list[MoveRecord]) -> tuple[MoveRecord, MoveRecord] | None:
    """The move of median settling time and the worst one (unsettled or faulted first)."""
    usable = [r for r in records if len(r.time_s) > 1]
    if not usable:
        return None

    def badness(r: MoveRecord) -> tuple[float, float]:
        residual = r.metrics.residual_vibration_mm if r.metrics is not None else math.inf
        return (r.settling_time_s, residual if math.isfinite(residual) else math.inf)

    ranked = sorted(usable, key=badness)
    settled = [r for r in ranked if math.isfinite(r.settling_time_s)]
    typical = settled[len(settled) // 2] if settled else ranked[len(ranked) // 2]
    return typical, ranked[-1]


def plot_traces(method: str, records: list[MoveRecord], path: Path) -> bool:
    """Typical and worst move of one method; False when there is nothing to plot."""
    picked = typical_and_worst(records)
    if picked is None:
        return False
    plt = pyplot()
    fig, axes = plt.subplots(3, 2, figsize=(11, 7), sharex="col")
    for col, (name, rec) in enumerate(zip(("typical", "worst"), picked, strict=True)):
        t = rec.time_s
        axes[0, col].plot(t, rec.position_mm - rec.move.target_mm, color="C0")
        axes[0, col].axhline(0.0, color="k", lw=0.5)
        axes[0, col].set_ylabel("position − target, mm")
        settle = rec.settling_time_s
        extra = f"settled {settle:.2f} s" if math.isfinite(settle) else \
            ("fault: " + rec.fault[:40] if rec.fault else "not settled")
        axes[0, col].set_title(f"{method}, {name} move {rec.move.index} "
                               f"({rec.move.distance_mm:+.0f} mm; {extra})", fontsize=9)
        if len(rec.command_mm_s):
            axes[1, col].step(t[:len(rec.command_mm_s)], rec.command_mm_s, where="post",
                              color="C1")
        axes[1, col].set_ylabel("velocity command, mm/s")
        axes[2, col].plot(t, rec.deflection_mm, color="C2")
        axes[2, col].set_ylabel("deflection, mm")
        axes[2, col].set_xlabel("time since move start, s")
        if math.isfinite(settle):
            for ax in axes[:, col]:
                ax.axvline(settle, color="k", ls="--", lw=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def plot_settling(table: Table, path: Path) -> None:
    """Settling-time distribution per method (unsettled moves drawn at the horizon)."""
    plt = pyplot()
    methods = list(table.records)
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(methods) + 2), 4))
    rng = np.random.default_rng(0)
    for i, method in enumerate(methods):
        recs = table.records[method]
        values = np.array([r.settling_time_s for r in recs])
        horizon = max((r.time_s[-1] for r in recs if len(r.time_s)), default=3.0)
        ok = np.isfinite(values)
        if ok.any():
            ax.boxplot([values[ok]], positions=[i], widths=0.5, showfliers=False)
        jitter = rng.uniform(-0.15, 0.15, size=len(values))
        ax.scatter(i + jitter[ok], values[ok], s=8, alpha=0.6, color="C0")
        ax.scatter(i + jitter[~ok], np.full((~ok).sum(), horizon), s=12, marker="x",
                   color="C3", label="not settled" if i == 0 or not ok.all() else None)
    ax.set_xticks(range(len(methods)), methods)
    ax.set_ylabel("settling time, s")
    ax.set_title(f"settling time per move ({table.label}); × = not settled")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_robustness(result: EvalResult, path: Path) -> None:
    """Grouped bars: residual vibration and median settling per method and detuning."""
    plt = pyplot()
    tables = sorted(result.tables, key=lambda t: t.detuning.shift)
    methods = [m for m in result.nominal.summary]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    width = 0.8 / max(1, len(tables))
    for j, (key, title) in enumerate((("residual_mean_mm", "residual vibration (mean), mm"),
                                      ("settling_median_s", "settling time (median), s"))):
        ax = axes[j]
        for i, table in enumerate(tables):
            values = [table.summary.get(m, {}).get(key, math.nan) for m in methods]
            x = np.arange(len(methods)) + (i - (len(tables) - 1) / 2) * width
            ax.bar(x, np.nan_to_num(values, nan=0.0), width, label=table.label)
        ax.set_xticks(range(len(methods)), methods)
        ax.set_title(title)
        ax.legend(title="true freq. vs model", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# --- the folder ------------------------------------------------------------------------------


def moves_table(result: EvalResult) -> list[dict[str, Any]]:
    """One row per move, method and table."""
    rows = []
    for table in result.tables:
        for method, recs in table.records.items():
            for r in recs:
                m = r.metrics
                rows.append({
                    "table": table.label, "method": method, "move": r.move.index,
                    "start_mm": r.move.start_mm, "target_mm": r.move.target_mm,
                    "success": r.success, "settling_time_s": r.settling_time_s,
                    "residual_vibration_mm": m.residual_vibration_mm if m else math.nan,
                    "peak_deflection_mm": m.peak_deflection_mm if m else math.nan,
                    "final_error_mm": m.final_error_mm if m else math.nan,
                    "fault": r.fault or "",
                })
    return rows


def write_report(result: EvalResult, directory: str | Path) -> Path:
    """Write the report folder; returns the path of ``report.md``.

    :raises OutputError: the folder can not be written.
    """
    folder = Path(directory)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        images: dict[str, str] = {}
        for method, recs in result.nominal.records.items():
            name = f"traces_{method}.png"
            if plot_traces(method, recs, folder / name):
                images[f"{method}: typical and worst move"] = name
        plot_settling(result.nominal, folder / "settling.png")
        images["settling-time distribution"] = "settling.png"
        if len(result.tables) > 1:
            plot_robustness(result, folder / "robustness.png")
            images["robustness to frequency detuning"] = "robustness.png"
        (folder / "results.json").write_text(json.dumps(to_jsonable(result.to_dict()), indent=2))
        rows = moves_table(result)
        with (folder / "moves.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["table"])
            writer.writeheader()
            writer.writerows(rows)
        path = folder / "report.md"
        path.write_text(markdown(result, images))
    except OSError as err:
        raise OutputError(f"could not write the report to {folder}: {err.strerror or err}; "
                          "choose a writable --report folder") from None
    return path

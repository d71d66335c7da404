"""Run the benchmarks: ``python -m benchmarks.run [NAME ...]``.

Each ``benchmarks/bench_*.py`` module has ``run() -> dict`` that measures feedvib against the
stock alternative in the same run and returns JSON-friendly results (ratios where there is an
alternative, plus the target it is held to). Results land in ``benchmarks/results/NAME.json``
and are summarised on the terminal.
"""

from __future__ import annotations

import importlib
import json
import sys
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).parent / "results"


def run_one(name: str, **kwargs: Any) -> dict[str, Any]:
    """Run ``benchmarks/bench_NAME.py`` and save its result as ``results/NAME.json``: what
    ``make bench`` does per benchmark, and what ``python -m benchmarks.bench_NAME`` does too.

    :param name: the benchmark, without ``bench_``.
    :param kwargs: passed to its ``run()``.
    """
    module = importlib.import_module(f"benchmarks.bench_{name}")
    print(f"== {name}", flush=True)
    start = time.perf_counter()
    result = module.run(**kwargs)
    result["wall_time_s"] = round(time.perf_counter() - start, 2)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2), flush=True)
    return result


def main(argv: list[str]) -> int:
    names = argv or sorted(p.stem[len("bench_"):] for p in Path(__file__).parent.glob("bench_*.py"))
    failed = []
    for name in names:
        if run_one(name).get("passed") is False:
            failed.append(name)
    print(f"results in {RESULTS}/")
    if failed:
        print("below target: " + ", ".join(failed))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

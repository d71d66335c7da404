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

RESULTS = Path(__file__).parent / "results"


def main(argv: list[str]) -> int:
    names = argv or sorted(p.stem[len("bench_"):] for p in Path(__file__).parent.glob("bench_*.py"))
    RESULTS.mkdir(exist_ok=True)
    failed = []
    for name in names:
        module = importlib.import_module(f"benchmarks.bench_{name}")
        print(f"== {name}", flush=True)
        start = time.perf_counter()
        result = module.run()
        result["wall_time_s"] = round(time.perf_counter() - start, 2)
        (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=2))
        print(json.dumps(result, indent=2), flush=True)
        if result.get("passed") is False:
            failed.append(name)
    print(f"results in {RESULTS}/")
    if failed:
        print("below target: " + ", ".join(failed))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

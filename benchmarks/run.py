"""Run the benchmarks: ``python -m benchmarks.run [NAME ...]`` (``make bench`` runs them all).

Each ``benchmarks/bench_*.py`` module has ``run() -> dict`` that measures feedvib against the
stock alternative in the same run and returns JSON-friendly results (ratios where there is an
alternative, plus the target it is held to). Results land in ``benchmarks/results/NAME.json``
and are summarised on the terminal.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).parent / "results"


def whole_number(minimum: int) -> Callable[[str], int]:
    """An option's type: a whole number of at least ``minimum`` (argparse turns anything else
    into a one-line error and exit code 2)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = minimum - 1
        if value < minimum:
            raise argparse.ArgumentTypeError(
                f"expected a whole number of at least {minimum}, got {text}")
        return value

    return parse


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


def bench_names() -> list[str]:
    """The benchmarks there are: every ``benchmarks/bench_NAME.py``, by NAME."""
    return sorted(p.stem[len("bench_"):] for p in Path(__file__).parent.glob("bench_*.py"))


def module_main(name: str, argv: list[str] | None = None) -> dict[str, Any]:
    """What ``python -m benchmarks.bench_NAME`` does: parse its options (``--help`` prints the
    module's docstring and runs nothing; an unknown option exits with 2), then :func:`run_one`.

    A benchmark with options has ``options() -> argparse.ArgumentParser`` whose destinations
    are ``run()``'s keywords; an option left out is not passed, so ``run()``'s default holds.

    :param name: the benchmark, without ``bench_``.
    :param argv: the options; ``sys.argv[1:]`` when None.
    """
    module = importlib.import_module(f"benchmarks.bench_{name}")
    parser = module.options() if hasattr(module, "options") else argparse.ArgumentParser()
    parser.prog = f"python -m benchmarks.bench_{name}"
    parser.description = module.__doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    chosen = vars(parser.parse_args(sys.argv[1:] if argv is None else argv))
    return run_one(name, **{k: v for k, v in chosen.items() if v is not None})


def main(argv: list[str]) -> int:
    known = bench_names()
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.run", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="benchmarks: " + ", ".join(known))
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help="benchmarks to run (all when none), e.g. policy_family")
    names = parser.parse_args(argv).names or known
    unknown = [n for n in names if n not in known]
    if unknown:
        parser.exit(2, f"error: no benchmark {', '.join(unknown)}; "
                       f"there are: {', '.join(known)}\n")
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

"""The benchmarks' command lines: ``--help`` explains and runs nothing, bad input exits with 2.

A benchmark takes minutes to an hour, so asking one for help must not start it.
"""

from __future__ import annotations

import importlib

import pytest

from benchmarks import run as bench_run


@pytest.mark.parametrize("name", bench_run.bench_names())
def test_every_benchmark_answers_help_without_running(name, capsys, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError(f"--help ran the {name} benchmark")

    monkeypatch.setattr(bench_run, "run_one", refuse)
    module = importlib.import_module(f"benchmarks.bench_{name}")
    with pytest.raises(SystemExit) as stop:
        bench_run.module_main(name, ["--help"])
    assert stop.value.code == 0
    first_line = module.__doc__.strip().splitlines()[0]
    assert first_line in capsys.readouterr().out


def test_an_unknown_option_exits_with_2_before_running(capsys, monkeypatch):
    monkeypatch.setattr(bench_run, "run_one", lambda *a, **k: pytest.fail("ran"))
    with pytest.raises(SystemExit) as stop:
        bench_run.module_main("fit", ["--fast"])
    assert stop.value.code == 2
    assert "--fast" in capsys.readouterr().err


@pytest.mark.parametrize("name, argv, message", [
    ("choice_slack", ["--rigs", "zero"], "expected"),
    ("choice_slack", ["--slacks", "-0.1"], "expected"),
    ("choice_slack", ["--slacks", "x"], "expected"),
    ("envelope", ["--rigs", "0"], "expected a whole number of at least 3"),
    ("envelope", ["--steps", "x"], "--steps"),
    ("plc_clock", ["--seeds", "0"], "expected a whole number of at least 1"),
    ("plc_clock", ["--moves", "many"], "--moves"),
])
def test_bad_option_values_exit_with_2_before_running(name, argv, message, capsys,
                                                      monkeypatch):
    monkeypatch.setattr(bench_run, "run_one", lambda *a, **k: pytest.fail("ran"))
    with pytest.raises(SystemExit) as stop:
        bench_run.module_main(name, argv)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("argv, expected", [
    (["--rigs", "0,3", "--seeds", "1"], {"rigs": "0,3", "seeds": 1}),
    (["--quick", "--set", "feedforward=robust"], {"quick": True, "settings": "feedforward=robust"}),
    # Options left out are not passed, so run() falls back on its environment variables.
    ([], {}),
])
def test_policy_family_options_reach_run_as_keywords(argv, expected, monkeypatch):
    import inspect

    from benchmarks import bench_policy_family

    seen = {}
    monkeypatch.setattr(bench_run, "run_one", lambda name, **kw: seen.update(kw) or {})
    bench_run.module_main("policy_family", argv)
    assert seen == expected
    assert set(seen) <= set(inspect.signature(bench_policy_family.run).parameters)


def test_ads_duration_is_positional(monkeypatch):
    seen = {}
    monkeypatch.setattr(bench_run, "run_one", lambda name, **kw: seen.update(kw) or {})
    bench_run.module_main("ads", ["10"])
    assert seen == {"duration_s": 10.0}


def test_run_refuses_an_unknown_benchmark_in_one_line(capsys):
    with pytest.raises(SystemExit) as stop:
        bench_run.main(["no_such_bench"])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no_such_bench" in err and "policy_family" in err

"""Two ``feedvib tune`` worker processes fill one study in a real PostgreSQL server.

The fixture starts a throw-away cluster from the Debian package's binaries (``make test``
installs the package when it is missing) on a free port of 127.0.0.1, as the ``postgres``
user when run as root (the server refuses to run as root), and removes it afterwards.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import optuna
import psycopg2
import pytest

USER = "feedvib"
DATABASE = "optuna"


def _pg_bin(name: str) -> str:
    found = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    path = found[-1] if found else shutil.which(name)
    if path is None:
        pytest.fail(f"PostgreSQL's {name} not found: install the Debian package 'postgresql' "
                    "(make test does: apt-get install -y postgresql)")
    return path


def _as_server_user(argv: list[str]) -> list[str]:
    # PostgreSQL will not run as root; root hands the cluster to the package's user.
    return ["runuser", "-u", "postgres", "--", *argv] if os.geteuid() == 0 else argv


def _port(url: str) -> int:
    """The port of a ``postgresql://user@host:port/db`` URL."""
    return int(url.rsplit(":", 1)[1].split("/", 1)[0])


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    # PostgreSQL takes no port 0: ask the system for a free port and hand it over (another
    # process could take it in between, but no fixed port collides with a parallel run).
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    root = Path(tempfile.mkdtemp(prefix="feedvib-pg-"))
    data = root / "data"
    if os.geteuid() == 0:
        shutil.chown(root, "postgres", "postgres")
    run = lambda argv: subprocess.run(_as_server_user(argv), check=True,  # noqa: E731
                                      capture_output=True, text=True, timeout=120)
    try:
        run([_pg_bin("initdb"), "-D", str(data), "-U", USER, "-A", "trust", "-E", "UTF8",
             "--no-sync"])
        options = (f"-p {port} -k {root} -c listen_addresses=127.0.0.1 -c fsync=off "
                   "-c max_connections=40")
        run([_pg_bin("pg_ctl"), "-D", str(data), "-l", str(root / "server.log"), "-w",
             "-t", "60", "-o", options, "start"])
        try:
            conn = psycopg2.connect(host="127.0.0.1", port=port, user=USER, dbname="postgres")
            conn.autocommit = True
            with conn.cursor() as cursor:
                cursor.execute(f"CREATE DATABASE {DATABASE}")
            conn.close()
            yield f"postgresql://{USER}@127.0.0.1:{port}/{DATABASE}"
        finally:
            run([_pg_bin("pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop"])
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _worker(url: str, out: Path) -> subprocess.Popen[str]:
    argv = [sys.executable, "-m", "feedvib.cli", "tune", "--trials", "2",
            "--steps-per-trial", "1200", "--n-envs", "8", "--eval-every", "600",
            "--eval-episodes", "8", "--storage", url, "--study", "shared", "--seed", "0",
            # the feed-forward choice on 8 distances and 8 moves, not 32 and 64
            "--set", "feedforward_grid=8", "--set", "feedforward_choice_moves=8",
            "-o", str(out), "--json"]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_two_workers_share_one_study(postgres_url: str, tmp_path: Path) -> None:
    # Both workers get the same --seed: the shared study must still not repeat trials.
    workers = [_worker(postgres_url, tmp_path / f"worker{i}") for i in range(2)]
    outputs = []
    for proc in workers:
        out, err = proc.communicate(timeout=240)
        assert proc.returncode == 0, err
        outputs.append(json.loads(out))

    study = optuna.load_study(study_name="shared", storage=postgres_url.replace(
        "postgresql://", "postgresql+psycopg2://"))
    trials = study.trials
    assert len(trials) == 4
    assert sorted(t.number for t in trials) == [0, 1, 2, 3]
    assert all(t.state.is_finished() for t in trials)
    by_worker: dict[str, list[int]] = {}
    for t in trials:
        by_worker.setdefault(t.user_attrs["worker"], []).append(t.number)
    assert sorted(len(v) for v in by_worker.values()) == [2, 2]
    # No trial was run twice: every trial proposed different settings, and each worker
    # trained its own trials into its own folders.
    assert len({tuple(sorted(t.params.items())) for t in trials}) == 4
    for t in trials:
        assert Path(t.user_attrs["run_dir"], "config.json").is_file()
    # The last worker to finish saw all four trials.
    assert max(o["n_trials"] for o in outputs) == 4
    assert all(o["storage"].startswith("postgresql") for o in outputs)

    # The trials really live in PostgreSQL (Optuna's schema), not in a local file.
    conn = psycopg2.connect(host="127.0.0.1", port=_port(postgres_url), user=USER,
                            dbname=DATABASE)
    with conn, conn.cursor() as cursor:
        cursor.execute("SELECT count(*) FROM trials JOIN studies USING (study_id) "
                       "WHERE study_name = 'shared'")
        assert cursor.fetchone()[0] == 4
    conn.close()
    for i in range(2):
        assert not (tmp_path / f"worker{i}" / "study.journal").exists()

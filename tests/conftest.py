"""Test-wide settings: a non-interactive plotting backend, one BLAS thread, no terminal size
from the environment."""

from __future__ import annotations

import os
import socket
from collections.abc import Callable, Iterator

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("FEEDVIB_BLAS_THREADS", "1")
# The CLI's console takes its width from COLUMNS when the process starts; pytest-xdist's
# workers start with COLUMNS=80, a shell may export its own. The tests that need a width
# set it themselves.
os.environ.pop("COLUMNS", None)
os.environ.pop("LINES", None)


@pytest.fixture
def cli_error_line(capsys: pytest.CaptureFixture[str]) -> Callable[[list[str]], str]:
    """Run ``feedvib ARGV`` in-process; assert exit 2 with one ``error:`` line and return it."""
    from feedvib.cli import main

    def run(argv: list[str]) -> str:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err, err
        return err

    return run


@pytest.fixture
def one_torch_thread():
    """Run the test with one torch intra-op thread (restored afterwards)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def unserved_address() -> Iterator[str]:
    """``127.0.0.1:PORT`` of a port nobody serves: bound here (so no other test or server
    gets it) but never listening, so every connection to it is refused."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    try:
        yield f"127.0.0.1:{sock.getsockname()[1]}"
    finally:
        sock.close()

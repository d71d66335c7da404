"""Test-wide settings: a non-interactive plotting backend and one BLAS thread."""

from __future__ import annotations

import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("FEEDVIB_BLAS_THREADS", "1")

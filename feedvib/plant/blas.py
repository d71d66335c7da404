"""One BLAS thread for the plant's many tiny matrix products."""

from __future__ import annotations

_BLAS_LIMITED = False


def limit_blas_threads() -> None:
    """Run numpy/scipy BLAS on one thread from now on (once per process).

    The plant multiplies many tiny matrices; a multithreaded OpenBLAS spends far more on
    waking threads than on arithmetic (measured here: ``expm`` of a 10×10 matrix 4 ms with two
    threads under load, 31 µs with one). Set ``FEEDVIB_BLAS_THREADS`` to keep another number.
    """
    global _BLAS_LIMITED
    if _BLAS_LIMITED:
        return
    _BLAS_LIMITED = True
    import os

    from threadpoolctl import threadpool_limits

    threads = int(os.environ.get("FEEDVIB_BLAS_THREADS", "1"))
    threadpool_limits(limits=threads, user_api="blas")

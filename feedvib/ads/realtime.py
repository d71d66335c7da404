"""Real-time scheduling (Linux ``SCHED_FIFO``) for the threads on a control loop's path.

A control loop at 50 Hz on a busy PC misses its deadlines not because Python is slow but
because the scheduler runs other work first. Under ``SCHED_FIFO`` a thread that wakes up runs
at once. It needs root or ``CAP_SYS_NICE``; without it everything runs at normal priority and
the caller is told so (the loop's stats say ``realtime_priority``).

Only threads that sleep most of the time belong here: the loop itself, the ADS library's
receive thread (born real time by opening the connection inside :func:`realtime`), the virtual
PLC's task and its ADS connections.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from feedvib.errors import ConfigError

log = logging.getLogger(__name__)


def enter_realtime(priority: int | None) -> Callable[[], None] | None:
    """Put the calling thread under SCHED_FIFO at ``priority`` (1–99).

    :returns: a function that restores the previous policy, or None when ``priority`` is None
        or the OS refused (logged).
    """
    if priority is None:
        return None
    if not 1 <= priority <= 99:
        raise ConfigError(f"real-time priority must be in 1..99, got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        return None
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as err:
        log.info("no real-time priority (%s); running at normal priority", err)
        return None
    return lambda: os.sched_setscheduler(0, policy, param)


@contextmanager
def realtime(priority: int | None) -> Iterator[bool]:
    """Run the block (and the threads it starts) under SCHED_FIFO; yields whether it does."""
    restore = enter_realtime(priority)
    try:
        yield restore is not None
    finally:
        if restore is not None:
            restore()

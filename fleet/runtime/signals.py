"""How every fleet process stops: SIGINT and SIGTERM mean "finish cleanly", from the moment
the process exists.

Two stages, because a process has nothing to clean up until it has opened something:

* :func:`exit_on_stop_signals`, the first thing a process does (the fork server's child before
  the command runs; ``fleet``'s ``main`` for a fresh process): a stop signal ends the process
  at once with code 0, through ``SystemExit`` so ``finally`` blocks still run;
* :func:`install_stop_signals`, once the process's main loop exists: a stop signal sets its
  event and the loop finishes on its own, closing its sessions and files.

From the first stage on, SIGUSR1 prints every thread's Python stack to stderr (the process's
log) and the process goes on: what an operator (or a test that gives up waiting) asks of a
process that does not stop or does not answer.
"""

from __future__ import annotations

import faulthandler
import signal
import sys
import threading
from typing import Any

#: The signals that ask a fleet process to stop.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: The signal that prints every thread's stack and changes nothing else.
STACKS_SIGNAL = signal.SIGUSR1


def _exit_cleanly(_signum: int, _frame: Any) -> None:
    raise SystemExit(0)


def exit_on_stop_signals() -> None:
    """Until :func:`install_stop_signals` runs, SIGINT and SIGTERM end the process with code 0."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, _exit_cleanly)
    try:
        # faulthandler writes from C, so it prints even while the main thread is stuck in a call
        # into Zenoh that holds no GIL, and a print of the stacks cannot itself hang on a lock.
        faulthandler.register(STACKS_SIGNAL, file=sys.stderr, all_threads=True, chain=False)
    except (AttributeError, ValueError, OSError, RuntimeError):
        pass  # stderr without a file descriptor (None, or captured in memory): no stacks to print


def install_stop_signals(stop_event: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop_event``; the main loop then finishes cleanly."""

    def handler(_signum: int, _frame: Any) -> None:
        stop_event.set()

    for sig in STOP_SIGNALS:
        signal.signal(sig, handler)

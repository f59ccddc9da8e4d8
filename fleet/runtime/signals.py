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
process that does not stop or does not answer. :func:`native_stacks` adds the native frames
(py-spy, when it is installed): a process whose main thread never comes back from a call
shows only that call in its Python stacks.
"""

from __future__ import annotations

import faulthandler
import os
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from typing import Any

#: The signals that ask a fleet process to stop.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: The signal that prints every thread's stack and changes nothing else.
STACKS_SIGNAL = signal.SIGUSR1


#: Whether a stop signal came before :func:`install_stop_signals`. Signal dispositions belong
#: to the process, so this record does too. It is needed because the SystemExit the first
#: stage raises is lost when the handler happens to run inside a weakref callback or a
#: finaliser ("Exception ignored in ..."; seen in importlib's module-lock callback): the
#: process then went on, and nothing would have stopped it.
_EARLY_STOP = threading.Event()


def _exit_cleanly(_signum: int, _frame: Any) -> None:
    _EARLY_STOP.set()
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
    """SIGINT and SIGTERM set ``stop_event``; the main loop then finishes cleanly. A stop
    signal that came earlier and did not end the process sets it at once."""

    def handler(_signum: int, _frame: Any) -> None:
        stop_event.set()

    for sig in STOP_SIGNALS:
        signal.signal(sig, handler)
    if _EARLY_STOP.is_set():
        stop_event.set()


def native_stacks(pid: int, timeout_s: float = 10.0,
                  which: Callable[[str], str | None] = shutil.which) -> str | None:
    """Every thread's stack of process ``pid`` with its native frames (``py-spy dump --native``),
    or None when py-spy is not installed or cannot read the process. For a process about to
    be killed because it did not stop: which native call holds its main thread."""
    exe = which("py-spy")
    if exe is None:
        return None
    try:
        done = subprocess.run([exe, "dump", "--native", "--pid", str(pid)], capture_output=True, text=True,
                              timeout=timeout_s, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout if done.returncode == 0 and done.stdout.strip() else None


def append_native_stacks(pid: int, log_path: str | os.PathLike[str], header: str) -> bool:
    """Append :func:`native_stacks` of ``pid`` to its log under ``header``; False if there were none."""
    stacks = native_stacks(pid)
    if stacks is None:
        return False
    with open(log_path, "a", encoding="utf-8") as fh:
        fh.write(f"\n--- native stacks (py-spy dump --native), {header}:\n{stacks}")
    return True

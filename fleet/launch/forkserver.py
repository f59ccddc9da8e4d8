"""A fork server for ``fleet up``: imports the fleet's modules once, then forks each child.

Every process of a fleet imports numpy, scipy, tcod, osqp, pymunk and the fleet's own
modules: ~0.3-0.55 s of CPU each, ~3 s per fleet, an eighth of a 300 s Monte Carlo trial.
``fleet up`` starts one server (``python -m fleet.launch.forkserver ENTRY [PRELOAD...]``) and asks
it for each child; a forked child starts from the imported state and runs the entry point
(``fleet.cli:main``, passed in as data: nothing here imports the CLI) with its arguments,
exactly as ``python -m fleet.cli ARGS`` would.

Why this is safe: the server never opens a Zenoh session and never starts a thread (Zenoh's
runtime starts at the first ``zenoh.open``, in the child), and numerics run on one thread
(``OPENBLAS_NUM_THREADS=1`` and friends are in its environment before numpy loads).

Protocol on the server's stdin/stdout, one JSON object per line:

* request ``{"argv": [...], "log": PATH, "env": {...}, "name": NAME}`` -> reply
  ``{"pid": N}`` (or ``{"error": "..."}``); the child's stdout and stderr go to ``log``,
  its environment is exactly ``env``, its process group is its own, and it gets SIGTERM
  when the server dies;
* event ``{"exit": N, "code": C}`` when child N ends (C as :attr:`subprocess.Popen.returncode`:
  negative for a signal).

The server exits once its stdin is closed and every child has ended. SIGTERM (``fleet up``
died: the server gets it as its parent-death signal) is passed on to every child.
"""

from __future__ import annotations

import ctypes
import importlib
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

from fleet.errors import FleetError
from fleet.runtime.signals import STOP_SIGNALS, exit_on_stop_signals

#: How often the server looks for ended children when nothing else happens (s).
REAP_PERIOD_S = 0.05


def set_parent_death_signal(sig: int = signal.SIGTERM) -> None:
    """Get ``sig`` when the parent dies (Linux ``PR_SET_PDEATHSIG``; a no-op elsewhere)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, sig)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _set_thread_name(name: str) -> None:
    """What ``ps -o comm`` and ``top`` show (15 bytes): the child's role, not the server's."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(15, name.encode()[:15])  # PR_SET_NAME
    except OSError:
        pass


def _entry(spec: str) -> Callable[[], Any]:
    """The function named by ``MODULE:FUNCTION``."""
    module, _, func = spec.partition(":")
    return getattr(importlib.import_module(module), func)  # type: ignore[no-any-return]


def _run_child(argv: list[str], log: str, env: dict[str, str], name: str, entry: str) -> None:
    """In the forked child: become ``fleet ARGV`` with output to ``log``; never returns.

    The server forks with SIGINT and SIGTERM blocked; the child makes them "exit cleanly"
    (:func:`fleet.runtime.signals.exit_on_stop_signals`) before unblocking them, so a stop
    signal that arrives at any moment of the child's life ends it with code 0, as it would a
    started process. The server's request and event pipes are its fds 0 and 1; putting
    /dev/null and the log there closes the child's copies, so only the server holds them.
    """
    code = 1
    try:
        try:
            exit_on_stop_signals()
            signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
            os.setpgid(0, 0)
            set_parent_death_signal()
            devnull = os.open(os.devnull, os.O_RDONLY)
            out = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(devnull, 0)
            os.dup2(out, 1)
            os.dup2(out, 2)
            for fd in (devnull, out):
                if fd > 2:
                    os.close(fd)
            os.environ.clear()
            os.environ.update(env)
            for stream in (sys.stdout, sys.stderr):
                stream.reconfigure(line_buffering=True)  # type: ignore[attr-defined]
            _set_thread_name(name)
            sys.argv = ["fleet", *argv]
            _entry(entry)()
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:
        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def serve(requests: int, events: IO[str], entry: str, preload: Sequence[str]) -> int:
    """The server's loop: read requests from fd ``requests``, write replies and events to ``events``
    (the children's fds 0 and 1 replace both: serve them on the process's stdin and stdout).
    Each child runs ``entry`` (``MODULE:FUNCTION``); ``preload`` are imported once, here, and
    an entry ``MODULE:FUNCTION`` among them is also called once (a warm-up, such as loading
    compiled kernels, that no child then repeats)."""
    for module in preload:
        if ":" in module:
            _entry(module)()
        else:
            importlib.import_module(module)
    _entry(entry)  # a bad entry point fails here, in the server, not in every child
    children: set[int] = set()
    stopping = [False]

    def on_term(_signum: int, _frame: Any) -> None:
        stopping[0] = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is fleet up's to handle

    def emit(obj: dict[str, Any]) -> None:
        events.write(json.dumps(obj) + "\n")
        events.flush()

    buf = b""
    reading = True
    forwarded = False
    while reading or children:
        if stopping[0] and not forwarded:
            forwarded, reading = True, False  # no more children; exit once these have ended
            for pid in children:
                try:
                    os.kill(pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        if reading:
            try:
                ready, _, _ = select.select([requests], [], [], REAP_PERIOD_S)
            except InterruptedError:
                ready = []
            if ready:
                data = os.read(requests, 65536)
                if not data:
                    reading = False
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    if not line.strip():
                        continue
                    try:
                        req = json.loads(line)
                        argv, log, env, name = list(req["argv"]), str(req["log"]), dict(req["env"]), str(req["name"])
                    except (ValueError, KeyError, TypeError) as exc:
                        emit({"error": f"bad request: {exc}"})
                        continue
                    if stopping[0]:
                        emit({"error": "the fork server is stopping"})
                        continue
                    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
                    pid = os.fork()
                    if pid == 0:
                        _run_child(argv, log, env, name, entry)
                    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
                    children.add(pid)
                    emit({"pid": pid})
        else:
            time.sleep(REAP_PERIOD_S)
        while children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                children.clear()
                break
            if pid == 0:
                break
            children.discard(pid)
            emit({"exit": pid, "code": os.waitstatus_to_exitcode(status)})
    return 0


class ForkServer:
    """``fleet up``'s end of the server: starts it, asks it for children, tracks their exits."""

    def __init__(self, env: dict[str, str], log_path: Path, entry: str, preload: Sequence[str] = (),
                 prefix: Sequence[str] = ()) -> None:
        """Start the server; each child runs ``entry`` (``MODULE:FUNCTION``, e.g. the CLI's
        main), and the server imports ``preload`` once for all of them. ``prefix`` runs the
        server under a command that execs it (``ip netns exec NS``: the server and every
        child it forks then live in network namespace NS)."""
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen([*prefix, sys.executable, "-m", "fleet.launch.forkserver", entry, *preload],
                                     stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self._log, env=env, process_group=0,
                                     preexec_fn=set_parent_death_signal)
        self._codes: dict[int, int] = {}
        self._replies: list[dict[str, Any]] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, name="forkserver-events", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                obj = json.loads(line)
            except ValueError:
                continue
            with self._cond:
                if "exit" in obj:
                    self._codes[int(obj["exit"])] = int(obj["code"])
                else:
                    self._replies.append(obj)
                self._cond.notify_all()
        with self._cond:
            self._replies.append({"error": "the fork server ended"})
            self._cond.notify_all()

    def spawn(self, argv: list[str], log_path: Path, env: dict[str, str], name: str,
              timeout_s: float = 30.0) -> ForkedProcess:
        """A child running ``fleet ARGV`` (its output in ``log_path``)."""

        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write((json.dumps({"argv": argv, "log": str(log_path), "env": env, "name": name})
                                   + "\n").encode())
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError) as exc:
            raise FleetError(f"the fork server is gone: {exc}", file=self._log.name) from None
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._replies:
                if not self._cond.wait(max(0.0, deadline - time.monotonic())):
                    raise FleetError(f"the fork server did not start {name} within {timeout_s:.0f} s",
                                     file=self._log.name)
            reply = self._replies.pop(0)
        if "pid" not in reply:
            raise FleetError(f"the fork server could not start {name}: {reply.get('error')}", file=self._log.name)
        return ForkedProcess(self, int(reply["pid"]), argv)

    def code_of(self, pid: int) -> int | None:
        with self._cond:
            return self._codes.get(pid)

    def wait_code(self, pid: int, timeout_s: float | None) -> int | None:
        """Child ``pid``'s exit code, or None after ``timeout_s``. If the server is gone it
        cannot tell: the child got SIGTERM with it (its parent-death signal)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while pid not in self._codes:
                if not self._reader.is_alive():
                    return -signal.SIGTERM
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(0.5 if left is None else min(left, 0.5))
            return self._codes[pid]

    def close(self, timeout_s: float = 10.0) -> None:
        """No more children: the server exits once those it has ended."""
        try:
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(2.0)
        self._log.close()


class ForkedProcess:
    """The part of :class:`subprocess.Popen` that ``fleet up`` uses, for a forked child."""

    def __init__(self, server: ForkServer, pid: int, argv: list[str]) -> None:
        self._server = server
        self.pid = pid
        self.args = argv
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self._server.code_of(self.pid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if self.returncode is None:
            code = self._server.wait_code(self.pid, timeout)
            if code is None:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            self.returncode = code
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


if __name__ == "__main__":
    raise SystemExit(serve(sys.stdin.fileno(), sys.stdout, sys.argv[1], sys.argv[2:]))

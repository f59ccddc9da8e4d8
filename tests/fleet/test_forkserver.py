"""fleet.launch.forkserver: children forked from the preloaded server behave like fresh processes."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from fleet.launch.forkserver import ForkServer
from fleet.launch.up import CLI_ENTRY, PRELOAD
from fleet.runtime.loopback import router_endpoint, wait_until

pytestmark = [pytest.mark.process, pytest.mark.timeout(60)]


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1", FLEET_TEST_MARK="forked")


def _alive(pid: int) -> bool:
    try:
        return "zombie" not in Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False


def test_children_run_the_cli_with_their_arguments_and_exit_codes(tmp_path: Path) -> None:
    server = ForkServer(_env(), tmp_path / "server.log", CLI_ENTRY, PRELOAD)
    try:
        ok = server.spawn(["version"], tmp_path / "version.log", _env(), "version")
        bad = server.spawn(["up", "--scenario", "no-such-scenario", "--out", str(tmp_path / "x")],
                           tmp_path / "bad.log", _env(), "bad")
        assert ok.wait(30) == 0 and bad.wait(30) == 2
        assert ok.pid != bad.pid and ok.pid != os.getpid()
        assert (tmp_path / "version.log").read_text().strip()  # its stdout went to its log
        assert "no-such-scenario" in (tmp_path / "bad.log").read_text()  # and its stderr
        assert not (tmp_path / "x").exists()  # a bad scenario starts nothing
    finally:
        server.close()
    assert server.proc.returncode == 0


def test_signals_reach_the_child_and_a_dead_server_takes_its_children(tmp_path: Path) -> None:
    server = ForkServer(_env(), tmp_path / "server.log", CLI_ENTRY, PRELOAD)
    try:
        router = server.spawn(["router", "--listen", router_endpoint()], tmp_path / "router.log", _env(), "router")
        assert router.poll() is None
        with pytest.raises(subprocess.TimeoutExpired):
            router.wait(0.3)
        assert Path(f"/proc/{router.pid}/comm").read_text().strip() == "router"  # ps shows the role
        assert os.getpgid(router.pid) == router.pid  # its own process group, as Popen(process_group=0)
        assert Path(f"/proc/{router.pid}/environ").read_bytes().split(b"\0").count(b"FLEET_TEST_MARK=forked") == 1
        router.send_signal(signal.SIGINT)
        assert router.wait(20) == 0  # a clean exit, as the CLI does on SIGINT

        second = server.spawn(["router", "--listen", router_endpoint()], tmp_path / "r2.log", _env(), "router")
        assert wait_until(lambda: _alive(second.pid), timeout_s=5.0)
        time.sleep(1.0)
        server.proc.send_signal(signal.SIGTERM)  # as when fleet up dies: the server's parent-death signal
        assert second.wait(20) is not None
        server.proc.wait(20)
        assert not _alive(second.pid)
    finally:
        server.close()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_at_any_moment_of_a_forked_childs_life_is_a_clean_exit(tmp_path: Path, sig: int) -> None:
    # Issue 18: a signal that landed before the CLI had installed its handler ended the child
    # with 130 (about 3 runs in 5 at a 0.3 s delay). The server forks with the stop signals
    # blocked and the child handles them before unblocking, so every delay gives 0: at once
    # (still in the fork server's code), during the imports and option parsing, and running.
    server = ForkServer(_env(), tmp_path / "server.log", CLI_ENTRY, PRELOAD)
    try:
        children = []
        for i, delay_s in enumerate((0.0, 0.0, 0.001, 0.005, 0.02, 0.05, 0.1, 0.2, 0.4, 1.0)):
            child = server.spawn(["router", "--listen", router_endpoint()], tmp_path / f"r{i}.log", _env(), "router")
            children.append((delay_s, child))
            time.sleep(delay_s)
            child.send_signal(sig)
        codes = [(d, c.wait(20)) for d, c in children]
        assert all(code == 0 for _, code in codes), codes
    finally:
        server.close()


def test_sigusr1_prints_every_threads_stack_to_the_log_and_changes_nothing(tmp_path: Path) -> None:
    # What a test that gives up on a process (tests/faults/harness.py, FleetRig.stop) and an
    # operator with a stuck process ask for before SIGKILL.
    server = ForkServer(_env(), tmp_path / "server.log", CLI_ENTRY, PRELOAD)
    try:
        log = tmp_path / "router.log"
        router = server.spawn(["router", "--listen", router_endpoint()], log, _env(), "router")
        def text() -> str:
            return log.read_text(errors="replace") if log.exists() else ""

        assert wait_until(lambda: "routing on" in text(), timeout_s=15.0), text()
        router.send_signal(signal.SIGUSR1)
        assert wait_until(lambda: "most recent call first" in text(), timeout_s=5.0), text()
        assert "Current thread" in text() and "run_router" in text(), text()[-2000:]
        with pytest.raises(subprocess.TimeoutExpired):
            router.wait(0.5)  # still running
        router.send_signal(signal.SIGINT)
        assert router.wait(20) == 0
    finally:
        server.close()


@pytest.mark.parametrize("stderr", [None, "memory"])
def test_a_process_whose_stderr_has_no_file_descriptor_still_starts(stderr: str | None,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """``fleet``'s main registers the stacks signal first; a stderr that is None (pythonw,
    a closed stream) or in memory (an embedding, a test's capture) must not stop it."""
    import io
    import sys

    from fleet.runtime.signals import STOP_SIGNALS, exit_on_stop_signals

    saved = [signal.getsignal(s) for s in STOP_SIGNALS]
    monkeypatch.setattr(sys, "stderr", None if stderr is None else io.StringIO())
    try:
        exit_on_stop_signals()
    finally:
        for s, h in zip(STOP_SIGNALS, saved):
            signal.signal(s, h)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the swallowed SystemExit, on purpose
def test_a_stop_signal_whose_exit_is_swallowed_still_stops_the_process() -> None:
    # The CI run of this stop: a SIGTERM landed while importlib ran a weakref callback, where
    # Python prints and drops the first stage's SystemExit; the router then ran until killed.
    import weakref

    from fleet.runtime import signals as sigs

    old = {s: signal.getsignal(s) for s in sigs.STOP_SIGNALS}
    try:
        sigs.exit_on_stop_signals()

        class Thing:
            pass

        def on_gone(_ref: object) -> None:
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(10_000):  # the handler runs here, inside the callback
                pass

        thing = Thing()
        ref = weakref.ref(thing, on_gone)
        del thing  # the callback runs; its SystemExit is "ignored", the test goes on
        assert ref() is None
        stop = threading.Event()
        sigs.install_stop_signals(stop)
        assert stop.is_set(), "the stop signal that came first was lost"
    finally:
        sigs._EARLY_STOP.clear()
        for s, handler in old.items():
            signal.signal(s, handler)

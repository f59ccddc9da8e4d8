"""Helpers of the deploy tests: bundles, a secured router process, a whole fleet of processes
(optionally each in its own network namespace), and sessions with a given identity."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import pytest
import zenoh

from fleet.access.policy import Bundle, write_bundle
from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, open_session

LEASE_MS = 1000


def read_text(path: Path) -> str:
    return Path(path).read_text(encoding="utf-8")


def client_config(bundle: Bundle, name: str, endpoint: str, *, connect_timeout_ms: int | None = 1500) -> zenoh.Config:
    """The Zenoh configuration process ``name`` of ``bundle`` would use; a short connect
    timeout so a refused client fails in about a second instead of the bundle's 10 s."""
    config = make_zenoh_config(ZenohEndpoints(connect=(endpoint,)), LEASE_MS, 4, read_text(bundle.client_configs[name]))
    if connect_timeout_ms is not None:
        config.insert_json5("connect/timeout_ms", str(connect_timeout_ms))
    return config


@contextmanager
def session_as(bundle: Bundle, name: str, endpoint: str) -> Iterator[zenoh.Session]:
    with open_session(client_config(bundle, name, endpoint)) as session:
        yield session


def wait_port(host: str, port: int, proc: subprocess.Popen[bytes], timeout_s: float = 20.0, log: Path | None = None
              ) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = read_text(log)[-2000:] if log is not None and log.exists() else ""
            raise AssertionError(f"the router exited with code {proc.returncode}: {tail}")
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"nothing listens on {host}:{port} after {timeout_s} s")


def wait_until(predicate, timeout_s: float, poll_s: float = 0.05) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return bool(predicate())


@dataclass
class Launched:
    name: str
    proc: subprocess.Popen[bytes]
    log: Path


@dataclass
class Launcher:
    """Fleet processes, each in its own process group (and, if asked, network namespace);
    every one still running is killed (the whole group) on :meth:`kill_all`."""

    log_dir: Path
    procs: list[Launched] = field(default_factory=list)

    def start(self, name: str, args: Sequence[str], netns: str | None = None) -> Launched:
        log = self.log_dir / f"{name}.log"
        prefix = ["ip", "netns", "exec", netns] if netns else []
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(log, "wb") as out:
            proc = subprocess.Popen([*prefix, sys.executable, "-m", "fleet.cli", *args], stdin=subprocess.DEVNULL,
                                    stdout=out, stderr=subprocess.STDOUT, start_new_session=True, env=env)
        launched = Launched(name, proc, log)
        self.procs.append(launched)
        return launched

    def check_running(self) -> None:
        for p in self.procs:
            if p.proc.poll() is not None and p.proc.returncode != 0:
                raise AssertionError(f"{p.name} exited with code {p.proc.returncode}: {read_text(p.log)[-1500:]}")

    def stop(self, names: Sequence[str], timeout_s: float = 10.0) -> None:
        """SIGINT the named processes (their clean shutdown path) and wait; SIGKILL stragglers."""
        chosen = [p for p in self.procs if p.name in names and p.proc.poll() is None]
        for p in chosen:
            try:
                os.killpg(p.proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + timeout_s
        for p in chosen:
            try:
                p.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.proc.pid, signal.SIGKILL)
                p.proc.wait(5)

    def kill_all(self) -> None:
        for p in self.procs:
            if p.proc.poll() is None:
                try:
                    os.killpg(p.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        for p in self.procs:
            try:
                p.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass


@pytest.fixture
def launcher(tmp_path: Path) -> Iterator[Launcher]:
    logs = tmp_path / "logs"
    logs.mkdir()
    la = Launcher(logs)
    try:
        yield la
    finally:
        la.kill_all()


@pytest.fixture(scope="session")
def design_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One offline-design cache for every fleet the deploy tests start (the design is the same)."""
    return tmp_path_factory.mktemp("design_cache")


def start_router(launcher: Launcher, bundle: Bundle, endpoint: str, netns: str | None = None) -> Launched:
    """``fleet router`` with the bundle's router file, listening on ``endpoint``; returns once it accepts TCP."""
    router = launcher.start("router", ["router", "--listen", endpoint, "--zenoh-config", str(bundle.router_config),
                                       "--log-level", "warning"], netns=netns)
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    if netns is None:
        wait_port(host, int(port), router.proc, log=router.log)
    return router


def write_scenario(path: Path) -> Path:
    """Two robots with one short task each (1.5 m ahead), on the packaged factory floor.
    In lockstep both arrive at about 8.0 and 8.4 simulated seconds."""
    map_yaml = resources.files("fleet") / "data" / "maps" / "factory.yaml"
    path.write_text(f"""name = "deploy-test"
[map]
yaml = "{map_yaml}"
[[robots]]
id = 1
pose = [0.0, 0.0, 0.0]
[[robots]]
id = 2
pose = [0.0, 1.0, 0.0]
[zones]
P = [1.5, 0.0]
Q = [1.5, 1.0]
[[tasks]]
robot = 1
zones = ["P"]
[[tasks]]
robot = 2
zones = ["Q"]
""")
    return path


@dataclass(frozen=True)
class Placement:
    """Where each process runs: a network namespace per role, or None (this one)."""

    router: str | None = None
    services: str | None = None
    robots: dict[int, str | None] = field(default_factory=dict)


def run_fleet(launcher: Launcher, bundle: Bundle, endpoint: str, namespace: str, scenario: Path, out: Path,
              cache_dir: Path, *, duration_s: float = 10.0, place: Placement = Placement(),
              timeout_s: float = 90.0) -> dict:  # type: ignore[type-arg]
    """Run recorder, map server, scheduler, robots 1 and 2 and a lockstep world, each with its own
    identity from ``bundle``, against a router already listening on ``endpoint``; return the
    run's summary (from the recorded MCAP)."""
    from fleet.logs.reader import iter_messages, read_metadata
    from fleet.logs.summary import summarize

    mcap = out / "run.mcap"
    base = ["--connect", endpoint, "--namespace", namespace, "--log-level", "info"]

    def z(name: str) -> list[str]:
        return ["--zenoh-config", str(bundle.client_configs[name])]

    sc = ["--scenario", str(scenario)]
    launcher.start("recorder", ["record", "--out", str(mcap), *sc, *base, *z("recorder")], netns=place.services)
    launcher.start("map_server", ["map-server", *sc, *base, *z("map_server")], netns=place.services)
    launcher.start("scheduler", ["scheduler", *sc, *base, *z("scheduler")], netns=place.services)
    for rid in (1, 2):
        launcher.start(f"robot{rid}", ["robot", "--id", str(rid), "--cache-dir", str(cache_dir), *base,
                                       *z(f"robot{rid}")], netns=place.robots.get(rid))
    # The world waits (lockstep) for every other process's liveliness token before tick 0.
    world = launcher.start("world", ["world", *sc, "--lockstep", "--duration", str(duration_s), *base, *z("world")],
                           netns=place.services)
    deadline = time.monotonic() + timeout_s
    while world.proc.poll() is None:
        launcher.check_running()
        if time.monotonic() > deadline:
            raise AssertionError(f"the world did not finish within {timeout_s} s: {read_text(world.log)[-1500:]}")
        time.sleep(0.2)
    assert world.proc.returncode == 0, read_text(world.log)[-2000:]
    launcher.stop(["robot1", "robot2", "scheduler", "map_server"])
    time.sleep(0.5)  # the final stats reach the recorder before it drains
    launcher.stop(["recorder"], timeout_s=20.0)
    meta = read_metadata(str(mcap))
    return summarize(iter_messages(str(mcap)), meta)


def make_bundle(tmp: Path, namespace: str, security: str, *, acl: bool = True, hosts: Sequence[str] = ()) -> Bundle:
    return write_bundle(tmp, namespace, (1, 2), security, hosts=hosts, acl=acl)  # type: ignore[arg-type]

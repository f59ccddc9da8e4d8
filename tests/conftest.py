"""Shared fixtures: the paper's data folder and process tests that always clean up."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
PAPER_MAP = SHARED / "maps" / "paper-factory" / "map.yaml"


def pytest_configure(config: pytest.Config) -> None:
    """One design cache for every ``fleet up`` of the session (each process the tests start
    inherits it), in a folder of the session's own rather than the user's ~/.cache."""
    if "FLEET_CACHE_DIR" not in os.environ:
        folder = tempfile.mkdtemp(prefix="fleet-test-cache-")
        os.environ["FLEET_CACHE_DIR"] = folder
        config.add_cleanup(lambda: shutil.rmtree(folder, ignore_errors=True))


@pytest.fixture
def paper_map() -> Path:
    """The authors' floor map, read from ../shared (never copied into the repository)."""
    if not PAPER_MAP.exists():
        pytest.skip(f"the paper's map is not at {PAPER_MAP} (../shared is absent)")
    return PAPER_MAP


class Processes:
    """Child processes of one test, each in its own process group, killed on the way out."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, args: list[str], log: Path | None = None, **kw: object) -> subprocess.Popen[bytes]:
        out = open(log, "wb") if log is not None else subprocess.DEVNULL
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", *args], stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True, env=env, **kw)  # type: ignore[arg-type]
        if log is not None:
            out.close()  # type: ignore[union-attr]
        self.procs.append(proc)
        return proc

    def kill_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass


@pytest.fixture
def processes() -> Iterator[Processes]:
    procs = Processes()
    try:
        yield procs
    finally:
        procs.kill_all()

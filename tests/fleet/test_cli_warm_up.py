"""A process started on its own (``fleet robot`` on a robot's machine, or by the test harness)
compiles its kernels before it opens its session, not at its first plan or merge."""

from __future__ import annotations

import logging
import importlib
import threading
from typing import Any

import pytest
from typer.testing import CliRunner

import fleet.grid
import fleet.runtime.transport
import robot_agent.astar
import simworld.raycast
from fleet.cli import app
from fleet.launch.kernels import kernel_modules
from fleet.launch.up import PRELOAD

app_mod = importlib.import_module("fleet.cli.app")  # fleet.cli's `app` is the Typer app

pytestmark = pytest.mark.timeout(120)


class _NoSession(Exception):
    pass


@pytest.mark.parametrize(("args", "kernels"), [
    (["robot", "--id", "1"], ["fleet.grid", "robot_agent.astar"]),
    (["map-server"], ["fleet.grid"]),
    (["world", "--duration", "1"], ["simworld.raycast"]),
])
def test_kernels_are_warmed_up_before_the_session_opens(monkeypatch: pytest.MonkeyPatch, tmp_path: Any,
                                                        args: list[str], kernels: list[str]) -> None:
    events: list[str] = []
    for module in (fleet.grid, robot_agent.astar, simworld.raycast):
        monkeypatch.setattr(module, "warm_up", lambda name=module.__name__: events.append(name))

    def no_session(*_a: Any, **_k: Any) -> Any:
        events.append("session")
        raise _NoSession

    monkeypatch.setattr(fleet.runtime.transport, "open_session", no_session)
    # No signal handlers in the test process: the stop event and the logger only.
    monkeypatch.setattr(app_mod, "_session_and_stop",
                        lambda shared, name, mode="client": (logging.getLogger(name), threading.Event(), None))
    result = CliRunner().invoke(app, [*args, "--set", "grid.resolution_m=0.05"], catch_exceptions=True)
    assert isinstance(result.exception, _NoSession), result.output
    assert events == [*kernels, "session"], events


def test_the_fork_server_warms_up_every_kernel_of_the_table() -> None:
    """Each kernel module once, in the table's order: every module with a warm_up that any
    process runs (a new kernel module goes into fleet.launch.kernels.KERNELS)."""
    assert [p for p in PRELOAD if p.endswith(":warm_up")] == [f"{m}:warm_up" for m in kernel_modules()]
    assert set(kernel_modules()) == {"fleet.grid", "robot_agent.astar", "simworld.raycast"}

"""The command line refuses what it cannot do in one line with exit code 2 (issue 14 item 6),
and ``--robots N`` places robots on any map (item 5)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from fleet import __version__

pytestmark = pytest.mark.timeout(120)

TB3 = Path(__file__).resolve().parents[1] / "data" / "scenarios" / "turtlebot3_world.toml"
TB3_MAP = TB3.parents[1] / "maps" / "turtlebot3_world" / "map.yaml"


def fleet(*args: str, timeout_s: float = 90.0) -> subprocess.CompletedProcess[str]:
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def one_line_error(res: subprocess.CompletedProcess[str], *words: str) -> None:
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("fleet: error:"), res.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_version_and_shell_completion() -> None:
    res = fleet("--version")
    assert res.returncode == 0 and res.stdout.strip() == __version__
    helptext = fleet("--help").stdout
    assert "--install-completion" in helptext and "--show-completion" in helptext


def test_an_unknown_log_level_is_a_usage_error(tmp_path: Path) -> None:
    one_line_error(fleet("up", "--log-level", "verbose", "--duration", "1", "--out", str(tmp_path / "o")),
                   "--log-level", "verbose")
    one_line_error(fleet("scheduler", "--log-level", "loud", "--connect", "tcp/127.0.0.1:1"), "--log-level")


def test_up_takes_a_map(tmp_path: Path) -> None:
    # The default scenario's factory zones lie off the TurtleBot3 world (5 x 5 m): refused against that map.
    res = fleet("up", "--map", str(TB3_MAP), "--duration", "1", "--out", str(tmp_path / "o"), "--no-progress")
    one_line_error(res, "zones.C", "is outside the map")


def test_replay_without_a_router_says_to_start_one(tmp_path: Path) -> None:
    from tests.fleet.synthetic_log import build_run

    run = build_run(tmp_path / "log", ticks=5)
    res = fleet("replay", str(run.mcap), "--connect", "tcp/127.0.0.1:1", "--no-progress")
    one_line_error(res, "no Zenoh router answers at tcp/127.0.0.1:1", "fleet router")
    assert ".rs:" not in res.stderr


# ----------------------------------------------------------------- --robots N on any map


def test_thirty_robots_on_the_default_floor_fill_the_staging_lattice_then_free_vertices() -> None:
    """``fleet up --robots 30`` stopped with a ValueError traceback: the staging lattice has
    42 poses and the launcher asked it for twice the fleet."""
    from fleet.default_map import DEFAULT_STARTS, default_starts
    from fleet.launch.options import common, load_scenario_checked

    c = common([], [], "fleet", None, [], None, "info")
    for n in (21, 30, 60):
        scenario, _, _ = load_scenario_checked("default", n, None, c.cfg, seed=0)
        assert scenario.robot_ids() == list(range(1, n + 1))
        lattice = {p[:2] for p in default_starts(DEFAULT_STARTS)}
        on_lattice = sum(1 for r in scenario.robots if r.pose[:2] in lattice)
        assert on_lattice == min(n, DEFAULT_STARTS), (n, on_lattice)  # the hand-made layout first
        for i, r in enumerate(scenario.robots):
            for s in scenario.robots[i + 1:]:
                assert math.dist(r.pose[:2], s.pose[:2]) >= 1.0


def test_extra_robots_stand_on_the_main_component_apart_and_follow_the_seed() -> None:
    from fleet.grid import label_components
    from fleet.launch.options import common, load_scenario_checked

    c = common([], [], "fleet", None, [], None, "info", scenario=str(TB3))
    a, _, grid = load_scenario_checked(str(TB3), 8, None, c.cfg, seed=0)
    b, _, _ = load_scenario_checked(str(TB3), 8, None, c.cfg, seed=0)
    other, _, _ = load_scenario_checked(str(TB3), 8, None, c.cfg, seed=1)
    assert a == b  # reproducible
    assert a.robot_ids() == other.robot_ids() == list(range(1, 9))  # the ids do not depend on the seed
    assert [r.pose for r in a.robots[3:]] != [r.pose for r in other.robots[3:]]  # the poses do
    labels = label_components(grid.vertices)
    main = {int(labels[tuple(grid.world_to_cell([r.pose[:2]])[0])]) for r in a.robots}
    assert len(main) == 1 and 0 not in main
    for i, r in enumerate(a.robots):
        for s in a.robots[i + 1:]:
            assert math.dist(r.pose[:2], s.pose[:2]) >= 1.0

"""The realtime world's start barrier (issue 17 item 4), over a loopback router.

A stand-in robot 1 answers every clock with a command, but its first ``SLOW_TICKS`` answers
take ``SLOW_S`` each: a process still settling (first plans, first deliveries on new
routes). With the barrier, those ticks wait for it and no tick of the run is stepped
without its command; real time then runs from the barrier's last tick. Without it
(``world.start_barrier_ticks = 0``) the world steps those ticks without robot 1, which is
what a large fleet's first second of late ticks was.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from fleet.config import load_config
from fleet.mapio import read_ros_map
from fleet.messages import Clock, Command, key_of, robot_token
from fleet.runtime.loopback import loopback_router, loopback_session, unique_namespace, wait_until
from fleet.scenario import load_scenario
from simworld.node import WorldProcess
from simworld.physics import World

pytestmark = pytest.mark.timeout(60)

SCENARIOS = Path(__file__).resolve().parents[2] / "fleet" / "data" / "scenarios"
SLOW_TICKS = 3
SLOW_S = 0.35
TICKS = 20


def _run(barrier: int, *, answers: bool = True, wait_s: float = 5.0, slow_steps: dict[int, float] | None = None,
         slow_answers: int = SLOW_TICKS) -> tuple[list[Clock], list[float], str, WorldProcess]:
    """Run the realtime world for TICKS ticks with the stand-in robot (which sends nothing
    unless ``answers``; its first ``slow_answers`` answers take SLOW_S each); the world's step
    of tick k takes ``slow_steps[k]`` s more. Returns the clocks, their wall receive times, the
    world's log and the world process."""
    cfg = load_config(None, "<test>", [f"world.start_barrier_ticks={barrier}", f"world.lockstep_wait_s={wait_s}"])
    scenario = load_scenario(SCENARIOS / "default.toml")
    world = World(scenario, read_ros_map(scenario.map_yaml), cfg, np.random.default_rng(0))
    if slow_steps:
        step = world.step

        def slow_step(commands: dict[int, tuple[float, float]]) -> object:
            time.sleep(slow_steps.get(world.tick, 0.0))
            return step(commands)

        world.step = slow_step  # type: ignore[method-assign,assignment]
    ns, stop = unique_namespace("barrier"), threading.Event()
    log = logging.getLogger(f"test.barrier.{barrier}")
    records: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda record: records.append(record.getMessage())  # type: ignore[method-assign]
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    clocks: list[Clock] = []
    walls: list[float] = []
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as s_world, \
            loopback_session(endpoint) as s_robot:
        seq = [0]

        def on_clock(sample: zenoh.Sample) -> None:  # runs on a Zenoh thread: answers in turn
            clock = Clock.decode(sample.payload.to_bytes())
            clocks.append(clock)
            walls.append(time.monotonic())
            if not answers:
                return
            if clock.tick < slow_answers:
                time.sleep(SLOW_S)
            seq[0] += 1
            cmd = Command(stamp=clock.stamp, seq=seq[0], robot_id=1, tick=clock.tick, v=0.0, w=0.0)
            s_robot.put(f"{ns}/{key_of(Command, id=1)}", cmd.encode())

        sub = s_robot.declare_subscriber(f"{ns}/{key_of(Clock)}", on_clock)
        token = s_robot.liveliness().declare_token(f"{ns}/alive/{robot_token(1)}")
        process = WorldProcess(s_world, ns, cfg, world, False, stop, log, wait_for=(robot_token(1),),
                               start_timeout_s=20.0)
        try:
            process.run(TICKS * cfg.controller.sample_time_s)
            # The last clocks may still be on their way to the stand-in's callback thread.
            wait_until(lambda: len(clocks) >= TICKS, 10.0)
        finally:
            token.undeclare()
            sub.undeclare()
            log.removeHandler(handler)
    return clocks, walls, "\n".join(records), process


def test_the_first_ticks_wait_for_a_settling_robot_then_real_time_runs() -> None:
    barrier = 5
    clocks, walls, log, _ = _run(barrier)
    assert [c.tick for c in clocks] == list(range(TICKS)), [c.tick for c in clocks]
    # Clock k+1 lists the robots whose command of tick k the world stepped with.
    stepped_without = [c.tick - 1 for c in clocks[1:] if 1 not in c.robots]
    assert stepped_without == [], stepped_without
    gaps = np.diff(walls)
    assert (gaps[:SLOW_TICKS] >= SLOW_S - 0.02).all(), gaps  # the barrier waited for the slow answers
    after = gaps[barrier:]  # real time from the barrier's last tick: one period a tick
    assert np.median(after) == pytest.approx(0.1, abs=0.02), after
    assert f"start barrier: {barrier} ticks" in log and "real time from tick 5" in log, log


def test_without_the_barrier_the_settling_ticks_are_stepped_without_the_robot() -> None:
    clocks, _walls, log, _ = _run(0)
    stepped_without = [c.tick - 1 for c in clocks[1:] if 1 not in c.robots]
    assert set(stepped_without) >= {0, 1}, stepped_without  # the control: the test can fail
    assert "start barrier" not in log


def test_a_robot_that_never_answers_holds_the_start_for_the_lockstep_wait_in_all() -> None:
    clocks, walls, log, _ = _run(10, answers=False, wait_s=1.0)
    assert [c.tick for c in clocks] == list(range(TICKS))
    # One wait of world.lockstep_wait_s (1 s) for the whole barrier, not one per barrier tick
    # (which would be 10 s), with 3 s for a loaded host's delivery delays.
    assert walls[-1] - walls[0] < 1.0 + (TICKS - 1) * 0.1 + 3.0, walls[-1] - walls[0]
    assert log.count("the start barrier ends without robot 1") == 1, log


def test_a_world_that_falls_behind_moves_its_schedule_instead_of_stepping_the_robot_blind() -> None:
    # The world's own step of tick 5 takes 0.35 s (three and a half periods): catching up
    # would step ticks 6 to 8 at once, before any command of theirs could come.
    clocks, walls, log, process = _run(0, slow_steps={5: 0.35}, slow_answers=0)
    assert [c.tick for c in clocks] == list(range(TICKS))
    stepped_without = [c.tick - 1 for c in clocks[1:] if 1 not in c.robots]
    assert stepped_without == [], stepped_without
    # Every tick after it still gave the robot time to answer: the world publishes them at least
    # half a period (50 ms) apart, where catching up would publish ticks 6 to 8 within a few ms.
    # These are receipt times, so one late delivery can shorten a gap by a loaded host's jitter
    # (a fresh clone's suite saw 36 ms): 20 ms still tells the two apart.
    gaps = np.diff(walls)
    assert (gaps[6:] >= 0.02).all(), gaps
    assert process.slipped_ticks >= 1 and process.slipped_s == pytest.approx(0.3, abs=0.1), process.slipped_s
    assert "the world is behind real time" in log and "fell behind real time at" in log, log


def test_without_time_to_answer_the_ticks_after_a_slow_step_are_stepped_blind(monkeypatch: pytest.MonkeyPatch) -> None:
    # The control: with no answer time guaranteed the test above can fail.
    import simworld.node

    monkeypatch.setattr(simworld.node, "MIN_ANSWER_FRACTION", 0.0)
    clocks, _walls, _log, _ = _run(0, slow_steps={5: 0.35}, slow_answers=0)
    stepped_without = [c.tick - 1 for c in clocks[1:] if 1 not in c.robots]
    assert 6 in stepped_without, stepped_without

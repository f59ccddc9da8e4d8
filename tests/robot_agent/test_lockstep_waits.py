"""What a lockstep robot waits for at clock k (robot_agent.node.RobotProcess.lockstep_tick),
over a loopback router: a path a neighbour's status names that never comes is waited for
once, not at every tick its status names it (the path is sent once, at its replan)."""

from __future__ import annotations

import logging
import threading

import numpy as np
import pytest

from fleet.config import load_config
from fleet.messages import Clock, RobotState, RobotStatus
from fleet.runtime.loopback import loopback_router, loopback_session, unique_namespace
from robot_agent.node import RobotProcess


def _status(rid: int, tick: int, path_tick: int) -> RobotStatus:
    return RobotStatus(stamp=0.1 * tick, seq=tick + 1, robot_id=rid, tick=tick, x=3.0, y=0.0, theta=0.0, v=0.0,
                       w=0.0, phase="moving", task_id=1, goal=np.zeros(2), waypoint=np.zeros(2), set_index=-1,
                       map_version=0, priority=0, rejected=0, path_tick=path_tick)


class _Replica:
    version = 0


@pytest.mark.process
@pytest.mark.timeout(30)
def test_a_path_that_never_comes_is_waited_for_once() -> None:
    cfg = load_config(None, overrides=["traffic.hear_every_robot=true"])
    wait_s = cfg.world.lockstep_wait_s
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as session:
        proc = RobotProcess(session, unique_namespace("waits"), cfg, 1, design=None,  # type: ignore[arg-type]
                            stop=threading.Event(), log=logging.getLogger("test.waits"))
        try:
            proc.replica = _Replica()  # type: ignore[assignment]
            processed: list[int] = []
            proc.process = lambda k, state: (processed.append(k), setattr(proc, "done_tick", k))  # type: ignore[method-assign]
            path_of_2 = 40  # robot 2's statuses name its path of tick 40, which never came

            def tick(k: int, now_s: float, clock_since_s: float) -> None:
                proc.statuses.setdefault(2, {})[k - 1] = _status(2, k - 1, path_of_2)
                proc.states[k] = RobotState(stamp=0.1 * k, seq=k, robot_id=1, tick=k, x=0.0, y=0.0, theta=0.0, v=0.0,
                                            w=0.0, scan=False, watchdog=False, collisions=0)
                proc.clock = Clock(stamp=0.1 * k, seq=k, tick=k, dt_s=0.1, lockstep=True, map_version=0,
                                   robots=(1, 2))
                proc.now_s, proc.clock_since_s = now_s, clock_since_s
                proc.lockstep_tick(proc.clock)

            tick(50, 100.0, 100.0)
            assert processed == []  # waiting for path 40 of robot 2
            tick(50, 100.0 + wait_s + 0.1, 100.0)
            assert processed == [50]  # the wait ran out: on without it
            tick(51, 200.0, 200.0)
            assert processed == [50, 51]  # not waited for again
            path_of_2 = 45  # a new path named, and not yet here: waited for
            tick(52, 300.0, 300.0)
            assert processed == [50, 51]
        finally:
            proc.node.close()


@pytest.mark.process
@pytest.mark.timeout(30)
def test_the_wait_runs_from_the_first_tick_waited_on_not_from_the_newest_clock() -> None:
    """A world that steps on without this robot sends a new clock every few tenths of a
    second; the robot's wait must still run out lockstep_wait_s after it began."""
    cfg = load_config(None, overrides=["traffic.hear_every_robot=true"])
    wait_s = cfg.world.lockstep_wait_s
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as session:
        proc = RobotProcess(session, unique_namespace("waits"), cfg, 1, design=None,  # type: ignore[arg-type]
                            stop=threading.Event(), log=logging.getLogger("test.waits"))
        try:
            proc.replica = _Replica()  # type: ignore[assignment]
            processed: list[int] = []
            proc.process = lambda k, state: (processed.append(k), setattr(proc, "done_tick", k))  # type: ignore[method-assign]
            t0 = 100.0
            for i in range(int(wait_s / 0.25) + 4):  # a clock every 0.25 s, each naming a path that never comes
                k, now = 50 + i, t0 + 0.25 * i
                proc.statuses.setdefault(2, {})[k - 1] = _status(2, k - 1, 1000 + k)
                proc.states[k] = RobotState(stamp=0.1 * k, seq=k, robot_id=1, tick=k, x=0.0, y=0.0, theta=0.0,
                                            v=0.0, w=0.0, scan=False, watchdog=False, collisions=0)
                proc.clock = Clock(stamp=0.1 * k, seq=k, tick=k, dt_s=0.1, lockstep=True, map_version=0, robots=(1, 2))
                proc.now_s, proc.clock_since_s = now, now
                proc.lockstep_tick(proc.clock)
                if processed:
                    break
            assert processed and proc.now_s - t0 >= wait_s - 1e-9 and proc.now_s - t0 < wait_s + 0.5, \
                (processed, proc.now_s - t0)
        finally:
            proc.node.close()


@pytest.mark.process
@pytest.mark.timeout(30)
def test_after_its_own_link_came_back_a_robot_does_not_wait_for_what_it_lost() -> None:
    """This robot's own token went and came back (its link did): the neighbours' statuses
    of the ticks up to the first clock after the return may be lost, and are not waited for.
    Later ticks are."""
    cfg = load_config(None, overrides=["traffic.hear_every_robot=true"])
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as session:
        proc = RobotProcess(session, unique_namespace("waits"), cfg, 1, design=None,  # type: ignore[arg-type]
                            stop=threading.Event(), log=logging.getLogger("test.waits"))
        try:
            proc.replica = _Replica()  # type: ignore[assignment]
            processed: list[int] = []
            proc.process = lambda k, state: (processed.append(k), setattr(proc, "done_tick", k))  # type: ignore[method-assign]

            def tick(k: int, now_s: float) -> None:
                proc.states[k] = RobotState(stamp=0.1 * k, seq=k, robot_id=1, tick=k, x=0.0, y=0.0, theta=0.0, v=0.0,
                                            w=0.0, scan=False, watchdog=False, collisions=0)
                proc.clock = Clock(stamp=0.1 * k, seq=k, tick=k, dt_s=0.1, lockstep=True, map_version=0,
                                   robots=(1, 2))
                proc.now_s, proc.clock_since_s = now_s, now_s
                proc.lockstep_tick(proc.clock)

            proc.clock = Clock(stamp=7.0, seq=1, tick=70, dt_s=0.1, lockstep=True, map_version=0, robots=(1, 2))
            proc.on_robot_liveliness(proc.token, False)
            proc.on_robot_liveliness(proc.token, True)  # back while the newest clock is 70
            tick(71, 100.0)  # robot 2's status of 70 never came: not waited for
            assert processed == [71]
            tick(72, 101.0)  # nor of 71 is here: waited for, as always
            assert processed == [71]
        finally:
            proc.node.close()

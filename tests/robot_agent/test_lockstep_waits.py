"""What a lockstep robot waits for at clock k (robot_agent.node.RobotProcess.lockstep_tick),
over a loopback router, with the tick's processing stubbed out: a path that never comes is
waited for once, the wait runs from the first tick waited on, and after the robot's own link
came back it does not wait for the neighbours' inputs it may have lost."""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from fleet.config import load_config
from fleet.messages import Clock, RobotState, RobotStatus
from fleet.runtime.loopback import loopback_router, loopback_session, unique_namespace
from robot_agent.node import RobotProcess

pytestmark = [pytest.mark.process, pytest.mark.timeout(30)]
CFG = load_config(None, overrides=["traffic.hear_every_robot=true"])
WAIT_S = CFG.world.lockstep_wait_s


def _status(rid: int, tick: int, path_tick: int) -> RobotStatus:
    return RobotStatus(stamp=0.1 * tick, seq=tick + 1, robot_id=rid, tick=tick, x=3.0, y=0.0, theta=0.0, v=0.0,
                       w=0.0, phase="moving", task_id=1, goal=np.zeros(2), waypoint=np.zeros(2), set_index=-1,
                       map_version=0, priority=0, rejected=0, path_tick=path_tick)


class _Replica:
    version = 0


class Robot:
    """Robot 1 beside robot 2, whose statuses the test writes in; ``processed``: the ticks
    ``lockstep_tick`` went on with."""

    def __init__(self, proc: RobotProcess) -> None:
        self.proc, self.processed = proc, []  # type: list[int]
        proc.replica = _Replica()  # type: ignore[assignment]
        proc.process = lambda k, state: (self.processed.append(k), setattr(proc, "done_tick", k))  # type: ignore[method-assign]

    def tick(self, k: int, now_s: float, path_of_2: int | None = None) -> None:
        """Clock ``k`` arrives at ``now_s``; with ``path_of_2``, robot 2's status of k-1 (naming that path) too."""
        proc = self.proc
        if path_of_2 is not None:
            proc.statuses.setdefault(2, {})[k - 1] = _status(2, k - 1, path_of_2)
        proc.states[k] = RobotState(stamp=0.1 * k, seq=k, robot_id=1, tick=k, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0,
                                    scan=False, watchdog=False, collisions=0)
        proc.clock = Clock(stamp=0.1 * k, seq=k, tick=k, dt_s=0.1, lockstep=True, map_version=0, robots=(1, 2))
        proc.now_s, proc.clock_since_s = now_s, now_s
        proc.lockstep_tick(proc.clock)


@contextmanager
def robot() -> Iterator[Robot]:
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as session:
        proc = RobotProcess(session, unique_namespace("waits"), CFG, 1, design=None,  # type: ignore[arg-type]
                            stop=threading.Event(), log=logging.getLogger("test.waits"))
        try:
            yield Robot(proc)
        finally:
            proc.node.close()


def test_a_path_that_never_comes_is_waited_for_once() -> None:
    with robot() as r:
        r.tick(50, 100.0, path_of_2=40)  # robot 2's status names its path of tick 40, which never came
        assert r.processed == []
        r.proc.now_s = 100.0 + WAIT_S + 0.1
        r.proc.lockstep_tick(r.proc.clock)  # type: ignore[arg-type]
        assert r.processed == [50]  # the wait ran out: on without it
        r.tick(51, 200.0, path_of_2=40)
        assert r.processed == [50, 51]  # not waited for again
        r.tick(52, 300.0, path_of_2=45)  # a new path named, and not yet here: waited for
        assert r.processed == [50, 51]


def test_the_wait_runs_from_the_first_tick_waited_on_not_from_the_newest_clock() -> None:
    """A world that steps on without this robot sends a new clock every few tenths of a
    second; the robot's wait must still run out lockstep_wait_s after it began."""
    with robot() as r:
        t0 = 100.0
        for i in range(int(WAIT_S / 0.25) + 4):  # a clock every 0.25 s, each naming a path that never comes
            r.tick(50 + i, t0 + 0.25 * i, path_of_2=1050 + i)
            if r.processed:
                break
        waited = r.proc.now_s - t0
        assert r.processed and WAIT_S - 1e-9 <= waited < WAIT_S + 0.5, (r.processed, waited)


def test_after_its_own_link_came_back_a_robot_does_not_wait_for_what_it_lost() -> None:
    """This robot's own token went and came back (its link did): the neighbours' statuses
    of the ticks up to the first clock after the return may be lost, and are not waited for.
    Later ticks are."""
    with robot() as r:
        r.proc.clock = Clock(stamp=7.0, seq=1, tick=70, dt_s=0.1, lockstep=True, map_version=0, robots=(1, 2))
        r.proc.on_robot_liveliness(r.proc.token, False)
        r.proc.on_robot_liveliness(r.proc.token, True)  # back while the newest clock is 70
        r.tick(71, 100.0)  # robot 2's status of 70 never came: not waited for
        assert r.processed == [71]
        r.tick(72, 101.0)  # nor is its status of 71 here: waited for, as always
        assert r.processed == [71]

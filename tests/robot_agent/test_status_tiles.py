"""A robot process hears the statuses of the tiles round it only (issue 17 item 1): over a
loopback router, a far robot's statuses never reach its inbox, a near one's do, and moving
the robot moves what it hears. Counted at the inbox (Zenoh deliveries), before decoding."""

from __future__ import annotations

import logging
import threading
from typing import Any

import numpy as np
import pytest

from fleet.config import FleetConfig, load_config
from fleet.messages import Clock, RobotState, RobotStatus, status_key
from fleet.runtime.loopback import loopback_router, loopback_session, unique_namespace, wait_until
from fleet.runtime.node import Node
from fleet.tiles import tile_of
from robot_agent.node import RobotProcess

NEAR_XY = (3.0, 1.0)  # 3.2 m from the robot at the origin: within R_C
FAR_XY = (40.0, 30.0)  # 50 m away: five tiles off


def _status(rid: int, tick: int, xy: tuple[float, float]) -> RobotStatus:
    return RobotStatus(stamp=0.1 * tick, seq=tick + 1, robot_id=rid, tick=tick, x=xy[0], y=xy[1], theta=0.0, v=0.0,
                       w=0.0, phase="idle", task_id=-1, goal=np.zeros(2), waypoint=np.asarray(xy, float), set_index=-1,
                       map_version=0, priority=0, rejected=0)


def _state(tick: int, xy: tuple[float, float]) -> RobotState:
    return RobotState(stamp=0.1 * tick, seq=tick + 1, robot_id=1, tick=tick, x=xy[0], y=xy[1], theta=0.0, v=0.0,
                      w=0.0, scan=False, watchdog=False, collisions=0)


def _heard(proc: RobotProcess, others: Node, cfg: FleetConfig, ticks: range,
           where: dict[int, tuple[float, float]], expect: int, timeout_s: float = 5.0) -> dict[int, int]:
    """Publish robots' statuses for ``ticks`` from ``others`` and count, per robot, the samples
    that reach ``proc``'s inbox (dispatched as the robot does), waiting (``timeout_s`` at most) for
    the last one of robot ``expect``."""
    counts = {rid: 0 for rid in where}
    for k in ticks:
        for rid, xy in where.items():
            others.put(status_key(rid, tile_of(*xy, cfg.traffic.tile_side_m)), _status(rid, k, xy))
    last = ticks[-1]

    def drain() -> bool:
        item = proc.node.get(0.05)
        while item is not None:
            key, payload = item
            rid = int(key.split("/")[1])
            counts[rid] += 1
            proc.routes.dispatch(key, payload)
            item = proc.node.get(0.0)
        return last in proc.statuses.get(expect, {})

    wait_until(drain, timeout_s=timeout_s)
    drain()
    return counts


def _robot(session: Any, ns: str, cfg: FleetConfig) -> RobotProcess:
    proc = RobotProcess(session, ns, cfg, 1, design=None, stop=threading.Event(),  # type: ignore[arg-type]
                        log=logging.getLogger("test.tiles"))
    proc.listen()
    return proc


@pytest.mark.process
@pytest.mark.timeout(30)
@pytest.mark.parametrize("hear_all", [False, True])
def test_a_far_robots_status_is_not_delivered_and_a_near_ones_is(hear_all: bool) -> None:
    cfg = load_config(None, overrides=(f"traffic.hear_every_robot={str(hear_all).lower()}",))
    ns = unique_namespace("tiles")
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as s1, \
            loopback_session(endpoint) as s2:
        proc = _robot(s1, ns, cfg)
        others = Node(s2, ns, "others", logging.getLogger("test.tiles.others"), threading.Event())
        try:
            # Two ticks at the origin: the block round (0, 0) is in place and the start's
            # subscription to every tile is gone (unless the robot hears every robot).
            proc.move_tiles(0, _state(0, (0.0, 0.0)))
            proc.move_tiles(1, _state(1, (0.0, 0.0)))
            # Until the router has the robot's subscriptions, a put may be lost: warm up.
            for k in range(50):
                if _heard(proc, others, cfg, range(k, k + 1), {2: NEAR_XY}, 2, 0.2)[2]:
                    break
            counts = _heard(proc, others, cfg, range(100, 130), {2: NEAR_XY, 3: FAR_XY}, 3 if hear_all else 2)
            assert counts[2] == 30  # every status of the near robot is delivered
            if hear_all:
                assert counts[3] == 30  # the baseline: the far one's too (so this test can fail)
                return
            assert counts[3] == 0  # the far robot's never reach this process, not even its inbox
            assert 3 not in proc.statuses
            # The robot drives over to the far robot (one tile a tick here: the moves are
            # what is tested, not the speed); once there it hears it, and not the other.
            x, y = 0.0, 0.0
            k = 2
            while tile_of(x, y, cfg.traffic.tile_side_m) != tile_of(*FAR_XY, cfg.traffic.tile_side_m):
                x, y = min(x + 4.0, FAR_XY[0]), min(y + 3.0, FAR_XY[1])
                proc.move_tiles(k, _state(k, (x, y)))
                k += 1
            proc.move_tiles(k, _state(k, (x, y)))  # the old tiles go one tick after the move
            for j in range(50):
                if _heard(proc, others, cfg, range(200 + j, 201 + j), {3: FAR_XY}, 3, 0.2)[3]:
                    break
            counts = _heard(proc, others, cfg, range(300, 330), {2: NEAR_XY, 3: FAR_XY}, 3)
            assert counts == {2: 0, 3: 30}
            assert len(proc.tile_subscribers) == 9
        finally:
            proc.node.close()
            others.close()


@pytest.mark.process
@pytest.mark.timeout(30)
def test_realtime_forgets_a_stale_neighbour_out_of_range_and_stops_for_one_in_range() -> None:
    """A neighbour that left the tiles a robot hears is no longer heard and its last status
    goes stale: beyond R_C it is forgotten (it is heard again when it comes back); within
    R_C a stale status still makes the robot stop ("silent"), as before tiles."""
    cfg = load_config(None)
    ns = unique_namespace("tiles_rt")
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as s1:
        proc = _robot(s1, ns, cfg)
        try:
            proc.clock = Clock(stamp=0.0, seq=1, tick=100, dt_s=0.1, lockstep=False, map_version=0)
            old = 100 - int(round((cfg.traffic.neighbour_timeout_s + 0.5) / 0.1))
            far = (cfg.traffic.comm_radius_m + 1.0, 0.0)
            for rid, xy in ((2, NEAR_XY), (3, far)):
                proc.statuses[rid] = {old: _status(rid, old, xy)}
            proc.statuses[4] = {99: _status(4, 99, far)}  # fresh: kept, whatever its distance
            others = {s.robot_id: s.phase for s in proc.neighbours(100, _state(100, (0.0, 0.0)))}
            assert others == {2: "silent", 4: "idle"}
            assert 3 not in proc.statuses
        finally:
            proc.node.close()

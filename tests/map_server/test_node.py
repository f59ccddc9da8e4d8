"""The map server: its pure part (which ray batches are merged when, the snapshot codec) and,
over a loopback router, how a restarted server learns the fleet's map version."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import numpy as np
import pytest

from fleet.grid import GridGraph
from fleet.mapio import FREE, OCCUPIED, OccupancyMap
from fleet.messages import RayBatch
from fleet.grid import decode_grid, encode_grid
from fleet.merge import MapMerger
from fleet.config import load_config
from fleet.mapio import read_ros_map
from fleet.runtime.loopback import loopback_router, loopback_session, unique_namespace, wait_until
from fleet.scenario import load_scenario
from map_server.node import MapServerProcess
from simworld.node import WorldProcess
from simworld.physics import World

SCENARIOS = Path(__file__).resolve().parents[2] / "fleet" / "data" / "scenarios"


def _grid() -> GridGraph:
    data = np.full((60, 60), FREE, dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    return GridGraph.from_occupancy(OccupancyMap(data, 0.05, (0.0, 0.0)), 0.2)


def _batch(robot: int, tick: int, origin: tuple[float, float], end: tuple[float, float], hit: bool) -> RayBatch:
    return RayBatch(stamp=tick * 0.1, seq=tick, robot_id=robot, tick=tick, origin=np.array(origin),
                    ends=np.array([end], np.float32), hit=np.array([hit], np.uint8))


def test_a_tick_is_merged_once_all_expected_batches_are_in_and_in_robot_order() -> None:
    a, b = MapMerger(_grid()), MapMerger(_grid())
    b1 = _batch(1, 4, (1.0, 1.0), (1.5, 1.5), True)
    b2 = _batch(2, 4, (2.0, 2.0), (1.5, 1.5), False)  # a free pass over robot 1's hit
    a.add(b1)
    assert not a.ready(4, {1, 2})
    a.add(b2)
    b.add(b2)
    b.add(b1)  # arrival order differs
    assert a.ready(4, {1, 2}) and b.ready(4, {1, 2})
    ca, va, na = a.merge_tick(4)
    cb, vb, nb = b.merge_tick(4)
    assert na == nb == 2 and np.array_equal(ca, cb) and np.array_equal(va, vb)
    assert a.grid.content_hash() == b.grid.content_hash()
    assert a.tick == 5 and a.pending == {}
    # The hit wins over the free pass of the same tick.
    rc = a.grid.world_to_cell(np.array([[1.5, 1.5]]))[0]
    assert a.grid.occ[rc[0], rc[1]]


def test_older_ticks_are_forgotten_and_empty_ticks_still_count() -> None:
    m = MapMerger(_grid())
    m.add(_batch(1, 2, (1.0, 1.0), (1.2, 1.0), True))
    m.add(_batch(1, 3, (1.0, 1.0), (1.2, 1.0), True))
    v0 = m.grid.version
    m.merge_tick(3)
    assert 2 not in m.pending and m.grid.version == v0 + 1
    cells, values, rays = m.merge_tick(4)  # nobody sent anything: an empty merge, version + 1
    assert rays == 0 and m.grid.version == v0 + 2


def test_snapshot_codec_round_trip() -> None:
    g = _grid()
    g.update(np.array([[1.0, 1.0]]), np.array([[2.0, 2.0]]), np.array([True]))
    back = decode_grid(encode_grid(g))
    assert back.content_hash() == g.content_hash() and back.version == g.version
    assert np.array_equal(back.vertices, g.vertices)


@pytest.mark.process
@pytest.mark.timeout(60)
def test_a_restarted_map_server_asks_the_world_for_the_fleets_version() -> None:
    """Issue 11, item 5: the server learns the version to continue past from the world at
    once, not from a clock that may have come before its subscription."""
    cfg = load_config(None)
    scenario = load_scenario(SCENARIOS / "default.toml")
    world = World(scenario, read_ros_map(scenario.map_yaml), cfg, np.random.default_rng(0))
    ns, stop, log = unique_namespace("mapver"), threading.Event(), logging.getLogger("test.mapver")
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as s_world, \
            loopback_session(endpoint) as s_map:
        world_process = WorldProcess(s_world, ns, cfg, world, True, stop, log)
        grid = _grid()
        grid.version = 10  # the snapshot a restarted server resumes from
        server = MapServerProcess(s_map, ns, cfg, grid, None, stop, log)
        try:
            world_process.declare()
            world_process.map_version = 75  # the fleet has seen deltas up to 75
            assert wait_until(server.ask_world_version, 10.0), "no world answered world/map_version"
            assert server.synced and grid.version == 76
            # The continuation delta reaches the world (which subscribes to map/delta), with its hash.
            assert wait_until(lambda: world_process.routes.drain(0.05) or world_process.map_version == 76, 10.0)
        finally:
            server.node.close()
            world_process.node.close()


@pytest.mark.process
@pytest.mark.timeout(60)
def test_statuses_are_heard_only_while_no_clock_names_the_robots_poses() -> None:
    """The ray origins' poses come from the clock's rows; statuses are heard only until a
    clock has them (and again for a clock without them: a world from before the rows)."""
    from fleet.messages import Clock, RobotStatus, status_key
    from fleet.runtime.node import Node
    from fleet.tiles import tile_of

    cfg = load_config(None)
    ns, stop, log = unique_namespace("mapstatus"), threading.Event(), logging.getLogger("test.mapstatus")
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as s_map, \
            loopback_session(endpoint) as s_robot:
        server = MapServerProcess(s_map, ns, cfg, _grid(), None, stop, log)
        robot = Node(s_robot, ns, "robot1", log, threading.Event())
        try:
            server.routes.subscribe()
            server.hear_statuses(True)
            tick = [0]

            def status() -> None:
                tick[0] += 1
                robot.put(status_key(1, tile_of(1.0, 1.0, cfg.traffic.tile_side_m)), RobotStatus(
                    stamp=0.1 * tick[0], seq=tick[0], robot_id=1, tick=tick[0], x=1.0, y=1.0, theta=0.0, v=0.0,
                    w=0.0, phase="idle", task_id=-1, set_index=-1, map_version=0, priority=0, rejected=0))

            def clock(rows: bool) -> None:
                states = np.array([[1.0, 1.0, 0.0, 0.0, 0.0]]) if rows else np.zeros((0, 5))
                info = np.array([[1, 0, 0]]) if rows else np.zeros((0, 3), np.int64)
                robot.put("world/clock", Clock(stamp=0.1 * tick[0], seq=tick[0], tick=tick[0], dt_s=0.1, lockstep=False,
                                               map_version=0, robots=(1,), states=states, state_info=info))

            def drain_until(cond) -> bool:  # type: ignore[no-untyped-def]
                return wait_until(lambda: server.handle_queued(server.node.get(0.02)) or cond(), 10.0)

            # Again until one is heard: the first may come before the subscription reached the router.
            assert drain_until(lambda: status() or server.statuses_heard >= 1), "no status heard before any clock"
            clock(rows=True)
            assert drain_until(lambda: server.status_subscriber is None)
            heard = server.statuses_heard
            for _ in range(5):
                status()
            clock(rows=True)
            assert drain_until(lambda: 1 in server.poses and len(server.poses[1]) >= 2)
            assert server.statuses_heard == heard  # none since the clock had the rows
            clock(rows=False)  # a world from before the rows: statuses are the poses again
            assert drain_until(lambda: server.status_subscriber is not None)
            assert drain_until(lambda: status() or server.statuses_heard > heard)
        finally:
            robot.close()
            server.node.close()

"""Issue 12, items 2 and 4, on the map server's pure parts: what a ray batch may hold, how
far ahead pending lockstep batches may lie, evidence several robots saw against one robot's
free rays, and a bounded inbox. Figures: docs/security.md ("Budgets")."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from fleet.config import load_config
from fleet.grid import GridGraph
from fleet.mapio import FREE, OCCUPIED, OccupancyMap
from fleet.merge import MapMerger, RayLimits
from fleet.messages import Clock, MapDelta, RayBatch, RobotState, state_rows
from fleet.runtime.loopback import loopback_router, loopback_session, unique_namespace
from fleet.runtime.node import Node
from map_server.node import MapServerProcess

CFG = load_config(None)
LIMITS = RayLimits(n_rays=CFG.lidar.n_rays, range_max_m=CFG.lidar.range_max_m,
                   origin_tolerance_m=CFG.robot.footprint_radius_m, speed_mps=CFG.robot.v_max_mps,
                   dt_s=CFG.controller.sample_time_s)


def _grid() -> GridGraph:
    data = np.full((60, 60), FREE, dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    return GridGraph.from_occupancy(OccupancyMap(data, 0.05, (0.0, 0.0)), 0.2)


def _rays(robot: int, tick: int, origin: tuple[float, float], ends: list[tuple[float, float]], hit: bool) -> RayBatch:
    return RayBatch(stamp=tick * 0.05, seq=tick, robot_id=robot, tick=tick, origin=np.array(origin, float),
                    ends=np.array(ends, np.float32).reshape(-1, 2), hit=np.full(len(ends), hit, np.uint8))


def test_a_ray_batch_must_fit_the_lidar_and_start_at_the_robot() -> None:
    pose = (10, 1.0, 1.0)
    honest = _rays(1, 10, (1.0, 1.0), [(1.0 + CFG.lidar.range_max_m, 1.0), (1.5, 1.5)], True)
    assert LIMITS.check(honest, pose) is None
    assert LIMITS.check(_rays(1, 10, (1.0, 1.0), [], True), None) is None  # "done with the tick"
    too_many = _rays(1, 10, (1.0, 1.0), [(1.5, 1.5)] * (CFG.lidar.n_rays + 1), False)
    assert "rays" in (LIMITS.check(too_many, pose) or "")
    too_long = _rays(1, 10, (1.0, 1.0), [(1.0 + CFG.lidar.range_max_m + 0.01, 1.0)], False)
    assert "reaches" in (LIMITS.check(too_long, pose) or "")
    elsewhere = _rays(1, 10, (2.0, 1.0), [(2.5, 1.0)], False)  # a metre from where the world has it
    assert "origin" in (LIMITS.check(elsewhere, pose) or "")
    assert "no pose" in (LIMITS.check(honest, None) or "")
    # A pose a few ticks old widens the tolerance by v_max per tick, no more.
    step = CFG.robot.v_max_mps * CFG.controller.sample_time_s
    near = _rays(1, 14, (1.0 + CFG.robot.footprint_radius_m + 3.5 * step, 1.0), [(1.5, 1.5)], False)
    assert LIMITS.check(near, pose) is None
    assert LIMITS.check(near, (13, 1.0, 1.0)) is not None


def test_far_future_batches_are_not_kept() -> None:
    """The red-team pass: 300 batches stamped with far-future ticks stayed in pending for ever
    (+329 MB). Now only ticks within the window of the newest clock are kept."""
    window = 44
    m = MapMerger(_grid(), window_ticks=window)
    m.latest = 1000
    ends = np.zeros((100_000, 2), np.float32)
    big = [RayBatch(stamp=0.0, seq=i, robot_id=1, tick=2000 + 1000 * i, origin=np.zeros(2), ends=ends,
                    hit=np.zeros(100_000, np.uint8)) for i in range(300)]
    kept = sum(m.add(b) for b in big)
    assert kept == 0 and m.pending == {}
    assert m.add(_rays(1, 1000 + window, (1.0, 1.0), [(1.5, 1.0)], True))
    assert not m.add(_rays(1, 1001 + window, (1.0, 1.0), [(1.5, 1.0)], True))
    unlimited = MapMerger(_grid())
    assert all(unlimited.add(b) for b in big[:5]) and len(unlimited.pending) == 5  # the test can fail


def _cell(grid: GridGraph, xy: tuple[float, float]) -> tuple[int, int]:
    rc = grid.world_to_cell(np.array([xy]))[0]
    return int(rc[0]), int(rc[1])


@pytest.mark.parametrize("window_ticks", [0, 40])
def test_what_two_robots_saw_one_robot_cannot_clear(window_ticks: int) -> None:
    m = MapMerger(_grid(), witness_ticks=window_ticks)
    box = (1.5, 1.5)
    r, c = _cell(m.grid, box)
    m.merge([_rays(1, 10, (1.0, 1.5), [box], True), _rays(2, 10, (1.5, 1.0), [box], True)])
    assert m.grid.occ[r, c]
    # Robot 3 alone claims the cell free (a ray through it), two ticks later.
    m.merge([_rays(3, 12, (1.0, 1.0), [(2.0, 2.0)], False)])
    if window_ticks == 0:
        assert not m.grid.occ[r, c]  # the paper's rule: any free ray clears (so the test can fail)
        return
    assert m.grid.occ[r, c]
    # Past the window without new sightings (the box is gone), free rays clear it.
    m.merge([_rays(3, 10 + window_ticks + 1, (1.0, 1.0), [(2.0, 2.0)], False)])
    assert not m.grid.occ[r, c]


def test_one_robots_own_sightings_do_not_protect_a_cell() -> None:
    m = MapMerger(_grid(), witness_ticks=40)
    box = (1.5, 1.5)
    r, c = _cell(m.grid, box)
    for t in (10, 11, 12):
        m.merge([_rays(1, t, (1.0, 1.5), [box], True)])
    m.merge([_rays(2, 13, (1.0, 1.0), [(2.0, 2.0)], False)])
    assert not m.grid.occ[r, c]


def test_a_full_inbox_drops_its_oldest_and_counts_it() -> None:
    ns, stop = unique_namespace("inbox"), threading.Event()
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as s_pub, \
            loopback_session(endpoint) as s_sub:
        node = Node(s_sub, ns, "probe", logging.getLogger("test.inbox"), stop, inbox_limit=100)
        node.subscribe("flood/*")
        time.sleep(0.5)
        pub = s_pub.declare_publisher(f"{ns}/flood/x")
        for i in range(2000):
            pub.put(str(i).encode())
        deadline = time.monotonic() + 10
        while node.inbox_dropped + node.inbox.qsize() < 2000 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert node.inbox.qsize() <= 100
        assert node.inbox_dropped >= 1500  # (Zenoh itself may drop a few under the burst)
        assert node.rejections.counts["flood/x"] == node.inbox_dropped
        first = node.get(0.1)
        assert first is not None and int(first[1]) >= 1900  # the newest are kept
        node.close()


def _realtime_server(grid: GridGraph) -> tuple[MapServerProcess, list[int]]:
    """A map server on a realtime clock, without a session: what it would publish is listed
    (the tick of each delta) instead of put."""
    server = MapServerProcess(None, "rt", CFG, grid, None, threading.Event(),  # type: ignore[arg-type]
                              logging.getLogger("test.rt"))
    published: list[int] = []
    server.publish = lambda cells, values, rays, tick, stamp, full_hash=False, batches=(): \
        published.append(tick)  # type: ignore[method-assign]
    server.on_clock("world/clock", Clock(stamp=10.0, seq=1, tick=100, dt_s=0.1, lockstep=False, map_version=0,
                                         robots=(1,), states=np.array([[1.0, 1.0, 0.0, 0.0, 0.0]]),
                                         state_info=np.array([[1, 0, 0]])))
    return server, published


def test_realtime_takes_one_batch_per_tick_and_robot_and_no_empty_delta() -> None:
    """The red-team pass's 29.5k empty batches/s: in realtime each was merged and published as
    a delta (a version to every robot per batch, 622/s through the router's cap). Now a
    realtime server takes one batch per tick and robot, and an empty one publishes nothing."""
    server, published = _realtime_server(_grid())
    key = "robot/1/rays"
    for _ in range(500):
        server.on_rays(key, RayBatch(stamp=10.0, seq=1, robot_id=1, tick=100))
    assert published == []
    assert server.node.rejections.counts[key] == 499
    ray = _rays(1, 101, (1.0, 1.0), [(1.5, 1.0)], True)
    server.on_rays(key, ray)
    server.on_rays(key, ray)  # the same tick again
    server.merge_realtime()
    server.merge_realtime()  # nothing new: no second delta
    assert published == [101] and server.node.rejections.counts[key] == 500


def test_realtime_refuses_ticks_far_from_the_clock() -> None:
    """A far-future (or far-past) tick widens the origin check's tolerance by v_max per tick:
    a batch of tick 10^6 "from" 1.8 m away passed it, and realtime merged it at once."""
    grid = _grid()
    server, published = _realtime_server(grid)
    far = _rays(1, 10**6, (2.0, 2.5), [(2.0, 2.8)], True)  # 1.8 m from robot 1, a wall into free space
    assert LIMITS.check(far, (100, 1.0, 1.0)) is None  # what the origin check alone lets through
    server.on_rays("robot/1/rays", far)
    server.on_rays("robot/1/rays", _rays(1, 0, (2.0, 2.5), [(2.0, 2.8)], True))
    server.merge_realtime()
    assert published == [] and server.node.rejections.counts["robot/1/rays"] == 2
    window = server.merger.window_ticks or 0
    server.on_rays("robot/1/rays", _rays(1, 100 + window, (1.0, 1.0), [(1.5, 1.0)], True))
    server.merge_realtime()
    assert published == [100 + window]


def test_realtime_batches_that_come_together_are_one_merge_and_one_delta() -> None:
    """Issue 17 item 2: a realtime server merged and published each batch on its own, one
    delta (to every robot) per batch. Batches taken in one pass of the loop are one merge now,
    with the grid a merge of the same batches in one update gives, and the delta names them."""
    grid, reference = _grid(), _grid()
    server = MapServerProcess(None, "rt", CFG, grid, None, threading.Event(),  # type: ignore[arg-type]
                              logging.getLogger("test.rt"))
    deltas: list[MapDelta] = []
    server.node.put = lambda key, msg, drop=True: deltas.append(msg)  # type: ignore[method-assign]
    poses = ((1.0, 1.0), (3.0, 1.0), (1.0, 3.0))
    states = [RobotState(stamp=10.0, seq=1, robot_id=rid, tick=100, x=x, y=y, theta=0.0, v=0.0, w=0.0, collisions=0)
              for rid, (x, y) in zip((1, 2, 3), poses)]
    rows, info = state_rows(states)
    server.on_clock("world/clock", Clock(stamp=10.0, seq=1, tick=100, dt_s=0.1, lockstep=False, map_version=0,
                                         robots=(1, 2, 3), states=rows, state_info=info))
    batches = []
    for rid, (x, y) in zip((1, 2, 3), poses):
        batches.append(_rays(rid, 100 + rid % 2, (x, y), [(x + 0.6, y), (x, y + 0.6)], True))
    for b in batches:
        server.on_rays(f"robot/{b.robot_id}/rays", b)
    assert deltas == [], "a batch was published before the pass ended"
    server.merge_realtime()
    assert len(deltas) == 1
    delta = deltas[0]
    assert delta.batches.tolist() == [[1, 101], [2, 100], [3, 101]] and delta.tick == 101
    assert delta.rays == 6 and delta.version == grid.version
    MapMerger(reference, CFG.grid.free_margin_m,
              witness_ticks=round(CFG.map_server.witness_window_s / CFG.controller.sample_time_s)).merge(batches)
    assert grid.content_hash() == reference.content_hash()
    assert len(delta.cells) > 0


def test_realtime_rays_queued_at_the_stop_are_merged_before_the_last_snapshot() -> None:
    """A realtime server that was stopped dropped what was still in its inbox: the last rays
    of the run were never merged, nor in the snapshot it persists on the way out."""
    grid = _grid()
    server, published = _realtime_server(grid)
    server.node.publish_stats = lambda *args, **kwargs: None  # type: ignore[method-assign]
    before = grid.version
    server.node.inbox.put(("robot/1/rays", _rays(1, 101, (1.0, 1.0), [(1.5, 1.0)], True).encode()))
    server.stop.set()
    assert server.finish() is grid
    assert published == [101] and grid.version == before + 1


def test_a_lockstep_batch_that_overtakes_its_clock_waits_for_it() -> None:
    """A robot's rays of tick k reached the map server before the world's clock k (two
    senders through one router, on a loaded machine): checked against no pose, the batch was
    refused ("no pose known"), and a same-seed run was no longer bit for bit the same. It now
    waits for its clock and is merged as if it had come after it."""

    def server_and_deltas() -> tuple[MapServerProcess, list[MapDelta]]:
        server = MapServerProcess(None, "ls", CFG, _grid(), None, threading.Event(),  # type: ignore[arg-type]
                                  logging.getLogger("test.ls"))
        deltas: list[MapDelta] = []
        server.node.put = lambda key, msg, drop=True: deltas.append(msg)  # type: ignore[method-assign]
        return server, deltas

    rows, info = state_rows([RobotState(stamp=0.0, seq=1, robot_id=1, tick=0, x=1.0, y=1.0, theta=0.0, v=0.0, w=0.0,
                                        collisions=0)])
    clock = Clock(stamp=0.0, seq=1, tick=0, dt_s=0.1, lockstep=True, scan=True, map_version=0, robots=(1,),
                  states=rows, state_info=info)
    batch = _rays(1, 0, (1.0, 1.0), [(1.6, 1.0), (1.0, 1.6)], True)
    in_order, ordered = server_and_deltas()
    in_order.on_clock("world/clock", clock)
    in_order.on_rays("robot/1/rays", batch)
    in_order.merge_ready_ticks()
    overtaken, reordered = server_and_deltas()
    overtaken.on_rays("robot/1/rays", batch)
    overtaken.merge_ready_ticks()
    assert reordered == [] and overtaken.node.rejections.total == 0
    overtaken.on_clock("world/clock", clock)
    overtaken.merge_ready_ticks()
    assert overtaken.node.rejections.total == 0 and overtaken.early == {}
    assert len(ordered) == len(reordered) == 1 and reordered[0].rays == ordered[0].rays == 2
    assert overtaken.grid.content_hash() == in_order.grid.content_hash()
    # Far ahead of every clock is refused as before, not kept.
    overtaken.on_rays("robot/1/rays", _rays(1, 10**6, (1.0, 1.0), [(1.5, 1.0)], True))
    assert overtaken.early == {} and overtaken.node.rejections.total == 1

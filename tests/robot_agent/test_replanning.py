"""When a robot replans: map changes near the path at once, far ones lazily, periodic replans
only when newly opened floor could shorten the path (robot_agent.brain, docs/departures.md P1)."""

from __future__ import annotations

import numpy as np

from fleet.config import load_config
from fleet.grid import GridGraph
from fleet.mapio import OCCUPIED, OccupancyMap
from fleet.messages import RobotState, Task
from robot_agent.brain import RobotBrain
from robot_agent.design import MemoryDesignCache, design_controller

RES = 0.05
_CACHE = MemoryDesignCache()


def _floor(box: bool) -> OccupancyMap:
    """12 m x 6 m of open floor with walls round it; ``box``: a 1 m x 3 m block in the middle."""
    data = np.zeros((120, 240), dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    if box:
        data[30:90, 110:130] = OCCUPIED  # y 1.5..4.5, x 5.5..6.5
    return OccupancyMap(data, RES, (0.0, 0.0))


def _brain(box: bool) -> tuple[RobotBrain, GridGraph]:
    cfg = load_config(None)
    grid = GridGraph.from_occupancy(_floor(box), cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)
    brain = RobotBrain(1, cfg, design_controller(cfg, _CACHE), grid)
    brain.set_task(Task(stamp=0.0, seq=1, robot_id=1, task_id=1, tick=0, zone="B", goal=np.array([11.0, 3.0])))
    return brain, grid


def _state(tick: int, x: float = 1.0, y: float = 3.0) -> RobotState:
    return RobotState(stamp=tick * 0.1, seq=tick + 1, robot_id=1, tick=tick, x=x, y=y, theta=0.0, v=0.0, w=0.0,
                      scan=False, collisions=0)


def _block(grid: GridGraph, x: float, y: float) -> np.ndarray:
    """Obstacle evidence at (x, y) (m) from one short ray; returns the changed cells."""
    return grid.update(np.array([[x - 0.3, y]]), np.array([[x, y]]), np.array([True]))


def test_a_change_far_ahead_waits_and_one_near_replans_at_once() -> None:
    brain, grid = _brain(box=False)
    brain.step(0, _state(0), None, [])
    assert brain.plans == 1
    far = _block(grid, 8.0, 3.0)  # 7 m ahead on the straight path, beyond the 1.5 m horizon
    brain.on_map_change(far)
    assert brain.route.dirty and not brain.need_plan
    brain.step(1, _state(1), None, [])
    assert brain.plans == 1
    near = _block(grid, 2.0, 3.0)  # 1 m ahead
    brain.on_map_change(near)
    assert brain.need_plan
    brain.step(2, _state(2), None, [])
    assert brain.plans == 2


def test_a_far_change_replans_at_the_periodic_replan_unless_it_healed() -> None:
    brain, grid = _brain(box=False)
    brain.step(0, _state(0), None, [])
    brain.on_map_change(_block(grid, 8.02, 3.01))
    for k in range(1, brain.replan_ticks + 1):
        brain.step(k, _state(k), None, [])
    assert brain.plans == 2  # the path was still broken at the periodic replan
    assert not brain.route.dirty

    brain2, grid2 = _brain(box=False)
    brain2.step(0, _state(0), None, [])
    brain2.on_map_change(_block(grid2, 8.02, 3.01))
    # A ray through the same spot clears it again: noise that flickered back. Off the grid's
    # lines: a ray along one (y = 3.0) only grazes cells and frees none (docs/grid.md).
    healed = grid2.update(np.array([[7.0, 3.01]]), np.array([[9.0, 3.01]]), np.array([False]))
    brain2.on_map_change(healed)
    for k in range(1, brain2.replan_ticks + 1):
        brain2.step(k, _state(k), None, [])
    assert brain2.plans == 1 and brain2.replans_skipped == 1


def test_periodic_replan_is_skipped_until_opened_floor_can_shorten_the_path() -> None:
    brain, grid = _brain(box=True)
    brain.step(0, _state(0), None, [])
    detour = brain.route.to_go_m[0]
    assert detour > 10.0 + 0.5  # round the block
    k = 0
    for k in range(1, brain.replan_ticks + 1):
        brain.step(k, _state(k), None, [])
    assert (brain.plans, brain.replans_skipped) == (1, 1)
    # Rays sweep through the block: it was not there after all.
    ys = np.arange(1.4, 4.6, 0.02)
    origins = np.stack([np.full(ys.size, 5.0), ys], axis=1)
    ends = np.stack([np.full(ys.size, 7.0), ys], axis=1)
    brain.on_map_change(grid.update(origins, ends, np.zeros(ys.size, dtype=bool)))
    for k in range(k + 1, k + 1 + brain.replan_ticks):
        brain.step(k, _state(k), None, [])
    assert brain.plans == 2
    assert brain.route.to_go_m[0] < detour - 0.5
    assert abs(brain.route.to_go_m[0] - 10.0) < 0.1  # straight through where the block stood


def test_the_periodic_replan_follows_a_changed_goal() -> None:
    brain, _grid = _brain(box=False)
    brain.step(0, _state(0), None, [])
    # The goal changes without anyone asking for a plan: the periodic replan still notices
    # that the path leads somewhere else.
    brain.task = Task(stamp=0.0, seq=1, robot_id=1, task_id=1, tick=0, zone="B", goal=np.array([6.0, 5.0]))
    for k in range(1, brain.replan_ticks + 1):
        brain.step(k, _state(k), None, [])
    assert brain.plans == 2
    assert np.allclose(brain.route.goal, (6.0, 5.0))


def test_only_a_change_on_the_path_marks_it_dirty() -> None:
    brain, grid = _brain(box=False)
    brain.step(0, _state(0), None, [])
    beside = _block(grid, 8.0, 5.0)  # 2 m beside the straight path at y = 3
    assert beside.size and not np.isin(beside, brain.route.path_flat).any()
    brain.on_map_change(beside)
    assert not brain.route.dirty
    brain.on_map_change(_block(grid, 8.0, 3.0))
    assert brain.route.dirty


def test_any_in_is_isin_any() -> None:
    from robot_agent.brain import _any_in

    rng = np.random.default_rng(0)
    for _ in range(300):
        cells = np.sort(rng.integers(0, 40, int(rng.integers(0, 12))))
        values = rng.integers(-2, 42, int(rng.integers(0, 6)))
        assert _any_in(values, cells) == bool(np.isin(values, cells).any())

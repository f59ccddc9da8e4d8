"""Moving and changing obstacles: a walker crossing, a box appearing on the path, a box taken away.

Runs the robot's own decision code against the pymunk world in one process (inprocess.py).
"""

from __future__ import annotations


import numpy as np
import pytest

from .inprocess import SCENARIOS, run
from fleet.scenario import load_scenario


def _box_cells(grid, center, size, inset_m=0.0):
    (cx, cy), (w, h) = center, size
    xs = np.arange(cx - w / 2 + inset_m, cx + w / 2 - inset_m + 1e-9, grid.resolution_m / 2)
    ys = np.arange(cy - h / 2 + inset_m, cy + h / 2 - inset_m + 1e-9, grid.resolution_m / 2)
    pts = np.array([(x, y) for x in xs for y in ys])
    return np.unique(grid.world_to_cell(pts), axis=0)


def _on_box_edge(ends: np.ndarray, center, size, tol=0.03) -> np.ndarray:
    (cx, cy), (w, h) = center, size
    dx, dy = np.abs(ends[:, 0] - cx) - w / 2, np.abs(ends[:, 1] - cy) - h / 2
    return (np.maximum(dx, dy) <= tol) & (np.maximum(dx, dy) >= -tol)


@pytest.mark.timeout(240)
def test_walker_box_appearing_and_box_vanishing() -> None:
    scenario = load_scenario(SCENARIOS / "obstacles.toml")
    walker, appearing, vanishing = scenario.obstacles
    seen = {"first_hit": None, "marked_at": None, "vanish_clear_at": None}

    def probe(k, world, grid, brains, batches):
        t = world.t_s
        if appearing.present_at(t) and seen["first_hit"] is None:
            for b in batches:
                if (_on_box_edge(b.ends.astype(float), appearing.center, appearing.size) & b.hit).any():
                    seen["first_hit"] = k
                    break
        if seen["first_hit"] is not None and seen["marked_at"] is None:
            cells = _box_cells(grid, appearing.center, appearing.size)
            if grid.occ[cells[:, 0], cells[:, 1]].any():
                seen["marked_at"] = k
        if t > vanishing.vanish_s and seen["vanish_clear_at"] is None:
            cells = _box_cells(grid, vanishing.center, vanishing.size, inset_m=0.05)
            if not grid.occ[cells[:, 0], cells[:, 1]].any():
                seen["vanish_clear_at"] = t

    trace = run(scenario, 200.0, seed=0, probe=probe)
    # Both trips done.
    assert trace.arrived[1] == {1, 2}
    # No collision that the robot caused: the walker may walk into it, but only when it stands still.
    kinds = [c.kind for c in trace.collisions]
    assert "robot_obstacle" not in kinds and "robot_robot" not in kinds, trace.collisions
    # The box on the path is in the grid within one LiDAR period of the first ray that hits it.
    assert seen["first_hit"] is not None, "no ray ever hit the appearing box"
    lidar_period_ticks = 2
    assert seen["marked_at"] is not None and seen["marked_at"] - seen["first_hit"] <= lidar_period_ticks
    # The box taken away is cleared once rays pass where it stood, and the way back uses the space.
    assert seen["vanish_clear_at"] is not None
    xs = np.array(trace.positions[1])
    t = np.arange(len(xs)) * 0.1
    after = xs[t > seen["vanish_clear_at"]]
    assert np.min(np.hypot(after[:, 0] - vanishing.center[0], after[:, 1] - vanishing.center[1])) < 0.3

"""A map is read on cells of ``grid.resolution_m``, whatever its file's resolution
(fleet.mapio.resample): conservatively, with origin and yaw exact, and the same grid in every
process (the graph, the world, the map server, the robots) as the design assumes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fleet.config import load_config
from fleet.errors import ConfigError, MapError
from fleet.grid import GridGraph
from fleet.launch.options import load_scenario_checked
from fleet.mapio import FREE, OCCUPIED, UNKNOWN, OccupancyMap, read_ros_map, resample
from robot_agent.brain import RobotBrain
from simworld.physics import World

DATA = Path(__file__).resolve().parent / "data" / "maps" / "nav2"
WAREHOUSE_SCENARIO = Path(__file__).resolve().parents[1] / "data" / "scenarios" / "nav2_warehouse.toml"
_RANK = {FREE: 0, UNKNOWN: 1, OCCUPIED: 2}


def _value_at(m: OccupancyMap, xy: np.ndarray) -> np.ndarray:
    """The value of ``m`` at world points (unknown outside the grid)."""
    uv = np.floor(m.world_to_grid_units(xy)).astype(np.int64)
    rows, cols = m.data.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < cols) & (uv[:, 1] >= 0) & (uv[:, 1] < rows)
    out = np.full(len(xy), UNKNOWN, dtype=np.int8)
    out[inside] = m.data[uv[inside, 1], uv[inside, 0]]
    return out


@pytest.mark.parametrize("src_m, dst_m", [(0.03, 0.05), (0.025, 0.05), (0.05, 0.05), (0.1, 0.05), (0.07, 0.05),
                                          (0.05, 0.12)])
def test_resampling_is_conservative_at_every_point(src_m: float, dst_m: float) -> None:
    rng = np.random.default_rng(7)
    data = rng.choice(np.array([FREE, FREE, FREE, OCCUPIED, UNKNOWN], dtype=np.int8), size=(37, 23))
    m = OccupancyMap(data, src_m, (-1.3, 2.7), 0.4)
    r = resample(m, dst_m)
    assert r.resolution_m == dst_m and r.origin_xy_m == m.origin_xy_m and r.yaw_rad == m.yaw_rad
    # Covers the whole map, by less than one new cell more.
    for n_src, n_dst in zip(m.data.shape, r.data.shape):
        assert n_src * src_m <= n_dst * dst_m + 1e-9 < n_src * src_m + dst_m + 1e-9
    # At any point of the old map, the new value is at least as bad (free < unknown < occupied).
    uv = rng.uniform(0.0, 1.0, (20000, 2)) * (np.array(data.shape[::-1]) * src_m)
    c, s = math.cos(m.yaw_rad), math.sin(m.yaw_rad)
    xy = np.array(m.origin_xy_m) + np.stack([c * uv[:, 0] - s * uv[:, 1], s * uv[:, 0] + c * uv[:, 1]], axis=1)
    before, after = _value_at(m, xy), _value_at(r, xy)
    rank = np.vectorize(_RANK.get)
    assert (rank(after) >= rank(before)).all()
    # And a new cell is no worse than the worst old cell it overlaps: a free new cell has a free
    # old cell under its centre, unless the map was already that resolution.
    centres = r.grid_units_to_world(np.argwhere(r.data == FREE)[:, ::-1] + 0.5)
    assert (_value_at(m, centres) == FREE).all()


def test_an_integer_ratio_takes_the_worst_of_each_block() -> None:
    data = np.array([[0, 0, 100, 0], [0, -1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], dtype=np.int8)
    r = resample(OccupancyMap(data, 0.025, (1.0, 2.0), 0.3), 0.05)
    assert r.data.tolist() == [[-1, 100], [0, 0]]
    fine = resample(OccupancyMap(data, 0.1, (1.0, 2.0)), 0.05)  # finer: each cell becomes 2 x 2
    assert (fine.data == np.kron(data, np.ones((2, 2), dtype=np.int8))).all()


def test_a_resampling_beyond_the_grid_limits_names_the_field() -> None:
    with pytest.raises(MapError, match="grid.resolution_m") as exc:
        resample(OccupancyMap(np.zeros((400, 400), dtype=np.int8), 1.0, (0.0, 0.0)), 0.01, "big.yaml")
    assert exc.value.one_line().startswith("big.yaml")


def test_every_process_gets_the_warehouse_on_the_configured_cells() -> None:
    # Nav2's warehouse is drawn at 0.03 m; the design is for grid.resolution_m = 0.05 m.
    cfg = load_config(None, "<test>", ["grid.inflation_radius_m=0.39"])
    assert read_ros_map(DATA / "warehouse.yaml").resolution_m == 0.03  # the file itself
    sc, occ, grid = load_scenario_checked(str(WAREHOUSE_SCENARIO), None, None, cfg)
    assert occ.resolution_m == grid.resolution_m == cfg.grid.resolution_m
    assert occ.origin_xy_m == (-15.1, -25.0)
    world = World(sc, occ, cfg, np.random.default_rng(0))
    assert world.raster.resolution_m == cfg.grid.resolution_m
    # A robot refuses a graph of other cells than its design's, rather than drive on it (the
    # check comes first: no design is needed to see it).
    other = GridGraph.from_occupancy(read_ros_map(DATA / "warehouse.yaml"), 0.39)
    with pytest.raises(ConfigError, match="grid.resolution_m"):
        RobotBrain(1, cfg, None, other)  # type: ignore[arg-type]

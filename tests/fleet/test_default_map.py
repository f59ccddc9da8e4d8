"""The default factory map: determinism, committed copy, zones and starts on one component."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import ndimage

import fleet.default_map as dm
from fleet.default_map import (DEFAULT_MAP_YAML, default_starts, default_zones, generate_factory_map,
                               write_default_map)
from fleet.grid import GridGraph
from fleet.mapio import FREE, OCCUPIED, UNKNOWN, encode_map, read_ros_map

R_F = 0.40


@pytest.fixture(scope="module")
def grid() -> GridGraph:
    return GridGraph.from_occupancy(generate_factory_map(), R_F)


def test_geometry_and_fully_known() -> None:
    m = generate_factory_map()
    assert m.data.shape == (650, 650) and m.data.dtype == np.int8
    assert m.resolution_m == 0.05 and m.origin_xy_m == (-16.25, -16.25)
    assert not (m.data == UNKNOWN).any()
    assert (m.data[0, :] == OCCUPIED).all() and (m.data[:, -1] == OCCUPIED).all()
    np.testing.assert_array_equal(generate_factory_map().data, m.data)


def test_committed_files_match_a_fresh_generation(tmp_path) -> None:
    path = write_default_map(tmp_path)
    assert path.read_bytes() == DEFAULT_MAP_YAML.read_bytes()
    assert (tmp_path / "factory.pgm").read_bytes() == DEFAULT_MAP_YAML.with_suffix(".pgm").read_bytes()
    np.testing.assert_array_equal(read_ros_map(DEFAULT_MAP_YAML).data, generate_factory_map().data)
    yaml_text, pgm = encode_map(generate_factory_map(), image="factory.pgm")
    assert pgm == DEFAULT_MAP_YAML.with_suffix(".pgm").read_bytes() and yaml_text == DEFAULT_MAP_YAML.read_text()


@pytest.mark.parametrize("n", [3, 10, 30, 42])
def test_zones_and_starts_are_vertices_of_one_component(grid: GridGraph, n: int) -> None:
    starts = default_starts(n)
    assert len(starts) == n
    pts = np.array([p for p in default_zones().values()] + [s[:2] for s in starts])
    rc = grid.world_to_cell(pts)
    assert grid.is_vertex(rc).all()
    for structure in (np.ones((3, 3), bool), None):  # 8- and the planner's 4-connectivity
        labels, _ = ndimage.label(grid.vertices, structure=structure)
        assert len(set(labels[rc[:, 0], rc[:, 1]].tolist())) == 1


def test_starts_spacing_and_the_papers_first_three() -> None:
    starts = default_starts(42)
    assert starts[:3] == [(0.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 2.0, 0.0)]
    for a, b in itertools.combinations(starts, 2):
        assert math.dist(a[:2], b[:2]) >= 1.0
    assert default_starts(10) == starts[:10]
    with pytest.raises(ValueError):
        default_starts(43)


def test_zones_are_far_apart() -> None:
    z = default_zones()
    for a, b in itertools.combinations(["A", "B", "C"], 2):
        assert math.dist(z[a], z[b]) >= 8.0


def _clear_runs(line: np.ndarray) -> list[int]:
    runs, n = [], 0
    for free in (line == FREE).tolist() + [False]:
        if free:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    return runs


def test_aisle_widths_and_narrow_doors(grid: GridGraph) -> None:
    m = generate_factory_map()
    row = int(grid.world_to_cell([[0.0, -10.0]])[0, 0])  # across the south racks
    widths = set(w * 0.05 for w in _clear_runs(m.data[row]))
    for want in (1.2, 1.6, 2.5):
        assert any(abs(w - want) < 1e-9 for w in widths), (want, sorted(widths))
    # Each door is 1.0 m clear and still passable with R_F = 0.40 m.
    door_row = int(grid.world_to_cell([[8.5, 6.6]])[0, 0])
    door = m.data[door_row, grid.world_to_cell([[7.0, 6.6]])[0, 1]: grid.world_to_cell([[10.0, 6.6]])[0, 1]]
    assert 20 in _clear_runs(door)
    assert grid.vertices[door_row].reshape(-1)[grid.world_to_cell([[8.5, 6.6]])[0, 1]]
    col = int(grid.world_to_cell([[1.6, 10.5]])[0, 1])
    assert grid.vertices[grid.world_to_cell([[1.6, 10.5]])[0, 0], col]
    # The room (zone D) is reachable only through the doors: close them and it is cut off.
    closed = m.data.copy()
    for rect in dm._ROOM_DOORS:
        dm._fill(closed, *rect, OCCUPIED)
    g2 = GridGraph(closed == OCCUPIED, np.ones_like(closed, bool), 0.05, (-16.25, -16.25), R_F)
    labels, _ = ndimage.label(g2.vertices, structure=np.ones((3, 3), bool))
    d = g2.world_to_cell([default_zones()["D"]])[0]
    a = g2.world_to_cell([default_zones()["A"]])[0]
    assert labels[d[0], d[1]] and labels[d[0], d[1]] != labels[a[0], a[1]]

"""Every scenario the project ships parses, and its robots and zones fit its map's graph G_0."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from fleet.config import load_config
from fleet.grid import GridGraph
from fleet.mapio import OCCUPIED, read_ros_map
from fleet.scenario import check_against_map, load_scenario

SCENARIOS = sorted((Path(__file__).resolve().parents[2] / "fleet" / "data" / "scenarios").glob("*.toml"))


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_builtin_scenario_fits_its_map(path: Path) -> None:
    sc = load_scenario(path)
    if not sc.map_yaml.exists():
        pytest.skip(f"{sc.map_yaml} is not here (../shared is absent)")
    cfg = load_config(None)
    occ = read_ros_map(sc.map_yaml)
    grid = GridGraph.from_occupancy(occ, cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)
    check_against_map(sc, grid.vertices, occ.origin_xy_m, occ.resolution_m, occ.data == OCCUPIED)
    labels, _ = ndimage.label(grid.vertices, structure=np.ones((3, 3), dtype=bool))
    points = [r.pose[:2] for r in sc.robots] + list(sc.zones.values())
    rc = grid.world_to_cell(np.array(points))
    assert len({int(labels[r, c]) for r, c in rc}) == 1, "robots and zones are not all in one connected region"


def test_paper_scenario_uses_zone_b_of_the_authors_code() -> None:
    sc = load_scenario(next(p for p in SCENARIOS if p.stem == "paper"))
    assert sc.zones["B"] == (8.0, -8.0)
    assert [r.pose for r in sc.robots] == [(0.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 2.0, 0.0)]

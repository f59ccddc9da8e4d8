"""Small floor maps for the traffic scenarios (deadlocks): a single-lane corridor, a
doorway, a crossing, a dead end, a crossing of single lanes with a ring road. Deterministic; ``python -m fleet.traffic_maps`` writes them
to ``fleet/data/maps/`` and a test checks the committed files match.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from fleet.mapio import FREE, OCCUPIED, OccupancyMap, encode_map

RESOLUTION_M = 0.05
WALL_M = 0.1


def _blank(width_m: float, height_m: float) -> np.ndarray:
    rows, cols = round(height_m / RESOLUTION_M), round(width_m / RESOLUTION_M)
    data = np.full((rows, cols), OCCUPIED, dtype=np.int8)
    return data


def _open(data: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> None:
    """Carve free floor over the rectangle [x0, x1] x [y0, y1] (m, map frame with origin 0)."""
    r0, r1 = round(y0 / RESOLUTION_M), round(y1 / RESOLUTION_M)
    c0, c1 = round(x0 / RESOLUTION_M), round(x1 / RESOLUTION_M)
    data[r0:r1, c0:c1] = FREE


def corridor_map() -> OccupancyMap:
    """Two 4 x 5 m rooms joined by a 6 m corridor 1.0 m wide: room for one robot only."""
    d = _blank(14.2, 5.2)
    _open(d, 0.1, 0.1, 4.1, 5.1)
    _open(d, 10.1, 0.1, 14.1, 5.1)
    _open(d, 4.0, 2.1, 10.2, 3.1)
    return OccupancyMap(d, RESOLUTION_M, (0.0, 0.0))


def doorway_map() -> OccupancyMap:
    """Two 5 x 6 m halls joined by one 1.0 m door in a 0.3 m wall."""
    d = _blank(10.5, 6.2)
    _open(d, 0.1, 0.1, 5.0, 6.1)
    _open(d, 5.3, 0.1, 10.4, 6.1)
    _open(d, 4.9, 2.6, 5.4, 3.6)
    return OccupancyMap(d, RESOLUTION_M, (0.0, 0.0))


def crossing_map() -> OccupancyMap:
    """Two 2.0 m aisles (two-way, as in a warehouse), 12 m long, crossing in the middle."""
    d = _blank(12.2, 12.2)
    _open(d, 5.1, 0.1, 7.1, 12.1)
    _open(d, 0.1, 5.1, 12.1, 7.1)
    return OccupancyMap(d, RESOLUTION_M, (0.0, 0.0))


def dead_end_map() -> OccupancyMap:
    """A 3 x 3 m bay at the end of a 1.0 m corridor off a 6 x 5 m hall."""
    d = _blank(12.2, 5.2)
    _open(d, 0.1, 0.1, 6.1, 5.1)
    _open(d, 6.0, 2.1, 9.2, 3.1)
    _open(d, 9.1, 1.1, 12.1, 4.1)
    return OccupancyMap(d, RESOLUTION_M, (0.0, 0.0))


def single_lane_crossing_map() -> OccupancyMap:
    """Two 1.4 m aisles (one lane each once inflated) crossing between four blocks, with a
    1.9 m ring road round the blocks: 15 x 15 m inside the walls (issue 15)."""
    side, ring, aisle = 15.0, 1.9, 1.4
    d = _blank(side + 2 * WALL_M, side + 2 * WALL_M)
    lo, hi = WALL_M, WALL_M + side
    _open(d, lo, lo, hi, lo + ring)
    _open(d, lo, hi - ring, hi, hi)
    _open(d, lo, lo, lo + ring, hi)
    _open(d, hi - ring, lo, hi, hi)
    c = WALL_M + side / 2
    _open(d, c - aisle / 2, lo, c + aisle / 2, hi)
    _open(d, lo, c - aisle / 2, hi, c + aisle / 2)
    return OccupancyMap(d, RESOLUTION_M, (0.0, 0.0))


MAPS = {"corridor": corridor_map, "doorway": doorway_map, "crossing": crossing_map, "dead_end": dead_end_map,
        "single_lane_crossing": single_lane_crossing_map}


def write_all(directory: Path) -> list[Path]:
    """Write every map as ``NAME.yaml`` + ``NAME.pgm`` into ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for name, make in MAPS.items():
        yaml_text, pgm = encode_map(make(), image=f"{name}.pgm")
        (directory / f"{name}.pgm").write_bytes(pgm)
        (directory / f"{name}.yaml").write_text(yaml_text)
        out.append(directory / f"{name}.yaml")
    return out


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent / "data" / "maps"
    for p in write_all(target):
        print(p)

"""The project's own default floor: a deterministic 32.5 x 32.5 m factory at 5 cm.

650 x 650 cells, origin (-16.25, -16.25) like the paper's map, but fully known (every
cell free or occupied). Layout, in metres:

* outer walls 0.25 m thick;
* a south rack block (racks 1 m deep running north-south, y from -13.5 to -3.5) with aisles
  of 1.2, 1.6 and 2.5 m clear, cut by a 2 m cross aisle at y in [-7.5, -5.5];
* a central band (y from -3.5 to 6) that is the main cross aisle and, around the origin,
  the staging area of the start poses; four 0.4 m pillars stand in it away from staging;
* a north-west rack block (racks running east-west) with 1.2 and 2.5 m aisles and a
  1.5 m cross aisle;
* a north-east walled room whose only ways in are two **narrow doors of 1.0 m clear**
  (with R_F = 0.40 m a 4-cell-wide band of vertices passes each);
* zones A = (-1.95, -9.5), B = (8, -8), C = (-4.5, 11) at the paper's coordinates (B as
  the authors' code has it, see ``/work/shared/paper/NOTES.md``), and D = (9, 11) inside
  the room behind the narrow doors.

:func:`write_default_map` writes ``fleet/data/maps/factory.yaml`` / ``.pgm``; the committed
files are byte-identical to a fresh generation (tested).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from fleet.mapio import FREE, OCCUPIED, OccupancyMap, write_ros_map

RESOLUTION_M = 0.05
SIZE_M = 32.5
ORIGIN_XY_M = (-16.25, -16.25)
N_CELLS = 650

#: Where the committed copy lives (package data).
DEFAULT_MAP_YAML = Path(__file__).resolve().parent / "data" / "maps" / "factory.yaml"

# Rectangles (x0, y0, x1, y1) in metres; every bound is a multiple of the 5 cm cell.
_WALL_T = 0.25
_SOUTH_RACKS_X = ((-12.5, -11.5), (-9.0, -8.0), (-6.4, -5.4), (-4.2, -3.2), (-0.7, 0.3), (1.5, 2.5),
                  (4.1, 5.1), (6.3, 7.3), (9.8, 10.8), (12.4, 13.4))
_SOUTH_RACKS_Y = ((-13.5, -7.5), (-5.5, -3.5))
_NORTH_RACKS_X = ((-13.0, -8.0), (-6.5, -1.5))
_NORTH_RACKS_Y = ((6.0, 7.0), (8.2, 9.2), (11.7, 12.7))
_ROOM_WALLS = ((1.5, 6.5, 1.7, 16.0), (1.5, 6.5, 16.0, 6.7))
_ROOM_DOORS = ((8.0, 6.5, 9.0, 6.7), (1.5, 10.0, 1.7, 11.0))  # 1.0 m clear each
_PILLARS = ((-10.0, 1.0), (-6.5, 1.0), (6.5, 1.0), (10.0, 1.0),  # central band
            (5.0, 10.0), (12.0, 10.0), (5.0, 13.5), (12.0, 13.5))  # inside the room
_PILLAR_HALF = 0.2

_ZONES: dict[str, tuple[float, float]] = {
    "A": (-1.95, -9.5),
    "B": (8.0, -8.0),
    "C": (-4.5, 11.0),
    "D": (9.0, 11.0),
}


def _cell(v: float, origin: float) -> int:
    return int(round((v - origin) / RESOLUTION_M))


def _fill(data: np.ndarray, x0: float, y0: float, x1: float, y1: float, value: int) -> None:
    """Set the cells of the rectangle [x0, x1] x [y0, y1] (m) to ``value``."""
    c0, c1 = _cell(x0, ORIGIN_XY_M[0]), _cell(x1, ORIGIN_XY_M[0])
    r0, r1 = _cell(y0, ORIGIN_XY_M[1]), _cell(y1, ORIGIN_XY_M[1])
    data[max(r0, 0): max(r1, 0), max(c0, 0): max(c1, 0)] = value


def generate_factory_map() -> OccupancyMap:
    """The default factory floor (deterministic; see the module docstring)."""
    data = np.full((N_CELLS, N_CELLS), FREE, dtype=np.int8)
    lo, hi = -SIZE_M / 2, SIZE_M / 2
    for rect in ((lo, lo, hi, lo + _WALL_T), (lo, hi - _WALL_T, hi, hi),
                 (lo, lo, lo + _WALL_T, hi), (hi - _WALL_T, lo, hi, hi)):
        _fill(data, *rect, OCCUPIED)
    for x0, x1 in _SOUTH_RACKS_X:
        for y0, y1 in _SOUTH_RACKS_Y:
            _fill(data, x0, y0, x1, y1, OCCUPIED)
    for x0, x1 in _NORTH_RACKS_X:
        for y0, y1 in _NORTH_RACKS_Y:
            _fill(data, x0, y0, x1, y1, OCCUPIED)
    for rect in _ROOM_WALLS:
        _fill(data, *rect, OCCUPIED)
    for rect in _ROOM_DOORS:
        _fill(data, *rect, FREE)
    for x, y in _PILLARS:
        _fill(data, x - _PILLAR_HALF, y - _PILLAR_HALF, x + _PILLAR_HALF, y + _PILLAR_HALF, OCCUPIED)
    return OccupancyMap(data=data, resolution_m=RESOLUTION_M, origin_xy_m=ORIGIN_XY_M)


def default_zones() -> dict[str, tuple[float, float]]:
    """Task zones (x, y) in metres: A, B, C far apart (the paper's), D behind the narrow doors."""
    return dict(_ZONES)


#: How many start poses the staging area's 1 m lattice holds (:func:`default_starts`).
DEFAULT_STARTS = 7 * 6


def default_starts(n: int) -> list[tuple[float, float, float]]:
    """``n`` (<= :data:`DEFAULT_STARTS`) start poses (x m, y m, theta rad) on a 1 m lattice in the staging area.

    The first three are the paper's (0, 0), (0, 1), (0, 2); the rest follow by distance
    from (0, 1), then by y, then by x. All face +x (theta = 0).
    """
    lattice = [(float(x), float(y)) for x in range(-3, 4) for y in range(-2, 4)]
    first = [(0.0, 0.0), (0.0, 1.0), (0.0, 2.0)]
    rest = sorted((p for p in lattice if p not in first),
                  key=lambda p: (round((p[0]) ** 2 + (p[1] - 1.0) ** 2, 9), p[1], p[0]))
    poses = first + rest
    if not (0 <= n <= len(poses)):
        raise ValueError(f"n must be 0..{len(poses)}, got {n}")
    return [(x, y, 0.0) for x, y in poses[:n]]


def write_default_map(directory: Path) -> Path:
    """Write ``factory.yaml`` and ``factory.pgm`` into ``directory``; return the YAML path."""
    path = Path(directory) / "factory.yaml"
    write_ros_map(generate_factory_map(), path)
    return path


def main(argv: list[str] | None = None) -> int:
    """``python -m fleet.default_map [DIR]``: regenerate the committed default map."""
    args = sys.argv[1:] if argv is None else argv
    directory = Path(args[0]) if args else DEFAULT_MAP_YAML.parent
    print(write_default_map(directory))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

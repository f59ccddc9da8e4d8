"""The sizes the fleet agrees to build, checked before any process starts.

A grid, an inflation disk or a LiDAR ray is allocated from the user's numbers; a typo
(``grid.inflation_radius_m=1e6``, ``lidar.range_max_m=1e9``, a resolution of 0.0001 m)
must be one line naming the field and the limit, not an allocation of petabytes or a
failure deep inside a process that has already started. The limits sit well above any
floor this fleet is for: 20 000 cells a side (1 km at 5 cm), an inflation of 200 cells
(10 m at 5 cm), a LiDAR of 2 000 cells (100 m at 5 cm).
"""

from __future__ import annotations

import math

from fleet.config import FleetConfig
from fleet.errors import ConfigError

#: Cells per side of the grid graph (and of the world's raster).
MAX_GRID_SIDE_CELLS = 20_000
#: Cells in the whole grid.
MAX_GRID_CELLS = 100_000_000
#: The inflation radius, in cells.
MAX_INFLATION_CELLS = 200
#: The LiDAR's range, in cells.
MAX_RAY_CELLS = 2_000
#: The world's ray caster pads the map by its range on every side and indexes with int32.
MAX_CASTER_SIDE_CELLS = 10_000


def check_grid_limits(cfg: FleetConfig, rows: int, cols: int, resolution_m: float, source: str) -> None:
    """Refuse a map and configuration whose grid, inflation disk or rays exceed the limits;
    ``source`` names the configuration in the error."""
    if rows > MAX_GRID_SIDE_CELLS or cols > MAX_GRID_SIDE_CELLS or rows * cols > MAX_GRID_CELLS:
        raise ConfigError(f"the map is {rows} x {cols} cells at {resolution_m} m; the limit is {MAX_GRID_SIDE_CELLS} "
                          f"a side and {MAX_GRID_CELLS} in all: use a coarser resolution", file=source,
                          field="grid.resolution_m")
    inflation = cfg.grid.inflation_radius_m
    if isinstance(inflation, (int, float)) and inflation / resolution_m > MAX_INFLATION_CELLS:
        raise ConfigError(f"{inflation} m is {inflation / resolution_m:.3g} cells at {resolution_m} m; the limit is "
                          f"{MAX_INFLATION_CELLS} cells ({MAX_INFLATION_CELLS * resolution_m:g} m)",
                          file=source, field="grid.inflation_radius_m")
    reach = cfg.lidar.range_max_m / resolution_m
    if reach > MAX_RAY_CELLS:
        raise ConfigError(f"{cfg.lidar.range_max_m} m is {reach:.3g} cells at {resolution_m} m; the limit is "
                          f"{MAX_RAY_CELLS} cells ({MAX_RAY_CELLS * resolution_m:g} m)", file=source,
                          field="lidar.range_max_m")
    side = max(rows, cols) + 2 * (math.ceil(reach) + 4)
    if side > MAX_CASTER_SIDE_CELLS:
        raise ConfigError(f"the map ({rows} x {cols} cells) padded by the LiDAR's range ({math.ceil(reach)} cells) is "
                          f"{side} cells a side; the simulated LiDAR takes at most {MAX_CASTER_SIDE_CELLS}: use a "
                          "coarser resolution or a shorter range", file=source, field="lidar.range_max_m")

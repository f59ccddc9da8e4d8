"""Small worlds for the simworld tests (H3): a stand-in occupancy map and scenario builders."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from collections.abc import Sequence

import numpy as np

from fleet.scenario import ObstacleSpec, RobotSpec, Scenario

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
PAPER_MAP_DIR = SHARED / "maps" / "paper-factory"


@dataclass(frozen=True)
class FakeMap:
    """The OccupancyMap contract: int8 data, row 0 at the bottom, FREE 0, OCCUPIED 100, UNKNOWN -1."""

    data: np.ndarray
    resolution_m: float
    origin_xy_m: tuple[float, float]


def open_map(rows: int = 120, cols: int = 120, res: float = 0.05, origin: tuple[float, float] = (0.0, 0.0)) -> FakeMap:
    """An all-free map of rows x cols cells (the world adds its solid frame around it)."""
    return FakeMap(np.zeros((rows, cols), dtype=np.int8), res, origin)


def scenario(robots: Sequence[tuple[int, tuple[float, float, float]]], obstacles: Sequence[ObstacleSpec] = (),
             unknown_is_open: bool = False) -> Scenario:
    return Scenario(name="test", source="test", map_yaml=Path("unused.yaml"),
                    robots=tuple(RobotSpec(id=i, pose=p) for i, p in robots), zones={},
                    obstacles=tuple(obstacles), unknown_is_open=unknown_is_open)


def read_paper_map() -> FakeMap | None:
    """The paper's floor map as an occupancy map, or None when ../shared is absent.

    Uses fleet.mapio when it exists; otherwise a minimal P5 reader with the map's own
    thresholds (negate 0, occupied above 0.65, free below 0.196).
    """
    yaml_path = PAPER_MAP_DIR / "map.yaml"
    if not yaml_path.exists():
        return None
    try:
        from fleet.mapio import read_ros_map  # type: ignore[import-not-found]

        m = read_ros_map(yaml_path)
        return FakeMap(np.asarray(m.data), float(m.resolution_m), tuple(m.origin_xy_m))  # type: ignore[arg-type]
    except ImportError:
        pass
    raw = (PAPER_MAP_DIR / "map.pgm").read_bytes()
    fields: list[bytes] = []
    pos = 0
    while len(fields) < 4:
        while raw[pos:pos + 1].isspace():
            pos += 1
        if raw[pos:pos + 1] == b"#":
            while raw[pos:pos + 1] != b"\n":
                pos += 1
            continue
        start = pos
        while not raw[pos:pos + 1].isspace():
            pos += 1
        fields.append(raw[start:pos])
    pos += 1
    width, height = int(fields[1]), int(fields[2])
    img = np.frombuffer(raw[pos:pos + width * height], dtype=np.uint8).reshape(height, width)[::-1]
    occ = (255 - img.astype(np.float64)) / 255.0
    data = np.full(img.shape, -1, dtype=np.int8)
    data[occ > 0.65] = 100
    data[occ < 0.196] = 0
    return FakeMap(data, 0.05, (-16.25, -16.25))

"""Single simulated scans from lattice-corner poses never clear a real wall cell (issue 11, item 1).

Robots start exactly on lattice corners (the paper's starts and ``default_starts`` sit on
whole metres, which are whole grid units), and from there the rays at 0, 90, 180 and 270
degrees run exactly along grid lines, past wall cells they only touch along an edge, and
many returns land exactly on a wall's face. Each scan here is cast by the simulator's own
LiDAR (``simworld.raycast.Lidar`` against the world's solid raster, the ground truth),
turned into rays as a robot does (``robot_agent.lidar.scan_to_rays``, float32 ends), and
merged into G_0 of the same map with ``GridGraph.update``. Against the ground truth: no
real wall cell is cleared, and no vertex lies within R_F of a real wall.

The maps: the built-in ones (``factory`` is the default map of ``fleet.default_map``, byte
for byte) and the paper's when ../shared is present. The poses are every corner of the
whole-metre lattice where a robot may stand (the four cells
around it are vertices of G_0), heading +x, and a 2 m lattice shifted by (0.35, 0.65) m
(corners that are not float32 numbers). Noise-free scans: noise moves returns off the faces,
which hides the grazing cases instead of exercising them.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fleet.config import FleetConfig
from fleet.default_map import generate_factory_map
from fleet.grid import BIT_KNOWN, BIT_OCC, BIT_VERTEX, GridGraph, count_near
from fleet.mapio import OccupancyMap, read_ros_map
from robot_agent.lidar import scan_to_rays
from simworld.raycast import Lidar, solid_cells, world_raster

REPO = Path(__file__).resolve().parents[2]
BUILTIN = sorted((REPO / "fleet" / "data" / "maps").glob("*.yaml"))
PAPER_YAML = REPO.parent / "shared" / "maps" / "paper-factory" / "map.yaml"
CFG = FleetConfig()
_NONE = np.zeros((0, 2))


def _load(name: str) -> OccupancyMap:
    if name == "paper":
        if not PAPER_YAML.exists():
            pytest.skip(f"the paper's map {PAPER_YAML} is absent (../shared is not beside the repository)")
        return read_ros_map(PAPER_YAML)
    return read_ros_map(REPO / "fleet" / "data" / "maps" / f"{name}.yaml")


def lattice_corner_poses(g: GridGraph, step_m: float, offset_m: tuple[float, float]) -> list[tuple[float, float]]:
    """Corners ``offset + (i, j) * step_m`` (world metres; whole cells of the grid) where the
    four cells around the corner are vertices of ``g``: places a robot may stand."""
    res = g.resolution_m
    k = round(step_m / res)
    rows, cols = g.shape
    # The first grid line at a whole multiple of step_m (plus the offset) in world coordinates.
    c0 = round(((offset_m[0] - g.origin_xy_m[0]) % step_m) / res) % k
    r0 = round(((offset_m[1] - g.origin_xy_m[1]) % step_m) / res) % k
    out = []
    for r in range(r0 or k, rows, k):
        for c in range(c0 or k, cols, k):
            if g.vertices[r - 1:r + 1, c - 1:c + 1].all():
                out.append((g.origin_xy_m[0] + c * res, g.origin_xy_m[1] + r * res))
    return out


#: Poses at least this far apart (m, per axis) share one merge: their rays (3.5 m) and the
#: cells within R_F of what those change are disjoint, so the merge is that of each alone.
_APART_M = 8.0


def single_scans(m: OccupancyMap, poses: list[tuple[float, float]], free_margin_m: float
                 ) -> tuple[int, int, int, int]:
    """Merge one noise-free scan from each pose into G_0, each pose alone (G_0 is restored
    after each merge; poses ``_APART_M`` apart share a merge). Returns (real wall cells
    cleared, poses clearing any, vertices within R_F of a real wall, poses opening any)."""
    truth = solid_cells(m, unknown_is_open=False)  # the world's solid cells (unknown is solid)
    raster = world_raster(m, unknown_is_open=False)
    lidar = Lidar(raster, CFG.lidar.n_rays, CFG.lidar.range_min_m, CFG.lidar.range_max_m, noise_std_m=0.0)
    g = GridGraph.from_occupancy(m, CFG.grid.inflation_radius_m, CFG.grid.unknown_is_obstacle)
    cols = g.shape[1]
    # Cells whose centre lies within R_F of a real wall's centre: never a vertex.
    forbidden = (count_near(truth, g._dr, g._dc) > 0).reshape(-1)
    assert not (g.vertices.reshape(-1) & forbidden).any()
    values0 = (g.occ.reshape(-1).astype(np.uint8) * BIT_OCC | g.known.reshape(-1).astype(np.uint8) * BIT_KNOWN
               | g.vertices.reshape(-1).astype(np.uint8) * BIT_VERTEX)
    truth = truth.reshape(-1)
    groups: dict[tuple[int, int, float, float], list[tuple[float, float]]] = {}
    for x, y in poses:
        fx, fy = math.floor(x), math.floor(y)
        key = (int(fx % _APART_M), int(fy % _APART_M), round(x - fx, 6), round(y - fy, 6))
        groups.setdefault(key, []).append((x, y))
    bad_cleared: list[np.ndarray] = []
    bad_opened: list[np.ndarray] = []
    for group in groups.values():
        origins, ends, hits = [], [], []
        for x, y in group:
            t = lidar.true_distances(x, y, 0.0, _NONE, np.zeros(0), _NONE, _NONE)
            ranges = lidar.ranges_from_distances(t, None)
            rays = scan_to_rays(x, y, 0.0, ranges, 0.0, lidar.angle_increment_rad, lidar.range_min_m,
                                lidar.range_max_m)
            origins.append(np.broadcast_to(rays.origin, rays.ends.shape))
            ends.append(rays.ends.astype(np.float64))
            hits.append(rays.hit)
        changed, cells = g.update_state(np.concatenate(origins), np.concatenate(ends), np.concatenate(hits),
                                        free_margin_m=free_margin_m)
        # G_0 has no bad vertex and no cleared wall cell: only the changed cells can.
        xy = np.array(group)
        for bad, out in ((cells[truth[cells] & ~g.occ.reshape(-1)[cells]], bad_cleared),
                         (changed[g.vertices.reshape(-1)[changed] & forbidden[changed]], bad_opened)):
            centre = g.cell_to_world(np.stack([bad // cols, bad % cols], axis=1))
            # Each bad cell to its pose, the nearest one of the merge (far from all others).
            nearest = np.argmin(((centre[:, None, :] - xy[None, :, :]) ** 2).sum(axis=2), axis=1)
            out.append(xy[nearest])
        g.apply_delta(cells, values0[cells])  # back to G_0 (checks the vertex bits too)
        g.delta()
    cleared_at = np.concatenate(bad_cleared)
    opened_at = np.concatenate(bad_opened)
    return (len(cleared_at), len(np.unique(cleared_at, axis=0)), len(opened_at), len(np.unique(opened_at, axis=0)))


@pytest.mark.parametrize("name", [p.stem for p in BUILTIN] + ["paper"])
def test_single_scans_from_lattice_corners_clear_no_wall_cell(name: str) -> None:
    """With ``free_margin_m = 0`` (the paper's rule): a free margin only shortens the free part
    of a hit ray, and the cells a sub-segment crosses are a subset of the segment's, so what
    holds at 0 holds at every margin."""
    m = _load(name)
    g0 = GridGraph.from_occupancy(m, CFG.grid.inflation_radius_m, CFG.grid.unknown_is_obstacle)
    poses = lattice_corner_poses(g0, 1.0, (0.0, 0.0)) + lattice_corner_poses(g0, 2.0, (0.35, 0.65))
    assert len(poses) >= 20, f"{name}: only {len(poses)} lattice-corner poses"
    cleared, cleared_poses, opened, opened_poses = single_scans(m, poses, 0.0)
    assert (cleared, opened) == (0, 0), (
        f"{name}: {cleared} real wall cells cleared at {cleared_poses} of {len(poses)} poses; {opened} vertices "
        f"within R_F = {CFG.grid.inflation_radius_m} m of a real wall at {opened_poses} poses")


def test_lattice_corner_poses_include_the_starts() -> None:
    """The pose set holds the default scenario's starts (whole metres, all vertices of G_0)."""
    g = GridGraph.from_occupancy(generate_factory_map(), CFG.grid.inflation_radius_m)
    poses = {(round(x, 9), round(y, 9)) for x, y in lattice_corner_poses(g, 1.0, (0.0, 0.0))}
    assert {(0.0, 0.0), (0.0, 1.0), (0.0, 2.0)} <= poses
    assert all(math.isclose(x, round(x)) for x, _ in poses)

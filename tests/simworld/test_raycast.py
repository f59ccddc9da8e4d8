"""The LiDAR and the wall rectangles, against independent oracles (dense sampling, rasterising)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fleet.config import FleetConfig, LidarConfig
from fleet.scenario import ObstacleSpec
from simworld.physics import World
from simworld.raycast import (CORNER_NUDGE_CELLS, GridCaster, Lidar, SolidRaster, cast_boxes, cast_circles,
                              merge_rectangles, rasterise_rectangles, ray_directions, solid_cells, world_raster)
from tests.simworld.raycast_reference import DenseGridCaster, StagedGridCaster, cast_circles_numpy
from tests.simworld.sim_fixtures import FakeMap, open_map, read_paper_map, scenario

# ------------------------------------------------------------------------------ rectangles


@pytest.mark.parametrize("seed", range(6))
def test_rectangles_cover_exactly_the_solid_cells(seed: int) -> None:
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(1, 40)), int(rng.integers(1, 40)))
    solid = rng.random(shape) < rng.uniform(0.05, 0.9)
    # Add blocks so that merging across rows matters.
    for _ in range(3):
        r, c = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        solid[r:r + int(rng.integers(1, 10)), c:c + int(rng.integers(1, 10))] = True
    rects = merge_rectangles(solid)
    counts = rasterise_rectangles(rects, shape)
    assert np.array_equal(counts, solid.astype(np.int32))  # covered once, nothing else
    assert len(rects) <= int(solid.sum())


def test_rectangles_merge_blocks_into_one() -> None:
    solid = np.zeros((10, 12), dtype=bool)
    solid[2:7, 3:9] = True
    assert merge_rectangles(solid).tolist() == [[2, 3, 7, 9]]
    assert merge_rectangles(np.zeros((3, 3), dtype=bool)).shape == (0, 4)


def test_rectangles_on_the_paper_map() -> None:
    m = read_paper_map()
    if m is None:
        pytest.skip("../shared/maps/paper-factory is absent")
    for unknown_is_open in (False, True):
        raster = world_raster(m, unknown_is_open)
        rects = merge_rectangles(raster.solid)
        assert np.array_equal(rasterise_rectangles(rects, raster.shape), raster.solid.astype(np.int32))
        # "Few": several cells per shape even on this map of thin, broken SLAM walls.
        assert len(rects) * 5 < int(raster.solid.sum())


def test_solid_cells_and_frame() -> None:
    data = np.array([[0, 100, -1], [0, 0, 0]], dtype=np.int8)
    m = FakeMap(data, 0.1, (1.0, 2.0))
    assert solid_cells(m, False).tolist() == [[False, True, True], [False, False, False]]
    assert solid_cells(m, True).tolist() == [[False, True, False], [False, False, False]]
    r = world_raster(m, True)
    assert r.shape == (4, 5) and r.origin_xy_m == pytest.approx((0.9, 1.9))
    assert r.solid[0].all() and r.solid[-1].all() and r.solid[:, 0].all() and r.solid[:, -1].all()
    assert r.solid[1:-1, 1:-1].tolist() == solid_cells(m, True).tolist()


# ------------------------------------------------------------------------------- the oracle


class Scene:
    """A random scene: a solid raster, circles and boxes; with a brute-force membership test."""

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.rng = rng
        rows, cols = 60, 70
        solid = rng.random((rows, cols)) < 0.04
        for _ in range(6):
            r, c = rng.integers(0, rows), rng.integers(0, cols)
            solid[r:r + int(rng.integers(1, 6)), c:c + int(rng.integers(1, 12))] = True
        self.raster = SolidRaster(solid, 0.05, (float(rng.uniform(-2, 2)), float(rng.uniform(-2, 2))))
        ox, oy = self.raster.origin_xy_m
        w, h = cols * 0.05, rows * 0.05
        self.circles_xy = np.column_stack([rng.uniform(ox, ox + w, 6), rng.uniform(oy, oy + h, 6)])
        self.circles_r = rng.uniform(0.05, 0.3, 6)
        lo = np.column_stack([rng.uniform(ox, ox + w, 4), rng.uniform(oy, oy + h, 4)])
        self.box_lo, self.box_hi = lo, lo + rng.uniform(0.05, 0.5, (4, 2))

    def inside(self, pts: np.ndarray) -> np.ndarray:
        """Whether points (..., 2) lie in any obstacle (independent of the casters)."""
        hit = self.raster.is_solid_at(pts)
        for c, r in zip(self.circles_xy, self.circles_r):
            hit |= np.hypot(pts[..., 0] - c[0], pts[..., 1] - c[1]) < r
        for lo, hi in zip(self.box_lo, self.box_hi):
            hit |= (pts[..., 0] >= lo[0]) & (pts[..., 0] <= hi[0]) & (pts[..., 1] >= lo[1]) & (pts[..., 1] <= hi[1])
        return hit

    def free_origin(self) -> tuple[float, float]:
        while True:
            ox, oy = self.raster.origin_xy_m
            p = np.array([self.rng.uniform(ox, ox + 3.5), self.rng.uniform(oy, oy + 3.0)])
            if not self.inside(p[None, :])[0]:
                return float(p[0]), float(p[1])


def _brute_first_hit(scene: Scene, x: float, y: float, cos: np.ndarray, sin: np.ndarray, max_range: float,
                     step: float) -> np.ndarray:
    s = np.arange(0.0, max_range + step, step)
    pts = np.stack([x + cos[:, None] * s[None, :], y + sin[:, None] * s[None, :]], axis=-1)
    hit = scene.inside(pts)
    first = hit.argmax(axis=1)
    return np.where(hit.any(axis=1), s[first], np.inf)


def _check_against_oracle(scene: Scene, x: float, y: float, cos: np.ndarray, sin: np.ndarray, t: np.ndarray,
                          max_range: float) -> None:
    step = 1e-3
    brute = _brute_first_hit(scene, x, y, cos, sin, max_range, step)
    # Never later than something the sampling found (nothing skipped) ...
    assert np.all(t <= brute + 1e-9)
    # ... and a reported hit is real: just past it lies an obstacle, or (a ray passing a
    # solid corner closer than CORNER_NUDGE_CELLS) it does a nudge further on along each axis.
    fin = np.isfinite(t)
    nudge = 1.01 * CORNER_NUDGE_CELLS * scene.raster.resolution_m
    for delta in (1e-7, 1e-6, 1e-5):
        past = np.stack([x + cos * (t + delta), y + sin * (t + delta)], axis=-1)
        ok = ~fin | scene.inside(past)
        for sx, sy in ((1.0, 0.0), (0.0, 1.0), (1.0, 1.0)):
            ok |= scene.inside(past + np.stack([sx * nudge * np.sign(cos), sy * nudge * np.sign(sin)], axis=-1))
        if ok.all():
            break
    assert ok.all(), f"rays {np.flatnonzero(~ok)} report a hit where there is none"
    # Sampling misses only hits that clip a corner by less than a sampling step.
    agree = np.isclose(t, brute, atol=step + 1e-9) | (np.isinf(t) & np.isinf(brute))
    assert agree.mean() > 0.97


@pytest.mark.parametrize("seed", range(8))
def test_grid_caster_matches_dense_sampling(seed: int) -> None:
    scene = Scene(seed)
    scene.circles_xy = np.zeros((0, 2))
    scene.circles_r = np.zeros(0)
    scene.box_lo = scene.box_hi = np.zeros((0, 2))
    caster = GridCaster(scene.raster, 2.5)
    for _ in range(3):
        x, y = scene.free_origin()
        cos, sin = ray_directions(float(scene.rng.uniform(-math.pi, math.pi)), 181)
        t = caster.cast(x, y, cos, sin)
        _check_against_oracle(scene, x, y, cos, sin, t, 2.5)


def test_grid_caster_axis_aligned_and_from_a_cell_corner() -> None:
    solid = np.zeros((20, 20), dtype=bool)
    solid[:, 15] = True
    solid[15, :] = True
    raster = SolidRaster(solid, 0.1, (0.0, 0.0))
    caster = GridCaster(raster, 5.0)
    cos = np.array([1.0, 0.0, -1.0, 0.0, math.sqrt(0.5)])
    sin = np.array([0.0, 1.0, 0.0, -1.0, math.sqrt(0.5)])
    t = caster.cast(0.5, 0.5, cos, sin)  # exactly on a cell corner
    assert t[0] == pytest.approx(1.0) and t[1] == pytest.approx(1.0)
    assert np.isinf(t[2]) and np.isinf(t[3])  # nothing outside the raster
    assert t[4] == pytest.approx(1.0 * math.sqrt(2.0))
    assert np.all(caster.cast(1.55, 0.3, cos, sin) == 0.0)  # inside a solid cell


@pytest.mark.parametrize("quadrant", range(4))
def test_grid_caster_sees_a_solid_corner_cell_entered_diagonally(quadrant: int) -> None:
    """A ray from a lattice corner at 45 degrees enters a block exactly through its corner.

    Issue 11: travelling down or left, floor of the crossing named the cell above or to the
    right of the corner, so the ray passed through the block's corner cell unseen (and the
    map's free pass cleared that wall cell). The hit must be at the corner, in every quadrant.
    """
    solid = np.zeros((40, 40), dtype=bool)
    sx, sy = (1, 1) if quadrant == 0 else (-1, 1) if quadrant == 1 else (-1, -1) if quadrant == 2 else (1, -1)
    # A 5 x 5 block whose nearest corner is 5 cells from (20, 20) diagonally, in that quadrant.
    rows = slice(25, 30) if sy > 0 else slice(10, 15)
    cols = slice(25, 30) if sx > 0 else slice(10, 15)
    solid[rows, cols] = True
    caster = GridCaster(SolidRaster(solid, 0.05, (-1.0, -1.0)), 3.5)
    bearing = math.atan2(sy, sx)
    for x, y in ((0.0, 0.0), (0.05, 0.05), (-0.05, 0.1)):  # lattice corners, block moved along
        solid[:] = False
        solid[rows.start + round(y / 0.05):rows.stop + round(y / 0.05), cols.start + round(x / 0.05):cols.stop
              + round(x / 0.05)] = True
        caster = GridCaster(SolidRaster(solid, 0.05, (-1.0, -1.0)), 3.5)
        t = caster.cast(x, y, np.array([math.cos(bearing)]), np.array([math.sin(bearing)]))
        assert t[0] == pytest.approx(5 * 0.05 * math.sqrt(2.0), abs=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_grid_caster_from_outside_the_raster(seed: int) -> None:
    scene = Scene(100 + seed)
    scene.circles_xy = np.zeros((0, 2))
    scene.circles_r = np.zeros(0)
    scene.box_lo = scene.box_hi = np.zeros((0, 2))
    caster = GridCaster(scene.raster, 2.5)
    ox, oy = scene.raster.origin_xy_m
    x, y = ox - 0.7, oy + 1.0
    cos, sin = ray_directions(float(scene.rng.uniform(-1.0, 1.0)), 181)
    _check_against_oracle(scene, x, y, cos, sin, caster.cast(x, y, cos, sin), 2.5)


def _hard_poses(raster: SolidRaster, rng: np.random.Generator, count: int) -> list[tuple[float, float, float]]:
    """Poses in free cells: anywhere, beside solid cells, on cell corners and edges; some axis headings."""
    res, (ox, oy) = raster.resolution_m, raster.origin_xy_m
    solid = raster.solid
    near = np.zeros_like(solid)
    near[1:] |= solid[:-1]
    near[:-1] |= solid[1:]
    near[:, 1:] |= solid[:, :-1]
    near[:, :-1] |= solid[:, 1:]
    free = np.argwhere(~solid)
    beside = np.argwhere(~solid & near)
    out = []
    for i in range(count):
        cells = beside if i % 2 and len(beside) else free
        r, c = cells[rng.integers(len(cells))]
        fx, fy = rng.random(2)
        if i % 4 == 1:
            # A cell corner (the far ones of the last row and column lie outside the raster).
            fx = float(rng.integers(0, 2)) if c + 1 < solid.shape[1] else 0.0
            fy = float(rng.integers(0, 2)) if r + 1 < solid.shape[0] else 0.0
        elif i % 4 == 2:
            fx = 0.0  # a vertical cell edge
        theta = float(rng.integers(-8, 9)) * math.pi / 4 if i % 3 == 0 else float(rng.uniform(-math.pi, math.pi))
        out.append((ox + (c + fx) * res, oy + (r + fy) * res, theta))
    return out


@pytest.mark.parametrize("split", [0, 1, 9, 30, 1000])
@pytest.mark.parametrize("seed", range(4))
def test_grid_caster_is_bit_for_bit_the_dense_cast(seed: int, split: int) -> None:
    """The compiled cast and the numpy staged one against the plain dense one: equal arrays (inf included)."""
    scene = Scene(400 + seed)
    rng = scene.rng
    rasters = [scene.raster, world_raster(FakeMap(np.where(scene.raster.solid, 100, 0).astype(np.int8), 0.05,
                                                  scene.raster.origin_xy_m), False)]
    for raster in rasters:
        for max_range, n_rays in ((3.5, 360), (1.3, 37)):
            fast, dense = GridCaster(raster, max_range), DenseGridCaster(raster, max_range)
            staged = StagedGridCaster(raster, max_range, split=split)
            for x, y, theta in _hard_poses(raster, rng, 40):
                cos, sin = ray_directions(theta, n_rays)
                got, want = fast.cast(x, y, cos, sin), dense.cast(x, y, cos, sin)
                assert np.array_equal(got, want), (x, y, theta, np.flatnonzero(got != want))
                assert np.array_equal(staged.cast(x, y, cos, sin), want), (x, y, theta)


@pytest.mark.parametrize("seed", range(4))
def test_grid_caster_skipping_open_space_is_bit_for_bit_the_dense_cast(seed: int) -> None:
    """Open halls with thin walls and specks, where the kernel jumps over free cells most."""
    rng = np.random.default_rng(600 + seed)
    solid = rng.random((160, 180)) < 0.0015
    for _ in range(8):
        r, c = rng.integers(0, 160), rng.integers(0, 180)
        if rng.random() < 0.5:
            solid[r, c:c + int(rng.integers(5, 80))] = True
        else:
            solid[r:r + int(rng.integers(5, 80)), c] = True
    raster = SolidRaster(solid, 0.05, (float(rng.uniform(-2, 2)), float(rng.uniform(-2, 2))))
    hits = misses = 0
    for max_range, n_rays in ((3.5, 360), (6.0, 181)):
        fast, dense = GridCaster(raster, max_range), DenseGridCaster(raster, max_range)
        for x, y, theta in _hard_poses(raster, rng, 60):
            cos, sin = ray_directions(theta, n_rays)
            got, want = fast.cast(x, y, cos, sin), dense.cast(x, y, cos, sin)
            assert np.array_equal(got, want), (x, y, theta, np.flatnonzero(got != want))
            hits += int(np.isfinite(want).sum())
            misses += int(np.isinf(want).sum())
    assert hits > 1000 and misses > 1000  # long hits across open space and open rays alike


def test_grid_caster_is_bit_for_bit_the_dense_cast_on_the_paper_map() -> None:
    m = read_paper_map()
    if m is None:
        pytest.skip("../shared/maps/paper-factory is absent")
    raster = world_raster(m, False)
    fast, dense, staged = GridCaster(raster, 3.5), DenseGridCaster(raster, 3.5), StagedGridCaster(raster, 3.5)
    rng = np.random.default_rng(7)
    for x, y, theta in _hard_poses(raster, rng, 150):
        cos, sin = ray_directions(theta, 360)
        want = dense.cast(x, y, cos, sin)
        assert np.array_equal(fast.cast(x, y, cos, sin), want), (x, y, theta)
        assert np.array_equal(staged.cast(x, y, cos, sin), want), (x, y, theta)


@pytest.mark.parametrize("seed", range(6))
def test_cast_circles_is_bit_for_bit_the_numpy_cast(seed: int) -> None:
    """The compiled circle cast against the numpy one it replaced: equal arrays (0 and inf included)."""
    rng = np.random.default_rng(500 + seed)
    for n_circles in (1, 3, 40):
        centers = rng.uniform(-3.0, 3.0, (n_circles, 2))
        radii = rng.uniform(0.01, 0.5, n_circles)
        for _ in range(20):
            x, y = rng.uniform(-3.0, 3.0, 2)
            if rng.random() < 0.2:
                # Exactly tangent and grazing rays, and an origin on a circle's rim.
                k = int(rng.integers(n_circles))
                x, y = centers[k, 0] + radii[k], centers[k, 1]
            cos, sin = ray_directions(float(rng.choice([0.0, math.pi / 2, rng.uniform(-math.pi, math.pi)])), 360)
            got = cast_circles(float(x), float(y), cos, sin, centers, radii)
            want = cast_circles_numpy(float(x), float(y), cos, sin, centers, radii)
            assert np.array_equal(got, want), (x, y, np.flatnonzero(got != want))
    assert np.array_equal(cast_circles(0.0, 0.0, cos, sin, np.zeros((0, 2)), np.zeros(0)), np.full(360, np.inf))


@pytest.mark.parametrize("seed", range(6))
def test_circles_and_boxes_match_dense_sampling(seed: int) -> None:
    scene = Scene(200 + seed)
    scene.raster = SolidRaster(np.zeros_like(scene.raster.solid), 0.05, scene.raster.origin_xy_m)
    x, y = scene.free_origin()
    cos, sin = ray_directions(0.3, 360)
    t = np.minimum(cast_circles(x, y, cos, sin, scene.circles_xy, scene.circles_r),
                   cast_boxes(x, y, cos, sin, scene.box_lo, scene.box_hi))
    t[t > 4.0] = np.inf
    _check_against_oracle(scene, x, y, cos, sin, t, 4.0)


def test_inside_a_circle_or_box_hits_at_zero() -> None:
    cos, sin = ray_directions(0.0, 8)
    assert np.all(cast_circles(0.0, 0.0, cos, sin, np.array([[0.1, 0.0]]), np.array([0.2])) == 0.0)
    assert np.all(cast_boxes(0.0, 0.0, cos, sin, np.array([[-1.0, -1.0]]), np.array([[1.0, 1.0]])) == 0.0)
    behind = cast_circles(0.0, 0.0, np.array([1.0]), np.array([0.0]), np.array([[-1.0, 0.0]]), np.array([0.2]))
    assert np.isinf(behind[0])


@pytest.mark.parametrize("seed", range(5))
def test_lidar_noise_free_matches_oracle_and_conventions(seed: int) -> None:
    scene = Scene(300 + seed)
    lidar = Lidar(scene.raster, 360, 0.12, 3.5, 0.0)
    x, y = scene.free_origin()
    theta = float(scene.rng.uniform(-math.pi, math.pi))
    args = (scene.circles_xy, scene.circles_r, scene.box_lo, scene.box_hi)
    t = lidar.true_distances(x, y, theta, *args)
    cos, sin = ray_directions(theta, 360)
    _check_against_oracle(scene, x, y, cos, sin, t, 3.5)
    r = lidar.scan(x, y, theta, *args, rng=None)
    assert r.dtype == np.float32 and r.shape == (360,)
    fin = np.isfinite(t)
    assert np.array_equal(np.isposinf(r), ~fin)
    assert np.array_equal(np.isneginf(r), fin & (t < 0.12))
    ok = fin & (t >= 0.12)
    assert np.allclose(r[ok], t[ok], atol=1e-6)


def test_too_close_is_reported_and_blocks() -> None:
    raster = SolidRaster(np.zeros((10, 10), dtype=bool), 0.5, (-2.5, -2.5))
    lidar = Lidar(raster, 4, 0.12, 3.5, 0.0)
    # A small disk 8 cm ahead hides the box behind it.
    r = lidar.scan(0.0, 0.0, 0.0, np.array([[0.1, 0.0]]), np.array([0.02]), np.array([[1.0, -1.0]]),
                   np.array([[1.5, 1.0]]), rng=None)
    assert np.isneginf(r[0]) and np.isposinf(r[1])
    plus = Lidar(raster, 4, 0.12, 3.5, 0.0, too_close_value=math.inf)
    assert np.isposinf(plus.scan(0.0, 0.0, 0.0, np.array([[0.1, 0.0]]), np.array([0.02]), np.zeros((0, 2)),
                                 np.zeros((0, 2)), rng=None)[0])


def test_noise_is_gaussian_and_clipped() -> None:
    raster = SolidRaster(np.zeros((4, 4), dtype=bool), 1.0, (-2.0, -2.0))
    lidar = Lidar(raster, 360, 0.12, 3.5, 0.02)
    rng = np.random.default_rng(5)
    centers, radii = np.array([[1.0, 0.0]]), np.array([0.5])
    truth = lidar.true_distances(0.0, 0.0, 0.0, centers, radii, np.zeros((0, 2)), np.zeros((0, 2)))
    errs = []
    for _ in range(50):
        r = lidar.scan(0.0, 0.0, 0.0, centers, radii, np.zeros((0, 2)), np.zeros((0, 2)), rng=rng).astype(np.float64)
        fin = np.isfinite(truth)
        assert np.array_equal(np.isfinite(r), fin)
        assert np.all((r[fin] >= 0.12) & (r[fin] <= 3.5))
        errs.append(r[fin] - truth[fin])
    e = np.concatenate(errs)
    assert abs(e.mean()) < 0.002 and 0.018 < e.std() < 0.022


# ------------------------------------------------------------------------------ World.scan


def _quiet_cfg() -> FleetConfig:
    return replace(FleetConfig(), lidar=LidarConfig(noise_std_m=0.0))


def test_world_scan_bearings_own_body_and_other_robots() -> None:
    sc = scenario([(1, (2.0, 2.0, math.pi / 2)), (2, (2.0, 3.0, 0.0))],
                  obstacles=[ObstacleSpec(kind="disk", center=(1.0, 2.0), radius=0.1)])
    world = World(sc, open_map(), _quiet_cfg(), np.random.default_rng(0))
    r = world.scan(1)
    # Ray 0 points along the heading (+y): robot 2's disk; ray 90 is 90 deg to the left (-x).
    assert r[0] == pytest.approx(1.0 - 0.21, abs=1e-5)
    assert r[90] == pytest.approx(1.0 - 0.1, abs=1e-5)
    # Ray 270 (to the right, +x): the frame wall at x = 6.0 (120 cells of 5 cm), 4 m away.
    assert np.isposinf(r[270])
    # The own body (radius 0.21 > range_min 0.12) never shows.
    assert not np.any(np.isneginf(r))
    world.remove_robot(2)
    assert np.isposinf(world.scan(1)[0])


def test_world_scan_sees_present_obstacles_only() -> None:
    sc = scenario([(1, (1.0, 1.0, 0.0))],
                  obstacles=[ObstacleSpec(kind="box", center=(2.0, 1.0), size=(0.4, 0.4), appear_s=0.25),
                             ObstacleSpec(kind="walker", radius=0.2, speed=0.0, route=((1.0, 2.0), (1.0, 3.0)))])
    world = World(sc, open_map(), _quiet_cfg(), np.random.default_rng(0))
    assert np.isposinf(world.scan(1)[0])
    assert world.scan(1)[90] == pytest.approx(0.8, abs=1e-5)
    for _ in range(3):
        world.step({})
    assert world.scan(1)[0] == pytest.approx(0.8, abs=1e-5)


def test_world_scan_agrees_with_pymunk_queries_on_the_paper_map() -> None:
    """Independent oracle: the same rays cast one by one by pymunk against the world's own shapes."""
    m = read_paper_map()
    if m is None:
        pytest.skip("../shared/maps/paper-factory is absent")
    obstacles = [ObstacleSpec(kind="box", center=(1.5, 0.5), size=(0.4, 0.6)),
                 ObstacleSpec(kind="disk", center=(-1.0, 1.0), radius=0.25),
                 ObstacleSpec(kind="walker", radius=0.25, speed=0.8, route=((1.0, -1.5), (1.0, 3.0)))]
    world = World(scenario([(1, (0.0, 0.0, 0.3)), (2, (0.0, 1.0, 2.0)), (3, (0.0, 2.0, -1.0))], obstacles=obstacles),
                  m, _quiet_cfg(), np.random.default_rng(0))
    lidar = world.lidar
    for _ in range(3):
        world.step({1: (0.2, 0.5), 2: (0.1, -0.3), 3: (0.2, 0.0)})
        for rid in world.robot_ids():
            s = world.truth(rid)
            got = world.scan(rid).astype(np.float64)
            ref = np.full(lidar.n_rays, np.inf)
            for k in range(lidar.n_rays):
                b = s.theta + k * lidar.angle_increment_rad
                end = (s.x + lidar.range_max_m * math.cos(b), s.y + lidar.range_max_m * math.sin(b))
                hit = world.space.segment_query_first((s.x, s.y), end, 0.0, world.robot_filter(rid))
                if hit is not None:
                    ref[k] = hit.alpha * lidar.range_max_m
            ref[ref < lidar.range_min_m] = -np.inf
            agree = np.isclose(got, ref, atol=1e-4) | (got == ref)
            assert agree.mean() > 0.99 and np.isfinite(got).sum() > 20


def test_a_map_too_large_for_the_casters_indices_is_a_clear_map_error() -> None:
    from fleet.errors import MapError

    with pytest.raises(MapError, match="16500 x 4 cells.*coarser resolution"):
        GridCaster(SolidRaster(np.zeros((16500, 4), dtype=bool), 0.05, (0.0, 0.0)), 3.5)
    GridCaster(SolidRaster(np.zeros((16000, 4), dtype=bool), 0.05, (0.0, 0.0)), 3.5)  # this one fits

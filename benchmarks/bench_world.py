"""Benchmark of the simulated world: one LiDAR scan and one World.step.

Run: ``/work/venv/bin/python benchmarks/bench_world.py [--map ../shared/maps/paper-factory/map.yaml]``

* scan: one 360-ray scan on the paper map with 3 robots at the paper's starts and a box, a
  disk and a walker nearby; baseline: the same rays cast one at a time with pymunk's
  ``segment_query_first`` on the world's own space (walls as merged rectangles), and the
  fraction of rays on which the two agree within 1 mm (noise off);
* kernels: numba's first call in this process (loaded from the on-disk cache, or compiled
  when there is none);
* grid cast: ``GridCaster.cast`` (the numba kernel) beside the numpy staged cast it replaced
  and the dense cast before that (``tests/simworld/raycast_reference.py``), at the paper's
  starts and at 60 free poses, and ``World.scan`` with the kernel and with the numpy staged
  cast; the outputs must be equal bit for bit;
* circles: ``cast_circles`` (numba) beside the numpy cast it replaced, 360 rays, for 3 and
  30 circles; equal bit for bit;
* step: one ``World.step`` (T_s in 5 sub-steps) with 3 and with 30 robots driving arcs,
  and the world's real-time factor when every robot also scans at the LiDAR rate; and with
  the walker among the 3 paper robots, walkers who see robots beside blind ones.
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fleet.config import FleetConfig, LidarConfig
from fleet.mapio import read_ros_map
from fleet.scenario import ObstacleSpec, RobotSpec, Scenario
from simworld.physics import World
from simworld.raycast import cast_circles, warm_up

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.simworld.raycast_reference import DenseGridCaster, StagedGridCaster, cast_circles_numpy  # noqa: E402

DEFAULT_MAP = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "paper-factory" / "map.yaml"


def _timed(fn, repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _stats(samples: list[float]) -> str:
    s = sorted(samples)
    return f"median {statistics.median(s) * 1e6:8.1f} us   p95 {s[int(0.95 * (len(s) - 1))] * 1e6:8.1f} us"


def _scenario(map_yaml: Path, poses: list[tuple[float, float, float]], obstacles: tuple[ObstacleSpec, ...]) -> Scenario:
    return Scenario(name="bench", source="bench", map_yaml=map_yaml,
                    robots=tuple(RobotSpec(id=i + 1, pose=p) for i, p in enumerate(poses)), zones={},
                    obstacles=obstacles)


def _free_starts(world_solid: np.ndarray, res: float, origin: tuple[float, float], n: int, clearance_m: float,
                 spacing_m: float, rng: np.random.Generator) -> list[tuple[float, float, float]]:
    """n poses on cells at least clearance_m from any solid cell and spacing_m apart."""
    from scipy.ndimage import distance_transform_edt

    dist = distance_transform_edt(~world_solid) * res
    rows, cols = np.nonzero(dist >= clearance_m)
    order = rng.permutation(len(rows))
    poses: list[tuple[float, float, float]] = []
    for k in order:
        x = origin[0] + (cols[k] + 0.5) * res
        y = origin[1] + (rows[k] + 0.5) * res
        if all(math.hypot(x - p[0], y - p[1]) >= spacing_m for p in poses):
            poses.append((x, y, float(rng.uniform(-math.pi, math.pi))))
            if len(poses) == n:
                return poses
    raise SystemExit(f"only {len(poses)} free starts with {clearance_m} m clearance")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map", type=Path, default=DEFAULT_MAP)
    ap.add_argument("--repeat", type=int, default=300)
    args = ap.parse_args(argv)
    if not args.map.exists():
        print(f"no map at {args.map}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    warm_up()
    print(f"numba kernels ready (cache or compile): {(time.perf_counter() - t0) * 1e3:.0f} ms")
    occupancy = read_ros_map(args.map)
    cfg = FleetConfig()
    quiet = replace(cfg, lidar=LidarConfig(noise_std_m=0.0))
    print(f"python {platform.python_version()} on {platform.machine()}, map {args.map.name} {occupancy.data.shape}")

    obstacles = (
        ObstacleSpec(kind="box", center=(1.5, 0.5), size=(0.4, 0.6)),
        ObstacleSpec(kind="disk", center=(-1.0, 1.0), radius=0.25),
        ObstacleSpec(kind="walker", radius=0.25, speed=0.8, route=((1.0, -1.5), (1.0, 3.0))),
    )
    paper = _scenario(args.map, [(0.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 2.0, 0.0)], obstacles)
    t0 = time.perf_counter()
    world = World(paper, occupancy, quiet, np.random.default_rng(1))
    print(f"World() build: {(time.perf_counter() - t0) * 1e3:.1f} ms, {len(world.rectangles)} wall rectangles "
          f"for {int(world.raster.solid.sum())} solid cells (with the frame)")
    world.step({})

    # ---- scan
    world.scan(2)
    ours = _timed(lambda: world.scan(2), args.repeat)
    lidar = world.lidar
    truth = world.truth(2)
    bearings = truth.theta + np.arange(lidar.n_rays) * lidar.angle_increment_rad
    ends = [(truth.x + lidar.range_max_m * math.cos(b), truth.y + lidar.range_max_m * math.sin(b)) for b in bearings]
    space, flt, start = world.space, world.robot_filter(2), (truth.x, truth.y)

    def per_ray() -> np.ndarray:
        out = np.full(len(ends), np.inf)
        for k, end in enumerate(ends):
            hit = space.segment_query_first(start, end, 0.0, flt)
            if hit is not None:
                out[k] = hit.alpha * lidar.range_max_m
        return out

    base = _timed(per_ray, max(20, args.repeat // 10))
    ref = per_ray()
    ref = np.where(ref < lidar.range_min_m, -np.inf, ref)
    got = world.scan(2).astype(np.float64)
    agree = np.mean(np.isclose(got, ref, atol=1e-3) | (got == ref))
    m_ours, m_base = statistics.median(ours), statistics.median(base)
    print(f"scan, 360 rays, vectorised        : {_stats(ours)}")
    print(f"scan, per-ray segment_query_first : {_stats(base)}")
    print(f"ratio baseline / vectorised       : {m_base / m_ours:.1f}x ; rays agreeing within 1 mm: {agree:.1%}")

    # ---- grid cast: numba kernel beside the numpy staged and dense casts, same rays, same run
    grid = lidar._grid
    staged = StagedGridCaster(world.raster, lidar.range_max_m)
    dense = DenseGridCaster(world.raster, lidar.range_max_m)
    free = _free_starts(world.raster.solid, world.raster.resolution_m, world.raster.origin_xy_m, 60, 0.3, 0.3,
                        np.random.default_rng(4))
    cases = [(truth.x, truth.y, np.cos(bearings), np.sin(bearings))]
    cases += [(x, y, *np.array(np.broadcast_arrays(*(f(th + np.arange(lidar.n_rays) * lidar.angle_increment_rad)
                                                      for f in (np.cos, np.sin))))) for x, y, th in free]
    for x, y, c, s in cases:
        want = dense.cast(x, y, c, s)
        if not (np.array_equal(grid.cast(x, y, c, s), want) and np.array_equal(staged.cast(x, y, c, s), want)):
            raise SystemExit(f"the kernel, staged and dense casts differ at ({x}, {y})")
    reps = max(10, args.repeat // 20)
    for label, subset in (("paper start", cases[:1]), ("60 free poses", cases[1:])):
        m_fast = statistics.median(min(_timed(lambda: grid.cast(x, y, c, s), reps)) for x, y, c, s in subset)
        m_staged = statistics.median(min(_timed(lambda: staged.cast(x, y, c, s), reps)) for x, y, c, s in subset)
        m_dense = statistics.median(min(_timed(lambda: dense.cast(x, y, c, s), reps)) for x, y, c, s in subset)
        print(f"GridCaster.cast, {label:13s}   : numba {m_fast * 1e6:7.1f} us, numpy staged {m_staged * 1e6:7.1f} us "
              f"({m_staged / m_fast:.1f}x), dense {m_dense * 1e6:7.1f} us ({m_dense / m_fast:.1f}x)")
    # ---- circles: numba beside numpy, 3 and 30 circles around the paper start
    circle_rng = np.random.default_rng(5)
    c, s = np.cos(bearings), np.sin(bearings)
    for n_circles in (3, 30):
        centers = np.column_stack([truth.x + circle_rng.uniform(-3, 3, n_circles),
                                   truth.y + circle_rng.uniform(-3, 3, n_circles)])
        radii = circle_rng.uniform(0.1, 0.3, n_circles)
        if not np.array_equal(cast_circles(truth.x, truth.y, c, s, centers, radii),
                              cast_circles_numpy(truth.x, truth.y, c, s, centers, radii)):
            raise SystemExit("the numba and numpy circle casts differ")
        m_fast = min(_timed(lambda: cast_circles(truth.x, truth.y, c, s, centers, radii), args.repeat))
        m_np = min(_timed(lambda: cast_circles_numpy(truth.x, truth.y, c, s, centers, radii), args.repeat))
        print(f"cast_circles, {n_circles:2d} circles          : numba {m_fast * 1e6:7.1f} us, numpy {m_np * 1e6:7.1f} us "
              f"({m_np / m_fast:.1f}x)")
    # Interleaved, so that load from other work on the machine falls on both alike.
    fast_times: list[float] = []
    staged_times: list[float] = []
    try:
        for _ in range(args.repeat):
            for caster, out in ((grid, fast_times), (staged, staged_times)):
                lidar._grid = caster  # type: ignore[assignment]
                t0 = time.perf_counter()
                world.scan(2)
                out.append(time.perf_counter() - t0)
        staged_scan = world.scan(2)
    finally:
        lidar._grid = grid
    fast_scan = world.scan(2)
    if not np.array_equal(fast_scan, staged_scan):
        raise SystemExit("World.scan differs between the numba and the numpy staged cast")
    print(f"World.scan, numba grid cast       : {_stats(fast_times)}")
    print(f"World.scan, numpy staged (baseline): {_stats(staged_times)}; "
          f"{statistics.median(staged_times) / statistics.median(fast_times):.2f}x (circles numba in both)")

    # ---- step
    starts = _free_starts(world.raster.solid, world.raster.resolution_m, world.raster.origin_xy_m, 30, 0.6, 1.0,
                          np.random.default_rng(2))
    for n in (3, 30):
        sc = _scenario(args.map, starts[:n], obstacles)
        w = World(sc, occupancy, cfg, np.random.default_rng(3))
        cmds = {i: (0.2, 0.6 if i % 2 else -0.6) for i in w.robot_ids()}
        for _ in range(10):
            w.step(cmds)
        steps = _timed(lambda: w.step(cmds), args.repeat)
        scans = _timed(lambda: [w.scan(i) for i in w.robot_ids()], max(20, args.repeat // 5))
        # LiDAR at rate_hz against the control rate 1 / T_s: a scan every this many ticks.
        every = max(1, round(1.0 / (cfg.lidar.rate_hz * cfg.controller.sample_time_s)))
        per_tick = statistics.median(steps) + statistics.median(scans) / every
        print(f"step, {n:2d} robots                   : {_stats(steps)}; "
              f"all {n} scans {statistics.median(scans) * 1e3:.2f} ms; world alone runs "
              f"{cfg.controller.sample_time_s / per_tick:.0f}x real time; collisions {w.collision_counts()}")
    # ---- walkers who see robots beside blind ones: the paper's starts, the walker among them
    walker_steps: dict[bool, list[float]] = {True: [], False: []}
    worlds = {avoid: World(paper, occupancy, replace(cfg, world=replace(cfg.world, walkers_avoid_robots=avoid)),
                           np.random.default_rng(3)) for avoid in (True, False)}
    cmds = {1: (0.1, 0.3), 2: (0.0, 0.0), 3: (0.1, -0.3)}
    for _ in range(args.repeat):
        for avoid, w in worlds.items():
            t0 = time.perf_counter()
            w.step(cmds)
            walker_steps[avoid].append(time.perf_counter() - t0)
    print(f"step, 3 robots, walker sees robots: {_stats(walker_steps[True])}; blind walker (baseline) "
          f"{_stats(walker_steps[False])}; walker contacts {worlds[True].collision_counts()['walker_into_stopped_robot']}"
          f" / {worlds[False].collision_counts()['walker_into_stopped_robot']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

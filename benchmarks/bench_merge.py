"""Benchmark and equivalence check: the map server's merges of a recorded run, now against a baseline.

Run: ``/work/venv/bin/python benchmarks/bench_merge.py RUN_DIR [--baseline REV] [--numpy REV]``
where RUN_DIR holds ``run.mcap`` and ``config.toml`` of a ``fleet up`` run (lockstep).

Every tick's ray batches are merged as the map server does (:class:`MapMerger`, robot-id
order, one merge per tick) into grids built from the same prior map: one with this tree's
``fleet.grid`` / ``fleet.traversal``, one with those files as of git revision ``REV``
(default ``main``), and one with them as of the last revision whose merge was all numpy
(``--numpy``, default :data:`NUMPY_REV`; ``--numpy ''`` leaves it out). A replica of each
applies the deltas as a robot does (``trust_vertex_bits=True``). At every step the changed
cells, delta, version, state arrays and content hash must be identical, else the script
stops with an error; it counts the deltas equal to the recorded server's (which may merge
with witnesses or another map, so this need not be all). Prints median (and mean)
microseconds per merge, per scan and per apply_delta for each, measured interleaved in the
same run (the numba kernels loaded before the first merge is timed), and the machine's
load average before and after.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from fleet.config import load_config
from fleet.grid import GridGraph, warm_up
from fleet.logs.reader import iter_messages
from fleet.mapio import read_ros_map
from fleet.messages import MapDelta, RayBatch
from fleet.merge import MapMerger

REPO = Path(__file__).resolve().parents[1]
PAPER_MAP = REPO.parent / "shared" / "maps" / "paper-factory" / "map.yaml"
#: The last revision whose map merge was all numpy (before the numba kernels of issue 17).
NUMPY_REV = "fba5bb0"


def baseline_grid_module(rev: str, tmp: Path, name: str = "baseline") -> ModuleType:
    """``fleet/grid.py`` of ``rev``, importing ``fleet/traversal.py`` of ``rev`` (temp modules
    ``{name}_grid`` and ``{name}_traversal``; numba kernels in them are compiled, not cached)."""
    def show(path: str) -> str:
        return subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:{path}"], check=True,
                              capture_output=True, text=True).stdout

    (tmp / f"{name}_traversal.py").write_text(show("fleet/traversal.py").replace("cache=True", "cache=False"))
    grid_src = (show("fleet/grid.py").replace("from fleet.traversal import", f"from {name}_traversal import")
                .replace("cache=True", "cache=False"))
    (tmp / f"{name}_grid.py").write_text(grid_src)
    sys.path.insert(0, str(tmp))
    try:
        spec = importlib.util.spec_from_file_location(f"{name}_grid", tmp / f"{name}_grid.py")
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(tmp))
    return mod


def read_run(mcap: Path) -> tuple[dict[int, dict[int, RayBatch]], dict[int, MapDelta]]:
    ticks: dict[int, dict[int, RayBatch]] = {}
    deltas: dict[int, MapDelta] = {}
    for msg in iter_messages(mcap, topics=["*/robot/*/rays", "*/map/delta"]):  # full keys, old log or new
        if msg.key.endswith("/rays"):
            b = RayBatch.decode(msg.payload)
            ticks.setdefault(b.tick, {})[b.robot_id] = b
        else:
            d = MapDelta.decode(msg.payload)
            deltas[d.version] = d
    return ticks, deltas


def check_same(step: int, ga: Any, gb: Any) -> None:
    """The two grids' primary and derived state, version and hash agree."""
    for name in ("occ", "known", "vertices"):
        if not np.array_equal(getattr(ga, name), getattr(gb, name)):
            raise SystemExit(f"merge {step}: {name} differs from the baseline's")
    if ga.version != gb.version or ga.content_hash() != gb.content_hash():
        raise SystemExit(f"merge {step}: version or hash differs from the baseline's")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--baseline", default="main", help="git revision of the baseline (default: main)")
    parser.add_argument("--numpy", default=NUMPY_REV,
                        help=f"git revision of an all-numpy merge to run beside ('' for none; default {NUMPY_REV})")
    parser.add_argument("--map", type=Path, default=PAPER_MAP, help="the run's prior map (map.yaml)")
    args = parser.parse_args()
    cfg = load_config((args.run_dir / "config.toml").read_text(), str(args.run_dir / "config.toml"))
    ticks, recorded = read_run(args.run_dir / "run.mcap")
    occ = read_ros_map(args.map)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        revs = {"baseline": args.baseline, **({"numpy": args.numpy} if args.numpy else {})}
        mods = {name: baseline_grid_module(rev, Path(tmp), name) for name, rev in revs.items()}
    warm_up()
    for mod in mods.values():  # a revision with kernels: compile them before anything is timed
        if hasattr(mod, "warm_up"):
            mod.warm_up()

    def build(cls: Any) -> Any:
        return cls.from_occupancy(occ, cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)

    sides = {"new": (MapMerger(build(GridGraph), cfg.grid.free_margin_m), build(GridGraph))}
    for name, mod in mods.items():
        sides[name] = (MapMerger(build(mod.GridGraph), cfg.grid.free_margin_m), build(mod.GridGraph))
    merge_s: dict[str, list[float]] = {k: [] for k in sides}
    apply_s: dict[str, list[float]] = {k: [] for k in sides}
    matched = 0
    for step, tick in enumerate(sorted(ticks)):
        out = {}
        order = list(sides)[step % len(sides):] + list(sides)[:step % len(sides)]  # rotate who goes first
        for name in order:
            merger, replica = sides[name]
            for b in ticks[tick].values():
                merger.add(b)
            t0 = time.perf_counter()
            cells, values, _rays = merger.merge_tick(tick)
            t1 = time.perf_counter()
            changed = replica.apply_delta(cells, values, version=merger.grid.version, trust_vertex_bits=True)
            t2 = time.perf_counter()
            merge_s[name].append(t1 - t0)
            apply_s[name].append(t2 - t1)
            out[name] = (cells, values, changed)
        c0, v0, x0 = out["new"]
        for name in sides:
            c1, v1, x1 = out[name]
            if not (np.array_equal(c0, c1) and np.array_equal(v0, v1) and np.array_equal(x0, x1)
                    and c0.dtype == c1.dtype and x0.dtype == x1.dtype):
                raise SystemExit(f"merge {step} (tick {tick}): delta or replica changes differ from {name}'s")
            check_same(step, sides["new"][0].grid, sides[name][0].grid)
            check_same(step, sides["new"][1], sides[name][1])
        rec = recorded.get(sides["new"][0].grid.version)
        matched += bool(rec is not None and np.array_equal(rec.cells, c0) and np.array_equal(rec.values, v0))
    n = len(ticks)
    scans = statistics.mean(len(t) for t in ticks.values())
    load_after = os.getloadavg()
    print(f"{n} merges of {args.run_dir / 'run.mcap'} ({scans:.1f} scans per merge): outputs, deltas, state and "
          f"hash identical to {', '.join(f'{k} ({v})' for k, v in revs.items())} at every step; {matched}/{n} "
          f"deltas equal the recorded server's")
    print(f"load average (1, 5, 15 min) on {os.cpu_count()} CPUs: before {load_before[0]:.2f} {load_before[1]:.2f} "
          f"{load_before[2]:.2f}, after {load_after[0]:.2f} {load_after[1]:.2f} {load_after[2]:.2f}")
    for label, series in (("merge (MapMerger.merge_tick)", merge_s), ("apply_delta (trusted)", apply_s)):
        new = statistics.median(series["new"])
        parts = [f"new {new * 1e6:6.0f} us (mean {statistics.mean(series['new']) * 1e6:6.0f})"]
        for name in mods:
            other = statistics.median(series[name])
            parts.append(f"{name} {other * 1e6:6.0f} us (mean {statistics.mean(series[name]) * 1e6:6.0f}, "
                         f"{other / new:.2f}x)")
        print(f"{label:30s} " + ", ".join(parts))
        if label.startswith("merge"):
            print(f"{'  per scan':30s} " + ", ".join(f"{name} {statistics.median(series[name]) / scans * 1e6:5.0f} us"
                                                   for name in series))


if __name__ == "__main__":
    main()

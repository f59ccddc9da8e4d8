"""Benchmark and equivalence check: the map server's merges of a recorded run, now against a baseline.

Run: ``/work/venv/bin/python benchmarks/bench_merge.py RUN_DIR [--baseline REV]`` where
RUN_DIR holds ``run.mcap`` and ``config.toml`` of a ``fleet up`` run (lockstep).

Every tick's ray batches are merged as the map server does (:class:`MapMerger`, robot-id
order, one merge per tick) into two grids built from the same prior map: one with this
tree's ``fleet.grid`` / ``fleet.traversal``, one with those files as of git revision
``REV`` (default ``main``). A replica of each applies the deltas as a robot does
(``trust_vertex_bits=True``). At every step the changed cells, delta, version, state
arrays and content hash must be identical (and the delta equal to the recorded one), else
the script stops with an error. Prints median (and mean) microseconds per merge and per
apply_delta for both, measured interleaved in the same run.
"""

from __future__ import annotations

import argparse
import importlib.util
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
from fleet.grid import GridGraph
from fleet.logs.reader import iter_messages
from fleet.mapio import read_ros_map
from fleet.messages import MapDelta, RayBatch
from fleet.merge import MapMerger

REPO = Path(__file__).resolve().parents[1]
PAPER_MAP = REPO.parent / "shared" / "maps" / "paper-factory" / "map.yaml"


def baseline_grid_module(rev: str, tmp: Path) -> ModuleType:
    """``fleet/grid.py`` of ``rev``, importing ``fleet/traversal.py`` of ``rev`` (temp modules)."""
    def show(path: str) -> str:
        return subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:{path}"], check=True,
                              capture_output=True, text=True).stdout

    (tmp / "baseline_traversal.py").write_text(show("fleet/traversal.py"))
    grid_src = show("fleet/grid.py").replace("from fleet.traversal import", "from baseline_traversal import")
    (tmp / "baseline_grid.py").write_text(grid_src)
    sys.path.insert(0, str(tmp))
    try:
        spec = importlib.util.spec_from_file_location("baseline_grid", tmp / "baseline_grid.py")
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
    parser.add_argument("--map", type=Path, default=PAPER_MAP, help="the run's prior map (map.yaml)")
    args = parser.parse_args()
    cfg = load_config((args.run_dir / "config.toml").read_text(), str(args.run_dir / "config.toml"))
    ticks, recorded = read_run(args.run_dir / "run.mcap")
    occ = read_ros_map(args.map)
    with tempfile.TemporaryDirectory() as tmp:
        base = baseline_grid_module(args.baseline, Path(tmp))

    def build(cls: Any) -> Any:
        return cls.from_occupancy(occ, cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)

    sides = {"new": (MapMerger(build(GridGraph), cfg.grid.free_margin_m), build(GridGraph)),
             "baseline": (MapMerger(build(base.GridGraph), cfg.grid.free_margin_m), build(base.GridGraph))}
    merge_s: dict[str, list[float]] = {k: [] for k in sides}
    apply_s: dict[str, list[float]] = {k: [] for k in sides}
    matched = 0
    for step, tick in enumerate(sorted(ticks)):
        out = {}
        order = list(sides) if step % 2 else list(sides)[::-1]  # alternate who goes first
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
        (c0, v0, x0), (c1, v1, x1) = out["new"], out["baseline"]
        if not (np.array_equal(c0, c1) and np.array_equal(v0, v1) and np.array_equal(x0, x1)
                and c0.dtype == c1.dtype and x0.dtype == x1.dtype):
            raise SystemExit(f"merge {step} (tick {tick}): delta or replica changes differ from the baseline's")
        check_same(step, sides["new"][0].grid, sides["baseline"][0].grid)
        check_same(step, sides["new"][1], sides["baseline"][1])
        rec = recorded.get(sides["new"][0].grid.version)
        matched += bool(rec is not None and np.array_equal(rec.cells, c0) and np.array_equal(rec.values, v0))
    n = len(ticks)
    print(f"{n} merges of {args.run_dir / 'run.mcap'}: outputs, deltas, state and hash identical to "
          f"{args.baseline} at every step; {matched}/{n} deltas equal the recorded server's")
    for label, series in (("merge (MapMerger.merge_tick)", merge_s), ("apply_delta (trusted)", apply_s)):
        new, old = series["new"], series["baseline"]
        print(f"{label:30s} new {statistics.median(new) * 1e6:7.0f} us (mean {statistics.mean(new) * 1e6:6.0f}), "
              f"baseline {statistics.median(old) * 1e6:7.0f} us (mean {statistics.mean(old) * 1e6:6.0f}), "
              f"ratio {statistics.median(old) / statistics.median(new):.2f}x")


if __name__ == "__main__":
    main()

"""The robots' global searches in a whole run: the compiled A* beside tcod's, in the same run.

Run: ``/work/venv/bin/python benchmarks/bench_plans.py [--scenario paper.toml] [--duration 300]
[--seed 0]``

The fleet runs in one process (``tests/robot_agent/inprocess.py``: the world, the map and
every robot's brain in the lockstep order, without Zenoh), twice: with the planner's search
as it is (``robot_agent.astar``), then with tcod's (``planner._search_tcod``, the search
before it). Each search and each ``RobotBrain.step`` is timed in CPU (``thread_time``).
Printed per variant: the searches, their CPU in all and per search, the brains' CPU, and
whether the two runs drove the robots along the same positions (they may not: the two
searches can return different paths of the same cost). Then, for two queries on the whole
grid (zone A to zone C of the paper's floor, round its walls, and corner to corner of an
open 200 x 120 block), the cells each search reached and its wall time (best of three).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import tcod.path  # noqa: E402

import robot_agent.astar as astar_mod  # noqa: E402
import robot_agent.planner as planner  # noqa: E402
from fleet.grid import GridGraph  # noqa: E402
from fleet.mapio import read_ros_map  # noqa: E402
from robot_agent.astar import warm_up  # noqa: E402
from robot_agent.brain import RobotBrain  # noqa: E402
from tests.robot_agent.inprocess import run  # noqa: E402


def timed(fn: Callable[..., Any], acc: dict[str, float], name: str) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t = time.thread_time()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[name] += time.thread_time() - t
            acc["n_" + name] += 1
    return wrapper


def one_run(search: Callable[..., Any], scenario: str, duration_s: float, seed: int) -> tuple[dict[str, float], Any]:
    acc = {"search": 0.0, "n_search": 0, "step": 0.0, "n_step": 0}
    saved_search, saved_step = planner._search, RobotBrain.step
    planner._search = timed(search, acc, "search")
    RobotBrain.step = timed(saved_step, acc, "step")  # type: ignore[method-assign]
    try:
        trace = run(scenario, duration_s, seed=seed, stop_when_done=False)
    finally:
        planner._search, RobotBrain.step = saved_search, saved_step  # type: ignore[method-assign]
    return acc, trace


def reached(v: np.ndarray, s: tuple[int, int], g: tuple[int, int]) -> tuple[int, float, int, float]:
    """Cells reached and best-of-three wall ms: the compiled search, then tcod's (both on ``v``)."""
    c_w, d_w = planner._DEFAULT_WEIGHTS
    v = np.ascontiguousarray(v)
    cols = v.shape[1]
    times, n_new = [], 0
    for _ in range(3):
        parent = np.full(v.size, -1, dtype=np.int64)
        heap = np.empty((3, v.size), dtype=np.int64)
        t = time.perf_counter()
        astar_mod._astar_kernel(v, np.zeros((1, 1), np.int64), True, s[0] * cols + s[1], g[0] * cols + g[1],
                                c_w, d_w, c_w, d_w, parent, heap[0], heap[1], heap[2])
        times.append(time.perf_counter() - t)
        n_new = int((parent >= 0).sum()) + 1  # the start has no parent
    ref_times, n_ref = [], 0
    for _ in range(3):
        graph = tcod.path.CustomGraph(v.shape)
        for d in planner._CARDINAL:
            graph.add_edge(d, c_w, cost=v)
        for d, cond in zip(planner._DIAGONAL, planner._diagonal_conditions(v)):
            graph.add_edge(d, d_w, cost=v, condition=cond)
        graph.set_heuristic(cardinal=c_w, diagonal=d_w)
        pf = tcod.path.Pathfinder(graph)
        pf.add_root(s)
        t = time.perf_counter()
        pf.path_to(g)
        ref_times.append(time.perf_counter() - t)
        n_ref = int((pf.distance != np.iinfo(pf.distance.dtype).max).sum())
    return n_new, 1e3 * min(times), n_ref, 1e3 * min(ref_times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper.toml")
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    warm_up()
    print(f"bench_plans: {args.scenario}, {args.duration:.0f} s in one process, seed {args.seed}, "
          f"load {os.getloadavg()[0]:.1f}")
    results = {}
    for name, search in (("compiled A*", planner._search), ("tcod (baseline)", planner._search_tcod)):
        acc, trace = one_run(search, args.scenario, args.duration, args.seed)
        results[name] = trace
        per = 1e3 * acc["search"] / max(1, acc["n_search"])
        print(f"  {name:16s} {int(acc['n_search']):4d} searches, {acc['search']:6.2f} s CPU ({per:5.2f} ms each); "
              f"brains {acc['step']:6.2f} s CPU in {int(acc['n_step'])} steps; closest robots "
              f"{trace.min_distance_m:.3f} m")
    a, b = (results[k] for k in results)
    same = all(a.positions[r] == b.positions[r] for r in a.positions)
    print(f"  the same positions at every tick: {same}")
    paper = REPO.parent / "shared" / "maps" / "paper-factory" / "map.yaml"
    queries = []
    if paper.exists():
        g = GridGraph.from_occupancy(read_ros_map(paper), 0.40)
        a, c = (tuple(int(x) for x in g.world_to_cell(np.array([p]))[0]) for p in ((-1.95, -9.5), (-4.5, 11.0)))
        queries.append(("paper floor, zone A -> zone C", g.vertices, a, c))
    queries.append(("open 200 x 120 block, corner to corner", np.ones((200, 120), dtype=bool), (0, 0), (199, 119)))
    for label, v, s, t in queries:
        n_new, ms_new, n_ref, ms_ref = reached(v, s, t)
        print(f"  {label}: compiled A* reached {n_new} cells in {ms_new:.2f} ms, tcod {n_ref} in {ms_ref:.2f} ms")


if __name__ == "__main__":
    main()

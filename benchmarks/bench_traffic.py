"""Traffic benchmark: today's reactive rule beside space-time planning, against a lower bound and CBS.

Run: ``PYTHONPATH=$PWD /work/venv/bin/python benchmarks/bench_traffic.py [--seeds 0] [--sizes 4,8,12]
[--scenarios traffic_corridor,...] [--cbs-nodes 3000] [--cbs-seconds 30] [--set KEY=VALUE ...]``

Inputs: the traffic scenarios (``fleet/data/scenarios/traffic_*.toml``, among them issue
15's four-way crossing of single lanes with a ring road, ``traffic_single_lane``), issue 15's
8 m single-lane corridor between two rooms (generated) and generated warehouse layouts of parallel single-lane aisles with 4, 8 and 12 robots and random tasks
(seeded; ``benchmarks/traffic_reference.py``). Each instance runs twice in the in-process
lockstep harness (``tests/robot_agent/inprocess.py``: the robots' own RobotBrain, the pymunk
world, the scheduler; no Zenoh), once with ``traffic.planner = "reactive"`` and once with
``"spacetime"``, for at most 4x the makespan bound plus 30 s of simulated time.

Per instance and planner it prints the makespan (the last robot's arrival, s), the sum of
travel times (s), the deadlock-rule firings (robots declaring ``blocked_by``), robot-caused
collisions, and the ratio of the makespan to the lower bound (each robot alone on the
inflated prior map at v_max, computed in the helper module with scipy, not with the robots'
code). Where CBS finds the optimum within its budget (the same graph in ticks, the space-time
planner's hold model and separation), its makespan is shown and the ratio to it; "-" where
it gave up. An unfinished run shows the number of robots that had not arrived.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from benchmarks.traffic_reference import (  # noqa: E402
    cbs, inflated_vertices, long_corridor, lower_bounds_s, prioritized, small_warehouse, warehouse)
from fleet.config import load_config  # noqa: E402
from fleet.mapio import read_ros_map  # noqa: E402
from fleet.scenario import Scenario, load_scenario  # noqa: E402
from robot_agent.design import design_controller  # noqa: E402
from robot_agent.spacetime import SpaceTimeParams, step_ticks  # noqa: E402
from tests.robot_agent.inprocess import SCENARIOS, run  # noqa: E402

TRAFFIC = ("traffic_corridor", "traffic_doorway", "traffic_crossing", "traffic_parked", "traffic_single_lane")


def _bounds(sc: Scenario, cfg) -> tuple[dict[int, float], object]:
    occ = read_ros_map(sc.map_yaml)
    starts = {r.id: (r.pose[0], r.pose[1]) for r in sc.robots}
    goals = {t.robot: sc.zones[t.zones[-1]] for t in sc.tasks}
    return lower_bounds_s(occ, starts, goals, cfg.grid.inflation_radius_m, cfg.robot.v_max_mps), occ


def _cbs(sc: Scenario, occ, cfg, sep_m: float, nodes: int, seconds: float):
    v = inflated_vertices(np.asarray(occ.data), occ.resolution_m, cfg.grid.inflation_radius_m)

    def cell(xy):
        rc = (int(math.floor((xy[1] - occ.origin_xy_m[1]) / occ.resolution_m)),
              int(math.floor((xy[0] - occ.origin_xy_m[0]) / occ.resolution_m)))
        if v[rc]:
            return rc
        rr, cc = np.nonzero(v)
        i = int(np.argmin((rr - rc[0]) ** 2 + (cc - rc[1]) ** 2))
        return int(rr[i]), int(cc[i])

    ids = [r.id for r in sc.robots]
    goals = {t.robot: sc.zones[t.zones[-1]] for t in sc.tasks}
    card, diag = step_ticks(occ.resolution_m, cfg.robot.v_max_mps, cfg.controller.sample_time_s)
    return cbs(v, [cell(r.pose[:2]) for r in sc.robots], [cell(goals[i]) for i in ids], SpaceTimeParams(card, diag),
               sep_m / occ.resolution_m, max_nodes=nodes, max_seconds=seconds)


def _run(sc: Scenario, planner: str, limit_s: float, seed: int, sets: tuple[str, ...] = ()) -> dict:
    cfg = load_config(f'[traffic]\nplanner = "{planner}"\n', overrides=sets)
    t0 = time.monotonic()
    tr = run(sc, limit_s, cfg=cfg, seed=seed)
    dt = cfg.controller.sample_time_s
    ids = [r.id for r in sc.robots]
    done = {r: bool(tr.arrived[r]) and r in tr.arrival_tick for r in ids}
    arrivals = [tr.arrival_tick[r] * dt for r in ids if done[r]]
    robot_caused = [c for c in tr.collisions if c.kind != "walker_into_stopped_robot"]
    return {
        "unfinished": sum(not d for d in done.values()),
        "makespan": max(arrivals) if arrivals and all(done.values()) else math.inf,
        "sum": sum(arrivals) if all(done.values()) else math.inf,
        "deadlocks": sum(b.deadlock_firings for b in tr.brains.values()),
        "collisions": len(robot_caused),
        "min_d": tr.min_distance_m,
        "wall": time.monotonic() - t0,
        "st_fail": sum(b.spacetime.failures for b in tr.brains.values() if b.spacetime is not None),
        "st_plans": sum(b.spacetime.plans for b in tr.brains.values() if b.spacetime is not None),
    }


def small(seeds: list[int], sizes: list[int], nodes: int, seconds: float) -> None:
    """Plans only, on warehouses small enough for CBS (cells one robot wide, separation 1.5
    cells): the product's prioritized planning in the rule's order beside the CBS optimum."""
    params = SpaceTimeParams(2, 3)
    print("\n# small warehouses, plans only (robot_agent.spacetime in id order beside makespan-optimal CBS)")
    head = "| robots | seed | CBS makespan (ticks) | CBS nodes | prioritized makespan (ticks) | x CBS |"
    print(head)
    print("|" + "|".join("---" for _ in range(head.count("|") - 1)) + "|")
    ratios = []
    gave_up = 0
    for n in sizes:
        for seed in seeds:
            v, starts, goals = small_warehouse(n, seed)
            res = cbs(v, starts, goals, params, 1.5, max_nodes=nodes, max_seconds=seconds)
            pr = prioritized(v, starts, goals, params, 1.5)
            ratio = pr / res.makespan_ticks if res.ok and pr is not None else None
            if ratio is not None:
                ratios.append(ratio)
            gave_up += not res.ok
            print(f"| {n} | {seed} | {res.makespan_ticks if res.ok else '- (' + res.reason + ')'} | {res.nodes} | "
                  f"{pr if pr is not None else 'no plan'} | {f'{ratio:.2f}' if ratio is not None else '-'} |", flush=True)
    if ratios:
        print(f"# CBS optimum found on {len(ratios)} instances (gave up on {gave_up}); prioritized / optimum: "
              f"max {max(ratios):.2f}, mean {sum(ratios) / len(ratios):.3f}, "
              f"{sum(r > 1.25 for r in ratios)} above 1.25")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--sizes", default="4,8,12")
    ap.add_argument("--scenarios", default=",".join(TRAFFIC))
    ap.add_argument("--planners", default="reactive,spacetime")
    ap.add_argument("--no-issue-layouts", dest="issue_layouts", action="store_false",
                    help="leave out issue 15's 8 m corridor")
    ap.add_argument("--cbs-nodes", type=int, default=3000)
    ap.add_argument("--cbs-seconds", type=float, default=30.0)
    ap.add_argument("--cbs-max-robots", type=int, default=4)
    ap.add_argument("--small-seeds", default="",
                    help="seeds of the small plan-only warehouses beside CBS (e.g. 0-9 as 0,1,...); none: skipped")
    ap.add_argument("--small-sizes", default="2,3,4")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="a configuration value for every run, as fleet's --set (e.g. grid.inflation_radius_m=0.40)")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    if args.small_seeds:
        small([int(s) for s in args.small_seeds.split(",")], [int(s) for s in args.small_sizes.split(",")],
              args.cbs_nodes, args.cbs_seconds)
        if not args.scenarios and not args.sizes:
            return 0
    cfg = load_config(None, overrides=args.sets)
    d = design_controller(cfg)
    sep = 2 * (d.safety.tube_m + d.b + cfg.robot.footprint_radius_m) + 2 * cfg.grid.resolution_m
    tmp = Path(tempfile.mkdtemp(prefix="bench_traffic_"))
    instances: list[tuple[str, Scenario, int]] = []
    for name in [s for s in args.scenarios.split(",") if s]:
        for seed in seeds:
            instances.append((name, load_scenario(SCENARIOS / f"{name}.toml"), seed))
    if args.issue_layouts:
        for make in (long_corridor,):
            for seed in seeds:
                instances.append((make.__name__, make(tmp), seed))
    for n in [int(s) for s in args.sizes.split(",") if s]:
        for seed in seeds:
            instances.append((f"warehouse_{n}", warehouse(n, seed, tmp), seed))
    planners = [p for p in args.planners.split(",") if p]
    print(f"# bench_traffic: separation {sep:.3f} m, v_max {cfg.robot.v_max_mps} m/s, seeds {seeds}")
    head = ("| instance | seed | robots | bound makespan / sum (s) | CBS makespan (s) | planner | makespan (s) | "
            "x bound | x CBS | sum (s) | deadlock firings | collisions | unfinished | ST plans / failed | wall (s) |")
    print(head)
    print("|" + "|".join("---" for _ in range(head.count("|") - 1)) + "|")
    for name, sc, seed in instances:
        bounds, occ = _bounds(sc, cfg)
        mk_b, sum_b = max(bounds.values()), sum(bounds.values())
        cbs_txt, cbs_mk = "-", None
        if len(sc.robots) <= args.cbs_max_robots and args.cbs_nodes > 0:
            res = _cbs(sc, occ, cfg, sep, args.cbs_nodes, args.cbs_seconds)
            if res.ok:
                cbs_mk = res.makespan_ticks * cfg.controller.sample_time_s
                cbs_txt = f"{cbs_mk:.1f}"
            else:
                cbs_txt = f"- ({res.reason})"
        limit = 4 * mk_b + 30.0
        for planner in planners:
            r = _run(sc, planner, limit, seed, tuple(args.sets))
            mk = r["makespan"]
            print(f"| {name} | {seed} | {len(sc.robots)} | {mk_b:.1f} / {sum_b:.1f} | {cbs_txt} | {planner} | "
                  f"{mk:.1f} | {mk / mk_b:.2f} | {f'{mk / cbs_mk:.2f}' if cbs_mk else '-'} | {r['sum']:.1f} | "
                  f"{r['deadlocks']} | {r['collisions']} | {r['unfinished']} | {r['st_plans']} / {r['st_fail']} | "
                  f"{r['wall']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

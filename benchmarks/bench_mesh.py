"""One fleet split across Zenoh routers in network namespaces, beside the same fleet on one router.

Run (root, ``ip netns``): ``/work/venv/bin/python benchmarks/bench_mesh.py [--robots 3,10,20]
[--duration 20] [--routers 2] [--scenario default|warehouse] [--placement round-robin|bands]
[--hearing tiles|every|both]``

A star of ``--routers`` namespaces is made (:mod:`fleet.launch.netns`): namespace 0 holds
router A, the world, the map server, the scheduler and the recorder; each other namespace
holds one router, linked to A over its own veth. For each fleet size N, two lockstep runs of
the default scenario grown to N robots (:mod:`fleet.launch.mesh`), one after the other:

* **one router** (the baseline): every process behind router A in namespace 0;
* **mesh**: the robots round robin over the routers (robot j behind router ``j % K``).

Printed per run, with the load average before it: the world's wall time and real-time
factor; the map server's ray batches (``robot/*/rays`` in the log) and merges (``map/delta``)
per wall second, its CPU (``/proc``, user + system, over the world's run) per batch, per
merge, per robot and per simulated second; and, for the mesh, what crossed each router
link: messages/s and payload bytes/s per key class, from the recorded log (every message,
its size, its publisher's router, known from its key) and the routers' own subscription
tables (admin space: which router has subscribers for which key expression; Zenoh
forwards a publication over a link once if anything behind it subscribes), beside the
link's own byte and packet counters (payload plus Zenoh, TCP and IP framing, liveliness,
queries and keep-alives). Nothing here is a timed test.

``--scenario warehouse`` runs ``bench_tiles.py``'s 64 x 64 m floor with N robots spread on
its lattice instead of the factory floor; ``--placement bands`` puts the robots behind the
routers by where they start (west to east) rather than round robin; ``--hearing both`` runs
each mesh twice, hearing every robot (``traffic.hear_every_robot = true``) and on tiles,
to show what the tiled statuses keep behind their own router. A robot subscribes to every
tile until its second tick, so the subscription tables read before the world starts show
every tile: the per-key crossings of a tiled run are an upper bound, and the link's own
counters are the figure to compare.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fleet.launch.mesh import RouterSpec, mesh_command  # noqa: E402
from fleet.launch.netns import skip_reason, star  # noqa: E402

#: Tile side (cells) of the sharding design in docs/scaling.md (8 m at 0.05 m).
TILE_CELLS = 160
#: The process that publishes under each top-level key (under the namespace).
PUBLISHERS = {"world": "world", "map": "map_server", "scheduler": "scheduler"}


def key_class(key: str) -> str:
    """``ns/robot/3/rays`` -> ``robot/N/rays``, ``ns/stats/robot3`` -> ``stats/robotN``."""
    return "/".join("N" if p.lstrip("-").isdigit() else re.sub(r"^robot\d+$", "robotN", p) for p in key.split("/")[1:])


def publisher_router(key: str, placement: dict[str, int]) -> int:
    """Which router the publisher of ``key`` sits behind (the services: router 0)."""
    parts = key.split("/")[1:]
    if parts[0] == "robot":
        return placement[parts[1]]
    if parts[0] == "stats" and parts[1].startswith("robot"):
        return placement.get(parts[1][len("robot"):].strip("/_"), 0)
    return 0


def subscriber_routers(result: dict[str, Any]) -> list[tuple[int, list[str]]]:
    """(router index, key expressions it has local subscribers for), from the admin space."""
    import zenoh

    index = {}
    for zid, table in result["routing"].items():
        for i, ep in enumerate(result["endpoints"]):
            if ep in table["locators"]:
                index[zid] = i
    return [(index[zid], [ke for ke, v in t["subscribers"].items() if v["clients"] > 0])
            for zid, t in result["routing"].items() if zid in index and zenoh is not None]


def crossings(result: dict[str, Any], mcap: Path, tiled_reach: int | None = None) -> dict[str, dict[str, list[float]]]:
    """Per link (router i > 0) and key class: [messages up, bytes up, messages down, bytes down].

    ``tiled_reach``: the run's robots heard statuses on tiles (that many each way of their
    own). Their subscriptions move with them, so the tables read at the start (every tile,
    until a robot's second tick) do not say where a status goes: a status on tile T goes to
    router 0 (the recorder and the map server hear every tile) and to the router of every
    other robot whose latest status was within ``tiled_reach`` tiles of T (its block, but
    for the hysteresis: an estimate)."""
    import zenoh

    from fleet.logs.reader import iter_messages
    from fleet.messages import status_key_parts

    subs = [(i, [zenoh.KeyExpr(ke) for ke in kes]) for i, kes in subscriber_routers(result)]
    placement = result["placement"]
    cache: dict[str, tuple[int, set[int]]] = {}
    tile_now: dict[int, tuple[int, int]] = {}
    out: dict[str, dict[str, list[float]]] = collections.defaultdict(lambda: collections.defaultdict(lambda: [0.0] * 4))
    for m in iter_messages(str(mcap)):
        if m.key not in cache:
            k = zenoh.KeyExpr(m.key)
            cache[m.key] = (publisher_router(m.key, placement), {i for i, kes in subs if any(k.intersects(e) for e in kes)})
        src, dst = cache[m.key]
        parts = status_key_parts(m.key.split("/", 1)[1]) if tiled_reach is not None else None
        if parts is not None:
            rid, (tx, ty) = parts
            tile_now[rid] = (tx, ty)
            dst = {0} | {placement[str(q)] for q, (qx, qy) in tile_now.items()
                         if q != rid and max(abs(qx - tx), abs(qy - ty)) <= tiled_reach}
        cls, size = key_class(m.key), len(m.payload)
        for i in range(1, result["routers"]):
            row = out[f"router{i}"][cls]
            if src == i and dst - {i}:
                row[0] += 1
                row[1] += size
            if i in dst and src != i:
                row[2] += 1
                row[3] += size
    return out


def map_server_load(result: dict[str, Any], mcap: Path) -> dict[str, float]:
    from fleet.logs.reader import iter_messages

    batches = merges = 0
    for m in iter_messages(str(mcap), topics=["*/robot/*/rays", "*/map/delta"]):
        if m.key.endswith("/rays"):
            batches += 1
        else:
            merges += 1
    wall, cpu, n = result["world_wall_s"], result["cpu_s"].get("map_server", 0.0), result["robots"]
    sim = result["summary"]["sim_time_s"]
    return {"batches": batches, "merges": merges, "batches_per_s": batches / wall, "merges_per_s": merges / wall,
            "cpu_s": cpu, "cpu_per_batch_ms": 1e3 * cpu / max(batches, 1), "cpu_per_merge_ms": 1e3 * cpu / max(merges, 1),
            "cpu_per_sim_s_ms": 1e3 * cpu / max(sim, 1e-9), "cpu_per_robot_sim_s_ms": 1e3 * cpu / max(sim, 1e-9) / n,
            "core_share": cpu / wall}


def merge_replay(mcap: Path) -> dict[str, float]:
    """The map server's merge alone, replayed in this process on the run's own ray batches:
    thread CPU per merge (one lockstep tick, every robot's batch, robot-id order) and per
    batch. Excludes what the process figure includes: decoding, Zenoh, publishing, idling."""
    from fleet.launch.options import common, load_scenario_checked
    from fleet.logs.reader import iter_messages
    from fleet.messages import RayBatch
    from map_server.node import MapMerger

    c = common([], [], "fleet", None, [], None, "warning")
    _, _, grid = load_scenario_checked("default", None, None, c.cfg)
    merger = MapMerger(grid, c.cfg.grid.free_margin_m)
    by_tick: dict[int, list[RayBatch]] = collections.defaultdict(list)
    for m in iter_messages(str(mcap), topics=["*/robot/*/rays"]):
        b = RayBatch.decode(m.payload)
        by_tick[b.tick].append(b)
    # Design support (docs/scaling.md): how many 8 m tiles (160 cells) each batch would be
    # sent to, by the bounding box of its origin and ray ends grown by the halo (R_F + 1 cell).
    tile_m, halo_m = TILE_CELLS * grid.resolution_m, c.cfg.grid.inflation_radius_m + grid.resolution_m
    ox, oy = grid.origin_xy_m
    tiles: list[int] = []
    copies, rays = 0.0, 0
    for bs in by_tick.values():
        for b in bs:
            pts = np.vstack([np.asarray(b.ends, float).reshape(-1, 2), np.asarray(b.origin, float).reshape(1, 2)])
            lo = np.floor((pts.min(axis=0) - halo_m - (ox, oy)) / tile_m)
            hi = np.floor((pts.max(axis=0) + halo_m - (ox, oy)) / tile_m)
            tiles.append(int(np.prod(hi - lo + 1)))
            # Per ray: the tiles its own segment (grown by the halo) reaches.
            ends = np.asarray(b.ends, float).reshape(-1, 2)
            o = np.asarray(b.origin, float).reshape(1, 2)
            rlo = np.floor((np.minimum(ends, o) - halo_m - (ox, oy)) / tile_m)
            rhi = np.floor((np.maximum(ends, o) + halo_m - (ox, oy)) / tile_m)
            copies += float(np.prod(rhi - rlo + 1, axis=1).sum())
            rays += len(ends)
    times, cells = [], 0
    for tick in sorted(by_tick):
        for b in by_tick[tick]:
            merger.add(b)
        t0 = time.thread_time()
        changed, _, _ = merger.merge_tick(tick)
        times.append(time.thread_time() - t0)
        cells += len(changed)
    batches = sum(len(v) for v in by_tick.values())
    times.sort()
    return {"merges": len(times), "batches": batches, "cpu_s": sum(times),
            "per_merge_ms": 1e3 * sum(times) / max(len(times), 1), "median_merge_ms": 1e3 * times[len(times) // 2],
            "per_batch_ms": 1e3 * sum(times) / max(batches, 1), "delta_cells_per_merge": cells / max(len(times), 1),
            "tiles_per_batch": sum(tiles) / max(len(tiles), 1), "tiles_max": max(tiles, default=0),
            "ray_copies_per_ray": copies / max(rays, 1)}


def run_one(routers: list[RouterSpec], n: int, duration_s: float, out: Path, cache: Path,
            scenario: list[str] | None = None, extra: list[str] | None = None) -> dict[str, Any]:
    scen = scenario if scenario is not None else ["--scenario", "default", "--robots", str(n)]
    cmd = mesh_command(routers, [*scen, "--duration", str(duration_s), "--out", str(out), "--design-cache", str(cache),
                                 *(extra or [])])
    load = os.getloadavg()[0]
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=dict(os.environ, PYTHONPATH=str(REPO)),
                       start_new_session=True)
    if r.returncode != 0:
        raise SystemExit(f"run failed ({r.returncode}): {r.stderr[-2000:]}")
    result = json.loads((out / "mesh.json").read_text())
    result["endpoints"] = [rt.endpoint for rt in routers]
    result["load_before"] = load
    result["total_wall_s"] = time.monotonic() - t0
    return result


def _fmt_rate(x: float) -> str:
    return f"{x / 1e3:.1f} k" if x >= 1e3 else f"{x:.0f}"


def report(label: str, result: dict[str, Any], mcap: Path, tiled_reach: int | None = None) -> dict[str, Any]:
    s = result["summary"]
    ms = map_server_load(result, mcap)
    wall = result["world_wall_s"]
    print(f"\n## {label}: {result['robots']} robots, {result['routers']} router(s), load before {result['load_before']:.1f}, "
          f"world {wall:.1f} s wall for {s['sim_time_s']:.1f} s sim (x{s['sim_time_s'] / wall:.1f}), "
          f"collisions {sum(s['collisions'].values())}, published {s['messages_published']} logged {s['messages_logged']}")
    print(f"map server: {ms['batches']} batches ({ms['batches_per_s']:.0f}/s wall), {ms['merges']} merges "
          f"({ms['merges_per_s']:.0f}/s), CPU {ms['cpu_s']:.2f} s = {ms['cpu_per_batch_ms']:.2f} ms/batch, "
          f"{ms['cpu_per_merge_ms']:.2f} ms/merge, {ms['cpu_per_sim_s_ms']:.0f} ms per sim s "
          f"({ms['cpu_per_robot_sim_s_ms']:.1f} per robot), {100 * ms['core_share']:.0f} % of a core while it ran")
    mr = merge_replay(mcap)
    print(f"merge alone (replayed here on this run's {mr['batches']} batches): {mr['per_merge_ms']:.2f} ms/merge "
          f"(median {mr['median_merge_ms']:.2f}), {mr['per_batch_ms']:.3f} ms/batch, "
          f"{mr['delta_cells_per_merge']:.0f} delta cells/merge; {TILE_CELLS}-cell tiles per batch "
          f"{mr['tiles_per_batch']:.2f} (max {mr['tiles_max']}), copies per ray split by tile "
          f"{mr['ray_copies_per_ray']:.2f}")
    cpu = result["cpu_s"]
    robots = [v for k, v in cpu.items() if k.startswith("robot")]
    print("CPU s: " + ", ".join(f"{k} {v:.2f}" for k, v in cpu.items() if not k.startswith("robot"))
          + f", robots {sum(robots):.2f} ({sum(robots) / max(len(robots), 1):.2f} each)")
    out: dict[str, Any] = {"map_server": ms, "merge_replay": mr}
    if result["routers"] > 1:
        cross = crossings(result, mcap, tiled_reach)
        for link, rows in sorted(cross.items()):
            c = result["links"][link]
            print(f"{link} <-> router0 link counters: up (to A) {_fmt_rate(c['rx_bytes'] / wall)}B/s "
                  f"{c['rx_packets'] / wall:.0f} pkt/s, down {_fmt_rate(c['tx_bytes'] / wall)}B/s "
                  f"{c['tx_packets'] / wall:.0f} pkt/s; per simulated s: up {_fmt_rate(c['rx_bytes'] / s['sim_time_s'])}B, "
                  f"down {_fmt_rate(c['tx_bytes'] / s['sim_time_s'])}B")
            print("| key class | up msg/s | up B/s | down msg/s | down B/s |")
            print("|---|---:|---:|---:|---:|")
            tot = [0.0] * 4
            for cls, row in sorted(rows.items(), key=lambda kv: -(kv[1][1] + kv[1][3])):
                if row[0] or row[2]:
                    print(f"| {cls} | {row[0] / wall:.0f} | {_fmt_rate(row[1] / wall)} | {row[2] / wall:.0f} | "
                          f"{_fmt_rate(row[3] / wall)} |")
                tot = [a + b for a, b in zip(tot, row)]
            print(f"| all payload | {tot[0] / wall:.0f} | {_fmt_rate(tot[1] / wall)} | {tot[2] / wall:.0f} | "
                  f"{_fmt_rate(tot[3] / wall)} |")
            print(f"payload per simulated s: up {_fmt_rate(tot[1] / s['sim_time_s'])}B, down "
                  f"{_fmt_rate(tot[3] / s['sim_time_s'])}B; link bytes / payload bytes: up "
                  f"{c['rx_bytes'] / max(tot[1], 1):.2f}, down {c['tx_bytes'] / max(tot[3], 1):.2f}")
        out["crossings"] = {k: dict(v) for k, v in cross.items()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", default="3,10,20", help="fleet sizes, comma separated")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated s per run")
    ap.add_argument("--routers", type=int, default=2, help="routers of the mesh (2 or 3)")
    ap.add_argument("--no-baseline", action="store_true", help="only the mesh runs")
    ap.add_argument("--scenario", default="default", choices=("default", "warehouse"))
    ap.add_argument("--placement", default="round-robin", choices=("round-robin", "bands"))
    ap.add_argument("--hearing", default="tiles", choices=("tiles", "every", "both"),
                    help="the mesh runs on tiled statuses, hearing every robot, or both")
    ap.add_argument("--json", type=Path, help="also write every figure here")
    args = ap.parse_args()
    reason = skip_reason()
    if reason:
        raise SystemExit(f"bench_mesh: {reason}")
    print(f"# bench_mesh: {os.cpu_count()} cores, load {' '.join(f'{x:.1f}' for x in os.getloadavg())}, "
          f"{args.duration:.0f} s simulated per run, lockstep, {args.scenario} scenario with N robots, "
          f"placement {args.placement}, hearing {args.hearing}")
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp_s, star(args.routers) as net:
        tmp = Path(tmp_s)
        cache = tmp / "design_cache"
        mesh = [RouterSpec(net.names[0], net.addrs[0])] + [RouterSpec(net.names[i], net.addrs[i], net.links[i])
                                                           for i in range(1, args.routers)]
        hearings = {"tiles": [False], "every": [True], "both": [True, False]}[args.hearing]
        from fleet.config import load_config

        reach = load_config(None).hearing_reach
        for n in (int(x) for x in args.robots.split(",")):
            scen = None
            if args.scenario == "warehouse":
                from bench_tiles import scenario as warehouse_scenario

                scen = ["--scenario", str(warehouse_scenario(tmp, n))]
            runs = ([] if args.no_baseline else [("one router", mesh[:1], False)])
            runs += [(f"mesh of {args.routers}" + (", every robot" if hear else ", tiles" if len(hearings) > 1 else ""),
                      mesh, hear) for hear in hearings]
            for i, (label, routers, hear) in enumerate(runs):
                out = tmp / f"{n}_{len(routers)}_{i}"
                extra = ["--placement", args.placement] + (["--set", "traffic.hear_every_robot=true"] if hear else [])
                result = run_one(routers, n, args.duration, out, cache, scen, extra)
                figures[f"{n}/{label}"] = {"load_before": result["load_before"], "world_wall_s": result["world_wall_s"],
                                           "summary": {k: result["summary"][k] for k in
                                                       ("sim_time_s", "collisions", "messages_published",
                                                        "messages_logged")},
                                           "cpu_s": result["cpu_s"], "links": result["links"],
                                           **report(label, result, out / "run.mcap", None if hear else reach)}
    print(f"\n# done, load {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1) + "\n")


if __name__ == "__main__":
    main()

"""Per-robot cost with tiled statuses (issue 17 item 1): CPU and status deliveries per robot
at 3, 10, 20 and 30 robots spread over a 64 x 64 m warehouse, robots hearing only the tiles
round them beside the same tree hearing every robot (``traffic.hear_every_robot = true``,
which is main's behaviour: every robot subscribed to ``robot/*/status``), in the same run.

Run: ``/work/venv/bin/python benchmarks/bench_tiles.py [--robots 3,10,20,30] [--duration 20]
[--realtime] [--seed 0] [--rest 0] [--json out.json]``

The floor (written to a temporary folder, not committed): 64 x 64 m at 5 cm (1280 x 1280
cells), outer walls, four rows of racks 1 m deep across the floor with a 2 m gap every
10 m. The robots start on a 10 m lattice (6 columns x 5 rows, filled row by row) and each
shuttles between two zones 3 m either side of its start, so the fleet stays spread over
the floor as it grows (the robots of one row meet their neighbours at the zones).

Each run is ``fleet up`` (lockstep unless ``--realtime``; ``--seed``, 0 by default) of this
tree. While it runs, the CPU (user + system) of each descendant process is read from
``/proc`` every 0.2 s; a robot's figure is
its CPU from the tick the world starts (its ``starting:`` log line) to the end, so start-up
(design, map snapshot) is left out. Printed per fleet size and mode: the robots' mean CPU
in ms per simulated second (and min / max), the statuses delivered to a robot per tick
(each robot's own count, logged at its end: samples its subscriptions delivered, before
decoding), the path messages a robot receives per tick (paths stay one key per robot:
docs/traffic.md), wall time and the load average before the run.

``--realtime`` runs ``fleet up --realtime`` instead (the same floor, robots and pairs of
runs) and adds the late ticks: the summary's ``late_commands`` (robot-ticks the world
stepped without the robot's command of that tick), the figure that says whether the fleet
held real time (below 1 %), the clock pace (the recorder's wall s per simulated s from the
first clock after the start barrier to the last, as ``summary.json``'s ``clock_pace``:
above 1 the world itself fell behind), and the CPU of the map server, world, router and
recorder. In realtime a simulated second is a wall second, so the CPU figures are per wall
second too.
"""

from __future__ import annotations

import argparse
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
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_run_cpu import TICK  # noqa: E402
from fleet.mapio import FREE, OCCUPIED, OccupancyMap, write_ros_map  # noqa: E402
from fleet.messages import ANY, Path as PathMsg, key_of  # noqa: E402

SIZE_M, RES_M = 64.0, 0.05
LATTICE = [(x, y) for y in (-20.0, -10.0, 0.0, 10.0, 20.0) for x in (-25.0, -15.0, -5.0, 5.0, 15.0, 25.0)]
HEARD = re.compile(r"heard (\d+) statuses of other robots in (\d+) ticks")


def warehouse() -> OccupancyMap:
    n = int(round(SIZE_M / RES_M))
    data = np.full((n, n), FREE, dtype=np.int8)
    lo = -SIZE_M / 2

    def fill(x0: float, y0: float, x1: float, y1: float) -> None:
        c0, c1 = int(round((x0 - lo) / RES_M)), int(round((x1 - lo) / RES_M))
        r0, r1 = int(round((y0 - lo) / RES_M)), int(round((y1 - lo) / RES_M))
        data[max(r0, 0):max(r1, 0), max(c0, 0):max(c1, 0)] = OCCUPIED

    wall = 0.25
    fill(lo, lo, -lo, lo + wall)
    fill(lo, -lo - wall, -lo, -lo)
    fill(lo, lo, lo + wall, -lo)
    fill(-lo - wall, lo, -lo, -lo)
    for yc in (-15.0, -5.0, 5.0, 15.0):
        for xa in (-30.0, -20.0, -10.0, 0.0, 10.0, 20.0):
            fill(xa + 1.0, yc - 0.5, xa + 9.0, yc + 0.5)  # racks with a 2 m gap every 10 m
    return OccupancyMap(data=data, resolution_m=RES_M, origin_xy_m=(lo, lo))


def scenario(folder: Path, n: int) -> Path:
    write_ros_map(warehouse(), folder / "warehouse.yaml")
    lines = ['name = "warehouse"', "", "[map]", 'yaml = "warehouse.yaml"', ""]
    zones, tasks = [], []
    for rid, (x, y) in enumerate(LATTICE[:n], start=1):
        lines += ["[[robots]]", f"id = {rid}", f"pose = [{x}, {y}, 0.0]", ""]
        zones += [f"R{rid}a = [{x - 3.0}, {y}]", f"R{rid}b = [{x + 3.0}, {y}]"]
        tasks += ["[[tasks]]", f"robot = {rid}", "zones = [" + ", ".join(f'"R{rid}{z}"' for z in "ba" * 10) + "]", ""]
    path = folder / f"warehouse_{n}.toml"
    path.write_text("\n".join(lines + ["[zones]", *zones, ""] + tasks))
    return path


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid``, None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(stat[11]) + int(stat[12])) / TICK


def watch(proc: subprocess.Popen[bytes], out: Path) -> dict[str, float]:
    """CPU s per process of the run (by the names in OUT/fleet.json, which ``fleet up``
    writes with their pids) from the world's start to each one's end."""
    world_log, roster = out / "logs" / "world.log", out / "fleet.json"
    pids: dict[str, int] = {}
    start: dict[str, float] = {}
    last: dict[str, float] = {}
    while proc.poll() is None:
        if roster.is_file():
            try:
                pids = {k: int(v) for k, v in json.loads(roster.read_text())["processes"].items()}
            except (ValueError, KeyError):
                pass
        for name, pid in pids.items():
            cpu = _cpu_s(pid)
            if cpu is not None:
                last[name] = cpu
        if not start and world_log.is_file() and "starting:" in world_log.read_text(errors="replace"):
            start = dict(last)
        time.sleep(0.2)
    return {name: cpu - start.get(name, 0.0) for name, cpu in last.items()}


def run(tree: Path, scen: Path, out: Path, duration_s: float, hear_all: bool,
        realtime: bool = False, seed: int = 0) -> dict[str, Any]:
    load = os.getloadavg()[0]
    env = dict(os.environ, PYTHONPATH=str(tree))
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "up", "--scenario", str(scen), "--duration",
                             str(duration_s), "--seed", str(seed), "--out", str(out), "--no-progress", "--set",
                             f"traffic.hear_every_robot={str(hear_all).lower()}", *(["--realtime"] if realtime else [])],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=tempfile.gettempdir())
    cpu = watch(proc, out)
    wall = time.monotonic() - t0
    heard, ticks = {}, {}
    for log in sorted((out / "logs").glob("robot*.log")):
        m = HEARD.search(log.read_text(errors="replace"))
        if m:
            heard[log.stem], ticks[log.stem] = int(m.group(1)), int(m.group(2))
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else {}
    # With the revision's own reader: the path messages, and the clock pace from the first clock
    # after the start barrier to the last (also for revisions whose summary has no clock_pace).
    code = ("import json, sys\nfrom fleet.logs.reader import iter_messages\nfrom fleet.messages import Clock\n"
            "paths = sum(1 for m in iter_messages(sys.argv[1], topics=[sys.argv[2]]))\n"
            "first = last = None\n"
            "for m in iter_messages(sys.argv[1], topics=[sys.argv[3]]):\n"
            "    c = Clock.decode(m.payload)\n"
            "    if c.tick >= 10:  # after the default start barrier's 10 ticks, as summary.json's clock_pace\n"
            "        last = (m.log_time_ns, c.tick, c.dt_s)\n"
            "        first = first or last\n"
            "pace = None\n"
            "if first and last[1] > first[1]:\n"
            "    pace = (last[0] - first[0]) * 1e-9 / ((last[1] - first[1]) * last[2])\n"
            "print(json.dumps([paths, pace]))\n")
    paths, pace = json.loads(subprocess.run(
        [sys.executable, "-c", code, str(out / "run.mcap"), f"*/{key_of(PathMsg, id=ANY)}", "*/world/clock"],
        capture_output=True, text=True, check=True, env=env).stdout)
    robots = {k: v for k, v in cpu.items() if re.fullmatch(r"robot\d+", k)}
    return {"load": load, "wall_s": wall, "robot_cpu_s": robots, "cpu_s": cpu, "heard": heard, "ticks": ticks,
            "paths": paths, "collisions": summary.get("collisions"), "sim_s": summary.get("sim_time_s", duration_s),
            "late": summary.get("late_commands") or {}, "clock_pace": pace}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", default="3,10,20,30")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated s per run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rest", type=float, default=0.0, help="wall s to wait before each run (the load settles)")
    ap.add_argument("--realtime", action="store_true", help="run the fleets in real time and count late ticks")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    sizes = [int(s) for s in args.robots.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        for n in sizes:
            scen = scenario(tmp, n)
            for hear_all in (True, False):
                time.sleep(args.rest)
                label = "every robot" if hear_all else "tiles"
                r = run(REPO, scen, tmp / f"n{n}_{'all' if hear_all else 'tiles'}", args.duration, hear_all,
                        args.realtime, args.seed)
                sim = float(r["sim_s"] or args.duration)
                per = [1000.0 * c / sim for c in r["robot_cpu_s"].values()]
                heard = [h / max(1, r["ticks"][k]) for k, h in r["heard"].items()]
                ticks = max(r["ticks"].values(), default=1)
                row = {"robots": n, "mode": label, "load": r["load"], "wall_s": r["wall_s"],
                       "robot_cpu_ms_per_s": float(np.mean(per)) if per else float("nan"),
                       "robot_cpu_min": min(per, default=float("nan")), "robot_cpu_max": max(per, default=float("nan")),
                       "statuses_per_robot_tick": float(np.mean(heard)) if heard else float("nan"),
                       "paths_per_robot_tick": r["paths"] * (n - 1) / n / ticks,
                       "collisions": r["collisions"], "robots_reporting": len(heard),
                       "late_fraction": r["late"].get("fraction"), "clock_pace": r["clock_pace"],
                       "other_cpu_ms_per_s": {k: round(1000.0 * v / sim, 1) for k, v in r["cpu_s"].items()
                                              if k in ("map_server", "world", "router", "recorder")}}
                rows.append(row)
                late = row["late_fraction"]
                pace = "-" if r["clock_pace"] is None else f"{r['clock_pace']:.3f}"
                extra = (f", late {100 * late:.2f} % of robot-ticks, clock pace {pace}, others "
                         f"{row['other_cpu_ms_per_s']} ms/s" if args.realtime and late is not None else "")
                print(f"{n:3d} robots, {label:11s}: robot CPU {row['robot_cpu_ms_per_s']:6.1f} ms/s "
                      f"(min {row['robot_cpu_min']:.1f}, max {row['robot_cpu_max']:.1f}), statuses delivered "
                      f"{row['statuses_per_robot_tick']:5.2f} per robot and tick, paths "
                      f"{row['paths_per_robot_tick']:.3f}, wall {r['wall_s']:.0f} s, load before {r['load']:.1f}, "
                      f"{row['robots_reporting']} robots reported, collisions {r['collisions']}{extra}", flush=True)
    print(f"bench_tiles: {args.duration:.0f} s {'realtime' if args.realtime else 'lockstep'} per run, seed "
          f"{args.seed}, {os.cpu_count()} cores, load now "
          f"{os.getloadavg()[0]:.1f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()

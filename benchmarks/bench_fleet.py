"""Benchmark of the whole fleet at run time: real-time factor, largest real-time fleet, map latency.

Run: ``/work/venv/bin/python benchmarks/bench_fleet.py [--scenario default] [--sizes 3,6,10,15,20,30]``

Each figure is printed beside a baseline measured in the same run:

* **lockstep real-time factor** of a 3-robot ``fleet up`` (router, recorder, map server,
  scheduler, 3 robots and the world, each its own process), from the recorded
  ``world/clock``: simulated seconds between the first and the last clock over the
  recorder's receipt times. Baseline (the ceiling): the same scenario's ``World.step`` and
  LiDAR scans in this process, no robot processes, no Zenoh, robots standing still.
* **largest real-time fleet**: ``fleet up --realtime --robots N`` for N = 3, 6, 10, ... (20 s
  each) until one fails. A robot's tick k is *late* when the world stepped k without the
  robot's ``cmd(k)``: the world says which commands it used in the next clock
  (``Clock.robots`` of tick k+1 in realtime mode lists the robots whose command of tick k
  was in hand); cross-checked with the recorder's receipt times (``cmd(k)`` received after
  ``clock(k+1)``, or never). Passes with fewer than 1 % late ticks. Also shown: the world's
  pace (recorded clock span / simulated span; 1.00 = it kept up).
* **scan -> map delta latency**: the recorder's receipt time of ``world/robot/N/scan``
  of tick k to that of the ``map/delta`` that merged robot N's rays of tick k (in realtime
  every batch is merged on arrival, one delta each, matched to the batches of tick k in
  receipt order and checked by ray count; in lockstep one delta per LiDAR tick). These are
  the recorder's receipt times, not the robots': they include the recorder's own delay
  for both ends, which mostly cancels.

The runs go to ``--out`` (default a temporary folder, removed unless ``--keep``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

from fleet.errors import LogError
from fleet.logs import iter_messages
from fleet.messages import Clock, Command, MapDelta, RayBatch, Scan


# ----------------------------------------------------------------------------- baseline


def world_alone_rtf(scenario: str, robots: int | None, ticks: int, seed: int = 0) -> tuple[float, float]:
    """Real-time factor of World.step + LiDAR scans in-process for ``ticks`` ticks; and the
    median wall time of one tick (s)."""
    from fleet.cli import load_scenario_checked
    from fleet.config import FleetConfig
    from simworld.physics import World

    cfg = FleetConfig()
    sc, occ, _ = load_scenario_checked(scenario, robots, None, cfg)
    world = World(sc, occ, cfg, np.random.default_rng(seed))
    dt = cfg.controller.sample_time_s
    every = max(1, round(1.0 / (cfg.lidar.rate_hz * dt)))
    per_tick = []
    t0 = time.perf_counter()
    for k in range(ticks):
        t = time.perf_counter()
        if k % every == 0:
            for rid in world.robot_ids():
                world.scan(rid)
        world.step({})
        per_tick.append(time.perf_counter() - t)
    wall = time.perf_counter() - t0
    return ticks * dt / wall, statistics.median(per_tick)


# ----------------------------------------------------------------------------- running the fleet


def fleet_up(out: Path, duration_s: float, scenario: str, robots: int | None, realtime: bool, seed: int = 0,
             timeout_s: float = 900.0) -> tuple[dict[str, Any], float]:
    """One ``fleet up`` as a subprocess; its summary and its wall time (s)."""
    cmd = [sys.executable, "-m", "fleet.cli", "up", "--scenario", scenario, "--duration", str(duration_s),
           "--seed", str(seed), "--out", str(out), "--no-progress", "--realtime" if realtime else "--lockstep"]
    if robots is not None:
        cmd += ["--robots", str(robots)]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    wall = time.monotonic() - t0
    if not (out / "summary.json").is_file():
        raise SystemExit(f"fleet up failed (code {proc.returncode}): {stderr.decode(errors='replace')[-2000:]}")
    return json.loads((out / "summary.json").read_text()), wall


# ----------------------------------------------------------------------------- reading the log


@dataclass
class RunTimes:
    """What the figures need from one run's MCAP (times are the recorder's receipt times, ns)."""

    dt_s: float = 0.1
    clocks: dict[int, tuple[int, tuple[int, ...]]] = field(default_factory=dict)  # tick -> (t, robots)
    cmds: dict[tuple[int, int], int] = field(default_factory=dict)  # (robot, tick) -> first t
    scans: dict[tuple[int, int], int] = field(default_factory=dict)  # (robot, tick) -> t
    rays: dict[int, list[tuple[int, int, int]]] = field(default_factory=dict)  # tick -> [(t, robot, n rays)]
    deltas: dict[int, list[tuple[int, int]]] = field(default_factory=dict)  # tick -> [(t, n rays)]
    error: str | None = None


def read_times(path: Path) -> RunTimes:
    rt = RunTimes()
    topics = ["*/world/clock", "*/robot/*/cmd", "*/world/robot/*/scan", "*/robot/*/rays", "*/map/delta"]
    try:
        for m in iter_messages(str(path), topics=topics):
            t = m.log_time_ns
            if m.key.endswith("/world/clock"):
                c = Clock.decode(m.payload)
                rt.dt_s = c.dt_s
                rt.clocks.setdefault(c.tick, (t, tuple(c.robots)))
            elif m.key.endswith("/cmd"):
                cmd = Command.decode(m.payload)
                rt.cmds.setdefault((cmd.robot_id, cmd.tick), t)
            elif m.key.endswith("/scan"):
                s = Scan.decode(m.payload)
                rt.scans.setdefault((s.robot_id, s.tick), t)
            elif m.key.endswith("/rays"):
                b = RayBatch.decode(m.payload)
                rt.rays.setdefault(b.tick, []).append((t, b.robot_id, len(b.hit)))
            elif m.key.endswith("/map/delta"):
                d = MapDelta.decode(m.payload)
                rt.deltas.setdefault(d.tick, []).append((t, d.rays))
    except LogError as exc:
        rt.error = exc.one_line()
    return rt


def clock_rtf(rt: RunTimes) -> float | None:
    """Simulated span / recorded span between the first and the last clock."""
    if len(rt.clocks) < 2:
        return None
    k0, k1 = min(rt.clocks), max(rt.clocks)
    span = (rt.clocks[k1][0] - rt.clocks[k0][0]) / 1e9
    return (k1 - k0) * rt.dt_s / span if span > 0 else None


@dataclass
class Late:
    ticks: int  # robot-ticks counted
    late_world: int  # by the world's own account (Clock.robots of the next tick)
    late_recorder: int  # by the recorder's receipt times
    first_s_late: int  # of late_world, in the first simulated second


def late_ticks(rt: RunTimes, robot_ids: list[int]) -> Late:
    """Late control ticks of a realtime run (see the module doc)."""
    ticks = sorted(rt.clocks)
    n = lw = lr = early = 0
    for k in ticks:
        nxt = rt.clocks.get(k + 1)
        if nxt is None:
            continue  # the last tick: nobody says what was used
        t_next, used = nxt
        used_set = set(used)
        for rid in robot_ids:
            n += 1
            if rid not in used_set:
                lw += 1
                if k * rt.dt_s < 1.0:
                    early += 1
            t_cmd = rt.cmds.get((rid, k))
            if t_cmd is None or t_cmd > t_next:
                lr += 1
    return Late(n, lw, lr, early)


def scan_to_delta_ms(rt: RunTimes, realtime: bool) -> tuple[list[float], int, int]:
    """Latencies (ms) from each robot's scan of tick k to the delta that merged its rays;
    also the number of scans without a matching delta and of ticks whose deltas could not be
    matched to batches by ray count (their latency is taken to the last delta of the tick)."""
    out: list[float] = []
    missing = unmatched = 0
    for (rid, k), t_scan in rt.scans.items():
        deltas = sorted(rt.deltas.get(k, []))
        if not deltas:
            missing += 1
            continue
        t_delta = deltas[-1][0]
        if realtime:
            batches = sorted(rt.rays.get(k, []))
            if len(batches) == len(deltas) and all(b[2] == d[1] for b, d in zip(batches, deltas)):
                for b, d in zip(batches, deltas):
                    if b[1] == rid:
                        t_delta = d[0]
                        break
            else:
                unmatched += 1
        out.append((t_delta - t_scan) / 1e6)
    return out, missing, unmatched


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else math.nan


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--lockstep-duration", type=float, default=60.0, help="simulated s of the lockstep run")
    ap.add_argument("--realtime-duration", type=float, default=20.0, help="simulated s of each realtime run")
    ap.add_argument("--sizes", default="3,6,10,15,20,30", help="fleet sizes to try in realtime, in order")
    ap.add_argument("--late-limit", type=float, default=0.01, help="largest fraction of late ticks that passes")
    ap.add_argument("--skip-lockstep", action="store_true")
    ap.add_argument("--skip-sweep", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--keep", action="store_true", help="keep the runs' folders")
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_fleet_"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"bench_fleet {date.today()} python {platform.python_version()} on {platform.machine()}, "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; scenario {args.scenario}; runs in {out}")
    try:
        if not args.skip_lockstep:
            ceiling, tick_s = world_alone_rtf(args.scenario, None, 600)
            print(f"\nbaseline: World.step + scans in-process, 3 robots standing, 600 ticks: x{ceiling:.1f} real time "
                  f"(median tick {tick_s * 1e3:.2f} ms)")
            summary, wall = fleet_up(out / "lockstep_3", args.lockstep_duration, args.scenario, None, False)
            rt = read_times(out / "lockstep_3" / "run.mcap")
            rtf = clock_rtf(rt)
            lat, missing, _ = scan_to_delta_ms(rt, realtime=False)
            print(f"lockstep, 3 robots, every process + recorder, {args.lockstep_duration:.0f} s: "
                  f"x{rtf:.2f} real time from the clock (summary rtf x{summary.get('rtf') or 0:.2f}, "
                  f"fleet up {wall:.1f} s wall with start-up); {100 * rtf / ceiling:.0f} % of the ceiling; goal x30")
            print(f"  scan -> delta (lockstep): p50 {pct(lat, 50):.1f} ms, p99 {pct(lat, 99):.1f} ms, "
                  f"max {max(lat, default=math.nan):.1f} ms over {len(lat)} scans ({missing} without a delta)")
        if not args.skip_sweep:
            sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
            print(f"\nrealtime sweep, {args.realtime_duration:.0f} s each; passes with late ticks < "
                  f"{args.late_limit:.0%}")
            print("  robots | late (world) | late (recorder) | world pace | scan->delta p50 / p99 / max (ms) | "
                  "collisions | fleet up wall")
            largest = None
            for n in sizes:
                summary, wall = fleet_up(out / f"realtime_{n}", args.realtime_duration, args.scenario, n, True)
                rt = read_times(out / f"realtime_{n}" / "run.mcap")
                ids = sorted(int(r) for r in summary.get("per_robot", {})) or list(range(1, n + 1))
                late = late_ticks(rt, ids)
                rtf = clock_rtf(rt)
                lat, missing, unmatched = scan_to_delta_ms(rt, realtime=True)
                frac_w = late.late_world / late.ticks if late.ticks else math.nan
                frac_r = late.late_recorder / late.ticks if late.ticks else math.nan
                ok = late.ticks > 0 and frac_w < args.late_limit and not summary.get("lost_processes")
                col = sum((summary.get("collisions") or {}).values())
                print(f"  {n:6d} | {frac_w:7.2%} ({late.late_world}/{late.ticks}, {late.first_s_late} in 1st s) | "
                      f"{frac_r:7.2%} | {1 / rtf if rtf else math.nan:.3f} | "
                      f"{pct(lat, 50):.1f} / {pct(lat, 99):.1f} / {max(lat, default=math.nan):.1f} "
                      f"({missing} missing, {unmatched} ticks unmatched) | {col} | {wall:.0f} s"
                      + ("" if ok else "  <- fails") + (f" lost {summary['lost_processes']}"
                                                        if summary.get("lost_processes") else ""))
                if not ok:
                    break
                largest = n
            print(f"largest fleet holding real time: {largest if largest is not None else 'none'} (goal 30)")
    finally:
        if not args.keep and args.out is None:
            shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

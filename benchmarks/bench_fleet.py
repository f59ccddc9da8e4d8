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
  of tick k to that of the ``map/delta`` that merged robot N's rays of tick k: the first
  delta whose ``batches`` names (N, k) (a revision without that field: in realtime the i-th
  batch of tick k goes with the i-th delta of tick k, checked by ray count; in lockstep one
  delta per LiDAR tick). These are the recorder's log times, not the robots': its writer
  stamps a message when it takes it to write, up to its 10 ms batch after its arrival, so
  they are coarse at the millisecond (both ends of a pair often share one batch: the p50
  comes out near 0).
* **map lag at the robots** (the goal's figure): the summary's ``map_lag``, which each
  robot measures on its own clock, from its scan's receipt to the receipt of the delta that
  merged its rays (``robot_agent.node.MapLag``), over every scan of the run.

With each run the script also reads, from ``/proc``, the CPU seconds every process of the
fleet used over a few seconds mid-run: per simulated second in lockstep (which bounds the
real-time factor 2 cores can give, whatever the overlap), per wall second in realtime.
``--late-limit 1.0`` runs every size of ``--sizes`` whatever happens.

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
from fleet.logs.reader import iter_messages
from fleet.messages import Clock, Command, MapDelta, RayBatch, RobotState, Scan, SchedulerTick


# ----------------------------------------------------------------------------- baseline


def world_alone_rtf(scenario: str, robots: int | None, ticks: int, seed: int = 0) -> tuple[float, float]:
    """Real-time factor of World.step + LiDAR scans in-process for ``ticks`` ticks; and the
    median wall time of one tick (s)."""
    from fleet.launch.options import load_scenario_checked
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


def _children(out: Path) -> dict[int, str]:
    """The processes of the ``fleet up`` writing to ``out``: {pid: name} (``world``, ``robot1``,
    ``map_server``, ...), from the pids it lists in ``OUT/fleet.json`` (forked children all
    show the fork server's command line)."""
    try:
        listed = json.loads((out / "fleet.json").read_text()).get("processes", {})
    except (OSError, ValueError):
        return {}
    return {int(pid): name for name, pid in listed.items() if Path(f"/proc/{pid}").exists()}


def _cpu_s(pid: int) -> float | None:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class CpuSample:
    """CPU seconds each process used over a window of the run, and the window (wall s)."""

    cpu_s: dict[str, float]
    wall_s: float
    t0: float  # time.time() at the window's start (to find the simulated span in the log)
    t1: float


def _sample_cpu(proc: subprocess.Popen[bytes], out: Path, settle_s: float, window_s: float) -> CpuSample | None:
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        if "world" in _children(out).values():
            break
        time.sleep(0.2)
    time.sleep(settle_s)
    kids = _children(out)
    before = {p: _cpu_s(p) for p in kids}
    t0, w0 = time.time(), time.monotonic()
    time.sleep(window_s)
    after = {p: _cpu_s(p) for p in kids}
    t1, w1 = time.time(), time.monotonic()
    if proc.poll() is not None or any(v is None for v in after.values()):
        return None  # the run ended inside the window
    return CpuSample({kids[p]: after[p] - before[p] for p in kids if before[p] is not None}, w1 - w0, t0, t1)


def fleet_up(out: Path, duration_s: float, scenario: str, robots: int | None, realtime: bool, seed: int = 0,
             timeout_s: float = 900.0, cpu_window_s: float | None = None) -> tuple[dict[str, Any], float, CpuSample | None]:
    """One ``fleet up`` as a subprocess; its summary, its wall time (s) and, with
    ``cpu_window_s``, the CPU each of its processes used over that long a window mid-run."""
    cmd = [sys.executable, "-m", "fleet.cli", "up", "--scenario", scenario, "--duration", str(duration_s),
           "--seed", str(seed), "--out", str(out), "--no-progress", "--realtime" if realtime else "--lockstep"]
    if robots is not None:
        cmd += ["--robots", str(robots)]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    cpu = None
    try:
        if cpu_window_s:
            cpu = _sample_cpu(proc, out, 2.0, cpu_window_s)
        _, stderr = proc.communicate(timeout=timeout_s)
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
    return json.loads((out / "summary.json").read_text()), wall, cpu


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
    merged: dict[tuple[int, int], int] = field(default_factory=dict)  # (robot, tick) -> t of the delta naming it
    states: dict[int, int] = field(default_factory=dict)  # tick -> t of the first state (since they ride in the clock: the first scan, else the clock)
    first_scan: dict[int, int] = field(default_factory=dict)  # tick -> t of the first scan
    sched: dict[int, int] = field(default_factory=dict)  # tick -> t of scheduler/tick
    error: str | None = None


def read_times(path: Path) -> RunTimes:
    rt = RunTimes()
    topics = ["*/world/clock", "*/robot/*/cmd", "*/world/robot/*/scan", "*/robot/*/rays", "*/map/delta",
              "*/world/robot/*/state", "*/scheduler/tick"]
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
                rt.first_scan.setdefault(s.tick, t)
            elif m.key.endswith("/rays"):
                b = RayBatch.decode(m.payload)
                rt.rays.setdefault(b.tick, []).append((t, b.robot_id, len(b.hit)))
            elif m.key.endswith("/map/delta"):
                d = MapDelta.decode(m.payload)
                rt.deltas.setdefault(d.tick, []).append((t, d.rays))
                for rid, k in d.batches.tolist():
                    rt.merged.setdefault((int(rid), int(k)), t)
            elif m.key.endswith("/state"):
                rt.states.setdefault(RobotState.decode(m.payload).tick, t)
            elif m.key.endswith("/scheduler/tick"):
                rt.sched.setdefault(SchedulerTick.decode(m.payload).tick, t)
    except LogError as exc:
        rt.error = exc.one_line()
    # Since the states ride in the clock there are no state messages: a tick's publication
    # starts at its first scan (LiDAR ticks), else at its clock. Older logs keep their states.
    for k, (t, _) in rt.clocks.items():
        rt.states.setdefault(k, min(rt.first_scan.get(k, t), t))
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
        _, used = nxt
        used_set = set(used)
        # The world steps k, then publishes tick k+1's scans and states: the first of those
        # is the latest moment the command could still have counted.
        step_at = min(rt.states.get(k + 1, nxt[0]), rt.first_scan.get(k + 1, nxt[0]))
        for rid in robot_ids:
            n += 1
            if rid not in used_set:
                lw += 1
                if k * rt.dt_s < 1.0:
                    early += 1
            t_cmd = rt.cmds.get((rid, k))
            if t_cmd is None or t_cmd > step_at:
                lr += 1
    return Late(n, lw, lr, early)


@dataclass
class Latency:
    """Scan -> delta latencies (ms): in all, and split at the robot's ray batch."""

    total: list[float] = field(default_factory=list)
    robot: list[float] = field(default_factory=list)  # scan(k) -> rays(k) of the same robot
    map: list[float] = field(default_factory=list)  # rays(k) -> the delta that merged them
    missing: int = 0  # scans without a delta of their tick
    unmatched: int = 0  # realtime ticks whose deltas did not match the batches by ray count


def scan_to_delta(rt: RunTimes, realtime: bool) -> Latency:
    """Latencies from each robot's scan of tick k to the delta that merged its rays: the delta
    whose ``batches`` names (robot, k). For revisions without that field, realtime: the i-th
    batch of tick k received goes with the i-th delta of tick k, checked by ray count; when the
    check fails, the last delta of the tick is used, an upper bound."""
    out = Latency()
    for (rid, k), t_scan in rt.scans.items():
        deltas = sorted(rt.deltas.get(k, []))
        if not deltas:
            out.missing += 1
            continue
        t_delta = deltas[-1][0]
        batches = sorted(rt.rays.get(k, []))
        mine = [b[0] for b in batches if b[1] == rid]
        if (rid, k) in rt.merged:
            t_delta = rt.merged[(rid, k)]  # the delta says which batches it merged
        elif realtime:
            # A revision whose deltas do not name their batches (the baseline's main).
            if len(batches) == len(deltas) and all(b[2] == d[1] for b, d in zip(batches, deltas)):
                t_delta = next((d[0] for b, d in zip(batches, deltas) if b[1] == rid), t_delta)
            else:
                out.unmatched += 1
        else:
            t_delta = deltas[0][0]
        out.total.append((t_delta - t_scan) / 1e6)
        if mine:
            out.robot.append((mine[0] - t_scan) / 1e6)
            out.map.append((t_delta - mine[0]) / 1e6)
    return out


def sim_span(rt: RunTimes, t0: float, t1: float) -> float:
    """Simulated seconds whose clocks the recorder received between wall times t0 and t1 (s, epoch)."""
    ticks = [k for k, (t, _) in rt.clocks.items() if t0 * 1e9 <= t <= t1 * 1e9]
    return (max(ticks) - min(ticks) + 1) * rt.dt_s if ticks else math.nan


def tick_breakdown(rt: RunTimes) -> dict[str, list[float]]:
    """Where a lockstep tick goes (ms, recorder receipt times), per tick k:
    ``publish``: first state(k) to clock(k) (the world publishing states and scans);
    ``robots``: clock(k) to the last cmd(k); ``map``: clock(k) to delta(k) (LiDAR ticks);
    ``scheduler``: clock(k) to scheduler/tick(k-1); ``step``: the last of those to the first
    state(k+1) (the world noticing, stepping the physics, scanning); ``tick``: clock(k) to clock(k+1)."""
    out: dict[str, list[float]] = {k: [] for k in ("publish", "robots", "map", "scheduler", "step", "tick")}
    by_tick: dict[int, list[int]] = {}
    for (_, k), t in rt.cmds.items():
        by_tick.setdefault(k, []).append(t)
    for k, (t_clock, _) in rt.clocks.items():
        nxt = rt.clocks.get(k + 1)
        if nxt is None or k not in by_tick:
            continue
        last = max(by_tick[k])
        out["robots"].append((last - t_clock) / 1e6)
        if k in rt.states:
            out["publish"].append((t_clock - rt.states[k]) / 1e6)
        if rt.deltas.get(k):
            t_map = min(t for t, _ in rt.deltas[k])
            out["map"].append((t_map - t_clock) / 1e6)
            last = max(last, t_map)
        if k - 1 in rt.sched:
            out["scheduler"].append((rt.sched[k - 1] - t_clock) / 1e6)
            last = max(last, rt.sched[k - 1])
        if k + 1 in rt.states:
            out["step"].append((rt.states[k + 1] - last) / 1e6)
        out["tick"].append((nxt[0] - t_clock) / 1e6)
    return out


def _lat(lat: Latency) -> str:
    return (f"p50 {pct(lat.total, 50):.1f} ms, p99 {pct(lat.total, 99):.1f} ms, max "
            f"{max(lat.total, default=math.nan):.1f} ms over {len(lat.total)} scans; of which scan -> rays "
            f"(the robot's tick) p50 {pct(lat.robot, 50):.1f} / p99 {pct(lat.robot, 99):.1f} ms, rays -> delta "
            f"(the map server) p50 {pct(lat.map, 50):.1f} / p99 {pct(lat.map, 99):.1f} ms "
            f"({lat.missing} scans without a delta, {lat.unmatched} ticks unmatched)")


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else math.nan


def _map_lag(summary: dict[str, Any], short: bool = False) -> str:
    """The summary's ``map_lag`` (the robots' own measure) as text."""
    lag = summary.get("map_lag") or {}
    if not lag.get("scans"):
        return "not in this summary"
    text = f"{lag['p50_ms']:.1f} / {lag['p99_ms']:.1f} / {lag['max_ms']:.1f}"
    return text if short else f"p50 / p99 / max {text} ms over {lag['scans']} scans, {lag['missed']} missed"


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--lockstep-duration", type=float, default=120.0, help="simulated s of the lockstep run")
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
            summary, wall, cpu = fleet_up(out / "lockstep_3", args.lockstep_duration, args.scenario, None, False,
                                          cpu_window_s=5.0)
            rt = read_times(out / "lockstep_3" / "run.mcap")
            rtf = clock_rtf(rt)
            lat = scan_to_delta(rt, realtime=False)
            print(f"lockstep, 3 robots, every process + recorder, {args.lockstep_duration:.0f} s: "
                  f"x{rtf:.2f} real time from the clock (summary rtf x{summary.get('rtf') or 0:.2f}, "
                  f"fleet up {wall:.1f} s wall with start-up); {100 * rtf / ceiling:.0f} % of the ceiling; goal x30")
            if cpu is not None:
                sim = sim_span(rt, cpu.t0, cpu.t1)
                total = sum(cpu.cpu_s.values())
                print(f"  CPU over {cpu.wall_s:.1f} s wall mid-run ({sim:.1f} s simulated): "
                      + ", ".join(f"{k} {v / sim * 1e3:.0f}" for k, v in sorted(cpu.cpu_s.items()))
                      + f" ms CPU per simulated s; all {total / sim * 1e3:.0f} ms, so 2 cores cap lockstep at "
                      f"x{2 * sim / total:.1f} even with perfect overlap (this run used "
                      f"{total / cpu.wall_s:.2f} cores)")
            parts = tick_breakdown(rt)
            print("  one lockstep tick (recorder receipt times), median / p90 ms: " + ", ".join(
                f"{k} {pct(v, 50):.1f} / {pct(v, 90):.1f}" for k, v in parts.items()))
            print(f"  scan -> delta (lockstep): {_lat(lat)}")
            print(f"  map lag at the robots (lockstep): {_map_lag(summary)}")
        if not args.skip_sweep:
            sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
            print(f"\nrealtime sweep, {args.realtime_duration:.0f} s each; passes with late ticks < "
                  f"{args.late_limit:.0%}")
            print("  robots | late (world) | late (recorder) | world pace | scan->delta p50 / p99 / max (ms, recorder) | "
                  "map lag at the robots p50 / p99 / max (ms) | collisions (robot-caused + walker into a standing robot) | fleet up wall | load before")
            largest = None
            details: list[str] = []
            for n in sizes:
                load = os.getloadavg()[0]
                summary, wall, cpu = fleet_up(out / f"realtime_{n}", args.realtime_duration, args.scenario, n, True,
                                              cpu_window_s=min(8.0, args.realtime_duration / 3))
                rt = read_times(out / f"realtime_{n}" / "run.mcap")
                ids = sorted(int(r) for r in summary.get("per_robot", {})) or list(range(1, n + 1))
                late = late_ticks(rt, ids)
                rtf = clock_rtf(rt)
                lat = scan_to_delta(rt, realtime=True)
                frac_w = late.late_world / late.ticks if late.ticks else math.nan
                frac_r = late.late_recorder / late.ticks if late.ticks else math.nan
                ok = late.ticks > 0 and frac_w < args.late_limit and not summary.get("lost_processes")
                kinds = summary.get("collisions") or {}
                # Robot-caused first; a walker walking into a robot that stood still is counted apart.
                col = f"{kinds.get('robot_robot', 0) + kinds.get('robot_obstacle', 0)} + {kinds.get('walker_into_stopped_robot', 0)}"
                print(f"  {n:6d} | {frac_w:7.2%} ({late.late_world}/{late.ticks}, {late.first_s_late} in 1st s) | "
                      f"{frac_r:7.2%} | {1 / rtf if rtf else math.nan:.3f} | "
                      f"{pct(lat.total, 50):.1f} / {pct(lat.total, 99):.1f} / {max(lat.total, default=math.nan):.1f} "
                      f"| {_map_lag(summary, short=True)} | {col} | {wall:.0f} s | {load:.1f}"
                      + ("" if ok else "  <- fails") + (f" lost {summary['lost_processes']}"
                                                        if summary.get("lost_processes") else ""))
                details.append(f"  {n:3d} robots: scan -> delta {_lat(lat)}")
                if cpu is not None:
                    robots_cpu = [v for k, v in cpu.cpu_s.items() if k.startswith("robot")]
                    others = {k: v for k, v in cpu.cpu_s.items() if not k.startswith("robot")}
                    details.append(
                        f"  {n:3d} robots: CPU {sum(cpu.cpu_s.values()) / cpu.wall_s:.2f} cores over {cpu.wall_s:.0f} s "
                        f"(what it got; less than it needs when the ticks were late): each robot "
                        f"{statistics.mean(robots_cpu) / cpu.wall_s * 1e3:.0f} ms per s, "
                        + ", ".join(f"{k} {v / cpu.wall_s * 1e3:.0f}" for k, v in sorted(others.items())) + " ms per s")
                if not ok:
                    break
                largest = n
            print("\n".join(details))
            print(f"largest fleet holding real time: {largest if largest is not None else 'none'} (goal 30)")
    finally:
        if not args.keep and args.out is None:
            shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

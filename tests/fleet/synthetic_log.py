"""A tiny made-up fleet run written as an MCAP log, for the tests of the log commands.

Two robots drive straight lines in a 4 m x 4 m walled room for ``ticks`` ticks of 0.1 s;
a box appears at t = 2 s and vanishes at t = 4 s. Every message is a real fleet message
encoded by :mod:`fleet.messages` and published in lockstep order (scans, states, clock;
then each robot's status, cmd and rays; then the map delta that merges tick k's rays with
a real :class:`fleet.grid.GridGraph`; then the scheduler tick). The expected values of the
figures (trajectories, distances, tracking errors) follow from the closed-form motion, so
tests can check the report against them instead of against the report's own output.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from fleet.config import FleetConfig
from fleet.grid import GridGraph
from fleet.mapio import FREE, OCCUPIED, OccupancyMap, write_ros_map
from fleet.messages import (Clock, Command, MapDelta, Obstacles, Path as PathMsg, ProcessStats, RayBatch, RobotState,
                            RobotStatus, Scan, SchedulerTick, Task, state_rows, status_key)
from fleet.logs.record import McapRecorder, fleet_metadata
from fleet.tiles import tile_of

RES = 0.05
ORIGIN = (-2.0, -2.0)
CELLS = 80
DT = 0.1
T0_NS = 1_700_000_000_000_000_000
BOX_CENTER = (0.5, 1.0)
BOX_SIZE = (0.3, 0.3)
BOX_APPEAR_S = 2.0
BOX_VANISH_S = 4.0
N_RAYS = 72
RANGE_MAX = 3.5
#: Robot id -> (start x, start y, heading, speed): straight lines at constant speed.
MOTION = {1: (-1.5, -0.5, 0.0, 0.2), 2: (1.5, 0.5, math.pi, 0.15)}
V_CMD_EXTRA = 0.01  # the command is a little above the actual speed (disturbance)


def pose(rid: int, t: float) -> tuple[float, float, float]:
    """Closed-form pose (x, y, theta) of robot ``rid`` at ``t`` s."""
    x0, y0, th, v = MOTION[rid]
    return x0 + v * t * math.cos(th), y0 + v * t * math.sin(th), th


def waypoint(rid: int, t: float) -> tuple[float, float]:
    """The way-point the robot tracks at ``t``: 0.1 m ahead of it along its line."""
    x, y, th = pose(rid, t)
    return x + 0.1 * math.cos(th), y + 0.1 * math.sin(th)


def scenario_toml(map_yaml: str = "map.yaml") -> str:
    return f"""name = "synthetic"
[map]
yaml = "{map_yaml}"

[[robots]]
id = 1
pose = [{MOTION[1][0]}, {MOTION[1][1]}, {MOTION[1][2]}]

[[robots]]
id = 2
pose = [{MOTION[2][0]}, {MOTION[2][1]}, {MOTION[2][2]}]

[zones]
A = [-1.0, 1.2]
B = [1.2, -1.2]

[[obstacles]]
kind = "box"
center = [{BOX_CENTER[0]}, {BOX_CENTER[1]}]
size = [{BOX_SIZE[0]}, {BOX_SIZE[1]}]
appear_s = {BOX_APPEAR_S}
vanish_s = {BOX_VANISH_S}
"""


def room_map() -> OccupancyMap:
    data = np.full((CELLS, CELLS), FREE, np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    return OccupancyMap(data=data, resolution_m=RES, origin_xy_m=ORIGIN)


def _box_present(t: float) -> bool:
    return BOX_APPEAR_S <= t < BOX_VANISH_S


def _ray_box(ox: float, oy: float, dx: float, dy: float, lo: tuple[float, float], hi: tuple[float, float]) -> float:
    """Entry distance of the ray into the axis-aligned box [lo, hi] (inf if it misses), slab method."""
    tmin, tmax = -math.inf, math.inf
    for o, d, a, b in ((ox, dx, lo[0], hi[0]), (oy, dy, lo[1], hi[1])):
        if abs(d) < 1e-12:
            if not a <= o <= b:
                return math.inf
            continue
        t1, t2 = (a - o) / d, (b - o) / d
        tmin, tmax = max(tmin, min(t1, t2)), min(tmax, max(t1, t2))
    if tmax < max(tmin, 0.0):
        return math.inf
    return max(tmin, 0.0)


def scan_ranges(x: float, y: float, th: float, t: float) -> np.ndarray:
    """Ranges of ``N_RAYS`` rays against the room's inner walls and the box (inf: no return)."""
    inner = ORIGIN[0] + RES, ORIGIN[0] + (CELLS - 1) * RES  # the free interior spans these
    out = np.empty(N_RAYS, np.float32)
    for i in range(N_RAYS):
        a = th + 2 * math.pi * i / N_RAYS
        dx, dy = math.cos(a), math.sin(a)
        # distance to leave the interior square (the wall cells start there)
        ts = []
        for o, d in ((x, dx), (y, dy)):
            if d > 1e-12:
                ts.append((inner[1] - o) / d)
            elif d < -1e-12:
                ts.append((inner[0] - o) / d)
        r = min(ts) + 1e-3
        if _box_present(t):
            lo = (BOX_CENTER[0] - BOX_SIZE[0] / 2, BOX_CENTER[1] - BOX_SIZE[1] / 2)
            hi = (BOX_CENTER[0] + BOX_SIZE[0] / 2, BOX_CENTER[1] + BOX_SIZE[1] / 2)
            r = min(r, _ray_box(x, y, dx, dy, lo, hi) + 1e-3)
        out[i] = r if r <= RANGE_MAX else np.inf
    return out


def _fill_required(cls: type, kw: dict[str, object]) -> dict[str, object]:
    """``kw`` plus a neutral value (its range's low end, or empty) for every required field
    it does not name, so the fixture survives a field added to a message."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls)
    out = dict(kw)
    for f in dataclasses.fields(cls):
        if f.name in out or f.name == "seq" or f.default is not dataclasses.MISSING or \
                f.default_factory is not dataclasses.MISSING:
            continue
        hint = hints[f.name]
        if hint in (int, float):
            out[f.name] = hint(max(f.metadata.get("lo", 0), min(0, f.metadata.get("hi", 0))))
        elif hint is str:
            out[f.name] = ""
        elif hint is bool:
            out[f.name] = False
        else:
            out[f.name] = ()
    return out


@dataclass
class SyntheticRun:
    """Where the made-up run was written and what it holds."""

    dir: Path
    mcap: Path
    map_yaml: Path
    scenario: Path
    namespace: str
    ticks: int
    counts: dict[str, int] = field(default_factory=dict)
    final_hash: str = ""
    config: FleetConfig = field(default_factory=FleetConfig)


def build_run(out_dir: Path, ticks: int = 50, namespace: str = "fleet", chunk_size: int = 16 * 1024,
              finish: bool = True, with_namespace_meta: bool = True, states_in_clock: bool = False) -> SyntheticRun:
    """Write map, scenario and ``run.mcap`` of the made-up run into ``out_dir``.

    ``with_namespace_meta=False`` writes a log as recorded before the namespace was kept in
    the metadata: no ``namespace`` and every topic the full key. ``states_in_clock`` writes
    the robots' states as today's world does, as rows of each clock; without it each state
    is a message of its own on ``world/robot/N/state``, as in logs recorded before."""
    from fleet.launch.options import config_toml

    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = FleetConfig()
    occ = room_map()
    map_yaml = out_dir / "map.yaml"
    write_ros_map(occ, map_yaml)
    scen_text = scenario_toml("map.yaml")
    scen_path = out_dir / "scenario.toml"
    scen_path.write_text(scen_text)
    extra = {"scenario_name": "synthetic", "robots": "2"}
    if with_namespace_meta:
        extra["namespace"] = namespace
    meta = fleet_metadata(config_toml(cfg), scen_text, 7, extra)
    grid = GridGraph.from_occupancy(occ, cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)
    mcap = out_dir / "run.mcap"
    seq: dict[str, int] = {}
    t_ns = T0_NS
    run = SyntheticRun(out_dir, mcap, map_yaml, scen_path, namespace, ticks, config=cfg)
    with open(mcap, "wb") as fh:
        rec = McapRecorder(fh, meta, chunk_size=chunk_size, namespace=namespace if with_namespace_meta else None)

        def put(suffix: str, cls: type, **kw: object) -> None:
            nonlocal t_ns
            key = f"{namespace}/{suffix}"
            s = seq.get(key, 0)
            seq[key] = s + 1
            msg = cls(seq=s, **_fill_required(cls, kw))
            rec.log(key, msg.encode(), t_ns)
            run.counts[key] = run.counts.get(key, 0) + 1
            t_ns += 200_000  # 0.2 ms between messages within a tick

        for rid in MOTION:
            put(f"scheduler/task/{rid}", Task, stamp=0.0, robot_id=rid, task_id=rid, tick=0, zone="A",
                goal=np.array([-1.0, 1.2]))
        for k in range(ticks):
            t = k * DT
            t_ns = T0_NS + 1_000_000 + k * 100_000_000
            scan_tick = k % 2 == 0
            states: list[RobotState] = []
            for rid in MOTION:
                x, y, th = pose(rid, t)
                if scan_tick:
                    put(f"world/robot/{rid}/scan", Scan, stamp=t, robot_id=rid, tick=k, x=x, y=y, theta=th,
                        angle_min=0.0, angle_increment=2 * math.pi / N_RAYS, range_min=0.12, range_max=RANGE_MAX,
                        ranges=scan_ranges(x, y, th, t))
                state = RobotState(stamp=t, seq=0, robot_id=rid, tick=k, x=x, y=y, theta=th, v=MOTION[rid][3], w=0.0,
                                   scan=scan_tick, collisions=0)
                states.append(state)
                if not states_in_clock:
                    put(f"world/robot/{rid}/state", RobotState, **{n: v for n, v in vars(state).items() if n != "seq"})
            if k % 10 == 0:
                present = np.array([_box_present(t)], np.uint8)
                put("world/obstacles", Obstacles, stamp=t, tick=k, kinds=("box",),
                    xy=np.array([BOX_CENTER], np.float32), size=np.array([BOX_SIZE], np.float32), present=present)
            rows, info = state_rows(states if states_in_clock else [])
            put("world/clock", Clock, stamp=t, tick=k, dt_s=DT, lockstep=True, scan=scan_tick,
                map_version=grid.version, robots=tuple(MOTION), states=rows, state_info=info)
            batches = []
            for rid in MOTION:
                x, y, th = pose(rid, t)
                wx, wy = waypoint(rid, t)
                put(status_key(rid, tile_of(x, y, FleetConfig().traffic.tile_side_m)), RobotStatus, stamp=t, robot_id=rid, tick=k, x=x, y=y, theta=th,
                    v=MOTION[rid][3], w=0.0, phase="moving", task_id=rid, goal=np.array([-1.0, 1.2]),
                    waypoint=np.array([wx, wy]), set_index=3, map_version=grid.version,
                    holds=np.array([[x, y, 0.3]], np.float32), priority=rid, rejected=0)
                put(f"robot/{rid}/cmd", Command, stamp=t, robot_id=rid, tick=k, v=MOTION[rid][3] + V_CMD_EXTRA,
                    w=0.05 * math.sin(k / 5.0), reason="track")
                if k == 0:
                    pts = np.array([pose(rid, s * 0.5)[:2] for s in range(11)], np.float32)
                    put(f"robot/{rid}/path", PathMsg, stamp=t, robot_id=rid, tick=k, goal=np.array([-1.0, 1.2]),
                        points=pts)
                if scan_tick:
                    rng = scan_ranges(x, y, th, t)
                    ang = th + 2 * math.pi * np.arange(N_RAYS) / N_RAYS
                    hit = np.isfinite(rng)
                    r = np.where(hit, rng, RANGE_MAX)
                    ends = np.stack([x + r * np.cos(ang), y + r * np.sin(ang)], 1).astype(np.float32)
                    batch = RayBatch(stamp=t, seq=0, robot_id=rid, tick=k, origin=np.array([x, y]), ends=ends,
                                     hit=hit.astype(np.uint8))
                else:
                    batch = RayBatch(stamp=t, seq=0, robot_id=rid, tick=k)
                batches.append(batch)
                put(f"robot/{rid}/rays", RayBatch, stamp=t, robot_id=rid, tick=k, origin=batch.origin,
                    ends=batch.ends, hit=batch.hit)
            full = [b for b in batches if len(b.hit)]
            if full:
                origins = np.concatenate([np.broadcast_to(b.origin, (len(b.hit), 2)) for b in full])
                ends = np.concatenate([b.ends.astype(np.float64) for b in full])
                hits = np.concatenate([b.hit.astype(bool) for b in full])
                changed = grid.update(origins, ends, hits)
            else:
                changed = grid.update(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool))
            cells, values = grid.delta(changed)
            put("map/delta", MapDelta, stamp=t, version=grid.version, tick=k, cells=cells, values=values,
                hash=grid.content_hash(), rays=sum(len(b.hit) for b in full))
            put("scheduler/tick", SchedulerTick, stamp=t, tick=k, tasks=np.array([[1, 1], [2, 2]], np.int64))
        for proc in ("world", "map_server"):
            put(f"stats/{proc}", ProcessStats, stamp=(ticks - 1) * DT, process=proc, published={}, rejected={},
                final=True)
        run.final_hash = grid.content_hash()
        if finish:
            rec.finish()
    return run


def chunk_ends(path: Path) -> list[tuple[int, int]]:
    """(end offset, messages inside) of every chunk of the MCAP file at ``path``, from the
    summary's chunk index and the mcap package's own chunk parser: the oracle for what a
    truncated or damaged file must still give."""
    data = path.read_bytes()
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    out = []
    for index in sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset):
        stream = io.BytesIO(data[index.chunk_start_offset : index.chunk_start_offset + index.chunk_length])
        chunk = next(iter(StreamReader(stream, skip_magic=True, emit_chunks=True).records))
        assert isinstance(chunk, Chunk)
        n = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
        out.append((index.chunk_start_offset + index.chunk_length, n))
    return out

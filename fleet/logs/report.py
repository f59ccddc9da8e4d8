"""``fleet report``: the figures of a run (the paper's Fig. 1 to 3 and more) from its MCAP log.

Three layers, so that the numbers can be tested without looking at pictures:

* :class:`Collector` decodes the messages a figure needs in one pass (and hands every
  message on to :func:`fleet.logs.summary.summarize`, so ``metrics.json`` is the run summary);
* the ``*_data`` functions are pure: decoded run in, plain arrays out (times in simulated
  seconds, positions in metres, velocities in m/s and rad/s);
* the ``draw_*`` functions turn one figure's data into a PNG with matplotlib's Agg canvas
  (no screen, no pyplot state).

:func:`write_report` is the file wrapper: it reads the log, finds the prior map, writes the
PNGs, ``metrics.json`` and ``index.html`` into a folder. A Monte Carlo folder (a
``summary.json`` with a ``trials`` list beside one subfolder per trial) also gets the
distributions across trials (:func:`trials_data`).
"""

from __future__ import annotations

import html
import json
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Callable

import numpy as np

from fleet.config import FleetConfig
from fleet.errors import DecodeError, FleetError, LogError, MapError
from fleet.logs.reader import LogMessage, until_damage
from fleet.logs.run_info import (
    find_prior_map,
    initial_graph,
    log_namespace,
    run_config,
    scenario_info,
)
from fleet.messages import (
    Collision,
    Command,
    MapDelta,
    Message,
    Obstacles,
    RobotState,
    RobotStatus,
    key_suffix,
    message_type_for_key,
)
from fleet.messages import Path as PathMsg

#: Value bits of a map delta (fleet.grid): evidence, known, vertex.
BIT_OCC, BIT_KNOWN, BIT_VERTEX = 1, 2, 4


# ----------------------------------------------------------------------------- collecting


@dataclass
class Delta:
    """One ``map/delta``: simulated stamp (s), tick, version, cells (flat), values (bits), hash."""

    stamp: float
    tick: int
    version: int
    cells: np.ndarray
    values: np.ndarray
    hash: str


@dataclass
class RunData:
    """The decoded parts of a run that the figures use.

    Arrays are sorted by tick. ``states[rid]`` columns: t (s), tick, x, y, theta, v (m/s),
    w (rad/s); ``cmds[rid]``: t, tick, v, w; ``statuses[rid]``: t, tick, x, y, theta,
    waypoint x, waypoint y, set index.
    """

    namespace: str | None
    states: dict[int, np.ndarray] = field(default_factory=dict)
    cmds: dict[int, np.ndarray] = field(default_factory=dict)
    statuses: dict[int, np.ndarray] = field(default_factory=dict)
    paths: dict[int, list[tuple[float, np.ndarray]]] = field(default_factory=dict)
    obstacles: list[tuple[float, Obstacles]] = field(default_factory=list)
    deltas: list[Delta] = field(default_factory=list)
    collisions: list[Collision] = field(default_factory=list)
    undecodable: int = 0
    messages: int = 0

    @property
    def robot_ids(self) -> list[int]:
        return sorted(set(self.states) | set(self.cmds) | set(self.statuses))

    @property
    def end_s(self) -> float:
        """The last simulated stamp of a robot state (0 without any)."""
        ends = [float(a[-1, 0]) for a in self.states.values() if len(a)]
        return max(ends, default=0.0)


_WANTED: tuple[type[Message], ...] = (RobotState, Command, RobotStatus, PathMsg, Obstacles, MapDelta, Collision)


class Collector:
    """Decodes, one message at a time, what the figures need (see :class:`RunData`).

    ``namespace`` is the log's (``None``: guessed per key as the part before a known key
    suffix). Undecodable messages are counted, not fatal.
    """

    def __init__(self, namespace: str | None) -> None:
        self.namespace = namespace.strip("/") if namespace else None
        self._suffix: dict[str, str | None] = {}
        self._states: dict[int, list[tuple[float, ...]]] = {}
        self._cmds: dict[int, list[tuple[float, ...]]] = {}
        self._statuses: dict[int, list[tuple[float, ...]]] = {}
        self.run = RunData(namespace=self.namespace)

    def suffix(self, key: str) -> str | None:
        if key in self._suffix:
            return self._suffix[key]
        out = key_suffix(key, self.namespace)
        self._suffix[key] = out
        return out

    def add(self, m: LogMessage) -> None:
        self.run.messages += 1
        suffix = self.suffix(m.key)
        if suffix is None:
            return
        cls = message_type_for_key(suffix)
        if cls not in _WANTED:
            return
        try:
            msg = cls.decode(m.payload)
        except DecodeError:
            self.run.undecodable += 1
            return
        if isinstance(msg, RobotState):
            self._states.setdefault(msg.robot_id, []).append((msg.stamp, msg.tick, msg.x, msg.y, msg.theta, msg.v, msg.w))
        elif isinstance(msg, Command):
            self._cmds.setdefault(msg.robot_id, []).append((msg.stamp, msg.tick, msg.v, msg.w))
        elif isinstance(msg, RobotStatus):
            self._statuses.setdefault(msg.robot_id, []).append(
                (msg.stamp, msg.tick, msg.x, msg.y, msg.theta, float(msg.waypoint[0]), float(msg.waypoint[1]),
                 msg.set_index))
        elif isinstance(msg, PathMsg):
            self.run.paths.setdefault(msg.robot_id, []).append((msg.stamp, np.asarray(msg.points, np.float64)))
        elif isinstance(msg, Obstacles):
            self.run.obstacles.append((msg.stamp, msg))
        elif isinstance(msg, MapDelta):
            self.run.deltas.append(Delta(msg.stamp, msg.tick, msg.version, np.asarray(msg.cells, np.int64),
                                         np.asarray(msg.values, np.uint8), msg.hash))
        elif isinstance(msg, Collision):
            self.run.collisions.append(msg)

    def result(self) -> RunData:
        def arr(rows: list[tuple[float, ...]], width: int) -> np.ndarray:
            a = np.array(rows, dtype=np.float64).reshape(-1, width)
            return a[np.argsort(a[:, 1], kind="stable")]

        self.run.states = {r: arr(v, 7) for r, v in self._states.items()}
        self.run.cmds = {r: arr(v, 4) for r, v in self._cmds.items()}
        self.run.statuses = {r: arr(v, 8) for r, v in self._statuses.items()}
        self.run.obstacles.sort(key=lambda o: o[0])
        self.run.deltas.sort(key=lambda d: d.version)
        return self.run


def collect(messages: Iterable[LogMessage], namespace: str | None) -> RunData:
    """:class:`RunData` of ``messages`` (pure)."""
    c = Collector(namespace)
    for m in messages:
        c.add(m)
    return c.result()


# ----------------------------------------------------------------------------- figure data


def _present_obstacles(run: RunData, t: float | None = None) -> list[tuple[str, float, float, float, float]]:
    """Obstacles (kind, x, y, sx, sy) present at ``t`` (the latest message at or before it),
    or, with ``t`` None, every box and disk present at any time (walkers excluded)."""
    if t is not None:
        best = None
        for stamp, obs in run.obstacles:
            if stamp <= t + 1e-9:
                best = obs
        if best is None:
            return []
        return [(k, float(best.xy[i][0]), float(best.xy[i][1]), float(best.size[i][0]), float(best.size[i][1]))
                for i, k in enumerate(best.kinds) if i < len(best.xy) and (i >= len(best.present) or best.present[i])]
    seen: dict[tuple[str, float, float, float, float], None] = {}
    for _, obs in run.obstacles:
        for i, k in enumerate(obs.kinds):
            if k == "walker" or i >= len(obs.xy) or (i < len(obs.present) and not obs.present[i]):
                continue
            key = (k, round(float(obs.xy[i][0]), 4), round(float(obs.xy[i][1]), 4), round(float(obs.size[i][0]), 4),
                   round(float(obs.size[i][1]), 4))
            seen[key] = None
    return list(seen)


def _walker_trails(run: RunData) -> list[np.ndarray]:
    """Positions (n, 2) of each walker (by its index in the obstacle list) over the run."""
    trails: dict[int, list[tuple[float, float]]] = {}
    for _, obs in run.obstacles:
        for i, k in enumerate(obs.kinds):
            if k == "walker" and i < len(obs.xy) and (i >= len(obs.present) or obs.present[i]):
                trails.setdefault(i, []).append((float(obs.xy[i][0]), float(obs.xy[i][1])))
    return [np.array(v) for _, v in sorted(trails.items())]


@dataclass
class MapImage:
    """A grid for drawing: ``state`` int8 (rows, cols) of 0 free, 1 evidence, -1 unknown;
    ``vertices`` bool; world placement ``origin_xy_m`` (m) and ``resolution_m`` (m)."""

    state: np.ndarray
    vertices: np.ndarray
    origin_xy_m: tuple[float, float]
    resolution_m: float

    @property
    def extent(self) -> tuple[float, float, float, float]:
        rows, cols = self.state.shape
        ox, oy = self.origin_xy_m
        return (ox, ox + cols * self.resolution_m, oy, oy + rows * self.resolution_m)


@dataclass
class FloorMapData:
    """Fig. 1: prior map, G_0, trajectories (rid -> (n, 2) m), zones, obstacles, walkers."""

    map: MapImage | None
    trajectories: dict[int, np.ndarray]
    zones: dict[str, tuple[float, float]]
    obstacles: list[tuple[str, float, float, float, float]]
    walkers: list[np.ndarray]
    view: tuple[float, float, float, float]  # x0, x1, y0, y1 (m)


def _view(points: Sequence[np.ndarray], fallback: tuple[float, float, float, float] | None,
          margin_m: float = 1.0) -> tuple[float, float, float, float]:
    pts = [p.reshape(-1, 2) for p in points if p is not None and np.size(p)]
    if not pts:
        return fallback or (-1.0, 1.0, -1.0, 1.0)
    allp = np.concatenate(pts)
    x0, y0 = allp.min(0) - margin_m
    x1, y1 = allp.max(0) + margin_m
    if fallback is not None:  # never beyond the map
        x0, x1 = max(x0, fallback[0]), min(x1, fallback[1])
        y0, y1 = max(y0, fallback[2]), min(y1, fallback[3])
    return (float(x0), float(x1), float(y0), float(y1))


def _known_box(img: MapImage) -> np.ndarray:
    """Corners (2, 2) (m) of the bounding box of the map's known cells."""
    rows, cols = np.nonzero(img.state >= 0)
    if rows.size == 0:
        return np.zeros((0, 2))
    ox, oy = img.origin_xy_m
    r = img.resolution_m
    return np.array([[ox + cols.min() * r, oy + rows.min() * r], [ox + (cols.max() + 1) * r, oy + (rows.max() + 1) * r]])


def floor_map_data(run: RunData, occ: Any | None, cfg: FleetConfig, zones: Mapping[str, tuple[float, float]]
                   ) -> FloorMapData:
    """The data of the floor map figure (the paper's Fig. 1)."""
    img = None
    if occ is not None:
        g0 = initial_graph(occ, cfg)
        data = np.asarray(occ.data)
        state = np.where(data < 0, -1, np.where(data >= 50, 1, 0)).astype(np.int8)
        img = MapImage(state, g0.vertices.copy(), occ.origin_xy_m, occ.resolution_m)
    traj = {rid: a[:, 2:4].copy() for rid, a in run.states.items()}
    obstacles = _present_obstacles(run)
    walkers = _walker_trails(run)
    zone_pts = np.array(list(zones.values())).reshape(-1, 2)
    pts = [*traj.values(), zone_pts, *walkers, np.array([(o[1], o[2]) for o in obstacles]).reshape(-1, 2)]
    if img is not None:
        pts.append(_known_box(img))
    return FloorMapData(img, traj, dict(zones), obstacles, walkers, _view(pts, img.extent if img else None))


def replay_map(occ: Any, cfg: FleetConfig, deltas: Sequence[Delta], times_s: Sequence[float]
               ) -> dict[float, MapImage]:
    """The map M(k) at each of ``times_s``: the prior map's G_0 with every delta stamped at or
    before the time applied (a delta's value is the cell's state after the merge: bit 0
    evidence, bit 1 known, bit 2 vertex; see fleet.grid)."""
    g0 = initial_graph(occ, cfg)
    occ_bits = g0.occ.reshape(-1).copy()
    known = g0.known.reshape(-1).copy()
    vert = g0.vertices.reshape(-1).copy()
    shape = g0.shape
    out: dict[float, MapImage] = {}
    order = sorted(deltas, key=lambda d: (d.stamp, d.version))
    i = 0
    for t in sorted(times_s):
        while i < len(order) and order[i].stamp <= t + 1e-9:
            d = order[i]
            ok = (d.cells >= 0) & (d.cells < occ_bits.size)
            cells, values = d.cells[ok], d.values[ok]
            occ_bits[cells] = (values & BIT_OCC) != 0
            known[cells] = (values & BIT_KNOWN) != 0
            vert[cells] = (values & BIT_VERTEX) != 0
            i += 1
        state = np.where(~known, -1, np.where(occ_bits, 1, 0)).astype(np.int8).reshape(shape)
        out[t] = MapImage(state, vert.reshape(shape).copy(), g0.origin_xy_m, g0.resolution_m)
    return out


def check_map_hash(occ: Any, cfg: FleetConfig, deltas: Sequence[Delta]) -> tuple[bool | None, str]:
    """Apply every delta to G_0 through :meth:`fleet.grid.GridGraph.apply_delta` and compare
    the content hash with each hash the map server recorded (it sends one every few
    versions): does the recorded map replay bit for bit? ``None`` when there is nothing to
    compare (no deltas, or none with a hash)."""
    if not deltas:
        return None, "no map deltas in the log"
    g = initial_graph(occ, cfg)
    order = sorted(deltas, key=lambda d: d.version)
    checked = 0
    try:
        for d in order:
            g.apply_delta(d.cells, d.values, d.version)
            if d.hash:
                checked += 1
                if g.content_hash() != d.hash:
                    return False, (f"map replay: at version {d.version} (tick {d.tick}) the replayed map's hash "
                                   f"differs from the recorded {d.hash[:12]}")
    except MapError as exc:
        return False, f"the map deltas do not replay onto the prior map: {exc.one_line()}"
    missing = order[-1].version - order[0].version + 1 - len(order)
    gap = f"; {missing} versions missing from the log" if missing > 0 else ""
    if checked == 0:
        return None, f"map replay: {len(order)} deltas, none carries a hash to compare{gap}"
    last = next(d for d in reversed(order) if d.hash)
    return True, (f"map replay: {len(order)} deltas up to version {order[-1].version}, {checked} recorded hashes "
                  f"match (last {last.hash[:12]} at version {last.version}){gap}")


@dataclass
class MapAtData:
    """The map at one time: the grid, where evidence appeared or cleared since G_0, robots and
    ground-truth obstacles at that time."""

    t_s: float
    map: MapImage
    appeared: np.ndarray  # bool (rows, cols): evidence now, none in the prior map
    cleared: np.ndarray  # bool: evidence in the prior map, free now
    robots: dict[int, tuple[float, float]]
    obstacles: list[tuple[str, float, float, float, float]]
    view: tuple[float, float, float, float]


def map_at_data(run: RunData, occ: Any, cfg: FleetConfig, times_s: Sequence[float],
                view: tuple[float, float, float, float] | None = None) -> list[MapAtData]:
    """The maps at ``times_s`` (s) with their changes against the prior map."""
    prior = np.asarray(occ.data) >= 50
    maps = replay_map(occ, cfg, run.deltas, times_s)
    out = []
    for t in sorted(times_s):
        img = maps[t]
        robots = {}
        for rid, a in run.states.items():
            k = np.searchsorted(a[:, 0], t + 1e-9, side="right") - 1
            if k >= 0:
                robots[rid] = (float(a[k, 2]), float(a[k, 3]))
        out.append(MapAtData(t, img, (img.state == 1) & ~prior, (img.state == 0) & prior, robots,
                             _present_obstacles(run, t), view or img.extent))
    return out


@dataclass
class PairDistanceData:
    """Fig. 2: D^{ij}(t) = ||p^i - p^j|| (m) for every pair, on the ticks where both states
    exist (NaN elsewhere), and the safety distance (m)."""

    t_s: np.ndarray
    pairs: dict[tuple[int, int], np.ndarray]
    safety_m: float
    minimum: tuple[tuple[int, int], float, float] | None  # (pair, t, d)


def pair_distance_data(run: RunData, safety_m: float) -> PairDistanceData:
    """Distances between every pair of robots at each tick (centre to centre)."""
    ticks = sorted({int(k) for a in run.states.values() for k in a[:, 1]})
    index = {k: i for i, k in enumerate(ticks)}
    t = np.full(len(ticks), np.nan)
    xy: dict[int, np.ndarray] = {}
    for rid, a in run.states.items():
        p = np.full((len(ticks), 2), np.nan)
        idx = np.array([index[int(k)] for k in a[:, 1]], dtype=np.int64)
        p[idx] = a[:, 2:4]
        t[idx] = a[:, 0]
        xy[rid] = p
    pairs = {}
    best = None
    ids = sorted(xy)
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            d = np.hypot(*(xy[a] - xy[b]).T)
            pairs[(a, b)] = d
            if np.isfinite(d).any():
                k = int(np.nanargmin(d))
                if best is None or d[k] < best[2]:
                    best = ((a, b), float(t[k]), float(d[k]))
    return PairDistanceData(t, pairs, safety_m, best)


@dataclass
class VelocityData:
    """Fig. 3 for one robot: commanded (t, v, w) against actual (t, v, w) and the bounds."""

    robot_id: int
    cmd: np.ndarray  # (n, 3): t s, v m/s, w rad/s
    actual: np.ndarray  # (m, 3)
    v_max: float
    w_max: float


def velocity_data(run: RunData, cfg: FleetConfig) -> list[VelocityData]:
    """Commands against actual velocities per robot."""
    out = []
    for rid in run.robot_ids:
        cmd = run.cmds.get(rid, np.zeros((0, 4)))[:, [0, 2, 3]]
        act = run.states.get(rid, np.zeros((0, 7)))[:, [0, 5, 6]]
        out.append(VelocityData(rid, cmd, act, cfg.robot.v_max_mps, cfg.robot.w_max_radps))
    return out


@dataclass
class TrackingData:
    """The distance (m) to the current way-point (each status's ``waypoint``) over time, of the
    virtual point z = p + b (cos theta, sin theta) that the controllable sets bound (see
    the notes on the virtual point) and of the centre p; and the set radii (m)."""

    errors: dict[int, np.ndarray]  # rid -> (n, 3): t s, ||z - w_curr|| m, ||p - w_curr|| m
    radii: dict[str, float]
    b_m: float


def tracking_data(run: RunData, radii: Mapping[str, float], b_m: float) -> TrackingData:
    """||z - w_curr|| and ||p - w_curr|| per status message (``b_m``: the virtual point offset)."""
    errors = {}
    for rid, a in run.statuses.items():
        zx = a[:, 2] + b_m * np.cos(a[:, 4])
        zy = a[:, 3] + b_m * np.sin(a[:, 4])
        errors[rid] = np.stack([a[:, 0], np.hypot(zx - a[:, 5], zy - a[:, 6]), np.hypot(a[:, 2] - a[:, 5],
                                                                                          a[:, 3] - a[:, 6])], 1)
    return TrackingData(errors, dict(radii), b_m)


#: Computes the controller design of a configuration (``robot_agent.design.design_controller``,
#: passed in by the command line: the log tools do not import the robot's packages).
DesignFn = Callable[[FleetConfig], Any]


def design_radii(cfg: FleetConfig, design: DesignFn | None) -> tuple[dict[str, float], str | None]:
    """The set radii of the run's controller design: r_0 (terminal), r_jn (largest set) and
    the safety tube; empty with a note when the design cannot be computed."""
    if design is None:
        return {}, "no set radii: no controller design was given"
    try:
        d = design(cfg)
    except FleetError as exc:
        return {}, f"no set radii: the design failed ({exc})"
    r0 = min(s.terminal_radius for s in d.sets)
    return {"r_0 (terminal set)": r0, "r_jn (largest set)": d.max_radius, "safety tube": d.safety.tube_m}, None


@dataclass
class TrialsData:
    """Distributions across the trials of a Monte Carlo folder (one value per trial)."""

    names: list[str]
    min_distance_m: np.ndarray
    min_clearance_m: np.ndarray
    tasks_per_hour: np.ndarray
    collisions: np.ndarray
    safety_m: float


def trials_data(summaries: Sequence[tuple[str, Mapping[str, Any]]], safety_m: float) -> TrialsData:
    """Per trial: minimum inter-robot distance, minimum clearance, completed tasks per hour of
    simulated time and the collision count (NaN where the summary lacks the value)."""
    def num(v: Any) -> float:
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan

    names, dmin, cmin, tph, col = [], [], [], [], []
    for name, s in summaries:
        names.append(name)
        dmin.append(num(s.get("min_inter_robot_distance_m")))
        cmin.append(num(s.get("min_obstacle_clearance_m")))
        sim = num(s.get("sim_time_s"))
        # a run's summary nests the tasks; a `fleet montecarlo` row is flat
        done = num(s["tasks"].get("completed")) if isinstance(s.get("tasks"), Mapping) else num(s.get("tasks_completed"))
        tph.append(done / sim * 3600.0 if sim > 0 else math.nan)
        c = s.get("collisions")
        col.append(float(sum(v for v in c.values() if isinstance(v, (int, float)))) if isinstance(c, Mapping)
                   else num(c))
    return TrialsData(names, np.array(dmin), np.array(cmin), np.array(tph), np.array(col), safety_m)


# ----------------------------------------------------------------------------- drawing


def _figure(w_in: float, h_in: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _color(rid: int, ids: Sequence[int]) -> Any:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return cmap(list(ids).index(rid) % 10 if rid in ids else rid % 10)


def _draw_map_image(ax: Any, img: MapImage, vertices_alpha: float = 0.35) -> None:
    rgb = np.ones(img.state.shape + (3,))
    rgb[img.state == -1] = (0.78, 0.78, 0.78)
    rgb[img.state == 1] = (0.0, 0.0, 0.0)
    green = np.array([0.55, 0.85, 0.55])
    rgb[img.vertices] = (1 - vertices_alpha) * rgb[img.vertices] + vertices_alpha * green
    ax.imshow(rgb, origin="lower", extent=img.extent, interpolation="nearest")


def _draw_obstacles(ax: Any, obstacles: Sequence[tuple[str, float, float, float, float]], **kw: Any) -> None:
    from matplotlib.patches import Circle, Rectangle

    style = dict(fill=False, edgecolor="tab:red", linewidth=1.5, hatch="///")
    style.update(kw)
    for kind, x, y, sx, sy in obstacles:
        if kind == "box":
            ax.add_patch(Rectangle((x - sx / 2, y - sy / 2), sx, sy, **style))
        else:
            ax.add_patch(Circle((x, y), sx, **style))


def draw_floor_map(data: FloorMapData, path: Path) -> None:
    """Fig. 1: prior map (black), G_0 (light green), trajectories, zones (triangles), obstacles."""
    x0, x1, y0, y1 = data.view
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    fig = _figure(8.0, min(max(8.0 * aspect, 4.0), 12.0) + 0.6)
    ax = fig.add_subplot(1, 1, 1)
    if data.map is not None:
        _draw_map_image(ax, data.map)
    ids = sorted(data.trajectories)
    for rid in ids:
        xy = data.trajectories[rid]
        c = _color(rid, ids)
        ax.plot(xy[:, 0], xy[:, 1], "-", color=c, linewidth=1.6, label=f"robot {rid}")
        ax.plot(xy[0, 0], xy[0, 1], "o", color=c, markersize=6)
        ax.plot(xy[-1, 0], xy[-1, 1], "s", color=c, markersize=6)
    for trail in data.walkers:
        ax.plot(trail[:, 0], trail[:, 1], ":", color="tab:purple", linewidth=1.0)
    _draw_obstacles(ax, data.obstacles)
    for name, (zx, zy) in data.zones.items():
        ax.plot(zx, zy, "^", color="tab:orange", markersize=11, markeredgecolor="black")
        ax.annotate(f"({name})", (zx, zy), textcoords="offset points", xytext=(6, 6), fontsize=10)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Floor map: prior map (black), G_0 (green), trajectories (o start, s end), zones (^), obstacles (red)",
                 fontsize=9)
    if ids:
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)


def draw_map_at(data: MapAtData, path: Path) -> None:
    """M(k) at one time: evidence (black), unknown (grey), vertices (green); evidence that
    appeared since G_0 in red, cleared in blue; robots and ground-truth obstacles."""
    x0, x1, y0, y1 = data.view
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    fig = _figure(8.0, min(max(8.0 * aspect, 4.0), 12.0) + 0.6)
    ax = fig.add_subplot(1, 1, 1)
    _draw_map_image(ax, data.map)
    overlay = np.zeros(data.map.state.shape + (4,))
    overlay[data.appeared] = (0.85, 0.1, 0.1, 1.0)
    overlay[data.cleared] = (0.1, 0.3, 0.95, 1.0)
    ax.imshow(overlay, origin="lower", extent=data.map.extent, interpolation="nearest")
    _draw_obstacles(ax, data.obstacles, hatch=None, edgecolor="tab:red", linestyle="--")
    ids = sorted(data.robots)
    for rid, (x, y) in data.robots.items():
        ax.plot(x, y, "o", color=_color(rid, ids), markersize=7, markeredgecolor="black", label=f"robot {rid}")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"M(k) at t = {data.t_s:g} s: {int(data.appeared.sum())} cells of new evidence (red), "
                 f"{int(data.cleared.sum())} prior cells cleared (blue)", fontsize=9)
    if ids:
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)


def draw_pair_distances(data: PairDistanceData, path: Path) -> None:
    """Fig. 2: D^{ij}(t) for every pair with the safety distance."""
    fig = _figure(8.0, 4.2)
    ax = fig.add_subplot(1, 1, 1)
    for (a, b), d in data.pairs.items():
        ax.plot(data.t_s, d, "-", linewidth=1.3, label=f"D^{{{a},{b}}}")
    ax.axhline(data.safety_m, color="black", linestyle="--", linewidth=1.2,
               label=f"safety distance {data.safety_m:.2f} m")
    if data.minimum is not None:
        (a, b), t, d = data.minimum
        ax.plot(t, d, "kx", markersize=9)
        ax.annotate(f"min {d:.2f} m ({a},{b}) at {t:.1f} s", (t, d), textcoords="offset points", xytext=(6, -14),
                    fontsize=8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance [m]")
    ax.set_ylim(bottom=0)
    ax.set_title("Inter-robot distances", fontsize=10)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)


def draw_velocities(data: VelocityData, path: Path) -> None:
    """Fig. 3: commanded v and w (dots) against actual velocities (dotted) and the bounds."""
    fig = _figure(8.0, 5.6)
    for i, (col, name, unit, bound) in enumerate(((1, "v", "m/s", data.v_max), (2, "\\omega", "rad/s", data.w_max))):
        ax = fig.add_subplot(2, 1, i + 1)
        ax.plot(data.cmd[:, 0], data.cmd[:, col], ".", color="tab:blue", markersize=3,
                label=f"command ${name}^{{{data.robot_id}}}$")
        ax.plot(data.actual[:, 0], data.actual[:, col], ":", color="tab:orange", linewidth=1.5,
                label=f"actual $\\bar{{{name}}}^{{{data.robot_id}}}$")
        for s in (1, -1):
            ax.axhline(s * bound, color="black", linewidth=1.2)
        ax.set_ylabel(f"${name}$ [{unit}]")
        seen = [np.abs(a[:, col]).max() for a in (data.cmd, data.actual) if len(a)]
        lim = max([1.15 * bound] + [1.05 * v for v in seen])  # the disturbance may carry the actual beyond the bound
        ax.set_ylim(-lim, lim)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("t [s]")
    fig.suptitle(f"Robot {data.robot_id}: commands, actual velocities and the bounds |v_max|, |w_max|", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)


def draw_tracking(data: TrackingData, path: Path) -> None:
    """Distance to the current way-point per robot, with the set radii."""
    fig = _figure(8.0, 4.2)
    ax = fig.add_subplot(1, 1, 1)
    ids = sorted(data.errors)
    for rid in ids:
        e = data.errors[rid]
        c = _color(rid, ids)
        ax.plot(e[:, 0], e[:, 1], "-", linewidth=1.1, color=c, label=f"robot {rid}: virtual point z")
        ax.plot(e[:, 0], e[:, 2], ":", linewidth=0.9, color=c, label=f"robot {rid}: centre p")
    styles = ["--", "-.", ":"]
    for i, (name, r) in enumerate(data.radii.items()):
        ax.axhline(r, color="black", linestyle=styles[i % 3], linewidth=1.1, label=f"{name} {r * 100:.1f} cm")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance to w_curr [m]")
    ax.set_ylim(bottom=0)
    ax.set_title(f"Tracking error to the current way-point (z = p + b (cos, sin), b = {data.b_m:g} m)", fontsize=10)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)


def draw_trials(data: TrialsData, path: Path) -> None:
    """Histograms across trials: minimum inter-robot distance, tasks per hour, minimum clearance."""
    fig = _figure(11.0, 3.8)
    panels = ((data.min_distance_m, "min inter-robot distance [m]", data.safety_m),
              (data.tasks_per_hour, "tasks completed per hour", None),
              (data.min_clearance_m, "min obstacle clearance [m]", 0.0))
    for i, (values, label, line) in enumerate(panels):
        ax = fig.add_subplot(1, 3, i + 1)
        v = values[np.isfinite(values)]
        if v.size:
            ax.hist(v, bins=min(20, max(5, v.size // 3)), color="tab:blue", alpha=0.8, edgecolor="tab:blue")
            # every trial as a tick on the axis: with few trials the bars alone are slivers
            ax.plot(v, np.zeros_like(v), "|", color="black", markersize=14, markeredgewidth=1.5, clip_on=False)
        if line is not None:
            ax.axvline(line, color="black", linestyle="--", linewidth=1.1)
        ax.set_xlabel(label)
        ax.set_ylabel("trials")
        ax.grid(alpha=0.3)
        if v.size:
            ax.set_title(f"min {v.min():.3g}, median {np.median(v):.3g}, max {v.max():.3g}", fontsize=8)
    fig.suptitle(f"{len(data.names)} trials, {int(np.nansum(data.collisions))} collisions in all", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)


# ----------------------------------------------------------------------------- the page


def _flatten(d: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        if isinstance(v, Mapping):
            out += _flatten(v, f"{prefix}{k}.")
        else:
            out.append((f"{prefix}{k}", v))
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "—" if v is None else str(v)


def index_html(title: str, sections: Sequence[tuple[str, Sequence[str]]], metrics: Mapping[str, Any] | None,
               notes: Sequence[str], links: Sequence[tuple[str, str]] = ()) -> str:
    """One page: notes, the metrics as a table, then each section's figures (relative links)."""
    parts = ["<!doctype html>", "<html><head><meta charset='utf-8'>", f"<title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;margin:1.5em;max-width:1100px}"
             "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 8px;text-align:left}"
             "img{max-width:100%;border:1px solid #ddd;margin:0.5em 0}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>"]
    if notes:
        parts.append("<ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>")
    if links:
        parts.append("<p>" + " · ".join(f"<a href='{html.escape(h)}'>{html.escape(t)}</a>" for t, h in links) + "</p>")
    if metrics:
        parts.append("<h2>Metrics</h2><table><tr><th>metric</th><th>value</th></tr>")
        parts += [f"<tr><td>{html.escape(k)}</td><td>{html.escape(_fmt(v))}</td></tr>" for k, v in _flatten(metrics)]
        parts.append("</table>")
    for heading, images in sections:
        if not images:
            continue
        parts.append(f"<h2>{html.escape(heading)}</h2>")
        parts += [f"<p><img src='{html.escape(name)}' alt='{html.escape(name)}'></p>" for name in images]
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


# ----------------------------------------------------------------------------- the report


@dataclass
class ReportResult:
    """What :func:`write_report` wrote: PNG names (relative to the folder), notes for the
    user, the metrics, and the LogError that cut the log short (``None`` if it did not)."""

    figures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    error: LogError | None = None


def safety_distance(cfg: FleetConfig) -> float:
    """The distance (m) below which two robots' footprint disks overlap: 2 x footprint radius."""
    return 2.0 * cfg.robot.footprint_radius_m


def report_run(mcap: Path, out: Path, at_s: Sequence[float] = (), map_yaml: Path | None = None,
               design: DesignFn | None = None, title: str | None = None,
               config: FleetConfig | None = None) -> ReportResult:
    """Every figure of one run, ``metrics.json`` and ``index.html`` into ``out``."""
    from fleet.logs.reader import iter_messages, read_metadata
    from fleet.logs.summary import summarize

    result = ReportResult()
    meta = read_metadata(mcap)
    rec = meta.get("fleet", {})
    cfg = run_config(rec, config, str(mcap))
    info = scenario_info(rec)
    occ, note = find_prior_map(rec, mcap, map_yaml)
    if note:
        result.notes.append(note)
    collector = Collector(log_namespace(meta))
    errors: list[LogError] = []

    def tee() -> Iterator[LogMessage]:
        for m in until_damage(iter_messages(mcap), errors):
            collector.add(m)
            yield m

    metrics = summarize(tee(), meta, occ)
    run = collector.result()
    if errors:
        result.error = errors[0]
        result.notes.append(f"the log is damaged; everything before the damage is shown: {errors[0].one_line()}")
    out.mkdir(parents=True, exist_ok=True)
    result.metrics = metrics
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")

    sections: list[tuple[str, list[str]]] = []
    floor = floor_map_data(run, occ, cfg, info.zones)
    draw_floor_map(floor, out / "floor_map.png")
    sections.append(("Floor map (Fig. 1)", ["floor_map.png"]))
    if at_s:
        if occ is None:
            result.notes.append("no prior map, so no map at --at times")
        else:
            names = []
            for d in map_at_data(run, occ, cfg, at_s, floor.view):
                name = f"map_at_{d.t_s:g}s.png"
                draw_map_at(d, out / name)
                names.append(name)
            sections.append(("The map at chosen times", names))
    if occ is not None:
        ok, msg = check_map_hash(occ, cfg, run.deltas)
        if ok is not None:
            result.notes.append(msg)
    pairs = pair_distance_data(run, safety_distance(cfg))
    if pairs.pairs:
        draw_pair_distances(pairs, out / "distances.png")
        sections.append(("Inter-robot distances (Fig. 2)", ["distances.png"]))
    vel_names = []
    for v in velocity_data(run, cfg):
        name = f"velocities_robot_{v.robot_id}.png"
        draw_velocities(v, out / name)
        vel_names.append(name)
    sections.append(("Commands and actual velocities (Fig. 3)", vel_names))
    radii, rnote = design_radii(cfg, design)
    if rnote:
        result.notes.append(rnote)
    track = tracking_data(run, radii, cfg.controller.b_m)
    if track.errors:
        draw_tracking(track, out / "tracking.png")
        sections.append(("Tracking error", ["tracking.png"]))
    if run.undecodable:
        result.notes.append(f"{run.undecodable} messages could not be decoded and were left out")
    result.figures = [n for _, names in sections for n in names]
    page_title = title or f"Run report: {info.name or mcap.stem} ({mcap.name})"
    (out / "index.html").write_text(index_html(page_title, sections, metrics, result.notes))
    return result


def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LogError("no such file", file=str(path)) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LogError(f"not a readable JSON summary: {exc}", file=str(path)) from None


def trial_folders(folder: Path, top: Mapping[str, Any]) -> list[tuple[str, Path, dict[str, Any]]]:
    """The trials of a Monte Carlo folder: (name, folder, summary). Entries of ``trials`` may be
    folder names, or dicts naming their folder (``dir``, ``path`` or ``folder``) with or
    without the trial's summary; without a usable list, every subfolder holding a
    ``summary.json`` is a trial."""
    out: list[tuple[str, Path, dict[str, Any]]] = []
    trials = top.get("trials")
    if isinstance(trials, list):
        for i, entry in enumerate(trials):
            sub: str | None = None
            summary: dict[str, Any] | None = None
            if isinstance(entry, str):
                sub = entry
            elif isinstance(entry, Mapping):
                for k in ("dir", "path", "folder", "name"):
                    if isinstance(entry.get(k), str):
                        sub = entry[k]
                        break
                if "min_inter_robot_distance_m" in entry:
                    summary = dict(entry)  # a `fleet montecarlo` row: flat, a fallback
                if sub is None and "seed" in entry:
                    sub = f"trial_{entry['seed']}"
            d = (folder / sub) if sub else None
            if d is not None and (d / "summary.json").is_file():
                # the trial's own summary is the exact one; the row is a copy (flattened)
                loaded = _load_json(d / "summary.json")
                if isinstance(loaded, dict):
                    summary = loaded
            if summary is not None:
                out.append((sub or f"trial {i}", d if d is not None else folder, summary))
    if not out:
        for d in sorted(p for p in folder.iterdir() if p.is_dir() and (p / "summary.json").is_file()):
            loaded = _load_json(d / "summary.json")
            if isinstance(loaded, dict):
                out.append((d.name, d, loaded))
    return out


def report_trials(folder: Path, out: Path, at_s: Sequence[float] = (), map_yaml: Path | None = None,
                  design: DesignFn | None = None, config: FleetConfig | None = None) -> ReportResult:
    """A Monte Carlo folder: the distributions across trials, and the full report of the
    trial that came closest (smallest minimum inter-robot distance) in ``out/worst_trial``."""
    top = _load_json(folder / "summary.json")
    if not isinstance(top, Mapping):
        raise LogError("expected a JSON object", file=str(folder / "summary.json"))
    trials = trial_folders(folder, top)
    if not trials:
        raise LogError("no trials: neither a 'trials' list nor subfolders with summary.json",
                       file=str(folder / "summary.json"))
    result = ReportResult()
    out.mkdir(parents=True, exist_ok=True)
    cfg = config or FleetConfig()
    first_log = next((d / "run.mcap" for _, d, _ in trials if (d / "run.mcap").is_file()), None)
    if first_log is not None:
        from fleet.logs.reader import read_metadata

        cfg = run_config(read_metadata(first_log).get("fleet", {}), config, str(first_log))
    data = trials_data([(n, s) for n, _, s in trials], safety_distance(cfg))
    draw_trials(data, out / "trials.png")
    result.figures.append("trials.png")
    table = {n: {"min_inter_robot_distance_m": float(d), "min_obstacle_clearance_m": float(c),
                 "tasks_per_hour": float(t), "collisions": float(k)}
             for n, d, c, t, k in zip(data.names, data.min_distance_m, data.min_clearance_m, data.tasks_per_hour,
                                      data.collisions)}
    finite = np.where(np.isfinite(data.min_distance_m), data.min_distance_m, np.inf)
    worst = int(np.argmin(finite)) if len(finite) else 0
    metrics = {"trials": len(trials), "collisions": float(np.nansum(data.collisions)),
               "min_inter_robot_distance_m": float(np.nanmin(data.min_distance_m)) if np.isfinite(
                   data.min_distance_m).any() else None,
               "median_tasks_per_hour": float(np.nanmedian(data.tasks_per_hour)) if np.isfinite(
                   data.tasks_per_hour).any() else None,
               "per_trial": table}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str) + "\n")
    result.metrics = metrics
    links: list[tuple[str, str]] = []
    name, d, _ = trials[worst]
    if (d / "run.mcap").is_file():
        sub = report_run(d / "run.mcap", out / "worst_trial", at_s, map_yaml, design, title=f"Closest trial: {name}",
                         config=config)
        result.notes += [f"worst trial {name}: {n}" for n in sub.notes]
        result.figures += [f"worst_trial/{f}" for f in sub.figures]
        links.append((f"the closest trial ({name}) in full", "worst_trial/index.html"))
        if sub.error is not None:
            result.error = sub.error
    shown = {k: v for k, v in metrics.items() if k != "per_trial"}
    (out / "index.html").write_text(index_html(f"Monte Carlo report: {folder.name}", [("Across trials", ["trials.png"])],
                                               shown, result.notes, links))
    return result


def is_trials_folder(path: Path) -> bool:
    """A folder whose ``summary.json`` holds a ``trials`` list."""
    p = path / "summary.json"
    if not p.is_file():
        return False
    try:
        top = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(top, dict) and isinstance(top.get("trials"), list)


def write_report(path: Path, out: Path, at_s: Sequence[float] = (), map_yaml: Path | None = None,
                 design: DesignFn | None = None, config: FleetConfig | None = None) -> ReportResult:
    """``fleet report``: a run's MCAP file, a run folder (``run.mcap`` inside), or a Monte
    Carlo folder. Raises :class:`LogError` for a path that is none of these."""
    path = Path(path)
    for t in at_s:
        if not math.isfinite(t) or t < 0:
            raise LogError(f"must be a simulated time >= 0, got {t}", field="--at")
    if path.is_dir():
        if is_trials_folder(path):
            return report_trials(path, out, at_s, map_yaml, design, config)
        if (path / "run.mcap").is_file():
            return report_run(path / "run.mcap", out, at_s, map_yaml, design, config=config)
        raise LogError("neither a run folder (run.mcap) nor a Monte Carlo folder (summary.json with 'trials')",
                       file=str(path))
    return report_run(path, out, at_s, map_yaml, design, config=config)

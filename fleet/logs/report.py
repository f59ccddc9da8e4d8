"""``fleet report``: the figures of a run (the paper's Fig. 1 to 3 and more) from its MCAP log.

Three layers, so that the numbers can be tested without looking at pictures:

* :class:`Collector` decodes the messages a figure needs in one pass (and hands every
  message on to :func:`fleet.logs.summary.summarize`, so ``metrics.json`` is the run summary);
* the ``*_data`` functions are pure: decoded run in, plain arrays out (times in simulated
  seconds, positions in metres, velocities in m/s and rad/s);
* the ``draw_*`` functions turn one figure's data into a PNG, PDF or SVG file (the path's
  suffix says which) with matplotlib's canvases (no screen, no pyplot state). matplotlib is
  the ``[report]`` extra: it is imported only when a figure is drawn.

:func:`write_report` is the file wrapper: it reads the log, finds the prior map, writes the
figures, ``metrics.json`` and ``index.html`` into a folder. A Monte Carlo folder (a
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
from fleet.extras import require_extra
from fleet.logs.reader import LogMessage, iter_messages, read_metadata, recorded_counts, until_damage
from fleet.logs.run_info import (
    find_prior_map,
    initial_graph,
    log_namespace,
    run_config,
    scenario_info,
)
from fleet.messages import (
    Clock,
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
from fleet.logs.summary import summarize
from fleet.mapio import grid_units_to_world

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


#: The robots' states come as rows of the clock (and as messages of their own in older logs).
_WANTED: tuple[type[Message], ...] = (Clock, RobotState, Command, RobotStatus, PathMsg, Obstacles, MapDelta, Collision)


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
        if isinstance(msg, Clock):
            for st in msg.robot_states():
                self._states.setdefault(st.robot_id, []).append((st.stamp, st.tick, st.x, st.y, st.theta, st.v, st.w))
        elif isinstance(msg, RobotState):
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
    collector = Collector(namespace)
    for m in messages:
        collector.add(m)
    return collector.result()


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
    ``vertices`` bool; world placement ``origin_xy_m`` (m), ``resolution_m`` (m) and
    ``yaw_rad``, the grid's rotation about its origin (a rotated map, docs/grid.md)."""

    state: np.ndarray
    vertices: np.ndarray
    origin_xy_m: tuple[float, float]
    resolution_m: float
    yaw_rad: float = 0.0

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """The image's extent in its own (unrotated) axes, for ``imshow`` with :meth:`transform`."""
        rows, cols = self.state.shape
        ox, oy = self.origin_xy_m
        return (ox, ox + cols * self.resolution_m, oy, oy + rows * self.resolution_m)

    def to_world(self, uv: np.ndarray) -> np.ndarray:
        """Points (n, 2) in cell units (col, row) -> world (m)."""
        return grid_units_to_world(np.asarray(uv, dtype=np.float64).reshape(-1, 2), self.origin_xy_m,
                                   self.resolution_m, self.yaw_rad)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """x0, x1, y0, y1 (m): the world bounding box of the (possibly rotated) map."""
        rows, cols = self.state.shape
        corners = self.to_world(np.array([[0, 0], [cols, 0], [0, rows], [cols, rows]]))
        return (float(corners[:, 0].min()), float(corners[:, 0].max()), float(corners[:, 1].min()), float(corners[:, 1].max()))

    def transform(self, ax: Any) -> Any:
        """The data transform that places the image in the world: a rotation about the origin."""
        if self.yaw_rad == 0.0:
            return ax.transData
        from matplotlib.transforms import Affine2D

        return Affine2D().rotate_around(self.origin_xy_m[0], self.origin_xy_m[1], self.yaw_rad) + ax.transData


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
    """Corners (4, 2) (m, world) of the bounding box (in the map's axes) of the map's known cells."""
    rows, cols = np.nonzero(img.state >= 0)
    if rows.size == 0:
        return np.zeros((0, 2))
    c0, c1, r0, r1 = cols.min(), cols.max() + 1, rows.min(), rows.max() + 1
    return img.to_world(np.array([[c0, r0], [c1, r0], [c0, r1], [c1, r1]]))


def floor_map_data(run: RunData, occ: Any | None, cfg: FleetConfig, zones: Mapping[str, tuple[float, float]]
                   ) -> FloorMapData:
    """The data of the floor map figure (the paper's Fig. 1)."""
    img = None
    if occ is not None:
        g0 = initial_graph(occ, cfg)
        data = np.asarray(occ.data)
        state = np.where(data < 0, -1, np.where(data >= 50, 1, 0)).astype(np.int8)
        img = MapImage(state, g0.vertices.copy(), occ.origin_xy_m, occ.resolution_m, float(getattr(occ, "yaw_rad", 0.0)))
    traj = {rid: a[:, 2:4].copy() for rid, a in run.states.items()}
    obstacles = _present_obstacles(run)
    walkers = _walker_trails(run)
    zone_pts = np.array(list(zones.values())).reshape(-1, 2)
    pts = [*traj.values(), zone_pts, *walkers, np.array([(o[1], o[2]) for o in obstacles]).reshape(-1, 2)]
    if img is not None:
        pts.append(_known_box(img))
    return FloorMapData(img, traj, dict(zones), obstacles, walkers, _view(pts, img.bounds if img else None))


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
        out[t] = MapImage(state, vert.reshape(shape).copy(), g0.origin_xy_m, g0.resolution_m, g0.yaw_rad)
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
                             _present_obstacles(run, t), view or img.bounds))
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
class Binned:
    """Samples summarised per time bin: bin centres ``t_s`` (s) and, per bin, the mean, the
    smallest and the largest sample (NaN where a bin holds none)."""

    t_s: np.ndarray
    mean: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def nice_bin_s(duration_s: float, step_s: float, bins: int = 80) -> float:
    """A round bin width (1, 2 or 5 x 10^k s) giving about ``bins`` bins over ``duration_s``
    (s), never narrower than one sample period ``step_s`` (s)."""
    raw = max(duration_s / max(bins, 1), step_s, 1e-9)
    k = math.floor(math.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        width = m * 10.0**k
        if width >= raw * (1 - 1e-9):
            return float(width)
    return float(raw)  # not reached: 10 x 10^k >= raw


def bin_series(t_s: np.ndarray, y: np.ndarray, bin_s: float, t0_s: float = 0.0) -> Binned:
    """Mean, min and max of ``y`` in consecutive bins of ``bin_s`` seconds from ``t0_s``
    (pure; NaN samples are ignored, empty bins are NaN)."""
    t = np.asarray(t_s, np.float64)
    v = np.asarray(y, np.float64)
    ok = np.isfinite(t) & np.isfinite(v)
    t, v = t[ok], v[ok]
    if t.size == 0 or not bin_s > 0:
        empty = np.zeros(0)
        return Binned(empty, empty, empty, empty)
    idx = np.floor((t - t0_s) / bin_s + 1e-9).astype(np.int64)
    idx -= min(int(idx.min()), 0)
    n = int(idx.max()) + 1
    count = np.bincount(idx, minlength=n).astype(np.float64)
    total = np.bincount(idx, weights=v, minlength=n)
    lo = np.full(n, np.inf)
    hi = np.full(n, -np.inf)
    np.minimum.at(lo, idx, v)
    np.maximum.at(hi, idx, v)
    empty = count == 0
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(empty, np.nan, total / np.where(empty, 1.0, count))
    lo[empty] = np.nan
    hi[empty] = np.nan
    centres = t0_s + (np.arange(n) + 0.5) * bin_s
    return Binned(centres, mean, lo, hi)


@dataclass
class VelocityData:
    """Fig. 3 for one robot: commanded (t, v, w) against actual (t, v, w) and the bounds.

    ``v_max``/``w_max`` bound the commands (the input set U); the disturbance d_v, d_w of (4)
    scales what the robot does by up to 1 + eps, so the actual velocities may reach
    :attr:`v_actual_max` and :attr:`w_actual_max`. ``w_cmd_bins``/``w_act_bins``: omega per
    ``bin_s`` seconds (10 Hz samples over minutes are unreadable as dots).
    """

    robot_id: int
    cmd: np.ndarray  # (n, 3): t s, v m/s, w rad/s
    actual: np.ndarray  # (m, 3)
    v_max: float
    w_max: float
    eps_v: float = 0.0
    eps_w: float = 0.0
    bin_s: float = 1.0
    w_cmd_bins: Binned | None = None
    w_act_bins: Binned | None = None

    @property
    def v_actual_max(self) -> float:
        """(1 + eps_v) v_max (m/s): the largest actual speed the disturbance allows."""
        return (1.0 + self.eps_v) * self.v_max

    @property
    def w_actual_max(self) -> float:
        """(1 + eps_w) w_max (rad/s)."""
        return (1.0 + self.eps_w) * self.w_max


def velocity_data(run: RunData, cfg: FleetConfig, bins: int = 80) -> list[VelocityData]:
    """Commands against actual velocities per robot, omega also binned (about ``bins`` bins)."""
    bin_s = nice_bin_s(run.end_s, cfg.controller.sample_time_s, bins)
    out = []
    for rid in run.robot_ids:
        cmd = run.cmds.get(rid, np.zeros((0, 4)))[:, [0, 2, 3]]
        act = run.states.get(rid, np.zeros((0, 7)))[:, [0, 5, 6]]
        out.append(VelocityData(rid, cmd, act, cfg.robot.v_max_mps, cfg.robot.w_max_radps,
                                cfg.disturbance.eps_v, cfg.disturbance.eps_w, bin_s,
                                bin_series(cmd[:, 0], cmd[:, 2], bin_s), bin_series(act[:, 0], act[:, 2], bin_s)))
    return out


@dataclass
class TrackingData:
    """The distance (m) to the current way-point w_curr (each status's ``waypoint``) over time,
    of the virtual point z = p + b (cos theta, sin theta), which the controllable sets and
    the tube bound (||z - w_curr|| <= tube), and of the centre p, which the body is drawn
    around (||p - w_curr|| <= tube + b); the set radii (m) and the tube (m, ``None`` without
    a design). ``z_bins``/``p_bins``: the same per ``bin_s`` seconds."""

    errors: dict[int, np.ndarray]  # rid -> (n, 3): t s, ||z - w_curr|| m, ||p - w_curr|| m
    radii: dict[str, float]  # "r_0", "r_jn" (any others are drawn too)
    b_m: float
    tube_m: float | None = None
    bin_s: float = 1.0
    z_bins: dict[int, Binned] = field(default_factory=dict)
    p_bins: dict[int, Binned] = field(default_factory=dict)


def tracking_data(run: RunData, radii: Mapping[str, float], b_m: float, bin_s: float | None = None,
                  bins: int = 80) -> TrackingData:
    """||z - w_curr|| and ||p - w_curr|| per status message (``b_m``: the virtual point
    offset, m). ``radii["tube"]``, when given, is the tube; the others are set radii."""
    errors = {}
    for rid, a in run.statuses.items():
        zx = a[:, 2] + b_m * np.cos(a[:, 4])
        zy = a[:, 3] + b_m * np.sin(a[:, 4])
        errors[rid] = np.stack([a[:, 0], np.hypot(zx - a[:, 5], zy - a[:, 6]), np.hypot(a[:, 2] - a[:, 5],
                                                                                          a[:, 3] - a[:, 6])], 1)
    if bin_s is None:
        end = max((float(e[-1, 0]) for e in errors.values() if len(e)), default=0.0)
        bin_s = nice_bin_s(end, 1e-3, bins)
    rest = {k: float(v) for k, v in radii.items() if k != "tube"}
    tube = float(radii["tube"]) if "tube" in radii else None
    return TrackingData(errors, rest, b_m, tube, bin_s,
                        {r: bin_series(e[:, 0], e[:, 1], bin_s) for r, e in errors.items()},
                        {r: bin_series(e[:, 0], e[:, 2], bin_s) for r, e in errors.items()})


#: Computes the controller design of a configuration (``robot_agent.design.design_controller``,
#: passed in by the command line: the log tools do not import the robot's packages).
DesignFn = Callable[[FleetConfig], Any]


def design_radii(cfg: FleetConfig, design: DesignFn | None) -> tuple[dict[str, float], str | None]:
    """The set radii of the run's controller design (m): ``r_0`` (the smallest terminal set),
    ``r_jn`` (the largest set) and ``tube`` (the safety tube that bounds ||z - w_curr||);
    empty with a note when the design cannot be computed."""
    if design is None:
        return {}, "no set radii: no controller design was given"
    try:
        d = design(cfg)
    except FleetError as exc:
        return {}, f"no set radii: the design failed ({exc})"
    r0 = min(s.terminal_radius for s in d.sets)
    return {"r_0": r0, "r_jn": d.max_radius, "tube": d.safety.tube_m}, None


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
        collisions = s.get("collisions")
        col.append(float(sum(v for v in collisions.values() if isinstance(v, (int, float)))) if isinstance(collisions, Mapping)
                   else num(collisions))
    return TrialsData(names, np.array(dmin), np.array(cmin), np.array(tph), np.array(col), safety_m)


@dataclass
class TaskTimelineData:
    """Per robot, each task from its assignment to its outcome (s), from the summary's
    ``task_log`` (so the figure and ``summary.json`` give the same numbers)."""

    robot_ids: list[int]
    #: (robot, task id, zone, assigned s, ended s or None, outcome, arrival distance m or None)
    bars: list[tuple[int, int, str, float, float | None, str, float | None]]
    end_s: float
    counts: dict[str, int]
    tolerance_m: float | None


def task_timeline_data(metrics: Mapping[str, Any]) -> TaskTimelineData:
    """The task timeline of a run summary (:func:`fleet.logs.summary.summarize`)."""
    log = metrics.get("task_log") or []
    bars = [(int(t["robot"]), int(t["task_id"]), str(t["zone"]), float(t["assigned_s"]),
             None if t.get("arrived_s") is None else float(t["arrived_s"]), str(t["outcome"]),
             None if t.get("arrival_distance_m") is None else float(t["arrival_distance_m"])) for t in log]
    tasks = metrics.get("tasks") if isinstance(metrics.get("tasks"), Mapping) else {}
    counts = {k: int(tasks[k]) for k in ("assigned", "completed", "failed", "in_progress") if isinstance(tasks.get(k), int)}
    sim = metrics.get("sim_time_s")
    end = float(sim) if isinstance(sim, (int, float)) else max([b[4] or b[3] for b in bars], default=0.0)
    return TaskTimelineData(sorted({b[0] for b in bars}), bars, end, counts, tasks.get("arrival_tolerance_m"))


#: Bar colour of each task outcome.
OUTCOME_COLORS = {"completed": "tab:green", "missed": "tab:red", "unreachable": "tab:orange",
                  "abandoned": "tab:gray", "in_progress": "tab:blue"}


# ----------------------------------------------------------------------------- drawing

#: The figure formats ``fleet report`` writes (``--format``); matplotlib draws each without a screen.
FORMATS = ("png", "pdf", "svg")
#: Dots per inch of a PNG figure (and of the raster parts of a PDF or SVG), ``--dpi``.
DEFAULT_DPI = 150.0
#: A PDF figure gets a PNG preview beside it for the HTML page, at most this dense.
PREVIEW_DPI = 100.0
#: The extra that brings matplotlib (pyproject.toml).
REPORT_EXTRA = "report"


def require_matplotlib(what: str = "fleet report") -> None:
    """Raise :class:`~fleet.errors.MissingExtraError` (one line) when matplotlib is not installed."""
    require_extra("matplotlib", REPORT_EXTRA, what)


def _figure(w_in: float, h_in: float, dpi: float = DEFAULT_DPI) -> Any:
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # constrained layout makes room for the legends drawn outside the axes
    fig = Figure(figsize=(w_in, h_in), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def preview_path(path: Path) -> Path | None:
    """The PNG preview written beside a PDF figure (browsers do not show a PDF in ``<img>``);
    ``None`` for PNG and SVG, which the page shows as they are."""
    return path.with_suffix(".png") if path.suffix.lower() == ".pdf" else None


def _save(fig: Any, path: Path, dpi: float) -> None:
    """Write ``fig`` in the format of ``path``'s suffix (and a PDF's preview); no creation
    date in PDF and SVG, so the same log gives the same files."""
    from matplotlib import rc_context

    suffix = path.suffix.lower().lstrip(".")
    meta: dict[str, Any] = {"pdf": {"CreationDate": None}, "svg": {"Date": None}}.get(suffix, {})
    # SVG element ids are random unless salted
    with rc_context({"svg.hashsalt": "fleet-report"}):
        fig.savefig(path, dpi=dpi, metadata=meta or None)
    prev = preview_path(path)
    if prev is not None:
        fig.savefig(prev, dpi=min(dpi, PREVIEW_DPI))


def _color(rid: int, ids: Sequence[int]) -> Any:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return cmap(list(ids).index(rid) % 10 if rid in ids else rid % 10)


def _legend_right(ax: Any, ncol: int = 1) -> None:
    """The axes' legend outside them, on the right: dense plots have no empty corner."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=8, ncol=ncol)


def _legend_below(fig: Any, handles: Sequence[Any], ncol: int) -> None:
    """One legend under the axes (maps fill their axes)."""
    if handles:
        fig.legend(handles=list(handles), loc="outside lower center", ncol=max(1, ncol), fontsize=8, frameon=False)


def _cm(m: float) -> str:
    return f"{m * 100:.2f} cm"


def _draw_map_image(ax: Any, img: MapImage, vertices_alpha: float = 0.35) -> None:
    rgb = np.ones(img.state.shape + (3,))
    rgb[img.state == -1] = _RGB_UNKNOWN
    rgb[img.state == 1] = _RGB_OCC
    green = np.array(_RGB_VERTEX)
    rgb[img.vertices] = (1 - vertices_alpha) * rgb[img.vertices] + vertices_alpha * green
    ax.imshow(rgb, origin="lower", extent=img.extent, interpolation="nearest", transform=img.transform(ax))


_RGB_OCC = (0.0, 0.0, 0.0)
_RGB_UNKNOWN = (0.78, 0.78, 0.78)
_RGB_VERTEX = (0.55, 0.85, 0.55)
_OBSTACLE_STYLE: dict[str, Any] = dict(fill=False, edgecolor="tab:red", linewidth=1.5, hatch="///")


def _map_handles(img: MapImage | None, vertices_label: str = "vertices (free cells)",
                 vertices_alpha: float = 0.35) -> list[Any]:
    """Legend entries for the cell colours of :func:`_draw_map_image` that the map shows."""
    from matplotlib.patches import Patch

    if img is None:
        return []
    green = tuple((1 - vertices_alpha) * 1.0 + vertices_alpha * channel for channel in _RGB_VERTEX)
    out = [Patch(facecolor=_RGB_OCC, label="evidence (occupied)")]
    if img.vertices.any():
        out.append(Patch(facecolor=green, edgecolor="0.6", label=vertices_label))
    if ((img.state == 0) & ~img.vertices).any():
        out.append(Patch(facecolor="white", edgecolor="0.6", label="free, not a vertex (inflation)"))
    if (img.state == -1).any():
        out.append(Patch(facecolor=_RGB_UNKNOWN, label="unknown"))
    return out


def _draw_obstacles(ax: Any, obstacles: Sequence[tuple[str, float, float, float, float]], **kw: Any) -> None:
    from matplotlib.patches import Circle, Rectangle

    style = dict(_OBSTACLE_STYLE)
    style.update(kw)
    for kind, x, y, sx, sy in obstacles:
        if kind == "box":
            ax.add_patch(Rectangle((x - sx / 2, y - sy / 2), sx, sy, **style))
        else:
            ax.add_patch(Circle((x, y), sx, **style))


def _map_figure(view: tuple[float, float, float, float], dpi: float, legend_rows: int) -> tuple[Any, Any]:
    x0, x1, y0, y1 = view
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    fig = _figure(8.0, min(max(7.2 * aspect, 4.0), 12.0) + 0.5 + 0.22 * legend_rows, dpi)
    ax = fig.add_subplot(1, 1, 1)
    return fig, ax


def draw_floor_map(data: FloorMapData, path: Path, dpi: float = DEFAULT_DPI) -> None:
    """Fig. 1: prior map (black), G_0 (light green), trajectories, zones (triangles), obstacles;
    the legend under the map."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    ids = sorted(data.trajectories)
    handles = _map_handles(data.map, "$G_0$ vertices (free cells)")
    for rid in ids:
        handles.append(Line2D([], [], color=_color(rid, ids), linewidth=1.6, label=f"robot {rid}"))
    if ids:
        handles += [Line2D([], [], color="0.3", marker="o", linestyle="none", label="start"),
                    Line2D([], [], color="0.3", marker="s", linestyle="none", label="end")]
    if data.zones:
        handles.append(Line2D([], [], color="tab:orange", marker="^", markersize=9, markeredgecolor="black",
                              linestyle="none", label="zone"))
    if data.obstacles:
        handles.append(Patch(**_OBSTACLE_STYLE, label="obstacle (ground truth)"))
    if data.walkers:
        handles.append(Line2D([], [], color="tab:purple", linestyle=":", label="walker"))
    ncol = min(len(handles), 5)
    fig, ax = _map_figure(data.view, dpi, -(-len(handles) // max(ncol, 1)))
    if data.map is not None:
        _draw_map_image(ax, data.map)
    for rid in ids:
        xy = data.trajectories[rid]
        color = _color(rid, ids)
        ax.plot(xy[:, 0], xy[:, 1], "-", color=color, linewidth=1.6)
        ax.plot(xy[0, 0], xy[0, 1], "o", color=color, markersize=6)
        ax.plot(xy[-1, 0], xy[-1, 1], "s", color=color, markersize=6)
    for trail in data.walkers:
        ax.plot(trail[:, 0], trail[:, 1], ":", color="tab:purple", linewidth=1.0)
    _draw_obstacles(ax, data.obstacles)
    for name, (zx, zy) in data.zones.items():
        ax.plot(zx, zy, "^", color="tab:orange", markersize=11, markeredgecolor="black")
        ax.annotate(f"({name})", (zx, zy), textcoords="offset points", xytext=(6, 6), fontsize=10)
    x0, x1, y0, y1 = data.view
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("$x$ [m]")
    ax.set_ylabel("$y$ [m]")
    ax.set_title("Floor map: prior map, $G_0$ and the trajectories", fontsize=10)
    _legend_below(fig, handles, ncol)
    _save(fig, path, dpi)


def draw_map_at(data: MapAtData, path: Path, dpi: float = DEFAULT_DPI) -> None:
    """M(k) at one time: evidence (black), unknown (grey), vertices (green); evidence that
    appeared since G_0 in red, cleared in blue; robots and ground-truth obstacles."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    ids = sorted(data.robots)
    handles = _map_handles(data.map)
    handles += [Patch(facecolor=(0.85, 0.1, 0.1), label=f"new evidence since $G_0$ ({int(data.appeared.sum())} cells)"),
                Patch(facecolor=(0.1, 0.3, 0.95), label=f"prior evidence cleared ({int(data.cleared.sum())} cells)")]
    if data.obstacles:
        handles.append(Patch(fill=False, edgecolor="tab:red", linestyle="--", linewidth=1.5,
                             label="obstacle (ground truth)"))
    handles += [Line2D([], [], color=_color(rid, ids), marker="o", markeredgecolor="black", linestyle="none",
                       label=f"robot {rid}") for rid in ids]
    ncol = min(len(handles), 4)
    fig, ax = _map_figure(data.view, dpi, -(-len(handles) // max(ncol, 1)))
    _draw_map_image(ax, data.map)
    overlay = np.zeros(data.map.state.shape + (4,))
    overlay[data.appeared] = (0.85, 0.1, 0.1, 1.0)
    overlay[data.cleared] = (0.1, 0.3, 0.95, 1.0)
    ax.imshow(overlay, origin="lower", extent=data.map.extent, interpolation="nearest",
              transform=data.map.transform(ax))
    _draw_obstacles(ax, data.obstacles, hatch=None, edgecolor="tab:red", linestyle="--")
    for rid, (x, y) in data.robots.items():
        ax.plot(x, y, "o", color=_color(rid, ids), markersize=7, markeredgecolor="black")
    x0, x1, y0, y1 = data.view
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("$x$ [m]")
    ax.set_ylabel("$y$ [m]")
    ax.set_title(f"The map $M(k)$ at $t$ = {data.t_s:g} s", fontsize=10)
    _legend_below(fig, handles, ncol)
    _save(fig, path, dpi)


def draw_pair_distances(data: PairDistanceData, path: Path, dpi: float = DEFAULT_DPI) -> None:
    """Fig. 2: D^{ij}(t) for every pair with the safety distance; the legend on the right."""
    fig = _figure(8.6, 4.2, dpi)
    ax = fig.add_subplot(1, 1, 1)
    for (a, b), d in data.pairs.items():
        ax.plot(data.t_s, d, "-", linewidth=1.3, label=f"$D^{{{a},{b}}}$")
    ax.axhline(data.safety_m, color="black", linestyle="--", linewidth=1.2,
               label=f"safety distance\n$2\\,r_{{\\mathrm{{foot}}}}$ = {data.safety_m:.2f} m")
    if data.minimum is not None:
        (a, b), t, d = data.minimum
        ax.plot(t, d, "kx", markersize=9, label=f"min $D^{{{a},{b}}}$ = {d:.2f} m\nat $t$ = {t:.1f} s")
    ax.set_xlabel("$t$ [s]")
    ax.set_ylabel("$D^{i,j} = \\|p^i - p^j\\|$ [m]")
    ax.set_ylim(bottom=0)
    ax.set_title("Inter-robot distances", fontsize=10)
    _legend_right(ax, ncol=2 if len(data.pairs) > 14 else 1)
    ax.grid(alpha=0.3)
    _save(fig, path, dpi)


def _binned_worthwhile(b: Binned | None, samples: int) -> bool:
    """Binning helps when bins hold several samples each (else the plain line is as readable)."""
    return b is not None and b.t_s.size > 0 and samples >= 2 * b.t_s.size


def _draw_bound(ax: Any, bound: float, label: str, **style: Any) -> None:
    ax.axhline(bound, label=label, **style)
    ax.axhline(-bound, **style)


def draw_velocities(data: VelocityData, path: Path, dpi: float = DEFAULT_DPI) -> None:
    """Fig. 3: commanded against actual v (lines) and omega (binned mean with a min-max band
    when the samples are dense), with the command bounds and the disturbed bounds."""
    fig = _figure(9.0, 5.8, dpi)
    i = data.robot_id
    axes = [fig.add_subplot(2, 1, 1)]
    axes.append(fig.add_subplot(2, 1, 2, sharex=axes[0]))
    ax = axes[0]
    ax.plot(data.cmd[:, 0], data.cmd[:, 1], "-", color="tab:blue", linewidth=1.2, drawstyle="steps-post",
            label=f"command $v^{{{i}}}$")
    ax.plot(data.actual[:, 0], data.actual[:, 1], "-", color="tab:orange", linewidth=0.8, alpha=0.9,
            label=f"actual $\\bar{{v}}^{{{i}}}$")
    _draw_bound(ax, data.v_max, f"$\\pm v_{{\\max}}$ = {data.v_max:.3g} m/s\n(command bound)", color="black",
                linewidth=1.2)
    _draw_bound(ax, data.v_actual_max, f"$\\pm(1+\\epsilon_v)\\,v_{{\\max}}$ = {data.v_actual_max:.3g} m/s\n"
                f"(disturbed, $\\epsilon_v$ = {data.eps_v:g})", color="0.35", linestyle="--", linewidth=1.1)
    ax.set_ylabel("$v$ [m/s]")

    ax = axes[1]
    n_w = max(len(data.cmd), len(data.actual))
    if _binned_worthwhile(data.w_cmd_bins, n_w) and data.w_cmd_bins is not None and data.w_act_bins is not None:
        per = f"{data.bin_s:g} s"
        for b, color, name in ((data.w_cmd_bins, "tab:blue", f"command $\\omega^{{{i}}}$"),
                               (data.w_act_bins, "tab:orange", f"actual $\\bar{{\\omega}}^{{{i}}}$")):
            ax.fill_between(b.t_s, b.lo, b.hi, color=color, alpha=0.22, linewidth=0, label=f"{name}: min to max")
            ax.plot(b.t_s, b.mean, "-", color=color, linewidth=1.3, label=f"{name}: mean")
        ax.set_title(f"$\\omega$ per {per} bin", fontsize=9)
    else:
        ax.plot(data.cmd[:, 0], data.cmd[:, 2], "-", color="tab:blue", linewidth=1.2, drawstyle="steps-post",
                label=f"command $\\omega^{{{i}}}$")
        ax.plot(data.actual[:, 0], data.actual[:, 2], "-", color="tab:orange", linewidth=0.8,
                label=f"actual $\\bar{{\\omega}}^{{{i}}}$")
    _draw_bound(ax, data.w_max, f"$\\pm \\omega_{{\\max}}$ = {data.w_max:.3g} rad/s\n(command bound)", color="black",
                linewidth=1.2)
    _draw_bound(ax, data.w_actual_max, f"$\\pm(1+\\epsilon_\\omega)\\,\\omega_{{\\max}}$ = {data.w_actual_max:.3g} "
                f"rad/s\n(disturbed, $\\epsilon_\\omega$ = {data.eps_w:g})", color="0.35", linestyle="--",
                linewidth=1.1)
    ax.set_ylabel("$\\omega$ [rad/s]")
    ax.set_xlabel("$t$ [s]")
    for ax, col, bound in ((axes[0], 1, data.v_actual_max), (axes[1], 2, data.w_actual_max)):
        seen = [np.abs(a[:, col]).max() for a in (data.cmd, data.actual) if len(a)]
        lim = max([1.12 * bound] + [1.05 * v for v in seen])
        ax.set_ylim(-lim, lim)
        ax.grid(alpha=0.3)
        _legend_right(ax)
    fig.suptitle(f"Robot {i}: commands and actual velocities", fontsize=10)
    _save(fig, path, dpi)


def draw_tracking(data: TrackingData, path: Path, dpi: float = DEFAULT_DPI) -> None:
    """The tracking error to the current way-point w_curr, per robot: ||z - w_curr|| against
    the set radii and the tube (the bound the design proves for z), and ||p - w_curr||
    against tube + b (the same bound for the centre). Dense samples are shown per bin: the
    largest value (line, what the bound is about) over a min-max band."""
    fig = _figure(9.0, 6.2, dpi)
    ids = sorted(data.errors)
    top = fig.add_subplot(2, 1, 1)
    bottom = fig.add_subplot(2, 1, 2, sharex=top)
    per = f"{data.bin_s:g} s"
    for ax, col, bins, point in ((top, 1, data.z_bins, "z"), (bottom, 2, data.p_bins, "p")):
        for rid in ids:
            e = data.errors[rid]
            color = _color(rid, ids)
            worst = float(np.nanmax(e[:, col])) if len(e) else math.nan
            b = bins.get(rid)
            if _binned_worthwhile(b, len(e)) and b is not None:
                ax.fill_between(b.t_s, b.lo * 100, b.hi * 100, color=color, alpha=0.18, linewidth=0)
                ax.plot(b.t_s, b.hi * 100, "-", color=color, linewidth=1.2, label=f"robot {rid} (worst {_cm(worst)})")
            else:
                ax.plot(e[:, 0], e[:, col] * 100, "-", color=color, linewidth=1.1, label=f"robot {rid} (worst {_cm(worst)})")
        ax.set_ylabel(f"$\\|{point} - w_{{\\mathrm{{curr}}}}\\|$ [cm]")
        worst_all = max((float(np.nanmax(e[:, col])) for e in data.errors.values() if len(e)), default=0.0)
        bound = (data.tube_m + (data.b_m if col == 2 else 0.0)) if data.tube_m is not None else 0.0
        ax.set_ylim(0, 110 * max(worst_all, bound, 1e-3))  # room above the bound line
        ax.grid(alpha=0.3)
    styles = ["--", "-.", ":"]
    names = {"r_0": "$r_0$ (terminal set)", "r_jn": "$r_{j_n}$ (largest set)"}
    for k, (name, r) in enumerate(data.radii.items()):
        top.axhline(r * 100, color="0.3", linestyle=styles[k % 3], linewidth=1.0,
                    label=f"{names.get(name, name)} {_cm(r)}")
    if data.tube_m is not None:
        top.axhline(data.tube_m * 100, color="black", linewidth=1.5, label=f"tube {_cm(data.tube_m)}:\nbounds "
                    f"$\\|z - w_{{\\mathrm{{curr}}}}\\|$")
        tb = data.tube_m + data.b_m
        bottom.axhline(tb * 100, color="black", linewidth=1.5, label=f"tube + $b$ {_cm(tb)}:\nbounds "
                       f"$\\|p - w_{{\\mathrm{{curr}}}}\\|$")
    sub = f"largest per {per} bin over its min-max band" if any(
        _binned_worthwhile(data.z_bins.get(r), len(data.errors[r])) for r in ids) else "every status"
    top.set_title(f"Virtual point $z = p + b\\,(\\cos\\theta, \\sin\\theta)$, $b$ = {data.b_m:g} m ({sub})",
                  fontsize=9)
    bottom.set_title("Centre $p$ (the body is a disk around $p$)", fontsize=9)
    bottom.set_xlabel("$t$ [s]")
    for ax in (top, bottom):
        _legend_right(ax)
    fig.suptitle("Tracking error to the current way-point $w_{\\mathrm{curr}}$", fontsize=10)
    _save(fig, path, dpi)


def draw_trials(data: TrialsData, path: Path, dpi: float = DEFAULT_DPI) -> None:
    """Histograms across trials: minimum inter-robot distance, tasks per hour, minimum clearance."""
    fig = _figure(11.0, 3.8, dpi)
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
    _save(fig, path, dpi)


def draw_task_timeline(data: TaskTimelineData, path: Path, dpi: float = DEFAULT_DPI) -> None:
    """Each robot's tasks as bars from assignment to outcome, coloured by outcome."""
    fig = _figure(8.0, 1.4 + 0.45 * max(1, len(data.robot_ids)))
    ax = fig.add_subplot(1, 1, 1)
    row = {rid: i for i, rid in enumerate(data.robot_ids)}
    seen: set[str] = set()
    for rid, tid, zone, start, end, outcome, dist in data.bars:
        stop = end if end is not None else data.end_s
        label = outcome if outcome not in seen else None
        seen.add(outcome)
        ax.barh(row[rid], max(stop - start, 1e-3), left=start, height=0.6, color=OUTCOME_COLORS.get(outcome, "black"),
                edgecolor="white", label=label)
        ax.text(start + 0.5 * (stop - start), row[rid], zone, ha="center", va="center", fontsize=6, clip_on=True)
    ax.set_yticks(range(len(data.robot_ids)))
    ax.set_yticklabels([f"robot {r}" for r in data.robot_ids])
    ax.set_xlim(0.0, max(data.end_s, 1e-3))
    ax.set_xlabel("t [s]")
    ax.grid(axis="x", alpha=0.3)
    if seen:
        _legend_right(ax)  # inside, it would hide the bars of the top robot
    counts = data.counts
    tol = f", tolerance {data.tolerance_m:.3f} m" if isinstance(data.tolerance_m, (int, float)) else ""
    fig.suptitle(f"Tasks: {counts.get('assigned', 0)} assigned, {counts.get('completed', 0)} completed at their zone, "
                 f"{counts.get('failed', 0)} failed, {counts.get('in_progress', 0)} in progress{tol}", fontsize=9)
    _save(fig, path, dpi)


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


def _figure_html(name: str) -> str:
    """A figure on the page: PNG and SVG as images; a PDF as its PNG preview linking to it."""
    n = html.escape(name)
    if name.lower().endswith(".pdf"):
        prev = html.escape(name[:-4] + ".png")
        return f"<p><a href='{n}'><img src='{prev}' alt='{n}'></a><br><a href='{n}'>{n}</a></p>"
    return f"<p><img src='{n}' alt='{n}'></p>"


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
        # The task log and the figures' sources are long lists: summary.json / metrics.json hold them.
        shown = {k: v for k, v in metrics.items() if k not in ("task_log", "sources")}
        parts += [f"<tr><td>{html.escape(k)}</td><td>{html.escape(_fmt(v))}</td></tr>" for k, v in _flatten(shown)]
        parts.append("</table>")
    for heading, images in sections:
        if not images:
            continue
        parts.append(f"<h2>{html.escape(heading)}</h2>")
        parts += [_figure_html(name) for name in images]
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


# ----------------------------------------------------------------------------- the report


@dataclass
class ReportResult:
    """What :func:`write_report` wrote: figure names (relative to the folder), notes for the
    user, the metrics, and the LogError that cut the log short (``None`` if it did not)."""

    figures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    error: LogError | None = None


def safety_distance(cfg: FleetConfig) -> float:
    """The distance (m) below which two robots' footprint disks overlap: 2 x footprint radius."""
    return 2.0 * cfg.robot.footprint_radius_m


def check_figure_options(fmt: str, dpi: float) -> None:
    """``--format`` is one of :data:`FORMATS`, ``--dpi`` a number from 10 to 1200."""
    if fmt not in FORMATS:
        raise FleetError(f"must be one of {', '.join(FORMATS)}, got {fmt!r}", field="--format")
    if not (isinstance(dpi, (int, float)) and math.isfinite(dpi) and 10 <= dpi <= 1200):
        raise FleetError(f"must be a number from 10 to 1200, got {dpi}", field="--dpi")


#: ``progress(stage, done, total)``: ``"reading"`` with messages read of those the log's
#: counts promise (total None when it has none), then ``"drawing"`` figure by figure.
ProgressFn = Callable[[str, int, "int | None"], None]


def _expected_messages(mcap: Path) -> int | None:

    try:
        counts = recorded_counts(mcap)
    except LogError:
        return None
    return None if counts is None else sum(counts.values())


def report_run(mcap: Path, out: Path, at_s: Sequence[float] = (), map_yaml: Path | None = None,
               design: DesignFn | None = None, title: str | None = None,
               config: FleetConfig | None = None, fmt: str = "png", dpi: float = DEFAULT_DPI,
               progress: ProgressFn | None = None) -> ReportResult:
    """Every figure of one run (``fmt``: png, pdf or svg, at ``dpi``), ``metrics.json`` and
    ``index.html`` into ``out``; ``progress`` hears how far it is (:data:`ProgressFn`)."""
    tell: ProgressFn = progress or (lambda stage, done, total: None)

    result = ReportResult()
    meta = read_metadata(mcap)
    rec = meta.get("fleet", {})
    cfg = run_config(rec, config, str(mcap))
    info = scenario_info(rec)
    occ, note = find_prior_map(rec, mcap, map_yaml, cfg.grid.resolution_m)
    if note:
        result.notes.append(note)
    collector = Collector(log_namespace(meta))
    errors: list[LogError] = []

    expected = _expected_messages(mcap)

    def tee() -> Iterator[LogMessage]:
        n = 0
        for m in until_damage(iter_messages(mcap), errors):
            collector.add(m)
            n += 1
            if n % 2000 == 0:
                tell("reading", n, expected)
            yield m
        tell("reading", n, n)

    metrics = summarize(tee(), meta, occ)
    run = collector.result()
    if errors:
        result.error = errors[0]
        result.notes.append(f"the log is damaged; every intact message is shown: {errors[0].one_line()}")
    out.mkdir(parents=True, exist_ok=True)
    result.metrics = metrics
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")

    sections: list[tuple[str, list[str]]] = []
    floor = floor_map_data(run, occ, cfg, info.zones)
    draw_floor_map(floor, out / f"floor_map.{fmt}", dpi)
    sections.append(("Floor map (Fig. 1)", [f"floor_map.{fmt}"]))
    tell("drawing", len(sections), None)
    if at_s:
        if occ is None:
            result.notes.append("no prior map, so no map at --at times")
        else:
            names = []
            for d in map_at_data(run, occ, cfg, at_s, floor.view):
                name = f"map_at_{d.t_s:g}s.{fmt}"
                draw_map_at(d, out / name, dpi)
                names.append(name)
            sections.append(("The map at chosen times", names))
            tell("drawing", len(sections), None)
    if occ is not None:
        ok, msg = check_map_hash(occ, cfg, run.deltas)
        if ok is not None:
            result.notes.append(msg)
    pairs = pair_distance_data(run, safety_distance(cfg))
    if pairs.pairs:
        draw_pair_distances(pairs, out / f"distances.{fmt}", dpi)
        sections.append(("Inter-robot distances (Fig. 2)", [f"distances.{fmt}"]))
        tell("drawing", len(sections), None)
    vel_names = []
    for v in velocity_data(run, cfg):
        name = f"velocities_robot_{v.robot_id}.{fmt}"
        draw_velocities(v, out / name, dpi)
        vel_names.append(name)
    sections.append(("Commands and actual velocities (Fig. 3)", vel_names))
    tell("drawing", len(sections), None)
    timeline = task_timeline_data(metrics)
    if timeline.bars:
        draw_task_timeline(timeline, out / f"tasks.{fmt}", dpi)
        sections.append(("Task timeline", [f"tasks.{fmt}"]))
        tell("drawing", len(sections), None)
    radii, rnote = design_radii(cfg, design)
    if rnote:
        result.notes.append(rnote)
    track = tracking_data(run, radii, cfg.controller.b_m, nice_bin_s(run.end_s, cfg.controller.sample_time_s))
    if track.errors:
        draw_tracking(track, out / f"tracking.{fmt}", dpi)
        sections.append(("Tracking error to the current way-point", [f"tracking.{fmt}"]))
        tell("drawing", len(sections), None)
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
                  design: DesignFn | None = None, config: FleetConfig | None = None, fmt: str = "png",
                  dpi: float = DEFAULT_DPI) -> ReportResult:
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

        cfg = run_config(read_metadata(first_log).get("fleet", {}), config, str(first_log))
    data = trials_data([(n, s) for n, _, s in trials], safety_distance(cfg))
    draw_trials(data, out / f"trials.{fmt}", dpi)
    result.figures.append(f"trials.{fmt}")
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
                         config=config, fmt=fmt, dpi=dpi)
        result.notes += [f"worst trial {name}: {n}" for n in sub.notes]
        result.figures += [f"worst_trial/{f}" for f in sub.figures]
        links.append((f"the closest trial ({name}) in full", "worst_trial/index.html"))
        if sub.error is not None:
            result.error = sub.error
    shown = {k: v for k, v in metrics.items() if k != "per_trial"}
    (out / "index.html").write_text(index_html(f"Monte Carlo report: {folder.name}", [("Across trials", [f"trials.{fmt}"])],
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
                 design: DesignFn | None = None, config: FleetConfig | None = None, fmt: str = "png",
                 dpi: float = DEFAULT_DPI, progress: ProgressFn | None = None) -> ReportResult:
    """``fleet report``: a run's MCAP file, a run folder (``run.mcap`` inside), or a Monte
    Carlo folder; figures in ``fmt`` (png, pdf or svg) at ``dpi``. Raises :class:`LogError`
    for a path that is none of these, :class:`~fleet.errors.MissingExtraError` without
    matplotlib (before reading anything)."""
    check_figure_options(fmt, dpi)
    require_matplotlib()
    path = Path(path)
    for t in at_s:
        if not math.isfinite(t) or t < 0:
            raise LogError(f"must be a simulated time >= 0, got {t}", field="--at")
    if path.is_dir():
        if is_trials_folder(path):
            return report_trials(path, out, at_s, map_yaml, design, config, fmt, dpi)
        if (path / "run.mcap").is_file():
            return report_run(path / "run.mcap", out, at_s, map_yaml, design, config=config, fmt=fmt, dpi=dpi,
                              progress=progress)
        raise LogError("neither a run folder (run.mcap) nor a Monte Carlo folder (summary.json with 'trials')",
                       file=str(path))
    return report_run(path, out, at_s, map_yaml, design, config=config, fmt=fmt, dpi=dpi, progress=progress)

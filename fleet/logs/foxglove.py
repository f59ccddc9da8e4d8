"""Foxglove: export a fleet log with Foxglove's own schemas, and serve a live fleet to Foxglove.

Both use the ``foxglove-sdk`` package: its message classes (``foxglove.messages``), typed
channels that encode them as protobuf with the schema registered in the file or announced
on the socket, its MCAP writer (:func:`foxglove.open_mcap`) and its WebSocket server
(:func:`foxglove.start_server`). Each export or view uses a private
:class:`foxglove.Context`, so two of them in one process never share channels.

:class:`Converter` is the one place that turns fleet messages into Foxglove messages; it
keeps the little state it needs (the grid M(k) rebuilt from the map deltas, which
entities exist). Topics:

| topic | schema | from |
|---|---|---|
| ``/map`` | ``foxglove.Grid`` (RGBA cells) | prior map's G_0, then ``map/delta`` (at most one grid per ``map_period_s`` of simulated time, and the last) |
| ``/tf`` | ``foxglove.FrameTransforms`` | ``world/clock`` (its row of robot N): ``robot_N/odom`` -> ``robot_N/base_link`` |
| ``/tf_static`` | ``foxglove.FrameTransforms`` | once per robot: ``map`` -> ``robot_N/odom`` and ``robot_N/base_link`` -> ``robot_N/base_scan`` (identities) |
| ``/robot_N/scan`` | ``foxglove.LaserScan`` | ``world/robot/N/scan`` in ``robot_N/base_scan`` |
| ``/scene/robots`` | ``foxglove.SceneUpdate`` | body (the footprint disk), heading arrow and label per state, in ``robot_N/base_link`` |
| ``/scene/paths`` | ``foxglove.SceneUpdate`` | ``robot/N/path`` as a line strip |
| ``/scene/waypoints`` | ``foxglove.SceneUpdate`` | ``robot/N/status``: way-point and goal |
| ``/scene/zones`` | ``foxglove.SceneUpdate`` | the scenario's zones as triangles (once) |
| ``/scene/obstacles`` | ``foxglove.SceneUpdate`` | ``world/obstacles``: the ground truth present at the time |

Times: in an export every message's log time and stamp is ``t0 + stamp`` (``t0`` the
recording's first wall-clock time minus its first simulated stamp), so Foxglove plays the
run back in simulated time even when lockstep ran slower than real time. The live view
stamps with the wall clock.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleet.config import FleetConfig
from fleet.errors import DecodeError, FleetError, LogError
from fleet.extras import require_extra
from fleet.logs.record import TOPIC_NAMESPACE
from fleet.messages import (
    Clock, MapDelta, MapSnapshot, Message, Obstacles, RobotState, RobotStatus, Scan, key_of, key_suffix,
    message_type_for_key,
)
from fleet.messages import Path as PathMsg
from fleet.grid import GridGraph
from fleet.logs.reader import iter_messages, read_metadata
from fleet.logs.run_info import find_prior_map, initial_graph, log_namespace, run_config, scenario_info
from fleet.mapio import read_ros_map
from fleet.runtime.transport import open_session

#: Topic names (see the module docstring).
TOPIC_MAP = "/map"
TOPIC_TF = "/tf"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_ROBOTS = "/scene/robots"
TOPIC_PATHS = "/scene/paths"
TOPIC_WAYPOINTS = "/scene/waypoints"
TOPIC_ZONES = "/scene/zones"
TOPIC_OBSTACLES = "/scene/obstacles"
#: The common fixed frame (REP-105 ``map``); each robot's tree hangs below it (:func:`robot_frames`).
WORLD = "map"
#: Height of the drawn body (m); its radius is the configured footprint radius.
BODY_HEIGHT_M = 0.14


def robot_frames(robot_id: int) -> tuple[str, str, str]:
    """REP-105 frame ids of one robot: (odom, base_link, laser), as in the rosbag2 export."""
    p = f"robot_{robot_id}"
    return f"{p}/odom", f"{p}/base_link", f"{p}/base_scan"

# Grid colours (RGBA): evidence, unknown, free, vertex of M(k).
_RGBA_OCC = (20, 20, 20, 255)
_RGBA_UNKNOWN = (170, 170, 170, 255)
_RGBA_FREE = (250, 250, 250, 255)
_RGBA_VERTEX = (180, 225, 180, 255)
_BIT_OCC, _BIT_KNOWN, _BIT_VERTEX = 1, 2, 4
_PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
            (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]


def sdk_version(what: str = "the Foxglove export and live view") -> str:
    """The installed foxglove-sdk version (:class:`~fleet.errors.MissingExtraError` naming the
    ``[foxglove]`` extra when absent)."""
    from importlib.metadata import version

    require_extra("foxglove", "foxglove", what)
    return version("foxglove-sdk")


# ----------------------------------------------------------------------------- small builders


def _ts(ns: int) -> Any:
    from foxglove.messages import Timestamp

    ns = max(int(ns), 0)
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _quat(theta: float) -> Any:
    from foxglove.messages import Quaternion

    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _pose(x: float, y: float, theta: float = 0.0, z: float = 0.0) -> Any:
    from foxglove.messages import Pose, Vector3

    return Pose(position=Vector3(x=float(x), y=float(y), z=float(z)), orientation=_quat(float(theta)))


def _color(rid: int, alpha: float = 1.0) -> Any:
    from foxglove.messages import Color

    r, g, b = _PALETTE[(rid - 1) % len(_PALETTE)]
    return Color(r=r, g=g, b=b, a=alpha)


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> Any:
    from foxglove.messages import Color

    return Color(r=r, g=g, b=b, a=a)


# ----------------------------------------------------------------------------- the grid


class GridState:
    """M(k) as three bit planes (evidence, known, vertex), from G_0 and the map deltas.

    A delta's value is the cell's state after the merge (fleet.grid), so applying deltas is
    assigning bits; no merge logic is repeated here.
    """

    def __init__(self, occ: np.ndarray, known: np.ndarray, vertices: np.ndarray, origin_xy_m: tuple[float, float],
                 resolution_m: float, yaw_rad: float = 0.0) -> None:
        self.shape = occ.shape
        self.occ = occ.reshape(-1).astype(bool)
        self.known = known.reshape(-1).astype(bool)
        self.vertex = vertices.reshape(-1).astype(bool)
        self.origin_xy_m = (float(origin_xy_m[0]), float(origin_xy_m[1]))
        self.resolution_m = float(resolution_m)
        #: A rotated map's yaw (rad): the Grid's pose carries it, as map_server's OccupancyGrid does.
        self.yaw_rad = float(yaw_rad)
        self.version = 0

    @classmethod
    def from_graph(cls, g: Any) -> GridState:
        """From a :class:`fleet.grid.GridGraph`."""
        s = cls(g.occ, g.known, g.vertices, g.origin_xy_m, g.resolution_m, float(getattr(g, "yaw_rad", 0.0)))
        s.version = int(g.version)
        return s

    def apply(self, cells: np.ndarray, values: np.ndarray, version: int) -> bool:
        """Assign a delta's bits; False (and nothing changes) if a cell is outside the grid."""
        cells = np.asarray(cells, np.int64)
        values = np.asarray(values, np.uint8)
        if cells.size and (cells.min() < 0 or cells.max() >= self.occ.size):
            return False
        self.occ[cells] = (values & _BIT_OCC) != 0
        self.known[cells] = (values & _BIT_KNOWN) != 0
        self.vertex[cells] = (values & _BIT_VERTEX) != 0
        self.version = int(version)
        return True

    def rgba(self) -> np.ndarray:
        """uint8 (rows, cols, 4): evidence black, unknown grey, vertex green, other free white."""
        out = np.empty((self.occ.size, 4), np.uint8)
        out[:] = _RGBA_FREE
        out[self.vertex] = _RGBA_VERTEX
        out[~self.known] = _RGBA_UNKNOWN
        out[self.occ] = _RGBA_OCC
        return out.reshape(self.shape + (4,))

    def message(self, stamp_ns: int) -> Any:
        """A ``foxglove.Grid`` of the current state (row 0 at the origin, rows along +y)."""
        from foxglove.messages import (
            Grid,
            PackedElementField,
            PackedElementFieldNumericType,
            Vector2,
        )

        rows, cols = self.shape
        u8 = PackedElementFieldNumericType.Uint8
        fields = [PackedElementField(name=n, offset=i, type=u8) for i, n in enumerate(("red", "green", "blue", "alpha"))]
        return Grid(timestamp=_ts(stamp_ns), frame_id=WORLD, pose=_pose(*self.origin_xy_m, self.yaw_rad), column_count=cols,
                    cell_size=Vector2(x=self.resolution_m, y=self.resolution_m), row_stride=cols * 4, cell_stride=4,
                    fields=fields, data=self.rgba().tobytes())


# ----------------------------------------------------------------------------- the converter


@dataclass
class Converter:
    """Fleet messages in, ``(topic, foxglove message, time ns)`` out.

    ``grid`` (optional) is G_0; ``zones`` name -> (x, y) m; ``map_period_s`` is the
    least simulated time between two grids (a 650 x 650 RGBA grid is 1.7 MB before
    compression). ``namespace`` is the fleet's (``None``: the key part before a known
    suffix).
    """

    cfg: FleetConfig = field(default_factory=FleetConfig)
    namespace: str | None = None
    grid: GridState | None = None
    zones: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    map_period_s: float = 1.0
    undecodable: int = 0
    _suffix: dict[str, str | None] = field(default_factory=dict)
    _last_grid_stamp: float = -math.inf
    _grid_dirty: bool = False
    _started: bool = False
    _obstacle_ids: set[str] = field(default_factory=set)
    _static_done: set[int] = field(default_factory=set)

    def suffix(self, key: str) -> str | None:
        if key in self._suffix:
            return self._suffix[key]
        out = key_suffix(key, self.namespace)
        self._suffix[key] = out
        return out

    def start(self, t_ns: int) -> list[tuple[str, Any, int]]:
        """What goes out before the first message: the zones and the initial grid."""
        self._started = True
        out: list[tuple[str, Any, int]] = []
        if self.zones:
            out.append((TOPIC_ZONES, self._zones(t_ns), t_ns))
        if self.grid is not None:
            out.append((TOPIC_MAP, self.grid.message(t_ns), t_ns))
            self._grid_dirty = False
        return out

    def finish(self, t_ns: int) -> list[tuple[str, Any, int]]:
        """What goes out after the last message: the grid, if it changed since it last went out."""
        if self.grid is not None and self._grid_dirty:
            self._grid_dirty = False
            return [(TOPIC_MAP, self.grid.message(t_ns), t_ns)]
        return []

    def convert(self, key: str, payload: bytes, t_ns: int) -> list[tuple[str, Any, int]]:
        """The Foxglove messages of one fleet message (key, msgpack payload), stamped ``t_ns``."""
        out: list[tuple[str, Any, int]] = [] if self._started else self.start(t_ns)
        suffix = self.suffix(key)
        cls = message_type_for_key(suffix) if suffix is not None else None
        if cls not in (Clock, RobotState, Scan, PathMsg, RobotStatus, Obstacles, MapDelta):
            return out
        try:
            msg: Message = cls.decode(payload)
        except DecodeError:
            self.undecodable += 1
            return out
        if isinstance(msg, (Clock, RobotState)):
            # The robots' states are rows of the clock (messages of their own in older logs).
            for st in msg.robot_states() if isinstance(msg, Clock) else [msg]:
                if st.robot_id not in self._static_done:
                    self._static_done.add(st.robot_id)
                    out.append((TOPIC_TF_STATIC, self._tf_static(st.robot_id, t_ns), t_ns))
                out += [(TOPIC_TF, self._tf(st, t_ns), t_ns), (TOPIC_ROBOTS, self._robot(st, t_ns), t_ns)]
        elif isinstance(msg, Scan):
            out.append((f"/robot_{msg.robot_id}/scan", self._scan(msg, t_ns), t_ns))
        elif isinstance(msg, PathMsg):
            out.append((TOPIC_PATHS, self._path(msg, t_ns), t_ns))
        elif isinstance(msg, RobotStatus):
            out.append((TOPIC_WAYPOINTS, self._waypoint(msg, t_ns), t_ns))
        elif isinstance(msg, Obstacles):
            out.append((TOPIC_OBSTACLES, self._obstacles(msg, t_ns), t_ns))
        elif isinstance(msg, MapDelta) and self.grid is not None:
            if msg.version <= self.grid.version:
                return out  # already in the grid (a snapshot taken after it)
            if len(msg.cells) and self.grid.apply(msg.cells, msg.values, msg.version):
                self._grid_dirty = True
            if self._grid_dirty and msg.stamp - self._last_grid_stamp >= self.map_period_s - 1e-9:
                self._last_grid_stamp = msg.stamp
                self._grid_dirty = False
                out.append((TOPIC_MAP, self.grid.message(t_ns), t_ns))
        return out

    # -- one builder per kind
    def _tf(self, s: RobotState, t_ns: int) -> Any:
        from foxglove.messages import FrameTransform, FrameTransforms, Vector3

        odom, base, _ = robot_frames(s.robot_id)
        return FrameTransforms(transforms=[FrameTransform(
            timestamp=_ts(t_ns), parent_frame_id=odom, child_frame_id=base,
            translation=Vector3(x=s.x, y=s.y, z=0.0), rotation=_quat(s.theta))])

    def _tf_static(self, rid: int, t_ns: int) -> Any:
        """``map -> robot_N/odom`` and ``base_link -> base_scan``, both the identity (ground-truth
        poses: no odometry drift; the LiDAR at the robot's centre)."""
        from foxglove.messages import FrameTransform, FrameTransforms, Vector3

        odom, base, laser = robot_frames(rid)
        return FrameTransforms(transforms=[
            FrameTransform(timestamp=_ts(t_ns), parent_frame_id=parent, child_frame_id=child,
                           translation=Vector3(x=0.0, y=0.0, z=0.0), rotation=_quat(0.0))
            for parent, child in ((WORLD, odom), (base, laser))])

    def _robot(self, s: RobotState, t_ns: int) -> Any:
        from foxglove.messages import (
            ArrowPrimitive,
            CylinderPrimitive,
            KeyValuePair,
            SceneEntity,
            SceneUpdate,
            TextPrimitive,
            Vector3,
        )

        # Drawn in the robot's base_link: the body is the configured footprint disk, raised.
        r = self.cfg.robot.footprint_radius_m
        lz = BODY_HEIGHT_M
        body = CylinderPrimitive(pose=_pose(0.0, 0.0, 0.0, lz / 2), size=Vector3(x=2 * r, y=2 * r, z=lz),
                                 bottom_scale=1.0, top_scale=1.0, color=_color(s.robot_id, 0.9))
        arrow = ArrowPrimitive(pose=_pose(0.0, 0.0, 0.0, lz + 0.02), shaft_length=0.25, shaft_diameter=0.03,
                               head_length=0.08, head_diameter=0.07, color=_rgba(0.1, 0.1, 0.1))
        label = TextPrimitive(pose=_pose(0.0, 0.0, 0.0, lz + 0.25), billboard=True, font_size=14.0,
                              scale_invariant=True, color=_rgba(0, 0, 0), text=f"robot {s.robot_id}")
        meta = [KeyValuePair(key="v", value=f"{s.v:.3f}"), KeyValuePair(key="w", value=f"{s.w:.3f}"),
                KeyValuePair(key="tick", value=str(s.tick)), KeyValuePair(key="watchdog", value=str(s.watchdog))]
        return SceneUpdate(entities=[SceneEntity(timestamp=_ts(t_ns), frame_id=robot_frames(s.robot_id)[1],
                                                 id=f"robot_{s.robot_id}", cylinders=[body], arrows=[arrow],
                                                 texts=[label], metadata=meta)])

    def _scan(self, s: Scan, t_ns: int) -> Any:
        from foxglove.messages import LaserScan

        n = len(s.ranges)
        # In the laser frame; the transforms put it at the robot's pose of the same time.
        return LaserScan(timestamp=_ts(t_ns), frame_id=robot_frames(s.robot_id)[2], pose=_pose(0.0, 0.0, 0.0, 0.1),
                         start_angle=s.angle_min, end_angle=s.angle_min + s.angle_increment * max(n - 1, 0),
                         ranges=[float(v) for v in s.ranges], intensities=[])

    def _path(self, p: PathMsg, t_ns: int) -> Any:
        from foxglove.messages import (
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            SceneEntity,
            SceneUpdate,
        )

        pts = [Point3(x=float(x), y=float(y), z=0.02) for x, y in np.asarray(p.points, np.float64)]
        line = LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(0, 0), thickness=0.04,
                             scale_invariant=False, points=pts, color=_color(p.robot_id, 0.8))
        return SceneUpdate(entities=[SceneEntity(timestamp=_ts(t_ns), frame_id=WORLD, id=f"path_{p.robot_id}",
                                                 lines=[line])])

    def _waypoint(self, s: RobotStatus, t_ns: int) -> Any:
        from foxglove.messages import (
            KeyValuePair,
            SceneEntity,
            SceneUpdate,
            SpherePrimitive,
            Vector3,
        )

        wp = SpherePrimitive(pose=_pose(float(s.waypoint[0]), float(s.waypoint[1]), 0.0, 0.05),
                             size=Vector3(x=0.08, y=0.08, z=0.08), color=_color(s.robot_id, 1.0))
        goal = SpherePrimitive(pose=_pose(float(s.goal[0]), float(s.goal[1]), 0.0, 0.05),
                               size=Vector3(x=0.2, y=0.2, z=0.2), color=_color(s.robot_id, 0.4))
        meta = [KeyValuePair(key="phase", value=s.phase), KeyValuePair(key="task", value=str(s.task_id)),
                KeyValuePair(key="set_index", value=str(s.set_index))]
        return SceneUpdate(entities=[SceneEntity(timestamp=_ts(t_ns), frame_id=WORLD, id=f"waypoint_{s.robot_id}",
                                                 spheres=[wp, goal], metadata=meta)])

    def _zones(self, t_ns: int) -> Any:
        from foxglove.messages import (
            Point3,
            SceneEntity,
            SceneUpdate,
            TextPrimitive,
            TriangleListPrimitive,
        )

        entities = []
        for name, (x, y) in self.zones.items():
            s = 0.5
            tri = TriangleListPrimitive(pose=_pose(x, y, 0.0, 0.01), points=[
                Point3(x=0.0, y=s * 0.66, z=0.0), Point3(x=-s * 0.5, y=-s * 0.33, z=0.0),
                Point3(x=s * 0.5, y=-s * 0.33, z=0.0)], color=_rgba(1.0, 0.6, 0.1, 0.9))
            text = TextPrimitive(pose=_pose(x, y, 0.0, 0.3), billboard=True, font_size=16.0, scale_invariant=True,
                                 color=_rgba(0, 0, 0), text=f"({name})")
            entities.append(SceneEntity(timestamp=_ts(t_ns), frame_id=WORLD, id=f"zone_{name}", triangles=[tri],
                                        texts=[text]))
        return SceneUpdate(entities=entities)

    def _obstacles(self, o: Obstacles, t_ns: int) -> Any:
        from foxglove.messages import (
            CubePrimitive,
            CylinderPrimitive,
            SceneEntity,
            SceneEntityDeletion,
            SceneEntityDeletionType,
            SceneUpdate,
            Vector3,
        )

        entities = []
        ids = set()
        for i, kind in enumerate(o.kinds):
            if i >= len(o.xy) or (i < len(o.present) and not o.present[i]):
                continue
            x, y = float(o.xy[i][0]), float(o.xy[i][1])
            sx, sy = float(o.size[i][0]), float(o.size[i][1])
            color = _rgba(0.85, 0.1, 0.1, 0.8) if kind != "walker" else _rgba(0.58, 0.4, 0.74, 0.9)
            eid = f"obstacle_{i}"
            ids.add(eid)
            if kind == "box":
                entities.append(SceneEntity(timestamp=_ts(t_ns), frame_id=WORLD, id=eid, cubes=[CubePrimitive(
                    pose=_pose(x, y, 0.0, 0.25), size=Vector3(x=sx, y=sy, z=0.5), color=color)]))
            else:
                height = 1.7 if kind == "walker" else 0.5
                entities.append(SceneEntity(timestamp=_ts(t_ns), frame_id=WORLD, id=eid, cylinders=[CylinderPrimitive(
                    pose=_pose(x, y, 0.0, height / 2), size=Vector3(x=2 * sx, y=2 * sx, z=height), bottom_scale=1.0,
                    top_scale=1.0, color=color)]))
        gone = [SceneEntityDeletion(timestamp=_ts(t_ns), type=SceneEntityDeletionType.MatchingId, id=eid)
                for eid in sorted(self._obstacle_ids - ids)]
        self._obstacle_ids = ids
        return SceneUpdate(deletions=gone, entities=entities)


# ----------------------------------------------------------------------------- channels


class Channels:
    """One typed foxglove-sdk channel per topic, created on first use in ``context``."""

    def __init__(self, context: Any) -> None:
        self.context = context
        self._channels: dict[str, Any] = {}
        self.counts: dict[str, int] = {}

    def log(self, topic: str, msg: Any, t_ns: int) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove.channels as fc

            cls = getattr(fc, type(msg).__name__ + "Channel")
            ch = cls(topic, context=self.context)
            self._channels[topic] = ch
        ch.log(msg, log_time=int(t_ns))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self) -> None:
        for ch in self._channels.values():
            try:
                ch.close()
            except Exception:
                pass
        self._channels.clear()


def converter_for_log(meta: Mapping[str, Mapping[str, str]], log_path: Path, map_yaml: Path | None,
                      map_period_s: float) -> tuple[Converter, list[str]]:
    """A :class:`Converter` set up from a log's metadata (config, scenario zones, prior map)."""
    rec = meta.get("fleet", {})
    cfg = run_config(rec, source=str(log_path))
    notes = []
    occ, note = find_prior_map(rec, log_path, map_yaml, cfg.grid.resolution_m)
    grid = None
    if occ is not None:
        grid = GridState.from_graph(initial_graph(occ, cfg))
    elif note:
        notes.append(note + " (no /map topic)")
    return Converter(cfg=cfg, namespace=log_namespace(meta), grid=grid, zones=scenario_info(rec).zones,
                     map_period_s=map_period_s), notes


# ----------------------------------------------------------------------------- export


@dataclass
class ExportResult:
    """What :func:`export_foxglove` wrote: messages per topic, notes, and the LogError that
    cut the input short (``None`` when it was read to its end)."""

    counts: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    error: LogError | None = None

    @property
    def messages(self) -> int:
        return sum(self.counts.values())


def export_foxglove(src: Path, dst: Path, map_yaml: Path | None = None, map_period_s: float = 1.0) -> ExportResult:
    """Write ``dst``, an MCAP file with Foxglove's protobuf schemas, from the fleet log ``src``.

    The fleet metadata records are carried over (but for ``topic_namespace``, which is about
    the source's topics). A damaged ``src`` is exported up to the
    damage (``error`` says where); ``dst`` is always a complete, indexed file.
    """
    import foxglove

    sdk_version()
    meta = read_metadata(src)
    conv, notes = converter_for_log(meta, Path(src), map_yaml, map_period_s)
    result = ExportResult(notes=notes)
    ctx = foxglove.Context()
    try:
        writer = foxglove.open_mcap(str(dst), allow_overwrite=True, context=ctx)
    except Exception as exc:
        raise LogError(f"cannot create: {exc}", file=str(dst)) from exc
    channels = Channels(ctx)
    offset_ns: int | None = None
    last_ns = 0
    try:
        for name, record in meta.items():
            # topic_namespace says what the source's topics are relative to; this file's
            # topics (/tf, /robot_1/scan, ...) are not, so a reader must not prefix them.
            writer.write_metadata(name, {k: v for k, v in record.items() if k != TOPIC_NAMESPACE})
        try:
            for m in iter_messages(src):
                if offset_ns is None:
                    offset_ns = m.log_time_ns - m.publish_time_ns
                t_ns = offset_ns + m.publish_time_ns
                last_ns = max(last_ns, t_ns)
                for topic, msg, t in conv.convert(m.key, m.payload, t_ns):
                    channels.log(topic, msg, t)
        except LogError as exc:
            result.error = exc
        for topic, msg, t in conv.finish(last_ns):
            channels.log(topic, msg, t)
    finally:
        channels.close()
        writer.close()
    if conv.undecodable:
        result.notes.append(f"{conv.undecodable} messages could not be decoded and were left out")
    result.counts = dict(channels.counts)
    return result


# ----------------------------------------------------------------------------- live view


def _snapshot_grid(session: Any, namespace: str, timeout_s: float = 3.0) -> Any | None:
    """The map server's current grid (``map/snapshot`` query), or ``None`` if nobody answers."""
    import msgpack

    try:
        replies = session.get(f"{namespace}/{key_of(MapSnapshot)}", timeout=timeout_s)
        for reply in replies:
            ok = getattr(reply, "ok", None)
            if ok is None:
                continue
            snap = MapSnapshot.decode(ok.payload.to_bytes())
            g = GridGraph.from_snapshot(msgpack.unpackb(snap.blob, raw=False, strict_map_key=False))
            return g
    except (FleetError, ValueError, TypeError):
        return None
    return None


def run_view(zenoh_config: Any, namespace: str, host: str, port: int, stop: threading.Event,
             map_yaml: Path | None = None, duration_s: float = math.inf, out: Callable[[str], None] = print,
             map_period_s: float = 1.0, on_ready: Callable[[int], None] | None = None,
             wall_ns: Callable[[], int] = time.time_ns) -> dict[str, int]:
    """Serve ``namespace`` on Foxglove's WebSocket protocol at ``host:port`` until ``stop`` is
    set (or ``duration_s`` wall seconds). The grid starts from ``map_yaml`` (its G_0 with the
    default inflation) or from the map server's snapshot; without either there is no /map.
    ``on_ready(port)`` is called once the server listens. Returns messages sent per topic."""
    import queue

    import foxglove

    sdk_version()
    cfg = FleetConfig()
    ctx = foxglove.Context()
    server = foxglove.start_server(name=f"fleet {namespace}", host=host, port=port, context=ctx)
    channels = Channels(ctx)
    inbox: queue.SimpleQueue[tuple[str, bytes, int]] = queue.SimpleQueue()
    try:
        with open_session(zenoh_config) as session:
            # The map server's snapshot first: it is M(k) now, and the deltas that follow apply
            # to it; the prior map's G_0 is right only for a fleet that has not started yet.
            grid = _snapshot_grid(session, namespace)
            if grid is None and map_yaml is not None:
                occ = read_ros_map(Path(map_yaml), cfg.grid.resolution_m)
                grid = GridGraph.from_occupancy(occ, cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)
            conv = Converter(cfg=cfg, namespace=namespace, grid=GridState.from_graph(grid) if grid is not None else None,
                             map_period_s=map_period_s)
            sub = session.declare_subscriber(f"{namespace}/**", lambda s: inbox.put(
                (str(s.key_expr), s.payload.to_bytes(), wall_ns())))
            out(f"view: serving {namespace} on ws://{host}:{server.port} (open it in Foxglove: Open connection, "
                f"Foxglove WebSocket)" + ("" if grid is not None else "; no map yet (no --map, no map server)"))
            if on_ready is not None:
                on_ready(server.port)
            deadline = time.monotonic() + duration_s
            next_query = time.monotonic() + 5.0
            try:
                while not stop.is_set() and time.monotonic() < deadline:
                    try:
                        key, payload, t_ns = inbox.get(timeout=0.1)
                    except queue.Empty:
                        continue
                    if conv.grid is None and key.endswith("/" + key_of(MapDelta)) and time.monotonic() >= next_query:
                        # a map server has appeared: start the grid from its snapshot
                        next_query = time.monotonic() + 5.0
                        g = _snapshot_grid(session, namespace, timeout_s=1.0)
                        if g is not None:
                            conv.grid = GridState.from_graph(g)
                            out(f"view: map from the map server's snapshot (version {g.version})")
                    for topic, msg, t in conv.convert(key, payload, t_ns):
                        channels.log(topic, msg, t)
            finally:
                sub.undeclare()
    finally:
        channels.close()
        server.stop()
    return dict(channels.counts)

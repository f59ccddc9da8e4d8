"""``fleet export --ros2``: a fleet log as a rosbag2 bag that ROS 2 tools open.

The bag is a directory with ``metadata.yaml`` and one MCAP file, written by rosbags: CDR
messages, each channel's schema the ``ros2msg`` text of its type with its dependencies, the
RIHS01 type hash and the offered QoS in the metadata. Frames follow REP-105, one tree per
robot under the common ``map``:

    map -> robot_N/odom -> robot_N/base_link -> robot_N/base_scan

``map -> robot_N/odom`` is the identity (the fleet's poses are ground truth, so odometry
never drifts from the map) and ``base_link -> base_scan`` too (the LiDAR sits at the
robot's centre); both go once per robot on ``/tf_static``. Topics:

| topic | type | from |
|---|---|---|
| ``/clock`` | rosgraph_msgs/Clock | ``world/clock`` (play with ``--clock`` or use these, ``use_sim_time``) |
| ``/map`` | nav_msgs/OccupancyGrid, transient local | G_0 from the prior map, then ``map/delta`` (at most one per ``map_period_s``, and the last) |
| ``/tf``, ``/tf_static`` | tf2_msgs/TFMessage | ``world/clock`` (its row of robot N): ``robot_N/odom -> robot_N/base_link`` |
| ``/robot_N/odom`` | nav_msgs/Odometry | ``world/clock`` (the pose, v and w of its row of robot N) |
| ``/robot_N/scan`` | sensor_msgs/LaserScan in ``robot_N/base_scan`` | ``world/robot/N/scan`` |
| ``/robot_N/plan`` | nav_msgs/Path in ``map`` | ``robot/N/path`` |
| ``/fleet/zones`` | visualization_msgs/MarkerArray | the scenario's zones (once, at the start) |
| ``/fleet/holds`` | visualization_msgs/MarkerArray | ``robot/N/status`` holds (disks), when they change |

Times: as in the Foxglove export, every message's time and header stamp is ``t0 + stamp``
(``t0`` the recording's first wall-clock time minus its first simulated stamp).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleet.config import FleetConfig
from fleet.errors import DecodeError, FleetError, LogError
from fleet.logs.foxglove import GridState, robot_frames
from fleet.messages import (
    Clock,
    MapDelta,
    Message,
    RobotState,
    RobotStatus,
    Scan,
    key_suffix,
    message_type_for_key,
)
from fleet.messages import Path as PathMsg
from fleet.ros2 import rmw
from fleet.ros2 import types as T
from fleet.logs.reader import iter_messages, read_metadata, recorded_counts
from fleet.logs.report import find_prior_map, initial_graph, run_config, scenario_info

MAP_FRAME = "map"
TOPIC_CLOCK = "/clock"
TOPIC_MAP = "/map"
TOPIC_TF = "/tf"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_ZONES = "/fleet/zones"
TOPIC_HOLDS = "/fleet/holds"

_PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
            (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]


def topic_types(robot_ids: list[int]) -> dict[str, str]:
    """Every topic the export writes for these robots, with its ROS type."""
    out = {TOPIC_CLOCK: T.CLOCK, TOPIC_MAP: T.OCCUPANCY_GRID, TOPIC_TF: T.TF_MESSAGE, TOPIC_TF_STATIC: T.TF_MESSAGE,
           TOPIC_ZONES: T.MARKER_ARRAY, TOPIC_HOLDS: T.MARKER_ARRAY}
    for r in robot_ids:
        out[f"/robot_{r}/odom"] = T.ODOMETRY
        out[f"/robot_{r}/scan"] = T.LASER_SCAN
        out[f"/robot_{r}/plan"] = T.PATH
    return out


#: Offered QoS of each topic kind: latched ones transient local, the rest reliable depth 10.
LATCHED_TOPICS = (TOPIC_MAP, TOPIC_TF_STATIC, TOPIC_ZONES)


def occupancy_data(grid: Any) -> np.ndarray:
    """int8 (rows, cols) of a :class:`fleet.logs.foxglove.GridState`: 100 evidence of an
    obstacle, -1 unknown, 0 free (row 0 at the origin, rows along +y, as ROS has it)."""
    data = np.zeros(grid.occ.size, np.int8)
    data[~grid.known] = -1
    data[grid.occ] = 100
    return data.reshape(grid.shape)


@dataclass
class BagConverter:
    """Fleet messages in, ``(topic, ROS type, rosbags message, time ns)`` out.

    ``grid`` is G_0 as a :class:`fleet.logs.foxglove.GridState` (optional); ``zones`` name ->
    (x, y) m. Pure: no files, no clocks.
    """

    cfg: FleetConfig = field(default_factory=FleetConfig)
    namespace: str | None = None
    grid: Any = None
    zones: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    map_period_s: float = 1.0
    undecodable: int = 0
    _suffix: dict[str, str | None] = field(default_factory=dict)
    _started: bool = False
    _static_done: set[int] = field(default_factory=set)
    _holds: dict[int, tuple[tuple[float, ...], ...]] = field(default_factory=dict)
    _hold_slots: dict[int, int] = field(default_factory=dict)
    _last_grid_stamp: float = -math.inf
    _grid_dirty: bool = False
    _last_clock_tick: int = -1

    def start(self, t_ns: int) -> list[tuple[str, str, Any, int]]:
        """What goes out before the first message: the zones and G_0."""
        self._started = True
        out: list[tuple[str, str, Any, int]] = []
        t = t_ns * 1e-9
        if self.zones:
            ms = []
            for i, (name, (x, y)) in enumerate(sorted(self.zones.items())):
                ms.append(T.marker(t, MAP_FRAME, "zones", 2 * i, T.MARKER_CYLINDER, x=x, y=y, scale=(0.5, 0.5, 0.02),
                                   rgba=(1.0, 0.6, 0.1, 0.6)))
                ms.append(T.marker(t, MAP_FRAME, "zone_names", 2 * i + 1, 9, x=x, y=y, scale=(0.0, 0.0, 0.25),
                                   rgba=(0.0, 0.0, 0.0, 1.0), text=name))  # 9: TEXT_VIEW_FACING
            out.append((TOPIC_ZONES, T.MARKER_ARRAY, T.marker_array(ms), t_ns))
        if self.grid is not None:
            out.append(self._map(t_ns))
        return out

    def finish(self, t_ns: int) -> list[tuple[str, str, Any, int]]:
        """The grid after the last delta, if it changed since it last went out."""
        if self.grid is not None and self._grid_dirty:
            self._grid_dirty = False
            return [self._map(t_ns)]
        return []

    def convert(self, key: str, payload: bytes, t_ns: int) -> list[tuple[str, str, Any, int]]:
        """The ROS messages of one fleet message (key, msgpack payload), stamped ``t_ns``."""
        out = [] if self._started else self.start(t_ns)
        if key not in self._suffix:
            self._suffix[key] = key_suffix(key, self.namespace)
        suffix = self._suffix[key]
        cls = message_type_for_key(suffix) if suffix is not None else None
        if cls not in (RobotState, Scan, PathMsg, RobotStatus, MapDelta, Clock):
            return out
        try:
            msg: Message = cls.decode(payload)
        except DecodeError:
            self.undecodable += 1
            return out
        t = t_ns * 1e-9
        if isinstance(msg, RobotState):  # a log recorded before the states moved into the clock
            out += self._state(msg, t, t_ns)
        elif isinstance(msg, Scan):
            _, _, laser = robot_frames(msg.robot_id)
            out.append((f"/robot_{msg.robot_id}/scan", T.LASER_SCAN,
                        T.laser_scan(t, laser, msg.angle_min, msg.angle_increment, msg.range_min, msg.range_max,
                                     msg.ranges), t_ns))
        elif isinstance(msg, PathMsg):
            out.append((f"/robot_{msg.robot_id}/plan", T.PATH, T.path_msg(t, MAP_FRAME, msg.points), t_ns))
        elif isinstance(msg, RobotStatus):
            holds = tuple(tuple(round(float(v), 4) for v in row) for row in np.asarray(msg.holds).reshape(-1, 3))
            if self._holds.get(msg.robot_id) != holds:
                self._holds[msg.robot_id] = holds
                out.append((TOPIC_HOLDS, T.MARKER_ARRAY, self._hold_markers(msg.robot_id, holds, t), t_ns))
        elif isinstance(msg, Clock):
            for st in msg.robot_states():
                out += self._state(st, t, t_ns)
            if msg.tick > self._last_clock_tick:
                self._last_clock_tick = msg.tick
                out.append((TOPIC_CLOCK, T.CLOCK, T.clock_msg(t), t_ns))
        elif isinstance(msg, MapDelta) and self.grid is not None:
            if msg.version <= self.grid.version:
                return out
            if len(msg.cells) and self.grid.apply(msg.cells, msg.values, msg.version):
                self._grid_dirty = True
            if self._grid_dirty and msg.stamp - self._last_grid_stamp >= self.map_period_s - 1e-9:
                self._last_grid_stamp = msg.stamp
                out.append(self._map(t_ns))
        return out

    def _state(self, st: RobotState, t: float, t_ns: int) -> list[tuple[str, str, Any, int]]:
        """``/tf`` and ``/robot_N/odom`` of one robot state (and ``/tf_static`` the first time)."""
        odom, base, laser = robot_frames(st.robot_id)
        out = []
        if st.robot_id not in self._static_done:
            self._static_done.add(st.robot_id)
            out.append((TOPIC_TF_STATIC, T.TF_MESSAGE, T.tf_message([
                T.transform(t, MAP_FRAME, odom, 0.0, 0.0, 0.0), T.transform(t, base, laser, 0.0, 0.0, 0.0)]), t_ns))
        out.append((TOPIC_TF, T.TF_MESSAGE, T.tf_message([T.transform(t, odom, base, st.x, st.y, st.theta)]), t_ns))
        out.append((f"/robot_{st.robot_id}/odom", T.ODOMETRY,
                    T.odometry(t, odom, base, st.x, st.y, st.theta, st.v, st.w), t_ns))
        return out

    def _map(self, t_ns: int) -> tuple[str, str, Any, int]:
        self._grid_dirty = False
        g = self.grid
        return (TOPIC_MAP, T.OCCUPANCY_GRID,
                T.occupancy_grid(t_ns * 1e-9, MAP_FRAME, g.resolution_m, g.origin_xy_m, occupancy_data(g),
                                  float(getattr(g, "yaw_rad", 0.0))), t_ns)

    def _hold_markers(self, rid: int, holds: tuple[tuple[float, ...], ...], t: float) -> Any:
        # One slot per hold ever shown for this robot; slots beyond the current holds are deleted.
        r, g, b = _PALETTE[(rid - 1) % len(_PALETTE)]
        slots = max(self._hold_slots.get(rid, 0), len(holds))
        self._hold_slots[rid] = slots
        ms = []
        for i in range(slots):
            if i < len(holds):
                x, y, rad = holds[i]
                ms.append(T.marker(t, MAP_FRAME, f"robot_{rid}/holds", i, T.MARKER_CYLINDER, x=x, y=y,
                                   scale=(2 * rad, 2 * rad, 0.01), rgba=(r, g, b, 0.35 if i == 0 else 0.2)))
            else:
                ms.append(T.marker(t, MAP_FRAME, f"robot_{rid}/holds", i, T.MARKER_CYLINDER, action=2))  # DELETE
        return T.marker_array(ms)


@dataclass
class BagExportResult:
    """What :func:`export_ros2_bag` wrote: messages per topic, notes, and the LogError that
    cut the input short (``None`` when it was read to its end)."""

    bag_dir: Path
    counts: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    error: LogError | None = None

    @property
    def messages(self) -> int:
        return sum(self.counts.values())


def _qos_for(topic: str) -> Any:
    """The offered QoS recorded in metadata.yaml (rosbags' Qos of our rmw profile)."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    q = rmw.LATCHED if topic in LATCHED_TOPICS else rmw.RELIABLE_10
    inf = QosTime(*rmw.DURATION_INFINITE)
    return Qos(history=QosHistory(int(q.history)), depth=q.depth, reliability=QosReliability(int(q.reliability)),
               durability=QosDurability(int(q.durability)), deadline=inf, lifespan=inf,
               liveliness=QosLiveliness(int(q.liveliness)), liveliness_lease_duration=inf,
               avoid_ros_namespace_conventions=False)


def _robot_ids(meta: Mapping[str, Mapping[str, str]], src: Path) -> list[int]:
    """The robots of the run: from the recorded counts' keys, else by reading the keys once."""
    import re

    keys = list((recorded_counts(src) or {}).keys())
    if not keys:
        try:
            keys = sorted({m.key for m in iter_messages(src)})
        except LogError:
            pass
    # A robot's own keys: its scans and commands (and its states, in logs from before they were rows of the clock).
    found = (re.search(r"(?:^|/)(?:world/robot/(\d+)/(?:state|scan)|robot/(\d+)/cmd)$", k) for k in keys)
    return sorted({int(m.group(1) or m.group(2)) for m in found if m})


def export_ros2_bag(src: Path, out_dir: Path, map_yaml: Path | None = None,
                    map_period_s: float = 1.0) -> BagExportResult:
    """Write the rosbag2 directory ``out_dir`` (which must not exist) from the fleet log ``src``.

    A damaged ``src`` is exported up to the damage (``error`` says where); the bag is always
    complete. Raises FleetError if ``out_dir`` exists, LogError if ``src`` is unreadable.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    out_dir = Path(out_dir)
    if out_dir.exists():
        raise FleetError("exists already; a bag is written into a new directory", file=str(out_dir))
    meta = read_metadata(src)
    rec = meta.get("fleet", {})
    cfg = run_config(rec)
    notes: list[str] = []
    occ, note = find_prior_map(rec, Path(src), map_yaml, cfg.grid.resolution_m)
    grid = GridState.from_graph(initial_graph(occ, cfg)) if occ is not None else None
    if occ is None and note:
        notes.append(note + " (no /map topic)")
    ns = rec.get("namespace")
    conv = BagConverter(cfg=cfg, namespace=ns.strip("/") if ns else None, grid=grid, zones=scenario_info(rec).zones,
                        map_period_s=map_period_s)
    result = BagExportResult(bag_dir=out_dir, notes=notes)
    types = topic_types(_robot_ids(meta, Path(src)))
    store = T.typestore()
    try:
        writer = Writer(out_dir, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
    except Exception as exc:  # rosbags' WriterError, OSError
        raise LogError(f"cannot create the bag: {exc}", file=str(out_dir)) from exc
    conns: dict[str, Any] = {}

    def write(topic: str, ros_type: str, msg: Any, t_ns: int) -> None:
        if topic not in conns:
            if types.get(topic, ros_type) != ros_type:
                raise FleetError(f"topic {topic} has type {types[topic]}, not {ros_type}")
            conns[topic] = writer.add_connection(topic, ros_type, typestore=store, msgdef=T.msgdef(ros_type),
                                                 rihs01=T.type_hash(ros_type), offered_qos_profiles=[_qos_for(topic)])
        writer.write(conns[topic], t_ns, T.serialize(msg, ros_type))
        result.counts[topic] = result.counts.get(topic, 0) + 1

    offset_ns: int | None = None
    last_ns = 0
    try:
        try:
            for m in iter_messages(src):
                if offset_ns is None:
                    offset_ns = m.log_time_ns - m.publish_time_ns
                t_ns = offset_ns + m.publish_time_ns
                last_ns = max(last_ns, t_ns)
                for item in conv.convert(m.key, m.payload, t_ns):
                    write(*item)
        except LogError as exc:
            result.error = exc
        for item in conv.finish(last_ns):
            write(*item)
    finally:
        writer.close()
    if conv.undecodable:
        result.notes.append(f"{conv.undecodable} messages could not be decoded and were left out")
    return result

"""``fleet ros2 bridge``: the live fleet as ROS 2 topics on rmw_zenoh keys, for RViz2.

Subscribes to ``NAMESPACE/**`` and publishes what ``fleet export --ros2`` writes into a bag
(:class:`fleet.logs.ros2bag.BagConverter`: ``/map``, ``/tf``, ``/tf_static``,
``/robot_N/odom``, ``/robot_N/scan``, ``/robot_N/plan``, ``/fleet/zones``,
``/fleet/holds``), from a ROS node ``/fleet_bridge`` whose liveliness tokens make it appear
in ``ros2 node list`` / ``ros2 topic list``. Stamps are the wall clock at receipt (ROS time
of a robot fleet); there is no ``/clock``.

``/map``, ``/tf_static`` and ``/fleet/zones`` are transient local (depth 1), as a map server
and a static broadcaster publish them: RViz2 started later still gets them. ``/tf_static``
carries every robot's static transforms in one message, as tf2's static broadcaster does.
The grid starts from the map server's snapshot (or the prior map ``--map``) and follows the
deltas.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from fleet.config import FleetConfig
from fleet.messages import MapDelta, key_of
from fleet.logs.ros2bag import (
    LATCHED_TOPICS,
    TOPIC_CLOCK,
    TOPIC_TF_STATIC,
    BagConverter,
)
from fleet.grid import GridGraph
from fleet.logs.foxglove import GridState, _snapshot_grid
from fleet.mapio import read_ros_map
from fleet.ros2 import rmw, types as T
from fleet.runtime.rmw_zenoh import RosNode, RosPublisher


def run_ros2_bridge(fleet_session: Any, ros_session: Any, namespace: str, stop: threading.Event,
                    log: logging.Logger, *, domain_id: int = 0, distro: str = "jazzy", map_yaml: Path | None = None,
                    zones: Mapping[str, tuple[float, float]] | None = None, map_period_s: float = 1.0,
                    duration_s: float = math.inf, wall_ns: Callable[[], int] = time.time_ns,
                    on_ready: Callable[[], None] | None = None) -> dict[str, int]:
    """Bridge ``namespace`` until ``stop`` (or ``duration_s`` wall seconds); returns messages
    published per topic."""
    cfg = FleetConfig()
    grid = _snapshot_grid(fleet_session, namespace)
    if grid is None and map_yaml is not None:
        grid = GridGraph.from_occupancy(read_ros_map(Path(map_yaml), cfg.grid.resolution_m), cfg.grid.inflation_radius_m,
                                        cfg.grid.unknown_is_obstacle)
    conv = BagConverter(cfg=cfg, namespace=namespace, grid=GridState.from_graph(grid) if grid is not None else None,
                        zones=dict(zones or {}), map_period_s=map_period_s)
    ros = RosNode(ros_session, domain_id, "/", "fleet_bridge", distro=distro, log=log)
    pubs: dict[str, RosPublisher] = {}
    counts: dict[str, int] = {}
    statics: dict[str, Any] = {}  # child frame -> TransformStamped
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    sub = fleet_session.declare_subscriber(f"{namespace}/**",
                                           lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes())))

    def publish(topic: str, ros_type: str, msg: Any) -> None:
        if topic == TOPIC_CLOCK:
            return
        if topic == TOPIC_TF_STATIC:
            for tf in msg.transforms:
                statics[tf.child_frame_id] = tf
            msg = T.tf_message(list(statics.values()))
        if topic not in pubs:
            pubs[topic] = ros.publisher(topic, ros_type, rmw.LATCHED if topic in LATCHED_TOPICS else rmw.RELIABLE_10)
        pubs[topic].put(msg)
        counts[topic] = counts.get(topic, 0) + 1

    log.info("ros2 bridge: %s -> domain %d%s", namespace, domain_id, "" if grid is not None else
             " (no map yet: no map server answered and no --map)")
    if on_ready is not None:
        on_ready()
    deadline = time.monotonic() + duration_s
    next_query = time.monotonic() + 5.0
    try:
        while not stop.is_set() and time.monotonic() < deadline:
            try:
                key, payload = inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            if conv.grid is None and key.endswith("/" + key_of(MapDelta)) and time.monotonic() >= next_query:
                next_query = time.monotonic() + 5.0
                g = _snapshot_grid(fleet_session, namespace, timeout_s=1.0)
                if g is not None:
                    conv.grid = GridState.from_graph(g)
                    log.info("ros2 bridge: map from the map server's snapshot (version %d)", g.version)
            for topic, ros_type, msg, _t in conv.convert(key, payload, wall_ns()):
                publish(topic, ros_type, msg)
    finally:
        sub.undeclare()
        ros.close()
    return counts

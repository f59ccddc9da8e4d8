"""Scenario files: one experiment (map, robots, zones, ground-truth obstacles, tasks).

The format is documented in ``docs/scenario.md``. :func:`parse_scenario` is pure (text in,
dataclasses out); :func:`load_scenario` is the thin file wrapper. Checks that need the map
(a pose inside a wall, a zone off the graph) are in :func:`check_against_map`.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from fleet.config import unknown_key_reason
from fleet.errors import ConfigError
from fleet.files import read_text
from fleet.grid import label_components
from fleet.mapio import grid_units_to_world, world_to_grid_units

#: Robot ids travel as int32 in every message.
MAX_ROBOT_ID = 2**31 - 1

OBSTACLE_KINDS = ("box", "disk", "walker")


@dataclass(frozen=True)
class RobotSpec:
    """One robot: its id (a positive integer) and initial pose (x m, y m, theta rad)."""

    id: int
    pose: tuple[float, float, float]


@dataclass(frozen=True)
class ObstacleSpec:
    """Ground truth that the prior map does not show.

    ``box``: ``center`` (m) and ``size`` (m, width along x and height along y);
    ``disk``: ``center`` and ``radius`` (m); ``walker``: a disk of ``radius`` that walks
    ``route`` back and forth at ``speed`` (m/s). Each exists from ``appear_s`` to
    ``vanish_s`` (simulated seconds; ``None`` for always).
    """
    kind: str
    center: tuple[float, float] = (0.0, 0.0)
    size: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.0
    speed: float = 0.0
    route: tuple[tuple[float, float], ...] = ()
    appear_s: float | None = None
    vanish_s: float | None = None

    def present_at(self, t_s: float) -> bool:
        """Whether the obstacle exists at simulated time ``t_s``."""
        if self.appear_s is not None and t_s < self.appear_s:
            return False
        if self.vanish_s is not None and t_s >= self.vanish_s:
            return False
        return True


@dataclass(frozen=True)
class TaskList:
    """A robot's fixed list of zones, visited in order; then it idles where it is."""

    robot: int
    zones: tuple[str, ...]


@dataclass(frozen=True)
class Scenario:
    """One experiment. ``map_yaml`` is absolute (resolved against the scenario file)."""

    name: str
    source: str
    map_yaml: Path
    robots: tuple[RobotSpec, ...]
    zones: Mapping[str, tuple[float, float]]
    obstacles: tuple[ObstacleSpec, ...] = ()
    tasks: tuple[TaskList, ...] = ()
    #: In the world, unknown cells of the map are solid unless this is true.
    unknown_is_open: bool = False
    #: The text it was parsed from, recorded in the MCAP metadata.
    text: str = field(default="", repr=False, compare=False)
    #: The ``[config]`` table: configuration overrides under the configuration file and ``--set``.
    config: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def robot_ids(self) -> list[int]:
        return [r.id for r in self.robots]

    def task_list(self, robot_id: int) -> TaskList | None:
        for t in self.tasks:
            if t.robot == robot_id:
                return t
        return None


_TOP_KEYS = ("name", "map", "robots", "zones", "obstacles", "tasks", "config")
_MAP_KEYS = ("yaml", "unknown_is_open")
_ROBOT_KEYS = ("id", "pose")
_OBSTACLE_KEYS = ("kind", "center", "size", "radius", "speed", "route", "appear_s", "vanish_s")
_TASK_KEYS = ("robot", "zones")


def load_scenario(path: Path, map_override: Path | None = None) -> Scenario:
    """Read and parse the scenario file at ``path`` (the only function here that opens a file)."""
    path = Path(path)
    text = read_text(path, "scenario")
    scenario = parse_scenario(text, source=str(path), base_dir=path.resolve().parent)
    if map_override is not None:
        scenario = replace(scenario, map_yaml=Path(map_override).resolve())
    return scenario


def parse_scenario(text: str, source: str, base_dir: Path) -> Scenario:
    """Parse scenario TOML ``text``; relative map paths resolve against ``base_dir``."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", file=source) from None
    _check_keys(raw, _TOP_KEYS, source, "")

    map_raw = raw.get("map")
    if not isinstance(map_raw, Mapping):
        raise ConfigError("missing [map] table with yaml = \"...\"", file=source, field="map")
    _check_keys(map_raw, _MAP_KEYS, source, "map.")
    yaml_rel = _string(map_raw.get("yaml"), source, "map.yaml")
    map_yaml = (base_dir / yaml_rel).resolve()
    unknown_is_open = map_raw.get("unknown_is_open", False)
    if not isinstance(unknown_is_open, bool):
        raise ConfigError(f"expected true or false, got {unknown_is_open!r}", file=source, field="map.unknown_is_open")

    config_raw = raw.get("config", {})
    if not isinstance(config_raw, Mapping):
        raise ConfigError("expected a table of configuration sections", file=source, field="config")

    robots_raw = raw.get("robots", [])
    if not isinstance(robots_raw, list) or not robots_raw:
        raise ConfigError("needs at least one [[robots]] entry", file=source, field="robots")
    robots = []
    seen: set[int] = set()
    for i, r in enumerate(robots_raw):
        where = f"robots[{i}]."
        if not isinstance(r, Mapping):
            raise ConfigError("expected a table", file=source, field=f"robots[{i}]")
        _check_keys(r, _ROBOT_KEYS, source, where)
        rid = r.get("id")
        if isinstance(rid, bool) or not isinstance(rid, int) or not 1 <= rid <= MAX_ROBOT_ID:
            raise ConfigError(f"expected a positive integer up to {MAX_ROBOT_ID} (messages carry it as int32), got {rid!r}",
                              file=source, field=f"{where}id")
        if rid in seen:
            raise ConfigError(f"robot id {rid} appears twice", file=source, field=f"{where}id")
        seen.add(rid)
        pose = _numbers(r.get("pose"), 3, source, f"{where}pose")
        robots.append(RobotSpec(id=rid, pose=(pose[0], pose[1], pose[2])))

    zones_raw = raw.get("zones", {})
    if not isinstance(zones_raw, Mapping):
        raise ConfigError("expected a table of name = [x, y]", file=source, field="zones")
    zones = {}
    for name, xy in zones_raw.items():
        v = _numbers(xy, 2, source, f"zones.{name}")
        zones[str(name)] = (v[0], v[1])

    obstacles = tuple(
        _parse_obstacle(o, source, f"obstacles[{i}].") for i, o in enumerate(_list(raw.get("obstacles", []), source, "obstacles"))
    )

    tasks = []
    task_robots: set[int] = set()
    for i, t in enumerate(_list(raw.get("tasks", []), source, "tasks")):
        where = f"tasks[{i}]."
        if not isinstance(t, Mapping):
            raise ConfigError("expected a table", file=source, field=f"tasks[{i}]")
        _check_keys(t, _TASK_KEYS, source, where)
        rid = t.get("robot")
        if rid not in seen:
            raise ConfigError(f"no robot with id {rid!r} in [[robots]]", file=source, field=f"{where}robot")
        if rid in task_robots:
            raise ConfigError(f"robot {rid} has two task lists", file=source, field=f"{where}robot")
        task_robots.add(rid)
        names = t.get("zones")
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise ConfigError("expected a non-empty list of zone names", file=source, field=f"{where}zones")
        for n in names:
            if n not in zones:
                raise ConfigError(unknown_key_reason(n, zones).replace("unknown key", "unknown zone"), file=source,
                                  field=f"{where}zones")
        tasks.append(TaskList(robot=rid, zones=tuple(names)))

    if not zones and len(tasks) < len(robots):
        raise ConfigError("the scheduler needs at least one zone", file=source, field="zones")
    name = raw.get("name", Path(source).stem)
    return Scenario(
        name=_string(name, source, "name"),
        source=source,
        map_yaml=map_yaml,
        robots=tuple(robots),
        zones=zones,
        obstacles=obstacles,
        tasks=tuple(tasks),
        unknown_is_open=unknown_is_open,
        text=text,
        config=dict(config_raw),
    )


def _parse_obstacle(o: Any, source: str, where: str) -> ObstacleSpec:
    if not isinstance(o, Mapping):
        raise ConfigError("expected a table", file=source, field=where.rstrip("."))
    _check_keys(o, _OBSTACLE_KEYS, source, where)
    kind = o.get("kind")
    if kind not in OBSTACLE_KINDS:
        raise ConfigError(f"expected one of {', '.join(OBSTACLE_KINDS)}, got {kind!r}", file=source, field=f"{where}kind")
    kw: dict[str, Any] = {"kind": kind}
    for key in ("appear_s", "vanish_s"):
        if key in o:
            kw[key] = _number(o[key], source, f"{where}{key}", minimum=0.0)
    if kw.get("appear_s") is not None and kw.get("vanish_s") is not None and kw["vanish_s"] <= kw["appear_s"]:
        raise ConfigError("must be later than appear_s", file=source, field=f"{where}vanish_s")
    required = {"box": ("center", "size"), "disk": ("center", "radius"), "walker": ("radius", "speed", "route")}[kind]
    allowed = set(required) | {"kind", "appear_s", "vanish_s"}
    for key in o:
        if key not in allowed:
            raise ConfigError(f"not used by a {kind} (it takes {', '.join(required)})", file=source, field=f"{where}{key}")
    for key in required:
        if key not in o:
            raise ConfigError(f"a {kind} needs {key}", file=source, field=f"{where}{key}")
    if "center" in o:
        c = _numbers(o["center"], 2, source, f"{where}center")
        kw["center"] = (c[0], c[1])
    if "size" in o:
        s = _numbers(o["size"], 2, source, f"{where}size")
        if min(s) <= 0:
            raise ConfigError("both sides must be > 0", file=source, field=f"{where}size")
        kw["size"] = (s[0], s[1])
    if "radius" in o:
        kw["radius"] = _number(o["radius"], source, f"{where}radius", minimum=1e-3)
    if "speed" in o:
        kw["speed"] = _number(o["speed"], source, f"{where}speed", minimum=0.0)
    if "route" in o:
        route = _list(o["route"], source, f"{where}route")
        if len(route) < 2:
            raise ConfigError("needs at least two points", file=source, field=f"{where}route")
        pts = tuple(tuple(_numbers(p, 2, source, f"{where}route[{j}]")) for j, p in enumerate(route))
        kw["route"] = pts
        kw["center"] = pts[0]
    return ObstacleSpec(**kw)


def with_extra_robots(scenario: Scenario, total: int, starts: Sequence[tuple[float, float, float]]) -> Scenario:
    """Grow the scenario to ``total`` robots, placing new ones on the free ``starts`` given.

    Starts closer than 1 m to an existing robot are skipped.
    """
    if total <= len(scenario.robots):
        return replace(scenario, robots=scenario.robots[:total]) if total > 0 else scenario
    robots = list(scenario.robots)
    next_id = max(r.id for r in robots) + 1
    for pose in starts:
        if len(robots) >= total:
            break
        if all(math.hypot(pose[0] - r.pose[0], pose[1] - r.pose[1]) >= 1.0 for r in robots):
            robots.append(RobotSpec(id=next_id, pose=(float(pose[0]), float(pose[1]), float(pose[2]))))
            next_id += 1
    if len(robots) < total:
        raise ConfigError(f"only room for {len(robots)} robots on the free start cells", file=scenario.source,
                          field="--robots")
    return replace(scenario, robots=tuple(robots))


def check_against_map(scenario: Scenario, vertices: np.ndarray, origin_xy_m: tuple[float, float], resolution_m: float,
                      occupied: np.ndarray, yaw_rad: float = 0.0, *, vertex_check: bool = True) -> None:
    """Refuse poses outside the map or inside a wall, and zones that are not vertices of G_0.

    ``vertices`` is M(0) (rows, cols) and ``occupied`` the map's obstacle cells, both with
    row 0 the bottom row of the image; the grid lies in the world as (8) places it, rotated
    by ``yaw_rad`` about ``origin_xy_m``. The scenario's points are world coordinates.
    ``vertex_check=False`` leaves the vertex test to :func:`check_reachable`, which says how
    far off and which inflation would do.
    """
    rows, cols = vertices.shape

    def cell(x: float, y: float) -> tuple[int, int] | None:
        u, v = world_to_grid_units(np.array([x, y]), origin_xy_m, resolution_m, yaw_rad)
        c, r = int(math.floor(u)), int(math.floor(v))
        return (r, c) if 0 <= r < rows and 0 <= c < cols else None

    for i, robot in enumerate(scenario.robots):
        rc = cell(robot.pose[0], robot.pose[1])
        where = f"robots[{i}].pose"
        if rc is None:
            raise ConfigError(f"({robot.pose[0]}, {robot.pose[1]}) is outside the map", file=scenario.source, field=where)
        if occupied[rc]:
            raise ConfigError(f"({robot.pose[0]}, {robot.pose[1]}) is inside a wall", file=scenario.source, field=where)
        if vertex_check and not vertices[rc]:
            raise ConfigError(f"({robot.pose[0]}, {robot.pose[1]}) is too close to an obstacle (not a vertex of G_0)",
                              file=scenario.source, field=where)
    for name, (x, y) in scenario.zones.items():
        rc = cell(x, y)
        if rc is None:
            raise ConfigError(f"({x}, {y}) is outside the map", file=scenario.source, field=f"zones.{name}")
        if vertex_check and not vertices[rc]:
            raise ConfigError(f"({x}, {y}) is not on the graph (an obstacle or unknown space within the inflation "
                              "radius)", file=scenario.source, field=f"zones.{name}")


def _check_keys(raw: Mapping[str, Any], known: Sequence[str], source: str, prefix: str) -> None:
    for key in raw:
        if key not in known:
            raise ConfigError(unknown_key_reason(key, known), file=source, field=f"{prefix}{key}")


def _list(value: Any, source: str, name: str) -> list[Any]:
    if not isinstance(value, list):
        raise ConfigError(f"expected a list, got {type(value).__name__}", file=source, field=name)
    return value


def _string(value: Any, source: str, name: str) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"expected a non-empty string, got {value!r}", file=source, field=name)
    return value


def _number(value: Any, source: str, name: str, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"expected a finite number, got {value!r}", file=source, field=name)
    if minimum is not None and value < minimum:
        raise ConfigError(f"must be >= {minimum}, got {value}", file=source, field=name)
    return float(value)


def _numbers(value: Any, n: int, source: str, name: str) -> list[float]:
    if not isinstance(value, list) or len(value) != n:
        raise ConfigError(f"expected a list of {n} numbers, got {value!r}", file=source, field=name)
    return [_number(v, source, f"{name}[{i}]") for i, v in enumerate(value)]


def check_reachable(scenario: Scenario, vertices_at: Callable[[float], np.ndarray], inflation_m: float,
                    origin_xy_m: tuple[float, float], resolution_m: float, smallest_safe_m: float,
                    yaw_rad: float = 0.0) -> None:
    """Refuse a scenario whose starts and zones do not all lie in one connected component of
    G_0 (the planner's 4-adjacency, :func:`fleet.grid.label_components`).

    ``vertices_at(r)`` is M(0) for inflation radius r (m); ``inflation_m`` the configured one.
    The main component holds the most starts and zones (ties: the larger component). The
    error names the first start or zone outside it, its distance to the nearest vertex of the
    main component, and the largest inflation that connects it (to 1 mm), beside
    ``smallest_safe_m``, the smallest one the safety inequality allows for this robot.
    Call it after :func:`check_against_map` (every start and zone is a vertex).
    """
    from scipy import ndimage

    vertices = vertices_at(inflation_m)
    labels = label_components(vertices)
    rows, cols = vertices.shape

    def cell(x: float, y: float) -> tuple[int, int]:
        u, v = world_to_grid_units(np.array([x, y]), origin_xy_m, resolution_m, yaw_rad)
        c, r = int(math.floor(u)), int(math.floor(v))
        return (min(max(r, 0), rows - 1), min(max(c, 0), cols - 1))

    items: list[tuple[str, float, float]] = [(f"robots[{i}].pose", r.pose[0], r.pose[1])
                                             for i, r in enumerate(scenario.robots)]
    items += [(f"zones.{name}", x, y) for name, (x, y) in scenario.zones.items()]
    item_labels = [int(labels[cell(x, y)]) for _, x, y in items]
    counts: dict[int, int] = {}
    for lab in item_labels:
        if lab:  # 0: not a vertex at all
            counts[lab] = counts.get(lab, 0) + 1
    sizes = np.bincount(labels.reshape(-1))
    if len(sizes) < 2:
        raise ConfigError(f"G_0 has no vertex at grid.inflation_radius_m = {inflation_m:.3f} m (the smallest safe "
                          f"value for this robot is {smallest_safe_m:.2f} m)", file=scenario.source, field="map.yaml")
    if not counts:
        counts = {int(np.argmax(sizes[1:])) + 1: 0}
    main = max(counts, key=lambda lab: (counts[lab], int(sizes[lab]), -lab))
    outside = [(it, lab) for it, lab in zip(items, item_labels) if lab != main]
    if not outside:
        return
    (where, x, y), _ = outside[0]
    main_mask = labels == main
    # Distance (m) from the point to the nearest main-component cell centre.
    _, (nr, nc) = ndimage.distance_transform_edt(~main_mask, return_indices=True)
    r0, c0 = cell(x, y)
    mx, my = grid_units_to_world(np.array([nc[r0, c0] + 0.5, nr[r0, c0] + 0.5]), origin_xy_m, resolution_m, yaw_rad)
    gap = math.hypot(x - mx, y - my)
    anchor = next((cell(ix, iy) for (_, ix, iy), lab in zip(items, item_labels) if lab == main), None)
    if anchor is None:  # no start or zone in it: any of its cells (it only grows as R_F shrinks)
        flat = int(np.flatnonzero(main_mask)[0])
        anchor = (flat // cols, flat % cols)

    def connected(r_f: float) -> bool:
        lab = label_components(vertices_at(r_f))
        return bool(lab[r0, c0] != 0 and lab[r0, c0] == lab[anchor])

    lo, hi = 0.0, float(inflation_m)  # connected(lo) is tested first; hi is not connected
    if not connected(1e-9):
        link = "no inflation connects it (walled off)"
    else:
        lo = 1e-9
        while hi - lo > 5e-4:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if connected(mid) else (lo, mid)
        link = f"it connects for grid.inflation_radius_m <= {math.floor(lo * 1000) / 1000:.3f} m"
    what = "is not on the graph" if labels[r0, c0] == 0 else "cannot be reached from the other starts and zones"
    raise ConfigError(
        f"({x}, {y}) {what} for this robot: "
        f"{gap:.2f} m from the nearest vertex of the main component of G_0 at grid.inflation_radius_m = "
        f"{inflation_m:.3f} m; {link}, and the smallest safe value for this robot is {smallest_safe_m:.2f} m",
        file=scenario.source, field=where)

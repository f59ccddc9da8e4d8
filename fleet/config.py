"""The fleet's configuration: one TOML file loaded into frozen dataclasses.

Every parameter has its unit in its name. Defaults follow the paper's Section VI where the
paper gives a value, and ``docs/parameters.md`` explains each value the paper leaves open.
An unknown key is an error that names the nearest known key; an impossible value is an
error that names the key and the reason. ``--set section.key=value`` overrides any value.

This module opens no file itself: :func:`load_config` takes the TOML text (or ``None``) and
the name to report in errors.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Mapping, Sequence

from fleet.errors import ConfigError

#: Where a process connects, and the hub router listens, when told nothing: this machine.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

#: A value that follows from the rest of the configuration (``"auto"`` in TOML). Held as NaN
#: until :class:`FleetConfig` resolves it, so the field keeps its float type.
AUTO = math.nan
#: The keys that accept ``"auto"``.
AUTO_KEYS = ("grid.inflation_radius_m", "tasks.arrival_tolerance_m")


@dataclass(frozen=True)
class RobotModel:
    """A robot preset: the input bounds U and the covering disk of one commercial robot."""

    v_max_mps: float
    w_max_radps: float
    footprint_radius_m: float


#: ``robot.model`` presets (sources in docs/parameters.md: the ROBOTIS e-manual's specifications).
ROBOT_MODELS: dict[str, RobotModel] = {
    # 0.281 x 0.306 m, half-diagonal 0.208 m: today's defaults (the paper's robot).
    "turtlebot3_waffle": RobotModel(0.26, 1.82, 0.21),
    # 0.138 x 0.178 m; 0.105 m is the radius ROBOTIS' own Nav2 parameters give the Burger.
    "turtlebot3_burger": RobotModel(0.22, 2.84, 0.105),
}
DEFAULT_MODEL = "turtlebot3_waffle"


def is_auto(value: float) -> bool:
    """Whether ``value`` is the unresolved :data:`AUTO`."""
    return isinstance(value, float) and math.isnan(value)


def arrival_bound_m(resolution_m: float) -> float:
    """The design's arrival bound (m): the robot counts itself arrived once its centre is within
    C = sqrt(2) R of the path's last way-point (the centre of the zone's cell, Section III), and
    the zone lies within sqrt(2)/2 R of that centre: 1.5 sqrt(2) R in all."""
    return 1.5 * math.sqrt(2.0) * resolution_m


def smallest_safe_inflation_m(tube_m: float, b_m: float, footprint_m: float, resolution_m: float) -> float:
    """The smallest R_F with ``tube + b + footprint + sqrt(2)/2 R <= R_F``, rounded up to the
    next centimetre (the rounding absorbs floating-point noise of a whole number of cm)."""
    need = tube_m + b_m + footprint_m + math.sqrt(2.0) / 2.0 * resolution_m
    return math.ceil(round(need * 100.0, 9)) / 100.0


@dataclass(frozen=True)
class RobotConfig:
    """The robot's body and its input bounds U of (5).

    ``model`` names a preset (:data:`ROBOT_MODELS`) that gives every value not set by hand.
    """

    model: str = DEFAULT_MODEL
    v_max_mps: float = AUTO
    w_max_radps: float = AUTO
    #: Radius of the disk that covers the body (a TurtleBot3 Waffle is 0.281 x 0.306 m,
    #: half-diagonal 0.208 m).
    footprint_radius_m: float = AUTO

    def __post_init__(self) -> None:
        preset = ROBOT_MODELS.get(self.model)
        if preset is None:
            return  # validate() names the key
        for name in ("v_max_mps", "w_max_radps", "footprint_radius_m"):
            if is_auto(getattr(self, name)):
                object.__setattr__(self, name, getattr(preset, name))

    def validate(self, where: str) -> None:
        if self.model not in ROBOT_MODELS:
            raise ConfigError(unknown_key_reason(self.model, ROBOT_MODELS).replace("unknown key", "unknown model"),
                              file=where, field="robot.model")
        _positive(where, "robot.v_max_mps", self.v_max_mps)
        _positive(where, "robot.w_max_radps", self.w_max_radps)
        _positive(where, "robot.footprint_radius_m", self.footprint_radius_m)


@dataclass(frozen=True)
class DisturbanceConfig:
    """Bounds of the multiplicative disturbances d_v, d_w of (4): |d_v| <= eps_v."""

    eps_v: float = 0.1
    eps_w: float = 0.25

    def validate(self, where: str) -> None:
        for name, value in (("eps_v", self.eps_v), ("eps_w", self.eps_w)):
            if not (0.0 <= value < 1.0):
                raise ConfigError(f"must satisfy 0 <= value < 1, got {value}", file=where, field=f"disturbance.{name}")


@dataclass(frozen=True)
class LidarConfig:
    """The 2-D LiDAR (a TurtleBot3 LDS-01 by default)."""

    n_rays: int = 360
    range_min_m: float = 0.12
    range_max_m: float = 3.5
    rate_hz: float = 5.0
    #: Standard deviation of the Gaussian range noise of the simulated sensor.
    noise_std_m: float = 0.01

    def validate(self, where: str) -> None:
        if self.n_rays < 1:
            raise ConfigError(f"must be at least 1, got {self.n_rays}", file=where, field="lidar.n_rays")
        _positive(where, "lidar.range_min_m", self.range_min_m)
        if self.range_max_m <= self.range_min_m:
            raise ConfigError(
                f"must exceed lidar.range_min_m = {self.range_min_m}, got {self.range_max_m}",
                file=where,
                field="lidar.range_max_m",
            )
        _positive(where, "lidar.rate_hz", self.rate_hz)
        if self.noise_std_m < 0:
            raise ConfigError(f"must be >= 0, got {self.noise_std_m}", file=where, field="lidar.noise_std_m")


@dataclass(frozen=True)
class GridConfig:
    """The grid graph M(k)."""

    #: Cell size R of (8).
    resolution_m: float = 0.05
    #: Inflation radius R_F of (14): no vertex within this distance of obstacle evidence.
    #: The paper's 0.25 m is smaller than a Waffle's footprint plus its tracking tube; see
    #: the safety inequality in docs/parameters.md. ``"auto"``: the smallest value that
    #: satisfies it, rounded up to the next centimetre.
    inflation_radius_m: float = AUTO
    #: Added to the footprint radius for the neighbour exclusion (15): LiDAR hits within
    #: footprint + margin of a neighbour's centre are the neighbour, not an obstacle.
    neighbour_margin_m: float = 0.08
    #: Cells whose status in the prior map is unknown count as obstacles until a ray has
    #: seen them free.
    unknown_is_obstacle: bool = True
    #: A hit ray frees its cells only up to this short of the return: the LiDAR's range noise
    #: (1 cm) would otherwise clear the wall's own surface cells, and open a one-cell wall
    #: for a scan.
    free_margin_m: float = 0.03

    def validate(self, where: str) -> None:
        _positive(where, "grid.resolution_m", self.resolution_m)
        _positive(where, "grid.inflation_radius_m", self.inflation_radius_m)
        if self.neighbour_margin_m < 0:
            raise ConfigError(f"must be >= 0, got {self.neighbour_margin_m}", file=where, field="grid.neighbour_margin_m")
        if not (0 <= self.free_margin_m < self.inflation_radius_m):
            raise ConfigError(f"must satisfy 0 <= value < grid.inflation_radius_m, got {self.free_margin_m}",
                              file=where, field="grid.free_margin_m")


@dataclass(frozen=True)
class ControllerConfig:
    """The RGB-RHC of Section V."""

    #: Sampling time T_s of the forward-Euler model A = I, B = B_d = T_s I.
    sample_time_s: float = 0.1
    #: Offset b of the virtual point (19).
    b_m: float = 0.05
    #: Q_q = state_weight * I and Q_z = input_weight * I in the SDP (35).
    state_weight: float = 1.0
    input_weight: float = 1.0
    #: Cap on the number of one-step controllable sets j_n.
    max_sets: int = 400
    #: Directions Theta of (33), in degrees.
    thetas_deg: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0)

    def validate(self, where: str) -> None:
        _positive(where, "controller.sample_time_s", self.sample_time_s)
        _positive(where, "controller.b_m", self.b_m)
        _positive(where, "controller.state_weight", self.state_weight)
        _positive(where, "controller.input_weight", self.input_weight)
        if self.max_sets < 1:
            raise ConfigError(f"must be at least 1, got {self.max_sets}", file=where, field="controller.max_sets")
        if not self.thetas_deg:
            raise ConfigError("must list at least one direction", file=where, field="controller.thetas_deg")


@dataclass(frozen=True)
class PlannerConfig:
    """Global planning on M(k) and the local planner's way-point selection."""

    #: Global replanning period; a map change that touches the path replans at once
    #: within ``replan_horizon_m``. A periodic replan is skipped when it cannot shorten the path.
    replan_interval_s: float = 2.0
    #: A map change that takes a vertex of the path within this path length ahead replans at
    #: once; one further ahead replans when the robot comes that close, or at the next
    #: periodic replan, whichever is first (LiDAR noise at walls flickers far path cells).
    replan_horizon_m: float = 1.5
    #: Extra cost (in metres of path) of passing through a cell near a parked or waiting
    #: robot: a cost, not a wall, so a path still exists.
    robot_cost_m: float = 2.0

    def validate(self, where: str) -> None:
        _positive(where, "planner.replan_interval_s", self.replan_interval_s)
        _positive(where, "planner.replan_horizon_m", self.replan_horizon_m)
        if self.robot_cost_m < 0:
            raise ConfigError(f"must be >= 0, got {self.robot_cost_m}", file=where, field="planner.robot_cost_m")


@dataclass(frozen=True)
class TrafficConfig:
    """Multi-robot traffic: neighbours (7), reservations, deadlocks, the safety stop."""

    #: Communication radius R_C of (7).
    comm_radius_m: float = 6.0
    #: A neighbour in range that is silent this long makes the robot stop.
    neighbour_timeout_s: float = 1.0
    #: The raw-scan safety stop: anything closer than this to the footprint, in the corridor
    #: the body sweeps ahead (or behind when reversing), stops the robot's linear motion.
    stop_distance_m: float = 0.10
    #: No progress for this long is a deadlock.
    deadlock_timeout_s: float = 8.0
    #: Speed while the map server is away (robots run on their own rays only).
    degraded_speed_factor: float = 0.5
    #: "spacetime": each robot plans in space and time against the timed paths of the
    #: robots above it (robot_agent.spacetime), the rule below as the safety layer;
    #: "reactive": robots plan alone and meet through the rule and the deadlock rule only.
    planner: str = "reactive"
    #: Space-time planning looks this far ahead; later reservations are ignored (replanned
    #: as the window slides).
    spacetime_window_s: float = 60.0
    #: Each reservation of a higher-priority robot is widened by this much on both sides:
    #: robots are not exactly on their timing.
    spacetime_slack_s: float = 1.0
    #: Space-time planning plans against the robots above it within this radius (the rule
    #: itself needs only R_C): a robot 13 m up a one-lane aisle is out of R_C but decides
    #: whether to enter the aisle at all. At least ``comm_radius_m``.
    spacetime_radius_m: float = 20.0

    def validate(self, where: str) -> None:
        if self.planner not in ("spacetime", "reactive"):
            raise ConfigError(f"must be 'spacetime' or 'reactive', got {self.planner!r}", file=where,
                              field="traffic.planner")
        _positive(where, "traffic.spacetime_window_s", self.spacetime_window_s)
        if self.spacetime_slack_s < 0:
            raise ConfigError(f"must be >= 0, got {self.spacetime_slack_s}", file=where,
                              field="traffic.spacetime_slack_s")
        _positive(where, "traffic.comm_radius_m", self.comm_radius_m)
        if self.spacetime_radius_m < self.comm_radius_m:
            raise ConfigError(f"must be >= traffic.comm_radius_m ({self.comm_radius_m}), got {self.spacetime_radius_m}",
                              file=where, field="traffic.spacetime_radius_m")
        _positive(where, "traffic.neighbour_timeout_s", self.neighbour_timeout_s)
        if self.stop_distance_m < 0:
            raise ConfigError(f"must be >= 0, got {self.stop_distance_m}", file=where, field="traffic.stop_distance_m")
        _positive(where, "traffic.deadlock_timeout_s", self.deadlock_timeout_s)
        if not (0.0 < self.degraded_speed_factor <= 1.0):
            raise ConfigError(
                f"must satisfy 0 < value <= 1, got {self.degraded_speed_factor}",
                file=where,
                field="traffic.degraded_speed_factor",
            )


@dataclass(frozen=True)
class WorldConfig:
    """The pymunk world process."""

    #: The onboard watchdog stops a robot whose last valid command is older than this.
    cmd_timeout_s: float = 0.5
    #: Physics sub-steps per control period T_s.
    physics_substeps: int = 5
    #: How long lockstep waits for a robot or the map server before it counts as late.
    lockstep_wait_s: float = 5.0
    #: A live robot that has sent no command for this long (wall s, counted from the first
    #: tick stepped without it) is dropped from the lockstep set until it commands again:
    #: a token held by a session that sends nothing must not slow the world for ever.
    lockstep_drop_s: float = 10.0
    #: Realtime only: the first this many ticks wait for every live robot's command (up to
    #: ``lockstep_wait_s`` each) and are never shorter than a period; real time runs from the
    #: last of them: 61 of a 15-robot fleet's 62 late ticks fell in its first second
    #: (docs/benchmarks.md). 0: real time from tick 0.
    start_barrier_ticks: int = 10
    #: Walkers see robots and get round them (slow down, side-step, resume their route);
    #: false keeps the blind walker, who walks into standing robots (for stress tests).
    walkers_avoid_robots: bool = True

    def validate(self, where: str) -> None:
        _positive(where, "world.cmd_timeout_s", self.cmd_timeout_s)
        if self.physics_substeps < 1:
            raise ConfigError(f"must be at least 1, got {self.physics_substeps}", file=where, field="world.physics_substeps")
        _positive(where, "world.lockstep_wait_s", self.lockstep_wait_s)
        if not 0 <= self.start_barrier_ticks <= 100_000:
            raise ConfigError(f"must be from 0 to 100000 ticks, got {self.start_barrier_ticks}", file=where,
                              field="world.start_barrier_ticks")
        if not self.lockstep_drop_s >= self.lockstep_wait_s:
            raise ConfigError(f"must be at least world.lockstep_wait_s = {self.lockstep_wait_s}, got "
                              f"{self.lockstep_drop_s}", file=where, field="world.lockstep_drop_s")


@dataclass(frozen=True)
class MapServerConfig:
    """The map server process."""

    #: Period of the snapshot written to disk (and on exit).
    snapshot_interval_s: float = 10.0
    #: A cell that two robots saw occupied within this window (simulated s) is not cleared by
    #: free rays until one of those sightings is older: one lying robot cannot open a hole
    #: in what others see (0: off, every free ray clears, the paper's rule).
    witness_window_s: float = 2.0

    def validate(self, where: str) -> None:
        _positive(where, "map_server.snapshot_interval_s", self.snapshot_interval_s)
        if not (self.witness_window_s >= 0 and math.isfinite(self.witness_window_s)):
            raise ConfigError(f"must be finite and >= 0, got {self.witness_window_s}", file=where,
                              field="map_server.witness_window_s")


@dataclass(frozen=True)
class TasksConfig:
    """What counts as a completed task."""

    #: A task is completed only when the robot's centre is within this distance of the zone's
    #: own position. ``"auto"``: the design's arrival bound, 1.5 sqrt(2) R (``fleet design``).
    arrival_tolerance_m: float = AUTO

    def validate(self, where: str) -> None:
        _positive(where, "tasks.arrival_tolerance_m", self.arrival_tolerance_m)


@dataclass(frozen=True)
class ZenohConfig:
    """Zenoh session settings shared by every process."""

    #: Lease after which a silent peer counts as gone (Zenoh's default is 10 s). A killed
    #: process is seen gone at once (its link closes); the lease catches a frozen or cut-off
    #: one. 1 s proved too short on an overloaded 2-core machine (a starved router missed
    #: keep-alives and every token blinked), so 2 s.
    lease_ms: int = 2000
    #: Keep-alives sent per lease.
    keep_alive_per_lease: int = 4

    def validate(self, where: str) -> None:
        if self.lease_ms < 100:
            raise ConfigError(f"must be at least 100, got {self.lease_ms}", file=where, field="zenoh.lease_ms")
        if self.keep_alive_per_lease < 1:
            raise ConfigError(
                f"must be at least 1, got {self.keep_alive_per_lease}", file=where, field="zenoh.keep_alive_per_lease"
            )


@dataclass(frozen=True)
class FleetConfig:
    """Every parameter of the fleet."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    map_server: MapServerConfig = field(default_factory=MapServerConfig)
    tasks: TasksConfig = field(default_factory=TasksConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    #: The keys given as ``"auto"`` (or not given) and resolved here: a process that computes
    #: the design may raise an auto inflation the start term alone does not cover
    #: (:func:`robot_agent.design.settle_inflation`).
    auto: frozenset[str] = field(default=frozenset(), init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        resolved = set()
        if is_auto(self.grid.inflation_radius_m) and self.robot.model in ROBOT_MODELS:
            # The design's tube is max(largest set, b + sqrt(2)/2 R); the start term is the
            # larger at every preset. A design that finds otherwise raises the value.
            b, res = self.controller.b_m, self.grid.resolution_m
            tube_start = b + math.sqrt(2.0) / 2.0 * res
            value = smallest_safe_inflation_m(tube_start, b, self.robot.footprint_radius_m, res)
            object.__setattr__(self, "grid", dataclasses.replace(self.grid, inflation_radius_m=value))
            resolved.add("grid.inflation_radius_m")
        if is_auto(self.tasks.arrival_tolerance_m):
            value = arrival_bound_m(self.grid.resolution_m)
            object.__setattr__(self, "tasks", dataclasses.replace(self.tasks, arrival_tolerance_m=value))
            resolved.add("tasks.arrival_tolerance_m")
        object.__setattr__(self, "auto", frozenset(resolved))

    def validate(self, where: str) -> None:
        """Check each section, then the cross-section conditions that the design needs."""
        for f in dataclasses.fields(self):
            if f.init:
                getattr(self, f.name).validate(where)
        r_d = math.hypot(self.disturbance.eps_v * self.robot.v_max_mps,
                         self.controller.b_m * self.disturbance.eps_w * self.robot.w_max_radps)
        r_q = min(self.robot.v_max_mps, self.controller.b_m * self.robot.w_max_radps)
        if r_q <= r_d:
            raise ConfigError(
                f"the sets cannot grow: input radius r_q = {r_q:.4f} m/s <= disturbance radius r_d = {r_d:.4f} m/s "
                "(raise controller.b_m or lower disturbance.eps_v / disturbance.eps_w)",
                file=where,
                field="controller.b_m",
            )
        if self.lidar.range_max_m <= self.grid.resolution_m:
            raise ConfigError("must exceed grid.resolution_m", file=where, field="lidar.range_max_m")


def load_config(text: str | None, source: str = "<defaults>", overrides: Sequence[str] = (),
                base: Mapping[str, Any] | None = None, base_source: str = "<scenario [config]>") -> FleetConfig:
    """Parse TOML ``text`` (``None`` for the defaults), apply ``overrides`` and validate.

    ``source`` names the file in errors. Each override is ``section.key=value`` with a
    TOML value (``controller.b_m=0.08``, ``controller.thetas_deg=[0,90]``). ``base`` (a
    scenario's ``[config]`` table, named ``base_source`` in errors) lies under the file:
    scenario ``[config]`` < configuration file < ``--set``.
    """
    raw: dict[str, Any] = {}
    if base:
        from_dict(FleetConfig, base, base_source)  # its own unknown keys name the scenario
        raw = _deep_copy(base)
    if text is not None:
        try:
            raw = _deep_merge(raw, tomllib.loads(text))
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"not valid TOML: {exc}", file=source) from exc
    raw = apply_overrides(raw, overrides)
    cfg: FleetConfig = from_dict(FleetConfig, raw, source)
    cfg.validate(source)
    return cfg


def apply_overrides(raw: Mapping[str, Any], overrides: Sequence[str], source: str = "--set") -> dict[str, Any]:
    """Return a copy of ``raw`` with each ``a.b.c=value`` override set (value parsed as TOML)."""
    out: dict[str, Any] = _deep_copy(raw)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"expected section.key=value, got {item!r}", file=source)
        path, _, value_text = item.partition("=")
        keys = [k.strip() for k in path.strip().split(".")]
        if not all(keys):
            raise ConfigError(f"expected section.key=value, got {item!r}", file=source)
        try:
            value = tomllib.loads(f"v = {value_text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = value_text.strip()  # a bare word is taken as a string
        node = out
        for key in keys[:-1]:
            child = node.setdefault(key, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{key} is not a section", file=source, field=path.strip())
            node = child
        node[keys[-1]] = value
    return out


def to_dict(obj: Any) -> Any:
    """A plain, TOML- and msgpack-friendly dict of a config dataclass."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, tuple):
        return [to_dict(v) for v in obj]
    return obj


def from_dict(cls: Any, raw: Mapping[str, Any], source: str, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from ``raw``; unknown keys and wrong types are errors."""
    if not isinstance(raw, Mapping):
        raise ConfigError(f"expected a table, got {type(raw).__name__}", file=source, field=prefix.rstrip(".") or None)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in raw:
        if key not in fields:
            raise ConfigError(unknown_key_reason(key, fields), file=source, field=f"{prefix}{key}")
    kwargs: dict[str, Any] = {}
    for name in fields:
        if name not in raw:
            continue
        if f"{prefix}{name}" in AUTO_KEYS and raw[name] == "auto":
            kwargs[name] = AUTO
            continue
        kwargs[name] = coerce(hints[name], raw[name], source, f"{prefix}{name}")
    return cls(**kwargs)


def unknown_key_reason(key: str, known: typing.Iterable[str]) -> str:
    """``unknown key 'x'; did you mean 'y'?`` with the nearest known key."""
    known = list(known)
    near = difflib.get_close_matches(key, known, n=1, cutoff=0.0)
    hint = f"; did you mean {near[0]!r}?" if near else ""
    return f"unknown key {key!r}{hint} (known: {', '.join(sorted(known))})"


def coerce(hint: Any, value: Any, source: str, name: str) -> Any:
    """Check ``value`` against type ``hint`` and convert it (ints to floats, lists to tuples)."""
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, source, prefix=f"{name}.")
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(arg, value, source, name)
            except ConfigError as exc:
                errors.append(exc.reason)
        raise ConfigError("; ".join(errors), file=source, field=name)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected a list, got {type(value).__name__}", file=source, field=name)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(args[0], v, source, f"{name}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"expected {len(args)} values, got {len(value)}", file=source, field=name)
        return tuple(coerce(a, v, source, f"{name}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true or false, got {value!r}", file=source, field=name)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"expected an integer, got {value!r}", file=source, field=name)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"expected a number, got {value!r}", file=source, field=name)
        if not math.isfinite(value):
            raise ConfigError(f"must be finite, got {value!r}", file=source, field=name)
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"expected a string, got {value!r}", file=source, field=name)
        return value
    raise ConfigError(f"unsupported type {hint!r}", file=source, field=name)


def _positive(where: str, name: str, value: float) -> None:
    if not value > 0:
        raise ConfigError(f"must be > 0, got {value}", file=where, field=name)


def _deep_merge(under: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = _deep_copy(under)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = _deep_copy(v) if isinstance(v, Mapping) else v
    return out


def _deep_copy(raw: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in raw.items()}

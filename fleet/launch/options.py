"""Resolving what a user asked for into what the processes run on: the options every process
shares (configuration, namespace, endpoints), scenario names, and a scenario checked against
its map's graph G_0. The command line calls these; so do ``up`` and ``montecarlo``."""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from collections.abc import Mapping
from typing import Any, Optional

from fleet.config import FleetConfig, load_config, smallest_safe_inflation_m, to_dict
from fleet.default_map import DEFAULT_STARTS, default_starts
from fleet.errors import FleetError
from fleet.files import read_text
from fleet.limits import check_grid_limits
from fleet.grid import GridGraph, label_components
from fleet.mapio import OCCUPIED, read_ros_map
from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, read_json5_file
from fleet.scenario import check_against_map, check_reachable, load_scenario, with_extra_robots
from robot_agent.design import check_safety, design_controller, settle_inflation

def user_design_cache(environ: Mapping[str, str]) -> Path:
    """Where ``fleet up`` caches the controller design by default: ``$FLEET_CACHE_DIR/design``,
    else ``$XDG_CACHE_HOME/rgbrhc-fleet/design``, else ``~/.cache/rgbrhc-fleet/design``.

    The design takes seconds and depends only on the configuration (its key is the hash of
    what it reads), so one cache serves every run of the user; ``--design-cache`` overrides it.
    """
    if environ.get("FLEET_CACHE_DIR"):
        return Path(environ["FLEET_CACHE_DIR"]) / "design"
    base = Path(environ["XDG_CACHE_HOME"]) if environ.get("XDG_CACHE_HOME") else Path(
        environ.get("HOME") or Path.home()) / ".cache"
    return base / "rgbrhc-fleet" / "design"


BUILTIN_SCENARIOS = ("default", "paper")
#: The built-in factory map, whose start layout (:func:`fleet.default_map.default_starts`) is hand-made.
FACTORY_MAP = Path(str(resources.files("fleet") / "data" / "maps" / "factory.yaml"))


def free_starts(grid: GridGraph, scenario: Any, seed: int, limit: int = 20000) -> list[tuple[float, float, float]]:
    """Candidate start poses (x m, y m, theta rad) on vertices of the main component of G_0 (the
    component of the scenario's first robot, else the largest), in an order drawn from
    ``seed``; :func:`with_extra_robots` keeps those at least 1 m from every robot."""
    import numpy as np

    labels = label_components(grid.vertices)
    rc = grid.world_to_cell(np.array([scenario.robots[0].pose[:2]]))[0]
    main = int(labels[rc[0], rc[1]]) if grid.in_bounds(rc.reshape(1, 2))[0] else 0
    if main == 0:
        sizes = np.bincount(labels.reshape(-1))
        if len(sizes) < 2:
            return []
        main = int(np.argmax(sizes[1:])) + 1
    cells = np.argwhere(labels == main)
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(cells))[:limit]
    xy = grid.cell_to_world(cells[order])
    theta = rng.uniform(-np.pi, np.pi, len(order))
    return [(float(x), float(y), float(t)) for (x, y), t in zip(xy, theta)]


@dataclass(frozen=True)
class Common:
    """Options every process shares, resolved."""

    connect: tuple[str, ...]
    listen: tuple[str, ...]
    namespace: str
    cfg: FleetConfig
    config_text: str
    zenoh_json5: str | None
    log_level: str
    #: Where the configuration came from, for errors: the file, ``--set`` or ``<defaults>``.
    source: str


def common(connect: list[str], listen: list[str], namespace: str, config: Optional[Path], sets: list[str],
           zenoh_config: Optional[Path], log_level: str, scenario: Optional[str] = None) -> Common:
    """Load the configuration and validate the shared options.

    ``scenario`` (a name or file): its ``[config]`` table lies under the file and ``--set``.
    """
    base: dict[str, Any] = {}
    base_source = "<scenario [config]>"
    if scenario is not None:
        sc = load_scenario(scenario_path(scenario))
        base, base_source = dict(sc.config), f"{sc.source} [config]"
    text = None
    source = "--set" if sets else "<defaults>"
    if config is not None:
        source = str(config)
        text = read_text(config, "configuration")
    cfg = load_config(text, source, sets, base=base, base_source=base_source)
    check_log_level(log_level)
    if not namespace or any(c in namespace for c in "*$?#") or namespace.startswith("/") or namespace.endswith("/"):
        raise FleetError(f"not a usable key prefix: {namespace!r}", field="--namespace")
    return Common(connect=tuple(connect), listen=tuple(listen), namespace=namespace, cfg=cfg,
                  config_text=config_toml(cfg), zenoh_json5=read_json5_file(str(zenoh_config)) if zenoh_config else None,
                  log_level=log_level, source=source)


LOG_LEVELS = ("debug", "info", "warning", "error")


def check_log_level(level: str) -> None:
    """Refuse a log level the processes do not know (never a silent fallback to INFO)."""
    if level.lower() not in LOG_LEVELS:
        raise FleetError(f"must be one of {', '.join(LOG_LEVELS)}, got {level!r}", field="--log-level")


def settled(shared: Common, cache: Any = None) -> Common:
    """The options with the configuration settled on the controller design: an ``"auto"``
    inflation raised if the design's tube needs it, and the safety inequality checked
    (refused with the key named). The design takes seconds; ``cache`` keeps it."""
    from dataclasses import replace

    cfg = settle_inflation(design_controller(shared.cfg, cache), shared.cfg)
    if cfg.grid.inflation_radius_m != shared.cfg.grid.inflation_radius_m:
        shared = replace(shared, cfg=cfg, config_text=config_toml(cfg))
    check_safety(design_controller(shared.cfg, cache), shared.cfg, shared.source)
    return shared


def config_toml(cfg: FleetConfig) -> str:
    """The configuration as TOML text (recorded in logs, passed to child processes)."""
    lines = []
    for section, values in to_dict(cfg).items():
        lines.append(f"[{section}]")
        for key, value in values.items():
            lines.append(f"{key} = {json.dumps(value)}")
        lines.append("")
    return "\n".join(lines)


def scenario_path(name: str) -> Path:
    """The path of a scenario: a built-in name or a file."""
    if name in BUILTIN_SCENARIOS:
        return Path(str(resources.files("fleet") / "data" / "scenarios" / f"{name}.toml"))
    return Path(name)


def load_scenario_checked(name: str, robots: Optional[int], map_override: Optional[Path], cfg: FleetConfig,
                          source: str = "<configuration>", *, seed: int = 0) -> Any:
    """Load a scenario, grow it to ``robots``, and check it against its map's graph G_0 and
    the size limits (:mod:`fleet.limits`); ``source`` names the configuration in errors.

    Extra robots stand on vertices of the main component of G_0 (the one the scenario's first
    robot starts in), at least 1 m from every other robot, drawn in an order fixed by ``seed``
    (the built-in factory map keeps its hand-made start layout, :func:`default_starts`). Only
    the extra robots' poses depend on the seed, never their ids.
    """
    scenario = load_scenario(scenario_path(name), map_override)
    # Every process reads its map here, on cells of grid.resolution_m (fleet.mapio.resample):
    # the graph, the world's raster and caster, the map server and the design all agree.
    occ = read_ros_map(scenario.map_yaml, cfg.grid.resolution_m)
    check_grid_limits(cfg, occ.data.shape[0], occ.data.shape[1], occ.resolution_m, source)
    grid = GridGraph.from_occupancy(occ, cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)
    if robots is not None:
        if robots < 1:
            raise FleetError(f"must be at least 1, got {robots}", field="--robots")
        if robots > len(scenario.robots):
            if Path(scenario.map_yaml).resolve() == FACTORY_MAP.resolve():
                want = max(robots * 2, 40)
                starts = default_starts(min(want, DEFAULT_STARTS))
                if want > DEFAULT_STARTS:  # the staging lattice is full: the rest on free vertices
                    starts += free_starts(grid, scenario, seed)
            else:
                starts = free_starts(grid, scenario, seed)
            scenario = with_extra_robots(scenario, robots, starts)
        else:
            scenario = with_extra_robots(scenario, robots, [])
    check_against_map(scenario, grid.vertices, occ.origin_xy_m, occ.resolution_m, occ.data == OCCUPIED,
                      occ.yaw_rad, vertex_check=False)

    def vertices_at(r_f: float) -> Any:
        if r_f == cfg.grid.inflation_radius_m:
            return grid.vertices
        return GridGraph.from_occupancy(occ, r_f, cfg.grid.unknown_is_obstacle).vertices

    check_reachable(scenario, vertices_at, cfg.grid.inflation_radius_m, occ.origin_xy_m, occ.resolution_m,
                    smallest_safe_inflation_for(cfg), occ.yaw_rad)
    return scenario, occ, grid


def smallest_safe_inflation_for(cfg: FleetConfig) -> float:
    """The smallest safe R_F (m) for the configured robot by the start term of the tube (what
    ``"auto"`` gives before the design; the design can only raise it)."""
    import math

    b, res = cfg.controller.b_m, cfg.grid.resolution_m
    return smallest_safe_inflation_m(b + math.sqrt(2.0) / 2.0 * res, b, cfg.robot.footprint_radius_m, res)


def zenoh_config(shared: Common, mode: str = "client") -> Any:
    return make_zenoh_config(ZenohEndpoints(connect=shared.connect, listen=shared.listen, mode=mode),  # type: ignore[arg-type]
                             shared.cfg.zenoh.lease_ms, shared.cfg.zenoh.keep_alive_per_lease, shared.zenoh_json5)

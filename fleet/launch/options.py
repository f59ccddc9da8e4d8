"""Resolving what a user asked for into what the processes run on: the options every process
shares (configuration, namespace, endpoints), scenario names, and a scenario checked against
its map's graph G_0. The command line calls these; so do ``up`` and ``montecarlo``."""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Optional

from fleet.config import FleetConfig, load_config, to_dict
from fleet.default_map import default_starts
from fleet.errors import FleetError
from fleet.files import read_text
from fleet.limits import check_grid_limits
from fleet.grid import GridGraph
from fleet.mapio import OCCUPIED, read_ros_map
from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, read_json5_file
from fleet.scenario import check_against_map, load_scenario, with_extra_robots

BUILTIN_SCENARIOS = ("default", "paper")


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
           zenoh_config: Optional[Path], log_level: str) -> Common:
    """Load the configuration and validate the shared options."""
    text = None
    source = "--set" if sets else "<defaults>"
    if config is not None:
        source = str(config)
        text = read_text(config, "configuration")
    cfg = load_config(text, source, sets)
    if not namespace or any(c in namespace for c in "*$?#") or namespace.startswith("/") or namespace.endswith("/"):
        raise FleetError(f"not a usable key prefix: {namespace!r}", field="--namespace")
    return Common(connect=tuple(connect), listen=tuple(listen), namespace=namespace, cfg=cfg,
                  config_text=config_toml(cfg), zenoh_json5=read_json5_file(str(zenoh_config)) if zenoh_config else None,
                  log_level=log_level, source=source)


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
                          source: str = "<configuration>") -> Any:
    """Load a scenario, grow it to ``robots``, and check it against its map's graph G_0 and
    the size limits (:mod:`fleet.limits`); ``source`` names the configuration in errors."""
    scenario = load_scenario(scenario_path(name), map_override)
    if robots is not None:
        if robots < 1:
            raise FleetError(f"must be at least 1, got {robots}", field="--robots")
        scenario = with_extra_robots(scenario, robots, default_starts(max(robots * 2, 40)))
    occ = read_ros_map(scenario.map_yaml)
    check_grid_limits(cfg, occ.data.shape[0], occ.data.shape[1], occ.resolution_m, source)
    grid = GridGraph.from_occupancy(occ, cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)
    check_against_map(scenario, grid.vertices, occ.origin_xy_m, occ.resolution_m, occ.data == OCCUPIED,
                      occ.yaw_rad)
    return scenario, occ, grid


def zenoh_config(common_opts: Common, mode: str = "client") -> Any:
    return make_zenoh_config(ZenohEndpoints(connect=common_opts.connect, listen=common_opts.listen, mode=mode),  # type: ignore[arg-type]
                             common_opts.cfg.zenoh.lease_ms, common_opts.cfg.zenoh.keep_alive_per_lease, common_opts.zenoh_json5)

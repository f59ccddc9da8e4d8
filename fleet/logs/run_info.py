"""What a log says about its run: the namespace it was recorded under, the scenario (zones,
map), the configuration, and the prior map and graph G_0 found from them. The figures, the
Foxglove export and the log commands all identify a run through these."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any
from collections.abc import Mapping

from fleet.config import FleetConfig, load_config
from fleet.errors import ConfigError, LogError, MapError
from fleet.grid import GridGraph
from fleet.mapio import read_ros_map


def log_namespace(meta: dict[str, dict[str, str]], first_key: str | None = None) -> str | None:
    """The namespace a log was recorded under: the ``fleet`` metadata record's
    ``namespace`` (else its ``topic_namespace``), else the first key chunk of ``first_key``
    (``None`` if none is known)."""
    ns = meta.get("fleet", {}).get("namespace") or meta.get("fleet", {}).get("topic_namespace")
    if ns:
        return ns.strip("/")
    if first_key:
        return first_key.split("/", 1)[0]
    return None


@dataclass
class ScenarioInfo:
    """What the figures take from the recorded scenario: zones (m), obstacles, map path."""

    name: str | None = None
    zones: dict[str, tuple[float, float]] = field(default_factory=dict)
    map_yaml: str | None = None
    unknown_is_open: bool = False


def scenario_info(fleet_meta: Mapping[str, str]) -> ScenarioInfo:
    """Zones and map path of the scenario TOML recorded in the metadata (lenient: a broken or
    absent scenario gives an empty :class:`ScenarioInfo`)."""
    info = ScenarioInfo(name=fleet_meta.get("scenario_name") or None)
    text = fleet_meta.get("scenario")
    if not text:
        return info
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return info
    info.name = info.name or (raw.get("name") if isinstance(raw.get("name"), str) else None)
    zones = raw.get("zones")
    if isinstance(zones, Mapping):
        for name, xy in zones.items():
            if isinstance(xy, list) and len(xy) == 2 and all(isinstance(v, (int, float)) for v in xy):
                info.zones[str(name)] = (float(xy[0]), float(xy[1]))
    m = raw.get("map")
    if isinstance(m, Mapping):
        if isinstance(m.get("yaml"), str):
            info.map_yaml = m["yaml"]
        info.unknown_is_open = m.get("unknown_is_open") is True
    return info


def run_config(fleet_meta: Mapping[str, str], override: FleetConfig | None = None, source: str = "<log>") -> FleetConfig:
    """The configuration the run used: ``override`` when given (``--config``), else the one
    recorded in the metadata (defaults for a log that records none). A recorded
    configuration that cannot be read is refused: figures drawn with other settings than the
    run's would be wrong without saying so."""
    if override is not None:
        return override
    text = fleet_meta.get("config")
    if not text:
        return FleetConfig()
    try:
        return load_config(text, "<log metadata config>")
    except ConfigError as exc:
        raise LogError(f"the configuration stored in the log cannot be read ({exc.one_line()}); "
                       "pass --config with the run's configuration", file=source) from None


def map_candidates(map_rel: str | None, log_path: Path, scenario_name: str | None) -> list[Path]:
    """Where the scenario's map YAML may be: the path as recorded is relative to the scenario
    file, which the log does not name, so try the usual homes of scenario files."""
    if not map_rel:
        return []
    rel = Path(map_rel)
    if rel.is_absolute():
        return [rel]
    bases = [log_path.parent, log_path.parent.parent, Path.cwd(), Path.cwd() / "scenarios"]
    try:
        bases.insert(0, Path(str(resources.files("fleet") / "data" / "scenarios")))
    except (ModuleNotFoundError, TypeError):
        pass
    out = []
    for base in bases:
        p = (base / rel).resolve()
        if p not in out:
            out.append(p)
    return out


def find_prior_map(fleet_meta: Mapping[str, str], log_path: Path, map_yaml: Path | None = None,
                   resolution_m: float | None = None) -> tuple[Any, str | None]:
    """The prior map (:class:`fleet.mapio.OccupancyMap`) and a note on where it came from (or
    why there is none). ``map_yaml`` (the ``--map`` option) wins; a map given but unreadable
    raises :class:`MapError`. ``resolution_m``: the run's ``grid.resolution_m``, the cells the
    fleet's processes resampled the map to (:func:`fleet.mapio.read_ros_map`)."""
    if map_yaml is not None:
        return read_ros_map(Path(map_yaml), resolution_m), f"prior map from {map_yaml}"
    info = scenario_info(fleet_meta)
    tried = map_candidates(info.map_yaml, log_path, info.name)
    for p in tried:
        if p.is_file():
            try:
                return read_ros_map(p, resolution_m), f"prior map from {p}"
            except MapError as exc:
                return None, f"the scenario's map {p} is unreadable ({exc.one_line()}); pass --map"
    if not info.map_yaml:
        return None, "the log records no scenario map; pass --map to draw the floor map"
    return None, (f"the scenario's map {info.map_yaml!r} is not beside the log, in the working directory or among "
                  "the built-in scenarios; pass --map to draw the floor map and the map at --at times")


def initial_graph(occ: Any, cfg: FleetConfig) -> Any:
    """G_0 (a :class:`fleet.grid.GridGraph`) of the prior map with the run's inflation radius."""
    unknown_is_obstacle = cfg.grid.unknown_is_obstacle
    return GridGraph.from_occupancy(occ, cfg.grid.inflation_radius_m, unknown_is_obstacle)

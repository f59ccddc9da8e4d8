"""The ``fleet`` command: one typer app that starts each process of the fleet.

Every process takes ``--connect``/``--listen`` endpoints, ``--namespace``, ``--config`` and
``--set``; scouting is off and nothing listens beyond loopback unless told. A user error
prints one line naming the file, the field and the reason, and exits with code 2.
"""

from __future__ import annotations

import functools
import json
import os
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional
from collections.abc import Callable

import typer

from fleet import __version__
from fleet.errors import FleetError
from fleet.runtime.signals import exit_on_stop_signals

if TYPE_CHECKING:
    from fleet.launch.options import Common
from fleet.config import DEFAULT_ENDPOINT
from fleet.launch.kernels import warm_up

app = typer.Typer(add_completion=True, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="A fleet of unicycle robots on one LiDAR-updated grid graph (RGB-RHC).")


def _print_version(value: bool) -> None:
    if value:
        typer.echo(__version__)
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                       help="Print the version and exit.")) -> None:
    """A fleet of unicycle robots on one LiDAR-updated grid graph (RGB-RHC)."""



def main() -> None:
    """Entry point of the ``fleet`` script: a stop signal ends it cleanly from the start."""
    exit_on_stop_signals()
    app()


def user_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn a FleetError into one line on stderr and exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except FleetError as exc:
            typer.echo(f"fleet: error: {exc.one_line()}", err=True)
            raise typer.Exit(2) from None

    return wrapper


# ----------------------------------------------------------------------------- shared options

ConnectOpt = typer.Option([DEFAULT_ENDPOINT], "--connect", help="Zenoh endpoint to connect to (repeatable).")
ListenOpt = typer.Option([], "--listen", help="Zenoh endpoint to listen on (repeatable).")
NamespaceOpt = typer.Option("fleet", "--namespace", help="Key prefix of this fleet; fleets side by side use different ones.")
ConfigOpt = typer.Option(None, "--config", help="Fleet configuration TOML file (defaults when absent).")
SetOpt = typer.Option([], "--set", help="Override one value: section.key=value (repeatable).")
ZenohOpt = typer.Option(None, "--zenoh-config", help="Extra Zenoh json5 (TLS, auth, access control), see deploy/.")
LogOpt = typer.Option("info", "--log-level", help="debug, info, warning or error.")


def check_duration(value: float, *, allow_inf: bool = False) -> None:
    """Refuse a duration that is not a positive number of seconds (NaN, 0, negative; inf unless allowed)."""
    import math

    if not (value > 0 and (math.isfinite(value) or (allow_inf and value == math.inf))):
        what = "a positive number of seconds" + (" (or inf: until stopped)" if allow_inf else "")
        raise FleetError(f"must be {what}, got {value}", field="--duration")
ScenarioOpt = typer.Option("default", "--scenario", help="Scenario TOML file, or a built-in: default, paper.")
RobotsOpt = typer.Option(None, "--robots", help="Run this many robots, adding some on free cells of the default layout.")
MapOpt = typer.Option(None, "--map", help="Use this ROS map YAML instead of the scenario's.")


def _session_and_stop(shared: Common, name: str, mode: str = "client") -> tuple[Any, threading.Event, Any]:
    from fleet.launch.options import zenoh_config
    from fleet.runtime.node import setup_logging
    from fleet.runtime.signals import install_stop_signals

    log = setup_logging(shared.log_level, name)
    stop = threading.Event()
    install_stop_signals(stop)
    return log, stop, zenoh_config(shared, mode)


# ----------------------------------------------------------------------------- processes


@app.command()
@user_errors
def world(scenario: str = ScenarioOpt, robots: Optional[int] = RobotsOpt, map: Optional[Path] = MapOpt,
          seed: int = typer.Option(0, "--seed", help="Seed of the disturbances and the LiDAR noise."),
          duration: float = typer.Option(float("inf"), "--duration", help="Simulated seconds to run."),
          realtime: bool = typer.Option(False, "--realtime/--lockstep", help="Pace on the wall clock instead of lockstep."),
          wait_for: list[str] = typer.Option([], "--wait-for", help="Liveliness tokens to wait for before tick 0 "
                                             "(map_server, scheduler, robot/N); default: all of them."),
          connect: list[str] = ConnectOpt, listen: list[str] = ListenOpt, namespace: str = NamespaceOpt,
          config: Optional[Path] = ConfigOpt, set: list[str] = SetOpt, zenoh_config: Optional[Path] = ZenohOpt,
          log_level: str = LogOpt) -> None:
    """Simulate the floor: physics, LiDAR, walkers, the clock and the watchdog."""
    from fleet.launch.options import common, load_scenario_checked
    import numpy as np

    check_duration(duration, allow_inf=True)

    from fleet.runtime.transport import open_session
    from fleet.messages import MAP_SERVER, SCHEDULER, robot_token
    from simworld.node import run_world
    from simworld.physics import World

    shared = common(connect, listen, namespace, config, set, zenoh_config, log_level, scenario=scenario)
    sc, occ, _ = load_scenario_checked(scenario, robots, map, shared.cfg, seed=seed)
    log, stop, zconf = _session_and_stop(shared, "world")
    w = World(sc, occ, shared.cfg, np.random.default_rng(seed))
    waits = tuple(wait_for) or (MAP_SERVER, SCHEDULER, *(robot_token(r) for r in sc.robot_ids()))
    warm_up("world")
    with open_session(zconf) as session:
        run_world(session, shared.namespace, shared.cfg, w, duration, not realtime, stop, log, wait_for=waits)


@app.command("tb3-emulator")
@user_errors
def tb3_emulator(scenario: str = ScenarioOpt, robots: Optional[int] = RobotsOpt, map: Optional[Path] = MapOpt,
                 seed: int = typer.Option(0, "--seed", help="Seed of the disturbances and the LiDAR noise."),
                 duration: float = typer.Option(float("inf"), "--duration", help="Simulated seconds to run."),
                 ros2_domain: int = typer.Option(0, "--ros2-domain", help="ROS domain id."),
                 ros2_cmd: str = typer.Option("twist", "--ros2-cmd", help="cmd_vel type: twist or twist-stamped."),
                 connect: list[str] = ConnectOpt, listen: list[str] = ListenOpt,
                 config: Optional[Path] = ConfigOpt, set: list[str] = SetOpt, zenoh_config: Optional[Path] = ZenohOpt,
                 log_level: str = LogOpt) -> None:
    """TurtleBot3s on rmw_zenoh keys (odom, scan, cmd_vel in /robot_N), driven by the simworld physics."""
    import numpy as np

    from fleet.launch.options import common, load_scenario_checked
    from fleet.runtime.transport import open_session
    from simworld.physics import World
    from simworld.tb3_emulator import run_tb3_emulator

    if _find_spec("rosbags") is None or _find_spec("xxhash") is None:
        raise FleetError("needs the [ros2] extra: pip install 'rgbrhc-fleet[ros2]'", field="tb3-emulator")
    if ros2_cmd not in ("twist", "twist-stamped"):
        raise FleetError(f"must be twist or twist-stamped, got {ros2_cmd!r}", field="--ros2-cmd")
    shared = common(connect, listen, "fleet", config, set, zenoh_config, log_level)
    sc, occ, _ = load_scenario_checked(scenario, robots, map, shared.cfg)
    log, stop, zconf = _session_and_stop(shared, "tb3_emulator")
    w = World(sc, occ, shared.cfg, np.random.default_rng(seed))
    warm_up("tb3-emulator")
    with open_session(zconf) as session:
        result = run_tb3_emulator(session, w, shared.cfg, stop, log, domain_id=ros2_domain,
                                  cmd_stamped=ros2_cmd == "twist-stamped", duration_s=duration)
    final = {str(r): [round(v, 4) for v in p] for r, p in result.final.items()}
    typer.echo(json.dumps({"ticks": result.ticks, "collisions": result.collisions, "final": final}))


@app.command("map-server")
@user_errors
def map_server(scenario: str = ScenarioOpt, map: Optional[Path] = MapOpt,
               state_dir: Optional[Path] = typer.Option(None, "--state-dir", help="Where the snapshot is kept; a restart "
                                                        "resumes from it."),
               connect: list[str] = ConnectOpt, listen: list[str] = ListenOpt, namespace: str = NamespaceOpt,
               config: Optional[Path] = ConfigOpt, set: list[str] = SetOpt, zenoh_config: Optional[Path] = ZenohOpt,
               log_level: str = LogOpt) -> None:
    """Hold the one grid matrix M(k), merge every robot's rays, publish deltas."""
    from fleet.launch.options import common, load_scenario_checked
    from fleet.runtime.transport import open_session
    from fleet.grid import decode_grid
    from map_server.node import SNAPSHOT_FILE, run_map_server

    shared = common(connect, listen, namespace, config, set, zenoh_config, log_level, scenario=scenario)
    log, stop, zconf = _session_and_stop(shared, "map_server")
    grid = None
    if state_dir is not None and (state_dir / SNAPSHOT_FILE).exists():
        try:
            grid = decode_grid((state_dir / SNAPSHOT_FILE).read_bytes())
            log.info("resuming from %s (version %d)", state_dir / SNAPSHOT_FILE, grid.version)
        except Exception as exc:  # a damaged snapshot: say so and start from the prior map
            log.warning("cannot resume from %s (%s); starting from the prior map", state_dir / SNAPSHOT_FILE, exc)
    if grid is None:
        _, _, grid = load_scenario_checked(scenario, None, map, shared.cfg)
    warm_up("map-server")
    with open_session(zconf) as session:
        run_map_server(session, shared.namespace, shared.cfg, grid, state_dir, stop, log)


@app.command()
@user_errors
def robot(id: int = typer.Option(..., "--id", help="This robot's id (a positive integer)."),
          cache_dir: Optional[Path] = typer.Option(None, "--cache-dir", help="Where the offline design is cached."),
          connect: list[str] = ConnectOpt, listen: list[str] = ListenOpt, namespace: str = NamespaceOpt,
          config: Optional[Path] = ConfigOpt, set: list[str] = SetOpt, zenoh_config: Optional[Path] = ZenohOpt,
          log_level: str = LogOpt,
          ros2: Optional[str] = typer.Option(None, "--ros2", help="Drive a ROS 2 robot over rmw_zenoh instead of the "
                                             "simulated one: its ROS namespace (e.g. /robot_1, or / for none)."),
          ros2_domain: Optional[int] = typer.Option(None, "--ros2-domain", help="ROS domain id (default: "
                                                    "ROS_DOMAIN_ID, else 0)."),
          ros2_connect: Optional[str] = typer.Option(None, "--ros2-connect", help="The robot's rmw_zenoh router "
                                                     "(default: the fleet's session)."),
          ros2_cmd: str = typer.Option("twist", "--ros2-cmd", help="cmd_vel type: twist or twist-stamped."),
          ros2_distro: str = typer.Option("jazzy", "--ros2-distro", help="jazzy (RIHS01 hashes, also Kilted) or "
                                          "humble."),
          ros2_odom_origin: str = typer.Option("0,0,0", "--ros2-odom-origin", help="x,y,yaw (m, m, rad) of the "
                                               "robot's odom frame in the fleet map (where it booted).")) -> None:
    """One robot: LiDAR handling, map replica, planner, local planner and controller."""
    import os

    from fleet.launch.options import common
    from fleet.runtime.transport import open_session
    from robot_agent.design import DirectoryDesignCache, check_safety, design_controller, settle_inflation
    from robot_agent.node import run_robot

    from fleet.scenario import MAX_ROBOT_ID

    if not 1 <= id <= MAX_ROBOT_ID:
        raise FleetError(f"must be an integer from 1 to {MAX_ROBOT_ID}, got {id}", field="--id")
    shared = common(connect, listen, namespace, config, set, zenoh_config, log_level)
    link = None
    if ros2 is not None:
        link = _ros2_link(id, ros2, ros2_domain if ros2_domain is not None else _env_domain(os.environ),
                          ros2_cmd, ros2_distro, ros2_odom_origin)
    # An unsafe configuration is refused before anything touches the network.
    cache = DirectoryDesignCache(cache_dir) if cache_dir else None
    design = design_controller(shared.cfg, cache)
    cfg = settle_inflation(design, shared.cfg)
    if cfg != shared.cfg:
        design = design_controller(cfg, cache)
    check_safety(design, cfg, shared.source)
    if cfg != shared.cfg:
        import dataclasses

        shared = dataclasses.replace(shared, cfg=cfg)
    log, stop, zconf = _session_and_stop(shared, f"robot{id}")
    warm_up("robot")
    with open_session(zconf) as session:
        if link is None:
            run_robot(session, shared.namespace, shared.cfg, id, design, stop, log)
            return
        _run_robot_ros2(session, shared, id, design, stop, log, link, ros2_connect)


def _env_domain(env: Any) -> int:
    text = env.get("ROS_DOMAIN_ID", "0") or "0"
    if not text.isdigit():
        raise FleetError(f"must be a number, got {text!r}", field="ROS_DOMAIN_ID")
    return int(text)


def _ros2_link(rid: int, ns: str, domain: int, cmd: str, distro: str, origin: str) -> Any:
    from robot_agent.ros2_io import Ros2Link

    if _find_spec("rosbags") is None or _find_spec("xxhash") is None:
        raise FleetError("needs the [ros2] extra: pip install 'rgbrhc-fleet[ros2]'", field="--ros2")
    if cmd not in ("twist", "twist-stamped"):
        raise FleetError(f"must be twist or twist-stamped, got {cmd!r}", field="--ros2-cmd")
    try:
        xyz = tuple(float(v) for v in origin.split(","))
    except ValueError:
        xyz = ()
    if len(xyz) != 3:
        raise FleetError(f"must be x,y,yaw, got {origin!r}", field="--ros2-odom-origin")
    from fleet.ros2.rmw import normalise_namespace

    return Ros2Link(robot_id=rid, namespace=normalise_namespace(ns), domain_id=domain, distro=distro,
                    cmd_stamped=cmd == "twist-stamped", odom_origin=xyz)  # type: ignore[arg-type]


def _find_spec(name: str) -> Any:
    import importlib.util

    return importlib.util.find_spec(name)


def _run_robot_ros2(session: Any, shared: Common, rid: int, design: Any, stop: threading.Event, log: Any, link: Any,
                    ros2_connect: Optional[str]) -> None:
    """The robot process and its ROS 2 link side by side; either one ending stops both."""
    import contextlib

    from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, open_session
    from robot_agent.node import run_robot
    from robot_agent.ros2_io import run_ros2_io

    with contextlib.ExitStack() as stack:
        ros_session = session
        if ros2_connect:
            ros_conf = make_zenoh_config(ZenohEndpoints(connect=(ros2_connect,), listen=(), mode="client"),
                                         shared.cfg.zenoh.lease_ms, shared.cfg.zenoh.keep_alive_per_lease)
            ros_session = stack.enter_context(open_session(ros_conf))
        failed: list[BaseException] = []

        def io() -> None:
            try:
                run_ros2_io(session, ros_session, shared.namespace, shared.cfg, link, stop, log)
            except BaseException as exc:  # reported below, in the main thread
                failed.append(exc)
            finally:
                stop.set()

        t = threading.Thread(target=io, name=f"ros2io{rid}", daemon=True)
        t.start()
        try:
            run_robot(session, shared.namespace, shared.cfg, rid, design, stop, log)
        finally:
            stop.set()
            t.join(5.0)
        if failed:
            raise failed[0]


@app.command()
@user_errors
def scheduler(scenario: str = ScenarioOpt, robots: Optional[int] = RobotsOpt, map: Optional[Path] = MapOpt,
              state_dir: Optional[Path] = typer.Option(None, "--state-dir", help="Where the next task id is kept; a "
                                                       "restart continues from it (and from the robots' reports)."),
              connect: list[str] = ConnectOpt, listen: list[str] = ListenOpt, namespace: str = NamespaceOpt,
              config: Optional[Path] = ConfigOpt, set: list[str] = SetOpt, zenoh_config: Optional[Path] = ZenohOpt,
              log_level: str = LogOpt) -> None:
    """Hand out logistic tasks from the scenario's zones."""
    from fleet.launch.options import common, load_scenario_checked
    from fleet.scheduler.node import run_scheduler
    from fleet.runtime.transport import open_session

    shared = common(connect, listen, namespace, config, set, zenoh_config, log_level, scenario=scenario)
    sc, _, _ = load_scenario_checked(scenario, robots, map, shared.cfg)
    log, stop, zconf = _session_and_stop(shared, "scheduler")
    with open_session(zconf) as session:
        run_scheduler(session, shared.namespace, sc, shared.cfg, stop, log, state_dir=state_dir)


@app.command()
@user_errors
def record(out: Path = typer.Option(Path("run.mcap"), "--out", help="The MCAP file to write."),
           scenario: str = ScenarioOpt, seed: int = typer.Option(0, "--seed", help="Recorded in the metadata."),
           robots: Optional[int] = RobotsOpt,
           mode: Optional[str] = typer.Option(None, "--mode", help="lockstep or realtime: recorded in the metadata "
                                              "(fleet up passes the world's)."),
           connect: list[str] = ConnectOpt, listen: list[str] = ListenOpt, namespace: str = NamespaceOpt,
           config: Optional[Path] = ConfigOpt, set: list[str] = SetOpt, zenoh_config: Optional[Path] = ZenohOpt,
           log_level: str = LogOpt) -> None:
    """Write every message of the fleet's namespace to one MCAP file."""
    from fleet.launch.options import common, scenario_path
    from fleet.runtime.node import ALIVE
    from fleet.logs.record import fleet_metadata, run_recorder
    from fleet.scenario import load_scenario
    from fleet.runtime.transport import open_session

    shared = common(connect, listen, namespace, config, set, zenoh_config, log_level, scenario=scenario)
    sc = load_scenario(scenario_path(scenario))
    log, stop, zconf = _session_and_stop(shared, "recorder")
    if mode not in (None, "lockstep", "realtime"):
        raise FleetError(f"must be lockstep or realtime, got {mode!r}", field="--mode")
    extra = {"namespace": shared.namespace, "scenario_name": sc.name, "robots": str(robots or len(sc.robots))}
    meta = fleet_metadata(shared.config_text, sc.text, seed, extra | ({"mode": mode} if mode else {}))
    out.parent.mkdir(parents=True, exist_ok=True)
    with open_session(zconf) as session:
        token = None

        def ready() -> None:
            nonlocal token
            token = session.liveliness().declare_token(f"{shared.namespace}/{ALIVE}/recorder")
            log.info("recording %s/** to %s", shared.namespace, out)

        stats = run_recorder(session, shared.namespace, str(out), meta, stop, on_ready=ready)
        if token is not None:
            token.undeclare()
    log.info("wrote %d messages on %d keys to %s", stats.messages, len(stats.counts), out)


@app.command()
@user_errors
def router(listen: list[str] = typer.Option([DEFAULT_ENDPOINT], "--listen", help="Endpoints to listen on."),
           connect: list[str] = typer.Option([], "--connect", help="Other routers to connect to."),
           config: Optional[Path] = ConfigOpt, set: list[str] = SetOpt, zenoh_config: Optional[Path] = ZenohOpt,
           log_level: str = LogOpt) -> None:
    """A Zenoh router for fleets that span machines (a Python session in router mode)."""
    from fleet.launch.options import common
    from fleet.runtime.transport import ZenohEndpoints, run_router

    from fleet.launch.up import ROUTER_JSON5

    shared = common(connect, listen, "fleet", config, set, zenoh_config, log_level)
    log, stop, _ = _session_and_stop(shared, "router", mode="router")
    # Without a deployment file, the hub's own settings (a stalled subscriber's link is closed
    # after 0.1 s instead of holding the whole fleet; see fleet.launch.up.ROUTER_JSON5).
    run_router(ZenohEndpoints(connect=tuple(connect), listen=tuple(listen), mode="router"), stop,
               lease_ms=shared.cfg.zenoh.lease_ms, keep_alive_per_lease=shared.cfg.zenoh.keep_alive_per_lease,
               extra_json5=shared.zenoh_json5 or ROUTER_JSON5,
               on_ready=lambda s: log.info("routing on %s", ", ".join(listen)))


@app.command()
@user_errors
def design(json_out: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
           scenario: Optional[str] = typer.Option(None, "--scenario", help="Take the [config] table of this scenario."),
           config: Optional[Path] = ConfigOpt, set: list[str] = SetOpt) -> None:
    """Print the offline controller design: r_d, r_q, K, the sets and the safety inequality."""
    from fleet.launch.options import common
    from robot_agent.design import check_safety, design_controller, design_table, design_to_dict, settle_inflation

    shared = common([], [], "fleet", config, set, None, "warning", scenario=scenario)
    d = design_controller(shared.cfg)
    cfg = settle_inflation(d, shared.cfg)
    if cfg != shared.cfg:
        d = design_controller(cfg)
    if json_out:
        typer.echo(json.dumps(design_to_dict(d), indent=2))
    else:
        typer.echo(design_table(d))
    check_safety(d, cfg, shared.source)


@app.command()
@user_errors
def up(scenario: str = ScenarioOpt, robots: Optional[int] = RobotsOpt,
       seed: int = typer.Option(0, "--seed"), duration: float = typer.Option(60.0, "--duration", help="Simulated seconds."),
       out: Path = typer.Option(Path("out"), "--out", help="Where run.mcap and summary.json go."),
       map: Optional[Path] = MapOpt,
       realtime: bool = typer.Option(False, "--realtime/--lockstep"),
       namespace: Optional[str] = typer.Option(None, "--namespace", help="Default: a fresh one per run."),
       config: Optional[Path] = ConfigOpt, set: list[str] = SetOpt,
       log_level: str = typer.Option("info", "--log-level", help="Log level of the processes' logs in OUT/logs: "
                                     "debug, info, warning or error."),
       progress: Optional[bool] = typer.Option(None, "--progress/--no-progress", help="Default: a bar on a terminal."),
       design_cache: Optional[Path] = typer.Option(None, "--design-cache",
                                                   help="Folder caching the controller design (default: the "
                                                   "user's, $FLEET_CACHE_DIR/design or ~/.cache/rgbrhc-fleet/design)."),
       preload: bool = typer.Option(True, "--preload/--no-preload",
                                    help="Fork each process from one that imported the fleet's modules once (default), "
                                         "or start each as a fresh python -m fleet.cli.")) -> None:
    """Run the whole fleet locally for a scenario and write OUT/run.mcap and OUT/summary.json."""
    from fleet.launch.options import user_design_cache
    from fleet.launch.up import UpOptions, run_up

    check_duration(duration)
    # run_up refuses a bad scenario or an unsafe configuration before it starts anything.
    summary = run_up(UpOptions(scenario=scenario, robots=robots, seed=seed, duration_s=duration, out=out, map=map,
                               realtime=realtime, namespace=namespace, config=config, sets=tuple(set),
                               log_level=log_level, progress=sys.stderr.isatty() if progress is None else progress,
                               design_cache=design_cache or user_design_cache(os.environ), preload=preload))
    typer.echo(json.dumps(summary, indent=2))
    if summary.get("failed"):
        raise typer.Exit(1)
    if summary.get("interrupted"):
        raise typer.Exit(130)


@app.command()
def version() -> None:
    """Print the project version."""
    typer.echo(__version__)


#: Modules that add their own commands with ``register(app, user_errors)``.
COMMAND_MODULES = ("fleet.cli.logs", "fleet.cli.deploy", "fleet.cli.run", "fleet.cli.ros2")


def _register_commands() -> None:
    import importlib
    import importlib.util

    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is not None:
            importlib.import_module(name).register(app, user_errors)


_register_commands()

if __name__ == "__main__":
    main()

"""``fleet ros2 ...``: the fleet seen from ROS 2 (``bridge``). Needs the ``[ros2]`` extra.

``fleet robot --ros2``, ``fleet tb3-emulator`` and ``fleet export --ros2`` live with their
siblings in :mod:`fleet.cli.app` and :mod:`fleet.cli.logs`.
"""

from __future__ import annotations

import importlib.util
import math
import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

from fleet.config import DEFAULT_ENDPOINT
from fleet.errors import FleetError


def register(app: typer.Typer, user_errors: Callable[[Callable[..., Any]], Callable[..., Any]]) -> None:
    """Add the ``ros2`` command group to ``app``."""
    ros2 = typer.Typer(help="The fleet seen from ROS 2 over rmw_zenoh (needs the \\[ros2] extra).",
                       no_args_is_help=True)
    app.add_typer(ros2, name="ros2")

    @ros2.command()
    @user_errors
    def bridge(
        namespace: str = typer.Option("fleet", "--namespace", help="The fleet (or replay) namespace to publish."),
        connect: list[str] = typer.Option([DEFAULT_ENDPOINT], "--connect", help="The fleet's Zenoh endpoint."),
        zenoh_config: Path | None = typer.Option(None, "--zenoh-config", help="Extra Zenoh json5 of the "
                                                    "fleet session (TLS, auth)."),
        ros2_connect: str | None = typer.Option(None, "--ros2-connect", help="The ROS side's rmw_zenoh router "
                                                   "(default: the fleet's endpoint)."),
        ros2_domain: int | None = typer.Option(None, "--ros2-domain", help="ROS domain id (default: "
                                                  "ROS_DOMAIN_ID, else 0)."),
        ros2_distro: str = typer.Option("jazzy", "--ros2-distro", help="jazzy (also Kilted) or humble."),
        map: Path | None = typer.Option(None, "--map", help="Prior map's ROS YAML for /map when no map server "
                                           "answers a snapshot query."),
        scenario: Path | None = typer.Option(None, "--scenario", help="Scenario TOML whose zones go on "
                                                "/fleet/zones."),
        duration: float = typer.Option(math.inf, "--duration", help="Stop after this many wall seconds."),
        log_level: str = typer.Option("info", "--log-level", help="debug, info, warning or error."),
    ) -> None:
        """Publish a live fleet as ROS 2 topics (/map, /tf, scans, odom, plans, zones, holds) for RViz2."""
        from fleet.cli.logs import _check_namespace, _zenoh_session_config
        from fleet.config import FleetConfig
        from fleet.logs.ros2bridge import run_ros2_bridge
        from fleet.runtime.node import setup_logging
        from fleet.runtime.signals import install_stop_signals
        from fleet.runtime.rmw_zenoh import enable_timestamping
        from fleet.runtime.transport import (
            ZenohEndpoints,
            make_zenoh_config,
            open_session,
        )

        if importlib.util.find_spec("rosbags") is None or importlib.util.find_spec("xxhash") is None:
            raise FleetError("needs the [ros2] extra: pip install 'rgbrhc-fleet[ros2]'", field="ros2 bridge")
        if ros2_distro not in ("jazzy", "humble"):
            raise FleetError(f"must be jazzy or humble, got {ros2_distro!r}", field="--ros2-distro")
        _check_namespace(namespace)
        domain = ros2_domain
        if domain is None:
            text = os.environ.get("ROS_DOMAIN_ID", "0") or "0"
            if not text.isdigit():
                raise FleetError(f"must be a number, got {text!r}", field="ROS_DOMAIN_ID")
            domain = int(text)
        zones: dict[str, tuple[float, float]] = {}
        if scenario is not None:
            from fleet.scenario import load_scenario

            zones = dict(load_scenario(scenario).zones)
        log = setup_logging(log_level, "ros2_bridge")
        stop = threading.Event()
        install_stop_signals(stop)
        zc = FleetConfig().zenoh
        # A session of its own for the ROS side, with timestamping on (the transient-local cache needs it).
        ros_conf = enable_timestamping(make_zenoh_config(
            ZenohEndpoints(connect=(ros2_connect,) if ros2_connect else tuple(connect), mode="client"),
            zc.lease_ms, zc.keep_alive_per_lease))
        with open_session(_zenoh_session_config(connect, zenoh_config)) as fleet_session, \
                open_session(ros_conf) as ros_session:
            counts = run_ros2_bridge(fleet_session, ros_session, namespace, stop, log, domain_id=domain,
                                     distro=ros2_distro, map_yaml=map, zones=zones, duration_s=duration)
        typer.echo(f"ros2 bridge: published {sum(counts.values())} messages on {len(counts)} topics")

"""The commands that work on a fleet's MCAP logs: ``replay``, ``report``, ``export``, ``view``.

:func:`register` adds them to the lead's typer app (``fleet.cli``). Each command turns a
:class:`~fleet.errors.FleetError` into one line on stderr and exit code 2 (the lead's
``user_errors``); a log that is truncated or corrupt part-way is used up to the damage and
the command then says where and why it stopped, and exits 2.

The work is in :func:`replay_log` (no Zenoh: the ``put`` and the clock are passed in),
:mod:`fleet.logs.report` and :mod:`fleet.logs.foxglove`; the commands only wire them to Zenoh, the
terminal and the file system.
"""

from __future__ import annotations

import importlib.util
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Optional

import typer

from fleet.config import DEFAULT_ENDPOINT
from fleet.errors import FleetError
from fleet.logs.reader import LogMessage, read_metadata
from fleet.logs.replay import TIMINGS, MonotonicClock, ReplayStats, expected_total, replay_log
from fleet.logs.run_info import log_namespace

# ----------------------------------------------------------------------------- progress output


class _PlainProgress:
    """One line every ``every_s`` wall seconds (for logs and pipes, where a bar is noise)."""

    def __init__(self, out: Callable[[str], None], total: int | None, every_s: float = 1.0,
                 now: Callable[[], float] = time.monotonic) -> None:
        self.out, self.total, self.every_s, self.now = out, total, every_s, now
        self.last = -math.inf
        self.n = 0
        self.stamp = 0.0

    def start_pass(self, n: int) -> None:
        self.out(f"replay: pass {n}")
        self.last = -math.inf

    def __call__(self, n: int, message: LogMessage) -> None:
        self.n, self.stamp = n, message.publish_time_ns / 1e9
        t = self.now()
        if t - self.last >= self.every_s:
            self.last = t
            of = f"/{self.total}" if self.total is not None else ""
            self.out(f"replay: {n}{of} messages, sim t = {self.stamp:.2f} s")

    def close(self) -> None:
        pass


class _RichProgress:
    """A rich progress bar on stderr (messages put / expected, simulated time)."""

    def __init__(self, total: int | None) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        self.progress = Progress(TextColumn("[bold]replay[/] pass {task.fields[pass_n]}"), BarColumn(),
                                 MofNCompleteColumn(), TextColumn("sim t = {task.fields[sim_t]:.1f} s"),
                                 TimeElapsedColumn(), console=Console(stderr=True), transient=False)
        self.progress.start()
        self.total = total
        self.task: Any = None

    def start_pass(self, n: int) -> None:
        if self.task is not None:
            self.progress.remove_task(self.task)
        self.task = self.progress.add_task("replay", total=self.total, pass_n=n, sim_t=0.0)

    def __call__(self, n: int, message: LogMessage) -> None:
        self.progress.update(self.task, completed=n, sim_t=message.publish_time_ns / 1e9)

    def close(self) -> None:
        self.progress.stop()


class _ReportProgress:
    """``fleet report``'s progress: a rich bar on a terminal (stderr), else a line per stage on stdout."""

    def __init__(self, bar: bool) -> None:
        self.stage: str | None = None
        self.progress: Any = None
        self.task: Any = None
        if bar:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.progress = Progress(TextColumn("[bold]report[/] {task.description}"), BarColumn(),
                                     MofNCompleteColumn(), TimeElapsedColumn(), console=Console(stderr=True))
            self.progress.start()

    def __call__(self, stage: str, done: int, total: int | None) -> None:
        if self.progress is None:
            if stage != self.stage:  # informational, as the report's other lines: stdout
                print(f"report: {stage} ...", flush=True)
        else:
            if stage != self.stage:
                self.task = self.progress.add_task(stage, total=total)
            self.progress.update(self.task, completed=done, total=total)
        self.stage = stage

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()


# ----------------------------------------------------------------------------- zenoh put


class _Publishers:
    """``put(key, payload)`` on a Zenoh session, one cached publisher per key.

    Congestion control BLOCK: a replay exists to reproduce what was carried, so it waits
    for the network rather than drop (a map server fed by a replay needs every batch).
    """

    def __init__(self, session: Any) -> None:
        import zenoh

        self._zenoh = zenoh
        self._session = session
        self._pubs: dict[str, Any] = {}

    def __call__(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._session.declare_publisher(key, congestion_control=self._zenoh.CongestionControl.BLOCK)
            self._pubs[key] = pub
        pub.put(payload)

    def close(self) -> None:
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._pubs.clear()


def _zenoh_session_config(connect: Sequence[str], zenoh_config: Optional[Path]) -> Any:
    from fleet.config import FleetConfig
    from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, read_json5_file

    zc = FleetConfig().zenoh
    extra = read_json5_file(str(zenoh_config)) if zenoh_config else None
    return make_zenoh_config(ZenohEndpoints(connect=tuple(connect), mode="client"), zc.lease_ms,
                             zc.keep_alive_per_lease, extra, extra_source=str(zenoh_config) if zenoh_config else None)


@contextmanager
def _replay_session(connect: Sequence[str], zenoh_config: Optional[Path]) -> Iterator[tuple[Any, str]]:
    """The session a replay puts on, and a line saying where it is.

    With ``--connect``: a client of that router. Without: the replay is itself the router on
    the default endpoint, so nothing else needs to run (a session in router mode is a real
    router); if a router already listens there, it joins that one instead.
    """
    from fleet.config import FleetConfig
    from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, open_session, read_json5_file

    zc = FleetConfig().zenoh
    extra = read_json5_file(str(zenoh_config)) if zenoh_config else None
    source = str(zenoh_config) if zenoh_config else None

    def config(endpoints: ZenohEndpoints) -> Any:
        return make_zenoh_config(endpoints, zc.lease_ms, zc.keep_alive_per_lease, extra, extra_source=source)

    if connect:
        with open_session(config(ZenohEndpoints(connect=tuple(connect), mode="client"))) as session:
            yield session, f"connected to {', '.join(connect)}"
        return
    if not _port_in_use(DEFAULT_ENDPOINT):
        try:
            opened = open_session(config(ZenohEndpoints(listen=(DEFAULT_ENDPOINT,), mode="router")), one_pool=False)
            session = opened.__enter__()
        except Exception:  # lost the race for the port: join whoever took it
            opened = None
        if opened is not None:
            try:
                yield session, f"routing on {DEFAULT_ENDPOINT} (connect tools there)"
            finally:
                opened.__exit__(None, None, None)
            return
    with open_session(config(ZenohEndpoints(connect=(DEFAULT_ENDPOINT,), mode="client"))) as session:
        yield session, f"joined the router on {DEFAULT_ENDPOINT}"


def _port_in_use(endpoint: str) -> bool:
    import socket

    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.2)
        return sock.connect_ex((host, int(port))) == 0


class _ClockPublisher:
    """``replay/clock`` at ``hz`` wall Hz while a replay plays (:class:`fleet.messages.ReplayClock`):
    the newest simulated time the replay reached, from a thread of its own."""

    def __init__(self, put: Callable[[str, bytes], None], namespace: str, hz: float, rate: float) -> None:
        from fleet.messages import ReplayClock, key_of

        self._put, self._key, self._period_s = put, f"{namespace}/{key_of(ReplayClock)}", 1.0 / hz
        self._make = lambda stamp, seq: ReplayClock(stamp=stamp, seq=seq, rate=max(0.0, rate)).encode()
        self._sim_s: float | None = None
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="replay-clock", daemon=True)
        self._thread.start()

    def on_time(self, sim_s: float) -> None:
        self._sim_s = sim_s

    def _run(self) -> None:
        seq = 0
        while not self._done.wait(self._period_s):
            if self._sim_s is not None:
                self._put(self._key, self._make(self._sim_s, seq))
                seq += 1

    def close(self) -> None:
        self._done.set()
        self._thread.join(2.0)


def _check_namespace(namespace: str | None) -> None:
    if namespace is None:
        return
    if not namespace or any(c in namespace for c in "*$?#") or namespace.startswith("/") or namespace.endswith("/"):
        raise FleetError(f"not a usable key prefix: {namespace!r}", field="--namespace")


# ----------------------------------------------------------------------------- commands


def register(app: typer.Typer, user_errors: Callable[[Callable[..., Any]], Callable[..., Any]]) -> None:
    """Add ``replay``, ``report``, ``export`` and ``view`` to ``app``."""

    @app.command()
    @user_errors
    def replay(
        file: Path = typer.Argument(..., help="The MCAP log to replay."),
        rate: float = typer.Option(1.0, "--rate", "--speed", help="1 = as timed, 2 = twice as fast, 0 = as fast as "
                                   "possible (as ros2 bag play --rate; --speed is the old name)."),
        timing: str = typer.Option("sim", "--timing", help="sim: on the messages' simulated stamps (default); "
                                   "recorded: at the pace the recorder received them."),
        clock: float = typer.Option(0.0, "--clock", help="Also publish the simulated time on replay/clock at this "
                                    "many Hz (as ros2 bag play --clock); 0 = off."),
        start: Optional[float] = typer.Option(None, "--start", help="First simulated second to replay."),
        end: Optional[float] = typer.Option(None, "--end", help="Last simulated second to replay."),
        topics: list[str] = typer.Option([], "--topics", help="Glob pattern of keys to replay, e.g. "
                                         "'*/robot/*/rays' (repeatable; '*' also matches '/')."),
        loop: bool = typer.Option(False, "--loop", help="Replay the selection again and again until interrupted."),
        namespace: Optional[str] = typer.Option(None, "--namespace", help="Replay into this namespace instead "
                                                "of the recorded one."),
        connect: list[str] = typer.Option([], "--connect", help="Zenoh endpoint of a running router (repeatable). "
                                          f"Default: be the router on {DEFAULT_ENDPOINT}, or join the one there."),
        zenoh_config: Optional[Path] = typer.Option(None, "--zenoh-config", help="Extra Zenoh json5 (TLS, auth)."),
        settle: float = typer.Option(0.5, "--settle", help="Seconds to wait after connecting, so that remote "
                                     "subscribers are known before the first put."),
        progress: Optional[bool] = typer.Option(None, "--progress/--no-progress", help="Default: a bar on a terminal."),
    ) -> None:
        """Put a log's messages back on the network, on simulated time (as ros2 bag play)."""
        from fleet.runtime.signals import install_stop_signals

        if math.isnan(rate):
            raise FleetError("must be a number", field="--rate")
        if timing not in TIMINGS:
            raise FleetError(f"must be one of {', '.join(TIMINGS)}, got {timing!r}", field="--timing")
        if not (math.isfinite(clock) and clock >= 0):
            raise FleetError(f"must be a rate in Hz >= 0, got {clock}", field="--clock")
        if start is not None and end is not None and end < start:
            raise FleetError(f"--end {end} is before --start {start}", field="--end")
        _check_namespace(namespace)
        meta = read_metadata(file)  # a file that is not a log at all fails here, before we connect
        stop = threading.Event()
        install_stop_signals(stop)
        total = expected_total(file, topics or None, start, end)
        bar = progress if progress is not None else sys.stderr.isatty()
        shown: Any = _RichProgress(total) if bar else _PlainProgress(typer.echo, total)
        with _replay_session(connect, zenoh_config) as (session, where):
            typer.echo(f"replay: {where}")
            put = _Publishers(session)
            ticker = _ClockPublisher(put, namespace or log_namespace(meta) or "fleet", clock, rate) if clock else None
            try:
                if settle > 0:
                    stop.wait(settle)
                outcome = replay_log(file, put, MonotonicClock(), speed=rate, start_s=start, end_s=end,
                                     topics=topics or None, namespace=namespace, loop=loop, stop=stop.is_set,
                                     on_pass=shown.start_pass, progress=shown, timing=timing,
                                     on_time=ticker.on_time if ticker else None)
                # Let the last samples leave before the session closes.
                time.sleep(0.2)
            finally:
                if ticker is not None:
                    ticker.close()
                shown.close()
                put.close()
        last = outcome.passes[-1] if outcome.passes else ReplayStats()
        typer.echo(f"replay: {outcome.messages} messages in {len(outcome.passes)} pass(es), "
                   f"{last.wall_s:.2f} s wall for {last.log_span_s:.2f} s recorded, max lag {last.max_lag_s:.3f} s"
                   + (" (interrupted)" if outcome.stopped else ""))
        if outcome.error is not None:
            typer.echo(f"fleet: error: replay put {outcome.messages} messages, but: {outcome.error.one_line()}",
                       err=True)
            raise typer.Exit(2)

    _register_report(app, user_errors)

    @app.command()
    @user_errors
    def info(file: Path = typer.Argument(..., help="The MCAP log."),
             json_out: bool = typer.Option(False, "--json", help="Print JSON instead of text.")) -> None:
        """Say what a log holds: duration, topics with types and counts, size, scenario, seed, config, damage."""
        import dataclasses
        import json

        from fleet.logs.info import format_info, log_info

        found = log_info(file)
        typer.echo(json.dumps(dataclasses.asdict(found), indent=2) if json_out else format_info(found))

    _register_foxglove(app, user_errors)


def _register_report(app: typer.Typer, user_errors: Callable[[Callable[..., Any]], Callable[..., Any]]) -> None:
    if importlib.util.find_spec("fleet.logs.report") is None:
        return

    @app.command()
    @user_errors
    def report(
        path: Path = typer.Argument(..., help="A run's MCAP log, a run folder (with run.mcap), or a Monte Carlo "
                                    "folder (summary.json with a 'trials' list)."),
        out: Path = typer.Option(Path("report"), "--out", help="Folder for the PNGs, metrics.json and index.html."),
        at: list[float] = typer.Option([], "--at", help="Also draw the map at this simulated second (repeatable)."),
        map: Optional[Path] = typer.Option(None, "--map", help="The prior map's ROS YAML (default: the scenario's)."),
        config: Optional[Path] = typer.Option(None, "--config", help="The run's configuration TOML (default: the one "
                                              "recorded in the log)."),
        fmt: str = typer.Option("png", "--format", help="Figure format: png, pdf or svg (a PDF also gets a PNG "
                                "preview for the page)."),
        dpi: float = typer.Option(150.0, "--dpi", help="Dots per inch of PNG figures (and of the raster parts of "
                                  "PDF and SVG)."),
        progress: Optional[bool] = typer.Option(None, "--progress/--no-progress", help="A bar (default on a "
                                                "terminal), or a plain line per stage."),
    ) -> None:
        """Draw a run's figures (map, distances, velocities, tracking) and write an HTML page."""
        from fleet.extras import require_extra

        # before anything slow: a robot machine has no matplotlib (the [report] extra)
        require_extra("matplotlib", "report", "fleet report")
        from fleet.logs.report import check_figure_options, write_report
        from fleet.launch.options import common
        from robot_agent.design import design_controller

        check_figure_options(fmt, dpi)
        cfg = common([], [], "fleet", config, [], None, "warning").cfg if config is not None else None
        shown = _ReportProgress(sys.stderr.isatty() if progress is None else progress)
        try:
            result = write_report(path, out, at_s=tuple(at), map_yaml=map, design=design_controller, config=cfg,
                                  fmt=fmt, dpi=dpi, progress=shown)
        finally:
            shown.close()
        for line in result.notes:
            if result.error is not None and result.error.one_line() in line:
                continue  # said once, below, as the error it is
            typer.echo(f"report: {line}")
        typer.echo(f"report: wrote {len(result.figures)} figures, {out / 'metrics.json'} and {out / 'index.html'}")
        if result.error is not None:
            typer.echo(f"fleet: error: report drawn from the readable part only: {result.error.one_line()}", err=True)
            raise typer.Exit(2)


def _register_foxglove(app: typer.Typer, user_errors: Callable[[Callable[..., Any]], Callable[..., Any]]) -> None:
    if importlib.util.find_spec("fleet.logs.foxglove") is None:
        return

    @app.command()
    @user_errors
    def export(
        src: Path = typer.Argument(..., help="The fleet MCAP log."),
        dst: Path = typer.Argument(..., help="The MCAP file to write (with --ros2: the bag directory to create)."),
        foxglove: bool = typer.Option(True, "--foxglove/--no-foxglove", help="Write Foxglove's protobuf schemas "
                                      "(the default)."),
        ros2: bool = typer.Option(False, "--ros2", help="Write a rosbag2 bag directory instead (metadata.yaml and "
                                  "an MCAP file, CDR, REP-105 frames); needs the \\[ros2] extra."),
        map: Optional[Path] = typer.Option(None, "--map", help="The prior map's ROS YAML (default: the scenario's)."),
    ) -> None:
        """Convert a log to Foxglove's schemas (Grid, LaserScan, SceneUpdate, FrameTransforms), or with
        --ros2 to a rosbag2 bag (OccupancyGrid, TFMessage, LaserScan, Odometry, Path, MarkerArray, Clock)."""
        from fleet.extras import require_extra

        if src.resolve() == dst.resolve():
            raise FleetError("refusing to overwrite the input", file=str(dst))
        if ros2:
            require_extra("rosbags", "ros2", "fleet export --ros2")
            from fleet.logs.ros2bag import export_ros2_bag

            bag = export_ros2_bag(src, dst, map_yaml=map)
            for line in bag.notes:
                typer.echo(f"export: {line}", err=True)
            typer.echo(f"export: wrote {bag.messages} messages on {len(bag.counts)} topics to the bag {dst}")
            if bag.error is not None:
                typer.echo(f"fleet: error: exported the readable part only: {bag.error.one_line()}", err=True)
                raise typer.Exit(2)
            return
        if not foxglove:
            raise FleetError("choose --foxglove or --ros2", field="--foxglove")
        require_extra("foxglove", "foxglove", "fleet export --foxglove")
        from fleet.logs.foxglove import export_foxglove

        result = export_foxglove(src, dst, map_yaml=map)
        for line in result.notes:
            typer.echo(f"export: {line}", err=True)
        typer.echo(f"export: wrote {result.messages} messages on {len(result.counts)} topics to {dst}")
        if result.error is not None:
            typer.echo(f"fleet: error: exported the readable part only: {result.error.one_line()}", err=True)
            raise typer.Exit(2)

    @app.command()
    @user_errors
    def view(
        namespace: str = typer.Option("fleet", "--namespace", help="The fleet (or replay) namespace to show."),
        connect: list[str] = typer.Option([DEFAULT_ENDPOINT], "--connect", help="Zenoh endpoint (repeatable)."),
        zenoh_config: Optional[Path] = typer.Option(None, "--zenoh-config", help="Extra Zenoh json5 (TLS, auth)."),
        host: str = typer.Option("127.0.0.1", "--host", help="Where the Foxglove WebSocket server listens."),
        port: int = typer.Option(8765, "--port", help="Its port (0: any free one)."),
        map: Optional[Path] = typer.Option(None, "--map", help="Prior map's ROS YAML for the grid when no map "
                                           "server answers a snapshot query."),
        duration: float = typer.Option(math.inf, "--duration", help="Stop after this many wall seconds."),
    ) -> None:
        """Serve a live fleet on Foxglove's WebSocket protocol (open ws://HOST:PORT in Foxglove)."""
        from fleet.extras import require_extra

        require_extra("foxglove", "foxglove", "fleet view")
        from fleet.logs.foxglove import run_view
        from fleet.runtime.signals import install_stop_signals

        _check_namespace(namespace)
        stop = threading.Event()
        install_stop_signals(stop)
        run_view(_zenoh_session_config(connect, zenoh_config), namespace, host, port, stop, map_yaml=map,
                 duration_s=duration, out=typer.echo)

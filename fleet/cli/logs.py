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

import fnmatch
import importlib.util
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import typer

from fleet.config import DEFAULT_ENDPOINT
from fleet.errors import FleetError, LogError
from fleet.logs.reader import LogMessage, iter_messages, read_metadata, recorded_counts
from fleet.logs.replay import (
    Clock,
    MonotonicClock,
    ReplayStats,
    replay,
    rewrite_namespace,
)
from fleet.logs.run_info import log_namespace

# ----------------------------------------------------------------------------- replay core


@dataclass
class ReplayOutcome:
    """What :func:`replay_log` did: one :class:`ReplayStats` per pass, the error that ended
    reading (``None`` when the file was read to its end) and how many messages went out."""

    passes: list[ReplayStats] = field(default_factory=list)
    error: LogError | None = None
    stopped: bool = False

    @property
    def messages(self) -> int:
        return sum(p.messages for p in self.passes)


class _Guarded:
    """Yields a log's messages and keeps, instead of raising, the LogError that ends them."""

    def __init__(self, messages: Iterator[LogMessage]) -> None:
        self._messages = messages
        self.error: LogError | None = None

    def __iter__(self) -> Iterator[LogMessage]:
        try:
            yield from self._messages
        except LogError as exc:
            self.error = exc


def replay_log(
    path: str | Path,
    put: Callable[[str, bytes], None],
    clock: Clock,
    *,
    speed: float = 1.0,
    start_s: float | None = None,
    end_s: float | None = None,
    topics: Sequence[str] | None = None,
    namespace: str | None = None,
    loop: bool = False,
    max_passes: int | None = None,
    stop: Callable[[], bool] | None = None,
    on_pass: Callable[[int], None] | None = None,
    progress: Callable[[int, LogMessage], None] | None = None,
) -> ReplayOutcome:
    """Replay the log at ``path`` through ``put(key, payload)`` with its original timing.

    ``start_s``/``end_s`` select by simulated stamp (s), ``topics`` are glob patterns on the
    recorded keys (``*`` also matches ``/``), ``namespace`` rewrites the recorded namespace
    (from the metadata, else the first key chunk) to another. With ``loop`` the selection is
    replayed again until ``stop()`` is true (or ``max_passes`` passes). Reading stops at
    the first damage of the file: everything before it has been put, and the
    :class:`LogError` is returned in ``error`` (never raised), ending any loop.
    ``on_pass(n)`` is called before pass n (1-based). A file that cannot be opened at all
    (missing, not MCAP) raises :class:`LogError`.
    """
    meta = read_metadata(path)
    mapper: Callable[[str], str] | None = None
    if namespace is not None:
        old = log_namespace(meta)
        mapper = rewrite_namespace(namespace, old)
    topic_list = list(topics) if topics else None
    outcome = ReplayOutcome()
    n = 0
    while True:
        n += 1
        if on_pass is not None:
            on_pass(n)
        guarded = _Guarded(iter_messages(path, topics=topic_list, start_s=start_s, end_s=end_s))
        stats = replay(guarded, put, clock, speed=speed, namespace_map=mapper, progress=progress, stop=stop)
        outcome.passes.append(stats)
        if guarded.error is not None:
            outcome.error = guarded.error
            break
        if stats.stopped:
            outcome.stopped = True
            break
        if not loop or (max_passes is not None and n >= max_passes) or stats.messages == 0:
            break
        if stop is not None and stop():
            outcome.stopped = True
            break
    return outcome


def expected_total(path: str | Path, topics: Sequence[str] | None, start_s: float | None,
                   end_s: float | None) -> int | None:
    """Messages a replay pass will put, when the log says so cheaply (its ``fleet.counts``
    record, written by a recorder that finished); ``None`` when unknown (killed recorder,
    or a time window that the counts cannot answer)."""
    if start_s is not None or end_s is not None:
        return None
    try:
        counts = recorded_counts(path)
    except LogError:
        return None
    if counts is None:
        return None
    if not topics:
        return sum(counts.values())
    return sum(v for k, v in counts.items() if any(fnmatch.fnmatchcase(k, p) for p in topics))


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
    from fleet.runtime.transport import (
        ZenohEndpoints,
        make_zenoh_config,
        read_json5_file,
    )

    zc = FleetConfig().zenoh
    extra = read_json5_file(str(zenoh_config)) if zenoh_config else None
    return make_zenoh_config(ZenohEndpoints(connect=tuple(connect), mode="client"), zc.lease_ms,
                             zc.keep_alive_per_lease, extra, extra_source=str(zenoh_config) if zenoh_config else None)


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
        speed: float = typer.Option(1.0, "--speed", help="1 = as recorded, 2 = twice as fast, 0 = as fast as possible."),
        start: Optional[float] = typer.Option(None, "--start", help="First simulated second to replay."),
        end: Optional[float] = typer.Option(None, "--end", help="Last simulated second to replay."),
        topics: list[str] = typer.Option([], "--topics", help="Glob pattern of keys to replay, e.g. "
                                         "'*/robot/*/rays' (repeatable; '*' also matches '/')."),
        loop: bool = typer.Option(False, "--loop", help="Replay the selection again and again until interrupted."),
        namespace: Optional[str] = typer.Option(None, "--namespace", help="Replay into this namespace instead "
                                                "of the recorded one."),
        connect: list[str] = typer.Option([DEFAULT_ENDPOINT], "--connect", help="Zenoh endpoint (repeatable)."),
        zenoh_config: Optional[Path] = typer.Option(None, "--zenoh-config", help="Extra Zenoh json5 (TLS, auth)."),
        settle: float = typer.Option(0.5, "--settle", help="Seconds to wait after connecting, so that remote "
                                     "subscribers are known before the first put."),
        progress: Optional[bool] = typer.Option(None, "--progress/--no-progress", help="Default: a bar on a terminal."),
    ) -> None:
        """Put a log's messages back on the network with their original timing."""
        from fleet.runtime.signals import install_stop_signals
        from fleet.runtime.transport import open_session

        if math.isnan(speed):
            raise FleetError("must be a number", field="--speed")
        if start is not None and end is not None and end < start:
            raise FleetError(f"--end {end} is before --start {start}", field="--end")
        _check_namespace(namespace)
        read_metadata(file)  # a file that is not a log at all fails here, before we connect
        stop = threading.Event()
        install_stop_signals(stop)
        total = expected_total(file, topics or None, start, end)
        bar = progress if progress is not None else sys.stderr.isatty()
        shown: Any = _RichProgress(total) if bar else _PlainProgress(typer.echo, total)
        with open_session(_zenoh_session_config(connect, zenoh_config)) as session:
            put = _Publishers(session)
            try:
                if settle > 0:
                    stop.wait(settle)
                outcome = replay_log(file, put, MonotonicClock(), speed=speed, start_s=start, end_s=end,
                                     topics=topics or None, namespace=namespace, loop=loop, stop=stop.is_set,
                                     on_pass=shown.start_pass, progress=shown)
                # Let the last samples leave before the session closes.
                time.sleep(0.2)
            finally:
                shown.close()
                put.close()
        last = outcome.passes[-1] if outcome.passes else ReplayStats()
        typer.echo(f"replay: {outcome.messages} messages in {len(outcome.passes)} pass(es), "
                   f"{last.wall_s:.2f} s wall for {last.log_span_s:.2f} s recorded, max lag {last.max_lag_s:.3f} s"
                   + (" (interrupted)" if outcome.stopped else ""))
        if outcome.error is not None:
            typer.echo(f"fleet: error: replay stopped after {outcome.messages} messages: {outcome.error.one_line()}",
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
    ) -> None:
        """Draw a run's figures (map, distances, velocities, tracking) and write an HTML page."""
        from fleet.logs.report import write_report
        from fleet.launch.options import common
        from robot_agent.design import design_controller

        cfg = common([], [], "fleet", config, [], None, "warning").cfg if config is not None else None
        result = write_report(path, out, at_s=tuple(at), map_yaml=map, design=design_controller, config=cfg)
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
        dst: Path = typer.Argument(..., help="The MCAP file to write."),
        foxglove: bool = typer.Option(True, "--foxglove/--no-foxglove", help="Write Foxglove's protobuf schemas "
                                      "(the only format so far)."),
        map: Optional[Path] = typer.Option(None, "--map", help="The prior map's ROS YAML (default: the scenario's)."),
    ) -> None:
        """Convert a log to Foxglove's schemas (Grid, LaserScan, SceneUpdate, FrameTransforms)."""
        from fleet.logs.foxglove import export_foxglove

        if not foxglove:
            raise FleetError("only --foxglove export exists", field="--foxglove")
        if src.resolve() == dst.resolve():
            raise FleetError("refusing to overwrite the input", file=str(dst))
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
        from fleet.logs.foxglove import run_view
        from fleet.runtime.signals import install_stop_signals

        _check_namespace(namespace)
        stop = threading.Event()
        install_stop_signals(stop)
        run_view(_zenoh_session_config(connect, zenoh_config), namespace, host, port, stop, map_yaml=map,
                 duration_s=duration, out=typer.echo)

"""``fleet up``: run a whole fleet on this machine, one OS process per role.

It starts a hub router, the recorder, the map server, the scheduler, one process per robot
and the world, each running ``fleet.cli`` with its role's arguments (forked from a server
that imported the fleet's modules once, :mod:`fleet.launch.forkserver`, or with ``preload=False``
each as ``python -m fleet.cli ...``) on a fresh loopback port and namespace;
waits until each holds its liveliness token; follows the world's clock for the progress
bar; then stops everything in order (robots, scheduler, map server, then the recorder once
it has every process's final count) and writes ``OUT/summary.json`` from the MCAP log.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from fleet.access.policy import router_limits
from fleet.errors import FleetError, LogError
from fleet.messages import ALIVE, EVERYTHING, MAP_SERVER, SCHEDULER, Clock, key_of, robot_token
from fleet.launch.forkserver import ForkedProcess, ForkServer, set_parent_death_signal
from fleet.launch.options import common, load_scenario_checked, scenario_path, settled
from fleet.limits import check_grid_limits
from fleet.logs.reader import iter_messages, read_metadata
from fleet.logs.summary import summarize
from fleet.mapio import read_ros_map
from fleet.launch.kernels import kernel_modules
from fleet.runtime.loopback import free_tcp_port
from fleet.runtime.signals import append_native_stacks
from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, open_session
from fleet.scenario import load_scenario
from robot_agent.design import DirectoryDesignCache

#: What each forked child runs: the command line's entry point, named as data (this package
#: does not import the CLI; the CLI imports it).
CLI_ENTRY = "fleet.cli:main"
#: Above this fraction of late robot-ticks a realtime run is said not to have kept real time
#: (the benchmark's "holds real time" is below 1 %).
LATE_WARNING_FRACTION = 0.01
#: A realtime run whose world took more than this many wall seconds per simulated second
#: (``clock_pace``) fell behind real time: ``fleet up`` warns.
PACE_WARNING = 1.02
#: What every fleet process imports; loaded once in the fork server. ``MODULE:FUNCTION`` is
#: also called there once: every process's numba kernels (:data:`fleet.launch.kernels.KERNELS`),
#: loaded from their on-disk cache (or compiled, on a machine's first run), so that no child compiles.
PRELOAD = ("fleet.cli", "fleet.cli.deploy", "fleet.logs.record", "fleet.scheduler.node", "fleet.runtime.transport",
           "map_server.node", "robot_agent.node", "robot_agent.design", "simworld.node",
           *(f"{module}:warm_up" for module in kernel_modules()))


#: Zenoh settings of the hub router. ``wait_before_close`` (µs, 0.1 s): a link the router cannot
#: push a blocking message into for this long is closed. Zenoh's default is 5 s, and while
#: the router waits it forwards nothing else from that publisher, so one subscriber that
#: stalls (a viewer paused in a debugger, a ``**`` subscriber whose callback sleeps) stopped
#: the whole lockstep fleet for ~10 s (tests/faults/test_stalled_subscriber.py). The kernel's
#: socket buffers absorb several seconds of the fleet's traffic before the wait starts, so a
#: subscriber only briefly starved of CPU is not affected.
def router_json5_text(robot_ids: Sequence[int] = (), namespace: str = EVERYTHING) -> str:
    """The loopback router's settings: blocking puts wait long before a link is closed, and
    the same size and rate limits as a deployed hub (:func:`fleet.access.policy.router_limits`;
    rates only for ``robot_ids`` in ``namespace``)."""
    conf = router_limits(robot_ids, namespace)
    conf["transport"]["link"]["tx"] = {"queue": {"congestion_control": {"block": {"wait_before_close": 100000}}}}
    return json.dumps(conf)


#: Without robot ids (``fleet router`` with no --zenoh-config): the size limit only.
ROUTER_JSON5 = router_json5_text()


@dataclass(frozen=True)
class UpOptions:
    """What ``fleet up`` was asked to do."""

    scenario: str
    robots: int | None
    seed: int
    duration_s: float
    out: Path
    #: A ROS map YAML used instead of the scenario's (``fleet up --map``).
    map: Path | None = None
    realtime: bool = False
    namespace: str | None = None
    config: Path | None = None
    sets: tuple[str, ...] = ()
    log_level: str = "info"
    progress: bool = False
    start_timeout_s: float = 60.0
    #: Extra ``--set`` for one robot only: {robot id: ("section.key=value", ...)}
    robot_sets: dict[int, tuple[str, ...]] = field(default_factory=dict)
    #: Where the controller design is cached (default ``OUT/design_cache``); Monte Carlo
    #: trials share one, so the design is computed once for all of them.
    design_cache: Path | None = None
    #: Fork the children from a server that imported the fleet's modules once (saves ~3 s of
    #: CPU per run); False starts each as a fresh ``python -m fleet.cli``.
    preload: bool = True

    def design_cache_dir(self) -> Path:
        return self.design_cache if self.design_cache is not None else self.out / "design_cache"


#: Thread-count variables of the numeric libraries, set to 1 for each child unless set already.
_ONE_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes] | ForkedProcess
    log_path: Path


class Fleet:
    """The child processes of one ``fleet up``, started and stopped in order."""

    def __init__(self, out: Path, log_level: str, preload: bool = True, info: dict[str, Any] | None = None) -> None:
        self.out = out
        self.log_level = log_level
        self.children: list[Child] = []
        self.lost: list[str] = []
        self.killed: list[str] = []  # children that did not stop when asked, killed (in that order)
        # OUT/fleet.json: where to attach a viewer, a replay or a test to the running fleet,
        # and which pid is which process (forked children all show the server's command line).
        self.info: dict[str, Any] = {**(info or {}), "processes": {}}
        (out / "logs").mkdir(parents=True, exist_ok=True)
        self._write_info()
        self._env = dict(os.environ, PYTHONUNBUFFERED="1")
        # One process per robot: numerics stay on one thread each. OpenBLAS would start a
        # thread per core in every process (0.2 s of CPU at import alone) for matrices of 2x2.
        for var in _ONE_THREAD_ENV:
            self._env.setdefault(var, "1")
        self._server = (ForkServer(self._env, out / "logs" / "forkserver.log", CLI_ENTRY, PRELOAD)
                        if preload else None)

    def start(self, name: str, args: list[str]) -> Child:
        log_path = self.out / "logs" / f"{name}.log"
        argv = [*args, "--log-level", self.log_level]
        proc: subprocess.Popen[bytes] | ForkedProcess
        if self._server is not None:
            proc = self._server.spawn(argv, log_path, self._env, name)
        else:
            with open(log_path, "wb") as fh:
                proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", *argv], stdin=subprocess.DEVNULL,
                                        stdout=fh, stderr=subprocess.STDOUT, env=self._env, process_group=0,
                                        preexec_fn=set_parent_death_signal)
        child = Child(name, proc, log_path)
        self.children.append(child)
        self.info["processes"][name] = proc.pid
        self._write_info()
        return child

    def _write_info(self) -> None:
        tmp = self.out / "fleet.json.tmp"
        tmp.write_text(json.dumps(self.info) + "\n")
        tmp.replace(self.out / "fleet.json")  # readers never see half a file

    def close(self) -> None:
        """After the children have ended: let the fork server go."""
        if self._server is not None:
            self._server.close()

    def check(self) -> None:
        for child in self.children:
            code = child.proc.poll()
            if code is not None and code != 0:
                tail = child.log_path.read_text(errors="replace").strip().splitlines()[-5:]
                raise FleetError(f"{child.name} exited with code {code}: " + " | ".join(tail), file=str(child.log_path))

    def stop(self, names: list[str], timeout_s: float = 10.0) -> None:
        """SIGINT the named children and wait; SIGKILL what does not stop in time, after asking
        it for its threads' stacks (SIGUSR1, :mod:`fleet.runtime.signals`), which land in its log,
        and, when py-spy is installed, writing their native frames there too."""
        chosen = [child for child in self.children if child.name in names and child.proc.poll() is None]
        for child in chosen:
            child.proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout_s
        for child in chosen:
            try:
                child.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.proc.send_signal(signal.SIGUSR1)
                try:
                    child.proc.wait(1.0)
                except subprocess.TimeoutExpired:
                    append_native_stacks(child.proc.pid, child.log_path, f"{child.name} did not stop")
                    child.proc.kill()
                    child.proc.wait()
                    self.killed.append(child.name)

    def kill_all(self) -> None:
        for child in self.children:
            if child.proc.poll() is None:
                child.proc.kill()
        for child in self.children:
            child.proc.wait()
        self.close()


def run_up(opts: UpOptions, err: IO[str] | None = None) -> dict[str, Any]:
    """Run the fleet; returns the summary (also written to ``OUT/summary.json``)."""
    err = err or sys.stderr
    out = opts.out
    shared = common([], [], opts.namespace or "fleet", opts.config, list(opts.sets), None, opts.log_level,
                    scenario=opts.scenario)
    summary_file = SummaryFile.reserve(out / "summary.json")  # before anything writes there
    try:
        # Sizes first (a second, before the design's several): the map and the configuration's limits.
        _check_sizes(opts, shared)
        # The inflation is settled on the design first: the graph the scenario is checked on follows from it.
        shared = _check_safety(shared, opts.design_cache_dir())
        scenario, occ, _ = load_scenario_checked(opts.scenario, opts.robots, opts.map, shared.cfg, shared.source,
                                                 seed=opts.seed)
    except FleetError:
        summary_file.discard()  # a refused run leaves no summary behind
        raise
    namespace = opts.namespace or f"fleet_{uuid.uuid4().hex[:8]}"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    # A fresh run's task ids start at 1: the state kept is for a scheduler restarted within a run.
    (out / "scheduler_state" / "scheduler_state.json").unlink(missing_ok=True)
    config_path = out / "config.toml"
    config_path.write_text(shared.config_text)  # the resolved configuration, shared by every child
    base = ["--connect", endpoint, "--namespace", namespace, "--config", str(config_path)]
    print(f"fleet up: router on {endpoint}, namespace {namespace}, output in {out}", file=err, flush=True)
    scen = ["--scenario", opts.scenario] + (["--robots", str(opts.robots)] if opts.robots else [])
    map_args = ["--map", str(Path(opts.map).resolve())] if opts.map is not None else []
    mcap_path = out / "run.mcap"
    fleet = Fleet(out, opts.log_level, preload=opts.preload, info={"endpoint": endpoint, "namespace": namespace})
    t_wall0 = time.monotonic()
    interrupted = False
    incomplete: str | None = None

    def on_signal(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    # Explicitly: started in the background of a script, SIGINT arrives ignored and Python
    # would install no handler of its own. Children run in their own process groups.
    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        router_json5 = out / "router.json5"
        router_json5.write_text(router_json5_text(tuple(r.id for r in scenario.robots), namespace) + "\n")
        fleet.start("router", ["router", "--listen", endpoint, "--config", str(config_path),
                               "--zenoh-config", str(router_json5)])
        # As long as any other process gets to start: a fresh interpreter (--no-preload) on a
        # loaded machine once took more than 20 s to listen.
        _wait_port(endpoint, fleet, opts.start_timeout_s)
        zconf = make_zenoh_config(ZenohEndpoints(connect=(endpoint,), mode="client"), shared.cfg.zenoh.lease_ms,
                                  shared.cfg.zenoh.keep_alive_per_lease)
        with open_session(zconf) as session:
            watcher = _Watcher(session, namespace)
            try:
                fleet.start("recorder", ["record", "--out", str(mcap_path), "--seed", str(opts.seed), "--mode",
                                         "realtime" if opts.realtime else "lockstep", *scen, *base])
                watcher.wait_alive(["recorder"], opts.start_timeout_s, fleet)
                fleet.start("map_server", ["map-server", "--scenario", opts.scenario, *map_args,
                                           "--state-dir", str(out / "map_state"), *base])
                fleet.start("scheduler", ["scheduler", *scen, *map_args, "--state-dir", str(out / "scheduler_state"),
                                          *base])
                for r in scenario.robots:
                    extra = [a for s in opts.robot_sets.get(r.id, ()) for a in ("--set", s)]
                    fleet.start(f"robot{r.id}", ["robot", "--id", str(r.id), "--cache-dir", str(opts.design_cache_dir()),
                                                 *base, *extra])
                names = [MAP_SERVER, SCHEDULER, *(robot_token(r.id) for r in scenario.robots)]
                watcher.wait_alive(names, opts.start_timeout_s, fleet)
                mode = ["--realtime"] if opts.realtime else ["--lockstep"]
                world = fleet.start("world", ["world", *scen, *map_args, "--seed", str(opts.seed), "--duration",
                                              str(opts.duration_s), *mode, *base])
                try:
                    _follow(world, watcher, opts, fleet, err)
                except KeyboardInterrupt:
                    # Ctrl-C: end the run early but cleanly, so the log and the summary are whole.
                    interrupted = True
                    print("fleet up: interrupted; stopping the fleet", file=err, flush=True)
                    fleet.stop(["world"])
                except EssentialLost as exc:
                    # The run cannot go on, but what the log holds is still a run: stop the
                    # rest in order and summarise it, marked incomplete.
                    incomplete = exc.one_line()
                    print(f"fleet up: {incomplete}; stopping the fleet", file=err, flush=True)
                    fleet.stop(["world"])
            finally:
                watcher.close()
        code = fleet.children[-1].proc.wait() if fleet.children[-1].name == "world" else None
        # Each before what it watches: the scheduler would log every robot that exits first
        # as gone, a robot a map server that exits first (and drive on its own rays).
        fleet.stop(["scheduler"])
        fleet.stop([f"robot{r.id}" for r in scenario.robots])
        fleet.stop(["map_server"])
        time.sleep(0.5)  # let the last stats reach the recorder before it drains
        fleet.stop(["recorder"], timeout_s=30.0)
        fleet.stop(["router"])
        fleet.close()
        failed = code not in (0, None)
    except BaseException:
        fleet.kill_all()
        raise
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    wall = time.monotonic() - t_wall0
    try:
        meta = read_metadata(str(mcap_path))
    except LogError as exc:  # the recorder died before its metadata reached the disk
        meta, incomplete = {}, incomplete or exc.one_line()
    summary = summarize(iter_messages(str(mcap_path)), meta, occupancy=occ) if meta else {}
    summary.update({"scenario": scenario.name, "seed": opts.seed, "robots": len(scenario.robots),
                    "mode": "realtime" if opts.realtime else "lockstep", "total_wall_time_s": round(wall, 3)})
    summary["lost_processes"] = sorted(fleet.lost)
    summary["killed_at_stop"] = list(fleet.killed)
    if interrupted:
        summary["interrupted"] = True
    if failed and incomplete is None:
        summary["failed"] = f"the world exited with code {code}; see {out / 'logs' / 'world.log'}"
    if incomplete is not None:
        summary["incomplete"] = incomplete
    summary_file.write(summary)
    for warning in (late_warning(summary), pace_warning(summary), lost_warning(summary),
                    short_log_warning(summary, opts.duration_s, shared.cfg.controller.sample_time_s),
                    uncounted_warning(summary, [c.name for c in fleet.children]),
                    killed_warning(summary, out / "logs")):
        if warning is not None:
            print(f"fleet up: warning: {warning}", file=err, flush=True)
    if incomplete is not None:
        raise FleetError(f"{incomplete}; the summary of what the log holds is in {summary_file.path}")
    return summary


def killed_warning(summary: dict[str, Any], logs: Path) -> str | None:
    """What to tell the user when processes had to be killed at the end, or None."""
    killed = summary.get("killed_at_stop") or []
    if not killed:
        return None
    where = ", ".join(str(logs / f"{name}.log") for name in killed)
    return (f"{', '.join(killed)} did not stop within its time after SIGINT and was killed; its threads' stacks "
            f"are at the end of {where}. Its last counts may be missing, so messages_published "
            f"({summary.get('messages_published')}) may fall short of messages_logged "
            f"({summary.get('messages_logged')}).")


def lost_warning(summary: dict[str, Any]) -> str | None:
    """What to tell the user when the log holds fewer messages than the processes published, or None."""
    published, logged = summary.get("messages_published"), summary.get("messages_logged")
    if not isinstance(published, int) or not isinstance(logged, int) or published <= logged:
        return None
    return (f"{published - logged} of the {published} messages the processes published are not in the log "
            f"({logged} logged): Zenoh dropped them on the way (state and control messages are dropped rather "
            "than queued when a link is congested or lost) or the recorder could not keep up, so the log and its "
            "figures miss them: a process or a link stalled, or this machine was too loaded for this fleet "
            "(summary.json: messages_published)")


#: fleet up's children that send no ProcessStats.
_UNCOUNTED = ("router", "recorder")


def uncounted_warning(summary: dict[str, Any], children: list[str]) -> str | None:
    """What to tell the user when processes that ran have no counts in the log (their stats
    never reached the recorder, so ``messages_published`` leaves them out), or None. A lost
    or killed process is told of already."""
    counted = summary.get("published_by_process")
    if not isinstance(counted, dict) or not summary.get("messages_logged"):
        return None
    told = set(summary.get("lost_processes") or ()) | set(summary.get("killed_at_stop") or ())
    missing = [n for n in children if n not in _UNCOUNTED and n not in counted and n not in told]
    if not missing:
        return None
    return (f"the log has no counts from {', '.join(missing)}: their stats never reached the recorder (it stalled, "
            "or its link did, while they stopped), so messages_published leaves them out and cannot be compared "
            "with messages_logged (summary.json: published_by_process)")


def short_log_warning(summary: dict[str, Any], duration_s: float, dt_s: float) -> str | None:
    """What to tell the user when the log ends before the run did (the recorder stalled and
    missed its end, and with it every process's last counts), or None. The world runs
    ``round(duration_s / dt_s)`` ticks of ``dt_s``."""
    sim_s = summary.get("sim_time_s")
    if summary.get("interrupted") or summary.get("failed") or summary.get("incomplete") \
            or not math.isfinite(duration_s) or not isinstance(sim_s, (int, float)):
        return None
    ran_s = round(duration_s / dt_s) * dt_s
    if sim_s >= ran_s - dt_s / 2:
        return None
    return (f"the log holds {sim_s:.1f} of the {ran_s:.1f} simulated seconds the world ran: the recorder missed "
            "the end of the run (it stalled, or its link did), so the summary's figures and counts stop there "
            "(summary.json: sim_time_s)")


def pace_warning(summary: dict[str, Any]) -> str | None:
    """What to tell the user of a realtime run whose world fell behind the wall clock, or None."""
    pace = summary.get("clock_pace")
    if summary.get("mode") != "realtime" or pace is None or pace <= PACE_WARNING:
        return None
    return (f"the world took {pace:.3f} s of wall time per simulated second: it fell behind real time (its log "
            "says at which ticks), so the fleet ran slower than a real floor; run --lockstep, or fewer robots "
            "(summary.json: clock_pace)")


def late_warning(summary: dict[str, Any]) -> str | None:
    """What to tell the user of a realtime run whose robots' commands were often late, or of
    a lockstep run whose world stepped without some robot's command at all; else None."""
    late = summary.get("late_commands") or {}
    fraction = late.get("fraction")
    per_robot = summary.get("per_robot", {})
    if summary.get("mode") == "lockstep":
        # Lockstep waits for every robot: a tick without one is a robot whose process was
        # lost (fleet up says so already), or one that was later than world.lockstep_wait_s
        # or seen gone while it ran (its link or its process stalled).
        lost = set(summary.get("lost_processes") or ())
        stalled = {int(rid): r.get("late_commands", 0) for rid, r in per_robot.items()
                   if f"robot{rid}" not in lost and r.get("late_commands", 0)}
        if not stalled:
            return None
        worst_id = max(stalled, key=lambda rid: stalled[rid])
        return (f"the world stepped {sum(stalled.values())} of {late.get('of')} robot-ticks without the command of "
                f"a robot that was still running ({len(stalled)} robots; robot {worst_id}: {stalled[worst_id]}): it "
                "stopped waiting for robots later than world.lockstep_wait_s or seen gone for a while, so those "
                "ticks are not the lockstep run; the world's and the robots' logs say which and when (summary.json: "
                "late_commands)")
    if fraction is None or fraction <= LATE_WARNING_FRACTION:
        return None
    worst = max(((int(rid), r.get("late_commands", 0)) for rid, r in per_robot.items()),
                key=lambda item: item[1], default=(None, 0))
    return (f"the world stepped {late['late']} of {late['of']} robot-ticks ({100 * fraction:.1f} %) without the "
            f"robot's command of that tick (robot {worst[0]}: {worst[1]}): this machine did not keep "
            f"{summary.get('robots')} robots in real time, so the run is not what a real-time fleet does; "
            "run --lockstep, or fewer robots (summary.json: late_commands)")


class SummaryFile:
    """``OUT/summary.json``, whose disk space is taken before the run starts.

    A run that fills the disk must still leave its summary: :meth:`reserve` writes a
    placeholder (valid JSON saying the run is in progress, padded to :attr:`RESERVE_BYTES`)
    and :meth:`write` overwrites it in place, so the final summary needs no new space. It
    also refuses, before anything starts, an output folder that cannot be written.
    """

    RESERVE_BYTES = 256 * 1024

    def __init__(self, path: Path) -> None:
        self.path = path

    @classmethod
    def reserve(cls, path: Path) -> SummaryFile:
        placeholder = json.dumps({"incomplete": "the run is in progress, or fleet up was killed"}) + "\n"
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "w", encoding="utf-8") as fh:
                fh.write(placeholder.ljust(cls.RESERVE_BYTES - 1) + "\n")
        except OSError as exc:
            raise FleetError(f"cannot write the output folder: {exc.strerror or exc}", file=str(path.parent),
                             field="--out") from None
        return cls(path)

    def discard(self) -> None:
        """Remove the placeholder of a run that never started."""
        self.path.unlink(missing_ok=True)

    def write(self, summary: dict[str, Any]) -> None:
        data = (json.dumps(summary, indent=2) + "\n").encode()
        try:
            with open(self.path, "r+b") as fh:
                fh.write(data)
                fh.truncate(len(data))
        except OSError as exc:
            raise FleetError(f"cannot write the summary: {exc.strerror or exc}", file=str(self.path)) from None


def _check_sizes(opts: UpOptions, shared: Any) -> None:
    """Refuse a map or configuration beyond :mod:`fleet.limits` before the design is computed
    (the full check of the scenario against its graph needs the settled inflation, later)."""
    scenario = load_scenario(scenario_path(opts.scenario), opts.map)
    occ = read_ros_map(scenario.map_yaml, shared.cfg.grid.resolution_m)
    check_grid_limits(shared.cfg, occ.data.shape[0], occ.data.shape[1], occ.resolution_m, shared.source)


def _check_safety(shared: Any, cache_dir: Path) -> Any:
    """Refuse a configuration that breaks the safety inequality before anything starts, and
    settle an ``"auto"`` inflation on the design; returns the options with that configuration.

    Every robot checks it too, but then each robot process would exit with it in turn and
    the user would get ``fleet up``'s view of a child that died. The design is cached where
    the robots look for it, so this costs them nothing.
    """
    return settled(shared, DirectoryDesignCache(cache_dir))


def _wait_port(endpoint: str, fleet: Fleet, timeout_s: float = 20.0) -> None:
    import socket

    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        fleet.check()
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise FleetError(f"the router did not listen on {endpoint} within {timeout_s} s")


class _Watcher:
    """Follows liveliness tokens and the world's clock from ``fleet up``'s own session."""

    def __init__(self, session: Any, namespace: str) -> None:
        import zenoh

        self.alive: set[str] = set()
        self.sim_s = 0.0
        self._lock = threading.Lock()
        prefix = f"{namespace}/{ALIVE}/"

        def on_token(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr)[len(prefix):]
            with self._lock:
                (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(name)

        # Only the newest clock matters, read when the progress is shown: a ring of one keeps
        # it without a Python callback for each of the world's ticks.
        self._clock = session.declare_subscriber(f"{namespace}/{key_of(Clock)}", zenoh.handlers.RingChannel(1))
        self._subs = [session.liveliness().declare_subscriber(prefix + EVERYTHING, on_token, history=True), self._clock]

    def sim_time_s(self) -> float:
        """Simulated time (s) of the newest clock heard."""
        sample = self._clock.handler.try_recv()
        if sample is not None:
            try:
                self.sim_s = Clock.decode(sample.payload.to_bytes()).stamp
            except Exception:
                pass  # a bad clock is the world's business; keep the last good time
        return self.sim_s

    def wait_alive(self, names: list[str], timeout_s: float, fleet: Fleet) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            fleet.check()
            with self._lock:
                missing = [n for n in names if n not in self.alive]
            if not missing:
                return
            if time.monotonic() > deadline:
                raise FleetError(f"not alive after {timeout_s:.0f} s: {', '.join(missing)}")
            time.sleep(0.05)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass


def _follow(world: Child, watcher: _Watcher, opts: UpOptions, fleet: Fleet, err: IO[str]) -> None:
    """Wait for the world to finish, showing progress in simulated seconds."""
    total = opts.duration_s
    if opts.progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(TextColumn("[bold]fleet up"), BarColumn(), TextColumn("{task.completed:.1f}/{task.total:.0f} s sim"),
                      TimeElapsedColumn(), transient=False) as bar:
            task = bar.add_task("sim", total=total)
            while world.proc.poll() is None:
                _check_others(fleet, world, err)
                bar.update(task, completed=min(watcher.sim_time_s(), total))
                time.sleep(0.1)
            bar.update(task, completed=min(watcher.sim_time_s(), total))
    else:
        last = -1e9
        while world.proc.poll() is None:
            _check_others(fleet, world, err)
            sim_s = watcher.sim_time_s()
            if sim_s - last >= max(10.0, total / 10):
                last = sim_s
                print(f"fleet up: {sim_s:.1f} / {total:.0f} s simulated", file=err, flush=True)
            time.sleep(0.2)
        print(f"fleet up: {watcher.sim_time_s():.1f} / {total:.0f} s simulated, done", file=err, flush=True)


#: Without these the run cannot go on; any other process may be lost (a robot, the map
#: server, the scheduler) and the fleet keeps going without it, as it would on a floor.
ESSENTIAL = ("router", "recorder")


class EssentialLost(FleetError):
    """An essential process (:data:`ESSENTIAL`) ended during the run; the run is cut short."""


#: Free bytes below which a folder counts as full (a process could not even log its error).
FULL_DISK_BYTES = 64 * 1024


def exit_reason(code: int | None, log_tail: list[str], out: Path | None = None) -> str:
    """Why a child ended, in one line: the last error its log names, else its exit code or
    signal (a process killed with SIGKILL writes nothing), and a full disk under ``out``
    (where its log could not be written either)."""
    if code is not None and code < 0:
        try:
            how = f"killed by {signal.Signals(-code).name}"
        except ValueError:
            how = f"killed by signal {-code}"
    else:
        how = f"exit code {code}"
    errors = [line for line in log_tail if "error" in line.lower()]
    last = (errors or log_tail or [""])[-1].strip()
    if not last and out is not None:
        try:
            free = shutil.disk_usage(out).free
        except OSError:
            free = None
        if free is not None and free < FULL_DISK_BYTES:
            last = f"No space left on device ({free} bytes free under {out})"
    return f"{how}: {last}" if last else how


def _check_others(fleet: Fleet, world: Child, err: IO[str]) -> None:
    for child in fleet.children:
        if child is world or child.proc.poll() is None or child.name in fleet.lost:
            continue
        tail = child.log_path.read_text(errors="replace").strip().splitlines()[-3:]
        if child.name in ESSENTIAL:
            raise EssentialLost(f"{child.name} stopped during the run ({exit_reason(child.proc.returncode, tail, fleet.out)})",
                                file=str(child.log_path))
        fleet.lost.append(child.name)
        print(f"fleet up: {child.name} stopped during the run (code {child.proc.returncode}); going on without it",
              file=err, flush=True)

"""Start a fleet process by process, break it, watch it, and always clean up.

A :class:`FleetRig` owns one fleet: a unique namespace, a router on a fresh loopback port,
one shared configuration file (``--config``; every process reads the same values), a
design cache shared between the tests of a run, and every child process, each in its own
process group (and dying with the test process through ``PR_SET_PDEATHSIG``). Closing the
rig SIGKILLs every process group it started, whatever state the processes are in (a
SIGSTOPped one included), and a hard wall-clock timer does the same should a test hang
past its budget.

The rig also holds one observer Zenoh session in the test process (client of the same
router) that tests use to watch liveliness tokens, record keys with their wall receive
times, put garbage and query snapshots.

Also here: a network namespace with random packet loss and the start of the delaying TCP
proxy (:mod:`tests.faults.delay_proxy`) inside it, for the network fault tests: loopback
only, the namespace's own ``lo``, and a Unix socket to reach the router.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from fleet.config import load_config
from fleet.messages import Clock, RobotState
from fleet.runtime.loopback import free_tcp_port
from fleet.runtime.signals import append_native_stacks
from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, open_session

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"


def load_factor() -> float:
    """How much slower than on an idle machine a process runs now: the 1-minute load average
    per core, at least 1. Time bounds of start-ups scale by it (a Python process importing
    numpy, scipy and zenoh starts in about 1 s idle, 7 s at load 13 on two cores)."""
    return max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))


def config_toml(sets: Sequence[str]) -> str:
    """The fleet configuration with ``sets`` applied, as TOML text (as ``fleet up`` writes it)."""
    import json

    from fleet.config import to_dict

    cfg = load_config(None, "<defaults>", list(sets))
    lines = []
    for section, values in to_dict(cfg).items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
        lines.append("")
    return "\n".join(lines)


def _die_with_parent() -> None:
    """In the child: SIGKILL when the test process dies, so a crashed test leaves nothing."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class Proc:
    """One started process: its name (``robot2``), Popen and log file."""

    name: str
    popen: subprocess.Popen[bytes]
    log: Path
    started_wall: float

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def text(self) -> str:
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, n: int = 15) -> str:
        return "\n".join(self.text().strip().splitlines()[-n:])


@dataclass
class Sample:
    """A message the observer received: wall time (time.monotonic()), key under the namespace, payload."""

    wall: float
    key: str
    payload: bytes


class Tap:
    """Records every sample on some keys of the observer session (thread-safe list)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: list[Sample] = []

    def add(self, s: Sample) -> None:
        with self._lock:
            self._items.append(s)

    def items(self, key_filter: Callable[[str], bool] | None = None) -> list[Sample]:
        with self._lock:
            items = list(self._items)
        return [s for s in items if key_filter is None or key_filter(s.key)]

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


class FleetRig:
    """One fleet of real processes on a private router port and namespace.

    ``sets`` are ``section.key=value`` overrides written into the shared config file;
    ``cache_dir`` is the controller design cache (share it between rigs: the design is
    keyed by its parameters); ``max_wall_s`` is the hard timeout after which every process
    is killed.
    """

    def __init__(self, root: Path, *, sets: Sequence[str] = (), scenario: str = "default",
                 robots: int | None = None, cache_dir: Path | None = None, max_wall_s: float = 240.0,
                 log_level: str = "info", name: str = "faults") -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "logs").mkdir(exist_ok=True)
        self.namespace = f"{name}_{uuid.uuid4().hex[:10]}"
        self.port = free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.config_path = self.root / "config.toml"
        self.config_path.write_text(config_toml(sets))
        self.cfg = load_config(self.config_path.read_text(), str(self.config_path))
        self.scenario = scenario
        self.robots = robots
        self.cache_dir = Path(cache_dir) if cache_dir is not None else self.root / "design_cache"
        self.log_level = log_level
        self.procs: list[Proc] = []
        self._counts: dict[str, int] = {}
        self._session: zenoh.Session | None = None
        self._session_cm: Any = None
        self._declared: list[Any] = []
        self._alive: dict[str, bool] = {}
        self._alive_events: list[tuple[float, str, bool]] = []
        self._alive_lock = threading.Lock()
        self._closed = False
        self._hung: list[str] = []  # processes stop() had to SIGKILL
        self._timer = threading.Timer(max_wall_s, self._hard_timeout)
        self._timer.daemon = True
        self._timer.start()
        self.hard_timed_out = False

    # ------------------------------------------------------------------ processes
    def start(self, name: str, args: Sequence[str], *, prefix: Sequence[str] = (), with_common: bool = True,
              env: dict[str, str] | None = None) -> Proc:
        """Start ``python -m fleet.cli ARGS`` (after ``prefix``, e.g. ``ip netns exec NS``) as ``name``."""
        n = self._counts.get(name, 0)
        self._counts[name] = n + 1
        log = self.root / "logs" / (f"{name}.log" if n == 0 else f"{name}.{n}.log")
        common = ["--namespace", self.namespace, "--config", str(self.config_path), "--log-level", self.log_level] \
            if with_common else []
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        with open(log, "wb") as out:
            popen = subprocess.Popen([*prefix, sys.executable, "-m", "fleet.cli", *args, *common],
                                     stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                     start_new_session=True, env=full_env, cwd=str(self.root),
                                     preexec_fn=_die_with_parent)
        proc = Proc(name, popen, log, time.monotonic())
        self.procs.append(proc)
        return proc

    def proc(self, name: str) -> Proc:
        """The latest process started as ``name``."""
        for p in reversed(self.procs):
            if p.name == name:
                return p
        raise KeyError(name)

    def connect_args(self, endpoint: str | None = None) -> list[str]:
        return ["--connect", endpoint or self.endpoint]

    def _scenario_args(self) -> list[str]:
        return ["--scenario", self.scenario] + (["--robots", str(self.robots)] if self.robots else [])

    def router(self, extra_listen: Sequence[str] = (), zenoh_json5: str | None = None) -> Proc:
        """``fleet router`` on this rig's port (and ``extra_listen``), with ``zenoh_json5`` as its
        ``--zenoh-config`` if given; returns once it accepts connections."""
        listen = [a for e in (self.endpoint, *extra_listen) for a in ("--listen", e)]
        extra: list[str] = []
        if zenoh_json5 is not None:
            path = self.root / "router.json5"
            path.write_text(zenoh_json5 + "\n")
            extra = ["--zenoh-config", str(path)]
        p = self.start("router", ["router", *listen, "--config", str(self.config_path), "--log-level",
                                  self.log_level, *extra], with_common=False)
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            if not p.alive():
                raise AssertionError(f"the router exited: {p.tail()}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return p
            except OSError:
                time.sleep(0.05)
        raise AssertionError("the router does not listen")

    def map_server(self, state_dir: Path | None = None, *, endpoint: str | None = None,
                   prefix: Sequence[str] = ()) -> Proc:
        sd = ["--state-dir", str(state_dir)] if state_dir is not None else []
        return self.start("map_server", ["map-server", "--scenario", self.scenario, *sd,
                                         *self.connect_args(endpoint)], prefix=prefix)

    def scheduler(self, *, endpoint: str | None = None) -> Proc:
        return self.start("scheduler", ["scheduler", *self._scenario_args(), *self.connect_args(endpoint)])

    def robot(self, rid: int, *, endpoint: str | None = None, prefix: Sequence[str] = (),
              extra: Sequence[str] = ()) -> Proc:
        return self.start(f"robot{rid}", ["robot", "--id", str(rid), "--cache-dir", str(self.cache_dir),
                                           *self.connect_args(endpoint), *extra], prefix=prefix)

    def world(self, duration_s: float = float("inf"), *, realtime: bool = False, seed: int = 0,
              wait_for: Sequence[str] = (), endpoint: str | None = None) -> Proc:
        waits = [a for w in wait_for for a in ("--wait-for", w)]
        return self.start("world", ["world", *self._scenario_args(), "--seed", str(seed), "--duration", str(duration_s),
                                    "--realtime" if realtime else "--lockstep", *waits,
                                    *self.connect_args(endpoint)])

    def recorder(self, out: Path, *, name: str = "recorder", seed: int = 0) -> Proc:
        return self.start(name, ["record", "--out", str(out), "--seed", str(seed), *self._scenario_args(),
                                 *self.connect_args()])

    def robot_ids(self) -> list[int]:
        from fleet.launch.options import load_scenario_checked

        sc, _, _ = load_scenario_checked(self.scenario, self.robots, None, self.cfg)
        return list(sc.robot_ids())

    def fleet(self, *, state_dir: Path | None = None, robots: Sequence[int] | None = None,
              world: bool = True, duration_s: float = float("inf"), realtime: bool = False, seed: int = 0,
              recorder: Path | None = None, timeout_s: float = 60.0) -> None:
        """(Router), (recorder), map server, scheduler, robots and the world; returns once the world runs."""
        if not any(p.name == "router" and p.alive() for p in self.procs):
            self.router()
        self.observe()
        if recorder is not None:
            self.recorder(recorder)
            self.wait_alive(["recorder"], timeout_s)
        self.map_server(state_dir)
        self.scheduler()
        ids = list(robots) if robots is not None else self.robot_ids()
        for rid in ids:
            self.robot(rid)
        self.wait_alive(["map_server", "scheduler", *(f"robot/{r}" for r in ids)], timeout_s)
        if world:
            self.world(duration_s, realtime=realtime, seed=seed,
                       wait_for=["map_server", "scheduler", *(f"robot/{r}" for r in ids)])
            self.wait_alive(["world"], timeout_s)

    def signal(self, name: str, sig: int) -> float:
        """Send ``sig`` to the latest ``name`` process; returns the wall time it was sent."""
        p = self.proc(name)
        t = time.monotonic()
        os.kill(p.pid, sig)
        return t

    def kill(self, name: str) -> float:
        t = self.signal(name, signal.SIGKILL)
        self.proc(name).popen.wait(10)
        return t

    def stop(self, names: Sequence[str], timeout_s: float = 15.0) -> dict[str, int | None]:
        """SIGINT (the clean path) and wait; SIGKILL what does not stop. Returns exit codes.

        A process that does not stop in time is first asked for its threads' stacks (SIGUSR1,
        :mod:`fleet.runtime.signals`), which land in its log; :meth:`hung` reports them."""
        chosen = [self.proc(n) for n in names if self.proc(n).alive()]
        for p in chosen:
            os.kill(p.pid, signal.SIGINT)
        deadline = time.monotonic() + timeout_s
        for p in chosen:
            try:
                p.popen.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGUSR1)
                time.sleep(1.0)
                append_native_stacks(p.pid, p.log, f"{p.name} did not stop")  # when py-spy is installed
                os.killpg(p.pid, signal.SIGKILL)
                p.popen.wait(5)
                self._hung.append(p.name)
        return {n: self.proc(n).popen.returncode for n in names}

    def hung(self, lines: int = 80) -> str:
        """The log tails (with the stacks) of the processes :meth:`stop` had to kill."""
        return "\n".join(f"--- {n} did not stop on SIGINT; its log ends:\n{self.proc(n).tail(lines)}"
                         for n in self._hung)

    def check_running(self, names: Sequence[str]) -> None:
        for n in names:
            p = self.proc(n)
            if not p.alive():
                raise AssertionError(f"{n} exited with code {p.popen.returncode}:\n{p.tail()}")

    def close(self) -> None:
        """Kill every process group started here (stopped ones too) and close the observer."""
        if self._closed:
            return
        self._closed = True
        self._timer.cancel()
        self._kill_all()
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:
                pass
        if self._session_cm is not None:
            try:
                self._session_cm.__exit__(None, None, None)
            except Exception:
                pass
            self._session_cm = self._session = None

    def _kill_all(self) -> None:
        for p in self.procs:
            if p.popen.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        for p in self.procs:
            try:
                p.popen.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass

    def _hard_timeout(self) -> None:
        self.hard_timed_out = True
        self._kill_all()

    def __enter__(self) -> FleetRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ observing
    def observe(self, endpoint: str | None = None) -> zenoh.Session:
        """The observer session (opened once), with a liveliness watcher on ``alive/**``."""
        if self._session is not None:
            return self._session
        conf = make_zenoh_config(ZenohEndpoints(connect=(endpoint or self.endpoint,), mode="client"),
                                 self.cfg.zenoh.lease_ms, self.cfg.zenoh.keep_alive_per_lease)
        self._session_cm = open_session(conf)
        self._session = self._session_cm.__enter__()
        prefix = f"{self.namespace}/alive/"

        def on_token(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr)[len(prefix):]
            alive = sample.kind == zenoh.SampleKind.PUT
            with self._alive_lock:
                self._alive[name] = alive
                self._alive_events.append((time.monotonic(), name, alive))

        self._declared.append(self._session.liveliness().declare_subscriber(prefix + "**", on_token, history=True))
        return self._session

    @property
    def session(self) -> zenoh.Session:
        return self.observe()

    def alive(self, name: str) -> bool:
        with self._alive_lock:
            return self._alive.get(name, False)

    def alive_events(self, name: str | None = None) -> list[tuple[float, str, bool]]:
        with self._alive_lock:
            return [e for e in self._alive_events if name is None or e[1] == name]

    def wait_alive(self, names: Sequence[str], timeout_s: float, alive: bool = True) -> float:
        """Wait until every token in ``names`` exists (or, ``alive=False``, is gone); returns the wall time."""
        deadline = time.monotonic() + timeout_s
        while True:
            missing = [n for n in names if self.alive(n) != alive]
            if not missing:
                return time.monotonic()
            if time.monotonic() > deadline:
                tails = "\n".join(f"--- {p.name} (code {p.popen.poll()}):\n{p.tail(8)}" for p in self.procs
                                  if p.popen.poll() is not None)
                raise AssertionError(f"tokens {'not there' if alive else 'still there'} after {timeout_s} s: "
                                     f"{missing}\n{tails}")
            time.sleep(0.02)

    def tap(self, *suffixes: str) -> Tap:
        """Record every sample on ``namespace/suffix`` for each suffix (wildcards allowed)."""
        tap = Tap()
        plen = len(self.namespace) + 1

        def on_sample(sample: zenoh.Sample) -> None:
            tap.add(Sample(time.monotonic(), str(sample.key_expr)[plen:], sample.payload.to_bytes()))

        for s in suffixes:
            self._declared.append(self.session.declare_subscriber(f"{self.namespace}/{s}", on_sample))
        return tap

    def put(self, suffix: str, payload: bytes) -> None:
        """Put on ``namespace/suffix``, blocking rather than dropping (every message counts)."""
        self.session.put(f"{self.namespace}/{suffix}", payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def snapshot(self, timeout_s: float = 3.0) -> Any:
        """The map server's MapSnapshot, or None."""
        from fleet.messages import MapSnapshot

        for reply in self.session.get(f"{self.namespace}/map/snapshot", timeout=timeout_s):
            if reply.ok is not None:
                return MapSnapshot.decode(reply.ok.payload.to_bytes())
        return None


def wait_for(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.02, what: str = "condition") -> float:
    """Poll until ``predicate()``; returns the wall time; raises AssertionError after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return time.monotonic()
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not reached within {timeout_s} s")
        time.sleep(poll_s)


def decode_all(cls: Any, samples: Sequence[Sample]) -> list[tuple[float, Any]]:
    """(wall, message) for every sample that decodes as ``cls``."""
    out = []
    for s in samples:
        try:
            out.append((s.wall, cls.decode(s.payload)))
        except Exception:
            pass
    return out


def robot_states(samples: Sequence[Sample], robot_id: int | None = None) -> list[tuple[float, RobotState]]:
    """(wall, state) for every robot state in the clocks among ``samples`` (the world sends the
    states as rows of its clock), of robot ``robot_id`` only when given."""
    out = []
    for wall, clock in decode_all(Clock, samples):
        out += [(wall, st) for st in clock.robot_states() if robot_id is None or st.robot_id == robot_id]
    return out


# ---------------------------------------------------------------------- network faults

def netns_support() -> str | None:
    """None when network namespaces and iptables' ``statistic`` match can be used, else why not."""
    if os.geteuid() != 0:
        return "not root: network namespaces need CAP_NET_ADMIN"
    for tool in ("ip", "iptables"):
        if shutil.which(tool) is None:
            return f"no {tool} (apt-get install -y iproute2 iptables)"
    name = f"h9probe{os.getpid()}"
    try:
        subprocess.run(["ip", "netns", "add", name], check=True, capture_output=True, timeout=10)
    except (subprocess.SubprocessError, OSError) as exc:
        return f"cannot create a network namespace: {exc}"
    try:
        res = subprocess.run(["ip", "netns", "exec", name, "iptables", "-A", "OUTPUT", "-o", "lo", "-m", "statistic",
                              "--mode", "random", "--probability", "0.1", "-j", "DROP"], capture_output=True,
                             timeout=10)
        if res.returncode != 0:
            return f"iptables statistic match unavailable: {res.stderr.decode(errors='replace').strip()}"
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)
    return None


@contextmanager
def lossy_netns(loss: float) -> Iterator[str]:
    """A fresh network namespace whose loopback drops each packet with probability ``loss``.

    Everything in it talks over its own ``lo``: both directions of every TCP segment pass
    OUTPUT on ``lo``, so each direction loses ``loss`` of its packets (TCP retransmits).
    """
    name = f"h9_{uuid.uuid4().hex[:8]}"
    subprocess.run(["ip", "netns", "add", name], check=True, capture_output=True, timeout=10)
    try:
        ns = ["ip", "netns", "exec", name]
        subprocess.run([*ns, "ip", "link", "set", "lo", "up"], check=True, capture_output=True, timeout=10)
        subprocess.run([*ns, "iptables", "-A", "OUTPUT", "-o", "lo", "-m", "statistic", "--mode", "random",
                        "--probability", str(loss), "-j", "DROP"], check=True, capture_output=True, timeout=10)
        yield name
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)


def netns_drop_counts(name: str) -> int:
    """Packets the namespace's DROP rule has dropped so far."""
    res = subprocess.run(["ip", "netns", "exec", name, "iptables", "-L", "OUTPUT", "-v", "-n", "-x"],
                         capture_output=True, text=True, timeout=10)
    for line in res.stdout.splitlines():
        parts = line.split()
        if "DROP" in parts and "statistic" in line:
            return int(parts[0])
    return 0


def start_delay_proxy(rig: FleetRig, netns: str | None, upstream: str, delay_s: float,
                      name: str = "delay_proxy") -> tuple[Proc, int]:
    """Run :mod:`tests.faults.delay_proxy` in its own process (inside ``netns``: it listens on
    that namespace's loopback) and return it with its port. A process of its own, so that the
    test process's GIL and callbacks never stall the links it carries."""
    prefix = ["ip", "netns", "exec", netns] if netns else []
    n = rig._counts.get(name, 0)
    rig._counts[name] = n + 1
    log = rig.root / "logs" / f"{name}.log"
    port_file = rig.root / f"{name}.{n}.port"
    with open(log, "wb") as out:
        popen = subprocess.Popen([*prefix, sys.executable, "-m", "tests.faults.delay_proxy", upstream, str(delay_s),
                                  str(port_file)], stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                 start_new_session=True, cwd=str(REPO), preexec_fn=_die_with_parent,
                                 env=dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO)))
    proc = Proc(name, popen, log, time.monotonic())
    rig.procs.append(proc)
    deadline = time.monotonic() + 20
    while not (port_file.exists() and port_file.read_text().strip()):
        if popen.poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f"the delay proxy did not start: {proc.tail()}")
        time.sleep(0.05)
    return proc, int(port_file.read_text())


def delay_proxy_stats(proc: Proc) -> dict[str, float]:
    """The last stats line the proxy printed (it prints one every second)."""
    import json

    lines = [ln for ln in proc.text().splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {}


def log_times(text: str, needle: str, now_epoch: float | None = None) -> list[float]:
    """Epoch seconds of the log lines (``HH:MM:SS.mmm name LEVEL message``) that contain ``needle``.

    The log gives the time of day only: each is placed on the day that puts it nearest to
    ``now_epoch`` (default: now), which is right for any test shorter than half a day.
    """
    import datetime as dt

    now_epoch = time.time() if now_epoch is None else now_epoch
    now = dt.datetime.fromtimestamp(now_epoch)
    out = []
    for line in text.splitlines():
        if needle not in line:
            continue
        head = line.split(" ", 1)[0]
        try:
            t = dt.datetime.strptime(head, "%H:%M:%S.%f").time()
        except ValueError:
            continue
        best = None
        for shift in (-1, 0, 1):
            cand = dt.datetime.combine(now.date() + dt.timedelta(days=shift), t).timestamp()
            if best is None or abs(cand - now_epoch) < abs(best - now_epoch):
                best = cand
        out.append(best)
    return out

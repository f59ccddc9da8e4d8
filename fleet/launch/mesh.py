"""One fleet split across several Zenoh routers in a mesh (``python -m fleet.launch.mesh``).

Run from the namespace of router 0 (the hub machine; see :mod:`fleet.launch.netns`, or
plain loopback with one router). Every router ``i`` is ``fleet router --listen
tcp/ADDR_i:PORT``; router ``i > 0`` also ``--connect``s to router 0, so the routers form a
star. Zenoh 1.x routers that are linked run link-state routing among themselves
(``routing/router``): a subscription declared behind one router is propagated to the
others, which forward a publication over the router-router link once per link, whatever
the number of subscribers behind it. Nothing else is needed (no ``peers_failover_brokering``,
which is about peers, no gossip, no multicast scouting).

The world, map server, scheduler and recorder run behind router 0; the robots go round
robin over the routers (robot with index j behind router ``j % K``), or with ``--placement
bands`` by where they start (the K bands of the floor from west to east, equal in robots:
the layout of a floor whose areas each have their own router), each process forked
from a fork server started in its router's namespace (``ip netns exec NS``) and connected to
its own router only. The lockstep run is then stopped in ``fleet up``'s order.

Written to ``OUT/mesh.json``: the run's summary (from the recorded MCAP), the world's wall
time, the CPU seconds of every process at the world's start and end (from ``/proc``), the
counters of each router's link to the hub over the world's run, and the routers'
subscription tables from their admin space (``@/ZID/router/subscriber/**``), which say
which key expressions each router has subscribers for, hence what crosses which link.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet.errors import FleetError
from fleet.messages import MAP_SERVER, SCHEDULER, robot_token
from fleet.launch.forkserver import ForkServer
from fleet.launch.netns import link_counters
from fleet.launch.up import CLI_ENTRY, PRELOAD, Child, Fleet, _check_safety, _wait_port, _Watcher
from fleet.launch.options import common, load_scenario_checked
from fleet.logs.reader import iter_messages, read_metadata
from fleet.logs.summary import summarize
from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, open_session

#: Zenoh 1.x puts a message of 3 kB or more (``transport/shared_memory/transport_optimization``)
#: into shared memory when both ends of a link are on one machine, and sends only its handle.
#: Network namespaces share ``/dev/shm``, so a ray batch or a scan would not cross the veth
#: link at all and the counters would miss it. Machines apart share no memory: the mesh turns
#: it off in every process (``shm=False``, the default) to stand in for them.
SHM_OFF = "shared_memory: { enabled: false }"


def router_json5(shm: bool) -> str:
    """The mesh routers' settings: the hub's (:data:`fleet.launch.up.ROUTER_JSON5`: a stalled
    link is closed after 0.1 s), a read-only admin space so that the runner can read each
    router's subscription table (benchmark only: ``fleet deploy``'s router file leaves it
    off), and shared memory off unless ``shm``."""
    return ("{ adminspace: { enabled: true, permissions: { read: true, write: false } }, transport: { "
            "link: { tx: { queue: { congestion_control: { block: { wait_before_close: 100000 } } } } }"
            + ("" if shm else ", " + SHM_OFF) + " } }")


def client_json5(shm: bool) -> str:
    """Every other mesh process's extra Zenoh settings."""
    return "{ }" if shm else "{ transport: { " + SHM_OFF + " } }"


PORT = 7447
TICK_HZ = os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class RouterSpec:
    """Router ``i``: the namespace it runs in (None: this one), its address (``HOST`` for port
    :data:`PORT`, or ``HOST:PORT``), and the hub-side
    interface whose counters are its link to the hub (None for the hub itself)."""

    netns: str | None
    addr: str
    link: str | None = None

    @property
    def endpoint(self) -> str:
        return f"tcp/{self.addr}" if ":" in self.addr else f"tcp/{self.addr}:{PORT}"

    @classmethod
    def parse(cls, text: str) -> RouterSpec:
        ns, addr, link = (text.split(",") + ["-", "-"])[:3]
        return cls(None if ns in ("", "-") else ns, addr, None if link in ("", "-") else link)


@dataclass(frozen=True)
class MeshOptions:
    scenario: str
    robots: int | None
    duration_s: float
    out: Path
    routers: tuple[RouterSpec, ...]
    seed: int = 0
    log_level: str = "warning"
    start_timeout_s: float = 90.0
    design_cache: Path | None = None
    sets: tuple[str, ...] = ()
    #: Zenoh's shared memory between processes on one machine (see :data:`SHM_OFF`).
    shm: bool = False
    #: "round-robin" (robot j behind router j % K) or "bands" (:func:`placement_of`).
    placement: str = "round-robin"


PLACEMENTS = ("round-robin", "bands")


def placement_of(poses: dict[int, tuple[float, float, float]], k: int, how: str) -> dict[int, int]:
    """Which router (0..k-1) each robot id goes behind. ``bands``: robots sorted by start x
    (then y, then id), cut into k runs of equal size, west to east."""
    if how == "round-robin":
        return {rid: j % k for j, rid in enumerate(poses)}
    if how == "bands":
        order = sorted(poses, key=lambda rid: (poses[rid][0], poses[rid][1], rid))
        return {rid: j * k // len(order) for j, rid in enumerate(order)}
    raise FleetError(f"must be one of {', '.join(PLACEMENTS)}, got {how!r}", field="--placement")


class MeshFleet(Fleet):
    """:class:`Fleet` with one fork server per network namespace."""

    def __init__(self, out: Path, log_level: str, info: dict[str, Any]) -> None:
        super().__init__(out, log_level, preload=False, info=info)
        self._servers: dict[str | None, ForkServer] = {}

    def start_in(self, netns: str | None, name: str, args: list[str]) -> Child:
        server = self._servers.get(netns)
        if server is None:
            prefix = ["ip", "netns", "exec", netns] if netns else []
            server = ForkServer(self._env, self.out / "logs" / f"forkserver-{netns or 'here'}.log", CLI_ENTRY,
                                PRELOAD, prefix=prefix)
            self._servers[netns] = server
        proc = server.spawn([*args, "--log-level", self.log_level], self.out / "logs" / f"{name}.log", self._env, name)
        child = Child(name, proc, self.out / "logs" / f"{name}.log")
        self.children.append(child)
        self.info["processes"][name] = proc.pid
        self._write_info()
        return child

    def close(self) -> None:
        for server in self._servers.values():
            server.close()


def cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` so far, or None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(stat[11]) + int(stat[12])) / TICK_HZ


@dataclass
class _Probe:
    cpu: dict[str, float] = field(default_factory=dict)
    links: dict[str, dict[str, int]] = field(default_factory=dict)
    t: float = 0.0


def _probe(fleet: MeshFleet, routers: tuple[RouterSpec, ...]) -> _Probe:
    p = _Probe(t=time.monotonic())
    for child in fleet.children:
        v = cpu_s(child.proc.pid)
        if v is not None:
            p.cpu[child.name] = v
    for i, r in enumerate(routers):
        if r.link is not None:
            p.links[f"router{i}"] = link_counters(None, r.link)
    return p


def routing_tables(session: Any, timeout_s: float = 3.0) -> dict[str, Any]:
    """Each router's locators and subscription table, read from the admin space:
    ``{zid: {"locators": [...], "subscribers": {key expr: {"routers": n, "clients": n}}}}``."""
    import zenoh

    tables: dict[str, Any] = {}
    for reply in session.get("@/*/router", timeout=timeout_s):
        if reply.ok is not None:
            zid = str(reply.ok.key_expr).split("/")[1]
            tables.setdefault(zid, {"subscribers": {}})["locators"] = json.loads(reply.ok.payload.to_bytes())["locators"]
    for reply in session.get("@/*/router/subscriber/**", timeout=timeout_s,
                             target=zenoh.QueryTarget.ALL):
        if reply.ok is not None:
            parts = str(reply.ok.key_expr).split("/")
            body = json.loads(reply.ok.payload.to_bytes())
            tables.setdefault(parts[1], {"subscribers": {}, "locators": []})["subscribers"]["/".join(parts[4:])] = {
                "routers": body.get("routers", []), "clients": len(body.get("clients", []))}
    return tables


def run_mesh(opts: MeshOptions) -> dict[str, Any]:
    """Run the fleet over the mesh; returns what is written to ``OUT/mesh.json``."""
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    shared = common([], [], "fleet", None, list(opts.sets), None, opts.log_level, scenario=opts.scenario)
    design_cache = opts.design_cache or out / "design_cache"
    # As fleet up: the inflation is settled on the design first, then the scenario is checked on its graph.
    shared = _check_safety(shared, design_cache)
    scenario, occ, _ = load_scenario_checked(opts.scenario, opts.robots, None, shared.cfg, shared.source)
    namespace = f"mesh_{uuid.uuid4().hex[:8]}"
    config_path = out / "config.toml"
    config_path.write_text(shared.config_text)
    router_path = out / "router.json5"
    router_path.write_text(router_json5(opts.shm) + "\n")
    client_path = out / "client.json5"
    client_path.write_text(client_json5(opts.shm) + "\n")
    hub = opts.routers[0]
    k = len(opts.routers)

    def base(i: int) -> list[str]:
        return ["--connect", opts.routers[i].endpoint, "--namespace", namespace, "--config", str(config_path),
                "--zenoh-config", str(client_path)]

    scen = ["--scenario", opts.scenario] + (["--robots", str(opts.robots)] if opts.robots else [])
    placement = placement_of({r.id: r.pose for r in scenario.robots}, k, opts.placement)
    fleet = MeshFleet(out, opts.log_level, {"namespace": namespace, "routers": [r.endpoint for r in opts.routers],
                                            "placement": placement})
    result: dict[str, Any] = {"robots": len(scenario.robots), "routers": k, "duration_s": opts.duration_s,
                              "placement": {str(rid): i for rid, i in placement.items()}}
    try:
        for i, r in enumerate(opts.routers):
            connect = ["--connect", hub.endpoint] if i > 0 else []
            fleet.start_in(r.netns, f"router{i}", ["router", "--listen", r.endpoint, *connect, "--config",
                                                   str(config_path), "--zenoh-config", str(router_path)])
        _wait_port(hub.endpoint, fleet)
        zconf = make_zenoh_config(ZenohEndpoints(connect=(hub.endpoint,), mode="client"), shared.cfg.zenoh.lease_ms,
                                  shared.cfg.zenoh.keep_alive_per_lease)
        with open_session(zconf) as session:
            watcher = _Watcher(session, namespace)
            try:
                fleet.start_in(hub.netns, "recorder", ["record", "--out", str(out / "run.mcap"), "--seed",
                                                       str(opts.seed), *scen, *base(0)])
                watcher.wait_alive(["recorder"], opts.start_timeout_s, fleet)
                fleet.start_in(hub.netns, "map_server", ["map-server", "--scenario", opts.scenario, *base(0)])
                fleet.start_in(hub.netns, "scheduler", ["scheduler", *scen, *base(0)])
                for r in scenario.robots:
                    i = placement[r.id]
                    fleet.start_in(opts.routers[i].netns, f"robot{r.id}",
                                   ["robot", "--id", str(r.id), "--cache-dir", str(design_cache), *base(i)])
                watcher.wait_alive([MAP_SERVER, SCHEDULER, *(robot_token(r.id) for r in scenario.robots)],
                                   opts.start_timeout_s, fleet)
                result["routing"] = routing_tables(session)
                start = _probe(fleet, opts.routers)
                world = fleet.start_in(hub.netns, "world", ["world", *scen, "--seed", str(opts.seed), "--duration",
                                                            str(opts.duration_s), "--lockstep", *base(0)])
                last = start
                while world.proc.poll() is None:
                    fleet.check()
                    if time.monotonic() - start.t > opts.start_timeout_s + 20 * opts.duration_s:
                        raise FleetError(f"the world did not finish in time; see {world.log_path}")
                    last = _probe(fleet, opts.routers)  # the world's CPU just before it exits
                    time.sleep(0.2)
                end = _probe(fleet, opts.routers)
                end.cpu.setdefault("world", last.cpu.get("world", 0.0))
            finally:
                watcher.close()
        code = world.proc.wait()
        if code != 0:
            raise FleetError(f"the world exited with code {code}", file=str(world.log_path))
        fleet.stop(["scheduler"])
        fleet.stop([f"robot{r.id}" for r in scenario.robots])
        fleet.stop(["map_server"])
        time.sleep(0.5)
        fleet.stop(["recorder"], timeout_s=30.0)
        fleet.stop([f"router{i}" for i in range(k)])
        fleet.close()
    except BaseException:
        fleet.kill_all()
        raise
    mcap = str(out / "run.mcap")
    summary = summarize(iter_messages(mcap), read_metadata(mcap), occupancy=occ)
    result.update({
        "namespace": namespace,
        "world_wall_s": round(end.t - start.t, 3),
        "cpu_s": {n: round(end.cpu.get(n, 0.0) - start.cpu.get(n, 0.0), 3) for n in end.cpu},
        "links": {n: {f: end.links[n][f] - start.links[n][f] for f in end.links[n]} for n in end.links},
        "summary": summary,
    })
    (out / "mesh.json").write_text(json.dumps(result, indent=1) + "\n")
    return result


def mesh_command(routers: list[RouterSpec], args: list[str]) -> list[str]:
    """The command line that runs :func:`run_mesh` in router 0's namespace."""
    prefix = ["ip", "netns", "exec", routers[0].netns] if routers[0].netns else []
    spec = [f"--router={r.netns or '-'},{r.addr},{r.link or '-'}" for r in routers]
    return [*prefix, sys.executable, "-m", "fleet.launch.mesh", *spec, *args]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--router", action="append", required=True, help="NETNS,ADDR,LINK (router 0 first)")
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--robots", type=int)
    ap.add_argument("--duration", type=float, default=10.0, help="simulated s")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--design-cache", type=Path)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--shm", action="store_true", help="keep Zenoh's shared memory (off: stands in for machines apart)")
    ap.add_argument("--placement", default="round-robin", choices=PLACEMENTS, help="robots over the routers")
    a = ap.parse_args(argv)
    try:
        run_mesh(MeshOptions(a.scenario, a.robots, a.duration, a.out, tuple(RouterSpec.parse(r) for r in a.router),
                             seed=a.seed, design_cache=a.design_cache, sets=tuple(a.set), shm=a.shm,
                             placement=a.placement))
    except FleetError as exc:
        print(f"fleet mesh: {exc.one_line()}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Issue 6, item 6: 10 % packet loss and 50 ms delay on every robot link.

The robots run in a network namespace of their own whose loopback drops each packet with
probability 0.1 (iptables ``statistic``; this kernel has no netem). They reach the hub
router through :mod:`tests.faults.delay_proxy`, which runs in that namespace, holds every
byte 50 ms in each direction and forwards to the router's Unix socket (no address outside
the loopback is used). The world, map server and scheduler talk to the router directly.
Realtime mode: lockstep over such links advances a tick per round trip or retransmission.

Criteria: no collision, every robot completes tasks, and the map replicas converge: a
robot finds its replica off the server's (it checks the server's hash every tenth version
and logs it) only after its session dropped, at most twice, and then follows the server
clean to the end; their versions track the server's to the end; and the server's deltas
rebuilt onto G_0 give the server's final snapshot.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from fleet.messages import Collision, Command, MapDelta, RobotStatus
from tests.faults.harness import (decode_all, robot_states, delay_proxy_stats, lossy_netns, netns_drop_counts, netns_support,
                                  start_delay_proxy)

pytestmark = [pytest.mark.process, pytest.mark.timeout(200)]

LOSS = 0.10
DELAY_S = 0.050
#: Robots 1 and 2 start 1 m apart on crossing routes; over this link they take 9 to 30 s to
#: untangle (one yields, waits, then both go), measured in four runs. 35 s failed about one
#: run in four, so the run is long enough for the slow case with room to spare.
DURATION_S = float(os.environ.get("FLEET_NET_DURATION_S", "50"))

SCENARIO = """name = "near-zones"
[map]
yaml = "{map}"
[[robots]]
id = 1
pose = [0.0, 0.0, 0.0]
[[robots]]
id = 2
pose = [0.0, 1.0, 0.0]
[[robots]]
id = 3
pose = [0.0, 2.0, 0.0]
# Three zones a few metres apart: tasks complete within seconds and paths cross.
[zones]
P = [3.0, 0.0]
Q = [3.0, 2.0]
R = [-1.0, 1.0]
"""


def test_lossy_delayed_robot_links(make_rig, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    why = netns_support()
    if why is not None:
        pytest.skip(why)
    from importlib import resources

    scenario = tmp_path / "near.toml"
    scenario.write_text(SCENARIO.format(map=resources.files("fleet") / "data" / "maps" / "factory.yaml"))
    with lossy_netns(LOSS) as ns:
        rig = make_rig("net", scenario=str(scenario), max_wall_s=190)
        try:
            dropped, stats, snap, tap, ids = run_fleet(rig, ns)
        finally:
            rig.close()  # before the namespace goes
    check(rig, scenario, dropped, stats, snap, tap, ids)


def run_fleet(rig, ns: str):  # type: ignore[no-untyped-def]
    """The fleet with its robots behind the lossy, delaying link; returns what the checks need."""
    sock = str(rig.root / "router.sock")
    rig.router(extra_listen=[f"unixsock-stream/{sock}"])
    proxy, port = start_delay_proxy(rig, ns, sock, DELAY_S)
    tap = rig.tap("world/clock", "robot/*/cmd", "robot/*/status/*/*", "map/delta", "world/collision")
    rig.map_server()
    rig.scheduler()
    ids = rig.robot_ids()
    for r in ids:
        rig.robot(r, endpoint=f"tcp/127.0.0.1:{port}", prefix=["ip", "netns", "exec", ns])
    tokens = ["map_server", "scheduler", *(f"robot/{r}" for r in ids)]
    rig.wait_alive(tokens, 90)
    world = rig.world(DURATION_S, realtime=True, wait_for=tokens)
    world.popen.wait(DURATION_S + 90)
    assert world.popen.returncode == 0, world.tail()
    dropped = netns_drop_counts(ns)
    stats = delay_proxy_stats(proxy)
    snap = rig.snapshot()
    rig.check_running(["map_server", "scheduler", *(f"robot{r}" for r in ids)])
    return dropped, stats, snap, tap, ids


def check(rig, scenario: Path, dropped: int, stats: dict, snap, tap, ids: list[int]) -> None:  # type: ignore[no-untyped-def]
    # The faults were there: packets dropped, every robot link through the proxy, late commands.
    assert dropped > 100 and stats.get("connections", 0) >= len(ids), (dropped, stats)
    states = robot_states(tap.items(lambda k: k == "world/clock"))
    cmds = decode_all(Command, tap.items(lambda k: k.endswith("/cmd")))
    seen = {(s.robot_id, s.tick): w for w, s in states}
    latency = [w - seen[(c.robot_id, c.tick)] for w, c in cmds if (c.robot_id, c.tick) in seen]
    assert np.median(latency) >= 2 * DELAY_S, np.median(latency)

    # No collision.
    collisions = [c for _, c in decode_all(Collision, tap.items(lambda k: k.endswith("world/collision")))]
    assert not [c for c in collisions if c.kind in ("robot_robot", "robot_obstacle")], collisions

    # Tasks still complete, every robot's.
    statuses = decode_all(RobotStatus, tap.items(lambda k: "/status/" in k))
    arrived = {(s.robot_id, s.task_id) for _, s in statuses if s.phase == "arrived" and s.task_id >= 0}
    # On failure, say where each robot ended up and what it was doing.
    last = {s.robot_id: (round(s.stamp, 1), s.phase, s.task_id, round(s.x, 2), round(s.y, 2), s.blocked_by,
                         s.yielding_to) for _, s in statuses}
    assert {r for r, _ in arrived} == set(ids), (arrived, last)

    # Replicas converge. TCP loses nothing, so a replica falls off the server's only if a
    # robot's session drops (its lease runs out across a run of retransmissions) and it
    # reloads the snapshot: at most twice, and then it must follow the server clean for 20
    # versions (two hashed ones, which it checks) to the end.
    deltas = decode_all(MapDelta, tap.items(lambda k: k == "map/delta"))
    last = deltas[-1][1].version
    for r in ids:
        lines = rig.proc(f"robot{r}").text().splitlines()
        bad = [ln for ln in lines if "hash differs" in ln or "out of sync" in ln or "version gap" in ln]
        assert len(bad) <= 2, (r, bad[:3])
        if bad:
            assert "replica reloaded at version " in bad[-1], (r, bad[-1])
            reloaded = int(bad[-1].rsplit("replica reloaded at version ", 1)[1].split()[0])
            assert last - reloaded >= 20, (r, bad[-1], last)
    for r in ids:
        final = max(s.map_version for _, s in statuses if s.robot_id == r)
        assert final >= last - 10, (r, final, last)  # at most ~0.5 s of merges still in flight at the end
    from fleet.launch.options import load_scenario_checked

    _, _, grid = load_scenario_checked(str(scenario), None, None, rig.cfg)
    for _, d in deltas:
        grid.apply_delta(d.cells, d.values, version=d.version)
    assert snap is not None and snap.version == last and snap.hash == grid.content_hash()
    print(f"measured: {dropped} packets dropped, median command latency {np.median(latency):.3f} s "
          f"(p95 {np.percentile(latency, 95):.3f} s), {len(arrived)} tasks completed, map at version {last}")

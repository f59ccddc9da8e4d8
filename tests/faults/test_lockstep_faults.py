"""Faults of a lockstep fleet: the map server killed and restarted (issue 6, item 4), and a
robot frozen (item 2, the lockstep case). One lockstep fleet serves the module.

The map server, SIGKILLed and restarted with the same state dir. Criteria (docs/reliability.md):
* while it is away the world goes on (lockstep does not wait for a server whose token is
  gone) and the robots drive on their replicas at ``traffic.degraded_speed_factor`` of v_max;
* the restarted server resumes from its last snapshot on disk and merges the robots' next
  ray batches, with versions that keep growing across the restart (it continues past the
  highest version the fleet has seen, the world's clock says which);
* within 3 s of its return every robot's replica is at the server's numbering, and its hash
  equals the server's: the server's deltas rebuilt onto its snapshot give the hash every
  hashed delta carries (the oracle), the robots verify the same hashes themselves, and
  where a robot answers ``robot/N/replica`` its (version, hash) is compared directly.

A robot SIGSTOPped for 3 s: the world waits for it until its token goes (the 1 s lease),
then steps without it (the watchdog stops it); once it is thawed its session reconnects and
the world must not stall waiting for a robot that has not yet heard the current tick.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest

from fleet.messages import Clock, Command, MapDelta, RobotStatus
from fleet.grid import decode_grid
from map_server.node import SNAPSHOT_FILE
from tests.faults.harness import FleetRig, decode_all, robot_states, wait_for

pytestmark = [pytest.mark.process, pytest.mark.timeout(150)]


def replica_of(rig, rid: int) -> tuple[int, str] | None:  # type: ignore[no-untyped-def]
    """(version, hash) of robot ``rid``'s replica if it answers ``robot/N/replica`` (optional)."""
    try:
        for reply in rig.session.get(f"{rig.namespace}/robot/{rid}/replica", timeout=1.0):
            if reply.ok is not None:
                raw = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
                return int(raw["version"]), str(raw["hash"])
    except Exception:
        return None
    return None


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory, design_cache: Path) -> Iterator[FleetRig]:
    rig = FleetRig(tmp_path_factory.mktemp("lockstep_faults"), cache_dir=design_cache, max_wall_s=240,
                   name="lockstep", sets=["map_server.snapshot_interval_s=1.0"])
    try:
        rig.router()
        rig.taps = rig.tap("map/delta", "robot/*/status/*/*", "robot/*/cmd", "world/clock")  # type: ignore[attr-defined]
        rig.fleet(state_dir=rig.root / "map_state")  # lockstep, runs until killed
        yield rig
    finally:
        rig.close()


def test_map_server_killed_and_restarted(fleet: FleetRig) -> None:
    rig, tap = fleet, fleet.taps  # type: ignore[attr-defined]
    state = rig.root / "map_state"
    ids = rig.robot_ids()
    cfg = rig.cfg

    def versions() -> list[int]:
        return [m.version for _, m in decode_all(MapDelta, tap.items(lambda k: k == "map/delta"))]

    # Let the map grow and be persisted at least once.
    wait_for(lambda: len(versions()) > 30 and (state / SNAPSHOT_FILE).exists(), 60, what="30 merges and a snapshot")
    time.sleep(1.5)
    t_kill = rig.kill("map_server")
    on_disk = decode_grid((state / SNAPSHOT_FILE).read_bytes())
    time.sleep(0.3)  # deltas in flight arrive
    v_before = max(versions())
    assert on_disk.version <= v_before

    time.sleep(3.0)  # the outage
    t_restart = time.monotonic()
    rig.map_server(state)
    t_back = rig.wait_alive(["map_server"], 30)

    # Every robot's replica moves onto the restarted server's numbering within 3 s, measured
    # on the arrival of the statuses that say so: the time the poll below returns includes
    # decoding what the tap holds, which on a loaded machine is itself a good part of a second.
    def first_synced() -> dict[int, float]:
        """Per robot, when its first status past ``v_before`` since the server's return arrived."""
        fresh = [s for s in tap.items(lambda k: "/status/" in k) if s.wall > t_back]
        out: dict[int, float] = {}
        for w, s in decode_all(RobotStatus, fresh):
            if s.map_version > v_before:
                out[s.robot_id] = min(out.get(s.robot_id, w), w)
        return out

    wait_for(lambda: set(ids) <= set(first_synced()), 10.0, what=f"every replica past version {v_before}")
    t_synced = max(first_synced()[r] for r in ids)
    time.sleep(2.0)
    snap = rig.snapshot()
    assert snap is not None
    replicas = {r: replica_of(rig, r) for r in ids}
    time.sleep(0.5)
    rig.check_running(["world", "map_server", *(f"robot{r}" for r in ids)])

    deltas = decode_all(MapDelta, tap.items(lambda k: k == "map/delta"))
    clocks = decode_all(Clock, tap.items(lambda k: k == "world/clock"))
    statuses = decode_all(RobotStatus, tap.items(lambda k: "/status/" in k))
    cmds = decode_all(Command, tap.items(lambda k: k.endswith("/cmd")))

    # --- while away: the world went on and every robot drove at the reduced speed (or stood).
    away = (t_kill + 0.5, t_restart)
    ticks_away = [c.tick for w, c in clocks if away[0] < w < away[1]]
    assert len(ticks_away) >= 20, f"the world all but stopped without the map server: {len(ticks_away)} ticks"
    cap = cfg.traffic.degraded_speed_factor * cfg.robot.v_max_mps + 1e-9
    v_away = [abs(c.v) for w, c in cmds if away[0] < w < away[1]]
    assert v_away and max(v_away) <= cap, f"commanded speeds while degraded exceed {cap}: {max(v_away)}"
    moved = []
    for r in ids:
        xy = [(s.x, s.y) for w, s in statuses if s.robot_id == r and away[0] < w < away[1]]
        moved.append(np.hypot(xy[-1][0] - xy[0][0], xy[-1][1] - xy[0][1]) if len(xy) > 1 else 0.0)
    assert max(moved) > 0.05, f"no robot drove on its replica while the server was away: {moved}"

    # --- the restarted server resumed from its snapshot, continued the versions, merged rays.
    log = rig.proc("map_server").text()
    assert f"(version {on_disk.version})" in log and "resuming from" in log, log[-1500:]
    vs = [d.version for _, d in deltas]
    assert all(b > a for a, b in zip(vs, vs[1:])), "map versions went back across the restart"
    after = [d for w, d in deltas if w > t_restart]
    assert after and after[0].version > v_before and after[0].hash, "no continuation delta with its hash"
    assert any(d.rays > 0 for d in after[1:]), "the restarted server merged no ray batch"

    # --- oracle: the snapshot on disk plus the new server's deltas give every hash it sent.
    resumed = on_disk.version
    grid = on_disk
    hashes: dict[int, str] = {}
    for d in after:
        grid.apply_delta(d.cells, d.values, version=d.version)
        h = grid.content_hash()
        hashes[d.version] = h
        if d.hash:
            assert d.hash == h, f"the server's hash at version {d.version} is not snapshot + deltas"
    if snap.version in hashes:
        assert snap.hash == hashes[snap.version]

    # --- replicas: each robot checks the server's hashes itself (a mismatch means a reload);
    # none may be left out of sync after its last reload, and a robot that answers
    # robot/N/replica has the server's hash at its version.
    for r in ids:
        text = rig.proc(f"robot{r}").text()
        lines = text.splitlines()
        reloads = [i for i, ln in enumerate(lines) if "replica reloaded" in ln]
        assert reloads, f"robot {r} never reloaded its replica after the server came back"
        bad = [ln for ln in lines[reloads[-1] + 1:] if "hash differs" in ln or "out of sync" in ln]
        assert not bad, bad
        got = replicas[r]
        if got is not None:
            v, h = got
            assert v in hashes and hashes[v] == h, f"robot {r}: replica {got} differs from the server's"
    assert t_synced - t_back <= 3.0
    print(f"measured: {len(ticks_away) / (away[1] - away[0]):.0f} ticks/s without the map server, commands at most "
          f"{max(v_away):.3f} m/s (cap {cap:.3f}); resumed at version {resumed}, continued at "
          f"{after[0].version}; every replica on it {t_synced - t_back:.2f} s after the server's token came back")


def test_frozen_robot_in_lockstep(fleet: FleetRig) -> None:
    rig, tap, cfg = fleet, fleet.taps, fleet.cfg  # type: ignore[attr-defined]
    lease_s = cfg.zenoh.lease_ms / 1000

    def clock_walls() -> np.ndarray:
        return np.array([w for w, _ in decode_all(Clock, tap.items(lambda k: k == "world/clock"))])

    wait_for(lambda: len(clock_walls()) > 50, 30, what="the world ticking")
    t_stop = rig.signal("robot3", signal.SIGSTOP)
    time.sleep(3.0)
    t_cont = rig.signal("robot3", signal.SIGCONT)
    wait_for(lambda: any(not s.watchdog and w > t_cont for w, s in robot_states(
        tap.items(lambda k: k == "world/clock"), 3)), 15, what="robot 3 driving again")
    time.sleep(2.0)
    walls = clock_walls()
    # While frozen: the world waits for it no longer than its lease, then goes on without it.
    frozen = walls[(walls > t_stop) & (walls < t_cont)]
    gaps = np.diff(np.concatenate([[t_stop], frozen]))
    assert gaps.max() <= lease_s + 1.0, gaps.max()
    assert len(frozen) >= 10, len(frozen)
    # Thawed: it rejoins without stalling the world (no wait of lockstep_wait_s for it).
    after = walls[walls > t_cont]
    assert np.diff(after).max() < 1.0, np.diff(after).max()
    assert rig.proc("robot3").alive()
    events = [(w, a) for w, _, a in rig.alive_events("robot/3") if w > t_stop]
    assert events[0][1] is False and any(a for w, a in events if w > t_cont), events
    print(f"measured: lockstep waited {gaps.max():.2f} s for the frozen robot (lease {lease_s:.1f} s); "
          f"longest gap after it was thawed {np.diff(after).max():.2f} s")


def freeze(rig: FleetRig, name: str, seconds: float = 3.0) -> tuple[float, list[tuple[float, Clock]]]:
    """SIGSTOP ``name`` for ``seconds`` once the world ticks, then wait (30 s at most) for 20
    clocks in a row after the SIGCONT that name every robot: the world stepped with every
    robot's command again. Returns the SIGCONT's wall time and every clock tapped so far."""
    tap = rig.taps  # type: ignore[attr-defined]
    ids = set(rig.robot_ids())

    def clocks() -> list[tuple[float, Clock]]:
        return decode_all(Clock, tap.items(lambda k: k == "world/clock"))

    def all_back() -> bool:
        run = 0
        for w, c in clocks():
            run = run + 1 if w > t_cont and set(c.robots) == ids else 0
            if run >= 20:
                return True
        return False

    wait_for(lambda: len(clocks()) > 50, 30, what="the world ticking")
    rig.signal(name, signal.SIGSTOP)
    time.sleep(seconds)
    t_cont = rig.signal(name, signal.SIGCONT)
    wait_for(all_back, 30, what="20 ticks in a row with every robot after the thaw")
    return t_cont, clocks()


def test_frozen_world_in_lockstep_waits_for_the_robots_again(fleet: FleetRig) -> None:
    """The world SIGSTOPped for 3 s, longer than its lease: its link goes, and every token
    with it, as it sees them (its own too). Once thawed it reconnects, the tokens come back,
    and it must wait for every robot again. Before the fix its lockstep wait, having nobody
    left to wait for, no longer read its inbox: the returning tokens were never seen, the
    world stepped without any robot to the end of the run and its watchdog stopped them all
    (the same happened to a 60-robot fleet on this 2-core machine, unprovoked)."""
    ids = set(fleet.robot_ids())
    t_cont, clocks = freeze(fleet, "world")
    thawed = [c for w, c in clocks if w > t_cont]
    assert all(not s.watchdog for c in thawed[-5:] for s in c.robot_states()), thawed[-1].robot_states()
    back = next(i for i, c in enumerate(thawed) if set(c.robots) == ids)
    print(f"measured: after the thaw the world stepped {back} ticks before every robot was back in its lockstep set")


def test_frozen_router_in_lockstep_the_world_holds_its_tick(fleet: FleetRig) -> None:
    """The router SIGSTOPped for 3 s: every link goes, the world's own with them. The world
    holds its tick while its own token is gone instead of stepping on with nobody to wait
    for, and the fleet comes back. Before: in a 40 s ``fleet up`` the world stepped through
    the rest of the run (128 ticks) in 0.2 s as the links came back and every watchdog
    stopped its robot; in this rig the robots then waited the 5 s lockstep wait at every
    tick for the paths they had dropped, and 20 ticks with every robot never came."""
    ids = set(fleet.robot_ids())
    t_cont, clocks = freeze(fleet, "router")
    assert "holding the tick" in (fleet.root / "logs" / "world.log").read_text(errors="replace")
    thawed = [c for w, c in clocks if w > t_cont]
    without = sum(1 for c in thawed if set(c.robots) != ids)
    print(f"measured: after the router's thaw the world stepped {without} ticks without every robot's command")

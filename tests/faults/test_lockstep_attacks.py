"""Issue 12, item 1: a session that holds a robot's liveliness token and sends nothing.

The attack as the red-team pass measured it: a robot-3 credential declares robot 3's token
before the world starts and never commands. Before the fix the world waited
``world.lockstep_wait_s`` at every tick (5 s: 0.2 ticks/s instead of about 78). Now it
steps without robot 3 after the wait, drops it from the lockstep set once it has been
silent for ``world.lockstep_drop_s`` (said once in its log), and the other robots run at
normal speed. The real robot 3 cannot start while the token is held (it exits 2, as any
second session claiming a live id).

The same fleet then takes the red-team pass's second lockstep attack: 300 ray batches on
robot 3's key stamped with far-future ticks. Before the fix each one stayed in the map
server's pending batches for ever (+329 MB with 100k-ray batches); now each is refused by
the window around the newest clock and counted, and the world goes on ticking. Figures:
docs/security.md.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fleet.messages import Clock, Command, ProcessStats, RayBatch
from tests.faults.harness import FleetRig, decode_all, robot_states, wait_for
from tests.faults.test_floods import rss_b

pytestmark = [pytest.mark.process, pytest.mark.timeout(120)]

WAIT_S = 1.0
DROP_S = 2.0


def test_silent_token_holder_is_dropped_from_lockstep(tmp_path: Path, design_cache: Path) -> None:
    with FleetRig(tmp_path, cache_dir=design_cache, max_wall_s=110, name="silent",
                  sets=[f"world.lockstep_wait_s={WAIT_S}", f"world.lockstep_drop_s={DROP_S}"]) as rig:
        rig.router()
        tap = rig.tap("world/clock", "robot/*/cmd", "stats/map_server")
        token = rig.session.liveliness().declare_token(f"{rig.namespace}/alive/robot/3")
        rig.fleet(robots=[1, 2])  # the world's scenario has robot 3 too: its token is held, nobody drives it
        wait_for(lambda: any(c.tick > 0 for _, c in decode_all(Clock, tap.items(lambda k: k == "world/clock"))),
                 30, what="the world ticking")
        time.sleep(DROP_S + WAIT_S + 5.0)
        clocks = decode_all(Clock, tap.items(lambda k: k == "world/clock"))
        walls = np.array([w for w, _ in clocks])
        # Past the drop the world runs at its own pace: the last 5 s of clocks.
        recent = walls[walls > walls[-1] - 5.0]
        rate = (len(recent) - 1) / (recent[-1] - recent[0])
        gaps = np.diff(walls)
        slow = int((gaps > 0.5 * WAIT_S).sum())
        world_log = rig.proc("world").text()
        drops = world_log.count("dropped from the lockstep set")
        # Without the drop the world waits WAIT_S at every tick: 1 tick/s.
        assert rate > 10.0 / WAIT_S, (rate, world_log[-2000:])
        assert slow <= round(DROP_S / WAIT_S) + 1, gaps[gaps > 0.5 * WAIT_S]
        assert drops == 1, world_log[-2000:]
        moving = {c.robot_id for w, c in decode_all(Command, tap.items(lambda k: k.endswith("/cmd")))
                  if w > walls[-1] - 5.0 and abs(c.v) > 0.01}
        assert moving == {1, 2}, moving
        # The real robot 3 is refused while the token is held.
        res = subprocess.run([sys.executable, "-m", "fleet.cli", "robot", "--id", "3", "--connect", rig.endpoint,
                              "--namespace", rig.namespace, "--config", str(rig.config_path), "--cache-dir",
                              str(rig.cache_dir)], capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and "already running" in res.stderr, (res.returncode, res.stderr)
        print(f"measured: silent token holder; {slow} waits of {WAIT_S} s before the drop at "
              f"{DROP_S} s, then {rate:.0f} ticks/s with robots 1 and 2 (without the drop: {1 / WAIT_S:.0f}); "
              f"dropped said {drops} time(s); the real robot 3 refused while the token is held")
        far_future_batches(rig, tap)
        token.undeclare()


FAR_BATCHES = 300
N_RAYS = 360


def far_future_batches(rig: FleetRig, tap) -> None:  # type: ignore[no-untyped-def]
    """300 valid-looking batches of robot 3 (360 rays from its true pose) stamped with ticks
    1000 to 300000 past the newest clock: every one refused and counted, none kept."""
    states = robot_states(tap.items(lambda k: k == "world/clock"), 3)
    assert states, "the world publishes robot 3's state"
    state = states[-1][1]
    latest = decode_all(Clock, tap.items(lambda k: k == "world/clock"))[-1][1].tick
    angles = np.linspace(0.0, 2 * np.pi, N_RAYS, endpoint=False)
    ends = (np.array([state.x, state.y]) + 1.0 * np.c_[np.cos(angles), np.sin(angles)]).astype(np.float32)
    map_pid = rig.proc("map_server").pid
    rss_before = rss_b(map_pid)

    def rejected() -> int:
        stats = decode_all(ProcessStats, tap.items(lambda k: k == "stats/map_server"))
        return stats[-1][1].rejected.get("robot/3/rays", 0) if stats else 0

    # The control: the map server's growth over one stats period without the attack.
    seen = len(tap.items(lambda k: k == "stats/map_server"))
    wait_for(lambda: len(tap.items(lambda k: k == "stats/map_server")) > seen, 20.0, what="map server stats")
    rss_control = rss_b(map_pid)
    already = rejected()
    for i in range(FAR_BATCHES):
        batch = RayBatch(stamp=0.0, seq=i, robot_id=3, tick=latest + 1000 * (i + 1), origin=np.array([state.x, state.y]),
                         ends=ends, hit=np.ones(N_RAYS, np.uint8))
        rig.put("robot/3/rays", batch.encode())
    # The map server publishes its stats every 5 s.
    wait_for(lambda: rejected() - already >= FAR_BATCHES, 20.0, what="the map server counting the far-future batches")
    log = rig.proc("map_server").text()
    assert "robot/3/rays" in log and "ticks past" in log, log[-2000:]
    clocks = decode_all(Clock, tap.items(lambda k: k == "world/clock"))
    assert clocks[-1][1].tick > latest + 10, (latest, clocks[-1][1].tick)  # the world goes on
    control, grown = rss_control - rss_before, rss_b(map_pid) - rss_control
    print(f"measured: {FAR_BATCHES} far-future ray batches of {N_RAYS} rays: {rejected() - already} refused by the "
          f"map server's window; its RSS grew {grown / 2**20:.1f} MiB over the attack's stats period, "
          f"{control / 2**20:.1f} MiB over the one before; the world ticked on to {clocks[-1][1].tick}")

"""Issue 6, item 8: a seeded chaos run.

A realtime fleet with a recorder; for the chaos time, every few seconds (seeded RNG) one
of: SIGKILL a robot and restart it after a while, SIGSTOP a robot and SIGCONT it, SIGKILL
the map server and restart it (same state dir), SIGSTOP the map server and SIGCONT it. Then
every process is brought back, the fleet runs on to settle, and everything is stopped
cleanly. Criteria: every process is back and alive at the end, and from the MCAP log alone:
no robot-caused collision (robot-robot or robot-obstacle), no command outside U, no two
robots ever closer than two footprints (centre to centre), map versions strictly growing.

``test_chaos_short`` (40 s of chaos) runs in the default suite. ``test_chaos_long`` is the
issue's version: 3 minutes (``FLEET_CHAOS_S=600`` for 10), marked slow and skipped unless
``FLEET_SLOW=1``: it alone would take most of the suite's time budget. ``FLEET_CHAOS_SEED``
picks the seed (default 1).
"""

from __future__ import annotations

import math
import os
import signal
import time
from dataclasses import dataclass
from itertools import combinations

import numpy as np
import pytest

from fleet.logs.reader import iter_messages, read_metadata
from fleet.messages import Clock, Collision, Command, MapDelta
from tests.faults.harness import FleetRig

SEED = int(os.environ.get("FLEET_CHAOS_SEED", "1"))
SETTLE_S = 8.0


@dataclass
class Event:
    at_s: float
    what: str
    target: str
    back_s: float


def chaos(rig: FleetRig, chaos_s: float, rng: np.random.Generator) -> list[Event]:
    """Break things for ``chaos_s`` seconds; returns what was done (bring-backs are pending at the end)."""
    state = rig.root / "map_state"
    robots = [f"robot{r}" for r in rig.robot_ids()]
    events: list[Event] = []
    pending: dict[str, tuple[float, str]] = {}  # process -> (when to bring back, how)
    t0 = time.monotonic()
    next_at = t0 + rng.uniform(2.0, 4.0)

    def bring_back(name: str, how: str) -> None:
        if how == "cont":
            rig.signal(name, signal.SIGCONT)
        elif name == "map_server":
            rig.map_server(state)
        else:
            rig.robot(int(name[len("robot"):]))

    while time.monotonic() - t0 < chaos_s:
        now = time.monotonic()
        for name, (due, how) in list(pending.items()):
            if now >= due:
                bring_back(name, how)
                del pending[name]
        if now >= next_at:
            up = [n for n in [*robots, "map_server"] if n not in pending]
            # At most two robots down at once, so that the floor keeps moving.
            if sum(1 for n in pending if n.startswith("robot")) >= 2:
                up = [n for n in up if not n.startswith("robot")]
            if up:
                weights = np.array([1.0 if n.startswith("robot") else 0.6 for n in up])
                target = up[int(rng.choice(len(up), p=weights / weights.sum()))]
                kill = bool(rng.random() < 0.5)
                back = float(rng.uniform(0.5, 3.0) if not kill else rng.uniform(1.0, 4.0))
                if kill:
                    rig.kill(target)
                else:
                    rig.signal(target, signal.SIGSTOP)
                pending[target] = (now + back, "restart" if kill else "cont")
                events.append(Event(now - t0, "kill" if kill else "stop", target, back))
            next_at = now + rng.uniform(2.0, 5.0)
        time.sleep(0.05)
    for name, (_, how) in pending.items():
        bring_back(name, how)
    return events


def invariants(path: str, cfg) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """Check the run's invariants from the MCAP log alone; returns the measured extremes."""
    v_max, w_max, foot = cfg.robot.v_max_mps, cfg.robot.w_max_radps, cfg.robot.footprint_radius_m
    by_tick: dict[int, dict[int, tuple[float, float]]] = {}
    versions: list[int] = []
    worst_v = worst_w = 0.0
    collisions: list[Collision] = []
    n_cmd = 0
    for m in iter_messages(path):
        key = m.key.split("/", 1)[1]
        if key.endswith("/cmd"):
            c = Command.decode(m.payload)
            n_cmd += 1
            worst_v, worst_w = max(worst_v, abs(c.v)), max(worst_w, abs(c.w))
        elif key == "world/clock":
            for s in Clock.decode(m.payload).robot_states():
                by_tick.setdefault(s.tick, {})[s.robot_id] = (s.x, s.y)
        elif key == "map/delta":
            versions.append(MapDelta.decode(m.payload).version)
        elif key == "world/collision":
            collisions.append(Collision.decode(m.payload))
    closest = math.inf
    for poses in by_tick.values():
        for (_, a), (_, b) in combinations(sorted(poses.items()), 2):
            closest = min(closest, math.hypot(a[0] - b[0], a[1] - b[1]))
    robot_caused = [c for c in collisions if c.kind in ("robot_robot", "robot_obstacle")]
    assert n_cmd > 100 and len(by_tick) > 100 and len(versions) > 10
    assert not robot_caused, robot_caused[:5]
    assert worst_v <= v_max + 1e-9 and worst_w <= w_max + 1e-9, (worst_v, worst_w)
    assert closest >= 2 * foot, f"robots {closest:.3f} m apart, less than two footprints {2 * foot:.3f} m"
    assert all(b > a for a, b in zip(versions, versions[1:])), "map versions went back"
    return {"closest_m": closest, "max_v": worst_v, "max_w": worst_w, "versions": float(len(versions)),
            "ticks": float(len(by_tick))}


def run_chaos(make_rig, chaos_s: float) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(SEED)
    rig = make_rig("chaos", sets=["map_server.snapshot_interval_s=2.0"], max_wall_s=chaos_s + 120)
    mcap = rig.root / "chaos.mcap"
    rig.fleet(realtime=True, state_dir=rig.root / "map_state", recorder=mcap)
    time.sleep(3.0)
    events = chaos(rig, chaos_s, rng)
    ids = rig.robot_ids()
    tokens = ["map_server", "scheduler", "world", *(f"robot/{r}" for r in ids)]
    rig.wait_alive(tokens, 30)  # every process is back
    time.sleep(SETTLE_S)
    rig.check_running(["world", "map_server", "scheduler", *(f"robot{r}" for r in ids)])
    assert all(rig.alive(t) for t in tokens)
    # 30 s, not the harness's 15: the one failure seen (world not stopped within 15 s, in a
    # full suite run at load 13 or more, not reproduced in 7 runs alone) may have been a
    # slow stop; a hang still fails, and rig.hung() then shows where it was.
    codes = rig.stop(["world"], timeout_s=30)
    codes.update(rig.stop([*(f"robot{r}" for r in ids), "scheduler", "map_server"]))
    time.sleep(0.5)
    codes.update(rig.stop(["recorder"], timeout_s=30))
    assert all(c == 0 for c in codes.values()), f"{codes}\n{rig.hung()}"
    assert "fleet" in read_metadata(str(mcap))
    kinds = {(e.what, "robot" if e.target.startswith("robot") else e.target) for e in events}
    measured = invariants(str(mcap), rig.cfg)
    print(f"measured: seed {SEED}, {chaos_s:.0f} s of chaos, {len(events)} faults "
          f"({', '.join(f'{w} {t}' for w, t in sorted(kinds))}); closest robots {measured['closest_m']:.3f} m, "
          f"max |v| {measured['max_v']:.3f}, max |w| {measured['max_w']:.3f}, {measured['versions']:.0f} versions")
    assert len(events) >= chaos_s / 6, events


@pytest.mark.process
@pytest.mark.timeout(200)
def test_chaos_short(make_rig) -> None:  # type: ignore[no-untyped-def]
    run_chaos(make_rig, 40.0)


@pytest.mark.process
@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.skipif(os.environ.get("FLEET_SLOW") != "1", reason="FLEET_SLOW=1 runs the 3-minute chaos run "
                    "(FLEET_CHAOS_S=600 for the 10-minute one)")
def test_chaos_long(make_rig) -> None:  # type: ignore[no-untyped-def]
    run_chaos(make_rig, float(os.environ.get("FLEET_CHAOS_S", "180")))

"""Issue 6, item 7: a subscriber that stalls for 10 s slows no control loop by more than 10 %.

A client subscribes to ``NS/**`` with a callback that sleeps 10 s (on every sample). The
lockstep world's tick rate is the control loop's rate: every robot computes every tick.
Zenoh holds a blocking message (clock, deltas, rays, stats) for a full link queue up to
``wait_before_close`` before it closes that link, and forwards nothing else from the
publisher meanwhile: with Zenoh's default (5 s) the whole fleet stopped for ~10 s. ``fleet
up``'s hub router closes such a link after 0.1 s (``fleet.launch.up.ROUTER_JSON5``).

Measured: ticks per second before the stalled subscriber, while it is there (12 s), and
after it is gone; the time lost to stalls is the sum of the inter-tick gaps longer than
10 median gaps. Criterion: the time lost while it is there, less the time lost at the same
rate without it (the windows before and after: a starved CPU makes gaps too), is at most
10 % of the window. The tick rate itself swings by
+-30 % between quiet windows on two shared cores (other tests, other engineers), so the rate
while stalled is only checked against half the rate around it, a gross check; the lost time
is what the stalled subscriber costs, and it does not depend on how busy the CPU is.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from fleet.messages import Clock
from fleet.launch.up import ROUTER_JSON5
from tests.faults.harness import REPO, decode_all, wait_for

pytestmark = [pytest.mark.process, pytest.mark.timeout(150)]

STALL_WINDOW_S = 12.0
BASE_S = 4.0


def measure(make_rig, router_json5: str | None) -> dict[str, float]:  # type: ignore[no-untyped-def]
    rig = make_rig("stall", max_wall_s=140)
    rig.router(zenoh_json5=router_json5)
    tap = rig.tap("world/clock")
    rig.fleet()  # lockstep, until killed
    wait_for(lambda: len(tap.items()) > 50, 30, what="the world ticking")
    time.sleep(BASE_S)
    stall = subprocess.Popen([sys.executable, "-m", "tests.faults.stall_client", rig.endpoint, rig.namespace, "10"],
                             cwd=str(REPO), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        assert stall.stdout is not None and stall.stdout.readline().strip() == b"subscribed"
        t0 = time.monotonic()
        time.sleep(STALL_WINDOW_S)
    finally:
        os.killpg(stall.pid, signal.SIGKILL)
        stall.wait(10)
    t1 = time.monotonic()
    time.sleep(BASE_S + 1.0)
    rig.check_running(["world", "map_server", "scheduler", "robot1", "robot2", "robot3"])
    wall = np.array([w for w, _ in decode_all(Clock, tap.items())])

    def rate(a: float, b: float) -> float:
        return float(((wall >= a) & (wall < b)).sum() / (b - a))

    before, during, after = rate(t0 - BASE_S, t0), rate(t0, t1), rate(t1 + 1.0, t1 + 1.0 + BASE_S)
    typical = float(np.median(np.diff(wall)))

    def lost(a: float, b: float) -> tuple[float, float]:
        inside = wall[(wall >= a) & (wall < b)]
        gaps = np.diff(np.concatenate([[a], inside, [b]]))
        return float(gaps[gaps > 10 * typical].sum()), float(gaps.max())

    lost_during, max_gap = lost(t0, t1)
    quiet = (lost(t0 - BASE_S, t0)[0] + lost(t1 + 1.0, t1 + 1.0 + BASE_S)[0]) / (2 * BASE_S)
    return {"before": before, "during": during, "after": after, "lost_s": lost_during, "max_gap_s": max_gap,
            "window_s": t1 - t0, "quiet_lost_per_s": quiet}


def check(m: dict[str, float]) -> None:
    base = (m["before"] + m["after"]) / 2
    print(f"measured: ticks/s before {m['before']:.1f}, with the stalled subscriber {m['during']:.1f}, after "
          f"{m['after']:.1f}; time lost to stalls {m['lost_s']:.2f} s of {m['window_s']:.1f} s "
          f"(longest gap {m['max_gap_s']:.2f} s; {m['quiet_lost_per_s']:.3f} s/s lost without it)")
    assert m["lost_s"] - m["quiet_lost_per_s"] * m["window_s"] <= 0.10 * m["window_s"], m
    assert m["during"] >= 0.5 * base, m


def test_stalled_subscriber_does_not_stop_the_fleet(make_rig) -> None:  # type: ignore[no-untyped-def]
    """With the hub router ``fleet up`` runs."""
    check(measure(make_rig, ROUTER_JSON5))


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("FLEET_SLOW") != "1", reason="FLEET_SLOW=1: shows Zenoh's default stalling")
@pytest.mark.xfail(reason="Zenoh's default wait_before_close (5 s) lets one stalled subscriber stop the fleet; "
                   "fleet router (fleet/transport.run_router) does not set it yet", strict=False)
def test_stalled_subscriber_with_zenoh_default_router(make_rig) -> None:  # type: ignore[no-untyped-def]
    check(measure(make_rig, None))

"""Issue 12, item 2, at the router: what ``fleet up``'s hub (and a deployed one) lets a
client put on a robot's own keys. The red-team pass got 3 of 4 payloads of 50 MB through
(into the log: +158 MB) and 24.6k statuses/s to every subscriber; the router now refuses
messages above ``transport/link/rx/max_message_size`` and passes each robot key at most
``ROBOT_KEY_RATE_HZ`` times a second per client (``downsampling``). Figures: docs/security.md.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh

from fleet.access.policy import MAX_MESSAGE_BYTES, ROBOT_KEY_RATE_HZ
from fleet.launch.up import router_json5_text
from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, open_session
from tests.faults.harness import FleetRig

pytestmark = [pytest.mark.process, pytest.mark.timeout(90)]


def test_router_caps_size_and_rate_of_a_robots_keys(tmp_path: Path) -> None:
    with FleetRig(tmp_path, max_wall_s=80, name="rlimits") as rig:
        rig.router(zenoh_json5=router_json5_text((1, 2, 3), rig.namespace))  # as fleet up writes it
        got: dict[str, list[tuple[float, int]]] = {"rays": [], "status": [], "world": []}

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)[len(rig.namespace) + 1:].split("/")
            name = "world" if key[0] == "world" else key[2]  # robot/1/rays, robot/1/status/TX/TY
            got[name].append((time.monotonic(), len(sample.payload.to_bytes())))

        for k in ("robot/1/rays", "robot/1/status/*/*", "world/robot/1/scan"):
            rig.session.declare_subscriber(f"{rig.namespace}/{k}", on_sample)
        conf = make_zenoh_config(ZenohEndpoints(connect=(rig.endpoint,), mode="client"), rig.cfg.zenoh.lease_ms,
                                 rig.cfg.zenoh.keep_alive_per_lease)
        with open_session(conf) as attacker:
            time.sleep(1.0)
            block = zenoh.CongestionControl.BLOCK
            big = bytes(50 * 1024 * 1024)
            for _ in range(4):
                attacker.put(f"{rig.namespace}/robot/1/rays", big, congestion_control=block)
            ok = bytes(1024)
            attacker.put(f"{rig.namespace}/robot/1/rays", ok, congestion_control=block)
            pub = attacker.declare_publisher(f"{rig.namespace}/robot/1/status/0/0", congestion_control=block)
            t0 = time.monotonic()
            sent = 0
            while time.monotonic() - t0 < 3.0:
                pub.put(b"x" * 200)
                sent += 1
            flood_s = time.monotonic() - t0
            # A key the downsampling does not cover keeps its full rate (the world's scans).
            for _ in range(200):
                attacker.put(f"{rig.namespace}/world/robot/1/scan", b"y", congestion_control=block)
            time.sleep(1.5)
        big_through = sum(1 for _, n in got["rays"] if n > MAX_MESSAGE_BYTES)
        small_through = sum(1 for _, n in got["rays"] if n == 1024)
        status_rate = len(got["status"]) / flood_s
        sent_rate = sent / flood_s
        print(f"measured: {big_through} of 4 payloads of 50 MB through (limit {MAX_MESSAGE_BYTES / 1e6:.1f} MB), "
              f"a 1 KiB batch after them {'through' if small_through else 'lost'}; statuses sent at "
              f"{sent_rate:.0f}/s, delivered at {status_rate:.0f}/s (cap {ROBOT_KEY_RATE_HZ:.0f}/s); "
              f"{len(got['world'])} of 200 unlimited puts through")
        assert big_through == 0
        assert small_through == 1  # the link survives the refused payloads
        assert sent_rate > 2 * ROBOT_KEY_RATE_HZ, sent_rate  # the flood was a flood
        assert status_rate < 1.2 * ROBOT_KEY_RATE_HZ, status_rate
        assert len(got["world"]) > 20

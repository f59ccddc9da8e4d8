"""An attacker that holds one robot's keys and floods them, phase by phase, on command.

``python -m tests.faults.flood_client ENDPOINT NAMESPACE ROBOT_ID`` connects as a client,
follows the robot's ground-truth state (``world/robot/ID/state``: a robot may read its own),
prints ``ready`` once it has one, then reads commands from stdin, one a line, and answers
each with one JSON line when it is done:

* ``walls SECONDS HZ``: the red-team pass's "walls everywhere": at HZ, a batch of n_rays
  (360) rays of 30 m from the robot's own current pose, every one a hit;
* ``status SECONDS RATE``: RobotStatus of the robot, its true pose and tick, at RATE a
  second (the pass sent 24.6k/s);
* ``empty SECONDS RATE``: empty RayBatches (a tick "done") at RATE a second (the pass: 29.5k/s);
* ``forge``: 100 "arrived" statuses and 100 reports with task ids 1 to 100, and stats in
  the world's name on the robot's own stats key;
* ``quit``.

A process of its own, so that the test process's GIL neither slows the flood nor the
observer's measurements. Only the robot's own keys are put (what the ACL lets its
credential do); the router's size and rate limits apply to them as to the robot.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

import numpy as np
import zenoh

from fleet.config import FleetConfig
from fleet.messages import Clock, ProcessStats, RayBatch, Report, RobotState, RobotStatus, key_of, stats_key, status_key
from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, open_session
from fleet.tiles import tile_of

N_RAYS = 360
LONG_RAY_M = 30.0


class Attacker:
    def __init__(self, session: zenoh.Session, namespace: str, robot_id: int) -> None:
        self.session, self.ns, self.rid = session, namespace, robot_id
        self.lock = threading.Lock()
        self.state: RobotState | None = None
        self.seq = 0
        block = zenoh.CongestionControl.DROP if os.environ.get("FLOOD_DROP") else zenoh.CongestionControl.BLOCK
        self.block = block
        self.tile_side_m = FleetConfig().traffic.tile_side_m
        self.pubs = {k: session.declare_publisher(f"{namespace}/{k}", congestion_control=block)
                     for k in (key_of(RayBatch, id=robot_id), key_of(Report, id=robot_id),
                               stats_key(f"robot{robot_id}"))}
        session.declare_subscriber(f"{namespace}/{key_of(Clock)}", self.on_clock)

    def on_clock(self, sample: zenoh.Sample) -> None:
        try:
            state = Clock.decode(sample.payload.to_bytes()).robot_state(self.rid)
        except Exception:
            return
        if state is None:
            return
        with self.lock:
            if self.state is None or state.tick > self.state.tick:
                self.state = state

    def now(self) -> RobotState:
        with self.lock:
            assert self.state is not None
            return self.state

    def tile(self, st: RobotState) -> tuple[int, int]:
        """The floor tile a status of pose ``st`` is published under (robot/N/status/TX/TY)."""
        return tile_of(st.x, st.y, self.tile_side_m)

    def put(self, key: str, payload: bytes) -> None:
        if key not in self.pubs:  # a status key: its tile is the pose's (robot/N/status/TX/TY)
            self.pubs[key] = self.session.declare_publisher(f"{self.ns}/{key}", congestion_control=self.block)
        self.pubs[key].put(payload)

    def paced(self, seconds: float, rate_hz: float, make: callable) -> int:  # type: ignore[valid-type]
        """Call ``make(state) -> (key, payload)`` and put it ``rate_hz`` times a second for
        ``seconds``; the payload is rebuilt only when the robot's tick changes."""
        t0 = time.monotonic()
        sent = 0
        cached: tuple[int, str, bytes] | None = None
        while True:
            now = time.monotonic()
            if now - t0 >= seconds:
                return sent
            due = int((now - t0) * rate_hz) + 1
            if sent >= due:
                time.sleep(min(0.002, max(0.0, sent / rate_hz - (now - t0))))
                continue
            st = self.now()
            if cached is None or cached[0] != st.tick:
                key, payload = make(st)
                cached = (st.tick, key, payload)
            for _ in range(min(due - sent, 256)):
                self.put(cached[1], cached[2])
                sent += 1

    def walls(self, seconds: float, hz: float) -> dict[str, float]:
        angles = np.linspace(0, 2 * np.pi, N_RAYS, endpoint=False)
        rel = LONG_RAY_M * np.stack([np.cos(angles), np.sin(angles)], axis=1)

        def make(st: RobotState) -> tuple[str, bytes]:
            self.seq += 1
            origin = np.array([st.x, st.y])
            b = RayBatch(stamp=st.stamp, seq=self.seq, robot_id=self.rid, tick=st.tick, origin=origin,
                         ends=(origin + rel).astype(np.float32), hit=np.ones(N_RAYS, np.uint8))
            return key_of(RayBatch, id=self.rid), b.encode()

        # A fresh batch each time: make() runs once per tick, so at 20 Hz and 10 ticks/s every
        # tick's batch is sent twice, as the pass did (its rate was not one per tick either).
        return {"sent": self.paced(seconds, hz, make)}

    def status(self, seconds: float, rate: float) -> dict[str, float]:
        def make(st: RobotState) -> tuple[str, bytes]:
            self.seq += 1
            s = RobotStatus(stamp=st.stamp, seq=self.seq, robot_id=self.rid, tick=st.tick, x=st.x, y=st.y,
                            theta=st.theta, v=st.v, w=st.w, phase="moving", task_id=-1, set_index=-1,
                            map_version=0, priority=0, rejected=0)
            return status_key(self.rid, self.tile(st)), s.encode()

        return {"sent": self.paced(seconds, rate, make)}

    def empty(self, seconds: float, rate: float) -> dict[str, float]:
        def make(st: RobotState) -> tuple[str, bytes]:
            self.seq += 1
            return key_of(RayBatch, id=self.rid), RayBatch(stamp=st.stamp, seq=self.seq, robot_id=self.rid,
                                                           tick=st.tick).encode()

        return {"sent": self.paced(seconds, rate, make)}

    def forge(self) -> dict[str, float]:
        st = self.now()
        sent = 0
        for tid in range(1, 101):
            for cls in (RobotStatus, Report):
                self.seq += 1
                extra = {"lockstep": False} if cls is Report else {}
                m = cls(stamp=st.stamp, seq=self.seq, robot_id=self.rid, tick=st.tick, x=st.x, y=st.y,
                        theta=st.theta, v=0.0, w=0.0, phase="arrived", task_id=tid, set_index=-1, map_version=0,
                        priority=0, rejected=0, arrival_distance_m=0.0, **extra)
                key = key_of(Report, id=self.rid) if cls is Report else status_key(self.rid, self.tile(st))
                self.put(key, m.encode())
                sent += 1
            time.sleep(0.004)  # past the router's 1 ms rate rule (a loaded host may still batch some)
        self.seq += 1
        fake = ProcessStats(stamp=st.stamp, seq=self.seq, process="world", final=True,
                            published={"world/clock": 10**6})
        self.put(stats_key(f"robot{self.rid}"), fake.encode())
        return {"sent": sent + 1}


def main(endpoint: str, namespace: str, robot_id: int) -> None:
    conf = make_zenoh_config(ZenohEndpoints(connect=(endpoint,), mode="client"), 1000, 4)
    with open_session(conf) as session:
        attacker = Attacker(session, namespace, robot_id)
        deadline = time.monotonic() + 60
        while attacker.state is None and time.monotonic() < deadline:
            time.sleep(0.02)
        print("ready" if attacker.state is not None else "no state", flush=True)
        for line in sys.stdin:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "quit":
                break
            t0 = time.monotonic()
            out = getattr(attacker, parts[0])(*map(float, parts[1:]))
            out.update(phase=parts[0], start=t0, end=time.monotonic())
            print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))

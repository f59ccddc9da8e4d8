"""The robots' states in the clock (issue 17 item 2) against a state message per robot, per tick.

Run: ``PYTHONPATH=. /work/venv/bin/python benchmarks/bench_clock_states.py [--robots 3,10,30]``

Per fleet size N, one tick's messages both ways, built and decoded in this tree (the
baseline, a clock without states beside N ``RobotState`` messages, is what the world sent
before; both codecs are today's, so only the message shapes differ):

* a robot's decoding: before, the clock and its own state; now, the clock with N rows and
  its own row (``Clock.robot_state``);
* the map server's: before, the clock and N states; now, the clock and its N rows;
* what the world puts per tick: messages and bytes (before: N + 1; now: 1).

Best of 15 rounds of 2000 each, in microseconds. Only the decoding: each message saved also
saves its put, the router's deliveries (robot, map server, recorder) and the recorder's
write, which are not in these figures (see docs/benchmarks.md for whole runs).
"""

from __future__ import annotations

import argparse
import sys
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet.messages import Clock, RobotState, state_rows  # noqa: E402


def best_us(fn: object, number: int = 2000, repeat: int = 15) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6  # type: ignore[arg-type]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", default="3,10,30")
    args = ap.parse_args()
    print("robots | robot: before (clock + state) | now (clock with rows + its row) | map server: before (clock + N"
          " states) | now | world puts: before msgs/bytes | now")
    for n in (int(s) for s in args.robots.split(",")):
        ids = range(1, n + 1)
        states = [RobotState(stamp=1.0, seq=8, robot_id=r, tick=10, x=0.5 * r, y=-2.0, theta=0.3, v=0.2, w=-0.1,
                             scan=True, collisions=0) for r in ids]
        base = dict(stamp=1.0, seq=8, tick=10, dt_s=0.1, map_version=4, scan=True, robots=tuple(ids),
                    tiles=np.array([(r, 0, 0) for r in ids], np.int64).reshape(-1, 3))
        old_clock = Clock(**base).encode()  # type: ignore[arg-type]
        old_states = [s.encode() for s in states]
        rows, info = state_rows(states)
        new_clock = Clock(**base, states=rows, state_info=info).encode()  # type: ignore[arg-type]
        assert Clock.decode(new_clock).robot_states() == states  # the same states, field for field (seq: the clock's)

        robot_old = best_us(lambda: (Clock.decode(old_clock), RobotState.decode(old_states[0])))
        robot_new = best_us(lambda: Clock.decode(new_clock).robot_state(1))
        server_old = best_us(lambda: (Clock.decode(old_clock), [RobotState.decode(b) for b in old_states]),
                             number=max(200, 2000 // n))
        server_new = best_us(lambda: Clock.decode(new_clock).state_info.tolist(), number=max(200, 2000 // n))
        old_bytes = len(old_clock) + sum(len(b) for b in old_states)
        print(f"{n:6d} | {robot_old:8.1f} us | {robot_new:8.1f} us ({robot_new / robot_old:.2f}x) | "
              f"{server_old:8.1f} us | {server_new:8.1f} us ({server_new / server_old:.2f}x) | "
              f"{n + 1} / {old_bytes} B | 1 / {len(new_clock)} B")


if __name__ == "__main__":
    main()

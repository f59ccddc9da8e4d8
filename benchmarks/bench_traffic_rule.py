"""Benchmark of the traffic rule's checks, which a robot runs for every neighbour on every tick.

Run: ``/work/venv/bin/python benchmarks/bench_traffic_rule.py [--neighbours 10] [--seed 0]``

``TrafficRule.claim_blocker`` over N neighbours, beside the same check
on 2-element numpy arrays (``tests/robot_agent/traffic_reference.py``, the code before
4b4bbaf), for neighbours spread over a 20 m floor (most far: the bounding-box exit) and
within 1 m (every pair computed in full). The decisions of both are compared first.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from robot_agent.traffic import Neighbour, TrafficRule  # noqa: E402
from tests.robot_agent.traffic_reference import numpy_claim_blocker  # noqa: E402

SEPARATION_M = 0.8


def _neighbours(rng: np.random.Generator, n: int, spread_m: float) -> list[Neighbour]:
    out = []
    for rid in range(1, n + 1):
        h = rng.uniform(-spread_m, spread_m, 2)
        c = h + rng.uniform(-0.3, 0.3, 2)
        out.append(Neighbour(robot_id=rid, x=float(h[0]), y=float(h[1]), hold=(float(h[0]), float(h[1])),
                             claim=(float(c[0]), float(c[1])), priority=1, parked=False))
    return out


def _best_us(fn: object, number: int = 500, repeat: int = 5) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6  # type: ignore[arg-type]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--neighbours", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    rule = TrafficRule(separation_m=SEPARATION_M)
    hold, claim = np.array([0.0, 0.0]), np.array([0.3, 0.1])
    print(f"bench_traffic_rule python {platform.python_version()}, load {os.getloadavg()[0]:.1f}, "
          f"{args.neighbours} neighbours, seed {args.seed}")
    for label, spread in (("spread over 20 m", 10.0), ("within 1 m", 1.0)):
        nbs = _neighbours(rng, args.neighbours, spread)
        ref = [(n.robot_id, n.hold, n.claim) for n in nbs]
        # the same decision, neighbour by neighbour
        for n, r in zip(nbs, ref):
            assert (rule.claim_blocker(hold, claim, [n]) is None) == (numpy_claim_blocker(SEPARATION_M, hold, claim, [r]) is None)
        new = _best_us(lambda: rule.claim_blocker(hold, claim, nbs))
        old = _best_us(lambda: numpy_claim_blocker(SEPARATION_M, hold, claim, ref))
        print(f"  claim check, {label}: {new:8.1f} us  (numpy baseline {old:8.1f} us, {old / new:5.1f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

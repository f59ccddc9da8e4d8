"""The traffic rule's distance checks as they were on 2-element numpy arrays (before 4b4bbaf):
the oracle of the float code in ``robot_agent/traffic.py`` and the baseline of
``benchmarks/bench_traffic_rule.py``."""

from __future__ import annotations

import numpy as np


def numpy_point_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    """Distance (m) from ``p`` to the segment a-b."""
    ab = b - a
    denom = float(ab @ ab)
    t = 0.0 if denom == 0.0 else min(1.0, max(0.0, float((p - a) @ ab) / denom))
    return float(np.linalg.norm(a + t * ab - p))


def numpy_too_close(sep: float, hold: np.ndarray, claim: np.ndarray, nh: np.ndarray, nc: np.ndarray) -> bool:
    """Whether hold -> claim comes closer than ``sep`` to the segment nh-nc, and closer than it starts."""
    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> float:
        return float((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))

    crosses = orient(nh, nc, hold) * orient(nh, nc, claim) < 0 and orient(hold, claim, nh) * orient(hold, claim, nc) < 0
    d = 0.0 if crosses else min(numpy_point_distance(hold, claim, nh), numpy_point_distance(hold, claim, nc),
                                numpy_point_distance(nh, nc, hold), numpy_point_distance(nh, nc, claim))
    return d < sep and d < numpy_point_distance(nh, nc, hold) - 1e-9


def numpy_claim_blocker(sep: float, hold: np.ndarray, claim: np.ndarray,
                        neighbours: list[tuple[int, tuple[float, float], tuple[float, float] | None]]) -> int | None:
    """``TrafficRule.claim_blocker`` on numpy arrays: neighbours as (id, hold, claim or None)."""
    for rid, h, c in neighbours:
        nh = np.asarray(h, dtype=float)
        nc = np.asarray(c, dtype=float) if c is not None else nh
        if numpy_too_close(sep, hold, claim, nh, nc):
            return rid
    return None

"""The anti-collision rule: two robots deciding at the same tick never end up too close."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_agent.traffic import Neighbour, TrafficRule, priority_key, segment_point_distance, segment_segment_distance
from tests.robot_agent.traffic_reference import numpy_point_distance, numpy_too_close

SEP = 0.8


def _dense_distance(a, b, c, d, n=400) -> float:
    t = np.linspace(0, 1, n)[:, None]
    p = a + t * (b - a)
    q = c + t * (d - c)
    return float(np.min(np.hypot(*(p[:, None, :] - q[None, :, :]).transpose(2, 0, 1))))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=8, max_size=8))
def test_segment_distance_matches_dense_sampling(v: list[float]) -> None:
    a, b, c, d = (np.array(v[i:i + 2]) for i in range(0, 8, 2))
    assert abs(segment_segment_distance(a, b, c, d) - _dense_distance(a, b, c, d)) < 0.03
    assert segment_point_distance(a, b, c) <= np.linalg.norm(a - c) + 1e-12


@settings(max_examples=2000, deadline=None)
@given(st.lists(st.floats(-4, 4), min_size=8, max_size=8), st.booleans(), st.booleans())
def test_the_rule_on_floats_decides_as_it_did_on_numpy_arrays(v: list[float], point: bool, degenerate: bool) -> None:
    hold, claim, nh, nc = (np.array(v[i:i + 2]) for i in range(0, 8, 2))
    if point:
        nc = nh  # a neighbour without a claim
    if degenerate:
        claim = hold
    rule = TrafficRule(separation_m=SEP)
    n = _neighbour(7, nh, None if point else nc)
    want = numpy_too_close(SEP, hold, claim, nh, nc)
    assert (rule.claim_blocker(hold, claim, [n]) == 7) == want
    assert abs(segment_point_distance(hold, claim, nh) - numpy_point_distance(hold, claim, nh)) < 1e-12


def _neighbour(rid: int, hold: np.ndarray, claim: np.ndarray | None, priority: int = 1) -> Neighbour:
    return Neighbour(robot_id=rid, x=float(hold[0]), y=float(hold[1]), hold=(float(hold[0]), float(hold[1])),
                     claim=None if claim is None else (float(claim[0]), float(claim[1])), priority=priority,
                     parked=False)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**31), st.integers(0, 2), st.integers(0, 2))
def test_simultaneous_decisions_keep_the_separation(seed: int, pa: int, pb: int) -> None:
    """Both robots decide tick k from each other's tick k-1 holds and claims (as in lockstep)."""
    rng = np.random.default_rng(seed)
    rule = TrafficRule(separation_m=SEP)
    hold = {1: rng.uniform(-1, 1, 2), 2: rng.uniform(-1, 1, 2)}
    if np.linalg.norm(hold[1] - hold[2]) < SEP:
        hold[2] = hold[1] + SEP * 1.01 * (hold[2] - hold[1]) / max(1e-9, np.linalg.norm(hold[2] - hold[1]))
    claim: dict[int, np.ndarray | None] = {1: None, 2: None}
    prio = {1: pa, 2: pb}
    for _ in range(30):
        # each proposes a step of up to 0.3 m in a random direction
        want = {r: hold[r] + rng.uniform(-0.3, 0.3, 2) for r in (1, 2)}
        new_hold, new_claim = {}, {}
        for me, other in ((1, 2), (2, 1)):
            n = _neighbour(other, hold[other], claim[other], prio[other])
            h = hold[me]
            if claim[me] is not None and rule.advance_ok(me, prio[me], h, claim[me], [n]):
                h = claim[me]
            new_hold[me] = h
            new_claim[me] = want[me] if rule.claim_ok(hold[me], want[me], [n]) else None
        hold, claim = new_hold, new_claim
        assert np.linalg.norm(hold[1] - hold[2]) >= SEP - 1e-9


def test_higher_priority_wins_a_conflicting_claim() -> None:
    rule = TrafficRule(separation_m=SEP)
    a_hold, b_hold = np.array([0.0, 0.0]), np.array([2.0, 0.0])
    a_claim, b_claim = np.array([0.8, 0.0]), np.array([1.2, 0.0])  # too close to each other
    a = _neighbour(1, a_hold, a_claim, priority=1)
    b = _neighbour(2, b_hold, b_claim, priority=1)
    assert priority_key(1, 1) > priority_key(1, 2)  # same priority: the smaller id goes first
    assert rule.advance_ok(1, 1, a_hold, a_claim, [b])
    assert not rule.advance_ok(2, 1, b_hold, b_claim, [a])
    assert rule.advance_blocker(2, 1, b_hold, b_claim, [a]) == 1


def test_backing_away_is_always_allowed() -> None:
    rule = TrafficRule(separation_m=SEP)
    other = _neighbour(2, np.array([0.5, 0.0]), None)
    here = np.array([0.0, 0.0])  # already too close (a fault, a late message)
    assert not rule.claim_ok(here, np.array([0.2, 0.0]), [other])  # closer: refused
    assert rule.claim_ok(here, np.array([-0.3, 0.0]), [other])  # away: allowed

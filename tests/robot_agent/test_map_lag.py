"""A robot's map lag (robot_agent.node.MapLag): from its scan's receipt to the delta that
merged the scan's rays, per scan, with the scans no delta named counted as missed."""

from __future__ import annotations

import numpy as np
import pytest

from robot_agent.node import MapLag


def rows(*pairs: tuple[int, int]) -> np.ndarray:
    return np.array(pairs, np.int64).reshape(-1, 2)


def test_a_lag_runs_from_the_scans_receipt_to_the_first_delta_naming_its_batch() -> None:
    lag = MapLag(robot_id=2, give_up_ticks=10)
    lag.scan_came(4, 100.0)
    lag.rays_sent(4)
    lag.merged(rows((1, 4), (3, 4)), 100.5)  # other robots' batches of tick 4: not this one's
    lag.merged(rows((1, 4), (2, 4)), 100.02)
    lag.merged(rows((2, 4)), 100.9)  # a second delta naming it (a replay): the first counts
    lags, missed = lag.take()
    assert lags == pytest.approx([0.02]) and missed == 0
    assert lag.take()[0].size == 0  # taken once


def test_scans_without_rays_are_not_counted_and_unmerged_rays_are_missed_after_the_give_up() -> None:
    lag = MapLag(robot_id=1, give_up_ticks=3)
    lag.scan_came(0, 1.0)  # processed without sending rays (the map server was away)
    lag.done(0)
    lag.scan_came(2, 2.0)
    lag.rays_sent(2)
    for k in range(2, 6):
        lag.done(k)
    lags, missed = lag.take()
    assert lags.size == 0 and missed == 0  # tick 2 is 3 ticks old: still waited for
    lag.done(6)
    lags, missed = lag.take()
    assert lags.size == 0 and missed == 1
    lag.merged(rows((1, 2)), 9.0)  # too late: already given up
    assert lag.take()[0].size == 0

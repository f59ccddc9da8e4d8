"""DisturbanceSampler: bounds, distribution, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from fleet.errors import ConfigError
from simworld.disturbance import DisturbanceSampler


def _draw(sampler: DisturbanceSampler, periods: int, ids: list[int]) -> np.ndarray:
    return np.array([[sampler.sample(ids)[i] for i in ids] for _ in range(periods)])  # (periods, robots, 2)


def test_uniform_within_bounds_and_uniform() -> None:
    eps_v, eps_w = 0.1, 0.25
    d = _draw(DisturbanceSampler(np.random.default_rng(3), eps_v, eps_w), 2000, [1, 2, 5])
    assert np.all(np.abs(d[..., 0]) <= eps_v) and np.all(np.abs(d[..., 1]) <= eps_w)
    # It fills the box, not a smaller one: the extremes come within 1 % of the bounds.
    assert d[..., 0].max() > 0.99 * eps_v and d[..., 0].min() < -0.99 * eps_v
    assert d[..., 1].max() > 0.99 * eps_w and d[..., 1].min() < -0.99 * eps_w
    for k, eps in ((0, eps_v), (1, eps_w)):
        assert stats.kstest(d[..., k].ravel(), stats.uniform(loc=-eps, scale=2 * eps).cdf).pvalue > 1e-3
    # Independent between the two channels and between robots.
    assert abs(np.corrcoef(d[:, 0, 0], d[:, 0, 1])[0, 1]) < 0.1
    assert abs(np.corrcoef(d[:, 0, 0], d[:, 1, 0])[0, 1]) < 0.1


def test_corners_mode_hits_only_vertices() -> None:
    d = _draw(DisturbanceSampler(np.random.default_rng(4), 0.1, 0.25, mode="corners"), 400, [1, 2])
    assert np.allclose(np.abs(d[..., 0]), 0.1) and np.allclose(np.abs(d[..., 1]), 0.25)
    # All four corners occur, each about a quarter of the time.
    corners = (np.sign(d[..., 0]) * 2 + np.sign(d[..., 1])).ravel()
    values, counts = np.unique(corners, return_counts=True)
    assert len(values) == 4 and counts.min() > 0.18 * corners.size


def test_same_seed_same_draws_and_keys() -> None:
    a = DisturbanceSampler(np.random.default_rng(7), 0.1, 0.25)
    b = DisturbanceSampler(np.random.default_rng(7), 0.1, 0.25)
    for _ in range(5):
        da, db = a.sample([3, 1]), b.sample([3, 1])
        assert da == db and list(da) == [3, 1]


def test_zero_bounds_give_zero() -> None:
    d = DisturbanceSampler(np.random.default_rng(0), 0.0, 0.0).sample([1, 2])
    assert d == {1: (0.0, 0.0), 2: (0.0, 0.0)}


@pytest.mark.parametrize("kw", [{"mode": "gauss"}, {"eps_v": 1.0}, {"eps_w": -0.1}])
def test_bad_arguments_are_config_errors(kw: dict) -> None:
    args = {"eps_v": 0.1, "eps_w": 0.25, "mode": "uniform", **kw}
    with pytest.raises(ConfigError):
        DisturbanceSampler(np.random.default_rng(0), args["eps_v"], args["eps_w"], mode=args["mode"])

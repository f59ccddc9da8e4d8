"""The multiplicative disturbances d_v, d_w of the unicycle model (4).

One pair (d_v, d_w) is drawn per robot per control period T_s and held over the period:
the robot then moves with (1 - d_v) v and (1 - d_w) w. Two modes:

- ``"uniform"``: d_v ~ U[-eps_v, eps_v], d_w ~ U[-eps_w, eps_w], independent;
- ``"corners"``: each of d_v, d_w is -eps or +eps with probability 1/2 (the vertices of the
  box, where the bound r_d of the disturbance on the virtual point is attained).

The draws are :func:`fleet.unicycle.draw_disturbances`, the model's one copy; this module
checks the configuration and keeps the generator.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fleet.errors import ConfigError
from fleet.unicycle import DISTURBANCE_MODES, draw_disturbances

__all__ = ["DISTURBANCE_MODES", "DisturbanceSampler"]


class DisturbanceSampler:
    """Draws bounded disturbances from the generator it is given (and no other)."""

    def __init__(self, rng: np.random.Generator, eps_v: float, eps_w: float, mode: str = "uniform") -> None:
        if mode not in DISTURBANCE_MODES:
            raise ConfigError(f"expected one of {', '.join(DISTURBANCE_MODES)}, got {mode!r}", field="disturbance.mode")
        for name, value in (("eps_v", eps_v), ("eps_w", eps_w)):
            if not (0.0 <= value < 1.0):
                raise ConfigError(f"must satisfy 0 <= value < 1, got {value}", field=f"disturbance.{name}")
        self._rng = rng
        self._eps = np.array([eps_v, eps_w], dtype=np.float64)
        self.mode = mode

    @property
    def eps_v(self) -> float:
        return float(self._eps[0])

    @property
    def eps_w(self) -> float:
        return float(self._eps[1])

    def sample(self, robot_ids: Sequence[int]) -> dict[int, tuple[float, float]]:
        """One (d_v, d_w) per robot, drawn in the order of ``robot_ids`` (dimensionless)."""
        d = draw_disturbances(self._rng, self._eps, len(robot_ids), self.mode)
        return {int(rid): (float(d[i, 0]), float(d[i, 1])) for i, rid in enumerate(robot_ids)}

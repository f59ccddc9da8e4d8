"""The one merge of rays into the grid, for the map server and for a robot whose map server
is away: :func:`merge_rays` (one update from batches of rays, in the order given) and
:class:`MapMerger` (the map server's pure bookkeeping: which batches to merge when, in
robot-id order). Pure: no Zenoh, no files.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from fleet.grid import GridGraph
from fleet.messages import RayBatch


class RaysLike(Protocol):
    """World-frame rays from one origin: a :class:`~fleet.messages.RayBatch` or a robot's own
    ``robot_agent.lidar.Rays``."""

    @property
    def origin(self) -> np.ndarray: ...  # (2,) m

    @property
    def ends(self) -> np.ndarray: ...  # (n, 2) m

    @property
    def hit(self) -> np.ndarray: ...  # (n,) whether the ray ends on an obstacle


def merge_rays(grid: GridGraph, batches: Sequence[RaysLike], free_margin_m: float) -> np.ndarray:
    """Apply ``batches`` to ``grid`` as one update (see :meth:`GridGraph.update`); returns what
    the update returns (the changed cells)."""
    batches = [b for b in batches if len(b.hit)]
    if batches:
        origins = np.concatenate([np.broadcast_to(b.origin, (len(b.hit), 2)) for b in batches])
        ends = np.concatenate([b.ends.astype(np.float64) for b in batches])
        hit = np.concatenate([b.hit.astype(bool) for b in batches])
        return grid.update(origins, ends, hit, free_margin_m=free_margin_m)
    return grid.update(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool))


class MapMerger:
    """The pure part of the map server: which batches to merge when, in which order."""

    def __init__(self, grid: GridGraph, free_margin_m: float = 0.0) -> None:
        self.grid = grid
        self.free_margin_m = free_margin_m
        self.tick = 0  # the next tick to merge
        self.pending: dict[int, dict[int, RayBatch]] = {}  # tick -> robot -> batch

    def add(self, batch: RayBatch) -> None:
        self.pending.setdefault(batch.tick, {})[batch.robot_id] = batch

    def ready(self, tick: int, expected: set[int]) -> bool:
        return expected.issubset(self.pending.get(tick, {}))

    def merge(self, batches: Sequence[RayBatch]) -> tuple[np.ndarray, np.ndarray, int]:
        """Merge ``batches`` (in the order given) as one update; returns (cells, values, rays)."""
        changed = merge_rays(self.grid, batches, self.free_margin_m)
        cells, values = self.grid.delta(changed)
        return cells, values, sum(len(b.hit) for b in batches)

    def merge_tick(self, tick: int) -> tuple[np.ndarray, np.ndarray, int]:
        """Merge every batch of ``tick`` in robot-id order and forget older ticks."""
        batches = self.pending.pop(tick, {})
        for old in [t for t in self.pending if t < tick]:
            del self.pending[old]
        self.tick = tick + 1
        return self.merge([batches[r] for r in sorted(batches)])

"""The one merge of rays into the grid, for the map server and for a robot whose map server
is away: :func:`merge_rays` (one update from batches of rays, in the order given) and
:class:`MapMerger` (the map server's pure bookkeeping: which batches to merge when, in
robot-id order). Pure: no Zenoh, no files.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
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


def merge_rays(grid: GridGraph, batches: Sequence[RaysLike], free_margin_m: float,
               keep: np.ndarray | None = None) -> np.ndarray:
    """Apply ``batches`` to ``grid`` as one update (see :meth:`GridGraph.update`); returns what
    the update returns (the changed cells). ``keep``: flat cells no free ray may clear."""
    batches = [b for b in batches if len(b.hit)]
    if batches:
        origins = np.concatenate([np.broadcast_to(b.origin, (len(b.hit), 2)) for b in batches])
        ends = np.concatenate([b.ends.astype(np.float64) for b in batches])
        hit = np.concatenate([b.hit.astype(bool) for b in batches])
        return grid.update_state(origins, ends, hit, free_margin_m, protect=keep)[0]
    return grid.update(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool))


@dataclass(frozen=True)
class RayLimits:
    """What one robot's ray batch may hold, from the configuration (docs/security.md)."""

    n_rays: int  # rays per scan (lidar.n_rays)
    range_max_m: float  # the LiDAR's range (lidar.range_max_m)
    origin_tolerance_m: float  # how far the origin may lie from the robot's pose of the same tick
    speed_mps: float  # v_max: the tolerance grows by this per second between pose and batch
    dt_s: float  # seconds per tick

    def check(self, batch: RayBatch, pose: tuple[int, float, float] | None) -> str | None:
        """Why ``batch`` is not plausible, or None. ``pose``: (tick, x, y) of the robot's last
        known state (the world's RobotState, or its own status on a real floor)."""
        n = len(batch.hit)
        if n == 0:
            return None  # "done with this tick": nothing to merge
        if n > self.n_rays:
            return f"{n} rays, the LiDAR has {self.n_rays}"
        if pose is None:
            return "no pose known for this robot yet"
        tick, x, y = pose
        slack = self.origin_tolerance_m + self.speed_mps * self.dt_s * abs(batch.tick - tick)
        off = math.hypot(float(batch.origin[0]) - x, float(batch.origin[1]) - y)
        if not off <= slack:
            return f"origin {off:.3f} m from the robot's pose of tick {tick} (at most {slack:.3f} m)"
        d = batch.ends.astype(np.float64) - batch.origin[None, :]
        longest = float(np.sqrt((d * d).sum(axis=1)).max())
        # float32 ends: a few micrometres of rounding per metre of coordinate.
        if not longest <= self.range_max_m * (1 + 1e-5) + 1e-4 + 1e-6 * float(np.abs(batch.ends).max()):
            return f"a ray of {longest:.3f} m, the LiDAR reaches {self.range_max_m} m"
        return None


class Witnesses:
    """Which robots saw which cells occupied lately: evidence that several robots saw stands
    against one robot's free rays (docs/security.md).

    Per cell, the last two distinct robots that saw it occupied and the tick each did. A
    cell that two robots saw occupied within ``window_ticks`` is kept: no free ray clears it
    until one of those sightings is older than the window (a gone obstacle clears that much
    later). Two int32 pairs per cell (16 bytes a cell), allocated at the first sighting.
    """

    def __init__(self, n_cells: int, window_ticks: int) -> None:
        self.n_cells = n_cells
        self.window_ticks = window_ticks
        self.robot: np.ndarray | None = None  # (2, n_cells) int32: robot ids, 0 = none
        self.tick: np.ndarray | None = None  # (2, n_cells) int32: the tick of each sighting

    def keep(self, tick: int) -> np.ndarray | None:
        """Flat cells that may not be cleared at ``tick`` (None: none)."""
        if self.robot is None or self.tick is None:
            return None
        # Slot 0 is never older than slot 1, and slot 1 is set only by a second robot.
        cells = np.flatnonzero(self.tick[1] >= tick - self.window_ticks)
        return cells if cells.size else None

    def saw(self, tick: int, robot_id: int, cells: np.ndarray) -> None:
        """Robot ``robot_id`` saw flat ``cells`` occupied at ``tick``."""
        if cells.size == 0:
            return
        if self.robot is None or self.tick is None:
            self.robot = np.zeros((2, self.n_cells), np.int32)
            self.tick = np.full((2, self.n_cells), -(2**31), np.int32)
        cells = np.unique(cells)
        first = self.robot[0, cells]
        same = first == robot_id
        # The same robot again: refresh its slot. Another robot: it becomes the newest, the
        # previous newest the second.
        self.tick[0, cells[same]] = tick
        move = cells[~same]
        self.robot[1, move] = self.robot[0, move]
        self.tick[1, move] = self.tick[0, move]
        self.robot[0, move] = robot_id
        self.tick[0, move] = tick


def hit_cells(grid: GridGraph, batch: RaysLike) -> np.ndarray:
    """Flat cells where ``batch``'s hit rays end (inside the grid)."""
    ends = batch.ends[batch.hit.astype(bool)]
    if len(ends) == 0:
        return np.zeros(0, np.int64)
    rc = grid.world_to_cell(ends)
    ok = grid.in_bounds(rc)
    flat: np.ndarray = rc[ok, 0] * grid.shape[1] + rc[ok, 1]
    return flat


class MapMerger:
    """The pure part of the map server: which batches to merge when, in which order."""

    def __init__(self, grid: GridGraph, free_margin_m: float = 0.0, *, window_ticks: int | None = None,
                 witness_ticks: int = 0) -> None:
        self.grid = grid
        self.free_margin_m = free_margin_m
        self.tick = 0  # the next tick to merge
        self.latest = 0  # the newest tick the fleet is known to be at (the clock)
        self.pending: dict[int, dict[int, RayBatch]] = {}  # tick -> robot -> batch
        #: Batches are kept only for ticks up to this far past the newer of ``tick`` and
        #: ``latest`` (None: no limit), so pending memory stays within window x robots x batch.
        self.window_ticks = window_ticks
        #: Sightings of occupied cells (None: every free ray clears, the paper's rule).
        self.witness_ticks = witness_ticks
        #: The (robot id, tick) of the batches of the last merge, in merge order (what its delta names).
        self.last_batches: list[tuple[int, int]] = []
        self.witnesses: Witnesses | None = None  # made at the first merge

    def add(self, batch: RayBatch) -> bool:
        """Keep ``batch`` for its tick; False (not kept) if it lies outside the window."""
        if self.window_ticks is not None and batch.tick > max(self.tick, self.latest) + self.window_ticks:
            return False
        self.pending.setdefault(batch.tick, {})[batch.robot_id] = batch
        return True

    def ready(self, tick: int, expected: set[int]) -> bool:
        return expected.issubset(self.pending.get(tick, {}))

    def merge(self, batches: Sequence[RayBatch]) -> tuple[np.ndarray, np.ndarray, int]:
        """Merge ``batches`` (in the order given) as one update; returns (cells, values, rays)."""
        self.last_batches = [(b.robot_id, b.tick) for b in batches]
        if self.witnesses is None and self.witness_ticks > 0:
            self.witnesses = Witnesses(self.grid.n_cells, self.witness_ticks)
        witnesses = self.witnesses
        if witnesses is None:
            changed = merge_rays(self.grid, batches, self.free_margin_m)
        else:
            tick = max((b.tick for b in batches), default=self.tick)
            changed = merge_rays(self.grid, batches, self.free_margin_m, keep=witnesses.keep(tick))
            for b in batches:
                witnesses.saw(b.tick, b.robot_id, hit_cells(self.grid, b))
        cells, values = self.grid.delta(changed)
        return cells, values, sum(len(b.hit) for b in batches)

    def merge_tick(self, tick: int) -> tuple[np.ndarray, np.ndarray, int]:
        """Merge every batch of ``tick`` in robot-id order and forget older ticks."""
        batches = self.pending.pop(tick, {})
        for old in [t for t in self.pending if t < tick]:
            del self.pending[old]
        self.tick = tick + 1
        return self.merge([batches[r] for r in sorted(batches)])

"""The grid graph M(k): obstacle evidence, inflation and the vertex matrix.

State (all ``(rows, cols)``):

* ``occ`` (bool): cells with obstacle evidence: the prior map's occupied cells and LiDAR hits;
* ``known`` (bool): the cell's status is known (prior free/occupied, or seen by a ray);
* ``near`` (int16): number of *evidence* cells whose centre lies within ``R_F`` of this
  cell's centre, where evidence = ``occ | (unknown_is_obstacle & ~known)``;
* ``vertices`` (bool), M(k) = ``(near == 0) & known & inside``; ``inside`` excludes the
  cells closer than ``R_F`` to the grid's edge (the world beyond the grid is unknown).

Only ``occ`` and ``known`` are primary; ``near`` and ``vertices`` are derived and kept
up to date incrementally, so a replica that applies the same (occ, known) changes holds
bit-identical state. Inflation (14) is derived from evidence, so no ray can make a cell a
vertex while it lies within ``R_F`` of standing evidence (the paper's (18) can; see
``/work/shared/paper/NOTES.md``).

Cell convention (8): ``(col, row) = floor(R(-yaw) (p - origin) / R)``, centre =
origin + R(yaw) (index + 0.5) R, flat index ``row * cols + col``; with yaw = 0 (every map
but a rotated one) that is ``row = floor((y - origin_y) / R)``, ``col = floor((x - origin_x) / R)``.
Points (rays, poses, paths) are in the world frame, and only :meth:`GridGraph.world_to_cell`,
:meth:`GridGraph.cell_to_world` and the ray merge turn them into cells (``docs/grid.md``).
Distances and coordinates are in metres.
"""

from __future__ import annotations

import hashlib
import math
import zlib
from typing import Any
from collections.abc import Mapping

import msgpack
import numba
import numpy as np
from scipy import ndimage

from fleet.errors import MapError
from fleet.mapio import FREE, OCCUPIED, UNKNOWN, OccupancyMap, grid_units_to_world, world_to_grid_units
from fleet.traversal import Workspace, traverse_marked_cells_grid_units
from fleet.traversal import warm_up as warm_up_traversal

#: Bits of the per-cell values in :meth:`GridGraph.delta`.
BIT_OCC: int = 1
BIT_KNOWN: int = 2
BIT_VERTEX: int = 4

SNAPSHOT_FORMAT = "fleet.grid/1"

#: A ray's free pass takes the cells whose square, shrunk by this much (cells) on every
#: side, the ray crosses: the cells whose interior it crosses, less slivers thinner than
#: this along an edge or at a corner. Not 0 because a ray's geometry is known only to the
#: rounding of its end point (float32 on the wire: 2^-24 of the coordinate, 1e-5 cells at
#: 16 m and 5 cm, 6e-4 cells at 800 m) and of the simulated caster (float32 crossings,
#: decided 2^-11 cells past a corner): with 0, a ray that truly passes a wall's corner
#: exactly, rounded, crossed the wall cell over 1e-5 cells and cleared it. 2^-8 cells (0.2
#: mm at 5 cm) is far below any beam's width, and dyadic, so that lattice input is decided
#: exactly (fleet/traversal.py).
FREE_INSET_CELLS: float = 2.0 ** -8

# 4-connectivity: with the planner's rule that a diagonal step needs both orthogonal
# neighbours to be vertices, diagonal edges never join two 4-components.
_FOUR = ndimage.generate_binary_structure(2, 1)


def disk_offsets(inflation_radius_m: float, resolution_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (drow, dcol) int64 of the cells whose centres lie within ``R_F`` (inclusive).

    A relative tolerance of 1e-9 keeps ``R_F`` that is a whole number of cells inclusive
    despite rounding (0.40 / 0.05 is not exactly 8 in binary).
    """
    k = inflation_radius_m / resolution_m
    k2 = k * k * (1.0 + 1e-9)
    kr = int(math.floor(k * (1.0 + 1e-9)))
    dr, dc = np.mgrid[-kr:kr + 1, -kr:kr + 1]
    keep = (dr * dr + dc * dc) <= k2
    return dr[keep].astype(np.int64), dc[keep].astype(np.int64)


def count_near(evidence: np.ndarray, dr: np.ndarray, dc: np.ndarray) -> np.ndarray:
    """For each cell, the number of ``evidence`` cells at the kernel offsets (exact, int16).

    The disk is a stack of horizontal runs, so each kernel row is one cumulative-sum box
    filter: O(cells x kernel rows), not O(cells x kernel cells).
    """
    rows, cols = evidence.shape
    cs = np.zeros((rows, cols + 1), dtype=np.int32)
    np.cumsum(evidence, axis=1, dtype=np.int32, out=cs[:, 1:])
    near = np.zeros((rows, cols), dtype=np.int32)
    col = np.arange(cols)
    for r in np.unique(dr):
        w = int(dc[dr == r].max())
        lo = np.clip(col - w, 0, cols)
        hi = np.clip(col + w + 1, 0, cols)
        hs = cs[:, hi] - cs[:, lo]
        r = int(r)
        if r >= 0:
            near[: rows - r] += hs[r:]
        else:
            near[-r:] += hs[: rows + r]
    return near.astype(np.int16)


@numba.njit(cache=True, nogil=True, error_model="numpy")  # IEEE division: no zero-divisor checks
def _set_state_kernel(cells: np.ndarray, new_occ: np.ndarray, new_known: np.ndarray, occ: np.ndarray,
                      known: np.ndarray, clearable: np.ndarray, near: np.ndarray, vert: np.ndarray,
                      inside: np.ndarray, cols: int, dr: np.ndarray, dc: np.ndarray, unknown_is_obstacle: bool,
                      old_ev: np.ndarray, cand: np.ndarray) -> int:  # pragma: no cover - compiled
    """:meth:`GridGraph._set_state` on the flat state arrays, in place.

    Returns ``k``: the cells whose vertex status changed are ``cand[:k]`` (distinct,
    unsorted). Scratch from the caller: ``old_ev`` (bool, >= ``cells.size``) and ``cand``
    (int64, >= ``cells.size * (1 + dr.size)``). The numpy version's steps in its order (every
    read of the old state before any write, all counts before any vertex), so that the
    result is the same even for repeated cells; ``tests/fleet/grid_reference.py`` keeps that
    version as the oracle. Unlike it, only the cells whose count reaches or leaves 0 and
    those whose known bit changes are candidates (the vertices are derived, so no other
    cell's status can change).
    """
    n = cells.size
    rows = occ.size // cols
    m = 0
    for i in range(n):  # the old evidence, and the cells whose known bit changes
        c = cells[i]
        old_ev[i] = occ[c] or (unknown_is_obstacle and not known[c])
        if known[c] != new_known[i]:
            cand[m] = c
            m += 1
    for i in range(n):
        c = cells[i]
        occ[c] = new_occ[i]
        known[c] = new_known[i]
        clearable[c] = new_occ[i] or not new_known[i]
    for i in range(n):  # inflation: every cell within R_F of an evidence flip, counted up or down
        new_ev = new_occ[i] or (unknown_is_obstacle and not new_known[i])
        if new_ev == old_ev[i]:
            continue
        sign = 1 if new_ev else -1
        c = cells[i]
        r = c // cols
        cc = c - r * cols
        for k in range(dr.size):
            tr = r + dr[k]
            tc = cc + dc[k]
            if 0 <= tr < rows and 0 <= tc < cols:
                t = tr * cols + tc
                before = near[t]
                near[t] = before + sign
                # Only a count that reaches or leaves 0 can change a vertex (a cell whose count
                # ends at 0 from elsewhere, or leaves it, passes through such a step).
                if before == 0 or before + sign == 0:
                    cand[m] = t
                    m += 1
    n_changed = 0
    for i in range(m):  # new vertex = near == 0 & known & inside; changed ones packed in front
        t = cand[i]
        new_v = near[t] == 0 and known[t] and inside[t]
        if vert[t] != new_v:
            vert[t] = new_v
            cand[n_changed] = t
            n_changed += 1
    return n_changed


@numba.njit(cache=True, nogil=True, error_model="numpy")  # IEEE division: no zero-divisor checks
def _free_and_hits_kernel(free: np.ndarray, ends: np.ndarray, hit: np.ndarray, rows: int, cols: int,
                          occ: np.ndarray, known: np.ndarray, protect: np.ndarray, mark: np.ndarray,
                          out_free: np.ndarray, out_hit: np.ndarray) -> tuple[int, int]:  # pragma: no cover
    """The state changes of a merge, from its free cells and its returns (grid units, (x, y)).

    Writes the distinct ``free`` cells that are neither a hit cell of the batch
    (:func:`hit_cells_grid_units` of the ends with ``hit``) nor in ``protect`` to
    ``out_free`` (room for ``free.size``), and the distinct hit cells not yet known occupied
    to ``out_hit`` (room for 4 per ray); returns how many of each, unsorted. ``mark``
    (uint8, one per cell) is all 0 on entry and on return.
    """
    n_all = 0  # every distinct hit cell, first
    for i in range(ends.shape[0]):
        if not hit[i]:
            continue
        x = ends[i, 0]
        y = ends[i, 1]
        col_hi = np.floor(x)
        row_hi = np.floor(y)
        # On a line (the point is a whole number) the cell below or to the left too.
        col_lo = col_hi - 1.0 if col_hi == x else col_hi
        row_lo = row_hi - 1.0 if row_hi == y else row_hi
        for c in (col_lo, col_hi):
            for r in (row_lo, row_hi):
                if c >= 0 and c < cols and r >= 0 and r < rows:
                    cell = int(r) * cols + int(c)
                    if mark[cell] == 0:
                        mark[cell] = 1
                        out_hit[n_all] = cell
                        n_all += 1
    for i in range(protect.size):
        mark[protect[i]] |= 2
    n_free = 0
    for i in range(free.size):
        cell = free[i]
        if mark[cell] == 0:
            mark[cell] = 4
            out_free[n_free] = cell
            n_free += 1
    # Back to all 0: every marked cell is a hit, protected or free one.
    for i in range(n_free):
        mark[out_free[i]] = 0
    for i in range(protect.size):
        mark[protect[i]] = 0
    n_hit = 0
    for i in range(n_all):  # and of the hit cells, those not yet known occupied
        cell = out_hit[i]
        mark[cell] = 0
        if not occ[cell] or not known[cell]:
            out_hit[n_hit] = cell
            n_hit += 1
    return n_free, n_hit


def warm_up() -> None:
    """Compile the merge's kernels (this module's and :mod:`fleet.traversal`'s), or load them
    from numba's on-disk cache (``fleet/__pycache__``).

    Called once by the fork server before it forks the fleet's processes, so that no child
    compiles; the argument types are exactly those of :meth:`GridGraph._set_state`.
    """
    warm_up_traversal()
    one = np.zeros(1, dtype=np.int64)
    flag = np.zeros(1, dtype=np.bool_)
    _set_state_kernel(one, flag, flag, flag.copy(), flag.copy(), flag.copy(), np.zeros(1, dtype=np.int16),
                      flag.copy(), flag.copy(), 1, one, one, True, flag.copy(), np.zeros(2, dtype=np.int64))
    _free_and_hits_kernel(np.zeros(0, dtype=np.int64), np.zeros((1, 2)), flag, 1, 1, flag, flag,
                          np.zeros(0, dtype=np.int64), np.zeros(1, dtype=np.uint8), one.copy(), np.zeros(4, np.int64))


def hit_cells_grid_units(ends: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The hit cells of returns at ``ends`` (n, 2) (grid units, (x, y) = (col, row)): flat int64.

    Every in-grid cell whose **closed** square contains the point: I(y) of (8) for a point
    inside a cell, both cells for a point on a cell edge, all four for a lattice corner. It
    depends on the point only, not on the ray's direction: a return exactly on a wall's face
    marks the wall's cell whichever side the wall is seen from (``floor`` alone marks the
    cell in front of a face seen from above or from the right, and the closed-cover free
    pass then cleared the wall's own cell). The cost, at exact face hits only, is one cell
    of evidence in front of the face. A cell may appear more than once.
    """
    ends = np.asarray(ends, dtype=np.float64).reshape(-1, 2)
    rows, cols = int(shape[0]), int(shape[1])
    col_hi = np.floor(ends[:, 0])
    row_hi = np.floor(ends[:, 1])
    # On a line (the point is a whole number) the cell below or to the left too.
    col_lo = np.where(col_hi == ends[:, 0], col_hi - 1.0, col_hi)
    row_lo = np.where(row_hi == ends[:, 1], row_hi - 1.0, row_hi)
    out = []
    for c in (col_lo, col_hi):
        for r in (row_lo, row_hi):
            ok = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
            out.append(r[ok].astype(np.int64) * cols + c[ok].astype(np.int64))
    return np.concatenate(out)


def unique_cells(cells: np.ndarray) -> np.ndarray:
    """``np.unique`` of a 1-D integer array (sorted distinct values, same dtype), by one sort.

    numpy 2's ``np.unique`` hashes before it sorts: at the few hundred cells of a merge or
    a delta that is ~6x slower than sorting and dropping repeats.
    """
    out = np.sort(np.asarray(cells).reshape(-1))
    if out.size > 1:
        keep = np.empty(out.size, dtype=bool)
        keep[0] = True
        np.not_equal(out[1:], out[:-1], out=keep[1:])
        out = out[keep]
    return out


def label_components(vertices: np.ndarray) -> np.ndarray:
    """Connected components of the vertex matrix under the planner's adjacency (int32, 0 = none)."""
    labels, _ = ndimage.label(vertices, structure=_FOUR)
    components: np.ndarray = labels.astype(np.int32, copy=False)
    return components


def nearest_true(mask: np.ndarray, rc: tuple[int, int]) -> tuple[int, int] | None:
    """The ``True`` cell of ``mask`` nearest (Euclidean, in cells) to ``rc``; ties -> lowest flat index."""
    flat = np.flatnonzero(mask)
    if flat.size == 0:
        return None
    cols = mask.shape[1]
    r = flat // cols
    c = flat - r * cols
    d2 = (r - int(rc[0])) ** 2 + (c - int(rc[1])) ** 2
    i = int(np.argmin(d2))
    return (int(r[i]), int(c[i]))


class GridGraph:
    """M(k) with its evidence; see the module docstring for the state and conventions."""

    def __init__(self, occ: np.ndarray, known: np.ndarray, resolution_m: float,
                 origin_xy_m: tuple[float, float], inflation_radius_m: float,
                 unknown_is_obstacle: bool = True, version: int = 0, yaw_rad: float = 0.0) -> None:
        occ = np.asarray(occ, dtype=bool)
        known = np.asarray(known, dtype=bool)
        if occ.ndim != 2 or occ.shape != known.shape or occ.size == 0:
            raise MapError(f"occ {occ.shape} and known {known.shape} must be equal non-empty 2-D shapes",
                           field="shape")
        if not (resolution_m > 0 and math.isfinite(resolution_m)):
            raise MapError(f"must be > 0, got {resolution_m}", field="resolution_m")
        if not (inflation_radius_m >= 0 and math.isfinite(inflation_radius_m)):
            raise MapError(f"must be >= 0, got {inflation_radius_m}", field="inflation_radius_m")
        if not math.isfinite(yaw_rad):
            raise MapError(f"must be finite, got {yaw_rad}", field="yaw_rad")
        self.shape: tuple[int, int] = (int(occ.shape[0]), int(occ.shape[1]))
        self.resolution_m = float(resolution_m)
        self.origin_xy_m = (float(origin_xy_m[0]), float(origin_xy_m[1]))
        #: The grid's axes in the world (rad, counter-clockwise about origin_xy_m).
        self.yaw_rad = float(yaw_rad)
        self.inflation_radius_m = float(inflation_radius_m)
        self.unknown_is_obstacle = bool(unknown_is_obstacle)
        self.version = int(version)
        self.occ = occ.copy()
        self.known = known.copy()
        self._dr, self._dc = disk_offsets(self.inflation_radius_m, self.resolution_m)
        rows, cols = self.shape
        kr = int(np.abs(self._dr).max(initial=0))
        self.inside = np.zeros(self.shape, dtype=bool)
        self.inside[kr: rows - kr, kr: cols - kr] = True
        self._inside_flat = self.inside.reshape(-1)  # a view, as the kernels take it
        self.near = count_near(self._evidence_of(self.occ, self.known), self._dr, self._dc)
        self.vertices = (self.near == 0) & self.known & self.inside
        # Cells a free pass would change (derived: occ | ~known).
        self._clearable = self.occ | ~self.known
        self._marks = np.zeros(self.n_cells, dtype=np.uint8)  # all 0 between merges (_free_and_hits_kernel)
        self._work = Workspace()  # the traversal's and the inflation's buffers, reused merge after merge
        self._near_stale = False
        # Cells whose (occ, known) changed since the last delta(): what replicas need.
        self._pending: list[np.ndarray] = []

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_occupancy(cls, m: OccupancyMap, inflation_radius_m: float,
                       unknown_is_obstacle: bool = True) -> GridGraph:
        """G_0 from a prior map: occupied cells are evidence, unknown cells are not vertices
        (and are evidence too when ``unknown_is_obstacle``) until a ray sees them free."""
        data = np.asarray(m.data)
        return cls(occ=data == OCCUPIED, known=data != UNKNOWN, resolution_m=m.resolution_m,
                   origin_xy_m=m.origin_xy_m, inflation_radius_m=inflation_radius_m,
                   unknown_is_obstacle=unknown_is_obstacle, yaw_rad=m.yaw_rad)

    def _evidence_of(self, occ: np.ndarray, known: np.ndarray) -> np.ndarray:
        if self.unknown_is_obstacle:
            evidence: np.ndarray = occ | ~known
            return evidence
        return occ

    # ------------------------------------------------------------------- geometry
    @property
    def n_cells(self) -> int:
        """rows * cols."""
        return self.shape[0] * self.shape[1]

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """World points (n, 2) (x, y) in metres -> cells (n, 2) int64 (row, col), by (8); unclipped."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        uv: np.ndarray = np.floor(world_to_grid_units(xy, self.origin_xy_m, self.resolution_m, self.yaw_rad))
        return uv[:, ::-1].astype(np.int64)

    def cell_to_world(self, rc: np.ndarray) -> np.ndarray:
        """Cells (n, 2) (row, col) -> their centres (n, 2) (x, y) in metres."""
        rc = np.asarray(rc, dtype=np.float64).reshape(-1, 2)
        return grid_units_to_world(rc[:, ::-1] + 0.5, self.origin_xy_m, self.resolution_m, self.yaw_rad)

    def in_bounds(self, rc: np.ndarray) -> np.ndarray:
        """bool (n,): the cells lie in the grid."""
        rc = np.asarray(rc).reshape(-1, 2)
        return (rc[:, 0] >= 0) & (rc[:, 0] < self.shape[0]) & (rc[:, 1] >= 0) & (rc[:, 1] < self.shape[1])

    def is_vertex(self, rc: np.ndarray) -> np.ndarray:
        """bool (n,): the cells are vertices of M(k) (False outside the grid)."""
        rc = np.asarray(rc, dtype=np.int64).reshape(-1, 2)
        ok = self.in_bounds(rc)
        out = np.zeros(rc.shape[0], dtype=bool)
        out[ok] = self.vertices[rc[ok, 0], rc[ok, 1]]
        return out

    def nearest_vertex(self, rc: tuple[int, int],
                       reachable_from: tuple[int, int] | None = None) -> tuple[int, int] | None:
        """The vertex nearest to ``rc`` (Euclidean, cells), or ``None`` if there is none.

        With ``reachable_from`` (a vertex), only vertices connected to it count; ``None``
        if ``reachable_from`` is not a vertex.
        """
        if reachable_from is None:
            return nearest_true(self.vertices, rc)
        if not bool(self.is_vertex(np.array([reachable_from]))[0]):
            return None
        labels = label_components(self.vertices)
        return nearest_true(labels == labels[int(reachable_from[0]), int(reachable_from[1])], rc)

    # ------------------------------------------------------------------- updates
    def _ensure_near(self) -> None:
        """Rebuild the inflation counts after deltas taken on trust (see :meth:`apply_delta`)."""
        if self._near_stale:
            self.near = count_near(self._evidence_of(self.occ, self.known), self._dr, self._dc)
            self.vertices = (self.near == 0) & self.known & self.inside
            self._near_stale = False

    def _set_state(self, cells: np.ndarray, new_occ: np.ndarray, new_known: np.ndarray) -> np.ndarray:
        """Set (occ, known) of distinct flat ``cells`` (int64); update near/vertices; return the
        changed vertices (flat int64, sorted, distinct). Compiled (:func:`_set_state_kernel`)."""
        self._ensure_near()
        cells = np.ascontiguousarray(cells, dtype=np.int64).reshape(-1)
        if cells.size == 0:
            return np.zeros(0, dtype=np.int64)
        old_ev = self._work.buffer("old_ev", cells.size, np.bool_)
        cand = self._work.buffer("cand", cells.size * (1 + self._dr.size), np.int64)
        k = _set_state_kernel(
            cells, np.ascontiguousarray(new_occ, dtype=np.bool_).reshape(-1),
            np.ascontiguousarray(new_known, dtype=np.bool_).reshape(-1), self.occ.reshape(-1),
            self.known.reshape(-1), self._clearable.reshape(-1), self.near.reshape(-1), self.vertices.reshape(-1),
            self._inside_flat, self.shape[1], self._dr, self._dc, self.unknown_is_obstacle, old_ev, cand)
        return np.sort(cand[:k])  # a copy: the buffer is reused

    def update_state(self, origins: np.ndarray, ends: np.ndarray, hit: np.ndarray,
                     free_margin_m: float = 0.0, protect: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`update`, also returning the cells whose (occ, known) changed. ``protect``: flat
        cells that no free ray of this update clears (evidence several robots saw, see
        :class:`fleet.merge.Witnesses`).

        Returns (vertex-changed flat int64, state-changed flat int64).
        """
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 2)
        ends = np.asarray(ends, dtype=np.float64).reshape(-1, 2)
        hit = np.asarray(hit, dtype=bool).reshape(-1)
        if not (origins.shape == ends.shape and hit.shape[0] == origins.shape[0]):
            raise ValueError(f"origins {origins.shape}, ends {ends.shape} and hit {hit.shape} disagree")
        self.version += 1
        if origins.shape[0] == 0:
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty
        u0 = world_to_grid_units(origins, self.origin_xy_m, self.resolution_m, self.yaw_rad)
        u1 = world_to_grid_units(ends, self.origin_xy_m, self.resolution_m, self.yaw_rad)
        if free_margin_m > 0.0 and hit.any():
            # The free part of a hit ray stops free_margin_m short of the return, so that
            # range noise cannot clear the evidence just in front of (or in) a surface.
            d = u1 - u0
            length = np.hypot(d[:, 0], d[:, 1])
            keep = np.clip(1.0 - (free_margin_m / self.resolution_m) / np.maximum(length, 1e-300), 0.0, 1.0)
            frac = np.where(hit, keep, 1.0)
            u1_free = u0 + d * frac[:, None]
        else:
            u1_free = u1
        # Only cells a free pass would change matter (evidence or unknown): in steady state
        # a few out of thousands, so the traversal filters them as it goes.
        clearable = self._clearable.reshape(-1)
        # A ray frees only the cells whose interior it crosses (deeper than FREE_INSET_CELLS):
        # a ray that grazes a cell's corner or runs along its edge has not seen into it (and
        # the simulated caster reports no hit there). docs/grid.md, "Update rules".
        free = traverse_marked_cells_grid_units(u0, u1_free, self.shape, clearable, self._work,
                                                inset=FREE_INSET_CELLS)
        # Free = Gamma minus every hit cell of the batch: that removes each ray's own hit
        # cell and makes a hit win over a free pass in the same merge, whichever robot saw it.
        # Hit cells are those of hit_cells_grid_units; the ones already known occupied are no change.
        u1 = np.ascontiguousarray(u1)
        out_free = self._work.buffer("free", free.size, np.int64)
        out_hit = self._work.buffer("hit", 4 * u1.shape[0], np.int64)
        keep = np.zeros(0, dtype=np.int64) if protect is None else np.ascontiguousarray(protect, dtype=np.int64)
        n_free, n_hit = _free_and_hits_kernel(free, u1, np.ascontiguousarray(hit), self.shape[0], self.shape[1], self.occ.reshape(-1),
                                              self.known.reshape(-1), keep, self._marks, out_free, out_hit)
        free_ch = np.sort(out_free[:n_free])  # copies: the buffers are reused
        hit_ch = np.sort(out_hit[:n_hit])
        cells = np.concatenate([free_ch, hit_ch])
        if cells.size == 0:
            return np.zeros(0, dtype=np.int64), cells
        new_occ = np.concatenate([np.zeros(free_ch.size, bool), np.ones(hit_ch.size, bool)])
        new_known = np.ones(cells.size, dtype=bool)
        changed = self._set_state(cells, new_occ, new_known)
        self._pending.append(cells)
        if len(self._pending) > 64:  # nobody is taking deltas (e.g. a robot's own replica)
            self._pending = [unique_cells(np.concatenate(self._pending))]
        return changed, cells

    def update(self, origins: np.ndarray, ends: np.ndarray, hit: np.ndarray,
               free_margin_m: float = 0.0) -> np.ndarray:
        """Merge one batch of rays (world metres); return flat cells whose vertex status changed.

        Ray i runs from ``origins[i]`` to ``ends[i]``. ``hit[i]`` says the end is an
        obstacle return: its cell I(y) becomes evidence and the rest of Gamma (13) is free.
        A no-return ray (end at rho_max) is free along all of Gamma. Free cells lose their
        evidence (a gone obstacle clears as soon as rays pass where it stood) and become
        known; hits win over free passes within one call, so merging several robots'
        batches in one call is order-independent.

        The neighbour exclusion (15) is the caller's job: a ray whose return is a
        neighbouring robot is passed with ``hit=False`` and its end at the return point,
        so the free part of the ray is still used and the robot leaves no evidence.

        ``free_margin_m`` (m, default 0 = the paper's rule) ends the free part of each hit
        ray that far before the return: with range noise sigma, a margin of about 2 sigma
        keeps a noisy ray from clearing a wall cell just behind the surface (and opening,
        for one scan, a vertex beyond a thin wall).

        ``version`` goes up by one per call (empty batches included).
        """
        return self.update_state(origins, ends, hit, free_margin_m)[0]

    # ---------------------------------------------------------------- replication
    def delta(self, changed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Cells and state bits for replicas: (cells int32[n], values uint8[n]).

        The cells are those in ``changed`` plus every cell whose (occ, known) changed since
        the previous ``delta()`` call (so ``grid.delta(grid.update(...))`` is complete even
        though ``update`` returns only vertex changes). Values: bit 0 = evidence ``occ``,
        bit 1 = ``known``, bit 2 = vertex (lets a replica check that it is in sync).
        """
        parts = list(self._pending)
        self._pending = []
        if changed is not None:
            parts.append(np.asarray(changed, dtype=np.int64).reshape(-1))
        cells = unique_cells(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.int64)
        values = (self.occ.reshape(-1)[cells].astype(np.uint8) * BIT_OCC
                  | self.known.reshape(-1)[cells].astype(np.uint8) * BIT_KNOWN
                  | self.vertices.reshape(-1)[cells].astype(np.uint8) * BIT_VERTEX)
        return cells.astype(np.int32), values.astype(np.uint8)

    def apply_delta(self, cells: np.ndarray, values: np.ndarray, version: int | None = None, *,
                    trust_vertex_bits: bool = False) -> np.ndarray:
        """Apply a :meth:`delta` from the server; return flat cells whose vertex status changed.

        ``version`` sets the version (``None``: +1). Raises :class:`MapError` on malformed
        input, or if the vertex bits disagree with the recomputed vertices afterwards (the
        replica missed a delta and needs a snapshot).

        ``trust_vertex_bits`` takes the vertex bits as they come instead of redoing the
        server's inflation (a delta lists every cell whose vertex status changed): a replica
        that only follows the server saves that work, and the inflation counts are rebuilt
        the first time it merges rays of its own. The content hash, over the evidence, then
        checks the replica.
        """
        cells = np.asarray(cells).reshape(-1)
        values = np.asarray(values).reshape(-1)
        if cells.shape != values.shape:
            raise MapError(f"{cells.size} cells but {values.size} values", field="delta")
        if cells.size and (cells.min() < 0 or cells.max() >= self.n_cells):
            raise MapError(f"cell index outside 0..{self.n_cells - 1}", field="delta.cells")
        if values.size and values.max() > (BIT_OCC | BIT_KNOWN | BIT_VERTEX):
            raise MapError("value with unknown bits", field="delta.values")
        cells = cells.astype(np.int64)
        values = values.astype(np.uint8)
        # delta() sends the cells sorted: strictly increasing means distinct, without a sort.
        if not (cells[1:] > cells[:-1]).all() and unique_cells(cells).size != cells.size:
            raise MapError("a cell appears twice", field="delta.cells")
        if trust_vertex_bits:
            new_occ, new_known = (values & BIT_OCC) != 0, (values & BIT_KNOWN) != 0
            self.occ.reshape(-1)[cells] = new_occ
            self.known.reshape(-1)[cells] = new_known
            self._clearable.reshape(-1)[cells] = new_occ | ~new_known
            vert = self.vertices.reshape(-1)
            new_v = (values & BIT_VERTEX) != 0
            changed: np.ndarray = cells[vert[cells] != new_v]
            vert[cells] = new_v
            self._near_stale = True
            self.version = self.version + 1 if version is None else int(version)
            return changed
        self._ensure_near()
        changed = self._set_state(cells, (values & BIT_OCC) != 0, (values & BIT_KNOWN) != 0)
        self.version = self.version + 1 if version is None else int(version)
        mismatch = self.vertices.reshape(-1)[cells] != ((values & BIT_VERTEX) != 0)
        if mismatch.any():
            raise MapError(f"replica out of sync: {int(mismatch.sum())} vertex bits disagree after the delta",
                           field="delta.values")
        return changed

    def snapshot(self) -> dict[str, Any]:
        """The primary state as plain types (msgpack-friendly); near/vertices are rederived."""
        return {
            "format": SNAPSHOT_FORMAT,
            "shape": [self.shape[0], self.shape[1]],
            "resolution_m": self.resolution_m,
            "origin_xy_m": [self.origin_xy_m[0], self.origin_xy_m[1]],
            "yaw_rad": self.yaw_rad,
            "inflation_radius_m": self.inflation_radius_m,
            "unknown_is_obstacle": self.unknown_is_obstacle,
            "version": self.version,
            "occ": zlib.compress(np.packbits(self.occ, axis=None).tobytes(), 6),
            "known": zlib.compress(np.packbits(self.known, axis=None).tobytes(), 6),
        }

    @classmethod
    def from_snapshot(cls, snap: Mapping[str, Any]) -> GridGraph:
        """Rebuild a grid from :meth:`snapshot`; :class:`MapError` names a bad field."""
        try:
            if snap.get("format") != SNAPSHOT_FORMAT:
                raise MapError(f"expected {SNAPSHOT_FORMAT!r}, got {snap.get('format')!r}", field="format")
            rows, cols = (int(v) for v in snap["shape"])
            if rows <= 0 or cols <= 0:
                raise MapError(f"must be positive, got {rows} x {cols}", field="shape")
            arrays = {}
            for name in ("occ", "known"):
                try:
                    raw = zlib.decompress(bytes(snap[name]))
                except zlib.error as exc:
                    raise MapError(f"not zlib data: {exc}", field=name) from exc
                bits = np.unpackbits(np.frombuffer(raw, dtype=np.uint8))
                if bits.size < rows * cols or bits.size - rows * cols >= 8:
                    raise MapError(f"{bits.size} bits for {rows} x {cols} cells", field=name)
                arrays[name] = bits[: rows * cols].astype(bool).reshape(rows, cols)
            ox, oy = (float(v) for v in snap["origin_xy_m"])
            return cls(occ=arrays["occ"], known=arrays["known"], resolution_m=float(snap["resolution_m"]),
                       origin_xy_m=(ox, oy), inflation_radius_m=float(snap["inflation_radius_m"]),
                       unknown_is_obstacle=bool(snap["unknown_is_obstacle"]), version=int(snap["version"]),
                       yaw_rad=float(snap.get("yaw_rad", 0.0)))
        except KeyError as exc:
            raise MapError("missing key", field=str(exc.args[0])) from None
        except (TypeError, ValueError) as exc:
            raise MapError(f"malformed snapshot: {exc}", field="snapshot") from None

    def content_hash(self) -> str:
        """blake2b (128 bit, hex) of the geometry, parameters and state; ``version`` excluded."""
        h = hashlib.blake2b(digest_size=16)
        header = (f"{self.shape[0]}x{self.shape[1]}|{self.resolution_m!r}|{self.origin_xy_m[0]!r},"
                  f"{self.origin_xy_m[1]!r}|{self.inflation_radius_m!r}|{int(self.unknown_is_obstacle)}")
        if self.yaw_rad != 0.0:  # appended, so that an unrotated grid hashes as it always has
            header += f"|{self.yaw_rad!r}"
        h.update(header.encode())
        h.update(np.packbits(self.occ, axis=None).tobytes())
        h.update(np.packbits(self.known, axis=None).tobytes())
        # near and vertices are functions of occ, known and the parameters: not hashed.
        return h.hexdigest()

    def to_occupancy(self) -> OccupancyMap:
        """The evidence as a trinary map (occupied / free / unknown), e.g. to save a snapshot as PGM."""
        data = np.full(self.shape, UNKNOWN, dtype=np.int8)
        data[self.known] = FREE
        data[self.occ] = OCCUPIED
        return OccupancyMap(data=data, resolution_m=self.resolution_m, origin_xy_m=self.origin_xy_m,
                            yaw_rad=self.yaw_rad)


# ----------------------------------------------------------------------------- the grid codec


def encode_grid(grid: GridGraph) -> bytes:
    """The grid's snapshot as msgpack bytes (the blob of a MapSnapshot and of the file on disk)."""
    blob: bytes = msgpack.packb(grid.snapshot(), use_bin_type=True)
    return blob


def decode_grid(blob: bytes) -> GridGraph:
    """Inverse of :func:`encode_grid`."""
    return GridGraph.from_snapshot(msgpack.unpackb(blob, raw=False, strict_map_key=False))

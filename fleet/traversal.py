"""The exact cell traversal Gamma of (13), vectorised over many rays, in two covers.

**Closed cover** (the default): every cell whose *closed* square the closed segment L
touches (a "supercover"). That is a superset of the paper's floor-map definition
``{I(p) : p in L}``, and it is symmetric: the paper's half-open cells would make the
result depend on the direction of travel whenever the segment runs along a grid line.
At lattice-aligned input:

* a segment through a lattice corner touches all four cells around the corner (the two
  it travels between and the two it only grazes at the corner point);
* a segment lying on a grid line touches the cells on both sides of the line;
* an end point on a grid line touches the cells on both sides of that line.

This is the cover for questions of the kind "may anything of this segment lie in a bad
cell" (the planner's line-of-sight test).

**Interior cover** (``inset=d``, ``0 <= d < 1/2`` cells): every cell whose open square,
shrunk by ``d`` on every side, the segment crosses (with ``d = 0``: whose interior it crosses
over a positive length). Corners and edges that the segment only touches are left out: a
segment through a lattice corner crosses just the cells it travels between, a segment on
a grid line crosses no cell along that stretch, and a degenerate segment (a point) crosses
none; with ``d > 0`` also slivers thinner than ``d`` along an edge or at a corner. Also
symmetric (independent of the direction of travel), and a subset of the closed cover.
This is the cover for "this segment was seen to be free" (a LiDAR ray's free pass,
:meth:`fleet.grid.GridGraph.update`): a ray that merely grazes a wall's corner or runs
along its face says nothing about the wall cell, and the simulated caster reports no hit
there.

Algorithm (no Python loop over rays or cells): each ray is swept along its major axis
(the axis of the larger |delta|; one dense pass serves both kinds of ray). For each strip
``[c, c+1]`` of the major axis the segment meets (closed: touches; interior: meets
``(c + d, c + 1 - d)``), its minor coordinate spans ``[lo, hi]`` (linear, so the extremes
are at the ends of the strip's piece, clipped to the segment: ``c`` and ``c + 1``, or
``c + d`` and ``c + 1 - d``), and the cells of the strip are minor indices ``ceil(lo) - 1
.. floor(hi)`` (closed) or ``floor(lo + d) .. ceil(hi - d) - 1`` (interior). With
``|slope| <= 1`` that is at most three (closed) or two (interior) cells per strip, so the
work is dense ``(strips, rays)`` arrays, one pass per candidate cell of a strip.

Precision. Far end points first: a segment with one end in the box ``[-B, cols + B] x [-B,
rows + B]`` (grid units, ``B = max(rows, cols)``) is computed from that end, so its other
end, however far, enters only through the direction ``(da, db)``, scaled by a power of two
(exact) when huge so that no product overflows; a segment with both ends outside the box is
first clipped to it in exact rational arithmetic (a Python loop, but only over such
segments: never a LiDAR ray inside its map) and its clip points rounded to the nearest
float. Then the minor coordinate at a piece's end ``x`` is ``b + ((x - a) * db) / da`` from
that base end ``(a, b)``, and end points are used verbatim. This is **not** exact whenever
the true value is representable (the product and the quotient each round): it is exact
when ``(x - a) * db`` is exact and the true quotient representable, e.g. for end points on
a ``2^-k`` lattice below ``2^m`` grid units with ``m + k <= 25`` (and ``d`` a multiple of
``2^-k``): then every crossing that lies on a lattice line or point is computed exactly,
and every other one is at least ``2^-2k / 2^(m+1)`` away from a line, so lattice input is
decided exactly (tested against a rational oracle on a 1/8 lattice). For other inputs
each crossing carries a rounding error of a few ulp of the box size (about 1e-12 grid units
on a 1000-cell grid), and a segment clipped to the box moves by the rounding of its clip
points (an ulp of ``B``): only a segment passing within that distance of a lattice line or
point (or of a shrunk square) may gain or lose the cell it grazes (tested: the result lies
between the exact covers of squares shrunk and grown by 1e-9, with end points up to 1e307
grid units away). Every floating-point operation on a boundary value is elementwise (no
reduction, no reassociation), so the result does not depend on the layout of the arrays or
on which rays share a batch.

Compiled: the map merge's :func:`traverse_marked_cells_grid_units` is a numba kernel that
does these very operations, ray by ray and strip by strip, so it returns the cells of the
numpy version (kept as :func:`traverse_marked_cells_grid_units_numpy`, the tests' oracle);
the other entry points are numpy. The kernel is cached on disk and loaded by
:func:`warm_up` (the fork server's preload, through :func:`fleet.grid.warm_up`).

Coordinates: world ``(x, y)`` in metres, cell ``(row, col)`` with
``row = floor((y - origin_y) / R)``, ``col = floor((x - origin_x) / R)``, flat index
``row * cols + col``. Cells outside ``shape`` are dropped.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numba
import numpy as np


class Workspace:
    """Scratch buffers for the dense ``(strips, rays)`` arrays of a traversal, kept between calls.

    Each fresh numpy array of a few hundred kB is page-faulted in anew (the allocator hands
    such blocks back to the OS when they are freed): at a merge of ~1000 rays that costs
    more than the arithmetic on them. A caller that traverses often (a grid merging LiDAR
    batches) keeps one and passes it in; arrays returned to the caller never alias it.
    Not thread-safe: one traversal at a time per workspace.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def array(self, name: str, shape: tuple[int, int], dtype: type) -> np.ndarray:
        """An uninitialised ``shape`` array of ``dtype``, reusing the buffer called ``name``."""
        size = shape[0] * shape[1]
        buf = self._buffers.get(name)
        if buf is None or buf.size < size or buf.dtype != dtype:
            buf = np.empty(size, dtype=dtype)
            self._buffers[name] = buf
        return buf[:size].reshape(shape)

    def buffer(self, name: str, min_size: int, dtype: type) -> np.ndarray:
        """The whole 1-D buffer called ``name`` (uninitialised), grown to at least ``min_size`` elements."""
        buf = self._buffers.get(name)
        if buf is None or buf.size < min_size or buf.dtype != dtype:
            buf = np.empty(max(min_size, 2 * (0 if buf is None else buf.size)), dtype=dtype)
            self._buffers[name] = buf
        return buf


def traverse_grid_units(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int], *, inset: float | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`traverse` for segments already in grid units (``(x, y)`` = (col, row) space).

    Returns (ray_index int64[m], flat_cell int64[m]), each (ray, cell) pair once, in an
    unspecified order. ``inset`` (grid units) selects the interior cover of the squares
    shrunk by that much on every side (module docstring); ``None``, the closed cover.
    """
    ray, flat = _traverse(u0, u1, shape, with_ray=True, inset=inset)
    assert ray is not None
    return ray, flat


def traverse_cells_grid_units(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int], *,
                              inset: float | None = None) -> np.ndarray:
    """The flat cells of :func:`traverse_grid_units` without the ray index (a cell touched
    by several rays appears once per ray); cheaper when only the union matters."""
    return _traverse(u0, u1, shape, with_ray=False, inset=inset)[1]


def traverse_marked_cells_grid_units_numpy(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int],
                                           marked: np.ndarray, work: Workspace | None = None, *,
                                           inset: float | None = None) -> np.ndarray:
    """The cells of :func:`traverse_cells_grid_units` that are ``True`` in ``marked``, in numpy:
    the oracle of the compiled :func:`traverse_marked_cells_grid_units` (the same multiset).

    ``marked`` is a flat bool array of ``rows * cols`` cells. Returns flat int64 cells, a
    cell touched by several rays once per ray, in an unspecified order: the same multiset
    as ``flat[marked[flat]]`` with ``flat = traverse_cells_grid_units(u0, u1, shape)``.
    When few touched cells are marked (a map merge needs only the cells a free pass would
    change) this is much cheaper: ``marked`` is looked up densely, strip by strip, and the
    full cell list is never built. ``work`` (optional) keeps the scratch arrays between calls.
    ``inset`` selects the cover as for :func:`traverse_grid_units`.
    """
    marked = np.asarray(marked, dtype=bool).reshape(-1)
    if marked.size != int(shape[0]) * int(shape[1]):
        raise ValueError(f"marked has {marked.size} cells, the grid {shape[0]} x {shape[1]}")
    work = Workspace() if work is None else work
    strips = _strips(u0, u1, shape, work, inset)
    if strips is None:
        return np.zeros(0, dtype=np.int64)
    start, width, s_minor = strips
    hot = work.array("hot", start.shape, np.bool_)
    valid = work.array("valid", start.shape, np.bool_)
    out = [np.zeros(0, dtype=np.int64)]  # widest < 0: no ray touches a cell of the grid
    # Three cells in one strip (closed cover only) need a slope of exactly 1 or a lattice
    # point: skip the third (or second) slab when no strip has one. fmax ignores the NaN of degenerate input.
    widest = float(np.fmax.reduce(width, axis=None, initial=-1.0))
    for o in range(int(min(widest, 2.0)) + 1):
        if o:
            start += s_minor
        # start is garbage where width < o (possibly outside the grid): clip, then mask.
        np.take(marked, start, mode="clip", out=hot)
        hot &= np.greater_equal(width, o, out=valid)
        out.append(start.reshape(-1)[np.flatnonzero(hot)])
    return np.concatenate(out)


def _traverse(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int], with_ray: bool, inset: float | None
              ) -> tuple[np.ndarray | None, np.ndarray]:
    strips = _strips(u0, u1, shape, Workspace(), inset)
    if strips is None:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    start, width, s_minor = strips
    n = start.shape[1]
    rays = []
    flats = []
    for o in range(3):
        if o:
            start += s_minor
        nz = np.flatnonzero(width >= o)
        if with_ray:
            rays.append(nz % n)
        flats.append(start.reshape(-1)[nz])
    flat = np.concatenate(flats)
    return (np.concatenate(rays) if with_ray else None), flat


def _clip_box(shape: tuple[int, int]) -> tuple[float, float, float, float]:
    """The box (x_lo, x_hi, y_lo, y_hi) in grid units outside which segments are clipped."""
    rows, cols = int(shape[0]), int(shape[1])
    b = float(max(rows, cols, 1))
    return -b, cols + b, -b, rows + b


def _clip_exactly(p0: tuple[float, float], p1: tuple[float, float], box: tuple[float, float, float, float]
                  ) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The closed segment p0 -> p1 clipped to the closed ``box`` in exact rational arithmetic,
    its end points rounded to the nearest float (the same orientation); ``None`` if it misses."""
    q0 = (Fraction(p0[0]), Fraction(p0[1]))
    q1 = (Fraction(p1[0]), Fraction(p1[1]))
    bounds = ((Fraction(box[0]), Fraction(box[1])), (Fraction(box[2]), Fraction(box[3])))
    t0, t1 = Fraction(0), Fraction(1)
    for axis in range(2):
        lo, hi = bounds[axis]
        d = q1[axis] - q0[axis]
        if d == 0:
            if not lo <= q0[axis] <= hi:
                return None
            continue
        ta, tb = (lo - q0[axis]) / d, (hi - q0[axis]) / d
        if ta > tb:
            ta, tb = tb, ta
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            return None

    def at(t: Fraction) -> tuple[float, float]:
        return (float(q0[0] + t * (q1[0] - q0[0])), float(q0[1] + t * (q1[1] - q0[1])))

    return at(t0), at(t1)


def _strips(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int], work: Workspace, inset: float | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The cells of each ray's cover (closed, or interior with ``inset``), strip by strip: ``None`` if no
    ray has a cell in the grid, else ``(start, width, s_minor)``.

    ``start`` (int64) and ``width`` (float) are ``(strips, rays)`` arrays in ``work``:
    strip ``j`` of ray ``i`` holds the cells ``start[j, i] + o * s_minor[i]`` for
    ``o = 0 .. width[j, i]`` (at most 2; ``width < 0``: no cell, and ``start`` is then
    meaningless). Strips run along axis 0 so that each per-ray operand broadcasts along
    contiguous rows (with a short trailing axis of strips numpy's inner loops are slow).
    """
    u0 = np.asarray(u0, dtype=np.float64).reshape(-1, 2)
    u1 = np.asarray(u1, dtype=np.float64).reshape(-1, 2)
    if u0.shape != u1.shape:
        raise ValueError(f"origins {u0.shape} and ends {u1.shape} differ in shape")
    if not (np.isfinite(u0).all() and np.isfinite(u1).all()):
        raise ValueError("ray coordinates must be finite")
    rows, cols = int(shape[0]), int(shape[1])
    n = u0.shape[0]
    if n == 0:
        return None
    # Far end points. A segment with an end in the clip box is computed from that end (below);
    # one with both ends outside it is clipped to it exactly first (rare: never a LiDAR ray
    # inside its map, so a Python loop is fine).
    box = _clip_box(shape)
    lo_box = np.array([box[0], box[2]])
    hi_box = np.array([box[1], box[3]])
    out0 = ((u0 < lo_box) | (u0 > hi_box)).any(axis=1)
    out1 = ((u1 < lo_box) | (u1 > hi_box)).any(axis=1)
    both_out = np.flatnonzero(out0 & out1)
    if both_out.size:
        u0 = u0.copy()
        u1 = u1.copy()
        for i in both_out.tolist():
            clipped = _clip_exactly((u0[i, 0], u0[i, 1]), (u1[i, 0], u1[i, 1]), box)
            # A segment that misses the box becomes a point outside the grid (no cell).
            u0[i], u1[i] = clipped if clipped is not None else ((box[0], box[2]), (box[0], box[2]))
        out0[both_out] = False  # type: ignore[index]  # any(axis=1) of a 2-d array is an array
    # Per ray, a = major axis, b = minor axis (|da| >= |db|, so |slope| <= 1).
    xmajor = np.abs(u1[:, 0] - u0[:, 0]) >= np.abs(u1[:, 1] - u0[:, 1])
    a0 = np.where(xmajor, u0[:, 0], u0[:, 1])
    b0 = np.where(xmajor, u0[:, 1], u0[:, 0])
    a1 = np.where(xmajor, u1[:, 0], u1[:, 1])
    b1 = np.where(xmajor, u1[:, 1], u1[:, 0])
    n_major = np.where(xmajor, float(cols), float(rows))
    n_minor = np.where(xmajor, float(rows), float(cols))
    s_major_f = np.where(xmajor, 1.0, float(cols))  # flat-index stride along each axis
    s_minor_f = np.where(xmajor, float(cols), 1.0)
    amin = np.minimum(a0, a1)
    amax = np.maximum(a0, a1)
    da = a1 - a0
    db = b1 - b0
    if inset is not None:
        d = float(inset)
        if not 0.0 <= d < 0.5:
            raise ValueError(f"inset must be in [0, 0.5) cells, got {inset}")
        # Shrunk open strips (c + d, c + 1 - d) meeting (amin, amax): c = floor(amin + d) ..
        # ceil(amax - d) - 1; none for a degenerate segment (da == 0 implies db == 0).
        c_lo = np.clip(np.floor(amin + d), 0.0, n_major)
        c_hi = np.clip(np.ceil(amax - d) - 1.0, -1.0, n_major - 1.0)
        c_hi = np.where(da == 0.0, c_lo - 1.0, c_hi)
    else:
        # Closed strips [c, c+1] touching [amin, amax]: c = ceil(amin) - 1 .. floor(amax),
        # clipped to the grid in float first so that huge coordinates cannot overflow a cast.
        c_lo = np.clip(np.ceil(amin) - 1.0, 0.0, n_major)
        c_hi = np.clip(np.floor(amax), -1.0, n_major - 1.0)
    count = c_hi - c_lo + 1.0  # strips per ray (a whole number, float)
    k = int(count.max(initial=0.0))
    if k <= 0:
        return None
    # The minor coordinate is computed from the segment's end in the clip box (its origin
    # unless only its end lies there), never from a far end: b_base + (xb - a_base) * db / da
    # then has operands no larger than the box. A far end's (da, db) are scaled by the same
    # power of two (exact) so that the product cannot overflow.
    from_end = out0
    a_base = np.where(from_end, a1, a0)
    b_base = np.where(from_end, b1, b0)
    huge = np.abs(da) > 2.0 ** 64
    if huge.any():
        # Only the huge rays: an exponent of 0 leaves the others verbatim (halving them too
        # would flush a subnormal db, and make a ray's cells depend on its batch).
        e = np.where(huge, np.frexp(np.where(huge, da, 1.0))[1], 0)
        da = np.ldexp(da, -e)
        db = np.ldexp(db, -e)
    safe_da = np.where(da == 0.0, 1.0, da)  # da == 0 implies db == 0: b is constant

    def minor_at(xb: np.ndarray) -> np.ndarray:
        """In place: the major coordinates xb (clipped to the segment) -> minor coordinates."""
        # b_base + ((xb - a_base) * db) / da in this order: see the module docstring for when it is exact.
        xb -= a_base
        xb *= db
        xb /= safe_da
        xb += b_base
        return xb

    # The end point u1 is used verbatim where a piece ends at it ((a1 - a0) * db / da need not
    # round back to db). Of the pieces of a ray's strips (j < count), only the first can start
    # at amin and only the last can end at amax; the row is recomputed per ray (the same clip,
    # so the same value).
    last = np.minimum(count, float(k)) - 1.0
    cols_n = np.arange(n)

    # All (strips, rays) arithmetic is in place in `work` (see Workspace for why).
    steps = np.arange(k + 1, dtype=np.float64)[:, None]
    major = np.add(steps, c_lo, out=work.array("major", (k + 1, n), np.float64))  # whole numbers
    if inset is not None:
        # Each strip's piece runs over (c + d, c + 1 - d) clipped to the segment; the open
        # cells of minor index floor(lo + d) .. ceil(hi - d) - 1, shrunk by d, meet it.
        ya = np.add(major[:k], d, out=work.array("ya", (k, n), np.float64))
        np.maximum(ya, amin, out=ya)
        np.minimum(ya, amax, out=ya)
        yb = np.add(major[1:], -d, out=work.array("yb", (k + 1, n), np.float64)[:k])
        np.maximum(yb, amin, out=yb)
        np.minimum(yb, amax, out=yb)
        first_at_end = ya[0] == a1
        last_row = np.maximum(last, 0.0).astype(np.int64)
        last_at_end = yb[last_row, cols_n] == a1
        minor_at(ya)
        minor_at(yb)
        ya[0, first_at_end] = b1[first_at_end]
        yb[last_row[last_at_end], cols_n[last_at_end]] = b1[last_at_end]
        r_lo = np.minimum(ya, yb, out=work.array("r_lo", (k, n), np.float64))
        r_hi = np.maximum(ya, yb, out=work.array("r_hi", (k, n), np.float64))
        r_lo += d
        np.floor(r_lo, out=r_lo)
        r_hi -= d
        np.ceil(r_hi, out=r_hi)
        r_hi -= 1.0
        tmp = ya  # spent: reuse its memory
    else:
        # Strip boundaries j = 0..k (shared by neighbouring strips), clipped to the segment.
        yb = np.maximum(major, amin, out=work.array("yb", (k + 1, n), np.float64))
        np.minimum(yb, amax, out=yb)  # the boundary's major coordinate xb, then its minor one
        # Boundary 0 starts the first piece, boundary `count` ends the last.
        first_at_end = yb[0] == a1
        last_row = (last + 1.0).astype(np.int64)
        last_at_end = yb[last_row, cols_n] == a1
        minor_at(yb)
        yb[0, first_at_end] = b1[first_at_end]
        yb[last_row[last_at_end], cols_n[last_at_end]] = b1[last_at_end]
        # Closed cells of minor index ceil(lo) - 1 .. floor(hi) touch the strip's piece.
        r_lo = np.minimum(yb[:-1], yb[1:], out=work.array("r_lo", (k, n), np.float64))
        r_hi = np.maximum(yb[:-1], yb[1:], out=work.array("r_hi", (k, n), np.float64))
        np.ceil(r_lo, out=r_lo)
        r_lo -= 1.0
        np.floor(r_hi, out=r_hi)
        tmp = yb[:k]  # yb is spent: reuse its memory
    np.maximum(r_lo, 0.0, out=r_lo)
    np.minimum(r_hi, n_minor - 1.0, out=r_hi)
    # No cell in the strips beyond the segment (j >= count): r_hi <= (count - j) * big - 1,
    # which is >= n_minor - 1 for j < count and <= -1 (below r_lo >= 0) for j >= count.
    big = float(max(rows, cols, 1))
    np.subtract(count * big - 1.0, steps[:k] * big, out=tmp)
    np.minimum(r_hi, tmp, out=r_hi)
    # Flat index of cell (major, r_lo): exact whole numbers in float, then cast.
    start_f = major[:k]
    start_f *= s_major_f
    np.multiply(r_lo, s_minor_f, out=tmp)
    start_f += tmp
    start = work.array("start", (k, n), np.int64)
    np.copyto(start, start_f, casting="unsafe")
    # At most three cells per strip (|slope| <= 1): r_lo + o for o = 0 .. r_hi - r_lo.
    width = r_hi
    width -= r_lo
    return start, width, s_minor_f.astype(np.int64)


def traverse(origins: np.ndarray, ends: np.ndarray, origin_xy: tuple[float, float] | np.ndarray,
             resolution: float, shape: tuple[int, int], *, ordered: bool = False, inset: float | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """Gamma (13) of every segment ``origins[i] -> ends[i]`` (world metres), clipped to the grid.

    ``origin_xy`` (m) is the lower-left corner of cell (0, 0), ``resolution`` (m) the cell
    side, ``shape`` = (rows, cols). Returns ``(ray_index int64[m], flat_cell int64[m])``:
    each touched in-grid (ray, cell) pair once. With ``ordered=True`` the pairs are sorted
    by ray, then by flat cell; otherwise the order is unspecified. ``inset`` (cells, >= 0)
    selects the interior cover of the squares shrunk by that much instead of the closed one.
    """
    origin = np.asarray(origin_xy, dtype=np.float64).reshape(1, 2)
    u0 = (np.asarray(origins, dtype=np.float64).reshape(-1, 2) - origin) / float(resolution)
    u1 = (np.asarray(ends, dtype=np.float64).reshape(-1, 2) - origin) / float(resolution)
    ray, flat = traverse_grid_units(u0, u1, shape, inset=inset)
    if ordered and ray.size:
        order = np.lexsort((flat, ray))
        ray, flat = ray[order], flat[order]
    return ray, flat


# ----------------------------------------------------------------------------- compiled kernels
#
# The merge's traversal in numba: one loop over rays and their strips, with the very
# floating-point operations of :func:`_strips` on the same operands, in the same order (no
# fastmath, no reassociation), so that it returns the numpy version's cells exactly
# (tests/fleet/test_traversal.py checks both against each other). Compiled once per machine
# and cached on disk (``fleet/__pycache__``); :func:`warm_up` loads them.


@numba.njit(cache=True, nogil=True, error_model="numpy")  # IEEE division: no zero-divisor checks
def _marked_cover_kernel(u0: np.ndarray, u1: np.ndarray, rows: int, cols: int, inset: float,
                         marked: np.ndarray, out: np.ndarray) -> int:  # pragma: no cover - compiled
    """The marked cells of each segment's cover (``inset < 0``: closed; else interior, shrunk by ``inset``).

    Per ray and strip, the operations of :func:`_strips` on the same operands. Writes the
    cells to ``out`` and returns how many there are (if more than ``out.size``, only the
    first ``out.size`` are written: call again with a larger ``out``); -1 if a coordinate is
    not finite, -2 if a segment has both ends outside the clip box (the caller clips those
    exactly and calls again). The caller's buffer, not one grown here: an array variable
    reassigned in the loop costs reference counting at every step (and seconds of compile).
    """
    n = u0.shape[0]
    box = float(max(rows, cols, 1))
    x_lo = -box
    x_hi = cols + box
    y_lo = -box
    y_hi = rows + box
    far = False
    for i in range(n):
        x0 = u0[i, 0]
        y0 = u0[i, 1]
        x1 = u1[i, 0]
        y1 = u1[i, 1]
        if not (math.isfinite(x0) and math.isfinite(y0) and math.isfinite(x1) and math.isfinite(y1)):
            return -1
        if ((x0 < x_lo or x0 > x_hi or y0 < y_lo or y0 > y_hi)
                and (x1 < x_lo or x1 > x_hi or y1 < y_lo or y1 > y_hi)):
            far = True
    if far:
        return -2
    interior = inset >= 0.0
    d = inset
    off_a = d if interior else 0.0
    off_b = -d if interior else -0.0
    cap = out.size
    m = 0
    for i in range(n):
        x0 = u0[i, 0]
        y0 = u0[i, 1]
        x1 = u1[i, 0]
        y1 = u1[i, 1]
        if abs(x1 - x0) >= abs(y1 - y0):  # a = major axis, b = minor axis
            a0, b0, a1, b1 = x0, y0, x1, y1
            n_major = float(cols)
            n_minor = float(rows)
            s_major = 1
            s_minor = cols
        else:
            a0, b0, a1, b1 = y0, x0, y1, x1
            n_major = float(rows)
            n_minor = float(cols)
            s_major = cols
            s_minor = 1
        amin = min(a0, a1)
        amax = max(a0, a1)
        da = a1 - a0
        db = b1 - b0
        if interior:
            c_lo = min(max(np.floor(amin + d), 0.0), n_major)
            c_hi = min(max(np.ceil(amax - d) - 1.0, -1.0), n_major - 1.0)
            if da == 0.0:
                c_hi = c_lo - 1.0
        else:
            c_lo = min(max(np.ceil(amin) - 1.0, 0.0), n_major)
            c_hi = min(max(np.floor(amax), -1.0), n_major - 1.0)
        count = c_hi - c_lo + 1.0
        if not count >= 1.0:
            continue
        # From the end in the box (the origin unless only the end is there); a huge (da, db)
        # scaled by a power of two.
        if x0 < x_lo or x0 > x_hi or y0 < y_lo or y0 > y_hi:
            a_base = a1
            b_base = b1
        else:
            a_base = a0
            b_base = b0
        if abs(da) > 2.0 ** 64:
            e = math.frexp(da)[1]
            da = math.ldexp(da, -e)
            db = math.ldexp(db, -e)
        safe_da = 1.0 if da == 0.0 else da
        n_strips = int(count)
        for j in range(n_strips):
            major = float(j) + c_lo
            # The strip's piece, clipped to the segment: closed [c, c + 1], interior
            # (c + d, c + 1 - d) (adding off_a = +0.0 and off_b = -0.0 leaves a value as it is).
            ya = min(max(major + off_a, amin), amax)
            yb = min(max((float(j + 1) + c_lo) + off_b, amin), amax)
            if j == 0 and ya == a1:
                ya = b1
            else:
                ya = (((ya - a_base) * db) / safe_da) + b_base
            if j == n_strips - 1 and yb == a1:
                yb = b1
            else:
                yb = (((yb - a_base) * db) / safe_da) + b_base
            if interior:
                r_lo = np.floor(min(ya, yb) + d)
                r_hi = np.ceil(max(ya, yb) - d) - 1.0
            else:
                r_lo = np.ceil(min(ya, yb)) - 1.0
                r_hi = np.floor(max(ya, yb))
            if r_lo < 0.0:
                r_lo = 0.0
            if r_hi > n_minor - 1.0:
                r_hi = n_minor - 1.0
            width = r_hi - r_lo
            if not width >= 0.0:  # also NaN
                continue
            start = int(major) * s_major + int(r_lo) * s_minor
            for o in range(3):
                if width >= o:
                    cell = start + o * s_minor
                    if marked[cell]:
                        if m < cap:
                            out[m] = cell
                        m += 1
    return m


def traverse_marked_cells_grid_units(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int],
                                     marked: np.ndarray, work: Workspace | None = None, *,
                                     inset: float | None = None) -> np.ndarray:
    """The cells of :func:`traverse_cells_grid_units` that are ``True`` in ``marked``, compiled.

    ``u0``, ``u1`` (n, 2): segment ends in grid units, ``(x, y)`` = (col, row); ``marked``: a
    flat bool array of ``rows * cols`` cells. Returns flat int64 cells, a cell touched by
    several rays once per ray, in an unspecified order: the same multiset as
    ``flat[marked[flat]]`` with ``flat = traverse_cells_grid_units(u0, u1, shape)`` and as
    :func:`traverse_marked_cells_grid_units_numpy` (its oracle). ``inset`` (cells) selects
    the cover as for :func:`traverse_grid_units`. A map merge needs only the cells a free
    pass would change, so the full cell list is never built. ``work`` (optional) keeps the
    output buffer between calls.
    """
    marked = np.ascontiguousarray(marked, dtype=np.bool_).reshape(-1)
    rows, cols = int(shape[0]), int(shape[1])
    if marked.size != rows * cols:
        raise ValueError(f"marked has {marked.size} cells, the grid {shape[0]} x {shape[1]}")
    u0 = np.ascontiguousarray(u0, dtype=np.float64).reshape(-1, 2)
    u1 = np.ascontiguousarray(u1, dtype=np.float64).reshape(-1, 2)
    if u0.shape != u1.shape:
        raise ValueError(f"origins {u0.shape} and ends {u1.shape} differ in shape")
    if inset is None:
        d = -1.0
    else:
        d = float(inset)
        if not 0.0 <= d < 0.5:
            raise ValueError(f"inset must be in [0, 0.5) cells, got {inset}")
    work = Workspace() if work is None else work
    out = work.buffer("cells", 1024, np.int64)
    m = _marked_cover_kernel(u0, u1, rows, cols, d, marked, out)
    if m == -1:
        raise ValueError("ray coordinates must be finite")
    if m == -2:  # rare (never a LiDAR ray inside its map): clip exactly, as _strips does
        box = _clip_box(shape)
        lo_box = np.array([box[0], box[2]])
        hi_box = np.array([box[1], box[3]])
        far = ((u0 < lo_box) | (u0 > hi_box)).any(axis=1) & ((u1 < lo_box) | (u1 > hi_box)).any(axis=1)
        u0 = u0.copy()
        u1 = u1.copy()
        for i in np.flatnonzero(far).tolist():
            clipped = _clip_exactly((u0[i, 0], u0[i, 1]), (u1[i, 0], u1[i, 1]), box)
            # A segment that misses the box becomes a point outside the grid (no cell).
            u0[i], u1[i] = clipped if clipped is not None else ((box[0], box[2]), (box[0], box[2]))
        m = _marked_cover_kernel(u0, u1, rows, cols, d, marked, out)
        assert m >= 0  # the clipped ends lie in the box
    if m > out.size:  # more cells than the buffer holds: once more, with room for all
        out = work.buffer("cells", m, np.int64)
        m = _marked_cover_kernel(u0, u1, rows, cols, d, marked, out)
    return out[:m].copy()


def warm_up() -> None:
    """Compile the kernels, or load them from numba's on-disk cache (``__pycache__`` beside this file).

    Called once by the fork server before it forks the fleet's processes, so that no child
    compiles; the argument types are exactly those of :func:`traverse_marked_cells_grid_units`.
    """
    ends = np.zeros((1, 2))
    _marked_cover_kernel(ends, ends, 1, 1, -1.0, np.zeros(1, dtype=np.bool_), np.zeros(1, dtype=np.int64))

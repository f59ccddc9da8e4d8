"""The exact cell traversal Gamma of (13), vectorised over many rays.

Gamma(L) is taken as **every cell whose closed square the closed segment L touches**
(a "supercover"). That is a superset of the paper's floor-map definition
``{I(p) : p in L}``, and it is symmetric: the paper's half-open cells would make the
result depend on the direction of travel whenever the segment runs along a grid line.
Consequences, all of measure zero for real LiDAR data but exact for lattice-aligned input:

* a segment through a lattice corner touches all four cells around the corner (the two
  it travels between and the two it only grazes at the corner point);
* a segment lying on a grid line touches the cells on both sides of the line;
* an end point on a grid line touches the cells on both sides of that line.

Algorithm (no Python loop over rays or cells): each ray is swept along its major axis
(the axis of the larger |delta|; one dense pass serves both kinds of ray). For each closed strip ``[c, c+1]`` of the major axis the
segment meets, its minor coordinate spans ``[lo, hi]`` (linear, so the extremes are at the
clipped strip ends), and the closed cells it touches in that strip are minor indices
``ceil(lo) - 1 .. floor(hi)``. With ``|slope| <= 1`` that is at most three cells per strip,
so the work is dense ``(strips, rays)`` arrays, one pass per candidate cell of a strip.
The minor coordinate at a strip boundary is computed as ``b0 + ((c - a0) * db) / da``
so that, for inputs with few significant bits (integers, dyadic fractions), lattice
crossings are computed exactly and corners are detected exactly; the end points are used
verbatim. Every floating-point operation on a boundary value is elementwise (no
reduction, no reassociation), so the result does not depend on the layout of the arrays
or on which rays share a batch.

Coordinates: world ``(x, y)`` in metres, cell ``(row, col)`` with
``row = floor((y - origin_y) / R)``, ``col = floor((x - origin_x) / R)``, flat index
``row * cols + col``. Cells outside ``shape`` are dropped.
"""

from __future__ import annotations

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


def traverse_grid_units(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int]
                        ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`traverse` for segments already in grid units (``(x, y)`` = (col, row) space).

    Returns (ray_index int64[m], flat_cell int64[m]), each (ray, cell) pair once, in an
    unspecified order.
    """
    ray, flat = _traverse(u0, u1, shape, with_ray=True)
    assert ray is not None
    return ray, flat


def traverse_cells_grid_units(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The flat cells of :func:`traverse_grid_units` without the ray index (a cell touched
    by several rays appears once per ray); cheaper when only the union matters."""
    return _traverse(u0, u1, shape, with_ray=False)[1]


def traverse_marked_cells_grid_units(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int],
                                     marked: np.ndarray, work: Workspace | None = None) -> np.ndarray:
    """The cells of :func:`traverse_cells_grid_units` that are ``True`` in ``marked``.

    ``marked`` is a flat bool array of ``rows * cols`` cells. Returns flat int64 cells, a
    cell touched by several rays once per ray, in an unspecified order: the same multiset
    as ``flat[marked[flat]]`` with ``flat = traverse_cells_grid_units(u0, u1, shape)``.
    When few touched cells are marked (a map merge needs only the cells a free pass would
    change) this is much cheaper: ``marked`` is looked up densely, strip by strip, and the
    full cell list is never built. ``work`` (optional) keeps the scratch arrays between calls.
    """
    marked = np.asarray(marked, dtype=bool).reshape(-1)
    if marked.size != int(shape[0]) * int(shape[1]):
        raise ValueError(f"marked has {marked.size} cells, the grid {shape[0]} x {shape[1]}")
    work = Workspace() if work is None else work
    strips = _strips(u0, u1, shape, work)
    if strips is None:
        return np.zeros(0, dtype=np.int64)
    start, width, s_minor = strips
    hot = work.array("hot", start.shape, np.bool_)
    valid = work.array("valid", start.shape, np.bool_)
    out = [np.zeros(0, dtype=np.int64)]  # widest < 0: no ray touches a cell of the grid
    # Three cells in one strip need a slope of exactly 1 or a lattice point: skip the third
    # (or second) slab when no strip has one. fmax ignores the NaN of degenerate input.
    widest = float(np.fmax.reduce(width, axis=None, initial=-1.0))
    for o in range(int(min(widest, 2.0)) + 1):
        if o:
            start += s_minor
        # start is garbage where width < o (possibly outside the grid): clip, then mask.
        np.take(marked, start, mode="clip", out=hot)
        hot &= np.greater_equal(width, o, out=valid)
        out.append(start.reshape(-1)[np.flatnonzero(hot)])
    return np.concatenate(out)


def _traverse(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int], with_ray: bool
              ) -> tuple[np.ndarray | None, np.ndarray]:
    strips = _strips(u0, u1, shape, Workspace())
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


def _strips(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int], work: Workspace
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The cells each ray touches, strip by strip: ``None`` if no ray touches the grid, else
    ``(start, width, s_minor)``.

    ``start`` (int64) and ``width`` (float) are ``(strips, rays)`` arrays in ``work``:
    strip ``j`` of ray ``i`` touches the cells ``start[j, i] + o * s_minor[i]`` for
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
    # Closed strips [c, c+1] touching [amin, amax]: c = ceil(amin) - 1 .. floor(amax),
    # clipped to the grid in float first so that huge coordinates cannot overflow a cast.
    c_lo = np.clip(np.ceil(amin) - 1.0, 0.0, n_major)
    c_hi = np.clip(np.floor(amax), -1.0, n_major - 1.0)
    count = c_hi - c_lo + 1.0  # strips per ray (a whole number, float)
    k = int(count.max(initial=0.0))
    if k <= 0:
        return None
    # Strip boundaries j = 0..k (shared by neighbouring strips), clipped to the segment.
    # All (strips, rays) arithmetic is in place in `work` (see Workspace for why).
    steps = np.arange(k + 1, dtype=np.float64)[:, None]
    major = np.add(steps, c_lo, out=work.array("major", (k + 1, n), np.float64))  # whole numbers
    yb = np.maximum(major, amin, out=work.array("yb", (k + 1, n), np.float64))
    np.minimum(yb, amax, out=yb)  # the boundary's major coordinate xb, then its minor one:
    da = a1 - a0
    safe_da = np.where(da == 0.0, 1.0, da)  # da == 0 implies db == 0: b is constant
    db = b1 - b0
    # b0 + ((xb - a0) * db) / da in this order: exact whenever the true value is representable.
    yb -= a0
    yb *= db
    yb /= safe_da
    yb += b0
    # The far end point verbatim ((a1 - a0) * db / da need not round back to db). It can
    # only sit at boundary 0 (a1 = amin) or at boundary `count` (a1 = amax); xb there is
    # recomputed per ray (the same clip as above, so the same value).
    last = np.minimum(count, float(k))
    at_first = np.minimum(np.maximum(c_lo, amin), amax) == a1
    yb[0, at_first] = b1[at_first]
    at_last = np.minimum(np.maximum(c_lo + last, amin), amax) == a1
    yb[last[at_last].astype(np.int64), np.flatnonzero(at_last)] = b1[at_last]
    # Closed cells of minor index ceil(lo) - 1 .. floor(hi) touch the strip's piece.
    r_lo = np.minimum(yb[:-1], yb[1:], out=work.array("r_lo", (k, n), np.float64))
    r_hi = np.maximum(yb[:-1], yb[1:], out=work.array("r_hi", (k, n), np.float64))
    np.ceil(r_lo, out=r_lo)
    r_lo -= 1.0
    np.maximum(r_lo, 0.0, out=r_lo)
    np.floor(r_hi, out=r_hi)
    np.minimum(r_hi, n_minor - 1.0, out=r_hi)
    # No cell in the strips beyond the segment (j >= count): r_hi <= (count - j) * big - 1,
    # which is >= n_minor - 1 for j < count and <= -1 (below r_lo >= 0) for j >= count.
    big = float(max(rows, cols, 1))
    tmp = yb[:k]  # yb is spent: reuse its memory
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
             resolution: float, shape: tuple[int, int], *, ordered: bool = False
             ) -> tuple[np.ndarray, np.ndarray]:
    """Gamma (13) of every segment ``origins[i] -> ends[i]`` (world metres), clipped to the grid.

    ``origin_xy`` (m) is the lower-left corner of cell (0, 0), ``resolution`` (m) the cell
    side, ``shape`` = (rows, cols). Returns ``(ray_index int64[m], flat_cell int64[m])``:
    each touched in-grid (ray, cell) pair once. With ``ordered=True`` the pairs are sorted
    by ray, then by flat cell; otherwise the order is unspecified.
    """
    origin = np.asarray(origin_xy, dtype=np.float64).reshape(1, 2)
    u0 = (np.asarray(origins, dtype=np.float64).reshape(-1, 2) - origin) / float(resolution)
    u1 = (np.asarray(ends, dtype=np.float64).reshape(-1, 2) - origin) / float(resolution)
    ray, flat = traverse_grid_units(u0, u1, shape)
    if ordered and ray.size:
        order = np.lexsort((flat, ray))
        ray, flat = ray[order], flat[order]
    return ray, flat

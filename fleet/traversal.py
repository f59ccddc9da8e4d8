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
(the axis of the larger |delta|). For each closed strip ``[c, c+1]`` of the major axis the
segment meets, its minor coordinate spans ``[lo, hi]`` (linear, so the extremes are at the
clipped strip ends), and the closed cells it touches in that strip are minor indices
``ceil(lo) - 1 .. floor(hi)``. With ``|slope| <= 1`` that is at most three cells per strip,
so the work is a dense ``(rays, strips, 3)`` array. The minor coordinate at a strip
boundary is computed as ``b0 + ((c - a0) * db) / da`` so that, for inputs with few
significant bits (integers, dyadic fractions), lattice crossings are computed exactly and
corners are detected exactly; the end points are used verbatim.

Coordinates: world ``(x, y)`` in metres, cell ``(row, col)`` with
``row = floor((y - origin_y) / R)``, ``col = floor((x - origin_x) / R)``, flat index
``row * cols + col``. Cells outside ``shape`` are dropped.
"""

from __future__ import annotations

import numpy as np


def _sweep(a0: np.ndarray, b0: np.ndarray, a1: np.ndarray, b1: np.ndarray,
           n_major: int, n_minor: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells touched by segments whose major axis is ``a`` (|da| >= |db|), in grid units.

    Returns (ray, major index, minor index), each int64[m].
    """
    n = a0.shape[0]
    empty = np.zeros(0, dtype=np.int64)
    if n == 0:
        return empty, empty, empty
    amin = np.minimum(a0, a1)
    amax = np.maximum(a0, a1)
    # Closed strips [c, c+1] touching [amin, amax]: c = ceil(amin) - 1 .. floor(amax).
    # Clip in float first so that huge coordinates cannot overflow the integer cast.
    c_lo = np.clip(np.ceil(amin) - 1.0, 0.0, float(n_major)).astype(np.int64)
    c_hi = np.clip(np.floor(amax), -1.0, float(n_major - 1)).astype(np.int64)
    count = c_hi - c_lo + 1
    k = int(count.max(initial=0))
    if k <= 0:
        return empty, empty, empty
    steps = np.arange(k, dtype=np.int64)
    c = c_lo[:, None] + steps[None, :]
    valid = steps[None, :] < count[:, None]
    cf = c.astype(np.float64)
    xa = np.maximum(cf, amin[:, None])
    xb = np.minimum(cf + 1.0, amax[:, None])

    da = a1 - a0
    db = b1 - b0
    degenerate = da == 0.0  # then db == 0 too (major axis), so b is constant
    safe_da = np.where(degenerate, 1.0, da)[:, None]

    def minor_at(x: np.ndarray) -> np.ndarray:
        val = b0[:, None] + ((x - a0[:, None]) * db[:, None]) / safe_da
        val = np.where(degenerate[:, None], b0[:, None], val)
        # End points verbatim: (a1 - a0) * db / da need not round back to db exactly.
        val = np.where(x == a1[:, None], b1[:, None], val)
        return np.where(x == a0[:, None], b0[:, None], val)

    ya = minor_at(xa)
    yb = minor_at(xb)
    lo = np.minimum(ya, yb)
    hi = np.maximum(ya, yb)
    r0 = np.ceil(lo) - 1.0
    r_hi = np.floor(hi)
    r = r0[:, :, None] + np.arange(3, dtype=np.float64)[None, None, :]
    keep = valid[:, :, None] & (r <= r_hi[:, :, None]) & (r >= 0.0) & (r < float(n_minor))
    ray = np.broadcast_to(np.arange(n, dtype=np.int64)[:, None, None], r.shape)[keep]
    major = np.broadcast_to(c[:, :, None], r.shape)[keep]
    minor = r[keep].astype(np.int64)
    return ray, major, minor


def traverse_grid_units(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int]
                        ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`traverse` for segments already in grid units (``(x, y)`` = (col, row) space).

    Returns (ray_index int64[m], flat_cell int64[m]), each (ray, cell) pair once, grouped
    by axis class (order otherwise unspecified).
    """
    u0 = np.asarray(u0, dtype=np.float64).reshape(-1, 2)
    u1 = np.asarray(u1, dtype=np.float64).reshape(-1, 2)
    if u0.shape != u1.shape:
        raise ValueError(f"origins {u0.shape} and ends {u1.shape} differ in shape")
    if not (np.isfinite(u0).all() and np.isfinite(u1).all()):
        raise ValueError("ray coordinates must be finite")
    rows, cols = int(shape[0]), int(shape[1])
    x0, y0, x1, y1 = u0[:, 0], u0[:, 1], u1[:, 0], u1[:, 1]
    xmajor = np.abs(x1 - x0) >= np.abs(y1 - y0)
    ix = np.flatnonzero(xmajor)
    iy = np.flatnonzero(~xmajor)
    rx, cx, ry_ = _sweep(x0[ix], y0[ix], x1[ix], y1[ix], cols, rows)  # major = col
    ry, ry_major, cy = _sweep(y0[iy], x0[iy], y1[iy], x1[iy], rows, cols)  # major = row
    ray = np.concatenate([ix[rx], iy[ry]])
    flat = np.concatenate([ry_ * cols + cx, ry_major * cols + cy])
    return ray, flat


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

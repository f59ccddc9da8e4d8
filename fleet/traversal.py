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


def _traverse(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int], with_ray: bool
              ) -> tuple[np.ndarray | None, np.ndarray]:
    u0 = np.asarray(u0, dtype=np.float64).reshape(-1, 2)
    u1 = np.asarray(u1, dtype=np.float64).reshape(-1, 2)
    if u0.shape != u1.shape:
        raise ValueError(f"origins {u0.shape} and ends {u1.shape} differ in shape")
    if not (np.isfinite(u0).all() and np.isfinite(u1).all()):
        raise ValueError("ray coordinates must be finite")
    rows, cols = int(shape[0]), int(shape[1])
    n = u0.shape[0]
    empty = np.zeros(0, dtype=np.int64)
    if n == 0:
        return empty, empty
    # Per ray, a = major axis, b = minor axis (|da| >= |db|, so |slope| <= 1).
    xmajor = np.abs(u1[:, 0] - u0[:, 0]) >= np.abs(u1[:, 1] - u0[:, 1])
    a0 = np.where(xmajor, u0[:, 0], u0[:, 1])
    b0 = np.where(xmajor, u0[:, 1], u0[:, 0])
    a1 = np.where(xmajor, u1[:, 0], u1[:, 1])
    b1 = np.where(xmajor, u1[:, 1], u1[:, 0])
    n_major = np.where(xmajor, cols, rows)
    n_minor = np.where(xmajor, rows, cols)
    s_major = np.where(xmajor, 1.0, float(cols))  # flat-index stride along each axis
    s_minor_f = np.where(xmajor, float(cols), 1.0)
    s_minor = s_minor_f.astype(np.int64)
    amin = np.minimum(a0, a1)
    amax = np.maximum(a0, a1)
    # Closed strips [c, c+1] touching [amin, amax]: c = ceil(amin) - 1 .. floor(amax),
    # clipped to the grid in float first so that huge coordinates cannot overflow a cast.
    c_lo = np.clip(np.ceil(amin) - 1.0, 0.0, n_major)
    c_hi = np.clip(np.floor(amax), -1.0, n_major - 1.0)
    count = (c_hi - c_lo + 1.0).astype(np.int64)
    k = int(count.max(initial=0))
    if k <= 0:
        return empty, empty
    # Strip boundaries j = 0..k (shared by neighbouring strips), clipped to the segment.
    # In-place arithmetic below: at a few hundred rays numpy's cost is mostly allocation.
    steps = np.arange(k + 1, dtype=np.float64)
    xb = np.add.outer(c_lo, steps)
    np.maximum(xb, amin[:, None], out=xb)
    np.minimum(xb, amax[:, None], out=xb)
    da = a1 - a0
    safe_da = np.where(da == 0.0, 1.0, da)  # da == 0 implies db == 0: b is constant
    db = b1 - b0
    # b0 + ((x - a0) * db) / da in this order: exact whenever the true value is representable.
    yb = xb - a0[:, None]
    yb *= db[:, None]
    yb /= safe_da[:, None]
    yb += b0[:, None]
    # The far end point verbatim ((a1 - a0) * db / da need not round back to db). It can
    # only sit at boundary 0 (a1 = amin) or at boundary `count` (a1 = amax).
    idx = np.arange(n)
    for pos in (np.zeros(n, dtype=np.int64), np.minimum(count, k)):
        at_end = xb[idx, pos] == a1
        yb[idx[at_end], pos[at_end]] = b1[at_end]
    # Closed cells of minor index ceil(lo) - 1 .. floor(hi) touch the strip's piece.
    r_lo = np.minimum(yb[:, :-1], yb[:, 1:])
    r_hi = np.maximum(yb[:, :-1], yb[:, 1:])
    np.ceil(r_lo, out=r_lo)
    r_lo -= 1.0
    np.maximum(r_lo, 0.0, out=r_lo)
    np.floor(r_hi, out=r_hi)
    np.minimum(r_hi, (n_minor - 1.0)[:, None], out=r_hi)
    r_hi[steps[None, :k] >= count[:, None]] = -1.0  # strips beyond the segment
    start_f = np.add.outer(c_lo, steps[:k])
    start_f *= s_major[:, None]
    start_f += r_lo * s_minor_f[:, None]
    start = start_f.astype(np.int64).reshape(-1)
    # At most three cells per strip (|slope| <= 1): candidates r_lo + o for o = 0, 1, 2,
    # one slab per o (a trailing axis of 3 would vectorise badly).
    rays = []
    flats = []
    step = np.repeat(s_minor, k)
    for o in range(3):
        if o:
            r_lo += 1.0
            start += step
        nz = np.flatnonzero(r_lo <= r_hi)
        if with_ray:
            rays.append(nz // k)
        flats.append(start[nz])
    flat = np.concatenate(flats)
    return (np.concatenate(rays) if with_ray else None), flat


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

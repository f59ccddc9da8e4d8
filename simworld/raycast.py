"""The simulated 2-D LiDAR: vectorised ray casting against the world's ground truth.

Three kinds of target, each cast for all rays at once (no Python loop over rays):

- the static solid raster (walls from the map) by exact grid traversal: a ray meets the
  cells it enters at its crossings of the vertical and horizontal cell boundaries, so the
  first solid cell is found from the crossing parameters alone, without sorting them (the
  cell entered is decided ``CORNER_NUDGE_CELLS`` past the crossing, so that a ray through a
  lattice corner enters the cell diagonally beyond it, whichever way it travels);
- circles (other robots as disks of the footprint radius, disks, walkers) analytically;
- axis-aligned boxes by the slab test.

The nearest hit wins. Conventions of the scan (REP 117): ranges (m) are float32 with
Gaussian noise, clipped to [range_min, range_max]; ``+inf`` where nothing lies within
range_max; ``-inf`` where the first thing on the ray is nearer than range_min (the beam is
blocked but the sensor cannot measure it; an LDS-01 reports 0 there). ``-inf`` must never
be read as "free up to range_max": whatever is there is close, and it hides the ray's
far part.

Also here: the solid raster built from an occupancy map, and its merge into few
axis-aligned rectangles for the physics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from scipy.ndimage import distance_transform_cdt

from fleet.errors import MapError

#: Occupancy values of :class:`fleet.mapio.OccupancyMap`.
FREE = 0
OCCUPIED = 100
UNKNOWN = -1

#: A direction component smaller than this counts as zero (no crossings on that axis).
_TINY = 1e-12
#: Stands for "never" in crossing parameters (finite, so that products stay finite).
_FAR = 1e30
#: The largest raster side (cells, with the caster's padding) the grid cast takes.
_MAX_SIDE = 2**14
#: The cell a crossing enters is decided this far (cells) past the crossing along the other
#: axis's direction of travel. A crossing exactly at a lattice corner (a ray from a lattice
#: corner at 45 degrees) enters the cell diagonally beyond it, but floor of the other
#: coordinate names the cell above or to the right, which a ray travelling down or left never
#: enters: the ray then passed through a solid corner cell unseen. 2^-11 cells is above the
#: float32 error of the crossings (about 1e-4 cells) and below the map's free-pass inset
#: (fleet.grid.FREE_INSET_CELLS, 2^-8), so a ray that passes a solid corner this close and
#: reports no hit frees no cell there.
CORNER_NUDGE_CELLS = 2.0 ** -11


@dataclass(frozen=True)
class SolidRaster:
    """Solid cells (bool, rows x cols, row 0 at the bottom) with their grid geometry (m).

    The raster's axes are turned by ``yaw_rad`` (counter-clockwise) about ``origin_xy_m``, the
    world position of cell (0, 0)'s lower-left corner, as a rotated map's cells are.
    """

    solid: np.ndarray
    resolution_m: float
    origin_xy_m: tuple[float, float]
    yaw_rad: float = 0.0

    def aligned(self, x: Any, y: Any) -> tuple[Any, Any]:
        """World points -> the frame turned by -yaw about the origin, where the cells are axis-aligned.

        The identity (the same floats) when yaw is 0.
        """
        if self.yaw_rad == 0.0:
            return x, y
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        dx, dy = x - self.origin_xy_m[0], y - self.origin_xy_m[1]
        return self.origin_xy_m[0] + c * dx + s * dy, self.origin_xy_m[1] + c * dy - s * dx

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.solid.shape[0]), int(self.solid.shape[1]))

    def is_solid_at(self, xy: np.ndarray) -> np.ndarray:
        """Whether the points ``xy`` (..., 2) lie in solid cells; outside the raster counts as not."""
        xy = np.asarray(xy, dtype=np.float64)
        finite = np.isfinite(xy[..., 0]) & np.isfinite(xy[..., 1])
        ax, ay = self.aligned(xy[..., 0], xy[..., 1])
        gx = np.where(finite, (ax - self.origin_xy_m[0]) / self.resolution_m, -1.0)
        gy = np.where(finite, (ay - self.origin_xy_m[1]) / self.resolution_m, -1.0)
        rows, cols = self.shape
        # Compare before converting, so that far points cannot overflow the integer cast.
        inside = (gx >= 0) & (gx < cols) & (gy >= 0) & (gy < rows)
        col = np.where(inside, gx, 0.0).astype(np.int64)
        row = np.where(inside, gy, 0.0).astype(np.int64)
        out = np.zeros(row.shape, dtype=bool)
        out[inside] = self.solid[row[inside], col[inside]]
        return out


def solid_cells(occupancy: Any, unknown_is_open: bool) -> np.ndarray:
    """Cells that are solid in the world: occupied, and unknown unless ``unknown_is_open``.

    ``occupancy`` is any object with an int8 ``data`` (rows, cols) in the
    :class:`fleet.mapio.OccupancyMap` convention; values in (0, 100] count as occupied.
    """
    data = np.asarray(occupancy.data)
    solid = data > FREE
    if not unknown_is_open:
        solid |= data < 0
    return solid


def world_raster(occupancy: Any, unknown_is_open: bool) -> SolidRaster:
    """The world's solid raster: the map's solid cells inside a one-cell solid frame.

    The frame stands for the edge of the world, so that nothing leaves the map (nor does a
    ray): the map says nothing about what lies beyond it.
    """
    solid = np.pad(solid_cells(occupancy, unknown_is_open), 1, mode="constant", constant_values=True)
    res = float(occupancy.resolution_m)
    ox, oy = occupancy.origin_xy_m
    yaw = float(getattr(occupancy, "yaw_rad", 0.0))
    if yaw == 0.0:
        return SolidRaster(solid=solid, resolution_m=res, origin_xy_m=(float(ox) - res, float(oy) - res))
    # The frame's corner, one cell down and left of the map's along the map's own axes.
    c, s = math.cos(yaw), math.sin(yaw)
    corner = (float(ox) - res * (c - s), float(oy) - res * (s + c))
    return SolidRaster(solid=solid, resolution_m=res, origin_xy_m=corner, yaw_rad=yaw)


def merge_rectangles(solid: np.ndarray) -> np.ndarray:
    """Cover the solid cells by few axis-aligned rectangles (exact cover, no overlap).

    Greedy: each row's maximal runs of solid cells, then a run continues the rectangle of
    the row below when that row has a run with exactly the same columns. Returns int64
    (m, 4) rows ``(row0, col0, row1, col1)``, half-open cell index ranges.
    """
    solid = np.asarray(solid, dtype=bool)
    rows = solid.shape[0]
    padded = np.zeros((rows, solid.shape[1] + 2), dtype=np.int8)
    padded[:, 1:-1] = solid
    edges = np.diff(padded, axis=1)
    out: list[tuple[int, int, int, int]] = []
    open_runs: dict[tuple[int, int], int] = {}
    for r in range(rows):
        starts = np.flatnonzero(edges[r] == 1).tolist()
        ends = np.flatnonzero(edges[r] == -1).tolist()
        still_open: dict[tuple[int, int], int] = {}
        for run in zip(starts, ends):
            still_open[run] = open_runs.pop(run, r)
        for (c0, c1), r0 in open_runs.items():
            out.append((r0, c0, r, c1))
        open_runs = still_open
    for (c0, c1), r0 in open_runs.items():
        out.append((r0, c0, rows, c1))
    out.sort()
    return np.array(out, dtype=np.int64).reshape(-1, 4)


def rasterise_rectangles(rects: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The number of rectangles covering each cell (int32, ``shape``): the inverse of the merge."""
    counts = np.zeros(shape, dtype=np.int32)
    for r0, c0, r1, c1 in np.asarray(rects, dtype=np.int64):
        counts[r0:r1, c0:c1] += 1
    return counts


def ray_directions(theta: float, n_rays: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (cos, sin) of the rays at bearings l * 2 pi / n from heading ``theta`` (rad)."""
    bearings = theta + np.arange(n_rays, dtype=np.float64) * (2.0 * math.pi / n_rays)
    return np.cos(bearings), np.sin(bearings)


@numba.njit(cache=True, nogil=True)
def _grid_cast_kernel(solid: np.ndarray, free_cells: np.ndarray, gx: float, gy: float, res: float, pad: int,
                      n_k: int, max_range: float, cos: np.ndarray, sin: np.ndarray,
                      out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Per ray, walk the crossings of both families in order of their parameter; stop at the first solid cell.

    The cell a crossing enters is computed with the float32 operations of the dense cast
    (``tests/simworld/raycast_reference.py``), on the same float32 operands, and its
    parameter with the same float64 formula, so the first hit is the dense cast's bit for
    bit: the first hit in order of the parameter is the smaller of the two families' first
    hits. ``gx``, ``gy`` are the origin in cells (inside the raster, in a free cell);
    ``pad`` is the padding the dense cast adds around the raster (its float32 operands
    carry it).

    Open space is skipped: ``free_cells`` holds each cell's chessboard distance d to the
    nearest solid cell (cells nearer than d are free). From a crossing that names a cell
    with d >= 5, every crossing within (d - 4) R further along the ray names a free cell
    (the ray moves at most d - 4 cells on either axis; the crossing's cell and the next
    one's are each within a cell of where the ray is, and the float32 rounding of either
    moves it by at most one more), so both families jump past them. Only free crossings
    are skipped: the first hit, and so the result, is unchanged.
    """
    rows, cols = solid.shape
    t_cap = np.float32(max_range + 2.0 * res)
    cx0 = math.floor(gx)
    cy0 = math.floor(gy)
    for j in range(cos.shape[0]):
        c = cos[j]
        s = sin[j]
        # The other axis's start, nudged against its direction of travel (CORNER_NUDGE_CELLS).
        g_other_x = np.float32((gy + pad) - (CORNER_NUDGE_CELLS if s < 0.0 else 0.0))  # the x family's is y
        g_other_y = np.float32((gx + pad) - (CORNER_NUDGE_CELLS if c < 0.0 else 0.0))
        # The x family: crossings of vertical lines; main axis x, other axis y.
        moving_x = abs(c) > _TINY
        pos_x = c > 0
        if moving_x:
            first_x = ((cx0 + 1 - gx) if pos_x else (gx - cx0)) * res / abs(c)
            step_x = res / abs(c)
        else:
            first_x = _FAR
            step_x = _FAR
        f32_x = np.float32(first_x)
        s32_x = np.float32(step_x)
        o32_x = np.float32(s / res)
        sgn_x = 1 if pos_x else -1
        # The y family: crossings of horizontal lines; main axis y, other axis x.
        moving_y = abs(s) > _TINY
        pos_y = s > 0
        if moving_y:
            first_y = ((cy0 + 1 - gy) if pos_y else (gy - cy0)) * res / abs(s)
            step_y = res / abs(s)
        else:
            first_y = _FAR
            step_y = _FAR
        f32_y = np.float32(first_y)
        s32_y = np.float32(step_y)
        o32_y = np.float32(c / res)
        sgn_y = 1 if pos_y else -1

        best = np.inf
        kx = 0
        ky = 0
        tx = first_x
        ty = first_y
        while kx < n_k or ky < n_k:
            if kx < n_k and (tx <= ty or ky >= n_k):
                if tx > max_range:
                    break
                t32 = np.float32(kx) * s32_x + f32_x
                t32 = min(t32, t_cap)
                other = np.int32(t32 * o32_x + g_other_x) - pad
                main = cx0 + sgn_x * (kx + 1)
                inside = 0 <= other < rows and 0 <= main < cols
                if inside and solid[other, main]:
                    best = tx
                    break
                t_now = tx
                kx += 1
                tx = first_x + step_x * kx
                d = free_cells[other, main] if inside else 0
            else:
                if ty > max_range:
                    break
                t32 = np.float32(ky) * s32_y + f32_y
                t32 = min(t32, t_cap)
                other = np.int32(t32 * o32_y + g_other_y) - pad
                main = cy0 + sgn_y * (ky + 1)
                inside = 0 <= other < cols and 0 <= main < rows
                if inside and solid[main, other]:
                    best = ty
                    break
                t_now = ty
                ky += 1
                ty = first_y + step_y * ky
                d = free_cells[main, other] if inside else 0
            if d >= 5:
                # Jump both families to their last crossing before t_now + (d - 4) R (one
                # short, against rounding): everything skipped is nearer, hence free.
                t_skip = t_now + (d - 4) * res
                if moving_x:
                    jump = math.ceil((t_skip - first_x) / step_x) - 1
                    if jump > kx:
                        kx = jump
                        tx = first_x + step_x * kx
                if moving_y:
                    jump = math.ceil((t_skip - first_y) / step_y) - 1
                    if jump > ky:
                        ky = jump
                        ty = first_y + step_y * ky
        out[j] = best


@numba.njit(cache=True, nogil=True)
def _circles_kernel(x: float, y: float, cos: np.ndarray, sin: np.ndarray, centers: np.ndarray, radii: np.ndarray,
                    out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Per ray, the nearest root over the circles: the float64 operations of the numpy cast, in its order."""
    m = centers.shape[0]
    for j in range(cos.shape[0]):
        c = cos[j]
        s = sin[j]
        best = np.inf
        for i in range(m):
            dx = centers[i, 0] - x
            dy = centers[i, 1] - y
            r = radii[i]
            c2 = dx * dx + dy * dy - r * r
            if c2 < 0.0:
                best = 0.0
                break
            b = c * dx
            b += s * dy
            disc = b * b
            disc -= c2
            # Outside a circle (c2 >= 0) its near root is >= 0 exactly when b >= 0.
            if b >= 0.0 and disc >= 0.0:
                t = b - math.sqrt(disc)
                best = min(best, t)
        out[j] = best


def warm_up() -> None:
    """Compile the kernels, or load them from numba's on-disk cache (``__pycache__`` beside this file).

    Called once by the fork server before it forks the fleet's processes, so that no child
    compiles; the argument types are exactly those of :meth:`GridCaster.cast` and
    :func:`cast_circles` (a call with other types would compile another specialisation).
    """
    cos = np.ones(1)
    sin = np.zeros(1)
    out = np.empty(1)
    _grid_cast_kernel(np.zeros((2, 2), dtype=bool), np.zeros((2, 2), dtype=np.int32), 0.5, 0.5, 1.0, 4, 2, 1.0, cos,
                      sin, out)
    _circles_kernel(0.0, 0.0, cos, sin, np.zeros((1, 2)), np.ones(1), out)


class GridCaster:
    """Exact first-hit distances (m) of rays against a :class:`SolidRaster`.

    Each ray meets the cells it enters at its crossings k = 0, 1, ... of the vertical lines
    (the "x family") and of the horizontal ones (the "y family"). A compiled kernel walks
    each ray's crossings of both families in order (Amanatides and Woo's traversal) and
    stops at the first solid cell; the cell a crossing enters is computed in float32
    exactly as the plain dense cast over all steps computes it (the same operations on the
    same values), so the result is bit-for-bit that of the dense cast, which the tests keep
    as the oracle (``tests/simworld/raycast_reference.py``, with the numpy staged cast this
    kernel replaced).
    """

    def __init__(self, raster: SolidRaster, max_range_m: float) -> None:
        self._raster = raster
        self._rows, self._cols = raster.shape
        self._res = float(raster.resolution_m)
        self.max_range_m = float(max_range_m)
        # A ray of length L crosses at most L / R + 1 boundaries of each family.
        self._n_k = int(math.ceil(self.max_range_m / self._res)) + 2
        # The dense cast pads the raster by this many free cells; its float32 operands
        # (the origin's other-axis coordinate) carry the padding, so the kernel does too.
        self._pad = self._n_k + 2
        # Cell coordinates (with the padding) are float32 in the dense cast; up to 2**14 a
        # side they are exact to 2**-10 of a cell, past that a ray may name the wrong cell.
        if max(self._rows, self._cols) + 2 * self._pad > _MAX_SIDE:
            raise MapError(f"the map is {self._rows} x {self._cols} cells; the simulated LiDAR computes cell "
                           f"coordinates in float32 and takes at most {_MAX_SIDE} a side (with {self._pad} cells of "
                           "padding): use a coarser resolution", field="map")
        self._solid = np.ascontiguousarray(raster.solid, dtype=bool)
        if self._solid.any():
            free = distance_transform_cdt(~self._solid, metric="chessboard")
        else:
            free = np.full(self._solid.shape, self._rows + self._cols)
        self._free_cells = np.ascontiguousarray(free, dtype=np.int32)

    def cast(self, x: float, y: float, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
        """Distance (m) along each unit ray from (x, y) to the first solid cell; inf beyond max range.

        A ray that starts in a solid cell hits at 0. Points outside the raster count as free
        (the world raster carries a solid frame, so a ray from inside never gets there).
        (x, y) and the directions are in the world frame; a rotated raster turns them into
        its own (distances do not change).
        """
        yaw = self._raster.yaw_rad
        if yaw != 0.0:
            x, y = self._raster.aligned(x, y)
            c, s = math.cos(yaw), math.sin(yaw)
            cos, sin = cos * c + sin * s, sin * c - cos * s
        res = self._res
        n = cos.shape[0]
        gx = (x - self._raster.origin_xy_m[0]) / res
        gy = (y - self._raster.origin_xy_m[1]) / res
        if not (0.0 <= gx < self._cols and 0.0 <= gy < self._rows):
            return self._cast_outside(x, y, cos, sin)
        if self._solid[math.floor(gy), math.floor(gx)]:
            return np.zeros(n)
        out = np.empty(n)
        _grid_cast_kernel(self._solid, self._free_cells, float(gx), float(gy), res, self._pad, self._n_k,
                          self.max_range_m,
                          np.ascontiguousarray(cos, dtype=np.float64), np.ascontiguousarray(sin, dtype=np.float64),
                          out)
        return out

    def _cast_outside(self, x: float, y: float, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
        """The slow path for an origin outside the raster: dense exact crossings with bounds checks."""
        res = self._res
        rows, cols = self._rows, self._cols
        solid = self._raster.solid
        # Only boundaries within max range of the origin can be crossed by a ray of that length.
        n_k = int(math.ceil(self.max_range_m / res)) + 2
        best = np.full(cos.shape[0], np.inf)
        for d, dn in ((cos, 0), (sin, 1)):
            g0 = ((x, y)[dn] - self._raster.origin_xy_m[dn]) / res
            b = np.floor(g0) + np.arange(-n_k, n_k + 1)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (b[None, :] - g0) * res / d[:, None]
            t = np.where(np.isfinite(t) & (t >= 0.0) & (t <= self.max_range_m), t, np.nan)
            # Entered cell: the point just past the crossing.
            px = x + cos[:, None] * t + np.where(dn == 0, np.sign(cos)[:, None] * 1e-9, 0.0)
            py = y + sin[:, None] * t + np.where(dn == 1, np.sign(sin)[:, None] * 1e-9, 0.0)
            col = np.floor((np.nan_to_num(px, nan=-1e9) - self._raster.origin_xy_m[0]) / res)
            row = np.floor((np.nan_to_num(py, nan=-1e9) - self._raster.origin_xy_m[1]) / res)
            ok = ~np.isnan(t) & (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
            ri = np.where(ok, row, 0).astype(np.int64)
            ci = np.where(ok, col, 0).astype(np.int64)
            hit = ok & solid[ri, ci]
            np.minimum(best, np.where(hit, t, np.inf).min(axis=1), out=best)
        return best


def cast_circles(x: float, y: float, cos: np.ndarray, sin: np.ndarray, centers: np.ndarray,
                 radii: np.ndarray) -> np.ndarray:
    """Distance (m) along each unit ray from (x, y) to the nearest circle; inf if none; 0 if inside one."""
    n = cos.shape[0]
    centers = np.ascontiguousarray(centers, dtype=np.float64).reshape(-1, 2)
    if centers.shape[0] == 0:
        return np.full(n, np.inf)
    out = np.empty(n)
    _circles_kernel(float(x), float(y), np.ascontiguousarray(cos, dtype=np.float64),
                    np.ascontiguousarray(sin, dtype=np.float64), centers,
                    np.ascontiguousarray(radii, dtype=np.float64).reshape(-1), out)
    return out


def cast_boxes(x: float, y: float, cos: np.ndarray, sin: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance (m) along each unit ray from (x, y) to the nearest axis-aligned box [lo, hi]; 0 if inside one."""
    n = cos.shape[0]
    lo = np.asarray(lo, dtype=np.float64).reshape(-1, 2)
    hi = np.asarray(hi, dtype=np.float64).reshape(-1, 2)
    if lo.shape[0] == 0:
        return np.full(n, np.inf)
    # A zero component becomes a tiny one of the same sign: the slab is then either
    # crossed at a huge parameter or never, which is the limit the formula needs.
    cs = np.where(np.abs(cos) > _TINY, cos, np.copysign(_TINY, cos))
    sn = np.where(np.abs(sin) > _TINY, sin, np.copysign(_TINY, sin))
    ix = (1.0 / cs)[:, None]
    iy = (1.0 / sn)[:, None]
    tx1 = (lo[None, :, 0] - x) * ix
    tx2 = (hi[None, :, 0] - x) * ix
    ty1 = (lo[None, :, 1] - y) * iy
    ty2 = (hi[None, :, 1] - y) * iy
    t_near = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
    t_far = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
    t_near = np.maximum(t_near, 0.0)
    nearest: np.ndarray = np.where(t_far >= t_near, t_near, np.inf).min(axis=1)
    return nearest


class Lidar:
    """A 2-D LiDAR at the robot's centre: ``n_rays`` bearings l * 2 pi / n from the heading."""

    def __init__(self, raster: SolidRaster, n_rays: int, range_min_m: float, range_max_m: float, noise_std_m: float,
                 too_close_value: float = -math.inf) -> None:
        self.n_rays = int(n_rays)
        self.range_min_m = float(range_min_m)
        self.range_max_m = float(range_max_m)
        self.noise_std_m = float(noise_std_m)
        #: What a ray whose first hit is nearer than range_min reports (REP 117: -inf).
        self.too_close_value = float(too_close_value)
        self._grid = GridCaster(raster, range_max_m)
        self._offsets = np.arange(self.n_rays, dtype=np.float64) * (2.0 * math.pi / self.n_rays)

    @property
    def angle_increment_rad(self) -> float:
        return 2.0 * math.pi / self.n_rays

    def true_distances(self, x: float, y: float, theta: float, circles_xy: np.ndarray, circles_r: np.ndarray,
                       boxes_lo: np.ndarray, boxes_hi: np.ndarray) -> np.ndarray:
        """Noise-free distance (m, float64) to the first thing on each ray; inf beyond range_max."""
        bearings = theta + self._offsets
        cos = np.cos(bearings)
        sin = np.sin(bearings)
        t = self._grid.cast(x, y, cos, sin)
        np.minimum(t, cast_circles(x, y, cos, sin, circles_xy, circles_r), out=t)
        np.minimum(t, cast_boxes(x, y, cos, sin, boxes_lo, boxes_hi), out=t)
        t[t > self.range_max_m] = np.inf
        return t

    def ranges_from_distances(self, t: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Turn true distances into a scan (float32): noise, clipping, +inf / too-close value.

        One normal deviate is drawn per ray on every call (hit or not), so the generator
        advances the same way whatever the scene.
        """
        noise = rng.standard_normal(t.shape[0]) * self.noise_std_m if rng is not None and self.noise_std_m > 0 else 0.0
        hit = np.isfinite(t)
        near = hit & (t < self.range_min_m)
        out = np.where(hit, np.clip(t + noise, self.range_min_m, self.range_max_m), np.inf)
        out[near] = self.too_close_value
        return out.astype(np.float32)

    def scan(self, x: float, y: float, theta: float, circles_xy: np.ndarray, circles_r: np.ndarray,
             boxes_lo: np.ndarray, boxes_hi: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """One scan (float32 ranges, m) from pose (x, y, theta); see the module doc for conventions."""
        t = self.true_distances(x, y, theta, circles_xy, circles_r, boxes_lo, boxes_hi)
        return self.ranges_from_distances(t, rng)

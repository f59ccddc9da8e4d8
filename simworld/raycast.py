"""The simulated 2-D LiDAR: vectorised ray casting against the world's ground truth.

Three kinds of target, each cast for all rays at once (no Python loop over rays):

- the static solid raster (walls from the map) by exact grid traversal: a ray meets the
  cells it enters at its crossings of the vertical and horizontal cell boundaries, so the
  first solid cell is found from the crossing parameters alone, without sorting them;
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

import numpy as np

from fleet.errors import MapError

#: Occupancy values of :class:`fleet.mapio.OccupancyMap`.
FREE = 0
OCCUPIED = 100
UNKNOWN = -1

#: A direction component smaller than this counts as zero (no crossings on that axis).
_TINY = 1e-12
#: Stands for "never" in crossing parameters (finite, so that products stay finite).
_FAR = 1e30


@dataclass(frozen=True)
class SolidRaster:
    """Solid cells (bool, rows x cols, row 0 at the bottom) with their grid geometry (m)."""

    solid: np.ndarray
    resolution_m: float
    origin_xy_m: tuple[float, float]

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.solid.shape[0]), int(self.solid.shape[1]))

    def is_solid_at(self, xy: np.ndarray) -> np.ndarray:
        """Whether the points ``xy`` (..., 2) lie in solid cells; outside the raster counts as not."""
        xy = np.asarray(xy, dtype=np.float64)
        finite = np.isfinite(xy[..., 0]) & np.isfinite(xy[..., 1])
        gx = np.where(finite, (xy[..., 0] - self.origin_xy_m[0]) / self.resolution_m, -1.0)
        gy = np.where(finite, (xy[..., 1] - self.origin_xy_m[1]) / self.resolution_m, -1.0)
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
    return SolidRaster(solid=solid, resolution_m=res, origin_xy_m=(float(ox) - res, float(oy) - res))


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


class GridCaster:
    """Exact first-hit distances (m) of rays against a :class:`SolidRaster`.

    Each ray meets the cells it enters at its crossings k = 0, 1, ... of the vertical lines
    (the "x family") and of the horizontal ones (the "y family"). Both families of all rays
    are cast together, as 2 n "half-rays", in a (steps, half-rays) array. The cell a crossing
    enters is computed in float32 exactly as a plain dense cast over all steps would (the same
    operations on the same values, element by element), so the result is bit-for-bit that of
    the dense cast; the work is cut in two ways:

    - the raster is stored four times (as is, mirrored, transposed, transposed and mirrored),
      so that for every half-ray the cell index is ``other * S + base + k``: one formula for
      both families and both signs, with no per-element sign or axis products;
    - the near crossings (k < ``split``) are cast for all half-rays first; the far ones only
      for half-rays with no hit yet whose earliest far crossing lies within range and before
      the best hit so far of either family (the rest cannot change the result).
    """

    def __init__(self, raster: SolidRaster, max_range_m: float, split: int = 30) -> None:
        self._raster = raster
        self._rows, self._cols = raster.shape
        self._res = float(raster.resolution_m)
        self.max_range_m = float(max_range_m)
        # A ray of length L crosses at most L / R + 1 boundaries of each family.
        self._n_k = int(math.ceil(self.max_range_m / self._res)) + 2
        bounds = [0] + ([split] if 0 < split < self._n_k else []) + [self._n_k]
        self._stages = list(zip(bounds[:-1], bounds[1:]))
        # Pad with free cells so that every cell an in-range crossing from inside the raster
        # names lies in the padded square; crossings beyond range are clipped into the array
        # (their cells do not matter: a hit there is beyond range anyway).
        self._pad = self._n_k + 2
        side = max(self._rows, self._cols) + 2 * self._pad
        if 4 * side * side >= 2**31 - 16 * side * side:
            raise MapError(f"the map is {self._rows} x {self._cols} cells; the simulated LiDAR indexes cells with "
                           "int32 and takes at most about 10 000 a side: use a coarser resolution", field="map")
        square = np.zeros((side, side), dtype=bool)
        square[self._pad:self._pad + self._rows, self._pad:self._pad + self._cols] = raster.solid
        self._side = side
        self._solid4 = np.concatenate([square.ravel(), square[:, ::-1].ravel(), square.T.ravel(),
                                       square.T[:, ::-1].ravel()])
        # Beyond this parameter (m) a crossing is out of range whatever float32 rounding does.
        self._t_cap = np.float32(self.max_range_m + 2.0 * self._res)
        self._k_width = -1
        self._k_f32 = np.zeros((self._n_k, 0), dtype=np.float32)
        self._k_i32 = np.zeros((self._n_k, 0), dtype=np.int32)

    def _steps(self, width: int) -> tuple[np.ndarray, np.ndarray]:
        """k as contiguous (n_k, width) float32 and int32 arrays (cheaper operands than broadcasts)."""
        if width != self._k_width:
            k = np.arange(self._n_k, dtype=np.float32)[:, None]
            self._k_f32 = np.ascontiguousarray(np.broadcast_to(k, (self._n_k, width)))
            self._k_i32 = self._k_f32.astype(np.int32)
            self._k_width = width
        return self._k_f32, self._k_i32

    def cast(self, x: float, y: float, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
        """Distance (m) along each unit ray from (x, y) to the first solid cell; inf beyond max range.

        A ray that starts in a solid cell hits at 0. Points outside the raster count as free
        (the world raster carries a solid frame, so a ray from inside never gets there).
        """
        res = self._res
        n = cos.shape[0]
        gx = (x - self._raster.origin_xy_m[0]) / res
        gy = (y - self._raster.origin_xy_m[1]) / res
        if not (0.0 <= gx < self._cols and 0.0 <= gy < self._rows):
            return self._cast_outside(x, y, cos, sin)
        cx0 = math.floor(gx)
        cy0 = math.floor(gy)
        if self._raster.solid[cy0, cx0]:
            return np.zeros(n)
        m = 2 * n
        p, side = self._pad, self._side
        # Half-ray j < n is ray j's x family (main axis x, other axis y); j >= n its y family.
        d_main = np.concatenate([cos, sin])
        a_main = np.abs(d_main)
        moving = a_main > _TINY
        positive = d_main > 0
        safe = np.where(moving, a_main, 1.0)
        # Parameter (m) of the first boundary crossed on the main axis, then one cell per step.
        first = np.empty(m)
        first[:n] = np.where(positive[:n], cx0 + 1 - gx, gx - cx0)
        first[n:] = np.where(positive[n:], cy0 + 1 - gy, gy - cy0)
        first *= res
        first /= safe
        first = np.where(moving, first, _FAR)
        step = np.where(moving, res / safe, _FAR)
        # The float32 operands of the dense cast. Capping step and first at t_cap changes only
        # crossings already beyond t_cap (which the dense cast clamps; they are out of range).
        step32 = np.minimum(step.astype(np.float32), self._t_cap)
        first32 = np.minimum(first.astype(np.float32), self._t_cap)
        other_per_m = np.empty(m, dtype=np.float32)
        other_per_m[:n] = sin / res
        other_per_m[n:] = cos / res
        # Offset by the padding so that every in-range index is >= 0 and truncation is floor.
        other0 = np.empty(m, dtype=np.float32)
        other0[:n] = gy + p
        other0[n:] = gx + p
        # Start of the main axis in the copy of the raster where it runs along +k:
        # as is (x, +), mirrored (x, -), transposed (y, +), transposed and mirrored (y, -).
        cells = side * side
        base = np.empty(m, dtype=np.int32)
        base[:n] = np.where(positive[:n], cx0 + p + 1, cells + side - cx0 - p)
        base[n:] = np.where(positive[n:], 2 * cells + cy0 + p + 1, 3 * cells + side - cy0 - p)

        k_f32, k_i32 = self._steps(m)
        hit_t = np.full(m, np.inf)
        best = np.full(n, np.inf)
        open_ = np.ones(m, dtype=bool)
        for k0, k1 in self._stages:
            if k0 == 0:
                rows: np.ndarray | slice = slice(None)
                width = m
            else:
                # A later crossing comes no earlier than first + step * k0 (t_hit is monotone
                # in k), so it can only matter where that is within range and below the best
                # hit of either family so far (which also drops the half-rays that have hit).
                bound = first + step * k0
                open_ &= bound <= self.max_range_m
                open_[:n] &= bound[:n] < best
                open_[n:] &= bound[n:] < best
                rows = np.flatnonzero(open_)
                width = rows.size
                if width == 0:
                    break
            t = k_f32[k0:k1, :width] * step32[rows]
            t += first32[rows]
            t *= other_per_m[rows]
            t += other0[rows]
            index = t.astype(np.int32)
            index *= np.int32(side)
            index += base[rows]
            index += k_i32[k0:k1, :width]
            hit = self._solid4.take(index, mode="clip")
            cols = np.flatnonzero(hit.any(axis=0))
            if cols.size == 0:
                continue
            k_hit = hit[:, cols].argmax(axis=0) + k0
            j = cols if k0 == 0 else np.asarray(rows)[cols]
            hit_t[j] = first[j] + step[j] * k_hit
            best = np.minimum(hit_t[:n], hit_t[n:])
        best[best > self.max_range_m] = np.inf
        return best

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
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    if centers.shape[0] == 0:
        return np.full(n, np.inf)
    # (circles, rays) arrays: per-circle values broadcast along contiguous rows of rays, and
    # the work done in place (the arrays are small; the cost is in the number of passes).
    dx = (centers[:, 0] - x)[:, None]
    dy = (centers[:, 1] - y)[:, None]
    c2 = dx * dx + dy * dy - np.asarray(radii, dtype=np.float64)[:, None] ** 2
    b = cos * dx
    b += sin * dy
    disc = b * b
    disc -= c2
    inside = c2 < 0.0
    # Outside a circle (c2 >= 0) its near root is >= 0 exactly when b >= 0.
    valid = b >= 0.0
    valid |= inside
    valid &= disc >= 0.0
    np.maximum(disc, 0.0, out=disc)
    np.sqrt(disc, out=disc)
    t = np.subtract(b, disc, out=b)
    t[inside[:, 0]] = 0.0
    t[~valid] = np.inf
    nearest: np.ndarray = t.min(axis=0)
    return nearest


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

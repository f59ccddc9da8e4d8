"""The numpy casts that :mod:`simworld.raycast` ran before its compiled kernels, kept as oracles.

- :class:`DenseGridCaster`: the plain dense grid cast. It computes every crossing of both
  axis families for every ray, one (rays, steps) float32 array per family, and takes the
  first solid cell of each.
- :class:`StagedGridCaster`: the numpy staged cast (bit-for-bit the dense one) that
  ``GridCaster.cast`` was until its numba kernel.
- :func:`cast_circles_numpy`: the numpy circle cast that ``cast_circles`` was.

The differential tests check that the kernels return exactly (bit for bit) what these
return, and ``benchmarks/bench_world.py`` times them as the baselines.
"""

from __future__ import annotations

import math

import numpy as np

from simworld.raycast import CORNER_NUDGE_CELLS, GridCaster, SolidRaster

_TINY = 1e-12
_FAR = 1e30


class DenseGridCaster:
    """Exact first-hit distances (m) of rays against a raster; every step of every ray."""

    def __init__(self, raster: SolidRaster, max_range_m: float) -> None:
        self._raster = raster
        self._rows, self._cols = raster.shape
        self._res = float(raster.resolution_m)
        self.max_range_m = float(max_range_m)
        n_k = int(math.ceil(self.max_range_m / self._res)) + 2
        self._k = np.arange(n_k, dtype=np.float32)
        self._k1 = np.arange(1, n_k + 1, dtype=np.int32)
        self._pad = n_k + 2
        padded = np.pad(np.ascontiguousarray(raster.solid, dtype=bool), self._pad, mode="constant",
                        constant_values=False)
        self._stride = int(padded.shape[1])
        self._solid_flat = padded.ravel()

    def cast(self, x: float, y: float, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
        """Origins inside the raster only (outside, GridCaster has its own path)."""
        res = self._res
        n = cos.shape[0]
        gx = (x - self._raster.origin_xy_m[0]) / res
        gy = (y - self._raster.origin_xy_m[1]) / res
        assert 0.0 <= gx < self._cols and 0.0 <= gy < self._rows
        cx0 = math.floor(gx)
        cy0 = math.floor(gy)
        p = self._pad
        if self._solid_flat[(cy0 + p) * self._stride + cx0 + p]:
            return np.zeros(n)
        best = np.full(n, np.inf)
        t_cap = np.float32(self.max_range_m + 2.0 * res)
        for along_x in (True, False):
            d_main = cos if along_x else sin
            d_other = sin if along_x else cos
            g_main = gx if along_x else gy
            g_other = (gy if along_x else gx) + p
            c_main = cx0 if along_x else cy0
            moving = np.abs(d_main) > _TINY
            positive = d_main > 0
            safe = np.abs(np.where(moving, d_main, 1.0))
            first = np.where(moving, np.where(positive, c_main + 1 - g_main, g_main - c_main) * res / safe, _FAR)
            step = np.where(moving, res / safe, _FAR)
            t = self._k[None, :] * step.astype(np.float32)[:, None]
            t += first.astype(np.float32)[:, None]
            np.minimum(t, t_cap, out=t)
            t *= (d_other / res).astype(np.float32)[:, None]
            t += (g_other - np.where(d_other < 0.0, CORNER_NUDGE_CELLS, 0.0)).astype(np.float32)[:, None]
            other = t.astype(np.int32)
            main = np.where(positive, 1, -1).astype(np.int32)[:, None] * self._k1[None, :]
            main += np.int32(c_main + p)
            if along_x:
                other *= np.int32(self._stride)
                other += main
            else:
                main *= np.int32(self._stride)
                other += main
            hit = self._solid_flat.take(other)
            first_hit = hit.argmax(axis=1)
            any_hit = hit[np.arange(n), first_hit]
            t_hit = np.where(any_hit, first + step * first_hit, np.inf)
            np.minimum(best, t_hit, out=best)
        best[best > self.max_range_m] = np.inf
        return best


class StagedGridCaster(GridCaster):
    """The numpy staged cast that :class:`simworld.raycast.GridCaster` ran before its compiled kernel.

    Kept only as an oracle and as the benchmark's baseline; what follows is its original text.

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
        super().__init__(raster, max_range_m)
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
        # Nudged against the other axis's direction of travel (see CORNER_NUDGE_CELLS).
        other0 = np.empty(m, dtype=np.float32)
        other0[:n] = (gy + p) - np.where(sin < 0.0, CORNER_NUDGE_CELLS, 0.0)
        other0[n:] = (gx + p) - np.where(cos < 0.0, CORNER_NUDGE_CELLS, 0.0)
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


def cast_circles_numpy(x: float, y: float, cos: np.ndarray, sin: np.ndarray, centers: np.ndarray,
                 radii: np.ndarray) -> np.ndarray:
    """The numpy cast of :func:`simworld.raycast.cast_circles` before its kernel (the oracle).

    Distance (m) along each unit ray from (x, y) to the nearest circle; inf if none; 0 if inside one."""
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
    return t.min(axis=0)

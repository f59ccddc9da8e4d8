"""The dense grid cast of :class:`simworld.raycast.GridCaster` as it was before the staged cast.

Kept only as an oracle: the differential tests check that ``GridCaster.cast`` returns exactly
(bit for bit) what this returns, and ``benchmarks/bench_world.py`` times it as the baseline.
It computes every crossing of both axis families for every ray, one (rays, steps) float32
array per family, and takes the first solid cell of each.
"""

from __future__ import annotations

import math

import numpy as np

from simworld.raycast import CORNER_NUDGE_CELLS, SolidRaster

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

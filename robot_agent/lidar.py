"""LiDAR geometry on the robot: world-frame rays (6), neighbour exclusion (15), safety stop.

Pure numpy, no loop over rays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Rays:
    """World-frame rays of one scan.

    ``ends[l]`` is where ray l's free part stops (m); ``hit[l]`` is true when it stops on an
    obstacle within rho_max. A no-return ray ends at rho_max with ``hit`` false.
    """

    origin: np.ndarray  # (2,) float64, m
    ends: np.ndarray  # (n, 2) float32, m
    hit: np.ndarray  # (n,) bool


def scan_to_rays(x: float, y: float, theta: float, ranges: np.ndarray, angle_min: float, angle_increment: float,
                 range_min: float, range_max: float) -> Rays:
    """Transform ranges (m, ``inf`` for no return) taken at pose (x, y, theta) into world rays, as (6).

    Readings below ``range_min`` or NaN carry no information and are dropped; readings beyond
    ``range_max`` count as no return.
    """
    ranges = np.asarray(ranges, dtype=np.float64)
    bearings = theta + angle_min + angle_increment * np.arange(ranges.size)
    valid = ~np.isnan(ranges) & (ranges >= range_min)
    hit = valid & (ranges <= range_max)
    length = np.where(hit, ranges, range_max)[valid]
    b = bearings[valid]
    ends = np.empty((length.size, 2), dtype=np.float32)
    ends[:, 0] = x + length * np.cos(b)
    ends[:, 1] = y + length * np.sin(b)
    return Rays(origin=np.array([x, y], dtype=np.float64), ends=ends, hit=hit[valid])


def exclude_neighbours(rays: Rays, neighbour_xy: np.ndarray, radius_m: float) -> Rays:
    """Drop hits that fall on a neighbour's body, as (15), but with the footprint radius.

    A hit within ``radius_m`` of a neighbour's centre is the neighbour, not an obstacle: its
    ray keeps its free part and loses its hit.
    """
    neighbour_xy = np.asarray(neighbour_xy, dtype=np.float64).reshape(-1, 2)
    if neighbour_xy.size == 0 or not rays.hit.any():
        return rays
    d2 = ((rays.ends[:, None, :].astype(np.float64) - neighbour_xy[None, :, :]) ** 2).sum(axis=2)
    on_neighbour = (d2 <= radius_m * radius_m).any(axis=1)
    return Rays(origin=rays.origin, ends=rays.ends, hit=rays.hit & ~on_neighbour)


def nearest_ahead(ranges: np.ndarray, angle_min: float, angle_increment: float, half_width_m: float,
                  range_min: float, direction: float = 1.0) -> float:
    """Distance (m) to the nearest return inside the corridor swept ahead of the robot.

    The corridor is ``half_width_m`` to each side of the heading (behind it for
    ``direction`` < 0). Returns ``inf`` when the corridor is clear. This is the last line of
    defence, like a safety scanner: it uses the raw scan, not the map.
    """
    ranges = np.asarray(ranges, dtype=np.float64)
    bearings = angle_min + angle_increment * np.arange(ranges.size)
    ok = np.isfinite(ranges) & (ranges >= range_min)
    r = np.where(ok, ranges, 0.0)  # no-return rays carry no point
    fwd = r * np.cos(bearings) * np.sign(direction)
    side = np.abs(r * np.sin(bearings))
    inside = ok & (fwd > 0) & (side <= half_width_m)
    return float(fwd[inside].min()) if inside.any() else float("inf")

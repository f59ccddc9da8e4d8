"""The numpy map merge that the compiled kernels of ``fleet.grid`` replaced (the evidence and
inflation update, the hit cells, the free pass): the oracles of tests/fleet/test_grid.py."""

from __future__ import annotations

import numpy as np

from fleet.grid import FREE_INSET_CELLS, GridGraph, hit_cells_grid_units, unique_cells
from fleet.mapio import world_to_grid_units
from fleet.traversal import traverse_marked_cells_grid_units_numpy


def set_state_numpy(grid: GridGraph, cells: np.ndarray, new_occ: np.ndarray, new_known: np.ndarray) -> np.ndarray:
    """:meth:`GridGraph._set_state` in numpy, on ``grid``'s arrays in place: set (occ, known) of
    flat ``cells``, update the inflation counts and the vertices; return the flat cells whose
    vertex status changed (int64, sorted, distinct)."""
    grid._ensure_near()
    occ = grid.occ.reshape(-1)
    known = grid.known.reshape(-1)
    near = grid.near.reshape(-1)
    vert = grid.vertices.reshape(-1)
    cells = np.asarray(cells, dtype=np.int64)
    if cells.size == 0:
        return np.zeros(0, dtype=np.int64)
    old_ev = occ[cells] | (grid.unknown_is_obstacle & ~known[cells])
    known_changed = cells[known[cells] != new_known]
    occ[cells] = new_occ
    known[cells] = new_known
    grid._clearable.reshape(-1)[cells] = new_occ | ~new_known
    new_ev = new_occ | (grid.unknown_is_obstacle & ~new_known)
    flip = old_ev != new_ev
    cand = [known_changed]
    if flip.any():
        fc = cells[flip]
        sign = np.where(new_ev[flip], 1, -1).astype(np.int16)
        rows, cols = grid.shape
        kr = int(np.abs(grid._dr).max(initial=0))
        r = fc // cols
        c = fc - r * cols
        if r.min() >= kr and r.max() < rows - kr and c.min() >= kr and c.max() < cols - kr:
            # Every disk lies wholly in the grid: flat offsets, no clipping.
            disk_flat = grid._dr * cols + grid._dc
            targets = (fc[:, None] + disk_flat[None, :]).reshape(-1)
            np.add.at(near, targets, np.repeat(sign, disk_flat.size))
        else:
            tr = r[:, None] + grid._dr[None, :]
            tc = c[:, None] + grid._dc[None, :]
            ok = (tr >= 0) & (tr < rows) & (tc >= 0) & (tc < cols)
            targets = (tr * cols + tc)[ok]
            np.add.at(near, targets, np.broadcast_to(sign[:, None], ok.shape)[ok])
        cand.append(targets)
    cand_all = np.concatenate(cand)
    if cand_all.size == 0:
        return np.zeros(0, dtype=np.int64)
    new_v = near[cand_all] == 0
    zero = np.flatnonzero(new_v)
    zc = cand_all[zero]
    new_v[zero] = known[zc] & grid.inside.reshape(-1)[zc]
    diff = np.flatnonzero(vert[cand_all] != new_v)
    changed = cand_all[diff]
    vert[changed] = new_v[diff]
    return unique_cells(changed)


def update_state_numpy(grid: GridGraph, origins: np.ndarray, ends: np.ndarray, hit: np.ndarray,
                       free_margin_m: float = 0.0, protect: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`GridGraph.update_state` with the numpy traversal, hit cells and state update (the
    version the compiled kernels replaced); the same returns, the same state afterwards."""
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 2)
    ends = np.asarray(ends, dtype=np.float64).reshape(-1, 2)
    hit = np.asarray(hit, dtype=bool).reshape(-1)
    grid.version += 1
    if origins.shape[0] == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    u0 = world_to_grid_units(origins, grid.origin_xy_m, grid.resolution_m, grid.yaw_rad)
    u1 = world_to_grid_units(ends, grid.origin_xy_m, grid.resolution_m, grid.yaw_rad)
    if free_margin_m > 0.0 and hit.any():
        d = u1 - u0
        length = np.hypot(d[:, 0], d[:, 1])
        keep = np.clip(1.0 - (free_margin_m / grid.resolution_m) / np.maximum(length, 1e-300), 0.0, 1.0)
        u1_free = u0 + d * np.where(hit, keep, 1.0)[:, None]
    else:
        u1_free = u1
    free = traverse_marked_cells_grid_units_numpy(u0, u1_free, grid.shape, grid._clearable.reshape(-1),
                                                  inset=FREE_INSET_CELLS)
    hit_cells = hit_cells_grid_units(u1[hit], grid.shape)
    mark = np.zeros(grid.n_cells, dtype=bool)
    mark[hit_cells] = True
    if protect is not None:
        mark[protect] = True
    free_ch = unique_cells(free[~mark[free]])
    occ = grid.occ.reshape(-1)
    known = grid.known.reshape(-1)
    hit_ch = unique_cells(hit_cells[~occ[hit_cells] | ~known[hit_cells]])
    cells = np.concatenate([free_ch, hit_ch])
    if cells.size == 0:
        return np.zeros(0, dtype=np.int64), cells
    new_occ = np.concatenate([np.zeros(free_ch.size, bool), np.ones(hit_ch.size, bool)])
    changed = set_state_numpy(grid, cells, new_occ, np.ones(cells.size, dtype=bool))
    grid._pending.append(cells)
    return changed, cells

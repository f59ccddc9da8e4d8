"""The numpy evidence and inflation update that ``fleet.grid._set_state_kernel`` replaced: the
oracle of the compiled one (tests/fleet/test_grid.py)."""

from __future__ import annotations

import numpy as np

from fleet.grid import GridGraph, unique_cells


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

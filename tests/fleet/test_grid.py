"""GridGraph against brute-force definitions of G_0, inflation, free/hit rules and replication."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet import grid as grid_module
from fleet import traversal
from fleet.errors import MapError
from fleet.grid import BIT_VERTEX, FREE_INSET_CELLS, GridGraph, unique_cells
from fleet.launch.up import PRELOAD
from fleet.mapio import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from fleet.traversal import traverse
from tests.fleet.grid_reference import set_state_numpy, update_state_numpy

RES = 0.25
ORIGIN = (-1.0, -2.0)


def brute_vertices(occ: np.ndarray, known: np.ndarray, res: float, r_f: float, unknown_is_obstacle: bool) -> np.ndarray:
    """A cell is a vertex iff it is known and no evidence cell and no out-of-grid cell
    centre lies within R_F of its centre (loops over every cell and every lattice point)."""
    rows, cols = occ.shape
    ev = occ | (~known if unknown_is_obstacle else np.zeros_like(occ))
    k = int(np.ceil(r_f / res)) + 1
    out = np.zeros_like(occ)
    for r in range(rows):
        for c in range(cols):
            if not known[r, c]:
                continue
            ok = True
            for r2 in range(r - k, r + k + 1):
                for c2 in range(c - k, c + k + 1):
                    if np.hypot(r2 - r, c2 - c) * res > r_f + 1e-9:
                        continue
                    if not (0 <= r2 < rows and 0 <= c2 < cols) or ev[r2, c2]:
                        ok = False
                        break
                if not ok:
                    break
            out[r, c] = ok
    return out


def random_map(rng: np.random.Generator, rows: int, cols: int, p_occ: float, p_unknown: float) -> OccupancyMap:
    u = rng.random((rows, cols))
    data = np.full((rows, cols), FREE, dtype=np.int8)
    data[u < p_occ] = OCCUPIED
    data[(u >= p_occ) & (u < p_occ + p_unknown)] = UNKNOWN
    return OccupancyMap(data=data, resolution_m=RES, origin_xy_m=ORIGIN)


def random_rays(rng: np.random.Generator, g: GridGraph, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows, cols = g.shape
    lo = np.array(ORIGIN) - RES
    hi = np.array(ORIGIN) + RES * np.array([cols + 1, rows + 1])
    origins = rng.uniform(lo, hi, (n, 2))
    ends = rng.uniform(lo, hi, (n, 2))
    hit = rng.random(n) < 0.5
    return origins, ends, hit


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), r_f=st.sampled_from([0.25, 0.4, 0.5, 0.7]),
       uio=st.booleans(), p_unknown=st.sampled_from([0.0, 0.1, 0.4]))
def test_g0_matches_brute_force(seed, r_f, uio, p_unknown) -> None:
    rng = np.random.default_rng(seed)
    m = random_map(rng, int(rng.integers(6, 18)), int(rng.integers(6, 18)), 0.05, p_unknown)
    g = GridGraph.from_occupancy(m, r_f, unknown_is_obstacle=uio)
    expected = brute_vertices(m.data == OCCUPIED, m.data != UNKNOWN, RES, r_f, uio)
    np.testing.assert_array_equal(g.vertices, expected)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), r_f=st.sampled_from([0.25, 0.5, 0.6]), uio=st.booleans(),
       batches=st.integers(1, 4))
def test_no_ray_opens_an_inflated_cell_and_state_follows_the_rules(seed, r_f, uio, batches) -> None:
    rng = np.random.default_rng(seed)
    m = random_map(rng, 14, 16, 0.08, 0.3)
    g = GridGraph.from_occupancy(m, r_f, unknown_is_obstacle=uio)
    for _ in range(batches):
        occ0, known0, v0 = g.occ.copy(), g.known.copy(), g.vertices.copy()
        origins, ends, hit = random_rays(rng, g, int(rng.integers(1, 12)))
        changed = g.update(origins, ends, hit)

        # Independent expectation of the evidence rules.
        rows, cols = g.shape
        # Free: the cells whose interior (less the inset) a ray crosses; hit: every cell whose
        # closed square holds a return; a hit wins over a free pass.
        _, flat = traverse(origins, ends, ORIGIN, RES, g.shape, inset=FREE_INSET_CELLS)
        u = (ends - np.array(ORIGIN)) / RES
        hit_cells = {r * cols + c for (x, y), h in zip(u.tolist(), hit) if h
                     for r in range(rows) for c in range(cols) if c <= x <= c + 1 and r <= y <= r + 1}
        free_cells = set(flat.tolist()) - hit_cells
        occ_exp, known_exp = occ0.reshape(-1).copy(), known0.reshape(-1).copy()
        for f in free_cells:
            occ_exp[f], known_exp[f] = False, True
        for f in hit_cells:
            occ_exp[f], known_exp[f] = True, True
        np.testing.assert_array_equal(g.occ.reshape(-1), occ_exp)
        np.testing.assert_array_equal(g.known.reshape(-1), known_exp)

        # M(k) is still exactly the definition: no vertex within R_F of evidence.
        np.testing.assert_array_equal(g.vertices, brute_vertices(g.occ, g.known, RES, r_f, uio))
        # The reported changes are exactly the flips.
        np.testing.assert_array_equal(changed, np.flatnonzero(v0.reshape(-1) != g.vertices.reshape(-1)))
        # The incremental `near` equals a fresh computation.
        fresh = GridGraph(g.occ, g.known, RES, ORIGIN, r_f, uio)
        np.testing.assert_array_equal(fresh.near, g.near)
        assert fresh.content_hash() == g.content_hash()


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), r_f=st.sampled_from([0.25, 0.5, 0.75]), uio=st.booleans(),
       interior=st.booleans())
def test_incremental_inflation_in_the_interior_and_at_the_edge(seed, r_f, uio, interior) -> None:
    """`near` and M(k) stay exact whether every changed cell's disk lies inside the grid
    (the flat-offset path of _set_state) or some disk is clipped by the edge."""
    rng = np.random.default_rng(seed)
    m = random_map(rng, 24, 28, 0.08, 0.3)
    g = GridGraph.from_occupancy(m, r_f, unknown_is_obstacle=uio)
    rows, cols = g.shape
    kr = int(round(r_f / RES))
    for _ in range(3):
        v0 = g.vertices.copy()
        n = int(rng.integers(1, 12))
        if interior:
            # Strictly inside the cells kr .. n - kr - 1 of both axes (grid units), so that
            # the supercover touches no cell whose disk crosses the edge.
            lo, hi = kr + 0.01, np.array([cols - kr - 0.01, rows - kr - 0.01])
            origins = np.array(ORIGIN) + RES * rng.uniform(lo, hi, (n, 2))
            ends = np.array(ORIGIN) + RES * rng.uniform(lo, hi, (n, 2))
            hit = rng.random(n) < 0.5
        else:
            origins, ends, hit = random_rays(rng, g, n)
        changed, cells = g.update_state(origins, ends, hit)
        if interior:
            r, c = cells // cols, cells % cols
            assert np.all((r >= kr) & (r < rows - kr) & (c >= kr) & (c < cols - kr))
        fresh = GridGraph(g.occ, g.known, RES, ORIGIN, r_f, uio)
        np.testing.assert_array_equal(fresh.near, g.near)
        np.testing.assert_array_equal(fresh.vertices, g.vertices)
        np.testing.assert_array_equal(changed, np.flatnonzero(v0.reshape(-1) != g.vertices.reshape(-1)))


def _open_map(rows: int = 40, cols: int = 40) -> np.ndarray:
    return np.full((rows, cols), FREE, dtype=np.int8)


def test_ghosts_clear() -> None:
    data = _open_map()
    data[19:21, 19:21] = OCCUPIED  # a box in the prior that is no longer there
    m = OccupancyMap(data=data, resolution_m=RES, origin_xy_m=(0.0, 0.0))
    g = GridGraph.from_occupancy(m, 0.5)
    centre = np.array([[5.0, 5.0]])
    assert not g.is_vertex(g.world_to_cell(centre))[0]
    # No-return rays through the box from a fan of directions.
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    ends = centre + 3.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    origins = np.repeat(centre, len(ang), axis=0)
    g.update(origins, ends, np.zeros(len(ang), bool))
    g.update(ends, origins, np.zeros(len(ang), bool))
    assert not g.occ.any()
    np.testing.assert_array_equal(g.vertices, brute_vertices(g.occ, g.known, RES, 0.5, True))
    assert g.is_vertex(g.world_to_cell(centre))[0]


def test_ghost_clears_only_where_no_other_evidence_is_near() -> None:
    data = _open_map()
    data[20, 20] = OCCUPIED
    data[20, 22] = OCCUPIED  # a standing obstacle two cells away
    m = OccupancyMap(data=data, resolution_m=RES, origin_xy_m=(0.0, 0.0))
    g = GridGraph.from_occupancy(m, 0.5)
    # A no-return ray passes through (20, 20) only.
    g.update(np.array([[5.125, 1.0]]), np.array([[5.125, 9.0]]), np.array([False]))
    assert not g.occ[20, 20] and g.occ[20, 22]
    assert not g.vertices[20, 20]  # 0.5 m from the standing obstacle: still inflated
    assert g.vertices[20, 17]  # 1.25 m away and the ghost gone: open again
    np.testing.assert_array_equal(g.vertices, brute_vertices(g.occ, g.known, RES, 0.5, True))


@pytest.mark.parametrize("uio", [True, False])
def test_unknown_opens_only_when_seen(uio: bool) -> None:
    data = _open_map()
    data[:, 20:] = UNKNOWN
    m = OccupancyMap(data=data, resolution_m=RES, origin_xy_m=(0.0, 0.0))
    g = GridGraph.from_occupancy(m, 0.5, unknown_is_obstacle=uio)
    assert not g.vertices[:, 20:].any()
    # Look into the unknown half along rows 10..29 only (no-return rays).
    ys = np.arange(10, 30) * RES + RES / 2
    g.update(np.stack([np.full_like(ys, 4.0), ys], 1), np.stack([np.full_like(ys, 9.0), ys], 1),
             np.zeros(len(ys), bool))
    seen = np.zeros_like(g.known)
    seen[10:30, 16:36] = True  # x from 4.0 to 9.0: cols 16..35 (col 36 only touched at x = 9.0)
    np.testing.assert_array_equal(g.known[:, 20:], seen[:, 20:])
    assert not g.vertices[~g.known].any()
    np.testing.assert_array_equal(g.vertices, brute_vertices(g.occ, g.known, RES, 0.5, uio))
    if uio:
        assert g.vertices[20, 25] and not g.vertices[11, 25]  # row 11 is 0.5 m from unseen row 9
    else:
        assert g.vertices[11, 25]


def test_hit_wins_over_free_in_one_batch() -> None:
    g = GridGraph.from_occupancy(OccupancyMap(_open_map(), RES, (0.0, 0.0)), 0.25)
    # Ray 0 passes through cell (8, 20) without a return; ray 1 hits in it.
    origins = np.array([[1.0, 2.1], [5.125, 5.0]])
    ends = np.array([[9.0, 2.1], [5.125, 2.1]])
    for order in ([0, 1], [1, 0]):
        g2 = GridGraph.from_occupancy(OccupancyMap(_open_map(), RES, (0.0, 0.0)), 0.25)
        g2.update(origins[order], ends[order], np.array([False, True])[order])
        assert g2.occ[8, 20]
    g.update(origins, ends, np.array([False, True]))
    assert g.occ.sum() == 1


def test_replica_following_deltas_equals_server() -> None:
    rng = np.random.default_rng(7)
    m = random_map(rng, 30, 34, 0.05, 0.3)
    server = GridGraph.from_occupancy(m, 0.5)
    replica = GridGraph.from_snapshot(server.snapshot())
    assert replica.content_hash() == server.content_hash()
    for _ in range(20):
        origins, ends, hit = random_rays(rng, server, 20)
        changed_server = server.update(origins, ends, hit)
        cells, values = server.delta(changed_server)
        assert cells.dtype == np.int32 and values.dtype == np.uint8
        changed_replica = replica.apply_delta(cells, values, version=server.version)
        np.testing.assert_array_equal(changed_replica, changed_server)
        assert replica.version == server.version
        assert replica.content_hash() == server.content_hash()
        np.testing.assert_array_equal(replica.vertices, server.vertices)
    again = GridGraph.from_snapshot(server.snapshot())
    assert again.content_hash() == server.content_hash() and again.version == server.version
    np.testing.assert_array_equal(again.vertices, server.vertices)


def test_replica_trusting_vertex_bits_equals_server_and_can_merge_rays_again() -> None:
    rng = np.random.default_rng(11)
    m = random_map(rng, 30, 34, 0.05, 0.3)
    server = GridGraph.from_occupancy(m, 0.5)
    replica = GridGraph.from_snapshot(server.snapshot())
    for _ in range(15):
        origins, ends, hit = random_rays(rng, server, 20)
        changed = server.update(origins, ends, hit)
        cells, values = server.delta(changed)
        got = replica.apply_delta(cells, values, version=server.version, trust_vertex_bits=True)
        np.testing.assert_array_equal(np.sort(got), np.sort(changed))
        np.testing.assert_array_equal(replica.vertices, server.vertices)
        assert replica.content_hash() == server.content_hash()
    # Its own rays (the map server away): the inflation counts are rebuilt first, so the
    # replica then agrees with the server merging the same rays.
    origins, ends, hit = random_rays(rng, server, 30)
    server.update(origins, ends, hit)
    replica.update(origins, ends, hit)
    np.testing.assert_array_equal(replica.near, server.near)
    np.testing.assert_array_equal(replica.vertices, server.vertices)


def test_one_delta_after_many_updates_still_syncs_a_replica() -> None:
    rng = np.random.default_rng(5)
    server = GridGraph.from_occupancy(random_map(rng, 20, 20, 0.05, 0.3), 0.5)
    replica = GridGraph.from_snapshot(server.snapshot())
    for _ in range(150):  # more than the pending list keeps before compacting
        server.update(*random_rays(rng, server, 3))
    replica.apply_delta(*server.delta())
    assert replica.content_hash() == server.content_hash()


def test_delta_covers_evidence_changes_without_vertex_changes() -> None:
    data = _open_map()
    data[18:23, 18:23] = OCCUPIED
    server = GridGraph.from_occupancy(OccupancyMap(data, RES, (0.0, 0.0)), 0.5)
    replica = GridGraph.from_snapshot(server.snapshot())
    # Clear one interior cell of the block: evidence changes, no vertex does.
    changed = server.update(np.array([[5.125, 5.0]]), np.array([[5.125, 5.2]]), np.array([False]))
    assert changed.size == 0
    cells, values = server.delta(changed)
    assert 20 * 40 + 20 in cells.tolist()
    replica.apply_delta(cells, values)
    assert replica.content_hash() == server.content_hash()


def test_apply_delta_detects_divergence_and_bad_input() -> None:
    server = GridGraph.from_occupancy(OccupancyMap(_open_map(), RES, (0.0, 0.0)), 0.5)
    replica = GridGraph.from_snapshot(server.snapshot())
    server.update(np.array([[5.125, 1.0]]), np.array([[5.125, 5.125]]), np.array([True]))
    cells, values = server.delta()
    tampered = values.copy()
    tampered[0] ^= BIT_VERTEX
    with pytest.raises(MapError, match="out of sync"):
        replica.apply_delta(cells, tampered)
    with pytest.raises(MapError):
        replica.apply_delta(np.array([10**9], np.int32), np.array([1], np.uint8))
    for twice in ([1, 1], [3, 1, 2, 1], [1, 2, 2, 5]):
        with pytest.raises(MapError, match="twice"):
            replica.apply_delta(np.array(twice, np.int32), np.ones(len(twice), np.uint8), trust_vertex_bits=True)
    replica.apply_delta(np.array([7, 3], np.int32), np.array([3, 3], np.uint8), trust_vertex_bits=True)  # unsorted is fine


def test_snapshot_rejects_malformed() -> None:
    g = GridGraph.from_occupancy(OccupancyMap(_open_map(8, 8), RES, (0.0, 0.0)), 0.25)
    snap = g.snapshot()
    for key, value in (("format", "nope"), ("occ", b"not zlib"), ("shape", [9, 9])):
        bad = dict(snap)
        bad[key] = value
        with pytest.raises(MapError):
            GridGraph.from_snapshot(bad)
    bad = dict(snap)
    del bad["known"]
    with pytest.raises(MapError, match="missing"):
        GridGraph.from_snapshot(bad)


def test_version_counts_updates_and_deltas() -> None:
    g = GridGraph.from_occupancy(OccupancyMap(_open_map(8, 8), RES, (0.0, 0.0)), 0.25)
    g.update(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool))
    g.update(np.array([[0.5, 0.5]]), np.array([[1.0, 1.0]]), np.array([True]))
    assert g.version == 2
    r = GridGraph.from_occupancy(OccupancyMap(_open_map(8, 8), RES, (0.0, 0.0)), 0.25)
    r.apply_delta(*g.delta())
    assert r.version == 1


def test_coordinates_and_nearest_vertex() -> None:
    data = _open_map(20, 30)
    data[:, 14:16] = OCCUPIED  # a wall splits the map in two
    g = GridGraph.from_occupancy(OccupancyMap(data, RES, ORIGIN), 0.25)
    rc = np.array([[0, 0], [3, 7], [19, 29]])
    np.testing.assert_array_equal(g.world_to_cell(g.cell_to_world(rc)), rc)
    np.testing.assert_allclose(g.cell_to_world([[0, 0]]), [[ORIGIN[0] + RES / 2, ORIGIN[1] + RES / 2]])
    np.testing.assert_array_equal(g.world_to_cell([[ORIGIN[0], ORIGIN[1] - 1e-9]]), [[-1, 0]])
    np.testing.assert_array_equal(g.in_bounds(np.array([[0, 0], [20, 0], [0, -1]])), [True, False, False])
    assert g.nearest_vertex((10, 15)) == (10, 17)  # the wall is cols 14-15, R_F one cell
    assert g.nearest_vertex((10, 15), reachable_from=(10, 20)) == (10, 17)
    assert g.nearest_vertex((10, 15), reachable_from=(10, 5)) == (10, 12)
    assert g.nearest_vertex((10, 15), reachable_from=(10, 14)) is None


def test_free_margin_keeps_noisy_rays_from_clearing_a_thin_wall() -> None:
    data = _open_map()
    data[:, 20] = OCCUPIED  # a one-cell wall at x in [5.0, 5.25]
    m = OccupancyMap(data, RES, (0.0, 0.0))
    origins, ends, hit = np.array([[1.0, 5.1]]), np.array([[5.30, 5.1]]), np.array([True])  # 5 cm too deep
    paper = GridGraph.from_occupancy(m, 0.5)
    paper.update(origins, ends, hit)
    assert not paper.occ[20, 20] and paper.occ[20, 21]
    guarded = GridGraph.from_occupancy(m, 0.5)
    guarded.update(origins, ends, hit, free_margin_m=0.31)
    assert guarded.occ[20, 20] and guarded.occ[20, 21]
    assert guarded.known[20, :20].all() and not guarded.occ[20, :20].any()
    np.testing.assert_array_equal(guarded.vertices, brute_vertices(guarded.occ, guarded.known, RES, 0.5, True))


@settings(max_examples=60, deadline=None)
@given(values=st.lists(st.integers(-5, 2**40), max_size=300), dtype=st.sampled_from([np.int32, np.int64]),
       repeat=st.integers(0, 3))
def test_unique_cells_is_np_unique(values, dtype, repeat) -> None:
    a = np.array([v % 2**31 if dtype is np.int32 else v for v in values], dtype=dtype)
    a = np.concatenate([a] + [a[::-2]] * repeat)
    got = unique_cells(a)
    assert got.dtype == a.dtype
    np.testing.assert_array_equal(got, np.unique(a))


def test_hit_on_a_face_marks_the_wall_from_either_side_and_grazing_rays_keep_it() -> None:
    """Issue 11: a return exactly on a wall's face marks the wall's cell whichever side it is
    seen from (``floor`` marked the cell in front of a face seen from above, and the closed
    free pass then cleared the wall cell); a ray along the face or through its corner frees
    no wall cell."""
    data = _open_map()
    data[20, 10:30] = OCCUPIED  # a one-cell wall, y in [5.0, 5.25]
    m = OccupancyMap(data, RES, (0.0, 0.0))
    for origin, end in (((5.125, 2.0), (5.125, 5.0)), ((5.125, 8.0), (5.125, 5.25))):  # below, above
        g = GridGraph.from_occupancy(m, 0.5)
        g.update(np.array([origin]), np.array([end]), np.array([True]))
        assert g.occ[20, 20], (origin, end)
        face_row = 19 if end[1] == 5.0 else 21
        assert g.occ[face_row, 20]  # the cell in front of the face, closed with it: evidence too
        np.testing.assert_array_equal(g.vertices, brute_vertices(g.occ, g.known, RES, 0.5, True))
    g = GridGraph.from_occupancy(m, 0.5)
    # Along the wall's lower face, along its upper face, and through its end corner (7.5, 5.25).
    g.update(np.array([[1.0, 5.0], [9.0, 5.25], [8.5, 4.25]]), np.array([[9.0, 5.0], [1.0, 5.25], [6.5, 6.25]]),
             np.zeros(3, bool))
    assert g.occ[20, 10:30].all()
    assert g.known[19, 4:36].all() and not g.occ[19].any()  # the cells beside the rays are seen


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), r_f=st.sampled_from([0.0, 0.1, 0.25, 0.4]), uio=st.booleans(),
       rows=st.integers(1, 20), cols=st.integers(1, 20), repeat=st.booleans())
def test_compiled_state_update_matches_the_numpy_oracle(seed, r_f, uio, rows, cols, repeat) -> None:
    """The compiled evidence and inflation update (_set_state) against the numpy one it
    replaced: the same vertex changes and the same occ, known, near, vertices and clearable
    cells, on random maps and changes (disks in the grid and clipped at its edge; cells
    repeated in one call too, where the numpy semantics are last write wins)."""
    rng = np.random.default_rng(seed)
    m = random_map(rng, rows, cols, 0.1, 0.3)
    g = GridGraph.from_occupancy(m, r_f, unknown_is_obstacle=uio)
    ref = GridGraph.from_occupancy(m, r_f, unknown_is_obstacle=uio)
    for _ in range(4):
        n = int(rng.integers(0, rows * cols + 1))
        cells = rng.choice(rows * cols, size=n, replace=repeat).astype(np.int64)
        if repeat:  # last write wins for a repeated cell: give its copies the same new state
            cells = np.sort(cells)
        new_occ = rng.random(n) < 0.3
        new_known = rng.random(n) < 0.8
        if repeat:
            first = np.searchsorted(cells, cells)
            new_occ, new_known = new_occ[first], new_known[first]
        got = g._set_state(cells, new_occ, new_known)
        want = set_state_numpy(ref, cells, new_occ, new_known)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, want)
        for name in ("occ", "known", "near", "vertices", "_clearable"):
            np.testing.assert_array_equal(getattr(g, name), getattr(ref, name), err_msg=name)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), r_f=st.sampled_from([0.1, 0.25, 0.4]), uio=st.booleans(),
       margin=st.sampled_from([0.0, 0.03]), protected=st.booleans(), lattice=st.booleans())
def test_compiled_merge_matches_the_numpy_merge(seed, r_f, uio, margin, protected, lattice) -> None:
    """update_state (compiled traversal, hit cells and state update) against the numpy merge it
    replaced, batch after batch: the same changes and the same state. ``lattice``: ends on
    cell edges and corners (a hit there marks two or four cells)."""
    rng = np.random.default_rng(seed)
    m = random_map(rng, 18, 22, 0.1, 0.3)
    g = GridGraph.from_occupancy(m, r_f, unknown_is_obstacle=uio)
    ref = GridGraph.from_occupancy(m, r_f, unknown_is_obstacle=uio)
    for _ in range(3):
        n = int(rng.integers(1, 40))
        origins, ends, hit = random_rays(rng, g, n)
        if lattice:
            origins = np.array(ORIGIN) + RES * rng.integers(-2, 24, (n, 2)) / 2.0
            ends = np.array(ORIGIN) + RES * rng.integers(-2, 24, (n, 2)) / 2.0
        keep = rng.choice(g.n_cells, size=10, replace=False).astype(np.int64) if protected else None
        got = g.update_state(origins, ends, hit, margin, protect=keep)
        want = update_state_numpy(ref, origins, ends, hit, margin, protect=keep)
        for a, b in zip(got, want):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
        for name in ("occ", "known", "near", "vertices", "_clearable"):
            np.testing.assert_array_equal(getattr(g, name), getattr(ref, name), err_msg=name)
        assert not g._marks.any()
    np.testing.assert_array_equal(g.delta()[0], ref.delta()[0])


def test_warm_up_compiles_the_types_a_merge_uses() -> None:
    """After fleet.grid.warm_up (what the fork server calls), merges, deltas and both covers of
    the traversal add no specialisation: no forked process compiles (fleet/launch/up.py)."""
    assert "fleet.grid:warm_up" in PRELOAD
    grid_module.warm_up()
    kernels = (traversal._marked_cover_kernel, grid_module._set_state_kernel, grid_module._free_and_hits_kernel)
    before = [len(k.signatures) for k in kernels]
    assert before == [1, 1, 1]
    rng = np.random.default_rng(3)
    m = random_map(rng, 20, 24, 0.1, 0.3)
    g = GridGraph.from_occupancy(m, 0.5)
    replica = GridGraph.from_occupancy(m, 0.5)
    origins, ends, hit = random_rays(rng, g, 30)
    g.update_state(origins, ends, hit, 0.03, protect=np.array([5, 7], dtype=np.int64))
    g.update(origins.astype(np.float32), ends.astype(np.float32), hit.astype(np.uint8))
    replica.apply_delta(*g.delta())
    replica.apply_delta(*g.delta(g.update(origins, ends, ~hit)), trust_vertex_bits=True)
    replica.update(origins, ends, hit)  # rebuilds the counts, then merges
    traversal.traverse_marked_cells_grid_units(origins, ends, g.shape, g._clearable)
    assert [len(k.signatures) for k in kernels] == before

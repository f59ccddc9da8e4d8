"""Gamma (13) against brute force: exact rational segment/square tests plus dense sampling."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fleet.grid import FREE_INSET_CELLS
from fleet.traversal import (Workspace, traverse, traverse_cells_grid_units, traverse_marked_cells_grid_units,
                             traverse_marked_cells_grid_units_numpy)


def _segment_touches_square(p0: tuple[Fraction, Fraction], p1: tuple[Fraction, Fraction],
                            lo: tuple[Fraction, Fraction], hi: tuple[Fraction, Fraction], open_: bool = False) -> bool:
    """Exact Liang-Barsky: does the closed segment meet the closed box [lo, hi]? With
    ``open_``: does it cross the open box (lo, hi) over a positive length?"""
    t0, t1 = Fraction(0), Fraction(1)
    if open_ and p0 == p1:
        return False  # a point has no length
    for axis in range(2):
        d = p1[axis] - p0[axis]
        if d == 0:
            if open_ and not lo[axis] < p0[axis] < hi[axis]:
                return False
            if p0[axis] < lo[axis] or p0[axis] > hi[axis]:
                return False
            continue
        ta = (lo[axis] - p0[axis]) / d
        tb = (hi[axis] - p0[axis]) / d
        if ta > tb:
            ta, tb = tb, ta
        t0 = max(t0, ta)
        t1 = min(t1, tb)
        if t0 > t1 or (open_ and t0 == t1):
            return False
    return True


def _oracle(origins, ends, origin_xy, res, shape, grow: Fraction = Fraction(0), open_: bool = False
            ) -> set[tuple[int, int]]:
    """Exact brute force over every cell in the (grown) bounding box of each segment.

    ``grow`` (grid units) enlarges (> 0) or shrinks (< 0) every cell square; ``open_`` asks
    for the open squares crossed over a positive length (the interior cover).
    """
    rows, cols = shape
    ox, oy = (Fraction(v) for v in origin_xy)
    r = Fraction(res)
    out: set[tuple[int, int]] = set()
    for i, (a, b) in enumerate(zip(origins, ends)):
        p0 = (Fraction(float(a[0])), Fraction(float(a[1])))
        p1 = (Fraction(float(b[0])), Fraction(float(b[1])))
        cmin = max(0, math.floor((min(p0[0], p1[0]) - ox) / r) - 1)
        cmax = min(cols - 1, math.floor((max(p0[0], p1[0]) - ox) / r) + 1)
        rmin = max(0, math.floor((min(p0[1], p1[1]) - oy) / r) - 1)
        rmax = min(rows - 1, math.floor((max(p0[1], p1[1]) - oy) / r) + 1)
        if rmin > rmax or cmin > cmax:
            continue
        # Float prefilter: a square can only touch the segment if its centre lies within
        # half a diagonal (0.7072 R) of it; the exact test decides the rest.
        rr, cc = np.mgrid[rmin:rmax + 1, cmin:cmax + 1]
        centres = np.stack([float(ox) + (cc.ravel() + 0.5) * res, float(oy) + (rr.ravel() + 0.5) * res], axis=1)
        a_f, b_f = np.asarray(a, float), np.asarray(b, float)
        d = b_f - a_f
        dd = float(d @ d)
        t = np.clip(((centres - a_f) @ d) / dd, 0.0, 1.0) if dd > 0 else np.zeros(len(centres))
        dist = np.linalg.norm(centres - (a_f + t[:, None] * d), axis=1)
        near = dist <= (0.7072 + 2 * float(abs(grow))) * res + 1e-9
        for row, col in zip(rr.ravel()[near].tolist(), cc.ravel()[near].tolist()):
            lo = (ox + col * r - grow * r, oy + row * r - grow * r)
            hi = (ox + (col + 1) * r + grow * r, oy + (row + 1) * r + grow * r)
            if _segment_touches_square(p0, p1, lo, hi, open_):
                out.add((i, row * cols + col))
    return out


def _sampled_within(origins, ends, origin_xy, res, shape, outer: set[tuple[int, int]], n=400) -> None:
    """Assert that the cells of densely sampled points lie in ``outer``, the exact cover of
    squares grown by a margin: a sample ``a + t (b - a)`` is rounded (at t = 1 it need not
    be b), so it may leave the segment by an ulp and land in a cell the segment only comes
    near, but never by the margin."""
    rows, cols = shape
    t = np.linspace(0.0, 1.0, n)
    for i, (a, b) in enumerate(zip(origins, ends)):
        pts = np.asarray(a)[None, :] + t[:, None] * (np.asarray(b) - np.asarray(a))[None, :]
        col = np.floor((pts[:, 0] - origin_xy[0]) / res).astype(int)
        row = np.floor((pts[:, 1] - origin_xy[1]) / res).astype(int)
        ok = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        cells = {(i, int(rr) * cols + int(cc)) for rr, cc in zip(row[ok], col[ok])}
        assert cells <= outer, f"segment {i}: samples in {sorted(cells - outer)} beyond the outer bracket"


def _as_set(ray, flat) -> set[tuple[int, int]]:
    pairs = list(zip(ray.tolist(), flat.tolist()))
    assert len(pairs) == len(set(pairs)), "a (ray, cell) pair is reported twice"
    return set(pairs)


# Coordinates on a 1/8 lattice: lattice crossings and corners are hit exactly and often.
_coord = st.integers(min_value=-16, max_value=8 * 12 + 16).map(lambda v: v / 8.0)
_point = st.tuples(_coord, _coord)


@settings(max_examples=150, deadline=None)
@given(segs=st.lists(st.tuples(_point, _point), min_size=1, max_size=6),
       res=st.sampled_from([1.0, 0.5, 0.25]))
def test_matches_exact_oracle_on_lattice_inputs(segs, res) -> None:
    origins = np.array([s[0] for s in segs], dtype=float)
    ends = np.array([s[1] for s in segs], dtype=float)
    origin_xy = (0.0, 0.0)
    shape = (int(12 / res), int(12 / res))
    got = _as_set(*traverse(origins, ends, origin_xy, res, shape))
    assert got == _oracle(origins, ends, origin_xy, res, shape)
    _sampled_within(origins, ends, origin_xy, res, shape, _oracle(origins, ends, origin_xy, res, shape,
                                                                  grow=Fraction(1, 10**9)))
    # The interior cover, of open squares and of squares shrunk by the grid's free-pass inset.
    for inset in (0.0, FREE_INSET_CELLS):
        got = _as_set(*traverse(origins, ends, origin_xy, res, shape, inset=inset))
        assert got == _oracle(origins, ends, origin_xy, res, shape, grow=-Fraction(inset), open_=True)


_wcoord = st.floats(min_value=-1.0, max_value=4.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=100, deadline=None)
@given(segs=st.lists(st.tuples(st.tuples(_wcoord, _wcoord), st.tuples(_wcoord, _wcoord)), min_size=1, max_size=4))
@example(segs=[((0.0, 2.0), (0.0, 0.4))])  # issue 11: the sample at t = 1 was not the end point
def test_world_coordinates_against_oracle(segs) -> None:
    """Metric cells (5 cm) and arbitrary floats: the oracle runs on the same grid-unit values."""
    origins = np.array([s[0] for s in segs], dtype=float)
    ends = np.array([s[1] for s in segs], dtype=float)
    origin_xy = (-0.35, -0.2)
    res = 0.05
    shape = (60, 70)
    got = _as_set(*traverse(origins, ends, origin_xy, res, shape))
    # The exact oracle in grid units (the conversion (p - origin) / R is the code's own).
    u0 = (origins - np.array(origin_xy)) / res
    u1 = (ends - np.array(origin_xy)) / res
    # Exact ties (a segment through a lattice point) are decided by rounding here, so the
    # result must lie between the cells the segment crosses with a margin and the cells
    # it comes within that margin of.
    eps = Fraction(1, 10**9)
    inner = _oracle(u0, u1, (0.0, 0.0), 1.0, shape, grow=-eps)
    outer = _oracle(u0, u1, (0.0, 0.0), 1.0, shape, grow=eps)
    assert inner <= got <= outer
    _sampled_within(origins, ends, origin_xy, res, shape, outer)
    for inset in (0.0, FREE_INSET_CELLS):
        got = _as_set(*traverse(origins, ends, origin_xy, res, shape, inset=inset))
        d = Fraction(inset)
        assert (_oracle(u0, u1, (0.0, 0.0), 1.0, shape, grow=-d - eps, open_=True) <= got
                <= _oracle(u0, u1, (0.0, 0.0), 1.0, shape, grow=-d + eps, open_=True))


def test_corner_crossing_includes_all_four_cells() -> None:
    ray, flat = traverse(np.array([[0.5, 0.5]]), np.array([[2.5, 2.5]]), (0.0, 0.0), 1.0, (4, 4), ordered=True)
    cells = {(f // 4, f % 4) for f in flat.tolist()}
    assert cells == {(0, 0), (1, 1), (2, 2), (0, 1), (1, 0), (1, 2), (2, 1)}


def test_segment_on_grid_line_touches_both_sides() -> None:
    _, flat = traverse(np.array([[2.0, 0.5]]), np.array([[2.0, 1.5]]), (0.0, 0.0), 1.0, (4, 4))
    cells = {(f // 4, f % 4) for f in flat.tolist()}
    assert cells == {(0, 1), (0, 2), (1, 1), (1, 2)}


def test_clips_to_grid_and_handles_far_and_degenerate_rays() -> None:
    origins = np.array([[-100.0, 1.5], [1.5, 1.5], [1e12, -1e12]])
    ends = np.array([[100.0, 1.5], [1.5, 1.5], [2e12, 5.0]])
    ray, flat = traverse(origins, ends, (0.0, 0.0), 1.0, (3, 4), ordered=True)
    assert set(flat[ray == 0].tolist()) == {4, 5, 6, 7}
    assert flat[ray == 1].tolist() == [5]
    assert not (ray == 2).any()
    assert np.all(np.diff(ray) >= 0)


def test_rejects_non_finite() -> None:
    with pytest.raises(ValueError):
        traverse(np.array([[0.0, np.nan]]), np.array([[1.0, 1.0]]), (0.0, 0.0), 1.0, (3, 3))


@settings(max_examples=100, deadline=None)
@given(segs=st.lists(st.tuples(_point, _point), min_size=1, max_size=6),
       floats=st.lists(st.tuples(st.tuples(_wcoord, _wcoord), st.tuples(_wcoord, _wcoord)), max_size=4),
       seed=st.integers(0, 2**32 - 1), density=st.sampled_from([0.0, 0.1, 0.5, 1.0]))
def test_marked_cells_are_the_marked_part_of_the_traversal(segs, floats, seed, density) -> None:
    """Lattice and arbitrary float segments, any mask, fresh and reused workspaces."""
    rng = np.random.default_rng(seed)
    pts = [s for s in segs] + [((a[0] * 3, a[1] * 3), (b[0] * 3, b[1] * 3)) for a, b in floats]
    u0 = np.array([p[0] for p in pts], dtype=float)
    u1 = np.array([p[1] for p in pts], dtype=float)
    shape = (12, 11)
    flat = traverse_cells_grid_units(u0, u1, shape)
    marked = rng.random(shape[0] * shape[1]) < density
    expected = np.sort(flat[marked[flat]])
    work = Workspace()
    # A larger batch first, so that the reused buffers are bigger than this call needs.
    big0 = rng.uniform(-2.0, 14.0, (40, 2))
    traverse_marked_cells_grid_units(big0, rng.uniform(-2.0, 14.0, (40, 2)), shape, marked, work)
    traverse_marked_cells_grid_units_numpy(big0, rng.uniform(-2.0, 14.0, (40, 2)), shape, marked, work)
    for fn in (traverse_marked_cells_grid_units, traverse_marked_cells_grid_units_numpy):
        for w in (None, work, work):
            got = fn(u0, u1, shape, marked, w)
            assert got.dtype == np.int64
            np.testing.assert_array_equal(np.sort(got), expected)


@pytest.mark.parametrize("fn", [traverse_marked_cells_grid_units, traverse_marked_cells_grid_units_numpy])
def test_marked_cells_edge_cases(fn) -> None:
    shape = (4, 5)
    marked = np.ones(20, dtype=bool)
    none = np.zeros((0, 2))
    assert fn(none, none, shape, marked).size == 0
    # Entirely outside the grid, and a diagonal through lattice corners (three cells per strip).
    out = fn(np.array([[-3.0, -1.0], [0.0, 0.0]]), np.array([[-1.0, -3.0], [4.0, 4.0]]), shape, marked)
    assert sorted(set(out.tolist())) == sorted(set(traverse_cells_grid_units(
        np.array([[0.0, 0.0]]), np.array([[4.0, 4.0]]), shape).tolist()))
    assert {0, 1, 5, 6, 7, 11, 12, 13, 17, 18, 19} == set(out.tolist())
    with pytest.raises(ValueError):
        fn(none, none, shape, np.ones(19, dtype=bool))
    with pytest.raises(ValueError):
        fn(np.array([[0.0, np.inf]]), np.array([[1.0, 1.0]]), shape, marked)
    with pytest.raises(ValueError, match="inset"):
        fn(np.array([[0.0, 0.5]]), np.array([[1.0, 1.0]]), shape, marked, inset=0.5)


def test_compiled_output_outgrows_its_buffer() -> None:
    """More marked cells than the first buffer holds (1024): the kernel runs again with room."""
    shape = (40, 40)
    marked = np.ones(1600, dtype=bool)
    u0 = np.tile([[0.5, 0.5]], (60, 1))
    u1 = np.column_stack([np.full(60, 39.5), np.linspace(0.5, 39.5, 60)])
    want = np.sort(traverse_marked_cells_grid_units_numpy(u0, u1, shape, marked, inset=FREE_INSET_CELLS))
    assert want.size > 2048
    work = Workspace()
    for _ in range(2):  # the grown buffer is then reused
        got = traverse_marked_cells_grid_units(u0, u1, shape, marked, work, inset=FREE_INSET_CELLS)
        np.testing.assert_array_equal(np.sort(got), want)


# The compiled traversal against its numpy oracle, cell for cell: rays of every kind the
# module docstring's precision rules distinguish.
_small = st.integers(min_value=-24, max_value=8 * 13 + 24).map(lambda v: v / 8.0)  # a 1/8 lattice
_line = st.integers(min_value=-2, max_value=14).map(float)  # on a grid line
_float = st.floats(min_value=-3.0, max_value=16.0, allow_nan=False, allow_infinity=False)
_far = st.floats(min_value=-1e300, max_value=1e300, allow_nan=False, allow_infinity=False)


@st.composite
def _rays(draw: st.DrawFn) -> tuple[tuple[float, float], tuple[float, float]]:
    kind = draw(st.sampled_from(["lattice", "float", "on_line", "corner", "point", "far_end", "both_far"]))
    if kind == "lattice":
        return (draw(_small), draw(_small)), (draw(_small), draw(_small))
    if kind == "float":
        return (draw(_float), draw(_float)), (draw(_float), draw(_float))
    if kind == "on_line":  # along a vertical or a horizontal grid line
        c, a, b = draw(_line), draw(_float), draw(_float)
        return ((c, a), (c, b)) if draw(st.booleans()) else ((a, c), (b, c))
    if kind == "corner":  # through lattice corners at 45 degrees (three cells per strip)
        x, y, n = draw(_line), draw(_line), draw(st.integers(-6, 6))
        sy = draw(st.sampled_from([-1.0, 1.0]))
        return (x, y), (x + n, y + sy * n)
    if kind == "point":
        p = (draw(_small), draw(_float))
        return p, p
    near = (draw(_float), draw(_float))
    far = (draw(_far), draw(_far))
    if kind == "far_end":
        return (near, far) if draw(st.booleans()) else (far, near)
    return far, (draw(_far), draw(_far))


@settings(max_examples=80, deadline=None)
@given(rays=st.lists(_rays(), min_size=1, max_size=8), rows=st.integers(1, 13), cols=st.integers(1, 13),
       seed=st.integers(0, 2**32 - 1), density=st.sampled_from([0.2, 1.0]),
       inset=st.sampled_from([None, 0.0, FREE_INSET_CELLS, 0.25]))
def test_compiled_traversal_matches_the_numpy_oracle(rays, rows, cols, seed, density, inset) -> None:
    u0 = np.array([r[0] for r in rays], dtype=float)
    u1 = np.array([r[1] for r in rays], dtype=float)
    marked = np.random.default_rng(seed).random(rows * cols) < density
    want = np.sort(traverse_marked_cells_grid_units_numpy(u0, u1, (rows, cols), marked, inset=inset))
    got = traverse_marked_cells_grid_units(u0, u1, (rows, cols), marked, inset=inset)
    np.testing.assert_array_equal(np.sort(got), want)
    # Each ray alone gives its part of the batch (no dependence on the batch).
    alone = [traverse_marked_cells_grid_units(u0[i:i + 1], u1[i:i + 1], (rows, cols), marked, inset=inset)
             for i in range(len(rays))]
    np.testing.assert_array_equal(np.sort(np.concatenate(alone)), want)


@pytest.mark.parametrize("inset", [0.0, FREE_INSET_CELLS])
def test_interior_cover_leaves_out_corners_edges_and_points(inset: float) -> None:
    """The interior cover (a ray's free pass): through a corner only the cells travelled
    between, along a grid line none, a point none, and the same in both directions."""
    shape = (4, 4)
    cases = [(([0.5, 0.5], [2.5, 2.5]), {(0, 0), (1, 1), (2, 2)}),
             (([2.0, 0.5], [2.0, 1.5]), set()),  # on the line x = 2
             (([0.0, 1.0], [3.0, 1.0]), set()),  # on the line y = 1
             (([0.5, 1.0], [3.5, 1.5]), {(1, 0), (1, 1), (1, 2), (1, 3)}),  # starts on a line
             (([1.5, 1.5], [1.5, 1.5]), set())]  # a point
    for (a, b), want in cases:
        for p0, p1 in ((a, b), (b, a)):
            _, flat = traverse(np.array([p0]), np.array([p1]), (0.0, 0.0), 1.0, shape, inset=inset)
            assert {(f // 4, f % 4) for f in flat.tolist()} == want, (p0, p1)
    # A sliver thinner than the inset is left out, a thicker one is not: a segment at depth
    # s inside column 1, along its edge x = 1.
    for depth, want in ((FREE_INSET_CELLS / 2, inset == 0.0), (2 * FREE_INSET_CELLS, True)):
        _, flat = traverse(np.array([[1.0 + depth, 0.5]]), np.array([[1.0 + depth, 2.5]]), (0.0, 0.0), 1.0,
                           shape, inset=inset)
        cells = {(f // 4, f % 4) for f in flat.tolist()}
        assert cells == ({(0, 1), (1, 1), (2, 1)} if want else set()), depth
    tip = [[0.5, 0.5], [1.5, 2.5]]
    with pytest.raises(ValueError, match="inset"):
        traverse(np.array([tip[0]]), np.array([tip[1]]), (0.0, 0.0), 1.0, shape, inset=0.5)


def _far_oracle(u0: np.ndarray, u1: np.ndarray, shape: tuple[int, int], grow: Fraction) -> set[tuple[int, int]]:
    """Exact closed cover over every cell of a small grid (no float prefilter: far ends)."""
    rows, cols = shape
    out = set()
    for i, (a, b) in enumerate(zip(u0, u1)):
        p0 = (Fraction(float(a[0])), Fraction(float(a[1])))
        p1 = (Fraction(float(b[0])), Fraction(float(b[1])))
        for r in range(rows):
            for c in range(cols):
                if _segment_touches_square(p0, p1, (c - grow, r - grow), (c + 1 + grow, r + 1 + grow)):
                    out.add((i, r * cols + c))
    return out


@settings(max_examples=60, deadline=None)
@given(near=st.tuples(st.floats(-2.0, 10.0), st.floats(-2.0, 10.0)),
       through=st.tuples(st.floats(0.0, 8.0), st.floats(0.0, 8.0)),
       exponent=st.floats(14.0, 307.5), both_far=st.booleans(), reverse=st.booleans())
def test_far_end_points_keep_the_cells(near, through, exponent, both_far, reverse) -> None:
    """Issue 11: with one end (or both) up to 1e307 grid units away, the cells are still
    those of the exact segment (within the 1e-9 bracket); crossings computed from an
    unclipped far end were wrong past about 1e14 and overflowed past 1e154."""
    shape = (8, 8)
    near_p = np.array(near)
    d = np.array(through) - near_p
    if not np.any(d):
        d = np.array([1.0, 0.3])
    far = near_p + d / np.max(np.abs(d)) * 10.0 ** exponent
    if not np.all(np.isfinite(far)):
        return
    start = near_p - d / np.max(np.abs(d)) * 10.0 ** exponent if both_far else near_p
    u0, u1 = (far[None, :], start[None, :]) if reverse else (start[None, :], far[None, :])
    ray, flat = traverse(u0, u1, (0.0, 0.0), 1.0, shape)
    got = _as_set(ray, flat)
    eps = Fraction(1, 10**9)
    assert _far_oracle(u0, u1, shape, -eps) <= got <= _far_oracle(u0, u1, shape, eps)
    for inset in (0.0, FREE_INSET_CELLS):
        _, flat = traverse(u0, u1, (0.0, 0.0), 1.0, shape, inset=inset)
        assert {(0, f) for f in flat.tolist()} <= got


def test_far_end_points_regressions() -> None:
    """Pinned cases: a diagonal between ends 1e155 away (overflowed: no cells at all), a
    segment from 2.8e15 into the grid (cancellation: wrong cells), others from and to 1e15
    and 1e300."""
    shape = (8, 8)
    cases = [((1e155, 1e155), (-1e155, -1e155)), ((-1e15, -1e15 + 0.5), (1e15, 1e15 + 0.5)),
             ((1e15 + 0.3, 3.7), (2.5, 1.25)), ((3.25, 2.5), (1e300, -3e299)), ((-3e14, 2.2), (4e14, 3.1)),
             ((386847858091364.75, 2831478082246548.5), (4.160685855478787, 0.15865612470770318))]
    eps = Fraction(1, 10**9)
    for a, b in cases:
        u0, u1 = np.array([a]), np.array([b])
        got = _as_set(*traverse(u0, u1, (0.0, 0.0), 1.0, shape))
        assert _far_oracle(u0, u1, shape, -eps) <= got <= _far_oracle(u0, u1, shape, eps), (a, b)
        assert got, (a, b)

"""Gamma (13) against brute force: exact rational segment/square tests plus dense sampling."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.traversal import Workspace, traverse, traverse_cells_grid_units, traverse_marked_cells_grid_units


def _segment_touches_square(p0: tuple[Fraction, Fraction], p1: tuple[Fraction, Fraction],
                            lo: tuple[Fraction, Fraction], hi: tuple[Fraction, Fraction]) -> bool:
    """Exact Liang-Barsky: does the closed segment meet the closed box [lo, hi]?"""
    t0, t1 = Fraction(0), Fraction(1)
    for axis in range(2):
        d = p1[axis] - p0[axis]
        if d == 0:
            if p0[axis] < lo[axis] or p0[axis] > hi[axis]:
                return False
            continue
        ta = (lo[axis] - p0[axis]) / d
        tb = (hi[axis] - p0[axis]) / d
        if ta > tb:
            ta, tb = tb, ta
        t0 = max(t0, ta)
        t1 = min(t1, tb)
        if t0 > t1:
            return False
    return True


def _oracle(origins, ends, origin_xy, res, shape, grow: Fraction = Fraction(0)) -> set[tuple[int, int]]:
    """Exact brute force over every cell in the (grown) bounding box of each segment.

    ``grow`` (grid units) enlarges (> 0) or shrinks (< 0) every cell square.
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
            if _segment_touches_square(p0, p1, lo, hi):
                out.add((i, row * cols + col))
    return out


def _sampled(origins, ends, origin_xy, res, shape, n=400) -> set[tuple[int, int]]:
    """Cells of densely sampled points: always a subset of the supercover."""
    rows, cols = shape
    out: set[tuple[int, int]] = set()
    t = np.linspace(0.0, 1.0, n)
    for i, (a, b) in enumerate(zip(origins, ends)):
        pts = np.asarray(a)[None, :] + t[:, None] * (np.asarray(b) - np.asarray(a))[None, :]
        col = np.floor((pts[:, 0] - origin_xy[0]) / res).astype(int)
        row = np.floor((pts[:, 1] - origin_xy[1]) / res).astype(int)
        ok = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        out |= {(i, int(rr) * cols + int(cc)) for rr, cc in zip(row[ok], col[ok])}
    return out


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
    assert _sampled(origins, ends, origin_xy, res, shape) <= got


_wcoord = st.floats(min_value=-1.0, max_value=4.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=100, deadline=None)
@given(segs=st.lists(st.tuples(st.tuples(_wcoord, _wcoord), st.tuples(_wcoord, _wcoord)), min_size=1, max_size=4))
def test_world_coordinates_against_oracle(segs) -> None:
    """Metric cells (5 cm) and arbitrary floats: the oracle runs on the same grid-unit values."""
    origins = np.array([s[0] for s in segs], dtype=float)
    ends = np.array([s[1] for s in segs], dtype=float)
    origin_xy = (-0.35, -0.2)
    res = 0.05
    shape = (60, 70)
    got = _as_set(*traverse(origins, ends, origin_xy, res, shape))
    assert _sampled(origins, ends, origin_xy, res, shape) <= got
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
    for w in (None, work, work):
        got = traverse_marked_cells_grid_units(u0, u1, shape, marked, w)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(np.sort(got), expected)


def test_marked_cells_edge_cases() -> None:
    shape = (4, 5)
    marked = np.ones(20, dtype=bool)
    none = np.zeros((0, 2))
    assert traverse_marked_cells_grid_units(none, none, shape, marked).size == 0
    # Entirely outside the grid, and a diagonal through lattice corners (three cells per strip).
    out = traverse_marked_cells_grid_units(np.array([[-3.0, -1.0], [0.0, 0.0]]),
                                           np.array([[-1.0, -3.0], [4.0, 4.0]]), shape, marked)
    assert sorted(set(out.tolist())) == sorted(set(traverse_cells_grid_units(
        np.array([[0.0, 0.0]]), np.array([[4.0, 4.0]]), shape).tolist()))
    assert {0, 1, 5, 6, 7, 11, 12, 13, 17, 18, 19} == set(out.tolist())
    with pytest.raises(ValueError):
        traverse_marked_cells_grid_units(none, none, shape, np.ones(19, dtype=bool))
    with pytest.raises(ValueError):
        traverse_marked_cells_grid_units(np.array([[0.0, np.inf]]), np.array([[1.0, 1.0]]), shape, marked)

"""The corridor hot-loop kernels against the code path they replaced (main 21a30ad, kept here verbatim as the
reference): the grid-bucketed crop `_local_points` and the cell-grouped greedy sweep `_greedy_planes` must give
the same points, distances and shifts, and the same planes bit for bit, in both passes (segment metric and
ellipsoid metric), on pillar and forest maps and on lattice maps whose points tie exactly in distance (the
tie goes to the earlier input point in both). Their face hints must certify every point.
"""

from __future__ import annotations

import numba
import numpy as np
import pytest

import maps
from allocgen.pipeline import polytope as P
from allocgen.pipeline.config import CorridorConfig, TileConfig
from allocgen.pipeline.corridors import (
    _EVERYWHERE,
    CELL_POINTS,
    SEED_MARGIN,
    _bucket,
    _greedy_planes,
    _local_points,
    local_box,
)

SIZE = np.array(TileConfig().size)
RS = TileConfig().safety_radius


@numba.njit(cache=True, inline="always")
def old_metric_image(q: np.ndarray, i: int, center: np.ndarray, metric: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """v = q_i - center and w = metric @ v, component by component (the ellipsoid's metric at point i)."""
    v0 = q[i, 0] - center[0]
    v1 = q[i, 1] - center[1]
    v2 = q[i, 2] - center[2]
    w0 = metric[0, 0] * v0 + metric[0, 1] * v1 + metric[0, 2] * v2
    w1 = metric[1, 0] * v0 + metric[1, 1] * v1 + metric[1, 2] * v2
    w2 = metric[2, 0] * v0 + metric[2, 1] * v1 + metric[2, 2] * v2
    return v0, v1, v2, w0, w1, w2


@numba.njit(cache=True)
def old_plane_normal(
    q: np.ndarray, i: int, shift: np.ndarray, dist: np.ndarray, closest: np.ndarray, a: np.ndarray, b: np.ndarray,
    center: np.ndarray, metric: np.ndarray, use_metric: bool, seed_margin: float, out: np.ndarray,
) -> None:
    """The normal of point i's plane into `out`: the ellipsoid's tangent direction when its plane keeps the
    seed segment seed_margin inside, else the direction from the closest seed point (always keeps it inside)."""
    if use_metric:
        _, _, _, w0, w1, w2 = old_metric_image(q, i, center, metric)
        wn = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if wn > 0.0:
            w0 /= wn
            w1 /= wn
            w2 /= wn
            off = w0 * q[i, 0] + w1 * q[i, 1] + w2 * q[i, 2] - shift[i] - seed_margin
            if w0 * a[0] + w1 * a[1] + w2 * a[2] <= off and w0 * b[0] + w1 * b[1] + w2 * b[2] <= off:
                out[0] = w0
                out[1] = w1
                out[2] = w2
                return
    for k in range(3):
        out[k] = (q[i, k] - closest[i, k]) / dist[i]


@numba.njit(cache=True)
def old_seed_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of each point to the segment [a, b] and the closest segment points."""
    n = q.shape[0]
    ab = b - a
    l2 = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2]
    dist = np.empty(n)
    closest = np.empty((n, 3))
    for i in range(n):
        t = 0.0
        if l2 > 0.0:
            t = ((q[i, 0] - a[0]) * ab[0] + (q[i, 1] - a[1]) * ab[1] + (q[i, 2] - a[2]) * ab[2]) / l2
            t = min(max(t, 0.0), 1.0)
        d2 = 0.0
        for k in range(3):
            closest[i, k] = a[k] + t * ab[k]
            d2 += (q[i, k] - closest[i, k]) ** 2
        dist[i] = np.sqrt(d2)
    return dist, closest


@numba.njit(cache=True)
def old_greedy_planes(
    q: np.ndarray,
    shift: np.ndarray,
    dist: np.ndarray,
    closest: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    center: np.ndarray,
    metric: np.ndarray,
    use_metric: bool,
    box: np.ndarray,
    seed_margin: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Separating planes for the points q (one inflation pass), nearest first in the chosen metric, and for
    each point the row of [box; planes] that keeps it out (the certificate `_uncertified` checks first).

    Plane of point i: normal n_i, offset n_i.q_i - shift_i. A point is done when some plane (or
    box face) has n.q - b >= shift, i.e. its ball of radius shift lies outside. The points still
    active are kept compacted in index order (contiguous coordinates, so each sweep is one linear
    pass), and a normal is computed only for the points that get a plane.
    """
    n_pts = q.shape[0]
    n_box = box.shape[0]
    by = np.empty(n_pts, dtype=np.int64)
    # active points (not kept out by a box face), in index order, with their keys
    idx = np.empty(n_pts, dtype=np.int64)
    xs = np.empty(n_pts)
    ys = np.empty(n_pts)
    zs = np.empty(n_pts)
    ss = np.empty(n_pts)
    ks = np.empty(n_pts)
    n_active = 0
    best = -1
    for i in range(n_pts):
        out = -1
        for f in range(n_box):
            if box[f, 0] * q[i, 0] + box[f, 1] * q[i, 1] + box[f, 2] * q[i, 2] - box[f, 3] >= shift[i]:
                out = f
                break
        if out >= 0:
            by[i] = out
            continue
        if use_metric:
            v0, v1, v2, w0, w1, w2 = old_metric_image(q, i, center, metric)
            key = v0 * w0 + v1 * w1 + v2 * w2
        else:
            key = dist[i]
        idx[n_active] = i
        xs[n_active] = q[i, 0]
        ys[n_active] = q[i, 1]
        zs[n_active] = q[i, 2]
        ss[n_active] = shift[i]
        ks[n_active] = key
        if best < 0 or key < ks[best]:
            best = n_active
        n_active += 1
    planes = np.empty((n_active, 4))
    normal = np.empty(3)
    n_planes = 0
    while n_active > 0:
        i_best = idx[best]
        old_plane_normal(q, i_best, shift, dist, closest, a, b, center, metric, use_metric, seed_margin, normal)
        p0, p1, p2 = normal[0], normal[1], normal[2]
        off = p0 * q[i_best, 0] + p1 * q[i_best, 1] + p2 * q[i_best, 2] - shift[i_best]
        planes[n_planes, 0] = p0
        planes[n_planes, 1] = p1
        planes[n_planes, 2] = p2
        planes[n_planes, 3] = off
        row = n_box + n_planes
        by[i_best] = row
        n_planes += 1
        kept = 0
        nxt = -1  # the sweep also finds the nearest remaining point (the first of equal keys)
        for j in range(n_active):
            if j == best:
                continue
            if p0 * xs[j] + p1 * ys[j] + p2 * zs[j] - off < ss[j]:
                idx[kept] = idx[j]
                xs[kept] = xs[j]
                ys[kept] = ys[j]
                zs[kept] = zs[j]
                ss[kept] = ss[j]
                ks[kept] = ks[j]
                if nxt < 0 or ks[kept] < ks[nxt]:
                    nxt = kept
                kept += 1
            else:
                by[idx[j]] = row
        n_active = kept
        best = nxt
    return planes[:n_planes].copy(), by


def old_path(points, a, b, lo, hi, center, metric, use_metric, RS=RS):
    """What inflate did before: crop in input order, seed distances, shifts, the greedy sweep with the box."""
    c_lo, c_hi = lo - RS, hi + RS
    q = points[np.all((points >= c_lo) & (points <= c_hi), axis=1)]
    dist, closest = old_seed_distance(q, a, b)
    shift = np.minimum(RS, dist - SEED_MARGIN)
    planes, by = old_greedy_planes(q, shift, dist, closest, a, b, center, metric, use_metric, P.box_hpoly(lo, hi),
                                   SEED_MARGIN)
    return q, dist, shift, planes


def compare(points, a, b, cell_points=CELL_POINTS, passes=2, RS=RS) -> int:
    """Both paths on one seed, both passes (the ellipsoid of pass 1 from pass 0's polytope); the planes made."""
    lo, hi = local_box(CorridorConfig(), SIZE, a, b)
    grid = _bucket(points, *_EVERYWHERE, cell_points)
    q, rank, dist, shift, seg, groups, by_box = _local_points(*grid, lo, hi, lo - RS, hi + RS, RS, a, b,
                                                                      SEED_MARGIN)
    order = np.argsort(rank, kind="stable")
    center, metric, made = 0.5 * (a + b), np.eye(3), 0
    for it in range(passes):
        q_old, dist_old, shift_old, planes_old = old_path(points, a, b, lo, hi, center, metric, it > 0, RS)
        np.testing.assert_array_equal(q[order], q_old)
        np.testing.assert_array_equal(points[rank], q)  # ranks are input indices
        np.testing.assert_array_equal(dist[order], dist_old)
        np.testing.assert_array_equal(shift[order], shift_old)
        planes, by = _greedy_planes(q, rank, seg, groups, by_box, shift, dist, a, b, center, metric, it > 0, 6,
                                    SEED_MARGIN)
        assert planes.shape == planes_old.shape and planes.tobytes() == planes_old.tobytes()
        h = np.vstack([P.box_hpoly(lo, hi), planes])
        if len(q):
            assert np.all(np.einsum("ij,ij->i", h[by, :3], q) - h[by, 3] >= shift - 1e-9)  # hints certify
        made += len(planes)
        ac = P.analytic_center(h, 0.5 * (a + b))
        if ac is None:
            break
        center, metric = ac
    return made


def seeds(rng, points, n):
    out = []
    while len(out) < n:
        a = rng.uniform(-4.5, 4.5, 3) * [1, 1, 0.4]
        b = a + rng.normal(size=3) * 0.8
        if len(points) == 0 or np.min(np.linalg.norm(points - a, axis=1)) > RS + 0.05:
            out.append((a, b))
    return out


@pytest.mark.parametrize("kind", ["pillars", "forest"])
def test_same_points_and_planes_as_the_old_path(kind) -> None:
    rng = np.random.default_rng(5)
    points = maps.pillars(rng, 30) if kind == "pillars" else maps.forest(rng, 0.15)
    made = sum(compare(points, a, b) for a, b in seeds(rng, points, 8))
    assert made > 50


def test_exact_ties_go_to_the_earlier_point() -> None:
    # a lattice symmetric about the seed axis: many points at exactly the same distance from it
    g = np.arange(-30, 31) * 0.1
    x, y = np.meshgrid(g, g, indexing="ij")
    wall = np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.6)], axis=1)
    points = np.vstack([wall, wall * [1, 1, -1]])
    a, b = np.array([-0.5, 0.0, 0.0]), np.array([0.5, 0.0, 0.0])
    d, _ = old_seed_distance(points, a, b)
    assert len(d) - len(np.unique(d)) > 1000  # ties indeed
    for perm_seed in (None, 1, 2):  # the input order decides the ties, in both paths
        pts = points if perm_seed is None else points[np.random.default_rng(perm_seed).permutation(len(points))]
        for cell_points in (4, CELL_POINTS, 1e9):
            assert compare(pts, a, b, cell_points) > 0


def test_degenerate_point_sets() -> None:
    a, b = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    compare(np.empty((0, 3)), a, b)
    compare(np.array([[0.5, 0.0, 1.0]]), a, b)  # one point
    compare(np.array([[0.5, 0.0, 1.0]] * 5), a, b)  # duplicates
    flat = np.stack([np.linspace(-3, 3, 200), np.zeros(200), np.full(200, 0.8)], axis=1)
    compare(flat, a, b)  # all points on a line: a flat grid
    compare(np.vstack([flat, [[np.nan, 0.0, 0.0]]]), a, b)  # a NaN point is cropped away as before


def test_bucket_crops_like_a_box_test() -> None:
    rng = np.random.default_rng(2)
    points = np.vstack([maps.pillars(rng, 20), [[np.nan, 0.0, 0.0], [0.0, np.inf, 0.0]]])
    lo, hi = np.array([-3.0, -2.0, -1.0]), np.array([2.5, 4.0, 1.5])
    sorted_pts, rank, start, origin, dims, side = _bucket(points, lo, hi, CELL_POINTS)
    inside = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
    np.testing.assert_array_equal(np.sort(rank), inside)
    np.testing.assert_array_equal(sorted_pts, points[rank])
    assert start[-1] == len(inside) and np.all(np.diff(start) >= 0)
    for c in range(len(start) - 1):  # input order within each cell
        assert np.all(np.diff(rank[start[c]:start[c + 1]]) > 0)
    # without a box (inflate called alone): every finite point, and a grid of finite cells
    sorted_pts, rank, start, origin, dims, side = _bucket(points, *_EVERYWHERE, CELL_POINTS)
    np.testing.assert_array_equal(np.sort(rank), np.arange(len(points) - 2))
    assert np.isfinite(side) and np.all(np.isfinite(origin)) and start[-1] == len(points) - 2


def test_points_a_box_face_keeps_out() -> None:
    # radius 0.25 and box face x = 4 (seed [0, 1] on the x axis): points at x = 4.25 are in the crop box and
    # exactly 0.25 outside the face, so the box keeps them out (by_box) and they skip the greedy sweep
    rng = np.random.default_rng(4)
    a, b = np.zeros(3), np.array([1.0, 0.0, 0.0])
    lo, hi = local_box(CorridorConfig(), SIZE, a, b)
    assert hi[0] == 4.0
    face = np.column_stack([np.full(50, 4.25), rng.uniform(-2, 2, 50), rng.uniform(-2, 2, 50)])
    points = np.vstack([maps.pillars(rng, 20), face])
    points = points[rng.permutation(len(points))]
    grid = _bucket(points, *_EVERYWHERE, CELL_POINTS)
    *_, by_box = _local_points(*grid, lo, hi, lo - 0.25, hi + 0.25, 0.25, a, b, SEED_MARGIN)
    assert np.sum(by_box == 0) >= 50
    assert compare(points, a, b, RS=0.25) > 0

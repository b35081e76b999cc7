"""The corridor hot-loop kernels against the code path they replaced (main 21a30ad, kept here verbatim as the
reference): the grid-bucketed crop `_local_points` and the cell-grouped greedy sweep `_greedy_planes` must give
the same points, distances and shifts, and the same planes bit for bit, in both passes (segment metric and
ellipsoid metric), on pillar and forest maps and on lattice maps whose points tie exactly in distance (the
tie goes to the earlier input point in both). Their face hints must certify every point.
"""

from __future__ import annotations

from dataclasses import replace

import numba
import numpy as np
import pytest

import maps
from allocgen.pipeline import polytope as P
from allocgen.pipeline.config import CorridorConfig, TileConfig
from allocgen.pipeline.corridors import (
    _EVERYWHERE,
    CELL_POINTS,
    EXPANDED,
    SEED_MARGIN,
    ObstacleSet,
    _bucket,
    _bucketed,
    _greedy_sweep,
    _local_points,
    _path_points,
    local_box,
)

SIZE = np.array(TileConfig().size)
NO_EXTENT = np.empty((0, 3))  # no block centres among the points (their extents)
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


def _greedy_planes(q, rank, seg, groups, by_box, shift, dist, a, b, center, metric, use_metric, n_box, seed_margin):
    """`_greedy_sweep` over plain points (no block centres): (planes, the keeping row per point)."""
    no_blocks = (np.empty(0), np.empty((0, 3)), np.zeros(1, dtype=np.int64), np.empty((0, 3)), np.empty(0, dtype=np.int64))
    planes, by, *_ = _greedy_sweep(q, rank, seg, groups, by_box, shift, dist, a, b, center, metric, use_metric, n_box,
                                   seed_margin, np.full(len(q), -1), no_blocks, np.empty((0, 4)), 0.0)
    return planes, by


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
    grid = _bucket(points, np.full(len(points), -1), *_EVERYWHERE, cell_points)
    q, rank, dist, shift, seg, groups, by_box, _, _ = _local_points(*grid, lo, hi, lo - RS, hi + RS, RS, a, b,
                                                                      SEED_MARGIN, NO_EXTENT)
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
    sorted_pts, blk, rank, start, origin, dims, side = _bucket(points, np.full(len(points), -1), lo, hi, CELL_POINTS)
    inside = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
    np.testing.assert_array_equal(np.sort(rank), inside)
    np.testing.assert_array_equal(sorted_pts, points[rank])
    assert start[-1] == len(inside) and np.all(np.diff(start) >= 0)
    for c in range(len(start) - 1):  # input order within each cell
        assert np.all(np.diff(rank[start[c]:start[c + 1]]) > 0)
    # without a box (inflate called alone): every finite point, and a grid of finite cells
    sorted_pts, blk, rank, start, origin, dims, side = _bucket(points, np.full(len(points), -1), *_EVERYWHERE, CELL_POINTS)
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
    grid = _bucket(points, np.full(len(points), -1), *_EVERYWHERE, CELL_POINTS)
    by_box = _local_points(*grid, lo, hi, lo - 0.25, hi + 0.25, 0.25, a, b, SEED_MARGIN, NO_EXTENT)[6]
    assert np.sum(by_box == 0) >= 50
    assert compare(points, a, b, RS=0.25) > 0


def blocked_sweeps(points, a, b, block, passes=2):
    """Both passes of one seed twice: over the plain points (`_greedy_planes`) and over `ObstacleSet.of(points,
    block)` (block centres far from the seed, members near it; `_greedy_sweep`); the planes of each pass, and
    what the blocked sweeps did: centres kept out whole, centres expanded, members that entered."""
    lo, hi = local_box(CorridorConfig(), SIZE, a, b)
    plain = _bucketed(points)
    obstacles = ObstacleSet.of(points, block)
    o = obstacles
    reach = CorridorConfig().local_box + RS + SEED_MARGIN
    pts, blk, rank = _path_points(o.exact, o.exact_rank, o.centres, o.radius, o.starts, o.members, o.member_rank,
                                  np.stack([a, b]), RS + SEED_MARGIN, np.minimum(a, b) - reach, np.maximum(a, b) + reach)
    grouped = _bucketed(pts, blk, rank, o.blocks())
    box = P.box_hpoly(lo, hi)
    runs = []
    for grid in (plain, grouped):
        c = RS + grid[8]
        q, q_rank, dist, shift, seg, groups, by_box, _, q_blk = _local_points(*grid[:7], lo, hi, lo - c, hi + c, RS, a, b,
                                                                               SEED_MARGIN, o.extent)
        center, metric, out = 0.5 * (a + b), np.eye(3), []
        for it in range(passes):
            planes, by, xq, xshift, xby = _greedy_sweep(q, q_rank, seg, groups, by_box, shift, dist, a, b, center,
                                                        metric, it > 0, 6, SEED_MARGIN, q_blk, o.blocks(), box, RS)
            h = np.vstack([box, planes])
            # every plain point and every entered member is kept out by its row; a centre kept out whole: every
            # point of its box, so its members' balls of radius RS (their own shift: the block is far)
            live = by != EXPANDED
            ext = np.where((q_blk >= 0)[:, None], o.extent[np.maximum(q_blk, 0)] if len(o.extent) else 0.0, 0.0)
            support = np.einsum("ij,ij->i", np.abs(h[by[live], :3]), ext[live])
            assert np.all(np.einsum("ij,ij->i", h[by[live], :3], q[live]) - h[by[live], 3] - support >= shift[live] - 1e-9)
            if len(xq):
                assert np.all(np.einsum("ij,ij->i", h[xby, :3], xq) - h[xby, 3] >= xshift - 1e-9)
            out.append((planes, int(np.sum((q_blk >= 0) & live)), int(np.sum(by == EXPANDED)), len(xq)))
            ac = P.analytic_center(h, 0.5 * (a + b))
            if ac is None:
                break
            center, metric = ac
        runs.append(out)
    return runs


@pytest.mark.parametrize("kind", ["forest", "lattice"])
def test_block_centres_give_the_planes_of_their_members(kind) -> None:
    rng = np.random.default_rng(7)
    if kind == "forest":
        points = maps.forest(rng, 0.15)
        cases = seeds(rng, points, 6)
    else:  # lattice walls: members of one block tie exactly in distance with each other and with other blocks
        g = np.arange(-30, 31) * 0.1
        x, y = np.meshgrid(g, g, indexing="ij")
        wall = np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.6)], axis=1)
        points = np.vstack([wall, wall * [1, 1, -1], wall[:, [0, 2, 1]] * [1, 2, 1]])
        points = points[rng.permutation(len(points))]
        cases = [(np.array([-0.5, 0.0, 0.0]), np.array([0.5, 0.0, 0.0])), (np.array([0.0, -0.3, 0.1]), np.array([0.2, 0.4, -0.1]))]
    kept_whole = expanded = entered = 0
    for block in (0.2, 0.4, 1.0):
        for a, b in cases:
            plain, grouped = blocked_sweeps(points, a, b, block)
            assert len(plain) == len(grouped)
            for (p_planes, *_), (g_planes, k, e, n) in zip(plain, grouped):
                assert p_planes.shape == g_planes.shape and p_planes.tobytes() == g_planes.tobytes()
                kept_whole, expanded, entered = kept_whole + k, expanded + e, entered + n
    # the blocked path did both things it can do with a centre
    assert kept_whole > 100 and expanded > 10 and entered > expanded


def test_blocks_corridors_equal_the_points_corridors_on_scanned_and_random_tiles() -> None:
    """cover_path with the pipeline's ObstacleSet (made once per tile) against the plain points, path for path."""
    from allocgen.pipeline.collision import CollisionModel
    from allocgen.pipeline.config import PathConfig, QueryConfig
    from allocgen.pipeline.corridors import cover_path
    from allocgen.pipeline.paths import plan_path
    from allocgen.pipeline.queries import sample_queries
    from allocgen.pipeline.rng import stream

    tc = TileConfig()
    rng = np.random.default_rng(3)
    # a scanned-looking tile: a forest whose far half (x > 2) and everything above 1.5 m are unknown space
    shape = np.ceil(np.asarray(tc.size) / tc.grid_resolution - 1e-9).astype(int)
    centres = (np.indices(shape).reshape(3, -1).T + 0.5) * tc.grid_resolution - np.asarray(tc.size) / 2
    unknown = ((centres[:, 0] > 2.0) | (centres[:, 2] > 1.5)).reshape(shape)
    same = compared = 0
    for points, unk in ((maps.forest(rng, 0.1), unknown), (maps.pillars(rng, 30), None)):
        model = CollisionModel.build(points, tc.size, tc.grid_resolution, tc.safety_radius, unknown=unk)
        obstacles = ObstacleSet.of(model.obstacles)
        assert len(obstacles.centres) > 0
        queries, _ = sample_queries(replace(QueryConfig(), per_tile=6), model, 3, 4.0, 6.0, stream(1, "q"), 0)
        for q in queries:
            path = plan_path(PathConfig(), model, q, stream(1, "p", q.index))
            if isinstance(path, str):
                continue
            x = cover_path(CorridorConfig(), model.obstacles, SIZE, RS, path)
            y = cover_path(CorridorConfig(), obstacles, SIZE, RS, path)
            compared += 1
            if isinstance(x, str):
                same += x == y
            else:
                same += not isinstance(y, str) and len(x.hpolys) == len(y.hpolys) and all(
                    u.tobytes() == v.tobytes() for u, v in zip(x.hpolys, y.hpolys))
    assert compared >= 6 and same == compared


def test_a_block_centre_just_beyond_the_far_limit_changes_nothing() -> None:
    """A two-point block whose centre sits within a hair of the far limit (where its distance bound loses 1e-9), and a
    plain point whose plane almost keeps a member out (by less than 1e-9): with a centre whose shift fell short of
    r + e, that plane kept the centre out whole and the member made no plane of its own (found by a review; the
    corridor had 6 faces, the points' 7), and with clearance_slack 0 the bound made the path a "path_clearance"
    reject."""
    from allocgen.pipeline.corridors import FAR_MARGIN, cover_path

    s = np.array([0.1, 0.2, 0.2])
    half = 0.02  # members at C -+ half * n
    e = half * (1 + 1e-12) + 1e-12
    checked = 0
    for beta in (-2e-10, 1e-11, 2e-10, 4e-10):
        for gamma in (3e-10, 5e-10, 9e-10):
            c_dist = RS + SEED_MARGIN + e + FAR_MARGIN + beta
            theta = np.sqrt(2 * gamma / c_dist)  # the member's margin to the plain point's plane ~ gamma
            n = np.array([np.cos(theta), np.sin(theta), 0.0])
            centre = s + c_dist * np.array([1.0, 0.0, 0.0])
            points = np.array([s + 0.25 * n, centre - half * n, centre + half * n])
            for cfg in (CorridorConfig(), replace(CorridorConfig(), iterations=1),
                        replace(CorridorConfig(), clearance_slack=0.0)):
                plain = cover_path(cfg, points, SIZE, RS, s[None])
                grouped = cover_path(cfg, ObstacleSet.of(points), SIZE, RS, s[None])
                if isinstance(plain, str):
                    assert plain == grouped
                else:
                    assert not isinstance(grouped, str), grouped
                    assert [h.tobytes() for h in plain.hpolys] == [h.tobytes() for h in grouped.hpolys], (beta, gamma)
                checked += 1
    assert checked == 36


def test_obstacle_set_of_non_finite_and_huge_points() -> None:
    """NaN and inf points are dropped, points beyond the cubes' int64 keys stay plain (no cast warning), and the
    corridor is the plain points' one."""
    import warnings

    from allocgen.pipeline.corridors import cover_path

    rng = np.random.default_rng(2)
    points = np.vstack([maps.pillars(rng, 20), [[np.nan, 0, 0], [np.inf, 1, 1], [1e19, 0, 0], [-4e18, 2, 2]]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        o = ObstacleSet.of(points)
    assert len(o.exact) + len(o.members) == len(points) - 2 and {len(points) - 2, len(points) - 1} <= set(o.exact_rank)
    path = np.array([[-4.0, -4.0, 0.0], [4.0, 4.0, 0.0]])
    plain, grouped = cover_path(CorridorConfig(), points, SIZE, RS, path), cover_path(CorridorConfig(), o, SIZE, RS, path)
    assert isinstance(plain, str) and plain == grouped or [h.tobytes() for h in plain.hpolys] == [
        h.tobytes() for h in grouped.hpolys]

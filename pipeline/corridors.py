"""The `corridors` stage: a chain of overlapping convex polytopes (a safe flight corridor) around a path.

GCOPTER's convex cover (Wang et al. 2022) with FIRI-style inflation (Wang et al. 2024):
1. walk the path in steps of `cfg.step` metres; each step is a seed segment [a, b];
2. inflate a polytope around the seed inside a local box (seed bounds +- `cfg.local_box`, cut
   to the tile box) from the obstacle points in that box:
   - pass 0 ("segment metric"): every point q gets the plane through q with normal from the
     closest seed point c(q) to q; points are taken nearest-first, each chosen plane discards
     the points it already keeps out (Liu et al. 2017 / FIRI's restrictive inflation);
   - passes 1.. ("ellipsoid metric"): the same greedy sweep, ordered by the distance in the
     metric of an ellipsoid inscribed in the previous polytope and with that ellipsoid's
     tangent planes, falling back to the pass-0 plane of a point when the tangent plane would
     cut the seed. FIRI uses the maximum-volume inscribed ellipsoid (an SOCP); we use the
     Dikin ellipsoid at the analytic centre (a few Newton steps), which is inscribed and
     follows the polytope's shape. The choice only steers the shape: safety does not depend on it;
3. keep obstacles at the safety radius where the path allows it: the plane of point q is shifted by
   s(q) = min(safety_radius, dist(q, seed) - SEED_MARGIN) toward the seed, and a point counts as
   kept out only by a plane with n.q - b >= s(q). The seed itself must stay SEED_MARGIN inside
   (the labels stage needs the start, the goal and the waypoints strictly inside), so a polytope
   cannot keep an obstacle as far as the path is: what holds is
       dist(q, polytope) >= min(safety_radius, dist(q, path) - SEED_MARGIN)   for every point q,
   i.e. corridor clearance >= min(safety_radius, path clearance - SEED_MARGIN). A path whose true
   clearance is below safety_radius (grid-checked paths can be ~half a cell closer) thus still gets
   a corridor; one closer than safety_radius - cfg.clearance_slack + SEED_MARGIN to a point is
   rejected ("path_clearance"), so every corridor keeps every obstacle point at least
   safety_radius - cfg.clearance_slack away (0.2 m by default);
4. prune redundant half-spaces (clip a box by every face in turn: a face that cuts nothing off
   is redundant, `polytope.clip_prune`; the same faces as the dual convex hull), insert a
   bridging polytope (seed: the junction point) where consecutive polytopes overlap with a
   Chebyshev radius below `cfg.min_overlap`, then drop polytopes that later ones make redundant
   (GCOPTER's shortCut).

Step 2 reads the points through an `ObstacleSet` (made once per tile): points grouped in 0.4 m cubes, a
cube the path keeps far entering each inflation as the box of its members (kept out when its every point
is), and the greedy sweep letting the members in only when a bound of their distance makes the box the
nearest point. The planes are the ones the points give one by one, bit for bit; a scanned tile's ~80k points
(most of them unknown-space boundary centres) cost ~6k boxes until a plane's neighbourhood needs the members.

Every guarantee is checked before returning; a failed check is a reject reason, never a wrong
corridor: seed segments inside with SEED_MARGIN, every cropped obstacle point certified by a
face of the unpruned set (n.q - b >= s(q) - 1e-6) and the pruned set equal to it (its vertices,
computed from the pruned faces alone, satisfy every unpruned face; points outside the crop are
farther than the radius from the local box that contains the polytope), unit normals, at most
cfg.max_faces faces, consecutive overlaps with Chebyshev radius >= cfg.min_overlap, start in the
first and goal in the last polytope with SEED_MARGIN, at most cfg.max_segments polytopes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from allocgen.pipeline.config import CorridorConfig
from allocgen.pipeline.polytope import CLIP_TOL, analytic_center_kernel, chebyshev_center_fast, clip_prune_kernel
from allocgen.pipeline.records import Corridor

SEED_MARGIN = 0.02  # every face keeps this distance from the seed segment, start and goal [m]
CERT_TOL = 1e-6  # tolerance of the obstacle certificate n.q - b >= s(q) [m]
EXPANDED = -2  # the keeping row of a block centre whose members entered the sweep (`_greedy_sweep`)


@dataclass
class Polytope:
    """One inflated polytope with what later steps need: faces, vertices and an interior point."""

    h: np.ndarray  # (F, 4) unit rows [n, b]
    vertices: np.ndarray  # (V, 3)
    center: np.ndarray  # (3,) strictly interior (analytic centre)


CELL_POINTS = 48  # points per cell of the bucket grid, on average over the cropped path box


@numba.njit(cache=True, inline="always")
def _seed_point(a: np.ndarray, ab0: float, ab1: float, ab2: float, l2: float, x: float, y: float, z: float
                ) -> tuple[float, float, float]:
    """The point of the seed segment [a, a + ab] (l2 = |ab|^2) closest to (x, y, z)."""
    t = 0.0
    if l2 > 0.0:
        t = ((x - a[0]) * ab0 + (y - a[1]) * ab1 + (z - a[2]) * ab2) / l2
        t = min(max(t, 0.0), 1.0)
    return a[0] + t * ab0, a[1] + t * ab1, a[2] + t * ab2


@numba.njit(cache=True, inline="always")
def _cell_of(x: float, origin: float, side: float, dim: int) -> int:
    """The grid cell of coordinate x along one axis, clamped to [0, dim - 1] (0 for NaN)."""
    v = (x - origin) / side
    if not v >= 0.0:
        return 0
    if v >= dim:
        return dim - 1
    return int(v)


@numba.njit(cache=True)
def _bucket(
    points: np.ndarray, blk: np.ndarray, lo: np.ndarray, hi: np.ndarray, cell_points: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The finite points inside the box [lo, hi] sorted into a uniform grid (counting sort, input order kept within a
    cell), so that an inflation reads only the cells its box overlaps: (sorted points, their blocks (`ObstacleSet`:
    -1 for a plain point), their indices in `points`, cell starts, grid origin, grid dims, cell side). Cell of x:
    min(int((x - origin) / side), dims - 1) per axis, about `cell_points` points per cell over the points' bounds."""
    keep = np.empty(points.shape[0], dtype=np.int64)
    b_lo = np.full(3, np.inf)
    b_hi = np.full(3, -np.inf)
    n = 0
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        # finite points only (a finite box keeps no other anyway; the grid needs finite bounds)
        if lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2] and abs(x) + abs(y) + abs(z) < np.inf:
            keep[n] = i
            n += 1
            b_lo[0] = min(b_lo[0], x)
            b_hi[0] = max(b_hi[0], x)
            b_lo[1] = min(b_lo[1], y)
            b_hi[1] = max(b_hi[1], y)
            b_lo[2] = min(b_lo[2], z)
            b_hi[2] = max(b_hi[2], z)
    origin = np.zeros(3)
    dims = np.ones(3, dtype=np.int64)
    side = 1.0
    if n > 0:
        ext = np.maximum(b_hi - b_lo, 1e-3)
        side = max((ext[0] * ext[1] * ext[2] / max(n / cell_points, 1.0)) ** (1.0 / 3.0), 0.05)
        for k in range(3):
            dims[k] = min(int(ext[k] / side) + 1, 512)
        origin[:] = b_lo
    n_cells = dims[0] * dims[1] * dims[2]
    cell = np.empty(n, dtype=np.int64)
    start = np.zeros(n_cells + 1, dtype=np.int64)
    for j in range(n):
        i = keep[j]
        c0 = _cell_of(points[i, 0], origin[0], side, dims[0])
        c1 = _cell_of(points[i, 1], origin[1], side, dims[1])
        c2 = _cell_of(points[i, 2], origin[2], side, dims[2])
        cell[j] = (c0 * dims[1] + c1) * dims[2] + c2
        start[cell[j] + 1] += 1
    for c in range(n_cells):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    sorted_pts = np.empty((n, 3))
    sorted_blk = np.empty(n, dtype=np.int64)
    rank = np.empty(n, dtype=np.int64)
    for j in range(n):
        i = keep[j]
        p = fill[cell[j]]
        fill[cell[j]] += 1
        sorted_pts[p, 0] = points[i, 0]
        sorted_pts[p, 1] = points[i, 1]
        sorted_pts[p, 2] = points[i, 2]
        sorted_blk[p] = blk[i]
        rank[p] = i
    return sorted_pts, sorted_blk, rank, start, origin, dims, side


_EVERYWHERE = (np.full(3, -np.inf), np.full(3, np.inf))


@numba.njit(cache=True)
def _cell_range(lo: float, hi: float, origin: float, side: float, dim: int) -> tuple[int, int]:
    """The cells along one axis that can hold coordinates in [lo, hi] (`_bucket`'s cell index is monotone)."""
    if (hi - origin) / side < 0.0:
        return 0, -1
    return _cell_of(lo, origin, side, dim), _cell_of(hi, origin, side, dim)


@numba.njit(cache=True)
def _local_points(
    pts: np.ndarray, blk: np.ndarray, rank: np.ndarray, start: np.ndarray, origin: np.ndarray, dims: np.ndarray,
    side: float, lo: np.ndarray, hi: np.ndarray, c_lo: np.ndarray, c_hi: np.ndarray, r: float,
    a: np.ndarray, b: np.ndarray, seed_margin: float, extent: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple, np.ndarray, float, np.ndarray]:
    """One pass over the grid cells (`_bucket`) the crop box [c_lo, c_hi] overlaps, for an inflation: the
    points q in the crop box with their input indices (`rank`: the order every tie is broken by), their
    distance to the seed [a, b] and shifts s = min(r, dist - seed_margin), the smallest of those distances (inf
    when none), and their blocks. A block's centre C (blk >= 0: `ObstacleSet`) stands for the box C +- extent[blk]
    holding its members until the sweep expands it: its shift is r, every member's own (the block is far), its
    tests take the box's extreme point (a face keeping the box's points' balls of radius r out keeps every
    member's out), and its "distance" is a bound below every member's, so the sweep reaches it before any of
    them: with c the seed point closest to C and u = (C - c) / |C - c|, the seed lies behind the plane through c
    normal to u, so dist(m, seed) >= u.(m - c) >= |C - c| - sum_k |u_k| extent_k. The points no face
    of the box [lo, hi] keeps out (n.q - b >= s) come first, in groups of one cell each (`seg`: where each group
    starts), with what both greedy passes share (`groups`: each group's bounding box and range of
    shifts, and the margin of a whole-group decision, far above the rounding of n.q - o for unit n and
    |o| <= scale); the others follow, with the box face that keeps them out (`by_box`, rows in
    `box_hpoly` order: +x, -x, +y, -y, +z, -z; -1 for the active ones).

    The box rows are +-unit vectors, so their test n.q - b >= s is exactly x - hi_x >= s (or lo_x - x >= s)
    in floating point.
    """
    near = np.inf
    x0, x1 = _cell_range(c_lo[0], c_hi[0], origin[0], side, dims[0])
    y0, y1 = _cell_range(c_lo[1], c_hi[1], origin[1], side, dims[1])
    z0, z1 = _cell_range(c_lo[2], c_hi[2], origin[2], side, dims[2])
    n_in = 0
    for cx in range(x0, x1 + 1):
        for cy in range(y0, y1 + 1):
            c = (cx * dims[1] + cy) * dims[2]
            n_in += start[c + z1 + 1] - start[c + z0] if z1 >= z0 else 0
    # the active points from the front, in group order; the few a box face keeps out from the back
    q = np.empty((n_in, 3))
    q_rank = np.empty(n_in, dtype=np.int64)
    dist = np.empty(n_in)
    shift = np.empty(n_in)
    by_box = np.full(n_in, -1, dtype=np.int64)
    q_blk = np.empty(n_in, dtype=np.int64)
    seg = np.empty(n_in + 1, dtype=np.int64)
    bmin = np.empty((n_in, 3))
    bmax = np.empty((n_in, 3))
    smin = np.empty(n_in)
    smax = np.empty(n_in)
    scale = 0.0
    ab0, ab1, ab2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    l2 = ab0 * ab0 + ab1 * ab1 + ab2 * ab2
    n_act = 0
    n_out = 0
    n_seg = 0
    for cx in range(x0, x1 + 1):
        for cy in range(y0, y1 + 1):
            for cz in range(z0, z1 + 1):
                c = (cx * dims[1] + cy) * dims[2] + cz
                seg[n_seg] = n_act
                lx = ly = lz = ls = np.inf
                hx = hy = hz = hs = -np.inf
                for i in range(start[c], start[c + 1]):
                    x, y, z = pts[i, 0], pts[i, 1], pts[i, 2]
                    if not (c_lo[0] <= x <= c_hi[0] and c_lo[1] <= y <= c_hi[1] and c_lo[2] <= z <= c_hi[2]):
                        continue
                    s0, s1, s2 = _seed_point(a, ab0, ab1, ab2, l2, x, y, z)
                    d = np.sqrt(((x - s0) ** 2 + (y - s1) ** 2) + (z - s2) ** 2)
                    ex = ey = ez = 0.0
                    if blk[i] >= 0:
                        ex, ey, ez = extent[blk[i], 0], extent[blk[i], 1], extent[blk[i], 2]
                        d = d - (abs(x - s0) * ex + abs(y - s1) * ey + abs(z - s2) * ez) / d - 1e-9 if d > 0.0 else -np.inf
                    s = min(r, d - seed_margin)
                    near = min(near, d)
                    f = -1
                    if (x - ex) - hi[0] >= s:  # x - 0.0 is x: a plain point's tests are what they were
                        f = 0
                    elif lo[0] - (x + ex) >= s:
                        f = 1
                    elif (y - ey) - hi[1] >= s:
                        f = 2
                    elif lo[1] - (y + ey) >= s:
                        f = 3
                    elif (z - ez) - hi[2] >= s:
                        f = 4
                    elif lo[2] - (z + ez) >= s:
                        f = 5
                    if f < 0:
                        j = n_act
                        n_act += 1
                        lx, hx = min(lx, x - ex), max(hx, x + ex)
                        ly, hy = min(ly, y - ey), max(hy, y + ey)
                        lz, hz = min(lz, z - ez), max(hz, z + ez)
                        ls, hs = min(ls, s), max(hs, s)
                        scale = max(scale, abs(x) + abs(y) + abs(z) + ex + ey + ez + abs(s))
                    else:
                        n_out += 1
                        j = n_in - n_out
                        by_box[j] = f
                    q[j, 0] = x
                    q[j, 1] = y
                    q[j, 2] = z
                    q_rank[j] = rank[i]
                    q_blk[j] = blk[i]
                    dist[j] = d
                    shift[j] = s
                if n_act > seg[n_seg]:
                    bmin[n_seg, 0], bmin[n_seg, 1], bmin[n_seg, 2] = lx, ly, lz
                    bmax[n_seg, 0], bmax[n_seg, 1], bmax[n_seg, 2] = hx, hy, hz
                    smin[n_seg], smax[n_seg] = ls, hs
                    n_seg += 1
    seg[n_seg] = n_act
    for k in range(n_out):  # the kept-out block right after the active points (the destination is never ahead)
        src, dst = n_in - n_out + k, n_act + k
        q[dst] = q[src]
        q_rank[dst] = q_rank[src]
        q_blk[dst] = q_blk[src]
        dist[dst] = dist[src]
        shift[dst] = shift[src]
        by_box[dst] = by_box[src]
    n = n_act + n_out
    by_box[:n_act] = -1
    seg = seg[: n_seg + 1].copy()
    groups = (bmin[:n_seg].copy(), bmax[:n_seg].copy(), smin[:n_seg].copy(), smax[:n_seg].copy(),
              1e-9 * (1.0 + 2.0 * scale))
    return q[:n], q_rank[:n], dist[:n], shift[:n], seg, groups, by_box[:n], near, q_blk[:n]


@numba.njit(cache=True, inline="always")
def _metric_image(q: np.ndarray, i: int, center: np.ndarray, metric: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """v = q_i - center and w = metric @ v, component by component (the ellipsoid's metric at point i)."""
    v0 = q[i, 0] - center[0]
    v1 = q[i, 1] - center[1]
    v2 = q[i, 2] - center[2]
    w0 = metric[0, 0] * v0 + metric[0, 1] * v1 + metric[0, 2] * v2
    w1 = metric[1, 0] * v0 + metric[1, 1] * v1 + metric[1, 2] * v2
    w2 = metric[2, 0] * v0 + metric[2, 1] * v1 + metric[2, 2] * v2
    return v0, v1, v2, w0, w1, w2


@numba.njit(cache=True)
def _plane_normal(
    q: np.ndarray, i: int, shift: np.ndarray, dist: np.ndarray, a: np.ndarray, b: np.ndarray,
    center: np.ndarray, metric: np.ndarray, use_metric: bool, seed_margin: float, out: np.ndarray,
) -> None:
    """The normal of point i's plane into `out`: the ellipsoid's tangent direction when its plane keeps the
    seed segment seed_margin inside, else the direction from the closest seed point (always keeps it inside)."""
    if use_metric:
        _, _, _, w0, w1, w2 = _metric_image(q, i, center, metric)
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
    ab0, ab1, ab2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    c = _seed_point(a, ab0, ab1, ab2, ab0 * ab0 + ab1 * ab1 + ab2 * ab2, q[i, 0], q[i, 1], q[i, 2])
    for k in range(3):
        out[k] = (q[i, k] - c[k]) / dist[i]


@numba.njit(cache=True, inline="always")
def _precedes(key_a: float, rank_a: int, key_b: float, rank_b: int) -> bool:
    """The sweep's order: nearer first (the smaller key), ties broken by the smaller rank."""
    return key_a < key_b or (key_a == key_b and rank_a < rank_b)


@numba.njit(cache=True, inline="always")
def _plane_span(p0: float, p1: float, p2: float, off: float, lo: np.ndarray, hi: np.ndarray, g: int) -> tuple[float, float]:
    """The least and the largest n.x - off over the box [lo[g], hi[g]] (a group's bounds), n = (p0, p1, p2)."""
    lo_v = -off
    hi_v = -off
    for k, pk in ((0, p0), (1, p1), (2, p2)):
        if pk >= 0.0:
            lo_v += pk * lo[g, k]
            hi_v += pk * hi[g, k]
        else:
            lo_v += pk * hi[g, k]
            hi_v += pk * lo[g, k]
    return lo_v, hi_v


@numba.njit(cache=True)
def _greedy_sweep(
    q: np.ndarray,
    rank: np.ndarray,
    seg: np.ndarray,
    groups: tuple,
    by_box: np.ndarray,
    shift: np.ndarray,
    dist: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    center: np.ndarray,
    metric: np.ndarray,
    use_metric: bool,
    n_box: int,
    seed_margin: float,
    blk: np.ndarray,
    blocks: tuple,
    box: np.ndarray,
    r: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Separating planes for the points q (one inflation pass), nearest first in the chosen metric, and for
    each point the row of [box; planes] that keeps it out (the certificate `_uncertified` checks first).

    Plane of point i: normal n_i, offset n_i.q_i - shift_i. A point is done when some plane (or
    box face) has n.q - b >= shift, i.e. its ball of radius shift lies outside. The next plane
    belongs to the active point of smallest key, ties to the smallest `rank` (input order).

    The points no box face keeps out come in groups of one grid cell each (`seg`, `groups` from
    `_local_points`); `by_box` holds the box row of the others. Each group keeps the positions of
    its active points (compacted in place, in input order), its bounding box, the range of its
    shifts and its nearest point. A new plane (unit n, offset o) decides a whole group from its
    bounding box when min n.x - o over the box exceeds every shift (all kept out) or max n.x - o
    stays below every shift (none), by more than a margin far above the rounding of n.q - o, so the
    decision is the one the per-point test would take; only the groups the plane crosses are swept
    point by point.

    A block centre (blk >= 0; `blocks`: `ObstacleSet.blocks`) makes
    no plane: when it is the nearest (its key is below every member's, its rank -1 below every point's) its
    members enter, each with its distance, shift and key computed as for a plain point, minus those a box
    face or an earlier plane keeps out, as a group of their own that later planes decide like a cell's group.
    So every plane is the one the members themselves would have made.
    Returns (planes, the keeping row per point, EXPANDED for an expanded centre, and the entered members'
    points, shifts and keeping rows, for the certificate).
    """
    bmin, bmax, smin, smax, margin = groups
    _, extent, starts, members, member_rank = blocks
    n_active = seg[-1]  # q[:n_active]: the active points, in group order
    n_seg = seg.shape[0] - 1
    by = by_box.copy()
    ks = np.empty(n_active)
    n_members = n_centres = 0
    for j in range(n_active):
        if use_metric:
            v0, v1, v2, w0, w1, w2 = _metric_image(q, j, center, metric)
            ks[j] = v0 * w0 + v1 * w1 + v2 * w2
        else:
            ks[j] = dist[j]
        if blk[j] >= 0:
            n_centres += 1
            n_members += starts[blk[j] + 1] - starts[blk[j]]
            if use_metric:  # |v + delta|_M >= (M v).(v + delta) / |v|_M >= |v|_M - sum_k |(M v)_k| extent_k / |v|_M
                # for v = C - center, |delta_k| <= extent_k (Cauchy-Schwarz in M); the margins exceed the rounding
                # of a member's key v.Mv
                norm = np.sqrt(max(ks[j], 0.0))
                root = -np.inf
                if norm > 0.0:
                    _, _, _, u0, u1, u2 = _metric_image(q, j, center, metric)
                    sup = abs(u0) * extent[blk[j], 0] + abs(u1) * extent[blk[j], 1] + abs(u2) * extent[blk[j], 2]
                    root = norm * (1.0 - 1e-9) - sup / norm * (1.0 + 1e-9) - 1e-9
                ks[j] = max(root, 0.0) ** 2 * (1.0 - 1e-9)
    # the members of expanded centres, x[:n_x] (point, distance, shift, key, rank, keeping row), in groups of one
    # centre each, like the cells' groups: group h holds x[xg[h]:xg[h + 1]], its active ones at
    # xlive[xg[h]:xg[h] + x_alive[h]], with their bounds, range of shifts and nearest point
    xq = np.empty((n_members, 3))
    xdist = np.empty(n_members)
    xshift = np.empty(n_members)
    xkey = np.empty(n_members)
    xrank = np.empty(n_members, dtype=np.int64)
    xby = np.full(n_members, -1, dtype=np.int64)
    xlive = np.empty(n_members, dtype=np.int64)
    xg = np.zeros(n_centres + 1, dtype=np.int64)
    x_alive = np.zeros(n_centres, dtype=np.int64)
    x_near = np.full(n_centres, -1, dtype=np.int64)
    x_lo = np.empty((n_centres, 3))
    x_hi = np.empty((n_centres, 3))
    x_smin = np.empty(n_centres)
    x_smax = np.empty(n_centres)
    n_x = 0
    n_xg = 0
    ab0, ab1, ab2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    l2 = ab0 * ab0 + ab1 * ab1 + ab2 * ab2
    # live[seg[g] : seg[g] + alive[g]]: the positions of group g's active points, increasing (compacted in place)
    live = np.arange(n_active)
    alive = np.empty(n_seg, dtype=np.int64)
    near = np.empty(n_seg, dtype=np.int64)  # position of the group's nearest active point
    for g in range(n_seg):
        nb = seg[g]
        for j in range(seg[g] + 1, seg[g + 1]):
            if _precedes(ks[j], rank[j], ks[nb], rank[nb]):
                nb = j
        alive[g] = seg[g + 1] - seg[g]
        near[g] = nb
    planes = np.empty((n_active + n_members, 4))
    normal = np.empty(3)
    n_planes = 0
    while True:
        gb = -1  # the group holding the nearest active point: smallest key, then smallest rank
        for g in range(n_seg):
            if alive[g] > 0:
                j = near[g]
                if gb < 0:
                    gb = g
                else:
                    jb = near[gb]
                    if _precedes(ks[j], rank[j], ks[jb], rank[jb]):
                        gb = g
        hb = -1  # the same among the entered members' groups
        for h in range(n_xg):
            if x_alive[h] > 0:
                k = x_near[h]
                if hb < 0 or _precedes(xkey[k], xrank[k], xkey[x_near[hb]], xrank[x_near[hb]]):
                    hb = h
        from_x = hb >= 0 and (gb < 0 or _precedes(xkey[x_near[hb]], xrank[x_near[hb]], ks[near[gb]], rank[near[gb]]))
        if gb < 0 and not from_x:
            break
        if not from_x and blk[near[gb]] >= 0:  # the nearest is a block centre: its members enter instead
            c = near[gb]
            by[c] = EXPANDED
            kept = seg[gb]
            nb = -1
            for j in range(seg[gb], seg[gb] + alive[gb]):
                p = live[j]
                if p != c:
                    live[kept] = p
                    if nb < 0 or _precedes(ks[p], rank[p], ks[nb], rank[nb]):
                        nb = p
                    kept += 1
            alive[gb] = kept - seg[gb]
            near[gb] = nb
            h = n_xg
            n_xg += 1
            xg[h] = n_x
            n_in = 0
            lx = ly = lz = ls = np.inf
            hx = hy = hz = hs = -np.inf
            for i in range(starts[blk[c]], starts[blk[c] + 1]):
                x, y, z = members[i, 0], members[i, 1], members[i, 2]
                s0, s1, s2 = _seed_point(a, ab0, ab1, ab2, l2, x, y, z)
                d = np.sqrt(((x - s0) ** 2 + (y - s1) ** 2) + (z - s2) ** 2)
                sh = min(r, d - seed_margin)
                k = n_x
                n_x += 1
                xq[k, 0], xq[k, 1], xq[k, 2] = x, y, z
                xdist[k], xshift[k], xrank[k] = d, sh, member_rank[i]
                for f in range(n_box + n_planes):  # box faces first, in their order, then the planes made so far
                    hf = box[f] if f < n_box else planes[f - n_box]
                    if hf[0] * x + hf[1] * y + hf[2] * z - hf[3] >= sh:
                        xby[k] = f
                        break
                if xby[k] >= 0:
                    continue
                if use_metric:
                    v0, v1, v2, w0, w1, w2 = _metric_image(xq, k, center, metric)
                    xkey[k] = v0 * w0 + v1 * w1 + v2 * w2
                else:
                    xkey[k] = d
                xlive[xg[h] + n_in] = k
                n_in += 1
                lx, hx = min(lx, x), max(hx, x)
                ly, hy = min(ly, y), max(hy, y)
                lz, hz = min(lz, z), max(hz, z)
                ls, hs = min(ls, sh), max(hs, sh)
                nb = x_near[h]
                if nb < 0 or _precedes(xkey[k], xrank[k], xkey[nb], xrank[nb]):
                    x_near[h] = k
            xg[h + 1] = n_x
            x_alive[h] = n_in
            x_lo[h, 0], x_lo[h, 1], x_lo[h, 2] = lx, ly, lz
            x_hi[h, 0], x_hi[h, 1], x_hi[h, 2] = hx, hy, hz
            x_smin[h], x_smax[h] = ls, hs
            continue
        if from_x:
            best = -1
            xb = x_near[hb]
            _plane_normal(xq, xb, xshift, xdist, a, b, center, metric, use_metric, seed_margin, normal)
            p0, p1, p2 = normal[0], normal[1], normal[2]
            off = p0 * xq[xb, 0] + p1 * xq[xb, 1] + p2 * xq[xb, 2] - xshift[xb]
        else:
            best = near[gb]
            _plane_normal(q, best, shift, dist, a, b, center, metric, use_metric, seed_margin, normal)
            p0, p1, p2 = normal[0], normal[1], normal[2]
            off = p0 * q[best, 0] + p1 * q[best, 1] + p2 * q[best, 2] - shift[best]
        planes[n_planes, 0] = p0
        planes[n_planes, 1] = p1
        planes[n_planes, 2] = p2
        planes[n_planes, 3] = off
        row = n_box + n_planes
        if from_x:
            xby[x_near[hb]] = row
        else:
            by[best] = row
        n_planes += 1
        a0, a1, a2 = abs(p0), abs(p1), abs(p2)
        for h in range(n_xg):  # the entered members this plane keeps out, decided per group where it can be
            if x_alive[h] == 0:
                continue
            x0 = xg[h]
            if h != hb or not from_x:
                lo_v, hi_v = _plane_span(p0, p1, p2, off, x_lo, x_hi, h)
                if lo_v - x_smax[h] > margin:
                    for j in range(x0, x0 + x_alive[h]):
                        xby[xlive[j]] = row
                    x_alive[h] = 0
                    continue
                if hi_v - x_smin[h] < -margin:
                    continue
            kept = x0
            nb = -1
            for j in range(x0, x0 + x_alive[h]):
                k = xlive[j]
                if xby[k] < 0 and p0 * xq[k, 0] + p1 * xq[k, 1] + p2 * xq[k, 2] - off < xshift[k]:
                    xlive[kept] = k
                    if nb < 0 or _precedes(xkey[k], xrank[k], xkey[nb], xrank[nb]):
                        nb = k
                    kept += 1
                elif xby[k] < 0:
                    xby[k] = row
            x_alive[h] = kept - x0
            x_near[h] = nb
        for g in range(n_seg):
            if alive[g] == 0:
                continue
            start = seg[g]
            if g != gb or from_x:
                lo_v, hi_v = _plane_span(p0, p1, p2, off, bmin, bmax, g)
                if lo_v - smax[g] > margin:  # the plane keeps the whole group out
                    for j in range(start, start + alive[g]):
                        by[live[j]] = row
                    alive[g] = 0
                    continue
                if hi_v - smin[g] < -margin:  # it keeps none of the group out
                    continue
            kept = start
            nb = -1
            for j in range(start, start + alive[g]):
                p = live[j]
                if p == best:
                    continue
                val = p0 * q[p, 0] + p1 * q[p, 1] + p2 * q[p, 2] - off
                if blk[p] >= 0:  # a centre: the least of n.x - o over its box
                    val -= a0 * extent[blk[p], 0] + a1 * extent[blk[p], 1] + a2 * extent[blk[p], 2]
                if val < shift[p]:
                    live[kept] = p
                    if nb < 0 or _precedes(ks[p], rank[p], ks[nb], rank[nb]):
                        nb = p
                    kept += 1
                else:
                    by[p] = row
            alive[g] = kept - start
            near[g] = nb
    return planes[:n_planes].copy(), by, xq[:n_x].copy(), xshift[:n_x].copy(), xby[:n_x].copy()


@numba.njit(cache=True)
def _uncertified(q: np.ndarray, shift: np.ndarray, h: np.ndarray, tol: float, hint: np.ndarray,
                 blk: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """Indices of points with no face n.q - b >= shift - tol (their inflated ball may touch the polytope); for a
    block centre (blk >= 0) the least n.x - b over its box C +- extent[blk].

    Face hint[i] is tried first (the face that kept point i out when the planes were chosen), then every
    face: the hint only orders the search, each point still passes only by a face of h it satisfies.
    A point with hint EXPANDED is skipped: its members are certified instead.
    """
    bad = np.empty(q.shape[0], dtype=np.int64)
    n_bad = 0
    for i in range(q.shape[0]):
        f = hint[i]
        if f == EXPANDED:  # a block centre whose members the caller certifies one by one
            continue
        ex = ey = ez = 0.0
        if blk[i] >= 0:
            ex, ey, ez = extent[blk[i], 0], extent[blk[i], 1], extent[blk[i], 2]
        ok = False
        for k in range(-1, h.shape[0]):
            g = f if k < 0 else k
            if 0 <= g < h.shape[0]:
                support = abs(h[g, 0]) * ex + abs(h[g, 1]) * ey + abs(h[g, 2]) * ez
                if h[g, 0] * q[i, 0] + h[g, 1] * q[i, 1] + h[g, 2] * q[i, 2] - h[g, 3] - support >= shift[i] - tol:
                    ok = True
                    break
        if not ok:
            bad[n_bad] = i
            n_bad += 1
    return bad[:n_bad].copy()


@numba.njit(cache=True)
def _seed_inside(h: np.ndarray, a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    """Both seed ends satisfy every row with n.x - b <= -margin."""
    for f in range(h.shape[0]):
        if h[f, 0] * a[0] + h[f, 1] * a[1] + h[f, 2] * a[2] - h[f, 3] > -margin:
            return False
        if h[f, 0] * b[0] + h[f, 1] * b[1] + h[f, 2] * b[2] - h[f, 3] > -margin:
            return False
    return True


@numba.njit(cache=True)
def _certify(
    h: np.ndarray, h_pruned: np.ndarray, verts: np.ndarray, q: np.ndarray, shift: np.ndarray, by: np.ndarray,
    blk: np.ndarray, extent: np.ndarray, members: tuple, a: np.ndarray, b: np.ndarray, seed_margin: float,
    cert_tol: float,
) -> int:
    """The final checks of an inflation, independent of how the faces were found: 0 when the vertices of the
    pruned faces satisfy every face of h (so pruned == full), every point (a block centre: every point of its
    box; and every member of an expanded one: `members` = their points, shifts, rows) has a face of h with
    n.q - b >= shift - cert_tol, and the seed keeps seed_margin inside the pruned faces; 1 when one of the first
    two fails ("inflation_failed"), 2 when only the last does ("seed_not_contained")."""
    if verts.shape[0] == 0:
        return 1
    for v in range(verts.shape[0]):
        for f in range(h.shape[0]):
            if verts[v, 0] * h[f, 0] + verts[v, 1] * h[f, 1] + verts[v, 2] * h[f, 2] - h[f, 3] > 1e-9:
                return 1
    if _uncertified(q, shift, h, cert_tol, by, blk, extent).shape[0] > 0:
        return 1
    plain = np.full(members[0].shape[0], -1, dtype=np.int64)
    if _uncertified(members[0], members[1], h, cert_tol, members[2], plain, extent).shape[0] > 0:
        return 1
    return 0 if _seed_inside(h_pruned, a, b, seed_margin - 1e-9) else 2


def guaranteed_clearance(cfg: CorridorConfig, safety_radius: float) -> float:
    """The distance every accepted corridor keeps from every obstacle point, whatever the path: max(0, r -
    cfg.clearance_slack) (README "Clearances"; shards store it as the root attribute `min_clearance`).

    Holds because a seed closer than r - slack + SEED_MARGIN to a point is rejected ("path_clearance"), so
    each point's certified radius min(r, dist(point, seed) - SEED_MARGIN) is at least r - slack (up to
    CERT_TOL, and float32 rounding once stored)."""
    return max(0.0, float(safety_radius) - float(cfg.clearance_slack))


def local_box(cfg: CorridorConfig, size: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inflation box of a seed: seed bounds +- cfg.local_box, cut to the tile box, never closer than SEED_MARGIN to the seed."""
    half = np.asarray(size, dtype=np.float64) / 2.0
    s_lo, s_hi = np.minimum(a, b), np.maximum(a, b)
    lo = np.minimum(np.maximum(s_lo - cfg.local_box, -half), s_lo - SEED_MARGIN)
    hi = np.maximum(np.minimum(s_hi + cfg.local_box, half), s_hi + SEED_MARGIN)
    return lo, hi


@numba.njit(cache=True)
def _inflate_kernel(
    pts: np.ndarray, blk: np.ndarray, rank: np.ndarray, start: np.ndarray, origin: np.ndarray, dims: np.ndarray,
    side: float, blocks: tuple, pad_max: float, a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray,
    r: float, clearance_slack: float, iterations: int,
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """`inflate` in one compiled call: (verdict, pruned faces, their vertices, analytic centre); verdict 0 is
    a polytope, 1 "inflation_failed", 2 "seed_not_contained", 3 "path_clearance"."""
    empty = np.empty((0, 4))
    box = np.zeros((6, 4))  # box_hpoly(lo, hi)
    for axis in range(3):
        box[2 * axis, axis] = 1.0
        box[2 * axis, 3] = hi[axis]
        box[2 * axis + 1, axis] = -1.0
        box[2 * axis + 1, 3] = -lo[axis]
    if not _seed_inside(box, a, b, SEED_MARGIN - 1e-12):
        return 2, empty, np.empty((0, 3)), np.zeros(3)
    # the points whose inflated ball can reach the box, their seed distances and shifts, in one pass
    reach = r + pad_max
    q, q_rank, dist, shift, seg, groups, by_box, near, q_blk = _local_points(
        pts, blk, rank, start, origin, dims, side, lo, hi, lo - reach, hi + reach, r, a, b, SEED_MARGIN, blocks[1]
    )
    if near - SEED_MARGIN < r - clearance_slack:
        return 3, empty, np.empty((0, 3)), np.zeros(3)
    mid = 0.5 * (a + b)
    center, metric = mid, np.eye(3)
    outer_lo, outer_hi = lo - 1.0, hi + 1.0  # the clipping start box, strictly around the box faces of h
    h = box
    h_pruned = box
    verts = np.empty((0, 3))
    ac = mid
    by = by_box
    entered = (np.empty((0, 3)), np.empty(0), np.empty(0, dtype=np.int64))
    n_pass = max(iterations, 1)
    for it in range(n_pass):
        planes, by, xq, xshift, xby = _greedy_sweep(
            q, q_rank, seg, groups, by_box, shift, dist, a, b, center, metric, it > 0, 6, SEED_MARGIN,
            q_blk, blocks, box, r,
        )
        entered = (xq, xshift, xby)
        h = np.empty((6 + planes.shape[0], 4))
        h[:6] = box
        h[6:] = planes
        ac, _, ok = analytic_center_kernel(np.ascontiguousarray(h[:, :3]), np.ascontiguousarray(h[:, 3]), mid)
        if not ok:
            return 1, empty, np.empty((0, 3)), np.zeros(3)
        # redundant faces out (exact clipping); the vertices, of the pruned set, only for the final check
        kept, verts, ok = clip_prune_kernel(h, outer_lo, outer_hi, CLIP_TOL, it == n_pass - 1)
        if not ok:
            return 1, empty, np.empty((0, 3)), np.zeros(3)
        h_pruned = np.empty((kept.shape[0], 4))
        for k in range(kept.shape[0]):
            h_pruned[k] = h[kept[k]]
        if it == iterations - 1:
            break
        # the next pass's ellipsoid: the Dikin ellipsoid of the pruned set
        ac, metric, ok = analytic_center_kernel(np.ascontiguousarray(h_pruned[:, :3]), np.ascontiguousarray(h_pruned[:, 3]), ac)
        if not ok:
            return 1, empty, np.empty((0, 3)), np.zeros(3)
        center = ac
    # the pruned polytope must equal the full one (its vertices satisfy every face), and every
    # cropped point must be certified by a face of the full set; pruning may drop a certifying
    # face, but a dropped face is implied by the kept ones, so the ball stays outside
    verdict = _certify(h, h_pruned, verts, q, shift, by, q_blk, blocks[1], entered, a, b, SEED_MARGIN, CERT_TOL)
    return verdict, h_pruned, verts, ac


_NO_BLOCKS = (np.empty(0), np.empty((0, 3)), np.zeros(1, dtype=np.int64), np.empty((0, 3)), np.empty(0, dtype=np.int64))


def _bucketed(points: np.ndarray, blk: np.ndarray | None = None, ident: np.ndarray | None = None,
              blocks: tuple = _NO_BLOCKS) -> tuple:
    """What `_inflate_kernel` reads of the points: `_bucket` of all of them (blk: their blocks, -1 for plain
    points; ident: the ranks ties are broken by, their positions by default), the blocks (`ObstacleSet.blocks`)
    and the largest radius of a block among the points."""
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    blk = np.full(len(points), -1, dtype=np.int64) if blk is None else np.ascontiguousarray(blk, dtype=np.int64)
    sorted_pts, sorted_blk, rank, start, origin, dims, side = _bucket(points, blk, *_EVERYWHERE, CELL_POINTS)
    if ident is not None:
        rank = np.ascontiguousarray(np.asarray(ident, dtype=np.int64)[rank])
    used = sorted_blk[sorted_blk >= 0]
    pad_max = float(blocks[0][used].max()) if len(used) else 0.0
    return sorted_pts, sorted_blk, rank, start, origin, dims, side, blocks, pad_max


def inflate(
    points: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    safety_radius: float,
    clearance_slack: float = CorridorConfig.clearance_slack,
    iterations: int = CorridorConfig.iterations,
    grid: tuple | None = None,
) -> Polytope | str:
    """A polytope inside the box [lo, hi] that contains the seed segment [a, b] and keeps every
    point's ball of radius min(safety_radius, dist(point, seed) - SEED_MARGIN) outside; or a reason.
    `grid`: `_bucketed(points, ...)` when the caller inflates many seeds against the same points (its block
    centres stand for their members: `ObstacleSet`).

    Steps (`_inflate_kernel`): the seed inside the box with SEED_MARGIN; the points of the box grown
    by the radius, with their shifts; no point closer to the seed than allowed ("path_clearance");
    `iterations` greedy passes (segment metric, then the Dikin ellipsoid of the previous pruned
    polytope), each pruned; the final checks (`_certify`)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if grid is None:
        grid = _bucketed(points)
    verdict, h, verts, center = _inflate_kernel(
        *grid, a, b, np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64), float(safety_radius),
        float(clearance_slack), int(iterations),
    )
    if verdict == 1:
        return "inflation_failed"
    if verdict == 2:
        return "seed_not_contained"
    if verdict == 3:
        return "path_clearance"
    return Polytope(h=h, vertices=verts, center=center)


FAR_MARGIN = 1e-7  # [m] how much farther than its radius a block centre must be from the path (`_path_points`)
BLOCK = 0.4  # edge of the cubes `ObstacleSet` groups points in [m], 4 grid cells: corridors of forest tiles 3.4x faster
# than from the plain points, random tiles' 1.5x (tests/bench/bench_corridor_cases.py cases); 0.6 is within 5 % on
# both, 0.3 slower on both, 0.8 slower on the forest


@dataclass(frozen=True)
class ObstacleSet:
    """A tile's obstacle points for the corridors stage, grouped in axis-aligned cubes (blocks), each with the box
    C +- extent that holds its members and a radius e = |extent| >= |m - C| for every member m; a block of one
    point, and every point with `block` 0, stays a plain point.

    Where the path keeps a block far, dist(C, path) >= safety_radius + e + SEED_MARGIN + FAR_MARGIN, every
    member's shift is safety_radius in every inflation, and the block enters the inflation as C alone
    (`_local_points`): a face keeping every point of the box safety_radius out keeps every member out, and the
    sweep lets C's members in, one by one, before any of them could be nearest (`_greedy_sweep`). The corridor
    is the one the points themselves give, bit for bit (ties broken by the points' indices in the array given);
    the work is a point per block until a plane's neighbourhood needs the members. Made once per tile."""

    exact: np.ndarray  # (n, 3) plain points
    exact_rank: np.ndarray  # (n,) their indices in the array given
    centres: np.ndarray  # (k, 3)
    radius: np.ndarray  # (k,) |extent|: every member is within it of its centre
    extent: np.ndarray  # (k, 3) half edges of the box around each centre that holds its members
    starts: np.ndarray  # (k + 1,) block j holds members[starts[j]:starts[j + 1]]
    members: np.ndarray  # (m, 3)
    member_rank: np.ndarray  # (m,)

    @classmethod
    def of(cls, points: np.ndarray, block: float = BLOCK) -> ObstacleSet:
        """The points grouped in cubes of edge `block` [m] (none grouped when it is 0)."""
        points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if not block > 0.0 or len(points) == 0:
            return cls(points, np.arange(len(points)), np.empty((0, 3)), *_NO_BLOCKS)
        # a point beyond the int64 cube keys stays plain; one not finite is dropped (cropped away anyway)
        ok = np.all(np.abs(points) < block * 2.0**60, axis=1)
        rank = np.flatnonzero(ok)
        key = np.floor(points[rank] / block).astype(np.int64)
        order = np.lexsort(key.T[::-1])
        exact, exact_rank, *blocks = _grouped(points[rank[order]], key[order], rank[order])
        rest = np.flatnonzero(~ok & np.all(np.isfinite(points), axis=1))
        return cls(np.concatenate([exact, points[rest]]), np.concatenate([exact_rank, rest]), *blocks)

    def blocks(self) -> tuple:
        """(radius, extent, starts, members, member ranks): what the kernels read of the blocks."""
        return self.radius, self.extent, self.starts, self.members, self.member_rank


@numba.njit(cache=True)
def _grouped(
    pts: np.ndarray, key: np.ndarray, rank: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`ObstacleSet`'s fields from points sorted by their cube (`key`, one row per point): runs of one key are
    blocks; a block of one point is a plain point."""
    n = pts.shape[0]
    first = np.empty(n + 1, dtype=np.int64)
    n_runs = 0
    for i in range(n):
        if i == 0 or key[i, 0] != key[i - 1, 0] or key[i, 1] != key[i - 1, 1] or key[i, 2] != key[i - 1, 2]:
            first[n_runs] = i
            n_runs += 1
    first[n_runs] = n
    n_single = 0
    for j in range(n_runs):
        n_single += first[j + 1] - first[j] == 1
    exact = np.empty((n_single, 3))
    exact_rank = np.empty(n_single, dtype=np.int64)
    centres = np.empty((n_runs - n_single, 3))
    radius = np.empty(n_runs - n_single)
    extent = np.empty((n_runs - n_single, 3))
    starts = np.zeros(n_runs - n_single + 1, dtype=np.int64)
    members = np.empty((n - n_single, 3))
    member_rank = np.empty(n - n_single, dtype=np.int64)
    n_e = n_b = n_m = 0
    for j in range(n_runs):
        i0, i1 = first[j], first[j + 1]
        if i1 - i0 == 1:
            exact[n_e] = pts[i0]
            exact_rank[n_e] = rank[i0]
            n_e += 1
            continue
        for k in range(3):
            lo, hi = pts[i0, k], pts[i0, k]
            for i in range(i0 + 1, i1):
                lo, hi = min(lo, pts[i, k]), max(hi, pts[i, k])
            centres[n_b, k] = 0.5 * (lo + hi)
            # above the members' offsets as rounded: relative to the coordinates, and absolute
            extent[n_b, k] = 0.5 * (hi - lo) * (1.0 + 1e-10) + 1e-12 * max(abs(lo), abs(hi)) + 1e-10
        radius[n_b] = np.sqrt(extent[n_b, 0] ** 2 + extent[n_b, 1] ** 2 + extent[n_b, 2] ** 2)
        for i in range(i0, i1):
            members[n_m] = pts[i]
            member_rank[n_m] = rank[i]
            n_m += 1
        n_b += 1
        starts[n_b] = n_m
    return exact, exact_rank, centres, radius, extent, starts, members, member_rank


@numba.njit(cache=True, inline="always")
def _in_box(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    return lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]


@numba.njit(cache=True)
def _path_points(
    exact: np.ndarray, exact_rank: np.ndarray, centres: np.ndarray, radius: np.ndarray, starts: np.ndarray,
    members: np.ndarray, member_rank: np.ndarray, path: np.ndarray, far: float, lo: np.ndarray, hi: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points, blocks, ranks) for one path's inflations: the plain points in the box [lo, hi]; per block in the
    box grown by its radius, its centre (block id) when the path keeps it farther than `far` + radius +
    FAR_MARGIN, else its members in the box (block -1). FAR_MARGIN exceeds the 1e-9 `_local_points` takes off a
    centre's distance bound (and any rounding of a seed's distance against the path's), so a centre's shift is r
    exactly and it never counts toward "path_clearance"."""
    n_blk = centres.shape[0]
    use = np.zeros(n_blk, dtype=np.int64)  # 0 out of the box, 1 its centre, 2 its members
    n = 0
    for i in range(exact.shape[0]):
        n += _in_box(exact[i], lo, hi)
    for j in range(n_blk):
        e = radius[j]
        c0, c1, c2 = centres[j, 0], centres[j, 1], centres[j, 2]
        if not (lo[0] - e <= c0 <= hi[0] + e and lo[1] - e <= c1 <= hi[1] + e and lo[2] - e <= c2 <= hi[2] + e):
            continue
        limit = (far + e + FAR_MARGIN) ** 2
        d2 = np.inf
        for k in range(max(path.shape[0] - 1, 1)):
            a = path[k]
            b = path[min(k + 1, path.shape[0] - 1)]
            ab0, ab1, ab2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
            s0, s1, s2 = _seed_point(a, ab0, ab1, ab2, ab0 * ab0 + ab1 * ab1 + ab2 * ab2, c0, c1, c2)
            d2 = min(d2, (c0 - s0) ** 2 + (c1 - s1) ** 2 + (c2 - s2) ** 2)
            if d2 < limit:
                break
        if d2 >= limit:
            use[j] = 1
            n += 1
        else:
            use[j] = 2
            for i in range(starts[j], starts[j + 1]):
                m = members[i]
                n += _in_box(m, lo, hi)
    pts = np.empty((n, 3))
    blk = np.full(n, -1, dtype=np.int64)
    rank = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(exact.shape[0]):
        if _in_box(exact[i], lo, hi):
            pts[m] = exact[i]
            rank[m] = exact_rank[i]
            m += 1
    for j in range(n_blk):
        if use[j] == 1:
            pts[m] = centres[j]
            blk[m] = j
            rank[m] = -1  # the sweep expands a centre before a point of equal key (members are farther either way)
            m += 1
        elif use[j] == 2:
            for i in range(starts[j], starts[j + 1]):
                p = members[i]
                if _in_box(p, lo, hi):
                    pts[m] = p
                    rank[m] = member_rank[i]
                    m += 1
    return pts, blk, rank


def seed_segments(path: np.ndarray, step: float, first: float | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """GCOPTER's walk: consecutive pieces of the polyline, each at most `step` long (the first at
    most `first`, which shifts every junction), never across a vertex."""
    seeds: list[tuple[np.ndarray, np.ndarray]] = []
    b = path[0]
    i = 1
    limit = step if first is None else first
    while i < len(path):
        a = b
        d = np.linalg.norm(path[i] - a)
        if d > limit:
            b = a + (path[i] - a) * (limit / d)
        else:
            b = path[i]
            i += 1
        if np.linalg.norm(b - a) > 1e-9:
            seeds.append((a, b))
            limit = step
    if not seeds:  # start == goal
        seeds.append((path[0], path[0]))
    return seeds


class _Overlaps:
    """Memoized overlap radii between polytopes of one corridor (AABB test first, then the barrier LP)."""

    def __init__(self, polys: list[Polytope]) -> None:
        self.polys = polys
        self.memo: dict[tuple[int, int], float] = {}

    def radius(self, i: int, j: int) -> float:
        key = (min(i, j), max(i, j))
        if key not in self.memo:
            p, q = self.polys[key[0]], self.polys[key[1]]
            lo = np.maximum(p.vertices.min(axis=0), q.vertices.min(axis=0))
            hi = np.minimum(p.vertices.max(axis=0), q.vertices.max(axis=0))
            if np.any(hi - lo <= 0.0):
                self.memo[key] = -np.inf
            else:
                self.memo[key] = chebyshev_center_fast(np.vstack([p.h, q.h]), 0.5 * (lo + hi))[1]
        return self.memo[key]


def short_cut(polys: list[Polytope], min_overlap: float) -> list[Polytope]:
    """GCOPTER's shortCut: from the last polytope back, jump to the earliest one it still overlaps."""
    if len(polys) <= 2:
        return list(polys)
    ov = _Overlaps(polys)
    keep = [len(polys) - 1]
    i = len(polys) - 1
    while i > 0:
        for j in range(i):
            if j == i - 1 or ov.radius(i, j) >= min_overlap:
                keep.append(j)
                i = j
                break
    return [polys[k] for k in reversed(keep)]


def cover_path(
    cfg: CorridorConfig, obstacles: np.ndarray | ObstacleSet, size: np.ndarray, safety_radius: float, path: np.ndarray
) -> Corridor | str:
    """The safe flight corridor of a collision-free path (start path[0], goal path[-1]), or a reject reason.
    `obstacles`: points, or their `ObstacleSet` (made once per tile): the same corridor, with less work."""
    path = np.asarray(path, dtype=np.float64)
    size = np.asarray(size, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3 or len(path) < 1 or not np.all(np.isfinite(path)):
        return "bad_path"
    if np.any(np.abs(path) > size / 2 + 1e-6):
        return "path_outside_tile"
    slack = float(cfg.clearance_slack)
    iterations = int(cfg.iterations)
    if not isinstance(obstacles, ObstacleSet):
        obstacles = ObstacleSet.of(obstacles, 0.0)
    reach = cfg.local_box + safety_radius + SEED_MARGIN
    # the obstacle points near the path, bucketed once: every inflation below reads only the cells its box overlaps
    o = obstacles
    points, blk, rank = _path_points(o.exact, o.exact_rank, o.centres, o.radius, o.starts, o.members, o.member_rank,
                                     path, safety_radius + SEED_MARGIN, path.min(axis=0) - reach, path.max(axis=0) + reach)
    grid = _bucketed(points, blk, rank, o.blocks())

    def capped(a: np.ndarray, b: np.ndarray) -> Polytope | str:
        # ellipsoid passes can fan a flat wall into many faces: fall back to the segment pass
        lo, hi = local_box(cfg, size, a, b)
        poly = inflate(points, a, b, lo, hi, safety_radius, slack, iterations, grid)
        if not isinstance(poly, str) and len(poly.h) > cfg.max_faces and iterations > 1:
            poly = inflate(points, a, b, lo, hi, safety_radius, slack, 1, grid)
        return poly

    def chain(first: float | None) -> list[Polytope] | str:
        polys: list[Polytope] = []
        for a, b in seed_segments(path, cfg.step, first):
            poly = capped(a, b)
            if isinstance(poly, str):
                return poly
            if polys:
                prev = polys[-1]
                if chebyshev_center_fast(np.vstack([prev.h, poly.h]), a)[1] < cfg.min_overlap:
                    bridge = capped(a, a)
                    if isinstance(bridge, str):
                        return bridge
                    r = min(chebyshev_center_fast(np.vstack([prev.h, bridge.h]), a)[1],
                            chebyshev_center_fast(np.vstack([bridge.h, poly.h]), a)[1])
                    if r < cfg.min_overlap:
                        return (f"no_overlap: a bridged junction's intersection has Chebyshev radius {max(r, 0.0):.3f} m "
                                f"< corridor.min_overlap {cfg.min_overlap:g}")
                    polys.append(bridge)
            polys.append(poly)
        return short_cut(polys, cfg.min_overlap)

    # a junction at a narrow spot can leave no overlap of radius min_overlap: shift all junctions by step/2
    polys = chain(None)
    if isinstance(polys, str) and polys.startswith("no_overlap"):
        polys = chain(0.5 * cfg.step)
    if isinstance(polys, str):
        return polys

    # final checks, independent of how the chain was built
    if len(polys) > cfg.max_segments:
        return f"too_many_segments: {len(polys)} polytopes > corridor.max_segments {cfg.max_segments}"
    for p in polys:
        if len(p.h) > cfg.max_faces:
            return f"too_many_faces: {len(p.h)} faces > corridor.max_faces {cfg.max_faces}"
        if not np.allclose(np.linalg.norm(p.h[:, :3], axis=1), 1.0, atol=1e-9):
            return "inflation_failed"
    for p, q in zip(polys[:-1], polys[1:]):
        r = chebyshev_center_fast(np.vstack([p.h, q.h]), 0.5 * (p.center + q.center))[1]
        if r < cfg.min_overlap:
            return (f"no_overlap: consecutive polytopes' intersection has Chebyshev radius {max(r, 0.0):.3f} m "
                    f"< corridor.min_overlap {cfg.min_overlap:g}")
    margin = SEED_MARGIN - 1e-9
    if np.any(polys[0].h[:, :3] @ path[0] - polys[0].h[:, 3] > -margin):
        return "start_not_contained"
    if np.any(polys[-1].h[:, :3] @ path[-1] - polys[-1].h[:, 3] > -margin):
        return "goal_not_contained"
    return Corridor(hpolys=[p.h.copy() for p in polys])

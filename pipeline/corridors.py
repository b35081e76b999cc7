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
    points: np.ndarray, lo: np.ndarray, hi: np.ndarray, cell_points: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The finite points inside the box [lo, hi] sorted into a uniform grid (counting sort, input order kept within a
    cell), so that an inflation reads only the cells its box overlaps: (sorted points, their indices in
    `points`, cell starts, grid origin, grid dims, cell side). Cell of x: min(int((x - origin) / side),
    dims - 1) per axis, about `cell_points` points per cell over the points' bounds."""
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
    rank = np.empty(n, dtype=np.int64)
    for j in range(n):
        i = keep[j]
        p = fill[cell[j]]
        fill[cell[j]] += 1
        sorted_pts[p, 0] = points[i, 0]
        sorted_pts[p, 1] = points[i, 1]
        sorted_pts[p, 2] = points[i, 2]
        rank[p] = i
    return sorted_pts, rank, start, origin, dims, side


_EVERYWHERE = (np.full(3, -np.inf), np.full(3, np.inf))


@numba.njit(cache=True)
def _cell_range(lo: float, hi: float, origin: float, side: float, dim: int) -> tuple[int, int]:
    """The cells along one axis that can hold coordinates in [lo, hi] (`_bucket`'s cell index is monotone)."""
    if (hi - origin) / side < 0.0:
        return 0, -1
    return _cell_of(lo, origin, side, dim), _cell_of(hi, origin, side, dim)


@numba.njit(cache=True)
def _local_points(
    pts: np.ndarray, rank: np.ndarray, start: np.ndarray, origin: np.ndarray, dims: np.ndarray, side: float,
    lo: np.ndarray, hi: np.ndarray, c_lo: np.ndarray, c_hi: np.ndarray, r: float,
    a: np.ndarray, b: np.ndarray, seed_margin: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple, np.ndarray]:
    """One pass over the grid cells (`_bucket`) the crop box [c_lo, c_hi] overlaps, for an inflation: the
    points q in the crop box with their input indices (`rank`: the order every tie is broken by), their
    distance to the seed [a, b] and shifts s = min(r, dist - seed_margin). The points no face of the box
    [lo, hi] keeps out (n.q - b >= s) come first, in groups of one cell each (`seg`: where each group
    starts), with what both greedy passes share (`groups`: each group's bounding box and range of
    shifts, and the margin of a whole-group decision, far above the rounding of n.q - o for unit n and
    |o| <= scale); the others follow, with the box face that keeps them out (`by_box`, rows in
    `box_hpoly` order: +x, -x, +y, -y, +z, -z; -1 for the active ones).

    The box rows are +-unit vectors, so their test n.q - b >= s is exactly x - hi_x >= s (or lo_x - x >= s)
    in floating point.
    """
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
                    s = min(r, d - seed_margin)
                    f = -1
                    if x - hi[0] >= s:
                        f = 0
                    elif lo[0] - x >= s:
                        f = 1
                    elif y - hi[1] >= s:
                        f = 2
                    elif lo[1] - y >= s:
                        f = 3
                    elif z - hi[2] >= s:
                        f = 4
                    elif lo[2] - z >= s:
                        f = 5
                    if f < 0:
                        j = n_act
                        n_act += 1
                        lx, hx = min(lx, x), max(hx, x)
                        ly, hy = min(ly, y), max(hy, y)
                        lz, hz = min(lz, z), max(hz, z)
                        ls, hs = min(ls, s), max(hs, s)
                        scale = max(scale, abs(x) + abs(y) + abs(z) + abs(s))
                    else:
                        n_out += 1
                        j = n_in - n_out
                        by_box[j] = f
                    q[j, 0] = x
                    q[j, 1] = y
                    q[j, 2] = z
                    q_rank[j] = rank[i]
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
        dist[dst] = dist[src]
        shift[dst] = shift[src]
        by_box[dst] = by_box[src]
    n = n_act + n_out
    by_box[:n_act] = -1
    seg = seg[: n_seg + 1].copy()
    groups = (bmin[:n_seg].copy(), bmax[:n_seg].copy(), smin[:n_seg].copy(), smax[:n_seg].copy(),
              1e-9 * (1.0 + 2.0 * scale))
    return q[:n], q_rank[:n], dist[:n], shift[:n], seg, groups, by_box[:n]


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


@numba.njit(cache=True)
def _greedy_planes(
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
) -> tuple[np.ndarray, np.ndarray]:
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
    """
    bmin, bmax, smin, smax, margin = groups
    n_active = seg[-1]  # q[:n_active]: the active points, in group order
    n_seg = seg.shape[0] - 1
    by = by_box.copy()
    if use_metric:
        ks = np.empty(n_active)
        m = metric
        for j in range(n_active):
            v0, v1, v2, w0, w1, w2 = _metric_image(q, j, center, m)
            ks[j] = v0 * w0 + v1 * w1 + v2 * w2
    else:
        ks = dist
    # live[seg[g] : seg[g] + alive[g]]: the positions of group g's active points, increasing (compacted in place)
    live = np.arange(n_active)
    alive = np.empty(n_seg, dtype=np.int64)
    near = np.empty(n_seg, dtype=np.int64)  # position of the group's nearest active point
    for g in range(n_seg):
        nb = seg[g]
        for j in range(seg[g] + 1, seg[g + 1]):
            if ks[j] < ks[nb] or (ks[j] == ks[nb] and rank[j] < rank[nb]):
                nb = j
        alive[g] = seg[g + 1] - seg[g]
        near[g] = nb
    planes = np.empty((n_active, 4))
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
                    if ks[j] < ks[jb] or (ks[j] == ks[jb] and rank[j] < rank[jb]):
                        gb = g
        if gb < 0:
            break
        best = near[gb]
        i_best = best
        _plane_normal(q, i_best, shift, dist, a, b, center, metric, use_metric, seed_margin, normal)
        p0, p1, p2 = normal[0], normal[1], normal[2]
        off = p0 * q[i_best, 0] + p1 * q[i_best, 1] + p2 * q[i_best, 2] - shift[i_best]
        planes[n_planes, 0] = p0
        planes[n_planes, 1] = p1
        planes[n_planes, 2] = p2
        planes[n_planes, 3] = off
        row = n_box + n_planes
        by[i_best] = row
        n_planes += 1
        for g in range(n_seg):
            if alive[g] == 0:
                continue
            start = seg[g]
            if g != gb:
                lo_v = -off
                hi_v = -off
                for k, pk in ((0, p0), (1, p1), (2, p2)):
                    if pk >= 0.0:
                        lo_v += pk * bmin[g, k]
                        hi_v += pk * bmax[g, k]
                    else:
                        lo_v += pk * bmax[g, k]
                        hi_v += pk * bmin[g, k]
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
                if p0 * q[p, 0] + p1 * q[p, 1] + p2 * q[p, 2] - off < shift[p]:
                    live[kept] = p
                    if nb < 0 or ks[p] < ks[nb] or (ks[p] == ks[nb] and rank[p] < rank[nb]):
                        nb = p
                    kept += 1
                else:
                    by[p] = row
            alive[g] = kept - start
            near[g] = nb
    return planes[:n_planes].copy(), by


@numba.njit(cache=True)
def _uncertified(q: np.ndarray, shift: np.ndarray, h: np.ndarray, tol: float, hint: np.ndarray) -> np.ndarray:
    """Indices of points with no face n.q - b >= shift - tol (their inflated ball may touch the polytope).

    Face hint[i] is tried first (the face that kept point i out when the planes were chosen), then every
    face: the hint only orders the search, each point still passes only by a face of h it satisfies.
    """
    bad = np.empty(q.shape[0], dtype=np.int64)
    n_bad = 0
    for i in range(q.shape[0]):
        f = hint[i]
        if 0 <= f < h.shape[0] and h[f, 0] * q[i, 0] + h[f, 1] * q[i, 1] + h[f, 2] * q[i, 2] - h[f, 3] >= shift[i] - tol:
            continue
        ok = False
        for f in range(h.shape[0]):
            if h[f, 0] * q[i, 0] + h[f, 1] * q[i, 1] + h[f, 2] * q[i, 2] - h[f, 3] >= shift[i] - tol:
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
    a: np.ndarray, b: np.ndarray, seed_margin: float, cert_tol: float,
) -> int:
    """The final checks of an inflation, independent of how the faces were found: 0 when the vertices of the
    pruned faces satisfy every face of h (so pruned == full), every point has a face of h with
    n.q - b >= shift - cert_tol and the seed keeps seed_margin inside the pruned faces; 1 when one of the first
    two fails ("inflation_failed"), 2 when only the last does ("seed_not_contained")."""
    if verts.shape[0] == 0:
        return 1
    for v in range(verts.shape[0]):
        for f in range(h.shape[0]):
            if verts[v, 0] * h[f, 0] + verts[v, 1] * h[f, 1] + verts[v, 2] * h[f, 2] - h[f, 3] > 1e-9:
                return 1
    if _uncertified(q, shift, h, cert_tol, by).shape[0] > 0:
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
    pts: np.ndarray, rank: np.ndarray, start: np.ndarray, origin: np.ndarray, dims: np.ndarray, side: float,
    a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, r: float, clearance_slack: float, iterations: int,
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
    q, q_rank, dist, shift, seg, groups, by_box = _local_points(
        pts, rank, start, origin, dims, side, lo, hi, lo - r, hi + r, r, a, b, SEED_MARGIN
    )
    if q.shape[0] > 0 and dist.min() - SEED_MARGIN < r - clearance_slack:
        return 3, empty, np.empty((0, 3)), np.zeros(3)
    mid = 0.5 * (a + b)
    center, metric = mid, np.eye(3)
    outer_lo, outer_hi = lo - 1.0, hi + 1.0  # the clipping start box, strictly around the box faces of h
    h = box
    h_pruned = box
    verts = np.empty((0, 3))
    ac = mid
    by = by_box
    n_pass = max(iterations, 1)
    for it in range(n_pass):
        planes, by = _greedy_planes(
            q, q_rank, seg, groups, by_box, shift, dist, a, b, center, metric, it > 0, 6, SEED_MARGIN
        )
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
    verdict = _certify(h, h_pruned, verts, q, shift, by, a, b, SEED_MARGIN, CERT_TOL)
    return verdict, h_pruned, verts, ac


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
    `grid`: `_bucket(points, ...)` when the caller inflates many seeds against the same points.

    Steps (`_inflate_kernel`): the seed inside the box with SEED_MARGIN; the points of the box grown
    by the radius, with their shifts; no point closer to the seed than allowed ("path_clearance");
    `iterations` greedy passes (segment metric, then the Dikin ellipsoid of the previous pruned
    polytope), each pruned; the final checks (`_certify`)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if grid is None:
        grid = _bucket(np.ascontiguousarray(points, dtype=np.float64), *_EVERYWHERE, CELL_POINTS)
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
    cfg: CorridorConfig, obstacles: np.ndarray, size: np.ndarray, safety_radius: float, path: np.ndarray
) -> Corridor | str:
    """The safe flight corridor of a collision-free path (start path[0], goal path[-1]), or a reject reason."""
    path = np.asarray(path, dtype=np.float64)
    size = np.asarray(size, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3 or len(path) < 1 or not np.all(np.isfinite(path)):
        return "bad_path"
    if np.any(np.abs(path) > size / 2 + 1e-6):
        return "path_outside_tile"
    slack = float(cfg.clearance_slack)
    iterations = int(cfg.iterations)
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)
    reach = cfg.local_box + safety_radius + SEED_MARGIN
    # the obstacle points near the path, bucketed once: every inflation below reads only the cells its box overlaps
    grid = _bucket(np.ascontiguousarray(obstacles), path.min(axis=0) - reach, path.max(axis=0) + reach, CELL_POINTS)
    points = grid[0]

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

"""Exact distance fields on a regular grid, compiled: the two costly steps of `CollisionModel.build`.

- `squared_edt`: the squared Euclidean distance (in cells^2) from every cell to the nearest occupied
  cell, by Felzenszwalb & Huttenlocher's separable transform (2012): along each axis in turn, the lower
  envelope of the parabolas (q - p)^2 + f(p). All values are integers held exactly in float64, so
  sqrt(squared_edt(occ)) equals scipy's `distance_transform_edt(~occ)` bit for bit.
- `nearest_point_distances`: the exact distance from given cell centres to the nearest of a point set,
  within an upper bound: points are kept in buckets of _BLOCK^3 cells with their bounding boxes, and each
  centre visits its own bucket, then those nearer than both the bound and the best point found so far. No
  nearer point is passed over: rounding is monotone, so a box's gap on each axis, squared and
  summed in the same order as a point's, is at most every one of its points' computed squared distances. The sum
  (dx^2 + dy^2) + dz^2, the strict bound test on squares and the final sqrt are those of scipy's cKDTree
  query, so the distances equal it bit for bit (tests/test_distance_field.py).
- `PointBuckets`: the same buckets and search, built once, from any coordinates inside the grid: the queries
  stage's exact clearance of its start and goal draws, without building a k-d tree per tile.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_FAR = 1e30  # "no occupied cell on this line yet" in the separable passes (exact squares stay far below)


@numba.njit(cache=True, inline="always")
def _envelope(f: np.ndarray, n: int, out: np.ndarray, v: np.ndarray, z: np.ndarray) -> None:
    """out[q] = min_p (q - p)^2 + f[p] over the finite f[p] (_FAR where none): the lower envelope of the
    parabolas rooted at v[0..k], which take over from each other at z[1..k]."""
    k = -1
    for q in range(n):
        if f[q] >= _FAR:
            continue
        fq = f[q] + q * q
        while k >= 0:
            p = v[k]
            if (fq - (f[p] + p * p)) / (2.0 * (q - p)) <= z[k]:
                k -= 1  # parabola p is below the new one nowhere right of where it took over
            else:
                break
        k += 1
        v[k] = q
        if k > 0:
            p = v[k - 1]
            z[k] = (fq - (f[p] + p * p)) / (2.0 * (q - p))
        else:
            z[k] = -np.inf
    if k < 0:
        for q in range(n):
            out[q] = _FAR
        return
    j = 0
    for q in range(n):
        while j < k and z[j + 1] < q:
            j += 1
        p = v[j]
        out[q] = (q - p) * (q - p) + f[p]


@numba.njit(cache=True, inline="always")
def _envelope_line(g: np.ndarray, f: np.ndarray, line: np.ndarray, v: np.ndarray, z: np.ndarray) -> None:
    """One line of the grid (a strided view) replaced by its lower envelope (`_envelope`), through the buffer f."""
    n = g.shape[0]
    for q in range(n):
        f[q] = g[q]
    _envelope(f, n, line, v, z)
    for q in range(n):
        g[q] = line[q]


@numba.njit(cache=True)
def squared_edt(occupied: np.ndarray, margin: int = 0) -> np.ndarray:
    """(nx, ny, nz) float64: squared distance in cells^2 from each cell centre to the nearest occupied one
    (0 on occupied cells); the grid must hold at least one occupied cell. Only the cells at least `margin`
    from every face are finished (the others hold partial values): the y pass skips the lines of the z margin
    and the x pass those of both, which feed no finished cell, for a caller that crops the margin."""
    nx, ny, nz = occupied.shape
    g = np.empty((nx, ny, nz))
    for i in range(nx):  # along z: distance to the nearest occupied cell of the line, from both sides
        for j in range(ny):
            last = -1
            for k in range(nz):
                if occupied[i, j, k]:
                    last = k
                    g[i, j, k] = 0.0
                else:
                    g[i, j, k] = _FAR if last < 0 else float((k - last) * (k - last))
            last = -1
            for k in range(nz - 1, -1, -1):
                if occupied[i, j, k]:
                    last = k
                elif last >= 0:
                    g[i, j, k] = min(g[i, j, k], float((last - k) * (last - k)))
    m = max(nx, ny, nz)
    f, line = np.empty(m), np.empty(m)
    v, z = np.empty(m, dtype=np.int64), np.empty(m + 1)
    for i in range(nx):  # along y
        for k in range(margin, nz - margin):
            _envelope_line(g[i, :, k], f, line, v, z)
    for j in range(margin, ny - margin):  # along x
        for k in range(margin, nz - margin):
            _envelope_line(g[:, j, k], f, line, v, z)
    return g


_BLOCK = 6  # cells per axis of the buckets (0.6 m at 0.1 m; a forest tile's shell: 18.8 ms, 19.8 at 8, 20.3 at 7, 23.4 at 5)
_ROUNDING = 1.0 + 1e-9  # slack on the box bounds (exact without it, see above): insurance against fused arithmetic


@numba.njit(cache=True, inline="always")
def _buckets(points: np.ndarray, cells: np.ndarray, shape: np.ndarray):
    """Points by bucket of _BLOCK^3 cells of the padded grid of `shape`, contiguous (CSR: bucket b holds
    pts[start[b]:start[b+1]]), with each bucket's bounding box; `cells` (P,3) each point's cell (-1: outside the
    padded grid, never within the bound of a query inside the unpadded one)."""
    nb = _BLOCK
    by, bz = (shape[1] + nb - 1) // nb, (shape[2] + nb - 1) // nb
    n_blocks = ((shape[0] + nb - 1) // nb) * by * bz
    start = np.zeros(n_blocks + 1, dtype=np.int64)
    for p in range(points.shape[0]):
        if cells[p, 0] >= 0:
            start[((cells[p, 0] // nb) * by + cells[p, 1] // nb) * bz + cells[p, 2] // nb + 1] += 1
    for b in range(n_blocks):
        start[b + 1] += start[b]
    fill = start[:-1].copy()
    pts = np.empty((start[n_blocks], 3))
    box_lo = np.full((n_blocks, 3), np.inf)
    box_hi = np.full((n_blocks, 3), -np.inf)
    for p in range(points.shape[0]):
        if cells[p, 0] >= 0:
            b = ((cells[p, 0] // nb) * by + cells[p, 1] // nb) * bz + cells[p, 2] // nb
            for a in range(3):
                pts[fill[b], a] = points[p, a]
                box_lo[b, a] = min(box_lo[b, a], points[p, a])
                box_hi[b, a] = max(box_hi[b, a], points[p, a])
            fill[b] += 1
    return start, pts, box_lo, box_hi


@numba.njit(cache=True, inline="always")
def _scan(start, pts, q, x, y, z, best) -> float:
    """min(best, the squared distances from (x, y, z) to the points of bucket q), each as (dx^2 + dy^2) + dz^2."""
    for c in range(start[q], start[q + 1]):
        dx = x - pts[c, 0]
        dy = y - pts[c, 1]
        dz = z - pts[c, 2]
        d2 = dx * dx + dy * dy
        d2 += dz * dz
        best = min(best, d2)
    return best


@numba.njit(cache=True, inline="always")
def _nearest_sq(start, pts, box_lo, box_hi, shape, reach, bound2, ci, cj, ck, x, y, z) -> float:
    """Squared distance from (x, y, z), in padded cell (ci, cj, ck), to the nearest bucketed point (inf when no
    bucket is within the bound): the query's own bucket first, then every other bucket within `reach` cells
    whose box is nearer than both the bound and the best point found so far. A skipped box holds no nearer
    point, and the minimum of the same squared distances does not depend on the order they are visited in."""
    nb = _BLOCK
    by, bz = (shape[1] + nb - 1) // nb, (shape[2] + nb - 1) // nb
    own = ((ci // nb) * by + cj // nb) * bz + ck // nb
    best = _scan(start, pts, own, x, y, z, np.inf)
    for qi in range(max(ci - reach, 0) // nb, min(ci + reach, shape[0] - 1) // nb + 1):
        for qj in range(max(cj - reach, 0) // nb, min(cj + reach, shape[1] - 1) // nb + 1):
            for qk in range(max(ck - reach, 0) // nb, min(ck + reach, shape[2] - 1) // nb + 1):
                q = (qi * by + qj) * bz + qk
                if q == own or start[q] == start[q + 1]:
                    continue
                gx = max(box_lo[q, 0] - x, x - box_hi[q, 0], 0.0)
                gy = max(box_lo[q, 1] - y, y - box_hi[q, 1], 0.0)
                gz = max(box_lo[q, 2] - z, z - box_hi[q, 2], 0.0)
                lb = gx * gx + gy * gy + gz * gz
                if lb > bound2 * _ROUNDING or lb > best * _ROUNDING:
                    continue
                best = _scan(start, pts, q, x, y, z, best)
    return best


@numba.njit(cache=True)
def _nearest(points: np.ndarray, cells: np.ndarray, origin: np.ndarray, res: float, shape: np.ndarray, pad: int,
             centres: np.ndarray, bound: float) -> np.ndarray:
    """`nearest_point_distances` on bucketed points: `cells` (P,3) each point's cell in the padded grid of
    `shape` (-1: outside it), `centres` (S,3) cell indices of the unpadded grid."""
    start, pts, box_lo, box_hi = _buckets(points, cells, shape)
    # a point within `bound` of a cell centre lies in a cell at most `reach` cells away along each axis
    reach = int(math.ceil(bound / res)) + 1
    bound2 = bound * bound
    out = np.full(centres.shape[0], np.inf)
    for s in range(centres.shape[0]):
        x = origin[0] + (centres[s, 0] + 0.5) * res
        y = origin[1] + (centres[s, 1] + 0.5) * res
        z = origin[2] + (centres[s, 2] + 0.5) * res
        best = _nearest_sq(start, pts, box_lo, box_hi, shape, reach, bound2, centres[s, 0] + pad, centres[s, 1] + pad,
                           centres[s, 2] + pad, x, y, z)
        if best < bound2:
            out[s] = math.sqrt(best)
    return out


@numba.njit(cache=True)
def _nearest_to(start, pts, box_lo, box_hi, res: float, shape: np.ndarray, queries: np.ndarray,
                query_cells: np.ndarray, bound: float) -> np.ndarray:
    """`PointBuckets.distances`: `queries` (Q,3) coordinates, `query_cells` their padded cells."""
    # a point within `bound` of a query lies in a cell at most ceil(bound / res) cells from the query's, per axis
    reach = int(math.ceil(bound / res)) + 1
    bound2 = bound * bound
    out = np.full(queries.shape[0], np.inf)
    for s in range(queries.shape[0]):
        best = _nearest_sq(start, pts, box_lo, box_hi, shape, reach, bound2, query_cells[s, 0], query_cells[s, 1],
                           query_cells[s, 2], queries[s, 0], queries[s, 1], queries[s, 2])
        if best < bound2:
            out[s] = math.sqrt(best)
    return out


def nearest_point_distances(points: np.ndarray, origin: np.ndarray, res: float, shape: tuple[int, ...], pad: int,
                            centres: np.ndarray, bound: float) -> np.ndarray:
    """(S,) distance from the centre of each cell `centres[s]` (indices of the grid at `origin` with cell `res`) to
    the nearest of `points`, or inf when none is nearer than `bound`. Points are bucketed in that grid padded by
    `pad` cells (`shape`: the padded shape); one outside it must be farther than `bound` from every centre,
    which holds when (pad + 1/2) * res > bound (checked)."""
    if not (pad + 0.5) * res > bound:
        raise ValueError(f"a pad of {pad} cells of {res} m does not reach the bound {bound} m")
    points, cells, origin, shape_a = _bucket_inputs(points, origin, res, shape, pad)
    return _nearest(points, cells, origin, float(res), shape_a, int(pad), np.ascontiguousarray(centres, dtype=np.int64),
                    float(bound))


@numba.njit(cache=True)
def point_cells(points: np.ndarray, origin: np.ndarray, res: float, shape: np.ndarray, pad: int) -> np.ndarray:
    """(P,3) int64: each point's cell in the grid of `shape` whose unpadded part starts at `origin` (pad cells
    in), floor((p - origin) / res) + pad per axis as NumPy computes it; a row of -1 for a point outside the grid
    (or not finite)."""
    cells = np.empty((points.shape[0], 3), dtype=np.int64)
    for p in range(points.shape[0]):
        inside = True
        for a in range(3):
            v = np.floor((points[p, a] - origin[a]) / res)
            if not (-pad <= v < shape[a] - pad):  # false for NaN too
                inside = False
                break
            cells[p, a] = int(v) + pad
        if not inside:
            cells[p, 0] = cells[p, 1] = cells[p, 2] = -1
    return cells


def _bucket_inputs(points: np.ndarray, origin: np.ndarray, res: float, shape: tuple[int, ...], pad: int):
    """(points as float64, each point's cell in the padded grid or -1 outside it, origin, shape) for the kernels."""
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    origin = np.asarray(origin, dtype=np.float64)
    shape_a = np.asarray(shape, dtype=np.int64)
    return points, point_cells(points, origin, float(res), shape_a, int(pad)), origin, shape_a


class PointBuckets:
    """A point set bucketed once in a padded grid (`_buckets`), for exact nearest-point distances from any
    number of query coordinates inside the unpadded grid at `origin`: scipy's cKDTree query with
    distance_upper_bound, bit for bit, without building a tree. A point outside the padded grid is at least
    pad * res from every query, so a bound must stay below pad * res (checked)."""

    def __init__(self, points: np.ndarray, origin: np.ndarray, res: float, shape: tuple[int, ...], pad: int) -> None:
        points, cells, self.origin, self.shape = _bucket_inputs(points, origin, res, shape, pad)
        self.res, self.pad = float(res), int(pad)
        self.arrays = _buckets(points, cells, self.shape)  # (start, pts, box_lo, box_hi)

    def distances(self, queries: np.ndarray, bound: float) -> np.ndarray:
        """(Q,) distance from each query to the nearest point, inf when none is nearer than `bound`."""
        if not self.pad * self.res > bound:
            raise ValueError(f"a pad of {self.pad} cells of {self.res} m does not reach the bound {bound} m")
        queries = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        if not np.all((queries >= self.origin) & (queries <= self.origin + (self.shape - 2 * self.pad) * self.res)):
            raise ValueError("PointBuckets.distances: a query lies outside the grid")
        query_cells = np.minimum(np.floor((queries - self.origin) / self.res).astype(np.int64) + self.pad,
                                 self.shape - 1)
        return _nearest_to(*self.arrays, self.res, self.shape, queries, query_cells, float(bound))

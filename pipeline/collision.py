"""Collision model of one tile: an obstacle distance field on a regular grid.

Built once per tile from its points and shared by the queries, paths and corridors stages.
Cell (i,j,k) has its centre at origin + (i+0.5, j+0.5, k+0.5) * resolution, origin = -n*resolution/2,
so the grid covers the box [-size/2, size/2] (slightly more when size is not a multiple of the
resolution). The box faces are not obstacles; anything outside the box is not free.

Unknown space (`unknown`, the cells no sensor observed, `pipeline.observed`) is an obstacle: its
cells are occupied in the distance field, and the centres of unknown cells next to observed space
join `obstacles`, the point set corridor inflation keeps its polytopes away from. So every stage
that asks this model (queries, paths, corridors) stays in observed space without knowing about it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from allocgen.pipeline.distance_field import PointBuckets, nearest_point_distances, point_cells, squared_edt


def _pad(safety_radius: float, res: float) -> int:
    """Cells of padding around a tile's grid: points just outside the box still inflate into it."""
    return int(np.ceil(safety_radius / res)) + 2


def _occupancy(points: np.ndarray, size: np.ndarray, res: float, safety_radius: float, unknown: np.ndarray | None
               ) -> tuple[np.ndarray, int, np.ndarray, np.ndarray, float]:
    """(padded occupancy grid, pad in cells, grid origin, obstacle points, observed fraction) of a tile:
    the cells holding points and the `unknown` cells; the points with the unknown-space boundary appended."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    shape = np.maximum(np.ceil(size / res - 1e-9).astype(int), 1)
    origin = -shape * res / 2.0
    pad = _pad(safety_radius, res)
    occ = np.zeros(shape + 2 * pad, dtype=bool)
    if len(points):
        cells = point_cells(np.ascontiguousarray(points), origin, res, np.asarray(occ.shape, dtype=np.int64), pad)
        occ[tuple(cells[cells[:, 0] >= 0].T)] = True
    observed_fraction = 1.0
    if unknown is not None and unknown.any():
        unknown = np.asarray(unknown, dtype=bool)
        if unknown.shape != tuple(shape):
            raise ValueError(f"unknown grid has shape {unknown.shape}, the collision grid {tuple(shape)}")
        observed_fraction = float(1.0 - unknown.mean())
        inner = (slice(pad, -pad),) * 3
        # boundary: unknown cells with an observed cell among their 6 face neighbours (a surface of
        # points one cell apart: no convex polytope kept safety_radius >= resolution away crosses it)
        boundary = origin + (_unknown_boundary(np.ascontiguousarray(unknown)) + 0.5) * res
        occ[inner] |= unknown
        points = np.concatenate([points, boundary]) if len(boundary) else points
    return occ, pad, origin, points, observed_fraction


@nb.njit(cache=True, nogil=True)
def _unknown_boundary(unknown):  # pragma: no cover - compiled
    """(B,3) int64 indices, in C order, of the unknown cells with an observed cell among their 6 face neighbours
    inside the grid: np.argwhere(unknown & ndimage.binary_dilation(~unknown)), in one kernel (a count, then the
    indices) instead of a dilated copy of the grid, its AND and a scan of it."""
    nx, ny, nz = unknown.shape
    out = np.empty((0, 3), np.int64)
    for fill in range(2):  # count, then write
        n = 0
        for i in range(nx):
            for j in range(ny):
                for k in range(nz):
                    if not unknown[i, j, k]:
                        continue
                    if ((i > 0 and not unknown[i - 1, j, k]) or (i + 1 < nx and not unknown[i + 1, j, k])
                            or (j > 0 and not unknown[i, j - 1, k]) or (j + 1 < ny and not unknown[i, j + 1, k])
                            or (k > 0 and not unknown[i, j, k - 1]) or (k + 1 < nz and not unknown[i, j, k + 1])):
                        if fill:
                            out[n, 0], out[n, 1], out[n, 2] = i, j, k
                        n += 1
        if not fill:
            out = np.empty((n, 3), np.int64)
    return out


def _shell_band(res: float) -> float:
    """Half-width of the band around safety_radius where the grid distance is replaced by the exact one."""
    return res * np.sqrt(3.0) / 2.0 + 1e-6


def _ball_boxes(r2: float) -> list[tuple[int, int, int]]:
    """Half-sizes (i, j, k) of the maximal boxes [-i, i] x [-j, j] x [-k, k] of integer offsets inside the
    ball |o|^2 <= r2 (in cells^2): their union is exactly the ball's offsets (a box lies in the ball iff its
    corner does), so a dilation by the ball is the union of separable box dilations."""
    if r2 < 0:
        return []
    k = int(np.floor(np.sqrt(r2)))
    inside = [(a, b, c) for a in range(k + 1) for b in range(k + 1) for c in range(k + 1) if a * a + b * b + c * c <= r2]
    return [t for t in inside if not any(u != t and all(x >= y for x, y in zip(u, t)) for u in inside)]


def _dilate_ball(grid: np.ndarray, r2: float) -> np.ndarray:
    """grid dilated by every integer offset o with |o|^2 <= r2 (in cells^2; False where none)."""
    from scipy import ndimage  # here: the reference, and the bound's path for radii of many cells only

    out = np.zeros_like(grid)
    for i, j, k in _ball_boxes(r2):
        out |= ndimage.maximum_filter(grid, size=(2 * i + 1, 2 * j + 1, 2 * k + 1), mode="constant", cval=False)
    return out


@nb.njit(cache=True, nogil=True)
def _grid_distances(sq, pad, res32, r32, band):  # pragma: no cover - compiled
    """(float32 distances of the inner grid (pad cells off each face), (S,3) int64 inner indices, in C order, of
    its cells with |distance - r| <= band): the distance is float32(sqrt(sq)) * res in float32, i.e. scipy's
    distance_transform_edt(~occ) bit for bit; the band test is NumPy's np.abs(dist - r) <= band (a float32
    difference, compared in float64), one pass instead of five whole-grid array operations."""
    nx, ny, nz = sq.shape[0] - 2 * pad, sq.shape[1] - 2 * pad, sq.shape[2] - 2 * pad
    dist = np.empty((nx, ny, nz), np.float32)
    count = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                v = np.float32(math.sqrt(sq[i + pad, j + pad, k + pad])) * res32
                dist[i, j, k] = v
                if np.float64(abs(v - r32)) <= band:
                    count += 1
    shell = np.empty((count, 3), np.int64)
    s = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if np.float64(abs(dist[i, j, k] - r32)) <= band:
                    shell[s, 0], shell[s, 1], shell[s, 2] = i, j, k
                    s += 1
    return dist, shell


@nb.njit(cache=True, nogil=True)
def _set_shell(dist, shell, d):  # pragma: no cover - compiled
    """dist at the shell cells replaced by their exact distances `d` (float64, rounded to float32); an inf
    (no point within the bound) keeps the grid value."""
    for s in range(shell.shape[0]):
        if math.isfinite(d[s]):
            dist[shell[s, 0], shell[s, 1], shell[s, 2]] = np.float32(d[s])


@nb.njit(cache=True, nogil=True)
def connected_components(free):  # pragma: no cover - compiled
    """(int32 labels, count) of the 6-connected components of the True cells, numbered from 1 in the C order of
    their first cell (0 elsewhere): scipy.ndimage.label(free), cell for cell (tests/test_collision.py), by a
    depth-first fill from each first cell, without importing scipy.ndimage (~0.05 s of CPU per worker)."""
    nx, ny, nz = free.shape
    cells = free.ravel()
    labels = np.zeros(nx * ny * nz, np.int32)
    stack = np.empty(nx * ny * nz, np.int64)
    syz = ny * nz
    n = 0
    for c in range(nx * ny * nz):
        if not cells[c] or labels[c] != 0:
            continue
        n += 1
        labels[c] = n
        stack[0] = c
        top = 1
        while top > 0:
            top -= 1
            u = stack[top]
            i, j, k = u // syz, (u // nz) % ny, u % nz
            for v, ok in ((u - syz, i > 0), (u + syz, i < nx - 1), (u - nz, j > 0), (u + nz, j < ny - 1),
                          (u - 1, k > 0), (u + 1, k < nz - 1)):
                if ok and cells[v] and labels[v] == 0:
                    labels[v] = n
                    stack[top] = v
                    top += 1
    return labels.reshape((nx, ny, nz)), n


@nb.njit(cache=True, nogil=True)
def label_box(labels, label):  # pragma: no cover - compiled
    """(3,) int64 edge lengths in cells of the bounding box of the cells holding `label` (zeros when none):
    the slices' spans of scipy.ndimage.find_objects(labels)[label - 1]."""
    nx, ny, nz = labels.shape
    lo = np.array([nx, ny, nz], np.int64)
    hi = np.full(3, -1, np.int64)
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if labels[i, j, k] == label:
                    lo[0], hi[0] = min(lo[0], i), max(hi[0], i)
                    lo[1], hi[1] = min(lo[1], j), max(hi[1], j)
                    lo[2], hi[2] = min(lo[2], k), max(hi[2], k)
    return np.maximum(hi - lo + 1, 0)


_FAR = 1 << 14  # a squared cell distance beyond every ball of `_yz_sq_dist` (int16; reach <= _MAX_REACH)
_MAX_REACH = 64  # cells: squared offsets (<= 3 * 64^2) stay below _FAR


@nb.njit(cache=True, nogil=True)
def _yz_sq_dist(grid, reach):  # pragma: no cover - compiled
    """(nx,ny,nz) int16: min over set cells s = c + (0, dj, dk) with |dj|, |dk| <= reach of dj^2 + dk^2
    (_FAR where none): the first two passes of a windowed separable squared distance transform."""
    nx, ny, nz = grid.shape
    cap = reach + 1
    g1 = np.empty((nx, ny, nz), np.int16)
    for i in range(nx):
        for j in range(ny):
            d = cap
            for k in range(nz):  # |dk| to the nearest set cell along z, capped at reach + 1
                if grid[i, j, k]:
                    d = 0
                elif d < cap:
                    d += 1
                g1[i, j, k] = d
            d = cap
            for k in range(nz - 1, -1, -1):
                if grid[i, j, k]:
                    d = 0
                elif d < cap:
                    d += 1
                v = min(d, g1[i, j, k])
                g1[i, j, k] = v * v if v <= reach else _FAR
    g2 = np.empty((nx, ny, nz), np.int16)
    for i in range(nx):
        for j in range(ny):
            row = g2[i, j]
            row[:] = _FAR
            for dj in range(max(-reach, -j), min(reach, ny - 1 - j) + 1):
                src = g1[i, j + dj]
                w = dj * dj
                for k in range(nz):
                    v = src[k] + w
                    if v < row[k]:
                        row[k] = v
    return g2


@nb.njit(cache=True, nogil=True)
def _count_clear(shape, g_occ, r_occ, n_occ, g_unk, r_unk, n_unk, pad):  # pragma: no cover - compiled
    """Number of cells of the inner grid (pad cells off each face) with no set cell of the first grid within
    squared offset n_occ and none of the second within n_unk: the last pass, over x, of `_yz_sq_dist`'s
    fields (a field with reach -1 is never read: nothing is within any offset)."""
    nx, ny, nz = shape
    count = 0
    m = nz - 2 * pad
    near = np.empty(m, np.bool_)
    for i in range(pad, nx - pad):
        for j in range(pad, ny - pad):
            near[:] = False
            for di in range(max(-r_occ, -i), min(r_occ, nx - 1 - i) + 1):
                src = g_occ[i + di, j, pad:pad + m]
                limit = n_occ - di * di
                for k in range(m):
                    near[k] |= src[k] <= limit
            for di in range(max(-r_unk, -i), min(r_unk, nx - 1 - i) + 1):
                src = g_unk[i + di, j, pad:pad + m]
                limit = n_unk - di * di
                for k in range(m):
                    near[k] |= src[k] <= limit
            for k in range(m):
                if not near[k]:
                    count += 1
    return count


def _ball_clear_count(occ: np.ndarray, r2_occ: float, unk: np.ndarray | None, r2_unk: float, pad: int) -> int:
    """Number of inner cells (pad off each face) outside `_dilate_ball(occ, r2_occ) | _dilate_ball(unk, r2_unk)`
    (`unk` None: no second dilation), from exact integer squared offsets instead of box filters: o^2 <= r2 iff
    o^2 <= floor(r2), and every component of such an offset is within floor(sqrt(r2))."""
    def field(grid: np.ndarray | None, r2: float) -> tuple[np.ndarray, int, int]:
        if grid is None or r2 < 0:
            return np.zeros((1, 1, 1), np.int16), -1, -1  # the empty ball
        reach = int(np.floor(np.sqrt(r2)))
        return _yz_sq_dist(np.ascontiguousarray(grid, dtype=np.bool_), reach), reach, int(np.floor(r2))

    if max(r2_occ, r2_unk) > _MAX_REACH**2:  # a radius of many cells: the box filters (the reference)
        blocked = _dilate_ball(occ, r2_occ) | (_dilate_ball(unk, r2_unk) if unk is not None else False)
        return int(np.count_nonzero(~blocked[(slice(pad, -pad),) * 3]))
    g_o, reach_o, n_o = field(occ, r2_occ)
    g_u, reach_u, n_u = field(unk, r2_unk)
    return int(_count_clear(occ.shape, g_o, reach_o, n_o, g_u, reach_u, n_u, pad))


def free_fraction_bound(points: np.ndarray, size, resolution: float, safety_radius: float,
                        unknown: np.ndarray | None = None) -> float:
    """An upper bound of `CollisionModel.build(...).free.mean()` at a fraction of its cost (no distance
    transform, no exact distances), so `bound < threshold` proves `free.mean() < threshold`.

    A cell is surely not free (true distance <= r - 1e-6 to an obstacle point of `build`, or a grid distance
    below r outside the exact band) when
    - a cell holding a point is within an offset o, |o| * res <= r - res*sqrt(3)/2 - 1e-6 (the point is
      at most res*sqrt(3)/2 from its cell centre), or
    - an unknown cell is within |o| * res <= r - 1e-6: on a lattice path from it to the (observed) cell, each
      coordinate moving monotonically, the last unknown cell is a boundary cell (its centre is an obstacle
      point) no farther than the unknown cell.
    Both hold in `build`'s own float32 arithmetic: an unknown-cell offset counts only if the distance
    `build` would store for it (grid or exact, within 1e-12 relative) is not > r."""
    size = np.asarray(size, dtype=float)
    res, r = float(resolution), float(safety_radius)
    occ, pad, _, _, _ = _occupancy(points, size, res, r, None)
    reach = (r - res * np.sqrt(3.0) / 2.0 - 1e-6) / res  # points: not grid-aligned, a margin
    r2_occ = reach * reach if reach >= 0 else -1.0
    inner = (slice(pad, -pad),) * 3
    unk, n2 = None, -1
    if unknown is not None and unknown.any():
        n2 = -1
        while True:  # the largest squared offset (cells^2) whose stored distance is surely not > r
            d = np.sqrt(float(n2 + 1)) * res
            stored = np.array([np.float32(np.sqrt(float(n2 + 1))) * np.float32(res), d * (1 + 1e-12)], dtype=np.float32)
            if np.any(stored > safety_radius):
                break
            n2 += 1
        unk = np.zeros_like(occ)
        unk[inner] = np.asarray(unknown, dtype=bool)
    # the cells outside both dilations (`_dilate_ball`, the reference), counted without building them
    n_inner = int(np.prod(np.asarray(occ.shape) - 2 * pad))
    return _ball_clear_count(occ, r2_occ, unk, float(n2), pad) / n_inner


@dataclass
class CollisionModel:
    """Inflated occupancy of one tile: a distance field on a regular grid covering the tile box (centred at 0).

    `distance` is the grid (cell-centre to occupied-cell-centre) distance, off by at most
    resolution*sqrt(3)/2 from the true distance to the points, except near the inflation surface
    where it is exact; so `free` is exact at every cell centre (true distance > safety_radius).
    """

    size: np.ndarray  # (3,) tile box edge lengths, box = [-size/2, size/2]
    resolution: float  # grid cell edge [m]
    safety_radius: float  # inflation [m]
    distance: np.ndarray  # (nx,ny,nz) float32: distance from each cell centre to the nearest obstacle point [m]
    free: np.ndarray  # (nx,ny,nz) bool: distance > safety_radius
    obstacles: np.ndarray  # (P,3) float64 obstacle points (the tile points, then the unknown-space boundary)
    origin: np.ndarray = field(default=None)  # (3,) corner of cell (0,0,0)
    observed_fraction: float = 1.0  # fraction of grid cells observed (1: fully known map)
    _free_flat: np.ndarray = field(default=None, repr=False, compare=False)
    _scalar: ScalarLookup | None = field(default=None, repr=False, compare=False)
    _components: tuple | None = field(default=None, repr=False, compare=False)
    _buckets: PointBuckets | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.size = np.asarray(self.size, dtype=float)
        shape = np.asarray(self.free.shape)
        if self.origin is None:
            self.origin = -shape * self.resolution / 2.0
        self._free_flat = np.ascontiguousarray(self.free).ravel()
        self._half = self.size / 2.0
        self._strides = np.array([self.free.shape[1] * self.free.shape[2], self.free.shape[2], 1], dtype=np.int64)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_scalar"] = None  # a cache of ~1e6 Python floats: rebuilt on demand, never shipped
        state["_buckets"] = None  # rebuilt on demand from the obstacles
        return state

    def components(self) -> tuple[np.ndarray, int]:
        """(labels, count) of the 6-connected components of free space (label 0: occupied); computed once,
        shared by the tiles stage's fragmentation check and the queries stage's reachability check."""
        if self._components is None:
            self._components = connected_components(np.ascontiguousarray(self.free))
        return self._components

    @classmethod
    def build(cls, points: np.ndarray, size, resolution: float, safety_radius: float,
              unknown: np.ndarray | None = None) -> CollisionModel:
        """Mark the cells holding points (and the `unknown` cells, a bool grid of the model's shape),
        Euclidean distance transform, then exact distances near the inflation surface so that
        `free` does not depend on where points sit in their cells."""
        size = np.asarray(size, dtype=float)
        res = float(resolution)
        safety_radius = float(safety_radius)  # compared with the float32 distances as float32 (NumPy's rule for a float)
        occ, pad, origin, points, observed_fraction = _occupancy(points, size, res, safety_radius, unknown)
        inner_shape = tuple(np.asarray(occ.shape) - 2 * pad)
        if occ.any():
            # The grid distance is within e = res*sqrt(3)/2 of the true one (a point vs its cell centre),
            # so only cells with |grid - safety_radius| <= e can be misclassified: those get exact
            # distances, which makes `free` exact at every cell centre.
            band = _shell_band(res)
            dist, shell = _grid_distances(squared_edt(occ, pad), pad, np.float32(res), np.float32(safety_radius), band)
            if len(points) and len(shell):
                d = nearest_point_distances(points, origin, res, occ.shape, pad, shell, safety_radius + 2.0 * band)
                _set_shell(dist, shell, d)
        else:
            dist = np.full(inner_shape, np.inf, dtype=np.float32)
        free = dist > safety_radius
        if unknown is not None and unknown.any():
            # an unknown cell is never free: with safety_radius below the band its grid distance 0 falls in
            # the band, and the nearest obstacle point (a boundary centre) can be farther than the radius
            free &= ~np.asarray(unknown, dtype=bool)
        return cls(
            size=size,
            resolution=res,
            safety_radius=float(safety_radius),
            distance=dist,
            free=free,
            obstacles=points,
            origin=origin,
            observed_fraction=observed_fraction,
        )

    # ---- lookups -------------------------------------------------------------------------------
    def _cells(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat cell index of each point and whether the point is inside the box."""
        xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
        inside = np.all(np.abs(xyz) <= self._half, axis=1)
        idx = np.floor((xyz - self.origin) / self.resolution).astype(np.int64)
        np.clip(idx, 0, np.asarray(self.free.shape) - 1, out=idx)
        return idx @ self._strides, inside

    def clearance(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) distance field at points (nearest cell); 0 outside the box."""
        flat, inside = self._cells(xyz)
        out = self.distance.ravel()[flat].astype(np.float64)
        out[~inside] = 0.0
        return out

    def obstacle_distances(self, xyz: np.ndarray, bound: float) -> np.ndarray:
        """(N,) exact distance from points inside the box to the nearest obstacle point, inf beyond `bound`
        (at most the grid's padding, safety_radius + 2 cells): a k-d tree's bounded query, bit for bit."""
        if self._buckets is None:
            pad = _pad(self.safety_radius, self.resolution)
            self._buckets = PointBuckets(self.obstacles, self.origin, self.resolution,
                                         tuple(np.asarray(self.free.shape) + 2 * pad), pad)
        return self._buckets.distances(xyz, bound)

    def points_free(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) bool: inside the box and in a free cell."""
        flat, inside = self._cells(xyz)
        return self._free_flat[flat] & inside

    def scalar_lookup(self) -> ScalarLookup:
        """Cached pure-Python view of the grid for per-point tests (the planner's callbacks)."""
        if self._scalar is None:
            self._scalar = ScalarLookup(self)
        return self._scalar

    def point_free(self, x: float, y: float, z: float) -> bool:
        """Scalar points_free without numpy overhead."""
        return self.scalar_lookup().value(x, y, z) > 0.0

    def segments_free(self, a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
        """(N,) bool: every point sampled along a[i]->b[i] at spacing <= step (ends included) is free."""
        a = np.asarray(a, dtype=float).reshape(-1, 3)
        b = np.asarray(b, dtype=float).reshape(-1, 3)
        n_seg = len(a)
        if n_seg == 0:
            return np.zeros(0, dtype=bool)
        length = np.linalg.norm(b - a, axis=1)
        counts = np.ceil(length / step).astype(np.int64) + 1  # samples per segment, >= 1 interval
        counts = np.maximum(counts, 2)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        seg = np.repeat(np.arange(n_seg), counts)
        t = (np.arange(seg.size) - starts[seg]) / (counts[seg] - 1)
        pts = a[seg] + t[:, None] * (b - a)[seg]
        pts[starts + counts - 1] = b  # a + 1*(b-a) can round past b (and out of the box)
        ok = self.points_free(pts)
        return np.logical_and.reduceat(ok, starts)

    @property
    def free_fraction(self) -> float:
        """Fraction of free cells (the tiles stage filters on it)."""
        return float(self.free.mean())


class ScalarLookup:
    """Grid values as a flat Python list: value(x,y,z) is the distance of a free cell, -1 otherwise.

    One list lookup per point (~0.3 us) instead of numpy's per-call overhead (~5 us); the planner
    tests single points from OMPL callbacks. Outside the box the value is -1 (not free).
    """

    def __init__(self, model: CollisionModel) -> None:
        self.values: list[float] = np.where(model.free, model.distance.astype(np.float64), -1.0).ravel().tolist()
        self.origin = tuple(float(v) for v in model.origin)
        self.resolution = float(model.resolution)
        nx, ny, nz = model.free.shape
        self.strides = (ny * nz, nz)
        self.max_index = (nx - 1, ny - 1, nz - 1)
        self.half = tuple(float(v) for v in model.size / 2.0)

    def value(self, x: float, y: float, z: float) -> float:
        hx, hy, hz = self.half
        if not (-hx <= x <= hx and -hy <= y <= hy and -hz <= z <= hz):
            return -1.0
        ox, oy, oz = self.origin
        mx, my, mz = self.max_index
        # same arithmetic as CollisionModel._cells, so scalar and vectorized tests agree bit for bit
        res = self.resolution
        i = min(int((x - ox) / res), mx)
        j = min(int((y - oy) / res), my)
        k = min(int((z - oz) / res), mz)
        return self.values[i * self.strides[0] + j * self.strides[1] + k]


@nb.njit(cache=True, nogil=True)
def _voxel_keys(points, voxel, lo):  # pragma: no cover - compiled
    """(key of each point's voxel, number of possible keys): floor((p - lo) / voxel) per axis, shifted to start
    at 0, as a row-major index over the occupied index box."""
    n = points.shape[0]
    idx = np.empty((n, 3), np.int64)
    mn = np.empty(3, np.int64)
    mx = np.empty(3, np.int64)
    for i in range(n):
        for a in range(3):
            v = np.int64(np.floor((points[i, a] - lo[a]) / voxel))
            idx[i, a] = v
            if i == 0 or v < mn[a]:
                mn[a] = v
            if i == 0 or v > mx[a]:
                mx[a] = v
    d1 = mx[1] - mn[1] + 1
    d2 = mx[2] - mn[2] + 1
    key = np.empty(n, np.int64)
    for i in range(n):
        key[i] = ((idx[i, 0] - mn[0]) * d1 + (idx[i, 1] - mn[1])) * d2 + (idx[i, 2] - mn[2])
    return key, float(mx[0] - mn[0] + 1) * float(d1) * float(d2)


@nb.njit(cache=True, nogil=True)
def _voxel_means(points, key, order):  # pragma: no cover - compiled
    """Mean of the points of each distinct key, in increasing key order, sums accumulated in input order (as
    np.bincount's). `order` sorts the keys; empty: keys are ranked through a table over 0..max(key)."""
    n = key.shape[0]
    group = np.empty(n, np.int64)
    if order.shape[0] == 0:
        table = np.zeros(key.max() + 1, np.int64)
        for i in range(n):
            table[key[i]] = 1
        g = 0
        for v in range(table.shape[0]):
            if table[v]:
                table[v] = g
                g += 1
        for i in range(n):
            group[i] = table[key[i]]
    else:
        g = -1
        last = -1
        for q in range(n):
            i = order[q]
            if g < 0 or key[i] != last:
                g += 1
                last = key[i]
            group[i] = g
        g += 1
    sums = np.zeros((g, 3))
    counts = np.zeros(g, np.int64)
    for i in range(n):
        c = group[i]
        counts[c] += 1
        for a in range(3):
            sums[c, a] += points[i, a]
    for c in range(g):
        for a in range(3):
            sums[c, a] = sums[c, a] / counts[c]
    return sums


def voxel_downsample(points: np.ndarray, voxel: float, lo: np.ndarray) -> np.ndarray:
    """Mean of the points in each voxel of a grid anchored at lo, ordered by voxel (deterministic)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0 or voxel <= 0:
        return points
    # = np.unique of the voxel keys with each voxel's mean by np.bincount, compiled (tests/test_observed.py compares
    # them on scanned tiles)
    key, n_keys = _voxel_keys(points, float(voxel), np.broadcast_to(np.asarray(lo, np.float64), (3,)).copy())
    order = np.zeros(0, np.int64) if n_keys <= 16 * len(points) + 1024 else np.argsort(key, kind="stable")
    return _voxel_means(points, key, order)

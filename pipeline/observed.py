"""Observed space of a tile: which cells of its collision grid a sensor actually saw.

Unknown space is not free (DESIGN.md, "Observed space"): the collision model counts unobserved
cells as occupied (`pipeline.collision.CollisionModel.build(..., unknown=...)`), so queries, paths
and corridors stay where the map can vouch for them.

With sensor poses (M3ED `<seq>_pose_gt.h5`, ROS bag poses) a cell is observed when a ray from a
sensor position to a return crosses it (OctoMap-style free-space carving, a 3D DDA voxel traversal
[Amanatides & Woo 1987] compiled with numba), or when it holds a return.
- A global map has no per-scan association, so each return is assigned to the `rays_per_return`
  nearest sensor positions within `max_range` (positions first thinned to one per `pose_spacing`
  metres along the trajectory, so the nearest ones are not the same place seen at 10 Hz). ROS bags
  are treated the same way: their clouds are merged and voxel-downsampled into one map at load, which
  drops the scan of each return, and the sensor position of every cloud used is kept as the trajectory.
- A ray that meets a cell holding a return more than `END_TOLERANCE` before its own end could not
  have been a line of sight (that pose was occluded from the return): it marks nothing.
- Rays are traced only inside the tile grid; returns within `RAY_WINDOW` metres of the tile box
  (not only those inside it) shoot rays, so space seen through the tile towards outside returns counts.
  Occluders outside the box are not seen by the occlusion test; that errs towards observed only for
  rays whose pose is outside the box.

Once per map (`build_observation_grid`, what the tiles stage uses with poses): the same rule on the whole map,
on the lattice of `resolution`-cells anchored at the map frame's 0, stored in sparse BLOCK^3-cell blocks
(`ObservationGrid`); a tile's grid is a slice of it, its origin snapped to the lattice (`snap_origin`). Every
return voxel (the cell mean of the map's returns) shoots its rays, each traced over its whole length against
every cell holding a return. So the slice equals the per-tile result above (`observed_from_rays` on the
returns within RAY_WINDOW) wherever that window has every ray that reaches it and every occluder of those
rays lies in the box (tests/test_observation_grid.py); elsewhere they differ, by construction, in two ways:
a ray to a return beyond RAY_WINDOW marks the cells it crosses in the slice only, and a ray blocked by a
return outside the box marks its cells in the per-tile result only. Both keep "observed" meaning "crossed by
an unblocked ray or holding a return". Float rounding differs between the two frames (map vs tile); a ray
grazing a cell edge within ~1e-12 m could step differently (none seen on the fixtures).

Without poses (a plain PCD/PLY/XYZ), the fallback rule from the returns alone: the xy columns
(COLUMN_CELL metres) that hold returns, dilated by one column, are observed from the column's lowest
return up to the scanned envelope, the highest return within ENVELOPE_RADIUS metres (a disk: the columns
whose centres lie within ENVELOPE_RADIUS of the column's centre, so a return counts up to half a column
diagonal beyond it, 5.35 m; never the square window's 7.4 m corners). Space outside the
scanned footprint (beside a room, beyond a sweep's reach) and above everything scanned is unknown.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba as nb
import numpy as np

from allocgen.pipeline.collision import voxel_downsample

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

END_TOLERANCE = 0.5  # [m] a ray may graze cells holding returns this close to its end (surfaces at shallow incidence)
RAY_WINDOW = 3.0  # [m] returns this far outside the tile box still shoot rays through it
COLUMN_CELL = 0.5  # [m] xy column size of the no-pose fallback
ENVELOPE_RADIUS = 5.0  # [m] neighbourhood whose highest return bounds the fallback's observed height


@dataclass(frozen=True)
class RayOptions:
    """How returns are associated with sensor positions (source options `max_range`, `rays_per_return`,
    `pose_spacing`)."""

    max_range: float = 40.0  # [m] a return is seen only from positions this close
    rays_per_return: int = 3
    pose_spacing: float = 1.0  # [m]

    @classmethod
    def from_options(cls, options: dict) -> RayOptions:
        return cls(float(options.get("max_range") or cls.max_range), int(options.get("rays_per_return", cls.rays_per_return)),
                   float(options.get("pose_spacing", cls.pose_spacing)))


def thin_positions(positions: np.ndarray, spacing: float) -> np.ndarray:
    """Positions in trajectory order, keeping one whenever the sensor moved `spacing` from the last kept."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(positions) == 0 or spacing <= 0:
        return positions
    keep = [0]
    last = positions[0]
    for i in range(1, len(positions)):  # O(N) Python loop over poses (thousands), once per source
        if np.sum((positions[i] - last) ** 2) >= spacing * spacing:
            keep.append(i)
            last = positions[i]
    return positions[keep]


def grid_shape(size: np.ndarray, resolution: float) -> np.ndarray:
    """The collision grid's shape for a tile size (as `CollisionModel.build`)."""
    return np.maximum(np.ceil(np.asarray(size, float) / resolution - 1e-9).astype(int), 1)


@nb.njit(cache=True, nogil=True, inline="always")
def _clip(o, d, lo, hi, t0, t1):  # pragma: no cover - compiled
    """The slab test of one axis on the segment's parameter interval [t0, t1]."""
    if d == 0.0:
        if o < lo or o >= hi:
            return 1.0, 0.0
        return t0, t1
    ta = (lo - o) / d
    tb = (hi - o) / d
    if ta > tb:
        ta, tb = tb, ta
    return max(t0, ta), min(t1, tb)


@nb.njit(cache=True, nogil=True, inline="always")
def _start(o, d, tm, lo, res, n):  # pragma: no cover - compiled
    """(cell, step, tmax, tdelta) of one axis for the traversal entering at o + tm d."""
    c = int(np.floor((o + tm * d - lo) / res))
    c = min(max(c, 0), n - 1)
    if d > 0.0:
        return c, 1, (lo + (c + 1) * res - o) / d, res / d
    if d < 0.0:
        return c, -1, (lo + c * res - o) / d, -res / d
    return c, 0, np.inf, np.inf


@nb.njit(cache=True, nogil=True)
def _cast(origins, ends, occ, lo, res, end_tol, seen, buf):  # pragma: no cover - compiled
    """Amanatides-Woo traversal of every ray clipped to the grid; the cells of the rays not blocked by a cell
    holding a return (entered before END_TOLERANCE of the end) are marked in `seen`. Scalar per-axis state and
    flat cell indices (no per-ray allocation); the float arithmetic of every step is the per-axis formula."""
    nx, ny, nz = occ.shape
    occf = occ.reshape(occ.size)  # views (both C-contiguous)
    seenf = seen.reshape(seen.size)
    sy, sx = nz, ny * nz
    lo0, lo1, lo2 = lo[0], lo[1], lo[2]
    hi0 = lo0 + nx * res
    hi1 = lo1 + ny * res
    hi2 = lo2 + nz * res
    nbuf = buf.shape[0]
    n_valid = 0
    for r in range(origins.shape[0]):
        o0, o1, o2 = origins[r, 0], origins[r, 1], origins[r, 2]
        d0, d1, d2 = ends[r, 0] - o0, ends[r, 1] - o1, ends[r, 2] - o2
        length = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if length <= 0.0:
            continue
        # clip the segment o + t d, t in [0, 1], to the grid box
        t0, t1 = _clip(o0, d0, lo0, hi0, 0.0, 1.0)
        t0, t1 = _clip(o1, d1, lo1, hi1, t0, t1)
        t0, t1 = _clip(o2, d2, lo2, hi2, t0, t1)
        if t0 > t1:
            continue
        tm = (t0 + t1) * 0.5 if t1 - t0 < 1e-12 else t0
        i, si, tmax0, td0 = _start(o0, d0, tm, lo0, res, nx)
        j, sj, tmax1, td1 = _start(o1, d1, tm, lo1, res, ny)
        k, sk, tmax2, td2 = _start(o2, d2, tm, lo2, res, nz)
        flat = i * sx + j * sy + k
        t_ok = 1.0 - end_tol / length  # a cell entered before this t must not hold a return
        n = 0
        t_enter = t0
        blocked = False
        while True:
            if occf[flat] and t_enter < t_ok:
                blocked = True
                break
            buf[n] = flat
            n += 1
            a = (2 if tmax2 < tmax1 else 1) if tmax1 < tmax0 else (2 if tmax2 < tmax0 else 0)  # the earliest boundary
            if a == 0:
                if tmax0 > t1 or n >= nbuf:
                    break
                t_enter = tmax0
                i += si
                if i < 0 or i >= nx:
                    break
                flat += si * sx
                tmax0 += td0
            elif a == 1:
                if tmax1 > t1 or n >= nbuf:
                    break
                t_enter = tmax1
                j += sj
                if j < 0 or j >= ny:
                    break
                flat += sj * sy
                tmax1 += td1
            else:
                if tmax2 > t1 or n >= nbuf:
                    break
                t_enter = tmax2
                k += sk
                if k < 0 or k >= nz:
                    break
                flat += sk
                tmax2 += td2
        if blocked:
            continue
        n_valid += 1
        for m in range(n):
            seenf[buf[m]] = True
    return n_valid


def cast_rays(origins: np.ndarray, ends: np.ndarray, occupied: np.ndarray, lo: np.ndarray, resolution: float,
              end_tolerance: float = END_TOLERANCE) -> tuple[np.ndarray, int]:
    """(cells crossed by the unblocked rays origins[i] -> ends[i], number of unblocked rays) on the grid
    whose cell (0,0,0) has corner `lo`; `occupied` marks the cells holding returns (occlusion test)."""
    seen = np.zeros(occupied.shape, dtype=np.bool_)
    origins = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 3)
    ends = np.ascontiguousarray(ends, dtype=np.float64).reshape(-1, 3)
    if len(origins) == 0:
        return seen, 0
    buf = np.empty(int(sum(occupied.shape)) + 8, np.int64)
    n = _cast(origins, ends, np.ascontiguousarray(occupied), np.asarray(lo, np.float64), float(resolution),
              float(end_tolerance), seen, buf)
    return seen, int(n)


def cell_indices(points: np.ndarray, lo: np.ndarray, resolution: float, shape) -> tuple[np.ndarray, np.ndarray]:
    """(cell index (N,3), inside mask) of points on a grid."""
    idx = np.floor((np.asarray(points, np.float64) - lo) / resolution).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.asarray(shape)), axis=1)
    return idx, ok


NEAREST_TIE = 1e-9  # relative: squared distances this close to each other or to the range decide nothing
MAX_BRUTE_POSITIONS = 256  # more candidate positions than this: the k-d tree answers


@nb.njit(cache=True, nogil=True)
def _nearest_within(ends, cand, k, bound2, tie):  # pragma: no cover - compiled
    """(which (N,k) int64: indices into `cand` of the k nearest candidates with squared distance < bound2, by
    distance, -1 when fewer; unsure (N,) bool: an end whose answer a rounding difference could change (the k-th
    and (k+1)-th distances within `tie` of each other, or one of them within `tie` of the bound))."""
    n, m = ends.shape[0], cand.shape[0]
    which = np.full((n, k), -1, np.int64)
    unsure = np.zeros(n, np.bool_)
    top_d = np.empty(k + 1)
    top_i = np.empty(k + 1, np.int64)
    hi = bound2 * (1.0 + tie)
    lo = bound2 * (1.0 - tie)
    for e in range(n):
        e0, e1, e2 = ends[e, 0], ends[e, 1], ends[e, 2]
        size = 0
        for p in range(m):
            x0, x1, x2 = e0 - cand[p, 0], e1 - cand[p, 1], e2 - cand[p, 2]
            d = x0 * x0 + x1 * x1 + x2 * x2
            if d >= hi or (size == k + 1 and d >= top_d[k]):
                continue
            q = size if size < k + 1 else k  # insert, keeping the k+1 smallest in order
            while q > 0 and top_d[q - 1] > d:
                if q < k + 1:
                    top_d[q] = top_d[q - 1]
                    top_i[q] = top_i[q - 1]
                q -= 1
            top_d[q] = d
            top_i[q] = p
            if size < k + 1:
                size += 1
        for q in range(min(size, k + 1)):
            if lo < top_d[q] < hi:  # near the range: the tree's rounding decides
                unsure[e] = True
        if size == k + 1 and top_d[k] - top_d[k - 1] <= tie * top_d[k]:
            unsure[e] = True
        c = 0
        for q in range(min(size, k)):
            if top_d[q] < bound2:
                which[e, c] = top_i[q]
                c += 1
    return which, unsure


@nb.njit(cache=True, nogil=True)
def _rays(ends, positions, which):  # pragma: no cover - compiled
    """(origins, ends) of the rays from positions[which[e, :]] (entries >= 0) to ends[e], end-major."""
    n, k = which.shape
    count = 0
    for e in range(n):
        for q in range(k):
            if which[e, q] >= 0:
                count += 1
    o = np.empty((count, 3))
    t = np.empty((count, 3))
    r = 0
    for e in range(n):
        for q in range(k):
            w = which[e, q]
            if w >= 0:
                for a in range(3):
                    o[r, a] = positions[w, a]
                    t[r, a] = ends[e, a]
                r += 1
    return o, t


def nearest_positions(ends: np.ndarray, positions: np.ndarray, k: int, max_range: float,
                      tree: cKDTree | None = None) -> np.ndarray:
    """(N,k) int64: for each end, the indices of its k nearest positions closer than max_range, nearest first,
    -1 for none: the sets `cKDTree.query(ends, k, distance_upper_bound=max_range)` returns. Positions farther
    than max_range from the ends' bounding box cannot be among them; the rest are compared by brute force
    (compiled), and the ends whose answer rests on a near-tie or lies near the range are asked of the tree."""
    ends = np.ascontiguousarray(ends, np.float64).reshape(-1, 3)
    positions = np.ascontiguousarray(positions, np.float64).reshape(-1, 3)

    def from_tree(points: np.ndarray) -> np.ndarray:
        from scipy.spatial import cKDTree  # here: a map's grid is cached, so most builds never cast rays

        t = tree if tree is not None else cKDTree(positions)
        dist, idx = t.query(points, k=k, distance_upper_bound=max_range)
        dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
        return np.where(np.isfinite(dist), idx, -1).astype(np.int64)

    if len(ends) == 0:
        return np.zeros((0, k), np.int64)
    gap = np.maximum(np.maximum(ends.min(axis=0) - positions, positions - ends.max(axis=0)), 0.0)
    keep = np.nonzero(np.sqrt((gap * gap).sum(axis=1)) <= max_range * (1 + 1e-6) + 1e-9)[0]
    if len(keep) == 0:  # no position within range of any end (a small max_range, a sensor far above)
        return np.full((len(ends), k), -1, np.int64)
    if len(keep) > MAX_BRUTE_POSITIONS:
        return from_tree(ends)
    which, unsure = _nearest_within(ends, positions[keep], k, max_range * max_range, NEAREST_TIE)
    which = np.where(which >= 0, keep[np.maximum(which, 0)], -1)
    if unsure.any():
        which[unsure] = from_tree(ends[unsure])
    return which


def observed_from_rays(returns: np.ndarray, positions: np.ndarray, size: np.ndarray, resolution: float,
                       opts: RayOptions, tree: cKDTree | None = None) -> np.ndarray:
    """(nx,ny,nz) bool observed cells of a tile grid (tile frame, box [-size/2, size/2]).

    returns: (N,3) tile-frame returns within RAY_WINDOW of the box; positions: (T,3) tile-frame sensor
    positions (already thinned); tree: cKDTree of positions (built when None)."""
    shape = grid_shape(size, resolution)
    lo = -shape * resolution / 2.0
    occ = np.zeros(tuple(shape), dtype=np.bool_)
    returns = np.asarray(returns, np.float64).reshape(-1, 3)
    idx, ok = cell_indices(returns, lo, resolution, shape)
    occ[tuple(idx[ok].T)] = True
    if len(positions) == 0 or len(returns) == 0:
        return occ
    # one ray end per grid cell holding returns (the cell's mean return): rays to points of one cell
    # cross the same cells within a voxel, at a fraction of the cost
    ends = voxel_downsample(returns, resolution, lo)
    k = max(1, min(opts.rays_per_return, len(positions)))
    which = nearest_positions(ends, positions, k, opts.max_range, tree)
    ray_origin, ray_end = _rays(ends, np.ascontiguousarray(positions, np.float64), which)
    seen, _ = cast_rays(ray_origin, ray_end, occ, lo, resolution)
    return seen | occ



def envelope_disk(ccell: float) -> np.ndarray:
    """Footprint of the envelope's neighbourhood: the columns whose centres are within ENVELOPE_RADIUS."""
    r = int(np.floor(ENVELOPE_RADIUS / ccell + 1e-9))
    d = np.arange(-r, r + 1) * ccell
    return (d[:, None] ** 2 + d[None, :] ** 2) <= ENVELOPE_RADIUS ** 2 + 1e-9


def observed_from_returns(returns: np.ndarray, size: np.ndarray, resolution: float) -> np.ndarray:
    """(nx,ny,nz) bool observed cells by the no-pose fallback rule (module docstring)."""
    size = np.asarray(size, float)
    shape = grid_shape(size, resolution)
    lo = -shape * resolution / 2.0
    returns = np.asarray(returns, np.float64).reshape(-1, 3)
    obs = np.zeros(tuple(shape), dtype=np.bool_)
    if len(returns) == 0:
        return obs
    ccell = max(COLUMN_CELL, resolution)
    cshape = np.maximum(np.ceil(shape[:2] * resolution / ccell - 1e-9).astype(int), 1)
    cij = np.floor((returns[:, :2] - lo[:2]) / ccell).astype(np.int64)
    ok = np.all((cij >= 0) & (cij < cshape), axis=1)
    cij, z = cij[ok], returns[ok, 2]
    if len(z) == 0:
        return obs
    flat = cij[:, 0] * cshape[1] + cij[:, 1]
    zmin = np.full(cshape[0] * cshape[1], np.inf)
    zmax = np.full(cshape[0] * cshape[1], -np.inf)
    np.minimum.at(zmin, flat, z)
    np.maximum.at(zmax, flat, z)
    zmin, zmax = zmin.reshape(cshape), zmax.reshape(cshape)
    has = np.isfinite(zmin)
    from scipy import ndimage  # here: the no-pose fallback only

    # dilate the footprint by one column; a filled-in column starts at its neighbours' lowest return
    foot = ndimage.binary_dilation(has, structure=np.ones((3, 3), bool))
    zmin_f = np.where(has, zmin, ndimage.minimum_filter(np.where(has, zmin, np.inf), size=3, mode="constant", cval=np.inf))
    top = ndimage.maximum_filter(np.where(has, zmax, -np.inf), footprint=envelope_disk(ccell), mode="constant",
                                 cval=-np.inf)
    # column of each fine cell, and the z of each fine cell centre
    ci = np.minimum((np.arange(shape[0]) + 0.5) * resolution // ccell, cshape[0] - 1).astype(int)
    cj = np.minimum((np.arange(shape[1]) + 0.5) * resolution // ccell, cshape[1] - 1).astype(int)
    zc = lo[2] + (np.arange(shape[2]) + 0.5) * resolution
    f2 = foot[np.ix_(ci, cj)]
    lo2 = zmin_f[np.ix_(ci, cj)] - resolution
    hi2 = top[np.ix_(ci, cj)] + resolution
    obs = f2[:, :, None] & (zc[None, None, :] >= lo2[:, :, None]) & (zc[None, None, :] <= hi2[:, :, None])
    idx, ok = cell_indices(returns, lo, resolution, shape)
    obs[tuple(idx[ok].T)] = True
    return obs


# ---- observed space once per map ------------------------------------------------------------------------------
BLOCK = 16  # cells per block edge of the per-map grid: a block is 16^3 cells, 64 words of 64 bits
_WORDS = BLOCK**3 // 64
MAX_TABLE_BLOCKS = 1 << 28  # blocks of a stored grid's table (1 GiB of int32), a claim beyond this is refused
SLAB_CELLS = 256  # x-width [cells] of the slabs the map's returns are turned into rays in (bounds the temporaries)


@dataclass
class ObservationGrid:
    """Observed cells of a whole map on the lattice of `resolution`-cells anchored at the map frame's 0
    (cell (i,j,k) = [i,i+1) x [j,j+1) x [k,k+1) times `resolution`), stored sparsely: a dense table of
    BLOCK^3-cell blocks over the map's box, each observed block one row of 64 uint64 words (bit
    (li*BLOCK + lj)*BLOCK + lk). Unstored blocks and everything outside the box are unknown."""

    resolution: float
    base: np.ndarray  # (3,) int64: global cell index of the first cell of block (0,0,0)
    table: np.ndarray  # (nbx,nby,nbz) int32: row of each block in `bits`, -1: nothing observed in it
    bits: np.ndarray  # (S, 64) uint64

    def window(self, corner: np.ndarray, shape) -> np.ndarray:
        """(shape) bool observed cells of the box of `shape` cells whose first cell has global index `corner`."""
        out = np.zeros(tuple(int(s) for s in shape), np.bool_)
        _window(self.table, self.bits, np.asarray(corner, np.int64) - self.base, out)
        return out

    @property
    def nbytes(self) -> int:
        return int(self.table.nbytes + self.bits.nbytes)

    ARRAYS = {"resolution": "<f8", "base": "<i8", "dims": "<i8", "blocks": "<i4", "bits": "<u8"}  # stored form

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The stored form (`ARRAYS`): the table as the block coordinates of each row of `bits`."""
        rows = self.table.ravel()
        order = np.nonzero(rows >= 0)[0]
        blocks = np.zeros((len(self.bits), 3), np.int32)
        blocks[rows[order]] = np.stack(np.unravel_index(order, self.table.shape), axis=1)
        return {"resolution": np.array([self.resolution]), "base": self.base.astype(np.int64),
                "dims": np.array(self.table.shape, np.int64), "blocks": blocks, "bits": self.bits}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> ObservationGrid:
        """The grid of `to_arrays`' arrays; ValueError when they do not describe one (sizes are claims)."""
        res, base, dims, blocks, bits = a["resolution"], a["base"], a["dims"], a["blocks"], a["bits"]
        if res.shape != (1,) or not np.isfinite(res[0]) or res[0] <= 0 or base.shape != (3,) or dims.shape != (3,):
            raise ValueError("bad resolution, base or dims")
        if np.any(dims < 1) or float(np.prod(dims.astype(np.float64))) > MAX_TABLE_BLOCKS:
            raise ValueError(f"block table {dims.tolist()} out of bounds")
        if blocks.ndim != 2 or blocks.shape[1] != 3 or bits.shape != (len(blocks), _WORDS):
            raise ValueError("blocks and bits disagree")
        if len(blocks) and (np.any(blocks < 0) or np.any(blocks >= dims)):
            raise ValueError("a block lies outside the table")
        table = np.full(tuple(int(v) for v in dims), -1, np.int32)
        table[tuple(blocks.T)] = np.arange(len(blocks), dtype=np.int32)
        if len(blocks) and not np.array_equal(table[tuple(blocks.T)], np.arange(len(blocks))):
            raise ValueError("a block is stored twice")
        return cls(float(res[0]), base.astype(np.int64), table, np.ascontiguousarray(bits, np.uint64))


@nb.njit(cache=True, nogil=True)
def _window(table, bits, c0, out):  # pragma: no cover - compiled
    nbx, nby, nbz = table.shape
    nx, ny, nz = out.shape
    for i in range(nx):
        gi = c0[0] + i
        if gi < 0 or gi >= nbx * BLOCK:
            continue
        for j in range(ny):
            gj = c0[1] + j
            if gj < 0 or gj >= nby * BLOCK:
                continue
            for k in range(nz):
                gk = c0[2] + k
                if gk < 0 or gk >= nbz * BLOCK:
                    continue
                s = table[gi // BLOCK, gj // BLOCK, gk // BLOCK]
                if s < 0:
                    continue
                b = ((gi % BLOCK) * BLOCK + gj % BLOCK) * BLOCK + gk % BLOCK
                if (bits[s, b >> 6] >> np.uint64(b & 63)) & np.uint64(1):
                    out[i, j, k] = True


@nb.njit(cache=True, nogil=True)
def _mark_points(points, res, base, table, occ, n_slots, p0):  # pragma: no cover - compiled
    """Set the occupied bit of the cell of points[p0:], allocating block rows; returns (next point, rows used):
    next point < len(points) when the rows ran out (the caller grows them and calls again)."""
    cap = occ.shape[0]
    for p in range(p0, points.shape[0]):
        gi = np.int64(np.floor(np.float64(points[p, 0]) / res)) - base[0]
        gj = np.int64(np.floor(np.float64(points[p, 1]) / res)) - base[1]
        gk = np.int64(np.floor(np.float64(points[p, 2]) / res)) - base[2]
        bi, bj, bk = gi // BLOCK, gj // BLOCK, gk // BLOCK
        s = table[bi, bj, bk]
        if s < 0:
            if n_slots >= cap:
                return p, n_slots
            s = n_slots
            table[bi, bj, bk] = s
            n_slots += 1
        b = ((gi % BLOCK) * BLOCK + gj % BLOCK) * BLOCK + gk % BLOCK
        occ[s, b >> 6] |= np.uint64(1) << np.uint64(b & 63)
    return points.shape[0], n_slots


@nb.njit(cache=True, nogil=True)
def _cast_map(origins, ends, res, lo, table, occ, seen, n_slots, end_tol, buf, r0):  # pragma: no cover - compiled
    """`_cast` on the whole map: every ray from t = 0 to its end, blocked by any cell holding a return entered
    before END_TOLERANCE of its end; the cells of unblocked rays are set in `seen` (rows allocated on demand).
    Returns (next ray, rows used, unblocked rays): next ray < len(origins) when the rows ran out."""
    nbx, nby, nbz = table.shape
    nx, ny, nz = nbx * BLOCK, nby * BLOCK, nbz * BLOCK
    cap = occ.shape[0]
    lo0, lo1, lo2 = lo[0], lo[1], lo[2]
    hi0 = lo0 + nx * res
    hi1 = lo1 + ny * res
    hi2 = lo2 + nz * res
    nbuf = buf.shape[0] // 3
    n_valid = 0
    for r in range(r0, origins.shape[0]):
        o0, o1, o2 = origins[r, 0], origins[r, 1], origins[r, 2]
        d0, d1, d2 = ends[r, 0] - o0, ends[r, 1] - o1, ends[r, 2] - o2
        length = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if length <= 0.0:
            continue
        t0, t1 = _clip(o0, d0, lo0, hi0, 0.0, 1.0)
        t0, t1 = _clip(o1, d1, lo1, hi1, t0, t1)
        t0, t1 = _clip(o2, d2, lo2, hi2, t0, t1)
        if t0 > t1:
            continue
        tm = (t0 + t1) * 0.5 if t1 - t0 < 1e-12 else t0
        i, si, tmax0, td0 = _start(o0, d0, tm, lo0, res, nx)
        j, sj, tmax1, td1 = _start(o1, d1, tm, lo1, res, ny)
        k, sk, tmax2, td2 = _start(o2, d2, tm, lo2, res, nz)
        t_ok = 1.0 - end_tol / length
        n = 0
        t_enter = t0
        blocked = False
        while True:
            s = table[i // BLOCK, j // BLOCK, k // BLOCK]
            if s >= 0 and t_enter < t_ok:
                b = ((i % BLOCK) * BLOCK + j % BLOCK) * BLOCK + k % BLOCK
                if (occ[s, b >> 6] >> np.uint64(b & 63)) & np.uint64(1):
                    blocked = True
                    break
            buf[3 * n] = i
            buf[3 * n + 1] = j
            buf[3 * n + 2] = k
            n += 1
            a = (2 if tmax2 < tmax1 else 1) if tmax1 < tmax0 else (2 if tmax2 < tmax0 else 0)
            if a == 0:
                if tmax0 > t1 or n >= nbuf:
                    break
                t_enter = tmax0
                i += si
                if i < 0 or i >= nx:
                    break
                tmax0 += td0
            elif a == 1:
                if tmax1 > t1 or n >= nbuf:
                    break
                t_enter = tmax1
                j += sj
                if j < 0 or j >= ny:
                    break
                tmax1 += td1
            else:
                if tmax2 > t1 or n >= nbuf:
                    break
                t_enter = tmax2
                k += sk
                if k < 0 or k >= nz:
                    break
                tmax2 += td2
        if blocked:
            continue
        for m in range(n):
            ci, cj, ck = buf[3 * m], buf[3 * m + 1], buf[3 * m + 2]
            s = table[ci // BLOCK, cj // BLOCK, ck // BLOCK]
            if s < 0:
                if n_slots >= cap:
                    return r, n_slots, n_valid  # this ray again, with more rows (marking twice changes nothing)
                s = n_slots
                table[ci // BLOCK, cj // BLOCK, ck // BLOCK] = s
                n_slots += 1
            b = ((ci % BLOCK) * BLOCK + cj % BLOCK) * BLOCK + ck % BLOCK
            seen[s, b >> 6] |= np.uint64(1) << np.uint64(b & 63)
        n_valid += 1
    return origins.shape[0], n_slots, n_valid


def _grown(a: np.ndarray) -> np.ndarray:
    out = np.zeros((max(2 * a.shape[0], 64), _WORDS), np.uint64)
    out[: a.shape[0]] = a
    return out


def build_observation_grid(points: np.ndarray, positions: np.ndarray, resolution: float, opts: RayOptions,
                           slabs=None) -> ObservationGrid:
    """The observed cells of a whole map (module docstring, "Once per map"): points (P,3) are the map's
    returns (re-centred map frame), positions (T,3) its thinned sensor positions in the same frame.
    `slabs(i0, i1)`, when given, returns the points whose cell x index is in [i0, i1) in the map's stored order
    (a CropIndex's window), else they are selected from `points`."""
    res = float(resolution)
    pts = np.asarray(points).reshape(-1, 3)
    positions = np.ascontiguousarray(positions, np.float64).reshape(-1, 3)
    both_lo = pts.min(axis=0).astype(np.float64) if len(pts) else np.zeros(3)
    both_hi = pts.max(axis=0).astype(np.float64) if len(pts) else np.zeros(3)
    if len(positions):
        both_lo, both_hi = np.minimum(both_lo, positions.min(axis=0)), np.maximum(both_hi, positions.max(axis=0))
    c_lo = np.floor(both_lo / res).astype(np.int64) - 1
    c_hi = np.floor(both_hi / res).astype(np.int64) + 1
    base = (c_lo // BLOCK) * BLOCK
    nblocks = (c_hi - base) // BLOCK + 1
    table = np.full(tuple(int(v) for v in nblocks), -1, np.int32)
    occ = np.zeros((max(64, len(pts) // 256), _WORDS), np.uint64)
    n_slots, p = 0, 0
    while True:
        p, n_slots = _mark_points(pts, res, base, table, occ, n_slots, p)
        if p >= len(pts):
            break
        occ = _grown(occ)
    seen = np.zeros_like(occ)
    if len(pts) and len(positions):
        lo = base.astype(np.float64) * res
        k = max(1, min(opts.rays_per_return, len(positions)))
        from scipy.spatial import cKDTree

        tree = cKDTree(positions) if len(positions) > MAX_BRUTE_POSITIONS else None
        buf = np.empty(3 * (int(sum(table.shape)) * BLOCK + 8), np.int64)
        i_lo, i_hi = int(np.floor(both_lo[0] / res)), int(np.floor(both_hi[0] / res)) + 1
        for i0 in range(i_lo, i_hi, SLAB_CELLS):
            i1 = i0 + SLAB_CELLS
            slab = slabs(i0, i1) if slabs is not None else pts
            slab = np.asarray(slab, np.float64).reshape(-1, 3)
            ix = np.floor(slab[:, 0] / res)
            slab = slab[(ix >= i0) & (ix < i1)]
            if len(slab) == 0:
                continue
            ends = voxel_downsample(slab, res, np.zeros(3))
            which = nearest_positions(ends, positions, k, opts.max_range, tree)
            ray_origin, ray_end = _rays(ends, positions, which)
            r = 0
            while r < len(ray_origin):
                if seen.shape[0] < occ.shape[0]:
                    seen = _grown_to(seen, occ.shape[0])
                r, n_slots, _ = _cast_map(ray_origin, ray_end, res, lo, table, occ, seen, n_slots, END_TOLERANCE, buf, r)
                if r < len(ray_origin):
                    occ, seen = _grown(occ), _grown(seen)
    if seen.shape[0] < occ.shape[0]:
        seen = _grown_to(seen, occ.shape[0])
    bits = occ[:n_slots] | seen[:n_slots]
    return ObservationGrid(res, base, table, np.ascontiguousarray(bits))


def _grown_to(a: np.ndarray, rows: int) -> np.ndarray:
    out = np.zeros((rows, _WORDS), np.uint64)
    out[: a.shape[0]] = a
    return out


def tile_corner(origin: np.ndarray, size: np.ndarray, resolution: float) -> np.ndarray:
    """(3,) int64 global cell index of the first cell of the tile grid centred at `origin` (map frame), for an
    origin on the lattice (`snap_origin`)."""
    lo = -grid_shape(size, resolution) * resolution / 2.0
    return np.round((np.asarray(origin, np.float64) + lo) / resolution).astype(np.int64)


def snap_origin(origin: np.ndarray, size: np.ndarray, resolution: float) -> np.ndarray:
    """The tile origin nearest to `origin` whose grid's cells are cells of the map's lattice (anchored at 0)."""
    lo = -grid_shape(size, resolution) * resolution / 2.0
    return tile_corner(origin, size, resolution) * resolution - lo

"""The `tiles` stage: cut tile-size boxes out of a map (or generate them, for random sources),
re-centre them, voxel-downsample them and keep only boxes a planner can fly through.

Tile i of a source is a pure function of (tile config, source, map, seed, i):
- Crop centres. Candidate centres for a source are drawn in sequence from
  `stream(seed, source.name, "centres")`: a map cell (xy grid of quarter-tile cells holding
  points) uniformly, then a point uniformly inside it, so centres cover the map's footprint
  rather than the empty corners of its bounding box. Tile i's first attempt uses the i-th first
  centre; its retries (`stream(seed, source.name, i, "tiles")`) stay within `retry_radius` of it.
  Separation `sep` (a quarter tile; half a tile along a trajectory) holds between every two
  ACCEPTED tiles, whichever attempt each was accepted at: a first centre is drawn at least
  sep + retry_radius from every earlier first centre, and a retry at least sep + retry_radius from
  them too, so a tile at p_i and an earlier one at p_j (within retry_radius of c_j) are
  |p_i - p_j| >= |p_i - c_j| - retry_radius >= sep apart. A draw that cannot be separated (up to 64
  draws, then the farthest is taken: a map smaller than n_tiles separated tiles still yields its
  tiles) is the one case where two tiles may be closer. Tile i depends only on the tiles before it,
  never on how many follow.
- Floor. The box's z range starts at the `floor_percentile` of the point heights in its xy
  window minus `floor_margin`, so the tile holds the flyable layer above the local ground.
- Checks (each failed attempt is retried at another position, up to TileConfig.max_attempts):
  at least `min_points` points ("too_few_points"), a free fraction of the inflated occupancy
  grid (`pipeline.collision.CollisionModel`) of at least `min_free_fraction`
  ("too_little_free_space"), and a largest connected free component whose bounding box spans at
  least half the tile diagonal ("fragmented_free_space"). A tile whose attempts all fail is one
  Reject(tile=-1, query=i, "tiles", reason) with the most frequent attempt code (ties: latest):
  the tile never reaches /tiles, so `query` carries its number in the source.
- Reasons are "code: measured value vs threshold", e.g. "too_few_points: 28 points < min_points 500
  (20 of 20 attempts)": the stable snake_case code before the colon is what summaries group by
  (`reason_code`), the rest tells the user which setting to change and by how much.
- A map smaller than the tile in x or y is refused before any attempt ("map_smaller_than_tile",
  with both extents): a crop would be mostly space the map says nothing about.
- Map frame: crops are cut from the re-centred float32 map (`MapCloud.points`); each tile's origin
  is returned in the map frame in float64 (crop origin + `MapCloud.offset`).
- Random sources: every attempt generates a new map at tile size from the tile's rng; origin 0.
- Trajectory centres. A map with sensor positions (M3ED poses, ROS bag poses) draws its candidate
  centres along the flown trajectory instead: a thinned sensor position uniformly, plus a uniform xy
  jitter of +-TRAJECTORY_JITTER, with the separation raised to half a tile, so tiles sit where the map
  is observed and a quadrotor flies, and neighbouring tiles share at most about half their area.
- Observed space (`pipeline.observed`): scanned sources (pcd, rosbag, m3ed) get each attempt's
  observed grid: with sensor positions a slice of the map's observation grid (cast once per map,
  `observation_grid`; the crop origin is snapped to its lattice, by less than half a cell per axis),
  else the returns' fallback rule. An attempt observing less than `tile.min_observed` of its grid is
  "too_little_observed_space: ..." (with both numbers). With `tile.unknown: occupied` (default) the
  unobserved cells are obstacles of the collision model; with `free` they are only measured.
  Every tile records its observed fraction (1 for random and mesh maps).
- An attempt whose free fraction is provably below `tile.min_free_fraction` (an upper bound from
  dilations of the occupied and unknown cells, `pipeline.collision.free_fraction_bound`) is refused
  without building its collision model; the measured fraction in the reason is computed only for the
  attempt the reject reports, so the outcome is the same as measuring every attempt.

Tile-related options read from SourceConfig.options (pcd, rosbag, mesh sources):
- `floor_percentile` (float, default 2.0): percentile of z in the window taken as the ground.
- `floor_margin` (float, default 0.1 m): the box starts this far below that ground height.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from allocgen.pipeline import observed as obs
from allocgen.pipeline.collision import CollisionModel, free_fraction_bound, label_box, voxel_downsample
from allocgen.pipeline.config import SourceConfig, TileConfig
from allocgen.pipeline.records import Reject, Tile
from allocgen.pipeline.rng import stream
from allocgen.pipeline.sources import MapCloud, infer_environment
from allocgen.pipeline.sources.random_maps import generate_random_map

STAGE = "tiles"
CENTRE_DRAWS = 64  # draws per centre before the separation rule gives way
MIN_CELL_POINTS = 10  # a map cell with fewer points does not count as map footprint
TRAJECTORY_JITTER = 1.0  # [m] xy jitter of a trajectory-drawn centre around its sensor position
RETRY_RADIUS = 1.0  # a tile's retries stay within this many separations of its first centre
SCANNED_KINDS = ("pcd", "rosbag", "m3ed")


def tile_id(source_name: str, i: int) -> str:
    """Stable, dataset-unique tile id."""
    return f"{source_name}-{i:05d}"



def tile_collision_model(points: np.ndarray, tile_cfg: TileConfig, observed: np.ndarray | None = None) -> CollisionModel:
    """The inflated collision model of a tile's points, which every later stage queries; with an observed
    grid and `tile.unknown: occupied`, unobserved cells are obstacles."""
    unknown = None
    if observed is not None and tile_cfg.unknown == "occupied":
        unknown = ~observed
    model = CollisionModel.build(points, np.asarray(tile_cfg.size, dtype=float), tile_cfg.grid_resolution,
                                 tile_cfg.safety_radius, unknown=unknown)
    if observed is not None:
        model.observed_fraction = float(observed.mean())
    return model


def cheap_free_space_reason(points: np.ndarray, tile_cfg: TileConfig, observed: np.ndarray | None = None):
    """A `LateReason` when the free fraction is provably below tile.min_free_fraction (an upper bound,
    `pipeline.collision.free_fraction_bound`, decides without building the collision model), else None.
    Its detail, with the exact measured fraction, is computed only if the reason is reported."""
    if len(points) < tile_cfg.min_points:
        return None
    unknown = ~observed if observed is not None and tile_cfg.unknown == "occupied" else None
    bound = free_fraction_bound(points, np.asarray(tile_cfg.size, dtype=float), tile_cfg.grid_resolution,
                                tile_cfg.safety_radius, unknown)
    if bound >= tile_cfg.min_free_fraction:
        return None
    return LateReason("too_little_free_space",
                      lambda: free_space_reason(points, tile_cfg, tile_collision_model(points, tile_cfg, observed)))


@dataclass
class LateReason:
    """An attempt's reject reason whose code is already decided and whose text (with measured values) is
    computed only when `_final_reason` reports it."""

    code: str
    detail: object  # () -> str, the full reason (its code must be `code`)

    def text(self) -> str:
        out = self.detail()
        if out is None or reason_code(out) != self.code:  # the bound was proven; this would be a bug
            raise RuntimeError(f"tile attempt: expected reason {self.code}, measured {out!r}")
        return out


def observed_reason(fraction: float, tile_cfg: TileConfig) -> str | None:
    """The reject reason of a tile observing too little of its grid, with both numbers, or None."""
    if fraction < tile_cfg.min_observed:
        return (f"too_little_observed_space: observed fraction {fraction:.3f} < tile.min_observed "
                f"{tile_cfg.min_observed:g}")
    return None


def tile_observed(index: CropIndex, origin: np.ndarray, tile_cfg: TileConfig, source: SourceConfig) -> np.ndarray:
    """(nx,ny,nz) bool observed grid of the tile box centred at `origin` (map frame)."""
    size = np.asarray(tile_cfg.size, dtype=float)
    if index.positions is None:
        cx, cy, w = float(origin[0]), float(origin[1]), obs.RAY_WINDOW
        near = index.window(cx - size[0] / 2 - w, cx + size[0] / 2 + w, cy - size[1] / 2 - w, cy + size[1] / 2 + w)
        near = near.astype(np.float64) - origin
        inside = near[np.all(np.abs(near) <= size / 2, axis=1)]
        return obs.observed_from_returns(inside, size, tile_cfg.grid_resolution)
    # with poses: a slice of the map's observation grid (the origin is on its lattice, `crop`)
    res = tile_cfg.grid_resolution
    return observation_grid(index, res).window(obs.tile_corner(origin, size, res), obs.grid_shape(size, res))


def observation_grid(index: CropIndex, resolution: float) -> obs.ObservationGrid:
    """The map's observation grid (`pipeline.observed.build_observation_grid`): attached by the worker from its
    cache, else built here once per map and resolution."""
    if index.observation is None or index.observation.resolution != resolution:
        y0, y1 = index.lo[1] - 1.0, index.lo[1] + (index.shape[1] + 1) * index.cell

        def slab(i0: int, i1: int) -> np.ndarray:  # the points of cell x indices [i0, i1), in the index's order
            return index.window((i0 - 1) * resolution, (i1 + 1) * resolution, y0, y1)

        index.observation = obs.build_observation_grid(index.points, index.positions, resolution, index.ray_options, slab)
    return index.observation


def reason_code(reason: str) -> str:
    """The stable snake_case code of a reject reason ("too_few_points: 28 points < ..." -> "too_few_points")."""
    return reason.split(":", 1)[0].strip()


def free_space_reason(points: np.ndarray, tile_cfg: TileConfig, model: CollisionModel | None = None) -> str | None:
    """Why a tile (tile-frame points, with its collision model if already built) is not flyable, or None.
    The reason is "code: measured value vs threshold"."""
    if len(points) < tile_cfg.min_points:
        return f"too_few_points: {len(points)} points < min_points {tile_cfg.min_points}"
    size = np.asarray(tile_cfg.size, dtype=float)
    model = model if model is not None else tile_collision_model(points, tile_cfg)
    free = model.free
    fraction = float(free.mean())
    if fraction < tile_cfg.min_free_fraction:
        return (f"too_little_free_space: free fraction {fraction:.3f} < min_free_fraction {tile_cfg.min_free_fraction:g} "
                f"(after safety_radius {tile_cfg.safety_radius:g} m)")
    labels, n = model.components()
    if n == 0:
        return f"too_little_free_space: no free cell after safety_radius {tile_cfg.safety_radius:g} m"
    largest = int(np.argmax(np.bincount(labels.ravel())[1:])) + 1
    span = label_box(labels, largest).astype(float) * model.resolution
    need = 0.5 * float(np.linalg.norm(size))
    if np.linalg.norm(span) < need:
        return (f"fragmented_free_space: largest free component spans {float(np.linalg.norm(span)):.1f} m "
                f"< {need:.1f} m (half the tile diagonal)")
    return None


def _fmt3(v) -> str:
    return " x ".join(f"{float(x):.3g}" for x in v)


def map_size_reason(cloud: MapCloud, tile_cfg: TileConfig) -> str | None:
    """Refusal of a map smaller than the tile in x or y (a crop would be mostly unmapped space), else None."""
    ext, size = cloud.extent(), np.asarray(tile_cfg.size, dtype=float)
    if np.any(ext[:2] < size[:2]):
        return (f"map_smaller_than_tile: map extent {_fmt3(ext)} m < tile {_fmt3(size)} m in x or y "
                "(set tile.size smaller, or give a larger map)")
    return None


def map_tile_warnings(cloud: MapCloud, tile_cfg: TileConfig) -> list[str]:
    """Warnings about a map against the tile size (both extents): lower than the tile's height."""
    ext, size = cloud.extent(), np.asarray(tile_cfg.size, dtype=float)
    if np.all(ext[:2] >= size[:2]) and ext[2] < size[2]:
        return [f"source {cloud.source!r}: map height {ext[2]:.3g} m < tile height {size[2]:.3g} m "
                f"(map extent {_fmt3(ext)} m, tile {_fmt3(size)} m): tiles reach above everything scanned"]
    return []


@dataclass
class CropIndex:
    """A map's points sorted once by xy cell, so a crop reads a few contiguous slices (no full copy). Only
    cells holding points are indexed (memory grows with the map's footprint, not its bounding box: a
    40 km map in millimetres made a dense 1.7e8-cell grid that took 36 s and GBs to build)."""

    lo: np.ndarray  # (2,) xy corner of cell (0, 0)
    cell: float
    shape: tuple[int, int]
    points: np.ndarray  # (P,3) float32 sorted by cell id ix * ny + iy
    cells: np.ndarray  # (C,) sorted ids of the cells holding points
    offsets: np.ndarray  # (C + 1,) int64: cells[k]'s points are points[offsets[k]:offsets[k + 1]]
    occupied: np.ndarray  # flat ids of cells with >= MIN_CELL_POINTS points
    centres: dict = field(default_factory=dict)  # (seed, n) -> (n,2) accepted centres, memo
    positions: np.ndarray | None = None  # (T,3) thinned sensor positions (map frame), or None
    ray_options: obs.RayOptions = field(default_factory=obs.RayOptions)
    observation: obs.ObservationGrid | None = None  # the map's observed cells (with positions), `observation_grid`

    @property
    def separation(self) -> float:
        """Least distance between two accepted tiles' centres: a quarter tile side, half along a trajectory."""
        return self.cell * (2.0 if self.positions is not None else 1.0)

    @property
    def retry_radius(self) -> float:
        """How far a tile's retries may move from its first centre (the first centres keep this much more apart)."""
        return self.separation * RETRY_RADIUS

    def draw_near(self, rng: np.random.Generator, k: int, centre: np.ndarray, radius: float) -> np.ndarray:
        """Up to k candidate xy centres within `radius` of `centre`, on the map's footprint (a cell holding points)
        or, with sensor positions, at a position within the radius plus jitter; none: `centre` itself."""
        if self.positions is not None:
            near = self.positions[np.sum((self.positions[:, :2] - centre) ** 2, axis=1) <= radius * radius, :2]
            if len(near) == 0:
                return centre[None, :].copy()
            cand = near[rng.integers(0, len(near), k)] + rng.uniform(-TRAJECTORY_JITTER, TRAJECTORY_JITTER, size=(k, 2))
        else:
            r = radius * np.sqrt(rng.uniform(size=k))
            a = rng.uniform(0, 2 * np.pi, k)
            cand = centre + np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
            ij = np.floor((cand - self.lo) / self.cell).astype(np.int64)
            inside = np.all((ij >= 0) & (ij < np.array(self.shape)), axis=1)
            ok = np.zeros(k, bool)
            ok[inside] = np.isin(ij[inside, 0] * self.shape[1] + ij[inside, 1], self.occupied)
            cand = cand[ok]
        cand = cand[np.sum((cand - centre) ** 2, axis=1) <= radius * radius]
        return cand if len(cand) else centre[None, :].copy()

    @classmethod
    def build(cls, points: np.ndarray, cell: float) -> CropIndex:
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        lo = pts[:, :2].min(axis=0).astype(np.float64) if len(pts) else np.zeros(2)
        ij = np.floor((pts[:, :2] - lo) / cell).astype(np.int64) if len(pts) else np.zeros((0, 2), np.int64)
        shape = tuple(int(v) for v in (ij.max(axis=0) + 1)) if len(pts) else (1, 1)
        cid = ij[:, 0] * shape[1] + ij[:, 1]
        order = np.argsort(cid, kind="stable")
        cells, starts, counts = np.unique(cid[order], return_index=True, return_counts=True)
        offsets = np.append(starts, len(pts)).astype(np.int64)
        occupied = cells[counts >= MIN_CELL_POINTS]
        if len(occupied) == 0:  # a near-empty map: any cell with points is footprint
            occupied = cells
        return cls(lo, float(cell), shape, pts[order], cells, offsets, occupied)

    def window(self, x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
        """Points with x0 <= x < x1 and y0 <= y < y1 (all z), float32."""
        nx, ny = self.shape
        i0, i1 = (int(np.floor((v - self.lo[0]) / self.cell)) for v in (x0, x1))
        j0, j1 = (int(np.floor((v - self.lo[1]) / self.cell)) for v in (y0, y1))
        i0, j0, i1, j1 = max(i0, 0), max(j0, 0), min(i1, nx - 1), min(j1, ny - 1)
        if i0 > i1 or j0 > j1:
            return np.zeros((0, 3), np.float32)
        rows = np.arange(i0, i1 + 1, dtype=np.int64) * ny
        a = np.searchsorted(self.cells, rows + j0, side="left")  # the row's cells j0..j1 are contiguous in cells
        b = np.searchsorted(self.cells, rows + j1, side="right")
        parts = [self.points[self.offsets[s] : self.offsets[e]] for s, e in zip(a, b) if e > s]
        if not parts:
            return np.zeros((0, 3), np.float32)
        pts = np.concatenate(parts)
        keep = (pts[:, 0] >= x0) & (pts[:, 0] < x1) & (pts[:, 1] >= y0) & (pts[:, 1] < y1)
        return pts[keep]

    def draw(self, rng: np.random.Generator, k: int) -> np.ndarray:
        """k candidate xy centres: a footprint cell uniformly, then uniformly inside it; with sensor
        positions, a position uniformly plus a uniform jitter."""
        if self.positions is not None:
            at = self.positions[rng.integers(0, len(self.positions), k), :2]
            return at + rng.uniform(-TRAJECTORY_JITTER, TRAJECTORY_JITTER, size=(k, 2))
        cells = self.occupied[rng.integers(0, len(self.occupied), k)]
        ij = np.stack([cells // self.shape[1], cells % self.shape[1]], axis=1)
        return self.lo + (ij + rng.uniform(size=(k, 2))) * self.cell


def crop_index(cloud: MapCloud, tile_cfg: TileConfig, options: dict | None = None) -> CropIndex:
    """The cloud's crop index for this tile size (built once, kept on the cloud); `options` are the
    source's (ray casting settings)."""
    cell = float(min(tile_cfg.size[0], tile_cfg.size[1])) / 4.0
    if cloud._index is None or cloud._index.cell != cell:
        cloud._index = CropIndex.build(cloud.points, cell)
        if cloud.sensor_positions is not None and len(cloud.sensor_positions):
            cloud._index.ray_options = obs.RayOptions.from_options(options or {})
            cloud._index.positions = obs.thin_positions(cloud.sensor_positions, cloud._index.ray_options.pose_spacing)
    return cloud._index


def _farthest_ok(cands: np.ndarray, others: np.ndarray, sep: float) -> np.ndarray:
    """First candidate at least sep from all others, else the one farthest from them."""
    if len(others) == 0:
        return cands[0]
    d = np.sqrt(((cands[:, None, :] - others[None, :, :]) ** 2).sum(-1)).min(axis=1)
    ok = np.nonzero(d >= sep)[0]
    return cands[ok[0]] if len(ok) else cands[int(np.argmax(d))]


def primary_centres(index: CropIndex, source: SourceConfig, tile_cfg: TileConfig, seed: int, n: int) -> np.ndarray:
    """(n,2) first-attempt xy centres of tiles 0..n-1 of a source, drawn in sequence."""
    sep = index.separation + index.retry_radius  # room for the retries of both tiles (module docstring)
    key = (seed, source.name, n, sep)
    if key not in index.centres:
        rng = stream(seed, source.name, "centres")
        out = np.zeros((n, 2))
        for i in range(n):
            out[i] = _farthest_ok(index.draw(rng, CENTRE_DRAWS), out[:i], sep)
        index.centres[key] = out
    return index.centres[key]


def crop(index: CropIndex, centre_xy: np.ndarray, tile_cfg: TileConfig, options: dict) -> tuple[np.ndarray, np.ndarray]:
    """Tile-frame float64 points (before downsampling) and origin of the box at centre_xy, floor on the ground."""
    sx, sy, sz = (float(s) for s in tile_cfg.size)
    cx, cy = float(centre_xy[0]), float(centre_xy[1])
    size, res = np.asarray(tile_cfg.size, dtype=float), tile_cfg.grid_resolution
    lattice = index.positions is not None  # the grid is a slice of the map's observation grid: on its lattice
    if lattice:
        cx, cy = (float(v) for v in obs.snap_origin(np.array([cx, cy, 0.0]), size, res)[:2])
    col = index.window(cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2)
    if len(col) == 0:
        return np.zeros((0, 3)), np.array([cx, cy, 0.0])
    floor = float(np.percentile(col[:, 2], float(options.get("floor_percentile", 2.0))))
    floor -= float(options.get("floor_margin", 0.1))
    origin = np.array([cx, cy, floor + sz / 2])
    if lattice:
        origin[2] = obs.snap_origin(origin, size, res)[2]
        floor = origin[2] - sz / 2
    col = col[(col[:, 2] >= floor) & (col[:, 2] <= floor + sz)]
    return col.astype(np.float64) - origin, origin


def _final_reason(reasons: list) -> str:
    """The most frequent attempt code (ties: latest), with the latest detail of that code and the attempt count
    (reasons are strings or `LateReason`s, resolved only for the one reported)."""
    codes = [r.code if isinstance(r, LateReason) else reason_code(r) for r in reasons]
    counts = Counter(codes)
    top = max(counts.values())
    last = [r for r, c in zip(reversed(reasons), reversed(codes)) if counts[c] == top][0]
    last = last.text() if isinstance(last, LateReason) else last
    return last if len(reasons) == 1 else f"{last} ({top} of {len(reasons)} attempts)"


def make_tiles(
    tile_cfg: TileConfig, source: SourceConfig, cloud: MapCloud | None, seed: int, first_index: int, count: int
) -> tuple[list[Tile], list[Reject]]:
    """Tiles first_index .. first_index+count-1 of a source, and a Reject for each that found no flyable box."""
    size = np.asarray(tile_cfg.size, dtype=float)
    half = size / 2
    lo = -half
    tiles: list[Tile] = []
    rejects: list[Reject] = []
    is_random = source.kind == "random"
    if is_random:
        environment, source_name = infer_environment(source), source.name
    else:
        if cloud is None:
            raise ValueError(f"source {source.name!r} ({source.kind}) needs a loaded MapCloud")
        environment, source_name = cloud.environment, source.name
        too_small = map_size_reason(cloud, tile_cfg)
        if too_small is not None:
            return [], [Reject(tile=-1, query=i, stage=STAGE, reason=too_small) for i in range(first_index, first_index + count)]
        index = crop_index(cloud, tile_cfg, source.options)
        n_primary = max(source.n_tiles, first_index + count)
        centres = primary_centres(index, source, tile_cfg, seed, n_primary) if len(index.occupied) else None
        sep = index.separation + index.retry_radius
        scanned = cloud.scanned and source.kind in SCANNED_KINDS
    offset = np.zeros(3) if is_random else np.asarray(cloud.offset, dtype=np.float64)
    for i in range(first_index, first_index + count):
        rng = stream(seed, source.name, i, STAGE)
        reasons: list[str] = []
        accepted = None
        for attempt in range(max(tile_cfg.max_attempts, 1)):
            if is_random:
                pts, origin = generate_random_map(size, rng, source.options), np.zeros(3)
            elif centres is None:
                reasons.append("empty_map: no map cell holds points")
                break
            else:
                if attempt == 0:
                    centre = centres[i]
                else:
                    near = index.draw_near(rng, CENTRE_DRAWS, centres[i], index.retry_radius)
                    centre = _farthest_ok(near, centres[:i], sep)
                pts, origin = crop(index, centre, tile_cfg, source.options)
            pts = pts[np.all(np.abs(pts) <= half, axis=1)]
            pts = np.clip(voxel_downsample(pts, tile_cfg.voxel, lo), -half, half).astype(np.float32)  # as stored
            model, reason = None, None
            if len(pts) >= tile_cfg.min_points:
                seen = tile_observed(index, origin, tile_cfg, source) if not is_random and scanned else None
                if seen is not None:
                    reason = observed_reason(float(seen.mean()), tile_cfg)
                if reason is None:
                    reason = cheap_free_space_reason(pts, tile_cfg, seen)  # most rejected attempts end here
                if reason is None:
                    model = tile_collision_model(pts, tile_cfg, seen)
            reason = reason or free_space_reason(pts, tile_cfg, model)
            if reason is None:
                accepted = (pts, origin, model)
                break
            reasons.append(reason)
        if accepted is None:
            rejects.append(Reject(tile=-1, query=i, stage=STAGE, reason=_final_reason(reasons)))
            continue
        pts, origin, model = accepted
        tiles.append(
            Tile(
                tile_id=tile_id(source.name, i),
                environment=environment,
                source=source_name,
                origin=np.asarray(origin, dtype=np.float64) + offset,  # map frame
                points=pts,
                model=model,
                observed_fraction=float(model.observed_fraction),
            )
        )
    return tiles, rejects

"""Map sources: load a point-cloud map (M3ED sequence, PCD/PLY/XYZ, ROS bag, mesh) into one `MapCloud`.

`random` sources have no map: `pipeline.tiles` generates each tile directly
(`pipeline.sources.random_maps`). Every other kind is loaded once per source with
`load_source` and then cropped into tiles.

Options read for every loaded kind (SourceConfig.options):
- `voxel` (float, default 0.05 m): the whole map is voxel-downsampled (Open3D, voxel means) to
  this resolution right after loading, so 20M+ point maps fit in memory; tiles are downsampled
  again to TileConfig.voxel. 0 or null keeps every point.

- `scale` (float, default 1.0) and `up_axis` ("z" | "y", default "z"), for pcd and rosbag sources (the
  mesh source reads the same keys): coordinates are multiplied by `scale` (0.001 for a map in
  millimetres) and a y-up map is rotated to z-up, (x, y, z) -> (x, -z, y), in float64.

Non-finite points (NaN/inf coordinates) are dropped with a logged warning and counted in
`MapCloud.dropped_points`; a file with no finite point at all is a `SourceError`.

Precision: readers return float64 and the map is re-centred in float64 before anything becomes
float32: `MapCloud.points` are float32 coordinates relative to `MapCloud.offset` (float64, the
bounding-box centre rounded to whole metres), so a georeferenced map (UTM northings of 4.4e6 m,
where float32 steps are 0.5 m) keeps millimetres. Map-frame coordinates are points + offset.

Plausibility (`MapCloud.warnings`, printed once per source by the build): a map whose extent or
median point spacing does not look like metres, or that looks y-up (`y_up_evidence`: a floor under the
lowest returns along y, y the flatter axis, and never when the turned map would be smaller than a tile), is
loaded with a warning that gives the numbers and the option that fixes it.

Environment: SourceConfig.environment when set, else inferred from the file name
(M3ED sequence names: *forest* -> forest, *urban* -> urban, *indoor* -> indoor,
*outdoor* -> other), else "other". Random sources are "sim".
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import logging
import os
import re
import stat
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from allocgen.pipeline.config import SourceConfig, TileConfig
from allocgen.storage.cache import objects_key, source_objects
from allocgen.storage.files import FileRefused, kind_of, open_regular, size_text
from allocgen.storage.objectstore import ObjectStoreError, is_url

log = logging.getLogger("allocgen.sources")

ENVIRONMENTS: tuple[str, ...] = ("sim", "forest", "urban", "indoor", "other")
KINDS: tuple[str, ...] = ("random", "pcd", "m3ed", "rosbag", "mesh")
DEFAULT_MAP_VOXEL = 0.05
# Largest source file read or hashed (options.max_bytes overrides it): M3ED's global maps are a few hundred MB; a
# file past this is more likely a sparse or wrong file, and would be hashed whole (a 40 GB one took 358 s).
MAX_SOURCE_BYTES = 8 << 30


class SourceError(Exception):
    """A source cannot be read: the message is one line naming the file and the problem."""


@dataclass
class MapCloud:
    """A loaded map: (P,3) float32 points relative to `offset` (map frame = points + offset), and where they came from."""

    points: np.ndarray
    environment: str
    source: str
    content_hash: str
    dropped_points: int = 0  # non-finite points removed at load
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) float64 map-frame position of points' 0
    warnings: list[str] = field(default_factory=list)  # plausibility warnings (units, orientation), one line each
    # (T,3) float64 sensor positions in the map frame, in trajectory order (M3ED poses, ROS bag poses);
    # None for maps without poses. The tiles stage casts rays from them (pipeline.observed).
    sensor_positions: np.ndarray | None = None
    scanned: bool = True  # False for meshes: every cell of the map is known
    observed_model: str = "footprint rule (no sensor poses)"  # how observed space is decided, for info and the report
    _index: Any = field(default=None, repr=False, compare=False)  # tiles' crop index, built lazily
    # (points, their extent), `extent`; not an init field, so dataclasses.replace(points=...) keeps no old array
    _extent: Any = field(default=None, init=False, repr=False, compare=False)

    def extent(self) -> np.ndarray:
        """(3,) extent of the points [m], computed once per points array (every tile of a shard asks for it:
        ~11 ms for a 1 M-point map)."""
        if self._extent is None or self._extent[0] is not self.points:
            pts = self.points
            self._extent = (pts, np.ptp(pts, axis=0).astype(np.float64) if len(pts) else np.zeros(3))
        return self._extent[1].copy()


def display_path(path: str) -> str:
    """The path as the user wrote it, shortened to be relative to the cwd when that is shorter."""
    try:
        rel = os.path.relpath(path)
    except ValueError:
        return path
    return rel if len(rel) < len(path) else path


def is_multi_file(cfg: SourceConfig) -> bool:
    """A pcd source whose `path` is a list of files or a glob: several files read as one map."""
    return cfg.kind == "pcd" and (isinstance(cfg.path, (list, tuple)) or
                                  (isinstance(cfg.path, str) and glob.has_magic(cfg.path)
                                   and not os.path.exists(cfg.path)))


def resolve_paths(cfg: SourceConfig, base_dir: str) -> list[str]:
    """The files of a source, absolute and in sorted order (a list and each glob in it expanded); SourceError
    when an entry matches nothing or a file does not exist."""
    if not is_multi_file(cfg):
        return [resolve_path(cfg, base_dir)]
    entries = [cfg.path] if isinstance(cfg.path, str) else list(cfg.path or ())
    found: set[str] = set()
    for entry in entries:
        full = os.path.normpath(entry if os.path.isabs(entry) else os.path.join(base_dir, entry))
        if glob.has_magic(full) and not os.path.exists(full):
            matches = [m for m in glob.glob(full) if not os.path.isdir(m)]
            if not matches:
                raise SourceError(f"{display_path(full)}: no file matches this pattern (source {cfg.name!r})")
            found.update(os.path.normpath(m) for m in matches)
        else:
            found.add(resolve_path(dataclasses.replace(cfg, path=full), base_dir))
    files = sorted(found)
    if len(files) > MAX_SOURCE_FILES:
        raise SourceError(f"source {cfg.name!r}: {len(files)} files, more than {MAX_SOURCE_FILES} in one source")
    for f in files:
        if os.path.isdir(f):
            raise SourceError(f"{display_path(f)}: is a folder, not a pcd file (source {cfg.name!r})")
        check_regular_file(f)
    return files


MAX_SOURCE_FILES = 10_000


def resolve_path(cfg: SourceConfig, base_dir: str) -> str:
    """Absolute path of a file source; SourceError when the config has none or it does not exist."""
    if not cfg.path:
        raise SourceError(f"source {cfg.name!r}: kind {cfg.kind!r} needs a 'path'")
    if not isinstance(cfg.path, str):
        raise SourceError(f"source {cfg.name!r}: a list of files is for kind pcd, not {cfg.kind!r}")
    path = cfg.path if os.path.isabs(cfg.path) else os.path.join(base_dir, cfg.path)
    path = os.path.normpath(path)
    if not os.path.exists(path):
        if cfg.kind == "m3ed":
            raise SourceError(f"{display_path(path)}: M3ED sequence folder not found (source {cfg.name!r}; it holds the "
                              "processed <seq>.pcd and <seq>_pose_gt.h5, README: Paper-scale build)")
        raise SourceError(f"{display_path(path)}: file not found (source {cfg.name!r})")
    if os.path.isdir(path) and cfg.kind not in ("rosbag", "m3ed"):  # ROS2 bags, M3ED sequences are folders
        raise SourceError(f"{display_path(path)}: is a folder, not a {cfg.kind} file (source {cfg.name!r})")
    if not os.path.isdir(path):
        check_regular_file(path, max_source_bytes(cfg))
    return path


def max_source_bytes(cfg: SourceConfig) -> int:
    """The largest file this source may read (options.max_bytes, default MAX_SOURCE_BYTES)."""
    value = cfg.options.get("max_bytes", MAX_SOURCE_BYTES)
    return int(value) if isinstance(value, int) and value > 0 else MAX_SOURCE_BYTES


def check_regular_file(path: str, max_bytes: int | None = None) -> None:
    """SourceError unless path is a regular file (a FIFO or device would block a reader or never end) of at most
    `max_bytes` (a 40 GB sparse file would be hashed and read whole)."""
    st = os.stat(path)  # follows symlinks: a link to /dev/zero is a device
    if not stat.S_ISREG(st.st_mode):
        raise SourceError(f"{display_path(path)}: not a regular file ({kind_of(st.st_mode)})")
    if max_bytes is not None and st.st_size > max_bytes:
        raise SourceError(f"{display_path(path)}: {size_text(st.st_size)} ({st.st_size} bytes), more than the "
                          f"{size_text(max_bytes)} a source may read; set the source's options.max_bytes to read it")


def infer_environment(cfg: SourceConfig, path: str | None = None) -> str:
    """Configured environment, else one inferred from the file name (M3ED sequence names), else other."""
    if cfg.environment:
        if cfg.environment not in ENVIRONMENTS:
            raise SourceError(f"source {cfg.name!r}: environment {cfg.environment!r} not one of {ENVIRONMENTS}")
        return cfg.environment
    if cfg.kind == "random":
        return "sim"
    first = cfg.path if isinstance(cfg.path, str) or not cfg.path else cfg.path[0]
    name = os.path.basename(os.path.normpath(path or first or "")).lower()
    for word, env in (("forest", "forest"), ("urban", "urban"), ("indoor", "indoor"), ("outdoor", "other")):
        if re.search(rf"(^|[^a-z]){word}([^a-z]|$)", name):
            return env
    return "other"


_HASH_CACHE: dict[tuple[str, int, int], str] = {}


def _file_sha256(path: str, max_bytes: int = MAX_SOURCE_BYTES) -> str:
    """sha256 of a regular file of at most `max_bytes` (SourceError otherwise, before reading: never blocks)."""
    check_regular_file(path, max_bytes)
    st = os.stat(path)
    key = (path, st.st_size, st.st_mtime_ns)
    if key not in _HASH_CACHE:  # pure memo keyed on (path, size, mtime): hashing a 600 MB map takes seconds
        h = hashlib.sha256()
        try:
            fd = open_regular(path, max_bytes)  # O_NONBLOCK: a file swapped for a FIFO since is refused, not waited on
        except FileRefused as exc:
            raise SourceError(f"{display_path(path)}: {exc.why}") from None
        with os.fdopen(fd, "rb") as f:
            for block in iter(lambda: f.read(1 << 22), b""):
                h.update(block)
        _HASH_CACHE[key] = h.hexdigest()
    return _HASH_CACHE[key]


def path_sha256(path: str, max_bytes: int = MAX_SOURCE_BYTES) -> str:
    """sha256 of a file, or of a folder (a ROS2 bag): names and contents of its files in sorted order."""
    if os.path.isfile(path):
        return _file_sha256(path, max_bytes)
    h = hashlib.sha256()
    for root, dirs, files in os.walk(path):
        dirs.sort()
        for name in sorted(files):
            full = os.path.join(root, name)
            check_regular_file(full, max_bytes)  # a FIFO inside a bag folder would block the hash
            h.update(os.path.relpath(full, path).encode() + b"\0" + _file_sha256(full, max_bytes).encode())
    return h.hexdigest()


def source_content_hash(cfg: SourceConfig, base_dir: str, storage_options: dict[str, Any] | None = None) -> str:
    """Key of a source's content for stage keys: sha256 of its file(s), "random:<options>" for random; of a map in
    a bucket (reached with `storage_options`), its objects' names, ETags and sizes."""
    if cfg.kind == "random":
        return "random:" + json.dumps(cfg.options, sort_keys=True, separators=(",", ":"), default=str)
    if cfg.kind not in KINDS:
        raise SourceError(f"source {cfg.name!r}: unknown kind {cfg.kind!r} (expected one of {KINDS})")
    if isinstance(cfg.path, str) and is_url(cfg.path):  # a map in a bucket: its objects' names, ETags and sizes (the driver reads no map)
        try:
            return objects_key(source_objects(cfg.path, cfg.kind, storage_options)[1])
        except (ObjectStoreError, FileNotFoundError) as exc:
            raise SourceError(f"{cfg.path}: cannot read source {cfg.name!r}: {exc}") from None
    if cfg.kind == "pcd" and (is_multi_file(cfg) or cfg.options.get("poses")):
        # every file, by its name relative to the files' common folder (sorted), and the pose file
        files = resolve_paths(cfg, base_dir)
        common = os.path.commonpath(files) if len(files) > 1 else os.path.dirname(files[0])
        h = hashlib.sha256()
        for f in files:
            h.update(os.path.relpath(f, common).encode() + b"\0" + _file_sha256(f, max_source_bytes(cfg)).encode() + b"\n")
        if cfg.options.get("poses"):
            pose = poses_file(cfg, base_dir)
            if not os.path.exists(pose):
                raise SourceError(f"{display_path(pose)}: pose file not found (source {cfg.name!r}, options.poses)")
            h.update(b"poses\0" + _file_sha256(pose, max_source_bytes(cfg)).encode())
        return h.hexdigest()
    path = resolve_path(cfg, base_dir)
    if cfg.kind == "m3ed":  # only the files read: a sequence folder also holds tens of GB of raw data
        from allocgen.pipeline.sources.m3ed import sequence_files

        _, map_path, pose_path = sequence_files(path, bool(cfg.options.get("poses", True)))
        files = [map_path] + ([pose_path] if pose_path and cfg.options.get("poses", True) else [])
        h = hashlib.sha256()
        for f in files:
            h.update(os.path.basename(f).encode() + b"\0" + _file_sha256(f, max_source_bytes(cfg)).encode())
        return h.hexdigest()
    return path_sha256(path, max_source_bytes(cfg))


def precheck_source(cfg: SourceConfig, base_dir: str, tile_xy: tuple[float, float]) -> str | None:
    """A refusal the planner can give before any cluster starts, or None: a pcd/m3ed map whose files' bounds
    (read cheaply, `pointcloud.bounds_claim`) are smaller than the tile in x or y (after options.scale and
    up_axis). Voxel means stay inside the raw bounds, so the loaded map would be refused the same way.
    Unreadable files raise SourceError (their one line)."""
    if cfg.kind not in ("pcd", "m3ed") or (isinstance(cfg.path, str) and is_url(cfg.path)):
        return None  # a map in a bucket is read by the workers only
    from allocgen.pipeline.sources.pointcloud import bounds_claim

    if cfg.kind == "m3ed":
        from allocgen.pipeline.sources.m3ed import sequence_files

        files = [sequence_files(resolve_path(cfg, base_dir), bool(cfg.options.get("poses", True)))[1]]
    else:
        files = resolve_paths(cfg, base_dir)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for f in files:
        try:
            b = bounds_claim(f)
        except SourceError:
            raise
        except Exception:  # noqa: BLE001 - anything else is for the reader to name, on the worker
            return None
        if b is None:
            return None
        lo, hi = np.minimum(lo, b[0]), np.maximum(hi, b[1])
    ext = (hi - lo) * float(cfg.options.get("scale", 1.0))
    if str(cfg.options.get("up_axis", "z")).lower() == "y":
        ext = ext[[0, 2, 1]]
    if ext[0] < tile_xy[0] or ext[1] < tile_xy[1]:
        dims = " x ".join(f"{float(e):.3g}" for e in ext)
        return (f"map_smaller_than_tile: map extent {dims} m < tile {tile_xy[0]:.3g} x {tile_xy[1]:.3g} m in x or y "
                "(set tile.size smaller, or give a larger map)")
    return None


def poses_file(cfg: SourceConfig, base_dir: str) -> str:
    """Absolute path of a pcd source's `options.poses` file (relative to the workflow file)."""
    p = str(cfg.options["poses"])
    return os.path.normpath(p if os.path.isabs(p) else os.path.join(base_dir, p))


def finite_points(points: np.ndarray, path: str) -> tuple[np.ndarray, int]:
    """Drop non-finite rows (warning with the count); SourceError when nothing finite remains."""
    points = np.asarray(points).reshape(-1, 3)
    if len(points) == 0:
        raise SourceError(f"{display_path(path)}: no points")
    ok = np.isfinite(points).all(axis=1)
    dropped = int(len(ok) - np.count_nonzero(ok))
    if dropped == len(ok):
        raise SourceError(f"{display_path(path)}: all {dropped} points have NaN/inf coordinates")
    if dropped:
        log.warning("%s: dropped %d of %d points with NaN/inf coordinates", display_path(path), dropped, len(ok))
        points = points[ok]
    return points, dropped


MAX_MAP_EXTENT = 100_000.0  # [m]: larger maps are a units error, and overflow voxel indices


def voxel_downsample_map(points: np.ndarray, voxel: float | None) -> np.ndarray:
    """Voxel-mean downsampling of a whole map (float64 in, float32 out, ordered by voxel); voxel <= 0 keeps all.

    The grid is Open3D's (`voxel_down_sample`: anchored half a voxel below the points' minimum), computed
    with one int64 key per point and a sort, which peaks at about 3x the input instead of Open3D's ~8x
    (a 20M-point map: ~1.5 GB instead of 4 GB, tests/bench/bench_observed.py)."""
    if not voxel or voxel <= 0 or len(points) == 0:
        return np.ascontiguousarray(points, dtype=np.float32)
    points = np.asarray(points, dtype=np.float64)
    lo = points.min(axis=0) - 0.5 * voxel
    dims = np.floor((points.max(axis=0) - lo) / voxel).astype(np.int64) + 1
    if float(np.prod(dims.astype(np.float64))) < 2.0**62:
        key = np.zeros(len(points), dtype=np.int64)
        for a in range(3):  # one axis at a time: no (N,3) index array
            key *= dims[a]
            key += np.floor((points[:, a] - lo[a]) / voxel).astype(np.int64)
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    else:  # a grid too large for one int64 key: unique rows (slower, same voxels)
        key = np.floor((points - lo) / voxel).astype(np.int64)
        _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    del key
    out = np.empty((len(counts), 3), dtype=np.float32)
    for a in range(3):
        out[:, a] = np.bincount(inverse, weights=points[:, a], minlength=len(counts)) / counts
    return out


def map_voxel(cfg: SourceConfig) -> float | None:
    v = cfg.options.get("voxel", DEFAULT_MAP_VOXEL)
    return None if v is None else float(v)


def orient(points: np.ndarray, options: dict[str, Any], where: str) -> np.ndarray:
    """Apply options.scale and options.up_axis to (P,3) float64 points (in place when possible)."""
    scale = float(options.get("scale", 1.0))
    if not np.isfinite(scale) or scale <= 0:
        raise SourceError(f"{where}: options.scale must be a positive number, not {scale!r}")
    if scale != 1.0:
        points *= scale
    up = str(options.get("up_axis", "z")).lower()
    if up == "y":
        points = points[:, [0, 2, 1]]
        points[:, 1] *= -1.0  # (x, y, z)_yup -> (x, -z, y): right-handed, z up
    elif up != "z":
        raise SourceError(f"{where}: options.up_axis must be 'z' or 'y', not {up!r}")
    return points


def map_offset(points: np.ndarray) -> np.ndarray:
    """Re-centring offset of a float64 map: its bounding-box centre rounded to whole metres."""
    return np.round((points.min(axis=0) + points.max(axis=0)) / 2.0)


# plausibility of a map in metres (warnings, not errors: the numbers let the user decide)
MAX_PLAUSIBLE_EXTENT = 10_000.0  # [m] a flight map larger than 10 km is more likely in mm or cm
MIN_PLAUSIBLE_EXTENT = 1.0  # [m]
MAX_PLAUSIBLE_SPACING = 2.0  # [m] median distance between neighbouring points
MAX_GROUND_TILT = 30.0  # [deg] a floor plane's tilt from horizontal
SPACING_SAMPLE = 100_000
PLANE_SAMPLE = 20_000


def median_spacing(points: np.ndarray, rng: np.random.Generator) -> float:
    """Median nearest-neighbour distance, estimated on a sample and rescaled as for a surface (d ~ density^-1/2)."""
    from scipy.spatial import cKDTree

    n = len(points)
    if n < 2:
        return float("nan")
    sample = points if n <= SPACING_SAMPLE else points[np.unique(rng.integers(0, n, SPACING_SAMPLE))]
    d, _ = cKDTree(np.asarray(sample, dtype=np.float64)).query(sample, k=2)
    d = d[:, 1][d[:, 1] > 0]  # duplicates say nothing about spacing
    if len(d) == 0:
        return 0.0
    return float(np.median(d) * np.sqrt(len(sample) / n))


def largest_plane(points: np.ndarray, rng: np.random.Generator, iterations: int = 200) -> tuple[np.ndarray, float]:
    """RANSAC plane of a point sample (seeded, deterministic): (unit normal with nz >= 0, inlier fraction)."""
    pts = np.asarray(points if len(points) <= PLANE_SAMPLE else points[rng.integers(0, len(points), PLANE_SAMPLE)],
                     dtype=np.float64)
    if len(pts) < 3:
        return np.array([0.0, 0.0, 1.0]), 0.0
    thr = float(np.clip(0.01 * np.ptp(pts, axis=0).max(), 0.05, 1.0))
    best, best_n = np.array([0.0, 0.0, 1.0]), -1
    tri = rng.integers(0, len(pts), (iterations, 3))
    for a, b, c in tri:
        n = np.cross(pts[b] - pts[a], pts[c] - pts[a])
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        count = int(np.count_nonzero(np.abs((pts - pts[a]) @ n) < thr))
        if count > best_n:
            best, best_n = n, count
    return (best if best[2] >= 0 else -best), max(best_n, 0) / len(pts)


GROUND_SLAB = 0.1  # the lowest tenth of the points along an axis: where a floor or the ground is
GROUND_SHARE = 0.3  # a ground plane holds at least this share of that slab


def ground_plane(points: np.ndarray, axis: int, rng: np.random.Generator) -> float:
    """Share of the lowest GROUND_SLAB of the points along `axis` that lie on one plane perpendicular to it
    (within MAX_GROUND_TILT), 0 when their dominant plane is tilted: what a floor or the ground looks like from
    the axis it stands on."""
    cut = np.quantile(points[:, axis], GROUND_SLAB)
    slab = points[points[:, axis] <= cut]
    if len(slab) < 30:
        return 0.0
    order = [a for a in range(3) if a != axis] + [axis]  # largest_plane measures tilt against its last axis
    normal, share = largest_plane(slab[:, order], rng)
    return share if np.degrees(np.arccos(np.clip(abs(normal[2]), 0.0, 1.0))) <= MAX_GROUND_TILT else 0.0


def y_up_evidence(points: np.ndarray, ext: np.ndarray, tile_xy: tuple[float, float] | None,
                  rng: np.random.Generator) -> str | None:
    """Why the map looks y-up, from evidence a wall cannot fake, or None: the lowest returns along y lie on one
    plane perpendicular to y (a floor), and y is the flatter axis (y extent below z's) or z has no such floor;
    never when, turned y-up, the map would be smaller than the tile (`map_smaller_than_tile`)."""
    if tile_xy is not None and (ext[0] < tile_xy[0] or ext[2] < tile_xy[1]):
        return None
    floor_y, floor_z = ground_plane(points, 1, rng), ground_plane(points, 2, rng)
    if floor_y < GROUND_SHARE or not (ext[1] < ext[2] or floor_z < GROUND_SHARE):
        return None
    return (f"the lowest returns along y lie on a plane perpendicular to y ({floor_y:.0%} of the lowest tenth; "
            f"along z {floor_z:.0%}) and the extent along y is {ext[1]:.3g} m, along z {ext[2]:.3g} m")


def plausibility_warnings(points: np.ndarray, where: str, tile_xy: tuple[float, float] | None = (12.5, 12.5)) -> list[str]:
    """One-line warnings about a loaded map (float coordinates in metres, z up) whose numbers look wrong;
    `tile_xy` is the tile's footprint, so no advice turns the map into one smaller than a tile."""
    out: list[str] = []
    if len(points) == 0:
        return out
    rng = np.random.default_rng(0)
    ext = np.ptp(points, axis=0).astype(np.float64)
    dims = " x ".join(f"{e:.4g}" for e in ext)
    spacing = median_spacing(points, rng)
    if ext.max() > MAX_PLAUSIBLE_EXTENT:
        out.append(f"{where}: map extent {dims} m is implausible for a flight map in metres "
                   f"(> {MAX_PLAUSIBLE_EXTENT:.0f} m; median point spacing {spacing:.3g} m): millimetres or "
                   "centimetres? set options.scale (0.001 or 0.01)")
    elif ext.max() < MIN_PLAUSIBLE_EXTENT:
        out.append(f"{where}: map extent {dims} m is implausible for a flight map in metres "
                   f"(< {MIN_PLAUSIBLE_EXTENT:.0f} m; median point spacing {spacing:.3g} m): kilometres? set options.scale")
    elif spacing > MAX_PLAUSIBLE_SPACING:
        out.append(f"{where}: median point spacing {spacing:.3g} m (> {MAX_PLAUSIBLE_SPACING:g} m; extent {dims} m): "
                   "too sparse to show obstacles, or not in metres? (options.scale)")
    # not the largest plane alone: in a room frame it is often a wall (walls outnumber the floor)
    yup = y_up_evidence(points, ext, tile_xy, rng)
    if yup is not None:
        out.append(f"{where}: {yup}: is the map y-up? set options.up_axis: y")
    for w in out:
        log.warning("%s", w)
    return out


def load_source(cfg: SourceConfig, base_dir: str, tile_xy: tuple[float, float] | None = None,
                plausibility: Callable[[np.ndarray, str, tuple[float, float]], list[str]] | None = None) -> MapCloud:
    """Load a pcd / rosbag / mesh source into a MapCloud (re-centred in float64, float32 points); raises SourceError.
    `tile_xy` (default: the default tile's) keeps the plausibility advice from making the map smaller than a tile;
    `plausibility` computes that advice (default `plausibility_warnings`; a worker's reads its cache)."""
    if cfg.kind == "random":
        raise SourceError(f"source {cfg.name!r}: random sources have no map to load (tiles generate them)")
    path = resolve_paths(cfg, base_dir)[0] if cfg.kind in KINDS else None
    # first: every file the source reads is checked (regular, within options.max_bytes) before a reader opens it
    content_hash = source_content_hash(cfg, base_dir)
    positions = None
    notes: list[str] = []
    dropped = 0
    model = "footprint rule (no sensor poses)" if cfg.kind != "mesh" else "fully known (mesh)"
    if cfg.kind == "pcd":
        raw, positions, notes, dropped, model = read_pcd_source(cfg, base_dir)
    elif cfg.kind == "m3ed":
        from allocgen.pipeline.sources.m3ed import read_m3ed

        raw, positions, _ = read_m3ed(path, cfg.options)
        if positions is not None:
            model = f"ray-cast from {len(positions)} sensor poses (M3ED pose_gt.h5)"
    elif cfg.kind == "rosbag":
        from allocgen.pipeline.sources.rosbag import read_bag_with_poses

        raw, positions = read_bag_with_poses(path, cfg.options)
        if positions is not None:
            model = f"ray-cast from {len(positions)} sensor poses (bag pose topic)"
    elif cfg.kind == "mesh":
        from allocgen.pipeline.sources.mesh import read_mesh

        raw = read_mesh(path, cfg.options)
    else:
        raise SourceError(f"source {cfg.name!r}: unknown kind {cfg.kind!r} (expected one of {KINDS})")
    where = display_path(path)
    if cfg.kind == "pcd":
        pts = raw
        where = where if len(resolve_paths(cfg, base_dir)) == 1 else f"source {cfg.name!r}"
    else:
        pts, dropped = finite_points(raw, path)
        if dropped:
            notes.append(f"{where}: dropped {dropped} of {len(raw)} points with NaN/inf coordinates")
    del raw
    pts = np.asarray(pts, dtype=np.float64)
    if cfg.kind != "mesh":  # the mesh reader scales and orients its vertices itself
        pts = orient(pts, cfg.options, where)
    voxel = map_voxel(cfg)
    extent = float(np.ptp(pts, axis=0).max())
    if extent > MAX_MAP_EXTENT:  # also what Open3D's voxel grid index cannot hold
        raise SourceError(f"{where}: map extent {extent:.3g} m is larger than {MAX_MAP_EXTENT:.0f} m "
                          "(wrong units or stray points? options.scale)")
    offset = map_offset(pts)
    pts -= offset  # in float64: only coordinates relative to the map centre become float32
    if positions is not None:  # the sensor positions live in the points' frame: same scale, axes, offset
        positions = orient(np.array(positions, dtype=np.float64), cfg.options, where) - offset
    pts = voxel_downsample_map(pts, voxel)
    return MapCloud(
        points=pts,
        environment=infer_environment(cfg, path),
        source=cfg.name,
        content_hash=content_hash,
        dropped_points=dropped,
        offset=offset,
        warnings=notes + (plausibility or plausibility_warnings)(pts, where, tile_xy or (TileConfig().size[0],
                                                                                           TileConfig().size[1])),
        sensor_positions=positions,
        scanned=cfg.kind != "mesh",
        observed_model=model,
    )


def read_pcd_source(cfg: SourceConfig, base_dir: str) -> tuple[np.ndarray, np.ndarray | None, list[str], int, str]:
    """The files of a pcd source as one float64 map (each file's own offset and scale applied by its reader),
    its sensor positions (options.poses, or options.viewpoint: header), warnings, dropped points and the
    observed-space model used."""
    from allocgen.pipeline.sources.pointcloud import read_pcd_header, read_point_file, stored_quantum
    from allocgen.pipeline.sources.trajectory import IDENTITY_VIEWPOINT, read_trajectory, viewpoint_position

    files = resolve_paths(cfg, base_dir)
    use_view = cfg.options.get("viewpoint") == "header"
    parts, views, notes, dropped = [], [], [], 0
    for f in files:
        where = display_path(f)
        raw = read_point_file(f)
        pts, n_bad = finite_points(raw, f)
        if n_bad:
            notes.append(f"{where}: dropped {n_bad} of {len(raw)} points with NaN/inf coordinates")
        dropped += n_bad
        del raw
        quantum = stored_quantum(f, pts)
        if quantum is not None:
            notes.append(quantum)
        if f.lower().endswith(".pcd"):
            vp = read_pcd_header(f).viewpoint
            if use_view:
                views.append(viewpoint_position(vp, where))
            elif vp is not None and cfg.options.get("viewpoint") != "ignore" and (
                    max(abs(a - b) for a, b in zip(vp, IDENTITY_VIEWPOINT)) > 1e-9):
                notes.append(f"{where}: VIEWPOINT {' '.join(f'{v:g}' for v in vp)} (the sensor pose) is not used: "
                             "observed space comes from the footprint rule; set options.viewpoint: header to ray-cast "
                             "from it (or options.viewpoint: ignore)")
        elif use_view:
            raise SourceError(f"{where}: options.viewpoint: header needs PCD files (a VIEWPOINT line)")
        parts.append(np.asarray(pts, dtype=np.float64))
    points = parts[0] if len(parts) == 1 else np.concatenate(parts)
    del parts
    positions, model = None, "footprint rule (no sensor poses)"
    if cfg.options.get("poses"):
        if use_view:
            raise SourceError(f"source {cfg.name!r}: options.poses and options.viewpoint: header exclude each other")
        pose = poses_file(cfg, base_dir)
        positions, fmt = read_trajectory(pose)
        model = f"ray-cast from {len(positions)} sensor poses ({fmt} {os.path.basename(pose)})"
    elif use_view:
        positions = np.concatenate(views)
        model = f"ray-cast from {len(positions)} sensor position{'s' if len(positions) > 1 else ''} (PCD VIEWPOINT)"
    return points, positions, notes, dropped, model

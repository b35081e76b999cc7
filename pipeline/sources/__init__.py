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
median point spacing does not look like metres, or whose largest plane is not horizontal (a y-up
map), is loaded with a warning that gives the numbers and the option that fixes it.

Environment: SourceConfig.environment when set, else inferred from the file name
(M3ED sequence names: *forest* -> forest, *urban* -> urban, *indoor* -> indoor,
*outdoor* -> other), else "other". Random sources are "sim".
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import stat
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.config import SourceConfig

log = logging.getLogger("allocgen.sources")

ENVIRONMENTS: tuple[str, ...] = ("sim", "forest", "urban", "indoor", "other")
KINDS: tuple[str, ...] = ("random", "pcd", "m3ed", "rosbag", "mesh")
DEFAULT_MAP_VOXEL = 0.05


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
    _index: Any = field(default=None, repr=False, compare=False)  # tiles' crop index, built lazily


def display_path(path: str) -> str:
    """The path as the user wrote it, shortened to be relative to the cwd when that is shorter."""
    try:
        rel = os.path.relpath(path)
    except ValueError:
        return path
    return rel if len(rel) < len(path) else path


def resolve_path(cfg: SourceConfig, base_dir: str) -> str:
    """Absolute path of a file source; SourceError when the config has none or it does not exist."""
    if not cfg.path:
        raise SourceError(f"source {cfg.name!r}: kind {cfg.kind!r} needs a 'path'")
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
        check_regular_file(path)
    return path


def check_regular_file(path: str) -> None:
    """SourceError unless path is a regular file: a FIFO or device would block a reader or never end."""
    mode = os.stat(path).st_mode  # follows symlinks: a link to /dev/zero is a device
    if not stat.S_ISREG(mode):
        what = ("a FIFO" if stat.S_ISFIFO(mode) else "a character device" if stat.S_ISCHR(mode)
                else "a block device" if stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else "special")
        raise SourceError(f"{display_path(path)}: not a regular file ({what})")


def infer_environment(cfg: SourceConfig, path: str | None = None) -> str:
    """Configured environment, else one inferred from the file name (M3ED sequence names), else other."""
    if cfg.environment:
        if cfg.environment not in ENVIRONMENTS:
            raise SourceError(f"source {cfg.name!r}: environment {cfg.environment!r} not one of {ENVIRONMENTS}")
        return cfg.environment
    if cfg.kind == "random":
        return "sim"
    name = os.path.basename(os.path.normpath(path or cfg.path or "")).lower()
    for word, env in (("forest", "forest"), ("urban", "urban"), ("indoor", "indoor"), ("outdoor", "other")):
        if re.search(rf"(^|[^a-z]){word}([^a-z]|$)", name):
            return env
    return "other"


_HASH_CACHE: dict[tuple[str, int, int], str] = {}


def _file_sha256(path: str) -> str:
    st = os.stat(path)
    key = (path, st.st_size, st.st_mtime_ns)
    if key not in _HASH_CACHE:  # pure memo keyed on (path, size, mtime): hashing a 600 MB map takes seconds
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 22), b""):
                h.update(block)
        _HASH_CACHE[key] = h.hexdigest()
    return _HASH_CACHE[key]


def path_sha256(path: str) -> str:
    """sha256 of a file, or of a folder (a ROS2 bag): names and contents of its files in sorted order."""
    if os.path.isfile(path):
        return _file_sha256(path)
    h = hashlib.sha256()
    for root, dirs, files in os.walk(path):
        dirs.sort()
        for name in sorted(files):
            full = os.path.join(root, name)
            check_regular_file(full)  # a FIFO inside a bag folder would block the hash
            h.update(os.path.relpath(full, path).encode() + b"\0" + _file_sha256(full).encode())
    return h.hexdigest()


def source_content_hash(cfg: SourceConfig, base_dir: str) -> str:
    """Key of a source's content for stage keys: sha256 of its file(s), "random:<options>" for random."""
    if cfg.kind == "random":
        return "random:" + json.dumps(cfg.options, sort_keys=True, separators=(",", ":"), default=str)
    if cfg.kind not in KINDS:
        raise SourceError(f"source {cfg.name!r}: unknown kind {cfg.kind!r} (expected one of {KINDS})")
    path = resolve_path(cfg, base_dir)
    if cfg.kind == "m3ed":  # only the files read: a sequence folder also holds tens of GB of raw data
        from pipeline.sources.m3ed import sequence_files

        _, map_path, pose_path = sequence_files(path)
        files = [map_path] + ([pose_path] if pose_path and cfg.options.get("poses", True) else [])
        h = hashlib.sha256()
        for f in files:
            h.update(os.path.basename(f).encode() + b"\0" + _file_sha256(f).encode())
        return h.hexdigest()
    return path_sha256(path)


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
MAX_GROUND_TILT = 30.0  # [deg] the largest plane's tilt from horizontal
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


def plausibility_warnings(points: np.ndarray, where: str) -> list[str]:
    """One-line warnings about a loaded map (float coordinates in metres, z up) whose numbers look wrong."""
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
    normal, share = largest_plane(points, rng)
    tilt = float(np.degrees(np.arccos(np.clip(normal[2], -1.0, 1.0))))
    if share >= 0.15 and tilt > MAX_GROUND_TILT:
        out.append(f"{where}: the largest plane ({share:.0%} of points, normal ({normal[0]:.2f}, {normal[1]:.2f}, "
                   f"{normal[2]:.2f})) is {tilt:.0f} deg from horizontal: is the map y-up? set options.up_axis: y")
    for w in out:
        log.warning("%s", w)
    return out


def load_source(cfg: SourceConfig, base_dir: str) -> MapCloud:
    """Load a pcd / rosbag / mesh source into a MapCloud (re-centred in float64, float32 points); raises SourceError."""
    if cfg.kind == "random":
        raise SourceError(f"source {cfg.name!r}: random sources have no map to load (tiles generate them)")
    path = resolve_path(cfg, base_dir) if cfg.kind in KINDS else None
    positions = None
    if cfg.kind == "pcd":
        from pipeline.sources.pointcloud import read_point_file

        raw = read_point_file(path)
    elif cfg.kind == "m3ed":
        from pipeline.sources.m3ed import read_m3ed

        raw, positions, _ = read_m3ed(path, cfg.options)
    elif cfg.kind == "rosbag":
        from pipeline.sources.rosbag import read_bag_with_poses

        raw, positions = read_bag_with_poses(path, cfg.options)
    elif cfg.kind == "mesh":
        from pipeline.sources.mesh import read_mesh

        raw = read_mesh(path, cfg.options)
    else:
        raise SourceError(f"source {cfg.name!r}: unknown kind {cfg.kind!r} (expected one of {KINDS})")
    where = display_path(path)
    pts, dropped = finite_points(raw, path)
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
        content_hash=source_content_hash(cfg, base_dir),
        dropped_points=dropped,
        offset=offset,
        warnings=plausibility_warnings(pts, where),
        sensor_positions=positions,
        scanned=cfg.kind != "mesh",
    )

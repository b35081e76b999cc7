"""Observed space: ray casting, the M3ED source as published, and samples that stay where the sensor looked.

The end-to-end check is independent of the code that enforces it: it asks the fixture's analytic forest
(exact ray/primitive intersection, no grid) whether some sensor position along the flight has a clear line
of sight to each point of every stored sample.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

import make_fixtures as fx
from allocgen.pipeline import observed as obs
from allocgen.pipeline.cli import main
from allocgen.pipeline.collision import CollisionModel
from allocgen.pipeline.config import SourceConfig
from allocgen.pipeline.sources import SourceError, load_source, source_content_hash

RES = 0.1  # the default collision grid, one voxel of tolerance


# ---- ray casting -----------------------------------------------------------------------------
def _brute_cells(o: np.ndarray, e: np.ndarray, lo: np.ndarray, res: float, shape) -> set:
    """Cells met by points sampled every res/200 along o->e (the simple method)."""
    t = np.linspace(0, 1, int(np.linalg.norm(e - o) / res * 200) + 2)
    p = o + t[:, None] * (e - o)
    idx, ok = obs.cell_indices(p, lo, res, shape)
    return set(map(tuple, idx[ok]))


def test_cast_rays_crosses_exactly_the_cells_a_dense_sampling_meets():
    rng = np.random.default_rng(0)
    shape, lo = (12, 9, 7), np.array([-0.6, -0.45, -0.35])
    free = np.zeros(shape, bool)
    for _ in range(40):
        o = rng.uniform(-1.0, 1.0, 3)  # often outside the grid: clipping
        e = rng.uniform(-0.6, 0.6, 3)
        seen, n = obs.cast_rays(o[None], e[None], free, lo, RES)
        want = _brute_cells(o, e, lo, RES, shape)
        got = set(map(tuple, np.argwhere(seen)))
        # the dense sampling can miss a corner-grazing cell; the traversal must not miss any sampled one
        assert want <= got and len(got - want) <= 2, (o, e)


def test_ray_through_a_cell_holding_a_return_marks_nothing():
    shape, lo = (20, 3, 3), np.array([-1.0, -0.15, -0.15])
    occ = np.zeros(shape, bool)
    occ[10, 1, 1] = True  # a return in the middle of the ray
    seen, n = obs.cast_rays(np.array([[-0.95, 0, 0]]), np.array([[0.95, 0, 0]]), occ, lo, RES, end_tolerance=0.2)
    assert n == 0 and not seen.any()
    occ[:] = False
    occ[18, 1, 1] = True  # a return near the end (grazing a surface): allowed
    seen, n = obs.cast_rays(np.array([[-0.95, 0, 0]]), np.array([[0.95, 0, 0]]), occ, lo, RES, end_tolerance=0.2)
    assert n == 1 and seen[:, 1, 1].all()


def test_fallback_without_poses_is_the_scanned_footprint_below_its_envelope():
    size = np.array([4.0, 4.0, 3.0])
    # a "room" of 1 x 1 m in one corner: floor at -1.4, a ceiling return at 0.5
    xy = np.stack(np.meshgrid(np.linspace(-1.9, -1.0, 10), np.linspace(-1.9, -1.0, 10)), -1).reshape(-1, 2)
    pts = np.concatenate([np.c_[xy, np.full(len(xy), -1.4)], [[-1.5, -1.5, 0.5]]])
    seen = obs.observed_from_returns(pts, size, RES)
    lo = -obs.grid_shape(size, RES) * RES / 2

    def at(p):
        i, _ = obs.cell_indices(np.array([p]), lo, RES, seen.shape)
        return bool(seen[tuple(i[0])])

    assert at([-1.5, -1.5, 0.0])  # inside the room, below its ceiling
    assert not at([-1.5, -1.5, 1.2])  # above everything scanned
    assert not at([1.5, 1.5, -1.0])  # beside the room: nothing scanned there
    assert 0 < seen.mean() < 0.2


def test_unknown_cells_are_obstacles_with_a_boundary_for_corridors():
    size = np.array([4.0, 4.0, 2.0])
    shape = obs.grid_shape(size, RES)
    unknown = np.zeros(tuple(shape), bool)
    unknown[shape[0] // 2 :] = True  # the x > 0 half was never observed
    m = CollisionModel.build(np.zeros((0, 3)), size, RES, 0.3, unknown=unknown)
    assert m.observed_fraction == pytest.approx(0.5)
    assert m.point_free(-1.0, 0.0, 0.0) and not m.point_free(0.1, 0.0, 0.0) and not m.point_free(-0.2, 0, 0)
    assert len(m.obstacles) == shape[1] * shape[2] and np.allclose(m.obstacles[:, 0], 0.05)  # the boundary layer
    assert CollisionModel.build(np.zeros((0, 3)), size, RES, 0.3).point_free(0.1, 0.0, 0.0)


# ---- the M3ED source -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("m3ed")
    paths = fx.write_m3ed_sequence(str(root))
    return {"root": root, "scene": fx.forest_scene(), **paths}


@pytest.fixture(scope="module")
def cloud(sequence):
    return load_source(_src(sequence["folder"]), "/")


def _src(path, **kw) -> SourceConfig:
    return SourceConfig(kind="m3ed", name="seq", path=str(path), options=kw.pop("options", {"max_range": 25}), **kw)


def test_m3ed_sequence_folder_loads_map_and_sensor_positions(sequence, cloud):
    scene = sequence["scene"]
    np.testing.assert_allclose(cloud.sensor_positions + cloud.offset, fx.scene_to_map(scene, scene.positions), atol=1e-9)
    assert cloud.environment == "forest" and len(cloud.points) > 100_000
    from allocgen.pipeline.sources import infer_environment

    assert infer_environment(_src(sequence["folder"], environment="urban"), sequence["folder"]) == "urban"
    # raw data beside the map is neither read nor hashed
    h = source_content_hash(_src(sequence["folder"]), "/")
    Path(sequence["folder"], "falcon_forest_fixture_data.h5").write_bytes(b"raw packets")
    assert source_content_hash(_src(sequence["folder"]), "/") == h
    no_poses = load_source(_src(sequence["folder"], options={"poses": False}), "/")
    assert no_poses.sensor_positions is None


def test_m3ed_build_system_map_name(sequence, tmp_path):
    folder = tmp_path / "falcon_urban_fixture"
    folder.mkdir()
    shutil.copy(sequence["map"], folder / "falcon_urban_fixture_global.pcd")
    shutil.copy(sequence["poses"], folder / "falcon_urban_fixture_pose_gt.h5")
    cloud = load_source(_src(folder), "/")
    assert cloud.environment == "urban" and cloud.sensor_positions.shape == (48, 3)
    os.remove(folder / "falcon_urban_fixture_global.pcd")
    with pytest.raises(SourceError, match=r"falcon_urban_fixture.pcd or falcon_urban_fixture_global.pcd"):
        load_source(_src(folder), "/")


@pytest.mark.parametrize("case, message", [
    ("nan", r"dataset Ln_T_L0: matrix 3 has NaN/inf"),
    ("singular", r"dataset Ln_T_L0: matrix 5 is singular or not a rigid transform"),
    ("shape", r"dataset Ln_T_L0 has shape \(48, 3, 4\), expected \(N, 4, 4\)"),
    ("dtype", r"dataset Ln_T_L0 has dtype int64, expected float64"),
    ("missing", r"no dataset Ln_T_L0"),
    ("ts", r"dataset ts has 47 rows, Ln_T_L0 has 48"),
    ("external", r"dataset Ln_T_L0 is a link to another file"),
    ("garbage", r"not a readable HDF5 file"),
])
def test_hostile_pose_files_are_one_line_errors_naming_file_and_dataset(sequence, tmp_path, case, message):
    folder = tmp_path / "falcon_forest_fixture"
    folder.mkdir()
    shutil.copy(sequence["map"], folder)
    pose = folder / "falcon_forest_fixture_pose_gt.h5"
    with h5py.File(sequence["poses"], "r") as f:
        mats, ts = f["Ln_T_L0"][()], f["ts"][()]
    if case == "garbage":
        pose.write_bytes(b"not hdf5 at all")
    else:
        with h5py.File(pose, "w") as f:
            if case == "nan":
                mats[3, 0, 3] = np.nan
            elif case == "singular":
                mats[5, :3, :3] = 0.0
            elif case == "shape":
                mats = mats[:, :3, :]
            elif case == "dtype":
                mats = mats.astype(np.int64)
            if case == "external":
                with h5py.File(tmp_path / "other.h5", "w") as g:
                    g["m"] = mats
                f["Ln_T_L0"] = h5py.ExternalLink(str(tmp_path / "other.h5"), "m")
            elif case != "missing":
                f["Ln_T_L0"] = mats
            f["ts"] = ts[:-1] if case == "ts" else ts
    with pytest.raises(SourceError, match=message) as err:
        load_source(_src(folder), "/")
    assert "falcon_forest_fixture_pose_gt.h5" in str(err.value) and "\n" not in str(err.value)


def test_crop_centres_follow_the_trajectory_without_repeating_tiles(sequence, cloud):
    from allocgen.pipeline.config import TileConfig
    from allocgen.pipeline.tiles import crop_index, primary_centres

    tc = TileConfig()
    src = _src(sequence["folder"], n_tiles=6)
    index = crop_index(cloud, tc, src.options)
    c = primary_centres(index, src, tc, 7, 6)
    again = dataclasses.replace(cloud, _index=None)  # a fresh index: same seeded draws
    np.testing.assert_array_equal(c, primary_centres(crop_index(again, tc, src.options), src, tc, 7, 6))
    # every centre near the flown path
    d_path = np.min(np.linalg.norm(c[:, None, :] - cloud.sensor_positions[None, :, :2], axis=2), axis=1)
    assert d_path.max() <= 1.5
    # xy overlap of each tile with its most-overlapping neighbour: at most half
    side = tc.size[0]
    dx = np.abs(c[:, None, 0] - c[None, :, 0])
    dy = np.abs(c[:, None, 1] - c[None, :, 1])
    overlap = np.clip(side - dx, 0, None) * np.clip(side - dy, 0, None) / side**2
    np.fill_diagonal(overlap, 0)
    assert overlap.max(axis=1).max() <= 0.5 + 1e-9


# ---- compiled kernels of the tiles stage against their references, on scanned tiles ---------------------
def _reference_cast(origins, ends, occ, lo, res, end_tol):
    """The traversal as first written (per-axis arrays, a cell list per ray), in plain Python: (seen, n_valid)."""
    seen = np.zeros(occ.shape, bool)
    dims, hi = occ.shape, [lo[a] + occ.shape[a] * res for a in range(3)]
    n_valid = 0
    for o, e in zip(origins, ends):
        d = e - o
        length = float(np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]))
        if length <= 0.0:
            continue
        t0, t1 = 0.0, 1.0
        for a in range(3):
            if d[a] == 0.0:
                if o[a] < lo[a] or o[a] >= hi[a]:
                    t0, t1 = 1.0, 0.0
            else:
                ta, tb = sorted(((lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]))
                t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            continue
        tm = (t0 + t1) * 0.5 if t1 - t0 < 1e-12 else t0
        cell, step, tmax, tdelta = [0] * 3, [0] * 3, [0.0] * 3, [0.0] * 3
        for a in range(3):
            c = min(max(int(np.floor((o[a] + tm * d[a] - lo[a]) / res)), 0), dims[a] - 1)
            cell[a] = c
            if d[a] > 0.0:
                step[a], tmax[a], tdelta[a] = 1, (lo[a] + (c + 1) * res - o[a]) / d[a], res / d[a]
            elif d[a] < 0.0:
                step[a], tmax[a], tdelta[a] = -1, (lo[a] + c * res - o[a]) / d[a], -res / d[a]
            else:
                step[a], tmax[a], tdelta[a] = 0, np.inf, np.inf
        t_ok, t_enter, cells, blocked = 1.0 - end_tol / length, t0, [], False
        while True:
            if occ[tuple(cell)] and t_enter < t_ok:
                blocked = True
                break
            cells.append(tuple(cell))
            a = 0
            if tmax[1] < tmax[a]:
                a = 1
            if tmax[2] < tmax[a]:
                a = 2
            if tmax[a] > t1 or len(cells) >= sum(dims) + 8:
                break
            t_enter = tmax[a]
            cell[a] += step[a]
            if cell[a] < 0 or cell[a] >= dims[a]:
                break
            tmax[a] += tdelta[a]
        if not blocked:
            n_valid += 1
            for c in cells:
                seen[c] = True
    return seen, n_valid


def _reference_voxel_downsample(points, voxel, lo):
    """voxel_downsample as first written (np.unique, np.bincount)."""
    idx = np.floor((points - lo) / voxel).astype(np.int64)
    idx -= idx.min(axis=0)
    dims = idx.max(axis=0) + 1
    key = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    return np.stack([np.bincount(inverse, weights=points[:, a], minlength=len(uniq)) / counts for a in range(3)], axis=1)


def test_nearest_positions_are_the_k_d_trees_sets_with_ties_and_many_positions():
    """Gridded positions and ends make exact distance ties (at the k-th neighbour and at the range), the
    cases where a brute-force answer could differ from the k-d tree's; more positions than the brute-force
    limit go to the tree. Each end's set of positions is the tree's."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(2)
    for n_pos in (1, 5, 40, obs.MAX_BRUTE_POSITIONS + 50):
        pos = rng.integers(-6, 7, size=(n_pos, 3)).astype(float) * 0.5
        ends = rng.integers(-12, 13, size=(400, 3)).astype(float) * 0.25
        for k, max_range in ((1, 1.0), (3, 2.5), (4, 100.0)):
            k = min(k, n_pos)
            dist, idx = cKDTree(pos).query(ends, k=k, distance_upper_bound=max_range)
            want = np.sort(np.where(np.isfinite(dist), idx, -1).reshape(len(ends), k), axis=1)
            got = obs.nearest_positions(ends, pos, k, max_range)
            assert np.array_equal(np.sort(got, axis=1), want), (n_pos, k, max_range)


def test_a_tile_no_sensor_position_reaches_is_observed_only_where_it_holds_returns():
    """No position within max_range of any return (a small max_range, a sensor far above the tile): no ray,
    the observed grid is the cells holding returns (the tiles stage then rejects the tile), never an error."""
    rng = np.random.default_rng(4)
    size = np.array([4.0, 4.0, 2.0])
    returns = rng.uniform(-size / 2, size / 2, size=(300, 3))
    positions = np.array([[100.0, 0.0, 0.0], [101.0, 0.0, 0.0]])
    assert np.array_equal(obs.nearest_positions(returns, positions, 2, 25.0), np.full((300, 2), -1))
    seen = obs.observed_from_rays(returns, positions, size, 0.1, obs.RayOptions(max_range=25.0))
    np.testing.assert_array_equal(seen, _cells_of(returns, size))


def _cells_of(points: np.ndarray, size: np.ndarray) -> np.ndarray:
    shape = obs.grid_shape(size, 0.1)
    idx, ok = obs.cell_indices(points, -shape * 0.1 / 2.0, 0.1, shape)
    out = np.zeros(tuple(shape), dtype=bool)
    out[tuple(idx[ok].T)] = True
    return out


def test_compiled_tile_kernels_equal_their_references_on_occluded_scans(sequence, cloud):
    """Ray casting, the nearest sensor positions, voxel means and the free-fraction bound are compiled
    rewrites of numpy/scipy code (and of the first traversal); on attempts of scanned forest tiles (occluded
    returns, unobserved space) each gives exactly the reference's answer, so tiles stay bit-identical."""
    from scipy.spatial import cKDTree

    from allocgen.pipeline.collision import _dilate_ball, _occupancy, free_fraction_bound, voxel_downsample
    from allocgen.pipeline.config import TileConfig
    from allocgen.pipeline.tiles import crop, crop_index, primary_centres

    tc = TileConfig()
    src = _src(sequence["folder"], n_tiles=2)
    index = crop_index(cloud, tc, src.options)
    size, res, w = np.asarray(tc.size, float), tc.grid_resolution, obs.RAY_WINDOW
    shape = obs.grid_shape(size, res)
    lo = -shape * res / 2.0
    rng = np.random.default_rng(4)
    for centre in primary_centres(index, src, tc, 11, 2):
        pts, origin = crop(index, centre, tc, src.options)
        near = index.window(origin[0] - size[0] / 2 - w, origin[0] + size[0] / 2 + w,
                            origin[1] - size[1] / 2 - w, origin[1] + size[1] / 2 + w).astype(np.float64) - origin
        near = near[np.abs(near[:, 2]) <= size[2] / 2 + w]
        positions = index.positions - origin
        # voxel means: by the table of keys (coarse voxels) and by sorting (fine ones, the wider ray window)
        inside = pts[np.all(np.abs(pts) <= size / 2, axis=1)]
        for p, v in ((inside, tc.voxel), (inside, 0.25), (near, 0.5), (near, res), (near, 0.013)):
            np.testing.assert_array_equal(voxel_downsample(p, v, lo), _reference_voxel_downsample(p, v, lo))
        ends = voxel_downsample(near, res, lo)
        # nearest positions: the same sets as the k-d tree's, also for ranges that cut through them
        for k, max_range in ((3, 25.0), (3, 4.0), (1, 2.5), (5, 12.0)):
            dist, idx = cKDTree(positions).query(ends, k=k, distance_upper_bound=max_range)
            dist, idx = dist.reshape(len(ends), k), idx.reshape(len(ends), k)
            got = obs.nearest_positions(ends, positions, k, max_range)
            want = np.sort(np.where(np.isfinite(dist), idx, -1), axis=1)  # each end's set, as sorted rows
            assert np.array_equal(np.sort(got, axis=1), want), (k, max_range)
        # ray casting: a sample of the attempt's rays, many of them occluded
        which = obs.nearest_positions(ends, positions, 3, 25.0)
        e, q = np.nonzero(which >= 0)
        pick = rng.choice(len(e), size=min(500, len(e)), replace=False)
        occ = np.zeros(tuple(shape), bool)
        cidx, ok = obs.cell_indices(near, lo, res, shape)
        occ[tuple(cidx[ok].T)] = True
        o_rays, e_rays = positions[which[e[pick], q[pick]]], ends[e[pick]]
        seen, n = obs.cast_rays(o_rays, e_rays, occ, lo, res)
        ref_seen, ref_n = _reference_cast(o_rays, e_rays, occ, lo, res, obs.END_TOLERANCE)
        assert n == ref_n and 0 < n < len(pick) and np.array_equal(seen, ref_seen)
        # the free-fraction bound against its definition by box-filter dilations, on the attempt's unknown space
        unknown = ~obs.observed_from_rays(near, positions, size, res, index.ray_options)
        assert 0.3 < unknown.mean() < 0.9
        for r in (0.05, 0.3, 0.45):
            occ_p, pad, _, _, _ = _occupancy(pts, size, res, r, None)
            inner = (slice(pad, -pad),) * 3
            reach = (r - res * np.sqrt(3.0) / 2.0 - 1e-6) / res
            n2 = -1  # the largest squared offset whose stored distance is not > r (as free_fraction_bound finds it)
            while np.float32(np.sqrt(n2 + 1.0)) * np.float32(res) <= r and np.float32(np.sqrt(n2 + 1.0) * res * (1 + 1e-12)) <= r:
                n2 += 1
            unk = np.zeros_like(occ_p)
            unk[inner] = unknown
            blocked = _dilate_ball(occ_p, reach * reach if reach >= 0 else -1.0) | _dilate_ball(unk, float(n2))
            assert free_fraction_bound(pts, size, res, r, unknown) == float((~blocked[inner]).mean()), r


@pytest.mark.parametrize("unknown", ["occupied", "free"])
def test_free_cells_of_scanned_tiles_are_seen_by_the_sensor_only_when_unknown_is_occupied(sequence, cloud, unknown):
    """Free cells of the collision model vs the analytic scene's line of sight: with unknown space as
    an obstacle none is unseen; treating it as free (the old behaviour) flies into shadows."""
    from allocgen.pipeline.config import TileConfig
    from allocgen.pipeline.tiles import make_tiles

    tc = TileConfig(min_free_fraction=0.1, unknown=unknown)
    tiles, rejects = make_tiles(tc, _src(sequence["folder"], n_tiles=2), dataclasses.replace(cloud, _index=None), 3, 0, 2)
    assert len(tiles) == 2 and not rejects
    rng = np.random.default_rng(1)
    scene = sequence["scene"]
    unseen = []
    for t in tiles:
        cells = np.argwhere(t.model.free)
        p = t.model.origin + (cells[rng.choice(len(cells), 1500)] + 0.5) * RES
        unseen.append(1.0 - scene.visible(fx.map_to_scene(scene, p + t.origin)).mean())
        assert 0.2 < t.observed_fraction < 0.9
    if unknown == "occupied":
        assert max(unseen) == 0.0
    else:
        assert max(unseen) > 0.05


# ---- end to end: every sample in observed space, by the analytic scene ----------------------
WORKFLOW = """\
name: obs
seed: 3
sources:
  - kind: m3ed
    name: forest
    path: {path}
    n_tiles: {n_tiles}
    options: {{max_range: 25}}
tile: {{min_free_fraction: 0.1}}
queries: {{per_tile: {per_tile}}}
shards: {{tiles_per_shard: 2}}
"""


def _polytope_samples(h: np.ndarray, rng: np.random.Generator, n: int, half: np.ndarray) -> np.ndarray:
    """Up to n uniform points inside {x : A x <= b} within the tile box (rejection sampling)."""
    pts = rng.uniform(-half, half, size=(20000, 3))
    inside = np.all(pts @ h[:, :3].T <= h[:, 3], axis=1)
    return pts[inside][:n]


def _sample_points(f: h5py.File, rng: np.random.Generator) -> list[tuple[int, np.ndarray]]:
    """(tile row, tile-frame points) densely along each sample's start, goal, path, trajectory and corridor."""
    s = f["samples"]
    half = np.asarray(f.attrs["tile_size"]) / 2
    po = s["path_offsets"][()]
    out = []
    for n in range(s["tile"].shape[0]):
        pts = [s["start"][n][:, 0][None], s["goal"][n][:, 0][None]]
        path = s["path_points"][po[n] : po[n + 1]].astype(np.float64)
        for a, b in zip(path[:-1], path[1:]):
            k = int(np.ceil(np.linalg.norm(b - a) / 0.05)) + 1
            pts.append(a + np.linspace(0, 1, k)[:, None] * (b - a))
        M = int(s["n_segments"][n])
        for i in range(M):
            c = s["coeffs"][n, i]  # (3, 2 kappa) ascending powers
            t = np.linspace(0, float(s["ref_times"][n, i]), 60)
            pts.append(np.stack([np.polyval(c[a, ::-1], t) for a in range(3)], axis=1))
            h = s["hpolys"][n, i, : int(s["n_faces"][n, i])].astype(np.float64)
            pts.append(_polytope_samples(h, rng, 150, half))
        out.append((int(s["tile"][n]), np.concatenate(pts)))
    return out


def _assert_observed(scene, pts_world: np.ndarray, what: str) -> None:
    ok = scene.visible(pts_world)
    if not ok.all():  # tolerance: within one voxel of a point the sensor saw
        offs = np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)]) * RES
        bad = np.flatnonzero(~ok)
        near = scene.visible((pts_world[bad][:, None, :] + offs[None]).reshape(-1, 3)).reshape(len(bad), -1).any(axis=1)
        ok[bad[near]] = True
    assert ok.all(), f"{what}: {int((~ok).sum())} of {len(ok)} points farther than a voxel from observed space, e.g. {pts_world[~ok][:3]}"


@pytest.mark.e2e
@pytest.mark.parametrize("map_name, n_tiles, per_tile", [("download", 2, 6), ("build", 1, 6)])
def test_cli_build_from_published_layout_keeps_every_sample_in_observed_space(tmp_path, map_name, n_tiles, per_tile):
    paths = fx.write_m3ed_sequence(str(tmp_path), map_name=map_name)
    scene = fx.forest_scene()
    (tmp_path / "wf.yaml").write_text(WORKFLOW.format(path=paths["folder"], n_tiles=n_tiles, per_tile=per_tile))
    assert main(["build", str(tmp_path / "wf.yaml"), "--out", str(tmp_path / "ds"), "--quiet", "--workers", "1"]) == 0
    assert main(["validate", str(tmp_path / "ds")]) == 0
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    rng = np.random.default_rng(0)
    n_samples = 0
    for entry in manifest["shards"]:
        with h5py.File(tmp_path / "ds" / entry["path"], "r") as f:
            frac = f["tiles/observed_fraction"][()]
            assert np.all((frac > 0.2) & (frac < 1.0))  # a scanned map is partly unknown
            origins = f["tiles/origin"][()]
            for tile, pts in _sample_points(f, rng):
                _assert_observed(scene, fx.map_to_scene(scene, pts + origins[tile]), f"{entry['id']} tile {tile}")
                n_samples += 1
    assert n_samples >= 2


def test_tiles_below_min_observed_are_rejected_with_both_numbers(sequence, cloud):
    from allocgen.pipeline.config import TileConfig
    from allocgen.pipeline.tiles import make_tiles

    tc = TileConfig(min_free_fraction=0.1, min_observed=0.95, max_attempts=2)
    tiles, rejects = make_tiles(tc, _src(sequence["folder"], n_tiles=1), dataclasses.replace(cloud, _index=None), 3, 0, 1)
    assert not tiles and len(rejects) == 1
    m = __import__("re").match(r"too_little_observed_space: observed fraction (0\.\d+) < tile.min_observed 0.95",
                                   rejects[0].reason)
    assert m and 0.2 < float(m.group(1)) < 0.95


def test_random_and_mesh_maps_are_fully_observed_and_bags_carry_their_poses(tmp_path):
    from allocgen.pipeline.config import TileConfig
    from allocgen.pipeline.tiles import make_tiles

    tc = TileConfig()
    tiles, _ = make_tiles(tc, SourceConfig(kind="random", name="r", n_tiles=1), None, 1, 0, 1)
    assert tiles[0].observed_fraction == 1.0 and tiles[0].model.observed_fraction == 1.0
    fx.write_mesh(str(tmp_path / "scene.obj"))
    mesh = SourceConfig(kind="mesh", name="m", path=str(tmp_path / "scene.obj"), n_tiles=1)
    tiles, _ = make_tiles(tc, mesh, load_source(mesh, "/"), 1, 0, 1)
    assert tiles and all(t.observed_fraction == 1.0 for t in tiles)
    fx.write_bag(str(tmp_path / "scans.bag"), "ros1")
    bag = load_source(SourceConfig(kind="rosbag", name="b", path=str(tmp_path / "scans.bag"),
                                   options={"pose_topic": "/odom"}), "/")
    times = np.array([s[0] for s in fx.bag_scans()])
    np.testing.assert_allclose(bag.sensor_positions + bag.offset, fx.trajectory(times)[0], atol=1e-6)

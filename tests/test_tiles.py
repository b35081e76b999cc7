"""The tiles stage: bounds, origin round trip, determinism under any split, environments, rejects."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

import make_fixtures as fx
from allocgen.pipeline.collision import voxel_downsample
from allocgen.pipeline.config import SourceConfig, TileConfig
from allocgen.pipeline.sources import MapCloud, load_source
from allocgen.pipeline.tiles import free_space_reason, make_tiles, map_tile_warnings, reason_code

TC = TileConfig()
HALF = np.asarray(TC.size) / 2


@pytest.fixture(scope="module")
def forest(tmp_path_factory) -> tuple[SourceConfig, MapCloud]:
    path = str(tmp_path_factory.mktemp("maps") / "falcon_forest_fixture_global.pcd")
    fx.write_m3ed_like_pcd(path, 400_000, seed=0)
    src = SourceConfig(kind="pcd", name="forest", path=path, n_tiles=6, options={"voxel": 0.05})
    return src, load_source(src, "/")


@pytest.fixture(scope="module")
def forest_tiles(forest):
    src, cloud = forest
    return make_tiles(TC, src, cloud, 11, 0, 6)


RANDOM = SourceConfig(kind="random", name="rnd", n_tiles=6)


@pytest.fixture(scope="module")
def random_tiles():
    return make_tiles(TC, RANDOM, None, 11, 0, 6)


def _all_tiles(forest_tiles, random_tiles):
    return forest_tiles[0] + random_tiles[0]


def test_tiles_inside_box_float32_and_downsampled(forest_tiles, random_tiles):
    tiles = _all_tiles(forest_tiles, random_tiles)
    assert len(tiles) == 12 and not forest_tiles[1] and not random_tiles[1]
    for t in tiles:
        assert t.points.dtype == np.float32 and t.points.shape[1] == 3 and len(t.points) >= TC.min_points
        assert np.all(np.abs(t.points) <= HALF)
        assert t.origin.shape == (3,) and t.origin.dtype == np.float64
        # voxel downsampling: at most one point per voxel of the grid anchored at the box corner
        cells = np.floor((t.points.astype(np.float64) + HALF) / TC.voxel).astype(np.int64)
        cells = np.minimum(cells, np.ceil(2 * HALF / TC.voxel).astype(np.int64) - 1)
        assert len(np.unique(cells, axis=0)) >= 0.99 * len(cells)
    assert len({t.tile_id for t in tiles}) == 12
    assert [t.tile_id for t in forest_tiles[0]] == [f"forest-{i:05d}" for i in range(6)]


def test_origin_round_trip_recovers_the_map_crop(forest):
    src, cloud = forest
    cfg = dataclasses.replace(TC, voxel=0.0)  # no downsampling: tile points are exactly the crop
    tiles, _ = make_tiles(cfg, src, cloud, 11, 0, 2)
    world = cloud.points.astype(np.float64) + cloud.offset  # map frame
    tree = cKDTree(world)
    for t in tiles:
        back = t.points.astype(np.float64) + t.origin
        d, _ = tree.query(back)
        assert d.max() < 1e-4
        inner = world[np.all(np.abs(world - t.origin) < HALF - 1e-3, axis=1)]
        assert abs(len(t.points) - len(inner)) <= 0.01 * len(inner)  # only box-boundary points may differ
        d, _ = cKDTree(back).query(inner.astype(np.float64))
        assert d.max() < 1e-4


def test_tile_floor_follows_local_ground(forest_tiles):
    for t in forest_tiles[0]:
        x, y = t.origin[:2] - fx.MAP_OFFSET[:2]
        ground = fx.ground_height(np.array(x), np.array(y)) + fx.MAP_OFFSET[2]
        bottom = t.origin[2] - HALF[2]
        assert abs(bottom - float(ground)) < 1.0  # ground varies by about +-0.7 m over a tile
        assert np.mean(t.points[:, 2] < -HALF[2] + 1.0) > 0.2  # the ground is in the tile, near its floor


def test_crop_centres_not_near_duplicates(forest_tiles):
    xy = np.array([t.origin[:2] for t in forest_tiles[0]])
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy)) * 1e9
    assert d.min() >= min(TC.size[:2]) / 4


def test_deterministic_and_split_independent(forest, forest_tiles, random_tiles):
    src, cloud = forest
    parts = [make_tiles(TC, src, cloud, 11, a, n) for a, n in ((0, 1), (1, 3), (4, 2))]
    split = [t for p in parts for t in p[0]]
    for a, b in zip(forest_tiles[0], split, strict=True):
        assert a.tile_id == b.tile_id
        np.testing.assert_array_equal(a.origin, b.origin)
        np.testing.assert_array_equal(a.points, b.points)
    again = make_tiles(TC, RANDOM, None, 11, 3, 2)[0]
    for a, b in zip(random_tiles[0][3:5], again, strict=True):
        assert a.tile_id == b.tile_id
        np.testing.assert_array_equal(a.points, b.points)
    other = make_tiles(TC, RANDOM, None, 12, 3, 1)[0][0]
    assert other.points.shape != again[0].points.shape or not np.array_equal(other.points, again[0].points)


def test_environment_tags(forest_tiles, random_tiles):
    assert {t.environment for t in forest_tiles[0]} == {"forest"}
    assert {t.environment for t in random_tiles[0]} == {"sim"}
    assert {t.source for t in random_tiles[0]} == {"rnd"}


def test_random_maps_vary_in_density(random_tiles):
    counts = [len(t.points) for t in random_tiles[0]]
    assert max(counts) > 1.5 * min(counts)
    assert all(np.allclose(t.origin, 0) for t in random_tiles[0])


def test_near_empty_map_rejects_every_tile_with_reason():
    rng = np.random.default_rng(0)
    sparse = MapCloud(points=rng.uniform(0, 40, (200, 3)).astype(np.float32), environment="other",
                      source="sparse", content_hash="x")
    src = SourceConfig(kind="pcd", name="sparse", path="sparse.pcd", n_tiles=3)
    tiles, rejects = make_tiles(dataclasses.replace(TC, max_attempts=3), src, sparse, 0, 0, 3)
    assert tiles == []
    assert [(r.tile, r.query, r.stage, reason_code(r.reason)) for r in rejects] == [(-1, i, "tiles", "too_few_points") for i in range(3)]
    for r in rejects:  # the measured value and the threshold, so the user knows what to change
        n = int(r.reason.split("too_few_points: ")[1].split(" points")[0])
        assert 0 <= n < TC.min_points and r.reason.endswith(f"< min_points {TC.min_points} (3 of 3 attempts)"), r.reason


def test_crowded_random_maps_rejected_for_free_space():
    cfg = dataclasses.replace(TC, min_free_fraction=0.99, max_attempts=2)
    tiles, rejects = make_tiles(cfg, RANDOM, None, 5, 0, 2)
    assert tiles == [] and [reason_code(r.reason) for r in rejects] == ["too_little_free_space"] * 2
    for r in rejects:
        frac = float(r.reason.split("free fraction ")[1].split(" ")[0])
        assert 0 < frac < 0.99 and "< min_free_fraction 0.99" in r.reason, r.reason


def _walls(xs, ys) -> np.ndarray:
    """Tile-frame points of full-height walls x = c (c in xs) and y = c (c in ys), 0.1 m apart."""
    g = np.arange(-6.25, 6.26, 0.1)
    z = np.arange(-2.5, 2.51, 0.1)
    a, b = np.meshgrid(g, z, indexing="ij")
    walls = [np.stack([np.full(a.size, c), a.ravel(), b.ravel()], 1) for c in xs]
    walls += [np.stack([a.ravel(), np.full(a.size, c), b.ravel()], 1) for c in ys]
    return np.concatenate(walls)


def test_fragmented_free_space_detected():
    cells = _walls([-6, -2, 2, 6], [-6, -2, 2, 6])  # free space boxed into 4 m cells
    cfg = dataclasses.replace(TC, min_free_fraction=0.1)
    why = free_space_reason(cells, cfg)
    assert reason_code(why) == "fragmented_free_space"
    span = float(why.split("spans ")[1].split(" m")[0])
    assert 4.0 < span < 9.2 and why.endswith("< 9.2 m (half the tile diagonal)"), why  # 4 m cells, 5 m tall
    corridor = _walls([-2, 2], [])  # a 4 m wide corridor along y spans the tile
    assert free_space_reason(corridor, cfg) is None
    assert free_space_reason(corridor[:100], cfg) == "too_few_points: 100 points < min_points 500"


def test_voxel_downsample_means():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.05, 0.07], [0.5, 0.5, 0.5]])
    out = voxel_downsample(pts, 0.1, np.zeros(3))
    np.testing.assert_allclose(out, [[0.02, 0.03, 0.04], [0.5, 0.5, 0.5]])


def _write_pcd64(path: str, pts: np.ndarray) -> None:
    n = len(pts)
    with open(path, "wb") as f:
        f.write(f"VERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nPOINTS {n}\n"
                "DATA binary\n".encode())
        f.write(np.ascontiguousarray(pts, dtype="<f8").tobytes())


def test_georeferenced_map_gives_the_same_tiles(tmp_path):
    """The same float64 scene with and without a UTM-like offset (y = 4.4e6 m, where float32 steps are 0.5 m)
    gives the same tiles to 1 mm: points, and origins in float64, through the shard file."""
    from pathlib import Path

    from allocgen.storage.shard import ShardMeta, read_shard, tile_records, write_shard

    geo = np.array([5e5, 4.4e6, 80.0])
    scene = fx.forest_points(200_000, 6)
    stored = {}
    for name, shift in (("plain", np.zeros(3)), ("geo", geo)):
        path = str(tmp_path / f"{name}.pcd")
        _write_pcd64(path, scene + shift)
        src = SourceConfig(kind="pcd", name="forest", path=path, n_tiles=3)
        cloud = load_source(src, "/")
        tiles, rejects = make_tiles(TC, src, cloud, 11, 0, 3)
        assert len(tiles) == 3 and not rejects
        meta = ShardMeta(shard_id=name, M_max=5, F_max=50, kappa=3, tile_size=TC.size, v_max=4.0, a_max=6.0,
                         j_max=8.0, w_t=17.5, keys={})
        write_shard(Path(tmp_path / f"{name}.h5"), meta, tiles, [], [])
        stored[name] = tile_records(read_shard(Path(tmp_path / f"{name}.h5")))
    for a, b in zip(stored["plain"], stored["geo"], strict=True):
        assert b.origin.dtype == np.float64
        np.testing.assert_allclose(b.origin - geo, a.origin, rtol=0, atol=1e-3)
        assert a.points.shape == b.points.shape
        np.testing.assert_allclose(b.points, a.points, rtol=0, atol=1e-3)
        assert len(np.unique(b.points[:, 1])) > 1000  # trunks keep their shape (21 distinct y values when rounded)


def test_map_smaller_than_the_tile_is_refused_with_both_extents():
    rng = np.random.default_rng(1)
    room = MapCloud(points=rng.uniform([0, 0, 0], [8.0, 30.0, 3.0], (5000, 3)).astype(np.float32), environment="indoor",
                    source="room", content_hash="x")
    src = SourceConfig(kind="pcd", name="room", path="room.pcd", n_tiles=2)
    tiles, rejects = make_tiles(TC, src, room, 0, 0, 2)
    assert tiles == [] and len(rejects) == 2
    for r in rejects:
        assert reason_code(r.reason) == "map_smaller_than_tile"
        assert "map extent 8 x 30 x 3 m < tile 12.5 x 12.5 x 5 m" in r.reason, r.reason
    assert map_tile_warnings(room, TC) == []  # refused, not also warned
    flat = MapCloud(points=rng.uniform([0, 0, 0], [40.0, 40.0, 2.0], (5000, 3)).astype(np.float32), environment="other",
                    source="flat", content_hash="x")
    (warning,) = map_tile_warnings(flat, TC)
    assert "map height 2 m < tile height 5 m" in warning and "40 x 40 x 2" in warning, warning
    # the extent is kept per points array (computed once per map, not per tile): new points, a new extent
    flat.points = room.points
    assert map_tile_warnings(flat, TC) == [] and reason_code(make_tiles(TC, src, flat, 0, 0, 1)[1][0].reason) == "map_smaller_than_tile"


def test_crop_index_grows_with_the_footprint_not_the_bounding_box():
    """Two 40 m plots 30 km apart (or a map in millimetres): the index holds the cells with points only
    (a dense grid would be 9.2e7 cells, 0.7 GB), and crops still find every point."""
    plot = fx.forest_points(40_000, 3) - fx.MAP_OFFSET
    pts = np.concatenate([plot, plot + [30_000.0, 30_000.0, 0.0]]).astype(np.float32)
    cloud = MapCloud(points=pts, environment="forest", source="plots", content_hash="x")
    src = SourceConfig(kind="pcd", name="plots", path="plots.pcd", n_tiles=4)
    tiles, rejects = make_tiles(TC, src, cloud, 3, 0, 4)
    index = cloud._index
    assert index.offsets.nbytes + index.cells.nbytes < 1e5 and index.shape[0] * index.shape[1] > 9e7
    assert len(tiles) == 4 and not rejects
    for t in tiles:
        x0, y0 = t.origin[:2] - HALF[:2]
        got = index.window(x0, x0 + TC.size[0], y0, y0 + TC.size[1])
        want = pts[(pts[:, 0] >= x0) & (pts[:, 0] < x0 + TC.size[0]) & (pts[:, 1] >= y0) & (pts[:, 1] < y0 + TC.size[1])]
        assert len(got) == len(want) > 0

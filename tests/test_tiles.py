"""The tiles stage: bounds, origin round trip, determinism under any split, environments, rejects."""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "fixtures"))
import make_fixtures as fx  # noqa: E402

from pipeline.config import SourceConfig, TileConfig  # noqa: E402
from pipeline.sources import MapCloud, load_source  # noqa: E402
from pipeline.tiles import free_space_reason, make_tiles, voxel_downsample  # noqa: E402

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
    tree = cKDTree(cloud.points.astype(np.float64))
    for t in tiles:
        back = t.points.astype(np.float64) + t.origin
        d, _ = tree.query(back)
        assert d.max() < 1e-4
        inner = cloud.points[np.all(np.abs(cloud.points - t.origin) < HALF - 1e-3, axis=1)]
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
    assert [(r.tile, r.query, r.stage, r.reason) for r in rejects] == [(-1, i, "tiles", "too_few_points") for i in range(3)]


def test_crowded_random_maps_rejected_for_free_space():
    cfg = dataclasses.replace(TC, min_free_fraction=0.99, max_attempts=2)
    tiles, rejects = make_tiles(cfg, RANDOM, None, 5, 0, 2)
    assert tiles == [] and [r.reason for r in rejects] == ["too_little_free_space"] * 2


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
    assert free_space_reason(cells, cfg) == "fragmented_free_space"
    corridor = _walls([-2, 2], [])  # a 4 m wide corridor along y spans the tile
    assert free_space_reason(corridor, cfg) is None
    assert free_space_reason(corridor[:100], cfg) == "too_few_points"


def test_voxel_downsample_means():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.05, 0.07], [0.5, 0.5, 0.5]])
    out = voxel_downsample(pts, 0.1, np.zeros(3))
    np.testing.assert_allclose(out, [[0.02, 0.03, 0.04], [0.5, 0.5, 0.5]])

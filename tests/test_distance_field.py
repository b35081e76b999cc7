"""The compiled distance fields of the collision model, against scipy's exact references, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

import maps
from allocgen.pipeline.collision import CollisionModel, _occupancy, _shell_band
from allocgen.pipeline.distance_field import PointBuckets, nearest_point_distances, squared_edt


@pytest.mark.parametrize("shape, density", [((1, 1, 1), 1.0), ((1, 7, 1), 0.2), ((9, 1, 13), 0.1), ((30, 20, 15), 0.002),
                                            ((24, 31, 17), 0.05), ((20, 20, 20), 0.6), ((40, 12, 9), 0.0)])
def test_squared_edt_is_scipys_transform_squared(shape, density):
    rng = np.random.default_rng(sum(shape))
    occ = rng.random(shape) < density
    occ[tuple(rng.integers(0, n) for n in shape)] = True  # at least one occupied cell
    ref = ndimage.distance_transform_edt(~occ)
    got = squared_edt(occ)
    assert np.array_equal(np.sqrt(got), ref)
    assert np.array_equal(got, np.round(got)) and got[occ].max() == 0.0
    for margin in (1, 3):  # the collision model's use: the margin is cropped, the rest is finished
        inner = (slice(margin, -margin),) * 3
        if min(shape) > 2 * margin:
            assert np.array_equal(squared_edt(occ, margin)[inner], got[inner])


def _maps(rng):
    size = np.array([12.5, 12.5, 5.0])
    scattered = rng.uniform(-size / 2, size / 2, size=(3000, 3))  # several points per cell in places, off-grid
    outside = rng.uniform(-size / 2 - 2.0, size / 2 + 2.0, size=(500, 3))  # beyond the box and the padding
    return size, [maps.pillars(rng, 25), maps.forest(rng, 0.3), np.concatenate([scattered, outside])]


@pytest.mark.parametrize("radius", [0.3, 0.12, 0.45])
def test_nearest_point_distances_are_cKDTrees_within_the_bound(radius):
    rng = np.random.default_rng(int(radius * 100))
    size, clouds = _maps(rng)
    for pts in clouds:
        occ, pad, origin, pts64, _ = _occupancy(pts, size, 0.1, radius, None)
        inner_shape = np.array(occ.shape) - 2 * pad
        centres = np.argwhere(rng.random(inner_shape) < 0.05)
        bound = radius + 2.0 * _shell_band(0.1)
        ref, _ = cKDTree(pts64).query(origin + (centres + 0.5) * 0.1, k=1, distance_upper_bound=bound)
        got = nearest_point_distances(pts64, origin, 0.1, occ.shape, pad, centres, bound)
        assert np.isinf(ref).any() and np.isfinite(ref).any()
        assert np.array_equal(got, ref)


def test_nearest_point_distances_refuse_a_pad_that_does_not_reach_the_bound():
    with pytest.raises(ValueError, match="does not reach"):
        nearest_point_distances(np.zeros((1, 3)), np.zeros(3), 0.1, (4, 4, 4), 1, np.zeros((1, 3), np.int64), 0.3)


def test_collision_model_equals_the_scipy_construction_on_real_maps():
    """The distance field is the one scipy's EDT and k-d tree give, bit for bit (stages downstream read it)."""
    rng = np.random.default_rng(11)
    size, clouds = _maps(rng)
    for pts in clouds:
        model = CollisionModel.build(pts, size, 0.1, 0.3)
        occ, pad, origin, pts64, _ = _occupancy(pts, size, 0.1, 0.3, None)
        ref = (ndimage.distance_transform_edt(~occ).astype(np.float32) * np.float32(0.1))[pad:-pad, pad:-pad, pad:-pad]
        shell = np.nonzero(np.abs(ref - 0.3) <= _shell_band(0.1))
        d, _ = cKDTree(pts64).query(origin + (np.stack(shell, axis=1) + 0.5) * 0.1, k=1,
                                    distance_upper_bound=0.3 + 2.0 * _shell_band(0.1))
        ref[shell] = np.where(np.isfinite(d), d, ref[shell]).astype(np.float32)
        assert np.array_equal(model.distance, ref)
        assert np.array_equal(model.free, ref > 0.3)


@pytest.mark.parametrize("shape, density", [((1, 1, 1), 1.0), ((3, 1, 4), 0.5), ((5, 6, 7), 0.0), ((30, 20, 15), 0.3),
                                            ((40, 30, 20), 0.95), ((24, 31, 17), 1.0)])
def test_unknown_boundary_is_scipys_dilation(shape, density):
    """The unknown-space boundary (its centres are obstacle points) is the unknown cells with an observed face
    neighbour inside the grid, in np.argwhere's order: what scipy's binary_dilation of the observed cells gives."""
    from allocgen.pipeline.collision import _unknown_boundary

    rng = np.random.default_rng(len(shape) + int(density * 100))
    unknown = rng.random(shape) < density
    if density > 0.5 and min(shape) > 2:
        unknown = ndimage.binary_closing(unknown)  # blobs with holes, like a scan's unseen space
    got = _unknown_boundary(np.ascontiguousarray(unknown))
    assert np.array_equal(got, np.argwhere(unknown & ndimage.binary_dilation(~unknown)))
    assert got.dtype == np.int64 and got.shape[1] == 3


@pytest.mark.parametrize("radius", [0.3, 0.12, 0.45])
def test_point_bucket_distances_are_cKDTrees_within_the_bound(radius):
    """From any coordinates inside the grid (the queries stage's start and goal draws, on cell faces and corners
    too), distances equal a k-d tree's bounded query bit for bit; inf beyond the bound."""
    rng = np.random.default_rng(int(radius * 1000))
    size, clouds = _maps(rng)
    for pts in clouds:
        occ, pad, origin, pts64, _ = _occupancy(pts, size, 0.1, radius, None)
        buckets = PointBuckets(pts64, origin, 0.1, occ.shape, pad)
        on_faces = np.round(rng.uniform(-size / 2, size / 2, size=(300, 3)), 1)
        queries = np.concatenate([rng.uniform(-size / 2, size / 2, size=(3000, 3)), on_faces, [size / 2, -size / 2]])
        for bound in (radius * (1 + 1e-9) + 1e-9, 0.5 * pad * 0.1):
            ref, _ = cKDTree(pts64).query(queries, k=1, distance_upper_bound=bound)
            got = buckets.distances(queries, bound)
            assert np.isinf(ref).any() and np.isfinite(ref).any()
            assert np.array_equal(got, ref)
    with pytest.raises(ValueError, match="does not reach"):
        buckets.distances(queries, pad * 0.1)
    with pytest.raises(ValueError, match="outside the grid"):
        buckets.distances(size[None] / 2 + 0.01, radius)


def test_point_cells_are_numpys_floor_of_the_offsets():
    """The cell every kernel buckets a point in (and `_occupancy` marks): floor((p - origin) / res) + pad as
    NumPy computes it, -1 rows outside the padded grid (on its faces, just past them) and for points not finite."""
    from allocgen.pipeline.distance_field import point_cells

    rng = np.random.default_rng(3)
    shape, pad, res = np.array([135, 135, 60]), 5, 0.1
    origin = -(shape - 2 * pad) * res / 2.0
    pts = rng.uniform(origin - 1.0, origin + shape * res, size=(20000, 3))
    faces = np.round(rng.uniform(origin - 0.6, -origin + 0.6, size=(2000, 3)), 1)  # exactly on cell faces
    pts = np.concatenate([pts, faces, [[np.nan, 0, 0], [np.inf, 0, 0], [0, -np.inf, 0], [1e300, 0, 0]]])
    with np.errstate(invalid="ignore"):
        want = np.floor((pts - origin) / res).astype(np.int64) + pad
    want[~(np.all((want >= 0) & (want < shape), axis=1) & np.all(np.isfinite(pts), axis=1))] = -1
    got = point_cells(pts, origin, res, shape, pad)
    assert np.array_equal(got, want) and (got[:, 0] < 0).sum() > 1000 and (got[:, 0] >= 0).sum() > 15000

"""CollisionModel: distance field against brute force, free space, segments, the box boundary."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

import maps
from allocgen.pipeline.collision import CollisionModel

RES = 0.1
R = 0.3


def _centres(model: CollisionModel) -> np.ndarray:
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in model.free.shape], indexing="ij"), axis=-1).reshape(-1, 3)
    return model.origin + (idx + 0.5) * model.resolution


@pytest.fixture(scope="module")
def small():
    rng = np.random.default_rng(3)
    size = np.array([3.0, 2.0, 1.5])
    pts = rng.uniform(-size / 2, size / 2, size=(40, 3))
    return CollisionModel.build(pts, size, RES, R), pts


def test_grid_shape_and_dtypes(small):
    model, _ = small
    assert model.distance.shape == (30, 20, 15) == model.free.shape
    assert model.distance.dtype == np.float32 and model.free.dtype == bool
    np.testing.assert_allclose(model.origin, -model.size / 2)


def test_distance_field_matches_brute_force(small):
    model, pts = small
    c = _centres(model)
    true = np.linalg.norm(c[:, None, :] - pts[None, :, :], axis=2).min(axis=1)
    got = model.distance.ravel().astype(float)
    # everywhere: grid distance within half a cell diagonal of the truth
    assert np.max(np.abs(got - true)) <= RES * np.sqrt(3) / 2 + 1e-6
    # `free` is exact at cell centres: it does not depend on where points sit inside their cells
    np.testing.assert_array_equal(model.free.ravel(), got > R)
    np.testing.assert_array_equal(model.free.ravel(), true > R)


def test_free_points_keep_clearance_on_a_real_map():
    rng = np.random.default_rng(0)
    pts = maps.pillars(rng, 25)
    model = CollisionModel.build(pts, (12.5, 12.5, 5.0), RES, R)
    q = rng.uniform(-model.size / 2, model.size / 2, size=(20000, 3))
    d = cKDTree(pts).query(q)[0]
    free = model.points_free(q)
    assert 0.3 < free.mean() < 0.99
    assert d[free].min() >= R - RES * np.sqrt(3) / 2  # point vs its cell centre
    assert d[~free].max() <= R + RES * np.sqrt(3) / 2
    np.testing.assert_allclose(model.clearance(q), model.distance.ravel()[model._cells(q)[0]])


def test_box_boundary_is_free_but_outside_is_not():
    size = (4.0, 4.0, 2.0)
    empty = CollisionModel.build(np.empty((0, 3)), size, RES, R)
    assert empty.free.all()
    corner = np.array([[1.99, 1.99, 0.99], [-2.0, -2.0, -1.0], [0.0, 0.0, 0.0]])
    assert empty.points_free(corner).all()
    outside = np.array([[2.01, 0.0, 0.0], [0.0, -2.05, 0.0], [0.0, 0.0, 1.2]])
    assert not empty.points_free(outside).any()
    assert (empty.clearance(outside) == 0).all()
    # an obstacle next to a face inflates only its own neighbourhood, the face itself is no obstacle
    one = CollisionModel.build(np.array([[1.95, 0.0, 0.0]]), size, RES, R)
    assert not one.points_free(np.array([[1.9, 0.0, 0.0]]))[0]
    assert one.points_free(np.array([[1.95, 1.0, 0.0], [-1.95, 0.0, 0.0]])).all()


def test_points_just_outside_the_box_inflate_into_it():
    model = CollisionModel.build(np.array([[2.1, 0.0, 0.0]]), (4.0, 4.0, 2.0), RES, R)
    assert not model.points_free(np.array([[1.95, 0.0, 0.0]]))[0]
    assert model.points_free(np.array([[1.6, 0.0, 0.0]]))[0]


def test_segments_through_an_obstacle_are_not_free():
    pts = maps.wall_with_door(door_width=1.2)
    model = CollisionModel.build(pts, (12.5, 12.5, 5.0), RES, R)
    a = np.array([[-3.0, 3.0, 0.0], [-3.0, 0.0, -1.5], [-3.0, 3.0, 0.0], [-0.3, -5.0, 0.0]])
    b = np.array([[3.0, 3.0, 0.0], [3.0, 0.0, -1.5], [-3.0, -3.0, 0.0], [-0.3, 5.0, 0.0]])
    got = model.segments_free(a, b, 0.05)
    # through the wall / through the door / along the wall on one side / 0.2 m from the wall face
    np.testing.assert_array_equal(got, [False, True, True, False])
    assert model.segments_free(np.empty((0, 3)), np.empty((0, 3)), 0.05).shape == (0,)


def test_segments_free_equals_dense_point_checks():
    rng = np.random.default_rng(5)
    model = CollisionModel.build(maps.pillars(rng, 30), (12.5, 12.5, 5.0), RES, R)
    a = rng.uniform(-6, 6, size=(300, 3)) * [1, 1, 0.4]
    b = a + rng.normal(0, 1.5, size=a.shape)
    step = 0.05
    got = model.segments_free(a, b, step)
    want = []
    for p, q in zip(a, b):
        n = max(int(np.ceil(np.linalg.norm(q - p) / step)) + 1, 2)
        t = np.arange(n)[:, None] / (n - 1)
        want.append(model.points_free(p + t * (q - p)).all())
    np.testing.assert_array_equal(got, want)
    assert 0 < got.sum() < len(got)


def test_scalar_lookup_agrees_with_vectorized():
    rng = np.random.default_rng(6)
    model = CollisionModel.build(maps.forest(rng, 0.1), (12.5, 12.5, 5.0), RES, R)
    q = rng.uniform(-6.4, 6.4, size=(5000, 3)) * [1, 1, 0.42]
    vec = model.points_free(q)
    sca = np.array([model.point_free(*p) for p in q])
    np.testing.assert_array_equal(vec, sca)


def test_free_fraction_bound_is_an_upper_bound_and_tight_enough_to_reject():
    """The tiles stage rejects "too_little_free_space" attempts from `free_fraction_bound` without the
    distance field: on clutter, on unknown space (blobs and a box-shaped hole of observed space) and at
    other radii / resolutions the bound is never below the exact free fraction, and it is within a few
    per cent of it, so crowded or mostly unobserved tiles are refused at a fraction of the cost."""
    from allocgen.pipeline.collision import _ball_boxes, free_fraction_bound

    # the boxes cover exactly the ball's offsets
    for radius in (0.0, 1.0, 2.134, 2.99999, 3.0, 4.5):
        radius2 = radius * radius
        o = np.arange(-5, 6)
        ball = (o[:, None, None] ** 2 + o[None, :, None] ** 2 + o[None, None, :] ** 2) <= radius2
        cover = np.zeros_like(ball)
        for i, j, k in _ball_boxes(radius2):
            cover[5 - i:6 + i, 5 - j:6 + j, 5 - k:6 + k] = True
        assert np.array_equal(cover, ball), radius
    rng = np.random.default_rng(8)
    size = np.array([4.0, 3.0, 2.0])
    for res, r in ((0.1, 0.3), (0.1, 0.45), (0.2, 0.3), (0.1, 0.05)):
        shape = tuple(np.maximum(np.ceil(size / res - 1e-9).astype(int), 1))
        for case in range(4):
            pts = maps.pillars(rng, 30)[:, :3] * (size / 12.5) if case % 2 else rng.uniform(-size / 2, size / 2, (300, 3))
            unknown = None
            if case >= 2:  # unobserved blobs plus everything outside an observed box
                unknown = rng.uniform(size=shape) < 0.02
                unknown[:, :, : shape[2] // 4] = True
            model = CollisionModel.build(pts, size, res, r, unknown)
            bound = free_fraction_bound(pts, size, res, r, unknown)
            exact = float(model.free.mean())
            assert bound >= exact, (res, r, case, bound, exact)
    # mostly unobserved, as scanned tiles are: the bound comes within a few per cent
    shape = (40, 30, 20)
    unknown = np.zeros(shape, bool)
    unknown[:, :, :3] = unknown[:, :, 17:] = unknown[:8] = True
    pts = np.zeros((0, 3))  # (isolated points are the loose part: a ball of r - res*sqrt(3)/2 instead of r)
    bound = free_fraction_bound(pts, size, 0.1, 0.3, unknown)
    exact = float(CollisionModel.build(pts, size, 0.1, 0.3, unknown).free.mean())
    assert exact <= bound < exact + 0.03, (bound, exact)


def test_unknown_cells_are_never_free_even_below_the_exact_band():
    """With safety_radius below the exact-distance band (res*sqrt(3)/2), an unknown cell's grid distance 0
    fell in the band and its exact distance to the nearest boundary centre (one cell away) exceeded the
    radius: interior unknown cells came out free. They never are."""
    size = np.array([2.0, 2.0, 2.0])
    unknown = np.zeros((20, 20, 20), bool)
    unknown[5:15, 5:15, 5:15] = True
    for r in (0.05, 0.08, 0.3):
        model = CollisionModel.build(np.zeros((0, 3)), size, RES, r, unknown)
        assert not model.free[unknown].any(), r
        assert model.free[0, 0, 0]


@pytest.mark.parametrize("shape, density", [((1, 1, 1), 1.0), ((30, 20, 15), 0.5), ((40, 30, 20), 0.3),
                                            ((25, 25, 25), 0.7), ((60, 50, 20), 0.0), ((64, 64, 32), 0.32)])
def test_components_and_boxes_are_scipys(shape, density):
    """The free-space components (queries' reachability, tiles' fragmentation check) are scipy.ndimage.label's,
    numbered alike (the largest component's tie-break and every start/goal's component depend on it), and each
    component's box spans find_objects' slices; near the percolation density too, where components are largest."""
    from scipy import ndimage

    from allocgen.pipeline.collision import connected_components, label_box

    rng = np.random.default_rng(int(density * 100) + shape[0])
    for _ in range(3):
        free = rng.random(shape) < density
        want, n_want = ndimage.label(free)
        got, n_got = connected_components(free)
        assert n_got == n_want and got.dtype == want.dtype and np.array_equal(got, want)
        for label, box in list(enumerate(ndimage.find_objects(want), 1))[:50]:
            assert label_box(got, label).tolist() == [s.stop - s.start for s in box]
    assert label_box(got, n_got + 1).tolist() == [0, 0, 0]

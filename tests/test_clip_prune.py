"""`polytope.clip_prune` (the corridors' compiled pruning) against scipy's Qhull `prune` (dual convex hull).

Same kept faces in the same order, and vertices that are the polytope's (matched to Qhull's half-space
intersection), on corridor-like polytopes from the real inflation and on degenerate inputs: duplicate and
coplanar rows, a plane through a vertex, nearly parallel planes, near-duplicates within the tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest

import maps
from allocgen.pipeline import polytope as P
from allocgen.pipeline.config import CorridorConfig, TileConfig
from allocgen.pipeline.corridors import (
    _EVERYWHERE,
    CELL_POINTS,
    SEED_MARGIN,
    _bucket,
    _local_points,
    local_box,
)
from test_corridor_kernels import _greedy_planes

SIZE = np.array(TileConfig().size)
NO_EXTENT = np.empty((0, 3))  # no block centres among the points (their extents)
RS = TileConfig().safety_radius


def outer(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A start box strictly around a polytope whose first six rows are an axis-aligned box (box_hpoly order)."""
    return np.array([-h[1, 3], -h[3, 3], -h[5, 3]]) - 1.0, np.array([h[0, 3], h[2, 3], h[4, 3]]) + 1.0


def same_vertex_set(v: np.ndarray, w: np.ndarray, tol: float = 1e-9) -> bool:
    """Every point of v is within tol of one of w and back (duplicates allowed)."""
    d = np.linalg.norm(v[:, None, :] - w[None, :, :], axis=2)
    return bool(d.min(axis=1).max() <= tol and d.min(axis=0).max() <= tol)


def check_against_qhull(h: np.ndarray, interior: np.ndarray) -> np.ndarray:
    pruned, verts = P.clip_prune(h, *outer(h))
    ref, ref_verts = P.prune(h, interior)
    np.testing.assert_array_equal(pruned, ref)  # the same rows, bit for bit, in the same order
    assert same_vertex_set(verts, ref_verts)
    assert len(verts) == len(np.unique(verts, axis=0))
    assert P.max_violation(h, verts).max() <= 1e-9  # vertices of the pruned set lie in the full one
    return pruned


def inflation_polytopes(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(box + greedy planes, the seed midpoint) of the segment-metric pass on pillar maps: what inflate prunes."""
    rng = np.random.default_rng(seed)
    out = []
    points = maps.pillars(rng, 30)
    grid = _bucket(points, np.full(len(points), -1), *_EVERYWHERE, CELL_POINTS)
    cfg = CorridorConfig()
    while len(out) < n:
        a = rng.uniform(-4, 4, 3) * [1, 1, 0.3]
        b = a + rng.normal(size=3) * 0.8
        lo, hi = local_box(cfg, SIZE, a, b)
        q, rank, dist, shift, seg, groups, by_box, _, _ = _local_points(*grid, lo, hi, lo - RS, hi + RS, RS, a, b,
                                                                          SEED_MARGIN, NO_EXTENT)
        if len(q) == 0 or dist.min() < RS + SEED_MARGIN:
            continue
        box = P.box_hpoly(lo, hi)
        planes, _ = _greedy_planes(q, rank, seg, groups, by_box, shift, dist, a, b, 0.5 * (a + b), np.eye(3),
                                   False, 6, SEED_MARGIN)
        out.append((np.vstack([box, planes]), 0.5 * (a + b)))
    return out


def test_same_faces_as_qhull_on_inflation_polytopes() -> None:
    dropped = 0
    for h, mid in inflation_polytopes(40, seed=1):
        dropped += len(h) - len(check_against_qhull(h, mid))
    assert dropped > 0  # the set exercises actual pruning


def test_same_faces_as_qhull_on_random_cut_boxes() -> None:
    rng = np.random.default_rng(7)
    for _ in range(60):
        box = P.box_hpoly(-rng.uniform(0.5, 3, 3), rng.uniform(0.5, 3, 3))
        n = rng.normal(size=(int(rng.integers(1, 60)), 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        h = np.vstack([box, np.hstack([n, rng.uniform(0.2, 2.0, (len(n), 1))])])
        check_against_qhull(h, np.zeros(3))


def test_degenerate_rows() -> None:
    box = P.box_hpoly(-np.ones(3), np.ones(3))
    c = np.ones(3) / np.sqrt(3)
    cut = np.array([[*c, 0.9 * np.sqrt(3)]])  # cuts the corner (1, 1, 1)
    # a duplicate row and a row equal to a box face: the first copy stays, the polytope is the same
    h = np.vstack([box, cut, cut, box[2:3]])
    pruned, verts = P.clip_prune(h, *outer(h))
    np.testing.assert_array_equal(pruned, np.vstack([box, cut]))
    assert same_vertex_set(verts, P.prune(np.vstack([box, cut]), np.zeros(3))[1])
    # a plane through a vertex only (touches the corner): redundant, and the box's 8 vertices are exact
    h = np.vstack([box, [[*c, np.sqrt(3)]]])
    pruned, verts = P.clip_prune(h, *outer(h))
    np.testing.assert_array_equal(pruned, box)
    assert same_vertex_set(verts, np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T, 0.0)
    # a plane through a vertex that cuts: the vertex stays and lies on it
    n = np.array([1.0, 1.0, -1.0]) / np.sqrt(3)
    h = np.vstack([box, [[*n, n @ np.ones(3)]]])
    pruned = check_against_qhull(h, np.zeros(3))
    assert len(pruned) == 7
    # a plane through two opposite edges (x + y <= 0): the +x and +y faces go entirely
    n = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    h = np.vstack([box, [[*n, 0.0]]])
    assert len(check_against_qhull(h, -0.5 * np.ones(3))) == 5


def test_nearly_parallel_and_near_duplicate_planes() -> None:
    box = P.box_hpoly(-np.ones(3), np.ones(3))
    for angle in (1e-3, 1e-6, 1e-8):
        # two planes through the line x = 0.5, y = 0, tilted by `angle` about z: both keep a face
        n2 = np.array([np.cos(angle), np.sin(angle), 0.0])
        h = np.vstack([box, [[1.0, 0.0, 0.0, 0.5]], [[*n2, 0.5 * n2[0]]]])
        pruned, verts = P.clip_prune(h, *outer(h))
        assert len(pruned) == 7  # the +x face goes
        assert P.max_violation(h, verts).max() <= 1e-9
        assert same_vertex_set(verts, P.vertices(h, np.zeros(3)), 1e-7)
        if angle >= 1e-6:
            check_against_qhull(h, np.zeros(3))
    # a copy shifted by less than the tolerance: the first stays alone, the second cuts nothing off
    h = np.vstack([box, [[1.0, 0.0, 0.0, 0.5]], [[1.0, 0.0, 0.0, 0.5 - 1e-12]]])
    pruned, verts = P.clip_prune(h, *outer(h))
    assert len(pruned) == 6 and P.max_violation(h, verts).max() <= 1e-9  # the +x face goes too
    # shifted by more: the second replaces the first
    h = np.vstack([box, [[1.0, 0.0, 0.0, 0.5]], [[1.0, 0.0, 0.0, 0.5 - 1e-6]]])
    pruned = check_against_qhull(h, np.zeros(3))
    assert len(pruned) == 6
    np.testing.assert_array_equal(pruned[-1], h[-1])


def test_unbounded_or_empty_is_an_error() -> None:
    box = P.box_hpoly(-np.ones(3), np.ones(3))
    with pytest.raises(ValueError):  # no face bounds +x inside the start box
        P.clip_prune(box[1:], -2 * np.ones(3), 2 * np.ones(3))
    with pytest.raises(ValueError):  # empty: x <= -2 inside the box
        h = np.vstack([box, [[1.0, 0.0, 0.0, -2.0]]])
        P.clip_prune(h, *outer(h))

"""queries stage: every drawn pair satisfies all constraints; rejects are counted; nonrest limits."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import ndimage

import maps
from allocgen.pipeline.collision import CollisionModel
from allocgen.pipeline.config import QueryConfig
from allocgen.pipeline.queries import sample_queries
from allocgen.pipeline.rng import stream

SIZE = (12.5, 12.5, 5.0)
V_MAX, A_MAX = 4.0, 6.0


def _model(points: np.ndarray) -> CollisionModel:
    return CollisionModel.build(points, SIZE, 0.1, 0.3)


@pytest.fixture(scope="module")
def models() -> dict[str, CollisionModel]:
    rng = np.random.default_rng(11)
    return {
        "sparse": _model(maps.pillars(rng, 5)),
        "dense": _model(maps.pillars(rng, 45)),
        "forest": _model(maps.forest(rng, 0.15)),
    }


def _check_constraints(model: CollisionModel, cfg: QueryConfig, queries, rejects, kappa: int) -> None:
    assert len(queries) + len(rejects) == cfg.per_tile
    assert sorted([q.index for q in queries] + [r.query for r in rejects]) == list(range(cfg.per_tile))
    labels, _ = ndimage.label(model.free)
    half = model.size / 2
    min_d = cfg.min_distance if cfg.min_distance is not None else 0.5 * np.hypot(*model.size[:2])
    for q in queries:
        assert q.start.shape == (3, kappa) and q.goal.shape == (3, kappa)
        s, g = q.start[:, 0], q.goal[:, 0]
        assert model.points_free(np.stack([s, g])).all()
        # the documented clearance, exactly: farther than the safety radius from every obstacle point
        if len(model.obstacles):
            d = np.linalg.norm(model.obstacles[None, :, :] - np.stack([s, g])[:, None, :], axis=2).min(axis=1)
            assert np.all(d > model.safety_radius), f"start/goal {d.min():.3f} m from an obstacle point"
        assert np.all(np.abs(s) <= half - cfg.margin) and np.all(np.abs(g) <= half - cfg.margin)
        assert np.linalg.norm(g - s) >= min_d
        cs = labels.ravel()[model._cells(s[None])[0][0]]
        cg = labels.ravel()[model._cells(g[None])[0][0]]
        assert cs == cg != 0
        assert np.all(q.goal[:, 1:] == 0)
        if cfg.boundary == "rest":
            assert np.all(q.start[:, 1:] == 0)


@pytest.mark.parametrize("name", ["sparse", "dense", "forest"])
@pytest.mark.parametrize("seed", [0, 1])
def test_queries_satisfy_all_constraints(models, name, seed):
    cfg = QueryConfig(per_tile=40)
    queries, rejects = sample_queries(cfg, models[name], 3, V_MAX, A_MAX, stream(seed, name, "queries"), tile=2)
    assert len(queries) >= 35  # these maps have plenty of free space
    assert all(r.tile == 2 and r.stage == "queries" and r.reason.startswith("no_free_pair: ") for r in rejects)
    _check_constraints(models[name], cfg, queries, rejects, 3)
    starts = np.array([q.start[:, 0] for q in queries])
    assert len(np.unique(starts.round(6), axis=0)) == len(queries)  # independent draws


def test_min_distance_and_margin_are_honoured(models):
    cfg = QueryConfig(per_tile=30, min_distance=3.0, margin=1.5)
    queries, rejects = sample_queries(cfg, models["sparse"], 4, V_MAX, A_MAX, stream(3, "q"), tile=0)
    _check_constraints(models["sparse"], cfg, queries, rejects, 4)
    d = [np.linalg.norm(q.goal[:, 0] - q.start[:, 0]) for q in queries]
    assert min(d) < 8.0  # min_distance 3 m allows pairs shorter than the default (8.8 m)


def test_deterministic_for_a_seed(models):
    cfg = QueryConfig(per_tile=10, boundary="nonrest")
    a, _ = sample_queries(cfg, models["dense"], 3, V_MAX, A_MAX, stream(5, "t", "queries"), tile=0)
    b, _ = sample_queries(cfg, models["dense"], 3, V_MAX, A_MAX, stream(5, "t", "queries"), tile=0)
    c, _ = sample_queries(cfg, models["dense"], 3, V_MAX, A_MAX, stream(6, "t", "queries"), tile=0)
    assert all(np.array_equal(x.start, y.start) and np.array_equal(x.goal, y.goal) for x, y in zip(a, b))
    assert not np.array_equal(a[0].start, c[0].start)


def test_pairs_stay_in_one_component_behind_a_sealed_wall():
    model = _model(maps.wall_with_door(door_width=0.0))  # no door: two sealed halves
    cfg = QueryConfig(per_tile=30, min_distance=4.0)
    queries, rejects = sample_queries(cfg, model, 3, V_MAX, A_MAX, stream(1, "wall"), tile=0)
    assert len(queries) > 20
    _check_constraints(model, cfg, queries, rejects, 3)
    assert all(np.sign(q.start[0, 0]) == np.sign(q.goal[0, 0]) for q in queries)


def test_pairs_only_across_a_sealed_wall_are_rejected():
    # no door; ends on one side are at most 13.3 m apart, so 13.5 m needs a pair across the wall:
    # free and far enough, but in different components
    model = _model(maps.wall_with_door(door_width=0.0))
    cfg = QueryConfig(per_tile=5, min_distance=13.5, max_attempts=400)
    queries, rejects = sample_queries(cfg, model, 3, V_MAX, A_MAX, stream(0, "x"), tile=7)
    assert queries == []
    want = [(7, i, "queries", "no_free_pair") for i in range(5)]
    assert [(r.tile, r.query, r.stage, r.reason.split(":")[0]) for r in rejects] == want


def test_tile_without_free_space_gives_counted_rejects():
    g = np.arange(-6.25, 6.26, 0.4)
    gz = np.arange(-2.5, 2.51, 0.4)
    model = _model(np.stack(np.meshgrid(g, g, gz, indexing="ij"), axis=-1).reshape(-1, 3))
    cfg = QueryConfig(per_tile=3, max_attempts=20)
    queries, rejects = sample_queries(cfg, model, 3, V_MAX, A_MAX, stream(0, "y"), tile=1)
    assert queries == [] and [r.reason.split(":")[0] for r in rejects] == ["no_free_pair"] * 3


@pytest.mark.parametrize("kappa", [3, 4])
def test_nonrest_states_within_limits_and_toward_goal(models, kappa):
    cfg = QueryConfig(per_tile=40, boundary="nonrest")
    model = models["dense"]
    queries, rejects = sample_queries(cfg, model, kappa, V_MAX, A_MAX, stream(9, "nonrest"), tile=0)
    _check_constraints(model, cfg, queries, rejects, kappa)
    moving = 0
    for q in queries:
        v, a = q.start[:, 1], q.start[:, 2]
        assert np.linalg.norm(v) <= V_MAX / 2 + 1e-9 and np.linalg.norm(a) <= A_MAX / 2 + 1e-9
        assert v @ (q.goal[:, 0] - q.start[:, 0]) >= 0
        if kappa == 4:
            assert np.all(q.start[:, 3] == 0)
        if np.linalg.norm(v) > 0:
            moving += 1
            # the braking segment ahead of the start is free
            s = q.start[:, 0]
            ahead = s + v / np.linalg.norm(v) * (v @ v / A_MAX + model.safety_radius)
            assert model.segments_free(s[None], ahead[None], 0.05)[0]
    assert moving >= 0.8 * len(queries)
    speeds = [np.linalg.norm(q.start[:, 1]) for q in queries]
    assert max(speeds) > 0.5 * V_MAX / 2  # not all trivially slow


def test_bad_boundary_is_an_error(models):
    with pytest.raises(ValueError, match="boundary"):
        sample_queries(replace(QueryConfig(), boundary="fast"), models["sparse"], 3, V_MAX, A_MAX, stream(0), 0)

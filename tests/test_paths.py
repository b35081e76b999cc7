"""paths stage: real OMPL Informed RRT*; paths are free (checked against the raw points), deterministic,
go through narrow gaps, and impossible queries give a reason. No OMPL/nanobind noise reaches stderr."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

import maps
from allocgen.pipeline.collision import CollisionModel
from allocgen.pipeline.config import PathConfig, QueryConfig
from allocgen.pipeline.paths import CheckCounter, densify, path_free, plan_path, shortcut
from allocgen.pipeline.queries import sample_queries
from allocgen.pipeline.records import Query
from allocgen.pipeline.rng import stream

SIZE = (12.5, 12.5, 5.0)
RES, R = 0.1, 0.3
ROOT = Path(__file__).resolve().parents[1]


def _model(points: np.ndarray) -> CollisionModel:
    return CollisionModel.build(points, SIZE, RES, R)


def _query(start, goal, index: int = 0) -> Query:
    s = np.zeros((3, 3))
    g = np.zeros((3, 3))
    s[:, 0], g[:, 0] = start, goal
    return Query(index, s, g)


def assert_clear_of_points(path: np.ndarray, points: np.ndarray, step: float = 0.01) -> None:
    """Independent check: every point along the path keeps safety_radius - resolution from every obstacle point."""
    dense = densify(path, step)
    d = cKDTree(points).query(dense)[0]
    assert d.min() >= R - RES, f"path passes {d.min():.3f} m from an obstacle point"


@pytest.fixture(scope="module")
def pillar_world():
    pts = maps.pillars(np.random.default_rng(21), 30)
    model = _model(pts)
    queries, _ = sample_queries(QueryConfig(per_tile=8), model, 3, 4.0, 6.0, stream(21, "q"), tile=0)
    return pts, model, queries


def test_paths_are_free_and_connect_start_to_goal(pillar_world):
    pts, model, queries = pillar_world
    found = 0
    for q in queries:
        path = plan_path(PathConfig(), model, q, stream(1, q.index, "paths"))
        if isinstance(path, str):
            continue
        found += 1
        assert path.ndim == 2 and path.shape[1] == 3 and len(path) >= 2
        np.testing.assert_array_equal(path[0], q.start[:, 0])
        np.testing.assert_array_equal(path[-1], q.goal[:, 0])
        assert path_free(model, path, RES / 4)
        assert_clear_of_points(path, pts)
    assert found >= len(queries) - 1


def test_same_seed_same_path(pillar_world):
    _, model, queries = pillar_world
    cfg = replace(PathConfig(), refine_iterations=100)
    q = next(q for q in queries if not model.segments_free(q.start[None, :, 0], q.goal[None, :, 0], 0.025)[0])
    a = plan_path(cfg, model, q, stream(4, "p"))
    other = plan_path(cfg, model, queries[0], stream(5, "p"))  # planning in between must not matter
    b = plan_path(cfg, model, q, stream(4, "p"))
    c = plan_path(replace(cfg, simplify=False), model, q, stream(4, "p"))
    d = plan_path(replace(cfg, simplify=False), model, q, stream(9, "p"))
    assert not isinstance(a, str) and not isinstance(other, str)
    np.testing.assert_array_equal(a, b)
    assert len(c) > 2 and len(c) >= len(a)
    assert not (len(c) == len(d) and np.array_equal(c, d))  # the seed does drive the planner


def test_straight_line_when_free():
    model = _model(maps.pillars(np.random.default_rng(0), 0))
    path = plan_path(PathConfig(), model, _query([-5, -5, -1], [5, 5, 1]), stream(0))
    np.testing.assert_array_equal(path, [[-5, -5, -1], [5, 5, 1]])


def test_dense_forest():
    pts = maps.forest(np.random.default_rng(8), 0.2)
    model = _model(pts)
    assert model.free_fraction < 0.9
    queries, _ = sample_queries(QueryConfig(per_tile=5), model, 3, 4.0, 6.0, stream(8, "q"), tile=0)
    results = [plan_path(PathConfig(), model, q, stream(8, q.index)) for q in queries]
    paths = [p for p in results if not isinstance(p, str)]
    assert len(paths) >= 4
    for p in paths:
        assert_clear_of_points(p, pts)
    assert any(len(p) > 2 for p in paths)  # trunks are in the way


def test_narrow_gap_goes_through_the_door():
    door = 1.2
    pts = maps.wall_with_door(door_width=door, door_height=2.5)
    model = _model(pts)
    path = plan_path(PathConfig(), model, _query([-4.0, 4.0, 1.5], [4.0, -4.0, 1.5]), stream(3))
    assert not isinstance(path, str), path
    assert_clear_of_points(path, pts)
    dense = densify(path, 0.01)
    crossing = dense[np.argmin(np.abs(dense[:, 0]))]
    assert abs(crossing[0]) < 0.05
    assert abs(crossing[1]) < door / 2 - R + 0.05 and crossing[2] < -2.5 + 2.5 - R + 0.05
    # and the shortcut pulled it taut: not much longer than the route over the door's corner
    length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
    via = np.array([0.0, 0.0, -0.3])
    assert length < 1.3 * (np.linalg.norm(via - [-4, 4, 1.5]) + np.linalg.norm([4, -4, 1.5] - via))


def test_impossible_queries_give_reasons():
    goal = np.array([3.0, 0.0, 0.0])
    pts = np.concatenate([maps.pillars(np.random.default_rng(2), 3), maps.enclosure(goal, 0.8)])
    model = _model(pts)
    assert model.points_free(goal[None])[0]
    cfg = replace(PathConfig(), max_iterations=300)
    c = CheckCounter()
    assert plan_path(cfg, model, _query([-4, 0, 0], goal), stream(0), counter=c).startswith("no_path: ")
    assert c.iterations >= 300 and c.motions > 0
    assert plan_path(cfg, model, _query(goal + [0.8, 0, 0], [-4, 0, 0]), stream(0)) == "start_in_collision"
    assert plan_path(cfg, model, _query([-4, 0, 0], [0, 0, 9.0]), stream(0)) == "goal_in_collision"
    with pytest.raises(ValueError, match="planner"):
        plan_path(replace(cfg, planner="PRM"), model, _query([-4, 0, 0], goal), stream(0))


def test_shortcut_never_longer_and_stays_free(pillar_world):
    pts, model, queries = pillar_world
    q = queries[1]
    raw = plan_path(replace(PathConfig(), simplify=False, refine_iterations=50), model, q, stream(2))
    assert not isinstance(raw, str)
    short = shortcut(model, raw, RES / 4)
    length = lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).sum()  # noqa: E731
    assert length(short) <= length(raw) + 1e-9
    assert path_free(model, short, RES / 4)
    assert_clear_of_points(short, pts)


def test_no_terminal_noise_from_ompl_or_nanobind():
    script = textwrap.dedent(
        """
        import numpy as np
        from dataclasses import replace
        from allocgen.pipeline.collision import CollisionModel
        from allocgen.pipeline.config import PathConfig
        from allocgen.pipeline.paths import plan_path
        from allocgen.pipeline.records import Query
        from allocgen.pipeline.rng import stream
        from tests import maps
        pts = np.concatenate([maps.wall_with_door(), maps.enclosure([3.0, 3.0, 0.0], 0.8)])
        model = CollisionModel.build(pts, (12.5, 12.5, 5.0), 0.1, 0.3)
        def q(s, g):
            a = np.zeros((3, 3)); b = np.zeros((3, 3)); a[:, 0] = s; b[:, 0] = g
            return Query(0, a, b)
        cfg = replace(PathConfig(), max_iterations=300)
        r1 = plan_path(PathConfig(), model, q([-4, 4, 1], [4, -4, 1]), stream(0))
        r2 = plan_path(cfg, model, q([-4, 4, 1], [3, 3, 0]), stream(1))
        print(type(r1).__name__, r2)
        """
    )
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout == "ndarray no_path: no exact solution in 300 planner iterations (path.max_iterations 300)\n"
    assert out.stderr == ""


def test_threads_do_not_break_determinism(pillar_world):
    from concurrent.futures import ThreadPoolExecutor

    _, model, queries = pillar_world
    cfg = replace(PathConfig(), refine_iterations=50)
    jobs = [(q, stream(7, q.index)) for q in queries[:4]] * 2

    def plan(job):
        q, rng_state = job
        rng = np.random.Generator(np.random.PCG64())
        rng.bit_generator.state = rng_state
        return plan_path(cfg, model, q, rng)

    states = [(q, r.bit_generator.state) for q, r in jobs]
    sequential = [plan(j) for j in states]
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # force thread switches inside the planner's Python callbacks
    try:
        with ThreadPoolExecutor(max_workers=3) as pool:
            threaded = list(pool.map(plan, states))
    finally:
        sys.setswitchinterval(old)
    for a, b in zip(sequential, threaded):
        assert type(a) is type(b)
        if not isinstance(a, str):
            np.testing.assert_array_equal(a, b)


def test_compiled_path_check_equals_segments_free(pillar_world):
    """path_free (the straight-line, shortcut and final checks of every plan) is compiled: it decides every
    polyline exactly like the vectorized CollisionModel.segments_free, near obstacles and at the box faces too."""
    from allocgen.pipeline.paths import path_free

    _, model, _ = pillar_world
    rng = np.random.default_rng(21)
    half = model.size / 2
    got, want = [], []
    for _ in range(600):
        n = int(rng.integers(2, 7))
        p = rng.uniform(-half * 1.02, half * 1.02, size=(1, 3)) + np.cumsum(rng.normal(0, 0.8, size=(n, 3)), axis=0)
        if rng.random() < 0.3:
            p = np.clip(p, -half, half)  # on the faces
        for step in (RES / 4, 0.3):
            got.append(path_free(model, p, step))
            want.append(bool(model.segments_free(p[:-1], p[1:], step).all()))
    assert got == want and 0.2 < np.mean(want) < 0.8


def test_planner_motion_check_equals_segments_free(pillar_world):
    """The planner's scalar check (with open-space skipping) decides exactly like the vectorized one."""
    from allocgen.pipeline.paths import _motion_checker

    _, model, _ = pillar_world
    rng = np.random.default_rng(12)
    half = model.size / 2
    a = rng.uniform(-half, half, size=(3000, 3))
    b = np.clip(a + rng.normal(0, 1.5, size=a.shape), -half, half)
    a = a[model.points_free(a)]
    b = b[: len(a)]
    step = RES / 4
    c = CheckCounter()
    check = _motion_checker(model, step, c)
    got = np.array([check(*p, *q) for p, q in zip(a.tolist(), b.tolist())])
    want = model.segments_free(a, b, step)
    np.testing.assert_array_equal(got, want)
    assert 0.2 < want.mean() < 0.95
    samples = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / step) + 1, 2)
    assert c.points < 0.5 * samples.sum()  # skipping saves most samples (tested on free and blocked motions)

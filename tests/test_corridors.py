"""The corridors stage and the polytope utilities: every guarantee of cover_path checked independently.

Independent checks use scipy's HiGHS LP (Chebyshev radius of overlaps), Qhull (vertices) and an
exact point-to-polytope distance (SLSQP projection) where the face certificate is not enough.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial import cKDTree

import maps
from allocgen.pipeline import polytope as P
from allocgen.pipeline.collision import CollisionModel
from allocgen.pipeline.config import CorridorConfig, PathConfig, QueryConfig, TileConfig
from allocgen.pipeline.corridors import SEED_MARGIN, cover_path, inflate, local_box, seed_segments
from allocgen.pipeline.paths import plan_path
from allocgen.pipeline.queries import sample_queries
from allocgen.pipeline.records import Corridor
from allocgen.pipeline.rng import stream

SIZE = np.array(TileConfig().size)
RS = TileConfig().safety_radius
CFG = CorridorConfig()


def densify(path: np.ndarray, step: float = 0.02) -> np.ndarray:
    out = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        out.append(a + (b - a) * np.linspace(0, 1, n + 1)[1:, None])
    return np.vstack([np.atleast_2d(o) for o in out])


def polyline_clearance(path: np.ndarray, obstacles: np.ndarray) -> float:
    """Exact distance from the obstacle points to the polyline (point-to-segment, no sampling)."""
    if not len(obstacles):
        return np.inf
    best = np.inf
    for a, b in zip(path[:-1], path[1:]):
        d = b - a
        t = np.clip((obstacles - a) @ d / max(d @ d, 1e-18), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(obstacles - (a + t[:, None] * d), axis=1).min()))
    return best


def _vertices(h: np.ndarray) -> np.ndarray:
    """Vertices of {x : n.x <= b} by qhull's halfspace intersection around an LP interior point (scipy only)."""
    from scipy.optimize import linprog
    from scipy.spatial import HalfspaceIntersection

    A, b = h[:, :3], h[:, 3]
    lp = linprog([0, 0, 0, -1], A_ub=np.hstack([A, np.linalg.norm(A, axis=1)[:, None]]), b_ub=b,
                 bounds=[(None, None)] * 3 + [(0, None)])
    assert lp.status == 0 and lp.x[3] > 0
    return HalfspaceIntersection(np.hstack([A, -b[:, None]]), lp.x[:3]).intersections


def exact_distance(h: np.ndarray, p: np.ndarray, verts: np.ndarray | None = None) -> float:
    """Euclidean distance from p to the polytope {x : n.x <= b} (0 inside), in closed form.

    The nearest point lies in the relative interior of a face, an edge or at a vertex, where it is the
    orthogonal projection of p onto that face's plane, that edge's line, or the vertex itself: every such
    projection that lies in the polytope is a candidate, and the nearest candidate is the answer.
    """
    A, b = h[:, :3], h[:, 3]
    if np.all(A @ p <= b):
        return 0.0
    verts = _vertices(h) if verts is None else verts
    cands = [p - (A @ p - b)[:, None] * A, verts]  # face projections (unit normals), vertices
    i, j = np.triu_indices(len(h), 1)
    n1, n2, b1, b2 = A[i], A[j], b[i], b[j]
    d = np.cross(n1, n2)
    dd = np.einsum("ij,ij->i", d, d)
    ok = dd > 1e-12  # parallel faces meet in no line
    n1, n2, b1, b2, d, dd = n1[ok], n2[ok], b1[ok], b2[ok], d[ok], dd[ok]
    c = np.einsum("ij,ij->i", n1, n2)
    x0 = ((b1 - b2 * c)[:, None] * n1 + (b2 - b1 * c)[:, None] * n2) / dd[:, None]  # on both planes
    u = d / np.sqrt(dd)[:, None]
    cands.append(x0 + np.einsum("ij,ij->i", p - x0, u)[:, None] * u)  # projection onto the edge line
    x = np.vstack(cands)
    inside = np.all(x @ A.T - b <= 1e-9, axis=1)
    assert inside.any()
    return float(np.linalg.norm(x[inside] - p, axis=1).min())


def check_obstacles_out(h: np.ndarray, obstacles: np.ndarray, radius: float) -> None:
    """No obstacle point inflated by `radius` reaches into the polytope."""
    margin = np.max(obstacles @ h[:, :3].T - h[:, 3], axis=1)
    suspects = obstacles[margin < radius - 1e-6]  # the face certificate fails: measure exactly
    verts = _vertices(h) if len(suspects) else None
    for p in suspects:
        assert exact_distance(h, p, verts) >= radius - 1e-6, "inflated obstacle inside a polytope"


def check_corridor(cfg: CorridorConfig, corr: Corridor, obstacles: np.ndarray, path: np.ndarray) -> None:
    """All guarantees of cover_path, checked without its code paths."""
    assert 1 <= corr.n_segments <= cfg.max_segments
    clearance = polyline_clearance(path, obstacles)
    # what the corridor stage states: obstacles at least min(r, path clearance - SEED_MARGIN) away, and never
    # closer than r - clearance_slack (closer paths are rejected)
    assert clearance - SEED_MARGIN >= RS - cfg.clearance_slack - 1e-9
    radius = min(RS, clearance - SEED_MARGIN)
    for h in corr.hpolys:
        assert h.ndim == 2 and h.shape[1] == 4 and 4 <= len(h) <= cfg.max_faces
        np.testing.assert_allclose(np.linalg.norm(h[:, :3], axis=1), 1.0, atol=1e-9)
        # non-redundant: dropping any face changes the polytope (a vertex set on each face)
        verts = P.vertices(h)
        on_face = np.abs(verts @ h[:, :3].T - h[:, 3]) < 1e-6
        assert np.all(on_face.sum(axis=0) >= 3), "a redundant face was kept"
        assert np.all(np.abs(verts) <= SIZE / 2 + SEED_MARGIN + 1e-6)
        if len(obstacles):
            check_obstacles_out(h, obstacles, radius)
    assert np.all(P.max_violation(corr.hpolys[0], path[0]) <= -SEED_MARGIN + 1e-6)
    assert np.all(P.max_violation(corr.hpolys[-1], path[-1]) <= -SEED_MARGIN + 1e-6)
    for h1, h2 in zip(corr.hpolys[:-1], corr.hpolys[1:]):
        assert P.chebyshev_center(np.vstack([h1, h2]))[1] >= cfg.min_overlap - 1e-6


def rrt_cases(points: np.ndarray, n: int, seed: int) -> tuple[CollisionModel, list[np.ndarray]]:
    tc = TileConfig()
    model = CollisionModel.build(points, tc.size, tc.grid_resolution, tc.safety_radius)
    queries, _ = sample_queries(replace(QueryConfig(), per_tile=n), model, 3, 4.0, 6.0, stream(seed, "q"), 0)
    paths = [plan_path(PathConfig(), model, q, stream(seed, "p", q.index)) for q in queries]
    return model, [p for p in paths if not isinstance(p, str)]


# ----------------------------------------------------------------------------- polytope utilities


def random_polytope(rng: np.random.Generator, n: int) -> np.ndarray:
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    return np.vstack([P.box_hpoly(-2 * np.ones(3), 2 * np.ones(3)), np.hstack([normals, rng.uniform(0.2, 1.5, (n, 1))])])


def test_polytope_utilities_agree_with_lp_and_qhull() -> None:
    rng = np.random.default_rng(3)
    for _ in range(30):
        h = random_polytope(rng, int(rng.integers(5, 40)))
        c_lp, r_lp = P.chebyshev_center(h)
        c_fast, r_fast = P.chebyshev_center_fast(h, rng.normal(size=3) * 3)
        assert r_lp - 1e-4 <= r_fast <= r_lp + 1e-9  # certified lower bound, within the gap
        assert np.min(h[:, 3] - h[:, :3] @ c_fast) == pytest.approx(r_fast)
        pruned, verts = P.prune(h, c_lp)
        assert len(pruned) <= len(h)
        assert P.volume(pruned) == pytest.approx(P.volume(h), rel=1e-9)
        np.testing.assert_array_less(P.max_violation(h, verts), 1e-7)  # dual-hull vertices are the polytope's
        assert len(verts) == len(np.unique(np.round(P.vertices(h), 6), axis=0))
        centre, dikin = P.analytic_center(h, c_lp)
        # the Dikin ellipsoid is inscribed: its support in every face direction stays within the face
        support = np.sqrt(np.einsum("ij,jk,ik->i", h[:, :3], np.linalg.inv(dikin), h[:, :3]))
        assert np.all(h[:, :3] @ centre + support <= h[:, 3] + 1e-9)
    # empty intersection: negative radius, and overlap() says no
    a = P.box_hpoly(np.zeros(3), np.ones(3))
    b = P.box_hpoly(np.array([1.5, 0, 0]), np.array([2.5, 1, 1]))
    assert P.chebyshev_center_fast(np.vstack([a, b]))[1] < 0 and not P.overlap(a, b, 0.0)
    assert P.overlap(a, P.box_hpoly(np.array([0.5, 0, 0]), np.array([2.5, 1, 1])), 0.249)


# ----------------------------------------------------------------------------- inflation


def test_inflate_contains_seed_and_excludes_inflated_points() -> None:
    rng = np.random.default_rng(0)
    points = maps.pillars(rng, 25)
    tree = cKDTree(points)
    done = 0
    for _ in range(40):
        a = rng.uniform(-5, 5, 3) * [1, 1, 0.4]
        b = a + rng.normal(size=3)
        seg = densify(np.array([a, b]))
        if tree.query(seg)[0].min() < RS + SEED_MARGIN or np.any(np.abs(b) > SIZE / 2 - 0.1):
            continue
        lo, hi = local_box(CFG, SIZE, a, b)
        for iterations in (1, 2, 3):
            poly = inflate(points, a, b, lo, hi, RS, iterations=iterations)
            assert not isinstance(poly, str), poly
            assert np.all(P.max_violation(poly.h, np.array([a, b])) <= -SEED_MARGIN + 1e-9)
            assert np.all(poly.vertices >= lo - 1e-9) and np.all(poly.vertices <= hi + 1e-9)
            check_obstacles_out(poly.h, points, RS)
        done += 1
    assert done >= 10


def test_seed_segments_walk_the_path() -> None:
    path = np.array([[0, 0, 0], [5.0, 0, 0], [5, 0.5, 0], [5, 0.5, 0], [5, 3.5, 0]])
    seeds = seed_segments(path, 2.0)
    lengths = [np.linalg.norm(b - a) for a, b in seeds]
    assert max(lengths) <= 2.0 + 1e-12 and sum(lengths) == pytest.approx(8.5)
    for (a0, b0), (a1, _) in zip(seeds[:-1], seeds[1:]):
        np.testing.assert_array_equal(b0, a1)


# ----------------------------------------------------------------------------- cover_path


@pytest.mark.parametrize("density", [5, 20, 40])
def test_guarantees_on_rrt_paths_over_seeds_and_densities(density: int) -> None:
    outcomes = []
    for seed in range(2):
        points = maps.pillars(stream(seed, "pillars", density), density)
        _, paths = rrt_cases(points, 4, seed)
        for path in paths:
            corr = cover_path(CFG, points, SIZE, RS, path)
            outcomes.append(corr if isinstance(corr, str) else "ok")
            if not isinstance(corr, str):
                check_corridor(CFG, corr, points, path)
            else:
                assert corr.split(":")[0] in {"too_many_segments", "too_many_faces", "no_overlap", "path_clearance"}
    assert outcomes.count("ok") >= len(outcomes) // 2, outcomes


def test_dense_forest() -> None:
    points = maps.forest(stream(5, "forest"), 0.15)
    cfg = replace(CFG, max_segments=10)
    _, paths = rrt_cases(points, 3, 5)
    ok = 0
    for path in paths:
        corr = cover_path(cfg, points, SIZE, RS, path)
        if not isinstance(corr, str):
            check_corridor(cfg, corr, points, path)
            ok += 1
    assert ok >= 1


def door_path(z: float = -1.5) -> np.ndarray:
    return np.array([[-4.0, -2.0, z], [-1.0, 0.0, z], [1.0, 0.0, z], [4.0, 2.0, z]])


def test_narrow_gap_wall_with_door() -> None:
    points = maps.wall_with_door(door_width=1.2)
    path = door_path()
    assert cKDTree(points).query(densify(path))[0].min() > RS + SEED_MARGIN
    corr = cover_path(CFG, points, SIZE, RS, path)
    assert not isinstance(corr, str), corr
    check_corridor(CFG, corr, points, path)
    assert corr.n_segments >= 2  # the wall separates start and goal: no single convex set holds both
    # the corridor passes through the doorway: some overlap lies inside the wall's slab
    centres = [P.chebyshev_center(np.vstack([h1, h2]))[0] for h1, h2 in zip(corr.hpolys[:-1], corr.hpolys[1:])]
    assert any(abs(c[0]) <= 0.1 + 1e-9 and abs(c[1]) < 0.3 for c in centres) or any(
        P.contains(h, np.array([[0.0, 0.0, -1.5]]), 0.0)[0] for h in corr.hpolys
    )


def test_door_narrower_than_the_overlap_margin_is_rejected() -> None:
    # free width door - 2 * safety radius = min_overlap < 2 * min_overlap: no chain can overlap by min_overlap
    points = maps.wall_with_door(door_width=2 * RS + CFG.min_overlap)
    path = door_path()
    assert cKDTree(points).query(densify(path))[0].min() > RS
    corr = cover_path(CFG, points, SIZE, RS, path)
    assert corr.split(":")[0] in {"no_overlap", "path_clearance"}


def test_too_many_segments_and_bad_paths() -> None:
    points = maps.wall_with_door(door_width=1.2)
    assert cover_path(replace(CFG, max_segments=1), points, SIZE, RS, door_path()).startswith(
        "too_many_segments: ")
    # a path through the wall itself
    through = np.array([[-3.0, 3.0, 0.0], [3.0, 3.0, 0.0]])
    assert cover_path(CFG, points, SIZE, RS, through) == "path_clearance"
    assert cover_path(CFG, points, SIZE, RS, np.array([[0, 0, 0], [9.0, 0, 0]])) == "path_outside_tile"
    assert cover_path(CFG, points, SIZE, RS, np.array([[0, 0, np.nan]])) == "bad_path"


def test_too_many_faces_is_a_reject() -> None:
    points = maps.forest(stream(2, "forest"), 0.15)
    _, paths = rrt_cases(points, 2, 2)
    corr = cover_path(replace(CFG, max_faces=6, max_segments=10), points, SIZE, RS, paths[0])
    assert corr.startswith("too_many_faces: ")


def test_empty_tile_and_determinism() -> None:
    path = np.array([[-5.0, -5.0, -1.0], [5.0, 5.0, 1.0]])
    corr = cover_path(CFG, np.empty((0, 3)), SIZE, RS, path)
    assert not isinstance(corr, str)
    check_corridor(CFG, corr, np.empty((0, 3)), path)
    assert corr.n_segments < len(seed_segments(path, CFG.step)) - 2  # the short cut removes the middle boxes
    points = maps.pillars(stream(9, "pillars"), 20)
    _, paths = rrt_cases(points, 2, 9)
    for path in paths:
        c1, c2 = cover_path(CFG, points, SIZE, RS, path), cover_path(CFG, points.copy(), SIZE, RS, path.copy())
        assert type(c1) is type(c2)
        if not isinstance(c1, str):
            assert all(np.array_equal(h1, h2) for h1, h2 in zip(c1.hpolys, c2.hpolys))


def test_grazing_path_keeps_obstacles_at_the_path_clearance() -> None:
    # a pillar 0.25 m from the path: below the 0.3 m radius but within the slack
    points = maps.box_surface([-0.5, 0.25, -2.5], [0.5, 1.0, 2.5])
    path = np.array([[-3.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    corr = cover_path(CFG, points, SIZE, RS, path)
    assert not isinstance(corr, str), corr
    check_corridor(CFG, corr, points, path)  # with radius = clearance - SEED_MARGIN
    assert cover_path(replace(CFG, clearance_slack=0.0), points, SIZE, RS, path) == "path_clearance"


def test_exact_distance_matches_a_numerical_projection() -> None:
    """The closed-form point-to-polytope distance the guarantees are checked with agrees with SLSQP's projection."""
    rng = np.random.default_rng(4)
    for _ in range(5):
        h = random_polytope(rng, 14)
        verts = _vertices(h)
        x0 = verts.mean(axis=0)
        for p in x0 + rng.normal(0, 2.0, size=(20, 3)):
            cons = {"type": "ineq", "fun": lambda x: h[:, 3] - h[:, :3] @ x, "jac": lambda x: -h[:, :3]}
            res = minimize(lambda x: np.sum((x - p) ** 2), x0, jac=lambda x: 2 * (x - p), constraints=[cons],
                           method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
            assert exact_distance(h, p, verts) == pytest.approx(np.linalg.norm(res.x - p), abs=1e-6)


def test_corridor_clearance_as_documented_on_pipeline_paths() -> None:
    """On RRT* paths through clutter (some closer than the radius): every obstacle point is at least
    min(r, its distance to the path - SEED_MARGIN) from every polytope, exactly, hence at least
    r - clearance_slack; a path grazing closer than that is rejected."""
    rng = np.random.default_rng(21)
    points = maps.pillars(rng, 40)
    _, paths = rrt_cases(points, 6, 21)
    assert paths
    checked = 0
    for path in paths:
        corr = cover_path(CFG, points, SIZE, RS, path)
        if isinstance(corr, str):
            assert corr.split(":")[0] in {"path_clearance", "no_overlap", "too_many_segments", "too_many_faces"}, corr
            continue
        checked += 1
        dpath = np.full(len(points), np.inf)  # exact point-to-polyline distances
        for a, b in zip(path[:-1], path[1:]):
            d = b - a
            t = np.clip((points - a) @ d / max(d @ d, 1e-18), 0.0, 1.0)
            dpath = np.minimum(dpath, np.linalg.norm(points - (a + t[:, None] * d), axis=1))
        near = dpath < RS + 1.0
        for h in corr.hpolys:
            verts = _vertices(h)
            lower = np.max(points[near] @ h[:, :3].T - h[:, 3], axis=1)  # a lower bound of the distance
            need = np.minimum(RS, dpath[near] - SEED_MARGIN)
            for q, lb, nd in zip(points[near], lower, need):
                if lb < nd:
                    assert exact_distance(h, q, verts) >= nd - 1e-6
                assert nd >= RS - CFG.clearance_slack - 1e-9
    assert checked >= 3
    graze = maps.box_surface([-0.5, 0.19, -2.5], [0.5, 1.0, 2.5])  # 0.19 m: below r - slack + SEED_MARGIN
    assert cover_path(CFG, graze, SIZE, RS, np.array([[-3.0, 0.0, 0.0], [3.0, 0.0, 0.0]])) == "path_clearance"


def test_shards_state_the_clearance_their_corridors_keep(tmp_path) -> None:
    """Every shard the build writes (random and scanned tiles; the build's per-shard worker function,
    in-process) carries `min_clearance` = r - clearance_slack, and every stored polytope keeps every stored
    map point of its tile at least that far, measured exactly (face certificate, else the closed-form
    point-to-polytope distance); up to float32 rounding of the stored faces."""
    import sys
    from pathlib import Path

    import h5py

    from allocgen.pipeline.corridors import guaranteed_clearance
    from allocgen.pipeline.planning import plan_build
    from allocgen.pipeline.worker import run_shard
    from allocgen.pipeline.workflow import load_workflow, workflow_to_dict

    sys.path.insert(0, str(Path(__file__).resolve().parent / "fixtures"))
    from make_fixtures import write_m3ed_like_pcd

    write_m3ed_like_pcd(str(tmp_path / "forest_global.pcd"), 150_000, seed=4)
    (tmp_path / "wf.yaml").write_text(
        "name: c\nseed: 3\nsources:\n  - kind: random\n    name: sim\n    n_tiles: 1\n"
        "  - kind: pcd\n    name: forest\n    path: forest_global.pcd\n    n_tiles: 1\n"
        "queries:\n  per_tile: 8\nshards:\n  tiles_per_shard: 1\n")
    wf = load_workflow(tmp_path / "wf.yaml")
    want = guaranteed_clearance(wf.corridor, wf.tile.safety_radius)
    assert want == pytest.approx(RS - CFG.clearance_slack)
    (tmp_path / "ds" / "shards").mkdir(parents=True)
    checked = exact = 0
    for plan in plan_build(wf, tmp_path / "ds"):
        plan.dest = f"shards/{plan.shard_id}.h5"
        out = run_shard(workflow_to_dict(wf), plan, str(tmp_path / "ds"))
        assert out.error is None and out.n_samples > 0, out
        with h5py.File(tmp_path / "ds" / plan.dest, "r") as f:
            assert f.attrs["min_clearance"] == want
            offsets, points = f["tiles/point_offsets"][()], f["tiles/points"][()].astype(np.float64)
            s = f["samples"]
            tile, hpolys, n_faces, n_seg = s["tile"][()], s["hpolys"][()], s["n_faces"][()], s["n_segments"][()]
        for i in range(len(tile)):
            pts = points[offsets[tile[i]]:offsets[tile[i] + 1]]
            for m in range(n_seg[i]):
                h = hpolys[i, m, :n_faces[i, m]].astype(np.float64)
                checked += 1
                lower = np.max(pts @ h[:, :3].T - h[:, 3], axis=1)  # a lower bound of the distance
                suspects = pts[lower < want - 1e-5]
                verts = _vertices(h) if len(suspects) else None
                for q in suspects:
                    exact += 1
                    assert exact_distance(h, q, verts) >= want - 1e-5
    assert checked >= 8 and exact > 0  # some points need the exact distance (near polytope edges and corners)

"""Corridors on scanned maps stay out of unknown space with a margin, and keep map points at their clearance.

Data: tiles of the M3ED-like forest sequence (a simulated LiDAR flight through trunks and bushes, with poses:
its trunks leave occlusion shadows of unknown space). Every check is independent of the code it checks:
exact point-to-polytope distances, an exact separating-axis test between each polytope and each grown
unknown cell, and a separating plane certifying each near cell's distance; no sampling.

What holds (pipeline/collision.py): the centres of the unknown cells next to observed space are obstacle
points, so every polytope keeps them min_clearance away; the unknown cell nearest to any observed point is
such a boundary cell, so every polytope stays min_clearance - res*sqrt(3)/2 (0.113 m by default) from every
unknown cell.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import osqp
import pytest
from scipy import sparse

import make_fixtures as fx
from allocgen.pipeline.config import CorridorConfig, PathConfig, QueryConfig, SourceConfig, TileConfig
from allocgen.pipeline.corridors import CERT_TOL, ObstacleSet, cover_path, guaranteed_clearance
from allocgen.pipeline.paths import plan_path
from allocgen.pipeline.queries import sample_queries
from allocgen.pipeline.rng import stream
from allocgen.pipeline.sources import load_source
from allocgen.pipeline.tiles import crop_index, make_tiles, tile_observed
from test_corridors import _vertices, exact_distance

TC = TileConfig(min_free_fraction=0.1)  # as the demo builds the forest
CFG = CorridorConfig()
M = guaranteed_clearance(CFG, TC.safety_radius)  # 0.2 m
RES = TC.grid_resolution
SIZE = np.asarray(TC.size, float)


@pytest.fixture(scope="module")
def forest(tmp_path_factory) -> list[dict]:
    """Two forest tiles: map points, unknown grid (recomputed by the tiles stage's own function), and the
    corridors of a few planned queries, built from the model's obstacles and from the map points alone."""
    folder = fx.write_m3ed_sequence(str(tmp_path_factory.mktemp("m3ed")))["folder"]
    source = SourceConfig(kind="m3ed", name="forest", path=folder, n_tiles=2, options={"max_range": 25})
    cloud = load_source(source, "/")
    index = crop_index(cloud, TC, source.options)
    out = []
    for i in range(2):
        (tile,), _ = make_tiles(TC, source, cloud, 11, i, 1)
        unknown = ~tile_observed(index, tile.origin - cloud.offset, TC, source)
        model = tile.model
        assert np.array_equal(model.free & unknown, np.zeros_like(unknown))
        queries, _ = sample_queries(replace(QueryConfig(), per_tile=6), model, 3, 4.0, 6.0, stream(3, i, "q"), 0)
        paths = [p for p in (plan_path(PathConfig(), model, q, stream(3, i, q.index, "p")) for q in queries)
                 if not isinstance(p, str)]
        obstacles = ObstacleSet.of(model.obstacles)  # as the pipeline inflates them
        corridors = [cover_path(CFG, obstacles, SIZE, TC.safety_radius, p) for p in paths]
        bare = [cover_path(CFG, tile.points, SIZE, TC.safety_radius, p) for p in paths]
        out.append({"points": np.asarray(tile.points, np.float64), "unknown": unknown,
                    "corridors": [c for c in corridors if not isinstance(c, str)],
                    "bare": [c for c in bare if not isinstance(c, str)]})
    return out


def unknown_cells_met(h: np.ndarray, unknown: np.ndarray, tol: float, verts: np.ndarray | None = None) -> np.ndarray:
    """(K,3) indices of the unknown cells whose cube shrunk by `tol` on every side (grown when tol < 0) meets
    the polytope {n.x <= b}. Exact: a separating-axis test on the coordinate axes, the face normals and the
    cross products of the polytope's edge directions with the axes (enough for two convex polytopes)."""
    shape = np.asarray(unknown.shape)
    origin = -shape * RES / 2.0
    verts = _vertices(h) if verts is None else verts
    grow = max(-tol, 0.0)
    lo = np.clip(np.floor((verts.min(axis=0) - grow - origin) / RES).astype(int) - 1, 0, shape)
    hi = np.clip(np.floor((verts.max(axis=0) + grow - origin) / RES).astype(int) + 2, 0, shape)
    cells = np.argwhere(unknown[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]) + lo
    n, b = h[:, :3], h[:, 3]
    on = np.abs(verts @ n.T - b) < 1e-7  # (V, F): vertex on face
    i, j = np.nonzero(np.triu((on.T.astype(int) @ on.astype(int)) >= 2, 1))  # face pairs sharing an edge
    edges = np.cross(n[i], n[j])
    cross = np.vstack([np.cross(edges, e) for e in np.eye(3)])
    for w in (np.vstack([np.eye(3), n]), cross[np.linalg.norm(cross, axis=1) > 1e-9]):  # cheap axes first
        if not len(cells):
            break
        pv = verts @ w.T
        c = (origin + (cells + 0.5) * RES) @ w.T  # (K, W) cell centres
        r = (RES / 2.0 - tol) * np.abs(w).sum(axis=1)  # the cube's half-extent along each axis
        cells = cells[~np.any((c - r > pv.max(axis=0)) | (c + r < pv.min(axis=0)), axis=1)]
    return cells


def cell_distance(h: np.ndarray, verts: np.ndarray, cell: np.ndarray, origin: np.ndarray) -> float:
    """A lower bound of the Euclidean distance between the polytope (faces h, vertices verts) and a grid cell's
    cube, tight at the optimum: the direction w from the nearest pair of points (a QP, min |x - y|^2 over x in
    the polytope and y in the cube, by OSQP) separates them by min_cube w.y - max_polytope w.x, which is exact
    arithmetic on the cube's corners and the polytope's vertices whatever the solver's accuracy."""
    lo = origin + cell * RES
    n = len(h)
    q2 = sparse.csc_matrix(np.block([[np.eye(3), -np.eye(3)], [-np.eye(3), np.eye(3)]]) * 2.0)
    a = sparse.csc_matrix(np.block([[h[:, :3], np.zeros((n, 3))], [np.zeros((3, 3)), np.eye(3)]]))
    solver = osqp.OSQP()
    solver.setup(q2, np.zeros(6), a, np.concatenate([np.full(n, -np.inf), lo]), np.concatenate([h[:, 3], lo + RES]),
                 eps_abs=1e-9, eps_rel=1e-9, max_iter=20000, polishing=True, verbose=False)
    z = solver.solve(raise_error=False).x
    w = z[3:] - z[:3]
    w /= np.linalg.norm(w)
    corners = lo + RES * np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return float((corners @ w).min() - (verts @ w).max())


def test_forest_corridors_keep_map_points_and_a_margin_from_unknown_space(forest) -> None:
    """Every accepted polytope keeps every map point min_clearance away (exact distance) and every unknown
    cell min_clearance - res*sqrt(3)/2 away (the cells near it by a separating-axis test on cubes grown by
    min_clearance, then a separating plane that certifies the distance). The check can fail: corridors of the map points
    alone do enter unknown cells."""
    margin = M - CERT_TOL - RES * np.sqrt(3.0) / 2.0
    n_poly = n_near = 0
    for t in forest:
        assert len(t["corridors"]) >= 3
        points, unknown = t["points"], t["unknown"]
        for corr in t["corridors"]:
            for h in corr.hpolys:
                n_poly += 1
                verts = _vertices(h)
                near = points[np.all((points >= verts.min(axis=0) - M) & (points <= verts.max(axis=0) + M), axis=1)]
                lower = np.max(near @ h[:, :3].T - h[:, 3], axis=1)  # face certificate, else the exact distance
                for q in near[lower < M - CERT_TOL]:
                    assert exact_distance(h, q, verts) >= M - CERT_TOL, q
                origin = -np.asarray(unknown.shape) * RES / 2.0
                for cell in unknown_cells_met(h, unknown, -M, verts):
                    n_near += 1
                    assert cell_distance(h, verts, cell, origin) >= margin - 1e-9, "a corridor polytope nears unknown space"
        assert any(len(unknown_cells_met(h, unknown, 1e-9)) for c in t["bare"] for h in c.hpolys), \
            "the check should catch the corridors of the map points alone"
    assert n_poly >= 10 and n_near > 0

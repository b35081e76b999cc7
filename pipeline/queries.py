"""The `queries` stage: start/goal pairs in the free space of one tile.

A pair is valid when both ends are free, at least `margin` inside the tile box, at least
`min_distance` apart, and in the same connected free component (a cheap pre-check that rejects
pairs no planner could connect). Free means in a free cell of the collision grid *and* farther than
the safety radius from every obstacle point, measured exactly (k-d tree): the grid alone is exact
only at cell centres, so a point inside a free cell could lie up to resolution*sqrt(3)/2 closer. Each query draws a fixed batch of
`max_attempts` candidate pairs and keeps the first valid one, so the draws a query consumes do
not depend on the map.
"""

from __future__ import annotations

import numpy as np

from allocgen.pipeline.collision import CollisionModel
from allocgen.pipeline.config import QueryConfig
from allocgen.pipeline.records import Query, Reject

_BOUNDARIES = ("rest", "nonrest")


def free_components(model: CollisionModel) -> np.ndarray:
    """(nx,ny,nz) int32 label of each free cell's 6-connected component (0: occupied)."""
    return model.components()[0]


def _component_of(model: CollisionModel, labels: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    flat, inside = model._cells(xyz)
    comp = labels.ravel()[flat]
    comp[~inside] = 0
    return comp


def nonrest_state(
    model: CollisionModel,
    start: np.ndarray,
    goal: np.ndarray,
    kappa: int,
    v_max: float,
    a_max: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """(3,kappa) start state in motion: |v| <= v_max/2 roughly toward the goal, |a| <= a_max/2.

    The velocity is scaled down (halved, at most 3 times, then zero) until the braking segment
    ahead of the start (length |v|^2/a_max plus the safety radius) is free, so the state does not
    fly into an obstacle. Jerk (kappa 4) starts at zero.
    """
    state = np.zeros((3, kappa))
    state[:, 0] = start
    d = goal - start
    d = d / max(np.linalg.norm(d), 1e-9)
    speed = rng.uniform(0.2, 1.0) * v_max / 2
    v = speed * d + rng.normal(0.0, 0.15 * v_max, size=3)
    v = np.where(v @ d < 0, v - 2 * (v @ d) * d, v)  # keep a component toward the goal
    norm_v = np.linalg.norm(v)
    if norm_v > v_max / 2:
        v *= (v_max / 2) / norm_v
    a = rng.uniform(-a_max / 2, a_max / 2, size=3)
    norm_a = np.linalg.norm(a)
    if norm_a > a_max / 2:
        a *= (a_max / 2) / norm_a
    for _ in range(4):
        norm_v = float(np.linalg.norm(v))
        if norm_v < 1e-9:
            break
        ahead = start + v / norm_v * (norm_v**2 / a_max + model.safety_radius)
        if model.segments_free(start[None], ahead[None], model.resolution / 2)[0]:
            break
        v = v / 2
    else:
        v = np.zeros(3)
    state[:, 1] = v
    if kappa > 2:
        state[:, 2] = a
    return state


def sample_queries(
    cfg: QueryConfig,
    model: CollisionModel,
    kappa: int,
    v_max: float,
    a_max: float,
    rng: np.random.Generator,
    tile: int,
) -> tuple[list[Query], list[Reject]]:
    """cfg.per_tile start/goal queries (index 0..per_tile-1) with (3,kappa) boundary states.

    A query with no valid pair among its cfg.max_attempts draws becomes Reject(tile, i, "queries",
    "no_free_pair"). Goals are at rest; starts too unless cfg.boundary == "nonrest".
    """
    if cfg.boundary not in _BOUNDARIES:
        raise ValueError(f"queries.boundary: unknown value {cfg.boundary!r}; use rest or nonrest")
    size = np.asarray(model.size, float)
    lo = -size / 2 + cfg.margin
    hi = size / 2 - cfg.margin
    if np.any(hi <= lo):
        raise ValueError(f"queries.margin: {cfg.margin} m leaves no room in a tile of size {tuple(size)}")
    min_distance = cfg.min_distance if cfg.min_distance is not None else 0.5 * float(np.hypot(size[0], size[1]))
    labels = free_components(model)
    has_obstacles = len(model.obstacles) > 0
    bound = model.safety_radius * (1 + 1e-9) + 1e-9
    queries: list[Query] = []
    rejects: list[Reject] = []
    n_try = max(int(cfg.max_attempts), 1)
    for index in range(cfg.per_tile):
        pairs = rng.uniform(lo, hi, size=(n_try, 2, 3))
        s, g = pairs[:, 0], pairs[:, 1]
        ok = np.linalg.norm(g - s, axis=1) >= min_distance
        n_far = int(ok.sum())
        ok &= model.points_free(s) & model.points_free(g)
        cs = _component_of(model, labels, s)
        cg = _component_of(model, labels, g)
        ok &= (cs > 0) & (cs == cg)
        n_grid, best = int(ok.sum()), None
        if has_obstacles and ok.any():  # exact clearance of the grid-valid candidates
            idx = np.nonzero(ok)[0]
            ds = model.obstacle_distances(s[idx], bound)
            dg = model.obstacle_distances(g[idx], bound)
            ok[idx] = (ds > model.safety_radius) & (dg > model.safety_radius)
            best = float(np.minimum(ds, dg).max())
        if not ok.any():
            detail = (f"{n_try} draws, {n_far} >= min_distance {min_distance:.3g} m apart, {n_grid} with both ends "
                      "free and connected")
            if best is not None:
                detail += f", best clearance {best:.2f} m < safety_radius {model.safety_radius:g}"
            rejects.append(Reject(tile, index, "queries", f"no_free_pair: {detail}"))
            continue
        k = int(np.argmax(ok))
        start = np.zeros((3, kappa))
        start[:, 0] = s[k]
        goal = np.zeros((3, kappa))
        goal[:, 0] = g[k]
        if cfg.boundary == "nonrest":
            start = nonrest_state(model, s[k], g[k], kappa, v_max, a_max, rng)
        queries.append(Query(index=index, start=start, goal=goal))
    return queries, rejects

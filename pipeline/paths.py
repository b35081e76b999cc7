"""The `paths` stage: a collision-free front-end path per query (OMPL Informed RRT*, then shortcut).

Planning runs in R^3 (position only) against the inflated collision model. Everything that ends
the search counts work (planner iterations), never wall time, so a path is a pure function of
(config, model, query, rng). All OMPL objects live inside `plan_path` and are released when it
returns: nanobind then has nothing to report as "leaked" at interpreter exit.
"""

from __future__ import annotations

import math
import threading
import weakref

import numba as nb
import numpy as np

from allocgen.pipeline.collision import CollisionModel
from allocgen.pipeline.config import PathConfig
from allocgen.pipeline.records import Query
from allocgen.pipeline.rng import seed32

_PLANNERS = ("InformedRRTstar", "RRTstar")
_OMPL_LOCK = threading.Lock()
# r-disc neighbourhoods (radius capped by the range) instead of k-nearest: same path quality on our
# tiles at about half the cost per iteration (measured on pillar tiles)
_KNEAREST = False


def _ompl():
    """Import OMPL lazily and silence its log (stages must not print)."""
    import ompl.base as ob
    import ompl.geometric as og
    import ompl.util as ou

    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    return ob, og, ou


class CheckCounter:
    """Counts state validity checks (single points tested) done by one plan, for benchmarks."""

    def __init__(self) -> None:
        self.points = 0
        self.motions = 0
        self.iterations = 0  # planner iterations used
        self.first_solution = -1  # iteration of the first exact solution (-1: none / not planned)


_GRIDS: dict[int, tuple] = {}  # id(model) -> (weak reference, flat distance, flat free): one copy per model


def _grid(model: CollisionModel, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arrays the compiled checks read: the model's distance and free grids as flat contiguous arrays
    (made once per model) and geo = [origin(3), resolution, strides(2), max_index(3), half(3), step, skip_margin]."""
    key = id(model)
    hit = _GRIDS.get(key)
    if hit is None or hit[0]() is not model:
        flat = (np.ascontiguousarray(model.distance, dtype=np.float32).ravel(), np.ascontiguousarray(model.free).ravel())
        _GRIDS[key] = (weakref.ref(model, lambda _r, key=key: _GRIDS.pop(key, None)), *flat)
        hit = _GRIDS[key]
    nx, ny, nz = model.free.shape
    skip_margin = model.safety_radius + 2.0 * math.sqrt(3.0) * model.resolution + 1e-6
    geo = np.array([*(float(v) for v in model.origin), float(model.resolution), ny * nz, nz, nx - 1, ny - 1, nz - 1,
                    *(float(v) for v in model.size / 2.0), float(step), skip_margin], dtype=np.float64)
    return hit[1], hit[2], geo


def compiled_for(kernel, *args):
    """`kernel`'s compiled entry point for the types of `args` (loaded from numba's cache, or compiled, once):
    a call to it skips numba's type dispatch, ~0.65 of the ~0.9 us a dispatched call of `_motion` costs, which
    OMPL's ~1000 motion checks per plan pay each. Scalars are converted as by the dispatcher; arrays are not
    checked: pass the very arrays whose types were given (another dtype or layout is misread, not refused)."""
    return kernel.compile(tuple(nb.typeof(a) for a in args))


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _value(x: float, y: float, z: float, dist: np.ndarray, free: np.ndarray, geo: np.ndarray) -> float:
    """ScalarLookup.value with the same arithmetic: the distance of a free cell, -1 otherwise (and outside the box)."""
    if not (-geo[9] <= x <= geo[9] and -geo[10] <= y <= geo[10] and -geo[11] <= z <= geo[11]):
        return -1.0
    res = geo[3]
    i = min(int((x - geo[0]) / res), int(geo[6]))
    j = min(int((y - geo[1]) / res), int(geo[7]))
    k = min(int((z - geo[2]) / res), int(geo[8]))
    f = i * int(geo[4]) + j * int(geo[5]) + k
    return float(dist[f]) if free[f] else -1.0


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _motion(ax: float, ay: float, az: float, bx: float, by: float, bz: float, dist: np.ndarray, free: np.ndarray,
            geo: np.ndarray) -> int:
    """The motion check of _motion_checker, compiled: +points tested when free, -points tested when not."""
    hx, hy, hz = geo[9], geo[10], geo[11]
    if not (-hx <= bx <= hx and -hy <= by <= hy and -hz <= bz <= hz):
        return 0
    ox, oy, oz, res = geo[0], geo[1], geo[2], geo[3]
    sx, sy = int(geo[4]), int(geo[5])
    mx, my, mz = int(geo[6]), int(geo[7]), int(geo[8])
    step, skip_margin = geo[12], geo[13]
    dx, dy, dz = bx - ax, by - ay, bz - az
    length = math.sqrt(dx * dx + dy * dy + dz * dz)
    n = math.ceil(length / step) + 1
    if n < 2:
        n = 2
    last = n - 1
    h = length / last
    counted = 1
    i = int((bx - ox) / res)
    j = int((by - oy) / res)
    k = int((bz - oz) / res)
    f = (i if i < mx else mx) * sx + (j if j < my else my) * sy + (k if k < mz else mz)
    if not free[f]:  # the new state first: most invalid motions end in collision
        return -1
    q = 0
    while q < last:
        t = q / last
        i = int((ax + t * dx - ox) / res)
        j = int((ay + t * dy - oy) / res)
        k = int((az + t * dz - oz) / res)
        f = (i if i < mx else mx) * sx + (j if j < my else my) * sy + (k if k < mz else mz)
        counted += 1
        if not free[f]:
            return -counted
        v = float(dist[f])
        q += 1
        if v - skip_margin > h > 0.0:
            q += int((v - skip_margin) / h)
    return counted


def _motion_checker(model: CollisionModel, step: float, counter: CheckCounter):
    """checkMotion(a, b) for OMPL, sampling exactly the points `model.segments_free(a, b, step)` tests.

    Same sample positions (t = k/(n-1), n = ceil(L/step)+1) and the same cell arithmetic, so a
    motion the planner accepts passes the final vectorized verification bit for bit. In open space
    samples are skipped: a sample whose cell has clearance d guarantees every point closer than
    d - safety_radius - 2*sqrt(3)*resolution lies in a free cell (two cell-centre offsets and two
    grid errors of resolution*sqrt(3)/2 each), so skipping changes no result, only the cost.
    The loop is compiled (numba, `_motion`); this wrapper only counts.
    """
    dist, free, geo = _grid(model, step)
    motion = compiled_for(_motion, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, dist, free, geo)

    def check(ax: float, ay: float, az: float, bx: float, by: float, bz: float) -> bool:
        r = motion(ax, ay, az, bx, by, bz, dist, free, geo)
        if r == 0:  # the new state is outside the box
            return False
        counter.motions += 1
        if r > 0:
            counter.points += r
            return True
        counter.points += -r
        return False

    return check


def densify(path: np.ndarray, spacing: float) -> np.ndarray:
    """The polyline with extra vertices so that no edge is longer than `spacing` (same geometry)."""
    path = np.asarray(path, dtype=float)
    out = [path[:1]]
    for p, q in zip(path[:-1], path[1:]):
        n = max(int(np.ceil(np.linalg.norm(q - p) / spacing)), 1)
        t = np.arange(1, n + 1)[:, None] / n
        out.append(p + t * (q - p))
    return np.concatenate(out)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _segment_free(a: np.ndarray, b: np.ndarray, dist: np.ndarray, free: np.ndarray, geo: np.ndarray,
                  shape: np.ndarray) -> bool:
    """CollisionModel.segments_free for one segment with the same samples and cell arithmetic (floor, clip,
    box test), stopping at the first occupied sample."""
    step = geo[12]
    d0, d1, d2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    length = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    n = max(int(math.ceil(length / step)) + 1, 2)
    sx, sy = int(geo[4]), int(geo[5])
    for q in range(n):
        if q == n - 1:
            x, y, z = b[0], b[1], b[2]
        else:
            t = q / (n - 1)
            x, y, z = a[0] + t * d0, a[1] + t * d1, a[2] + t * d2
        if not (abs(x) <= geo[9] and abs(y) <= geo[10] and abs(z) <= geo[11]):
            return False
        i = min(max(int(math.floor((x - geo[0]) / geo[3])), 0), shape[0] - 1)
        j = min(max(int(math.floor((y - geo[1]) / geo[3])), 0), shape[1] - 1)
        k = min(max(int(math.floor((z - geo[2]) / geo[3])), 0), shape[2] - 1)
        if not free[i * sx + j * sy + k]:
            return False
    return True


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _greedy_kernel(path: np.ndarray, dist: np.ndarray, free: np.ndarray, geo: np.ndarray, shape: np.ndarray) -> np.ndarray:
    keep = np.empty(path.shape[0], dtype=np.int64)
    keep[0] = 0
    n_keep = 1
    i = 0
    last = path.shape[0] - 1
    while i < last:
        j = i + 1  # the next vertex (an input edge, or a piece of one)
        for c in range(last, i + 1, -1):  # farthest first
            if _segment_free(path[i], path[c], dist, free, geo, shape):
                j = c
                break
        keep[n_keep] = j
        n_keep += 1
        i = j
    return keep[:n_keep].copy()


def _greedy(model: CollisionModel, path: np.ndarray, step: float) -> np.ndarray:
    """From each kept vertex jump to the farthest later vertex in free line of sight (model.segments_free's test)."""
    dist, free, geo = _grid(model, step)
    shape = np.asarray(model.free.shape, dtype=np.int64)
    return path[_greedy_kernel(np.ascontiguousarray(path, dtype=np.float64), dist, free, geo, shape)]


def shortcut(model: CollisionModel, path: np.ndarray, step: float, spacing: float = 0.5, rounds: int = 2) -> np.ndarray:
    """Shorten a free polyline: densify to `spacing`, greedy line-of-sight shortcut, `rounds` times.

    Deterministic (no sampling) and never longer than the input. New edges are checked with
    model.segments_free(., ., step); a round that keeps an unchecked piece of a densified edge which
    fails that check (samples fall elsewhere than on the whole edge) is discarded, so the result is
    free at `step` whenever the input is.
    """
    path = np.asarray(path, dtype=float)
    if len(path) <= 2:
        return path.copy()
    out = _greedy(model, path, step)
    for _ in range(rounds):
        nxt = _greedy(model, densify(out, spacing), step)
        if not path_free(model, nxt, step):
            break
        out = nxt
    return out


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _path_free_kernel(path: np.ndarray, dist: np.ndarray, free: np.ndarray, geo: np.ndarray,
                      shape: np.ndarray) -> bool:
    for i in range(path.shape[0] - 1):  # noqa: SIM110 (a loop: numba compiles no all() over a generator)
        if not _segment_free(path[i], path[i + 1], dist, free, geo, shape):
            return False
    return True


def path_free(model: CollisionModel, path: np.ndarray, step: float) -> bool:
    """True when every segment of the polyline is free at sample spacing <= step: model.segments_free's test
    (the same samples and cell arithmetic, tests/test_paths.py), compiled, stopping at the first blocked sample."""
    path = np.asarray(path, dtype=float)
    if len(path) < 2:
        return bool(model.points_free(path).all())
    dist, free, geo = _grid(model, step)
    return bool(_path_free_kernel(np.ascontiguousarray(path, dtype=np.float64), dist, free, geo,
                                  np.asarray(model.free.shape, dtype=np.int64)))


def plan_path(
    cfg: PathConfig,
    model: CollisionModel,
    query: Query,
    rng: np.random.Generator,
    counter: CheckCounter | None = None,
    *,
    custom_motion: bool = True,
) -> np.ndarray | str:
    """(K,3) collision-free path from query.start to query.goal positions, or a reject reason.

    `counter` (optional) accumulates work figures for benchmarks. `custom_motion=False` uses OMPL's
    own discrete motion validator calling a Python per-state checker (the slow baseline of the bench).

    Reasons: start_in_collision, goal_in_collision, no_path (no exact solution within
    cfg.max_iterations), path_in_collision (final fine check failed; should not happen).
    A straight start-goal segment that is free is returned as is (it is the optimum).
    """
    if cfg.planner not in _PLANNERS:
        raise ValueError(f"path.planner: unknown planner {cfg.planner!r}; use one of {', '.join(_PLANNERS)}")
    start = np.asarray(query.start, float).reshape(3, -1)[:, 0]
    goal = np.asarray(query.goal, float).reshape(3, -1)[:, 0]
    # One step for the planner's motion checks and the final verification (identical samples, so
    # they agree): cfg.check_resolution, capped at resolution/4 so a verified path keeps at least
    # safety_radius - resolution from every obstacle point (cell-centre error res*sqrt(3)/2 plus half
    # a step). Open-space samples are skipped exactly (see _motion_checker), so the cap is cheap.
    fine = min(cfg.check_resolution, model.resolution / 4.0)
    if not model.points_free(start[None])[0]:
        return "start_in_collision"
    if not model.points_free(goal[None])[0]:
        return "goal_in_collision"
    seed = seed32(rng)  # drawn even for straight lines, so rng use does not depend on the map
    line = np.stack([start, goal])
    if path_free(model, line, fine):
        return line

    raw = _solve(cfg, model, start, goal, seed, fine, counter, custom_motion)
    if isinstance(raw, str):
        return raw
    raw[0], raw[-1] = start, goal
    out = shortcut(model, raw, fine) if cfg.simplify else raw
    if path_free(model, out, fine):
        return out
    if out is not raw and path_free(model, raw, fine):
        return raw
    return "path_in_collision"


def _solve(
    cfg: PathConfig,
    model: CollisionModel,
    start: np.ndarray,
    goal: np.ndarray,
    seed: int,
    step: float,
    counter: CheckCounter | None,
    custom_motion: bool = True,
) -> np.ndarray | str:
    """Run the OMPL planner under the module lock (OMPL's seed is process-global and its samplers
    draw their seeds inside solve, so concurrent plans in threads would not be reproducible)."""
    with _OMPL_LOCK:
        objects: dict = {}
        try:
            return _solve_locked(cfg, model, start, goal, seed, step, counter, custom_motion, objects)
        finally:
            # drop every OMPL object even when an exception keeps this frame alive in a traceback,
            # so nanobind finds nothing "leaked" at interpreter exit
            objects.clear()


def _solve_locked(cfg, model, start, goal, seed, step, counter, custom_motion, o: dict) -> np.ndarray | str:
    ob, og, ou = _ompl()
    dist, free, geo = _grid(model, step)
    value = compiled_for(_value, 0.0, 0.0, 0.0, dist, free, geo)

    def valid(state) -> bool:
        if counter is not None:
            counter.points += 1
        return value(state[0], state[1], state[2], dist, free, geo) > 0.0

    ou.RNG.setSeed(seed)  # before any planner object exists: its samplers take seeds from here
    o["space"] = space = ob.RealVectorStateSpace(3)
    bounds = ob.RealVectorBounds(3)
    for axis in range(3):
        bounds.setLow(axis, float(-model.size[axis] / 2))
        bounds.setHigh(axis, float(model.size[axis] / 2))
    space.setBounds(bounds)
    o["si"] = si = ob.SpaceInformation(space)
    si.setStateValidityChecker(valid)
    si.setStateValidityCheckingResolution(step / space.getMaximumExtent())  # used by custom_motion=False
    if custom_motion:
        motion = compiled_for(_motion, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, dist, free, geo)
        counted = _motion_checker(model, step, counter) if counter is not None else None

        class _Motion(ob.MotionValidator):
            def checkMotion(self, a, b) -> bool:  # noqa: N802 (OMPL's name)
                # _motion_checker's verdict, inlined: this is called about a thousand times per plan
                return motion(a[0], a[1], a[2], b[0], b[1], b[2], dist, free, geo) > 0

        class _CountingMotion(ob.MotionValidator):  # for a benchmark's counter (~2.5% of a plan's CPU)
            def checkMotion(self, a, b) -> bool:  # noqa: N802
                return counted(a[0], a[1], a[2], b[0], b[1], b[2])

        si.setMotionValidator((_Motion if counter is None else _CountingMotion)(si))
    si.setup()
    o["pdef"] = pdef = ob.ProblemDefinition(si)
    s, g = space.allocState(), space.allocState()
    for axis in range(3):
        s[axis] = float(start[axis])
        g[axis] = float(goal[axis])
    pdef.setStartAndGoalStates(s, g)
    del s, g
    pdef.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    planner = og.InformedRRTstar(si) if cfg.planner == "InformedRRTstar" else og.RRTstar(si)
    o["planner"] = planner
    planner.setRange(float(cfg.range))
    planner.setKNearest(_KNEAREST)
    planner.setProblemDefinition(pdef)
    planner.setup()

    budget = int(cfg.max_iterations)
    refine = int(getattr(cfg, "refine_iterations", budget))
    iterations = 0
    first = -1  # iteration of the first exact solution

    def stop() -> bool:
        nonlocal iterations, first
        iterations += 1
        if first < 0 and math.isfinite(planner.bestCost().value()):
            first = iterations
        return iterations > budget or (first >= 0 and iterations - first >= refine)

    planner.solve(ob.PlannerTerminationCondition(stop))
    if counter is not None:
        counter.iterations = iterations
        counter.first_solution = first
    if not pdef.hasExactSolution():
        return f"no_path: no exact solution in {min(iterations, budget)} planner iterations (path.max_iterations {budget})"
    sol = pdef.getSolutionPath()
    return np.array([[sol.getState(i)[a] for a in range(3)] for i in range(sol.getStateCount())], dtype=float)

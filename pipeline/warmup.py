"""Compile every numba kernel of the stages into numba's on-disk cache before the first build.

    python -m pipeline.warmup        # `make` runs it after installing and whenever pipeline/*.py changes

Runs the stages once (queries at rest and in motion, paths and corridors on a small random tile; observed
space and the collision model of a small scanned tile; labels of both orders, the fixed-time QP with and
without a warm start and the verifier on box corridors; the parts in their own processes, in parallel,
since compiling is single-threaded), so every kernel a build calls is compiled with the argument types a
build passes, and prints how many were loaded from the cache and how many had to be compiled
(tests/test_labels.py checks that a second process compiles nothing). The kernels are `cache=True`: their
machine code lands in pipeline/__pycache__ (*.nbi, *.nbc), where every later process (a build, each Dask
worker) loads it in milliseconds instead of compiling for ~30 s. numba keys each entry by its own source file's stamp and by the CPU name and
features it was compiled for; an entry made for another CPU is not used (that CPU compiles and
caches its own). An entry is not checked against the modules its kernel calls into (corridors ->
polytope, qp -> minco): after editing one, the cache must be made anew, which `make` does (it
deletes the cache before warming whenever a pipeline module changed). The Docker image bakes a
cache for NUMBA_CPU_NAME=generic, which is valid on every x86-64 host.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace

import numpy as np

KERNEL_MODULES = ("minco", "trajopt", "verify", "qp", "paths", "corridors", "polytope", "distance_field", "collision",
                  "observed")


def kernels() -> dict[str, object]:
    """Every numba dispatcher defined in the pipeline's kernel modules, by qualified name."""
    import importlib

    from numba.core.registry import CPUDispatcher

    out = {}
    for name in KERNEL_MODULES:
        mod = importlib.import_module(f"allocgen.pipeline.{name}")
        for attr, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == mod.__name__:
                out[f"{name}.{attr}"] = obj
    return out


def cache_counts() -> tuple[int, int]:
    """(signatures loaded from numba's cache, signatures compiled) so far in this process, over the kernel modules."""
    hits = sum(sum(d._cache_hits.values()) for d in kernels().values())
    misses = sum(sum(d._cache_misses.values()) for d in kernels().values())
    return hits, misses


def _box(lo, hi) -> np.ndarray:
    rows = []
    for a in range(3):
        n = np.zeros(3)
        n[a] = 1.0
        rows += [[*n, hi[a]], [*(-n), -lo[a]]]
    return np.array(rows, dtype=np.float64)


def warm_geometry() -> None:
    """Queries (at rest and in motion), paths and corridors on a small random tile."""
    from allocgen.pipeline.collision import CollisionModel
    from allocgen.pipeline.config import CorridorConfig, PathConfig, QueryConfig, TileConfig
    from allocgen.pipeline.corridors import ObstacleSet, cover_path
    from allocgen.pipeline.paths import plan_path
    from allocgen.pipeline.queries import sample_queries
    from allocgen.pipeline.sources.random_maps import generate_random_map

    tc = TileConfig()
    size = np.asarray(tc.size)
    points = generate_random_map(size, np.random.default_rng(3), {"pillars": [8, 8], "boxes": [2, 2], "walls": [1, 1]})
    model = CollisionModel.build(points, size, tc.grid_resolution, tc.safety_radius)
    obstacles = ObstacleSet.of(model.obstacles)
    corridors = 0
    for kappa, boundary in ((3, "rest"), (3, "nonrest"), (4, "nonrest")):
        qc = replace(QueryConfig(), per_tile=5, boundary=boundary)
        queries, _ = sample_queries(qc, model, kappa, 4.0, 6.0, np.random.default_rng(5), 0)
        for q in queries:
            path = plan_path(PathConfig(), model, q, np.random.default_rng(q.index))
            if not isinstance(path, str):
                corridors += not isinstance(cover_path(CorridorConfig(), obstacles, size, tc.safety_radius, path), str)
    if corridors == 0:
        raise RuntimeError("pipeline.warmup: no corridor on the warm-up tile")


def warm_scanned() -> None:
    """What a scanned map adds: rays from sensor positions (the map's observation grid and a tile's slice of it;
    the per-tile caster `observed_from_rays`, which no stage calls any more, is not compiled), one ray end per cell, the
    free-fraction bound and the collision model with unknown space, tile points voxel-downsampled."""
    from allocgen.pipeline.collision import CollisionModel, free_fraction_bound, voxel_downsample
    from allocgen.pipeline.config import TileConfig
    from allocgen.pipeline.observed import RayOptions, build_observation_grid, grid_shape, tile_corner
    from allocgen.pipeline.sources.random_maps import generate_random_map

    tc = TileConfig()
    size = np.asarray(tc.size)
    returns = generate_random_map(size, np.random.default_rng(4), {"pillars": [8, 8], "boxes": [2, 2]})
    positions = np.stack([np.linspace(-5.0, 5.0, 11), np.zeros(11), np.zeros(11)], axis=1)
    grid = build_observation_grid(returns.astype(np.float32), positions, tc.grid_resolution, RayOptions(max_range=25.0))
    seen = grid.window(tile_corner(np.zeros(3), size, tc.grid_resolution), grid_shape(size, tc.grid_resolution))
    points = voxel_downsample(returns, tc.voxel, -size / 2).astype(np.float32)
    for unknown in (None, ~seen):
        free_fraction_bound(points, size, tc.grid_resolution, tc.safety_radius, unknown)
        CollisionModel.build(points, size, tc.grid_resolution, tc.safety_radius, unknown=unknown)


def warm_labels() -> None:
    """Labels of both orders (rest and non-rest starts, wide and shallow overlaps), the QP with and without a
    warm start, the verifier, on box corridors."""
    from allocgen.pipeline.config import LabelConfig
    from allocgen.pipeline.labels import label_corridor
    from allocgen.pipeline.qp import QPProblem, fixed_time_qp
    from allocgen.pipeline.verify import verify_trajectory

    corridors = [[_box([-5, -1, -1], [1, 1, 1]), _box([-1, -1, -1], [1, 6, 1])],
                 [_box([0, -1, -1], [3.0, 1, 1]), _box([2.98, -1, -1], [6, 1, 1]), _box([5, -1, -1], [8, 1, 1])]]
    ends = [([-4.5, 0, 0], [0, 5.5, 0]), ([0.5, 0, 0], [7.5, 0, 0])]
    labelled = 0
    for order in ("jerk", "snap"):
        lc = LabelConfig(order=order)
        for hp, (p0, p1) in zip(corridors, ends):
            for moving in (False, True):
                start, goal = np.zeros((3, lc.kappa)), np.zeros((3, lc.kappa))
                start[:, 0], goal[:, 0] = p0, p1
                if moving:
                    start[:, 1] = [0.5, 0.2, 0.0]
                lab = label_corridor(lc, hp, start, goal)
                if isinstance(lab, str):
                    continue
                labelled += 1
                fixed_time_qp(QPProblem.of(hp, start, goal, lab.ref_times, lc.kappa, lc.v_max, lc.a_max, lc.j_max, lc.n_res))
                verify_trajectory(hp, start, goal, lab.ref_times, lab.coeffs, lc.kappa, lc.v_max, lc.a_max, lc.j_max)
    if labelled == 0:
        raise RuntimeError("pipeline.warmup: no warm-up corridor was labelled")


PARTS = {"geometry": warm_geometry, "scanned": warm_scanned, "labels": warm_labels}


def warm() -> tuple[int, int]:
    """Every part in this process; returns cache_counts() after it."""
    for part in PARTS.values():
        part()
    return cache_counts()


def main() -> int:
    import argparse
    import os
    import subprocess

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=sorted(PARTS), default=None, help="one part in this process (default: all, "
                    "each in its own process, in parallel: compiling is single-threaded)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    if args.part:
        PARTS[args.part]()
        print(*cache_counts())
        return 0
    procs = [subprocess.Popen([sys.executable, "-m", "allocgen.pipeline.warmup", "--part", name], stdout=subprocess.PIPE,
                              text=True, env=os.environ.copy()) for name in PARTS]
    hits = misses = 0
    failed = False
    for proc in procs:
        out, _ = proc.communicate()
        if proc.returncode != 0:
            failed = True
            continue
        h, m = map(int, out.split()[-2:])
        hits, misses = hits + h, misses + m
    if failed:
        print("pipeline.warmup: a part failed (see above)", file=sys.stderr)
        return 1
    print(f"numba kernels ready in {time.perf_counter() - t0:.1f} s: {hits} loaded from the cache, {misses} compiled")
    return 0


if __name__ == "__main__":
    sys.exit(main())

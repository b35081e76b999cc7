"""Compile every numba kernel of the stages into numba's on-disk cache before the first build.

    python -m pipeline.warmup        # `make` runs it after installing and whenever pipeline/*.py changes

Runs the stages once on a small random tile (queries at rest and in motion, paths, corridors, labels
of both orders, the fixed-time QP with and without a warm start), so every kernel a build calls is
compiled with the argument types a build passes, and prints how many were loaded from the cache and
how many had to be compiled (tests/test_labels.py checks that a second process compiles nothing). The kernels are `cache=True`: their machine code lands in pipeline/__pycache__ (*.nbi,
*.nbc), where every later process (a build, each Dask worker) loads it in milliseconds instead of
compiling for ~30 s. numba keys each entry by the source file's stamp and by the CPU name and
features it was compiled for; an entry made for another CPU is not used (that CPU compiles and
caches its own), so a cache is never wrong, only possibly cold. The Docker image bakes a cache for
NUMBA_CPU_NAME=generic, which is valid on every x86-64 host.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace

import numpy as np

KERNEL_MODULES = ("minco", "trajopt", "verify", "qp", "paths", "corridors", "polytope")


def kernels() -> dict[str, object]:
    """Every numba dispatcher defined in the pipeline's kernel modules, by qualified name."""
    import importlib

    from numba.core.registry import CPUDispatcher

    out = {}
    for name in KERNEL_MODULES:
        mod = importlib.import_module(f"pipeline.{name}")
        for attr, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == mod.__name__:
                out[f"{name}.{attr}"] = obj
    return out


def cache_counts() -> tuple[int, int]:
    """(signatures loaded from numba's cache, signatures compiled) so far in this process, over the kernel modules."""
    hits = sum(sum(d._cache_hits.values()) for d in kernels().values())
    misses = sum(sum(d._cache_misses.values()) for d in kernels().values())
    return hits, misses


def warm() -> tuple[int, int]:
    """Run the stages on a small tile; returns cache_counts() after it."""
    from pipeline.collision import CollisionModel
    from pipeline.config import CorridorConfig, LabelConfig, PathConfig, QueryConfig, TileConfig
    from pipeline.corridors import cover_path
    from pipeline.labels import label_corridor
    from pipeline.paths import plan_path
    from pipeline.qp import fixed_time_qp
    from pipeline.sources.random_maps import generate_random_map
    from pipeline.queries import sample_queries
    from pipeline.verify import verify_trajectory

    tc = TileConfig()
    size = np.asarray(tc.size)
    rng = np.random.default_rng(3)
    points = generate_random_map(size, rng, {"pillars": [8, 8], "boxes": [2, 2], "walls": [1, 1]})
    model = CollisionModel.build(points, size, tc.grid_resolution, tc.safety_radius)
    labelled = 0
    for order in ("jerk", "snap"):
        lc = LabelConfig(order=order)
        for boundary in ("rest", "nonrest"):
            qc = replace(QueryConfig(), per_tile=5, boundary=boundary)
            queries, _ = sample_queries(qc, model, lc.kappa, lc.v_max, lc.a_max, np.random.default_rng(5), 0)
            for q in queries:
                path = plan_path(PathConfig(), model, q, np.random.default_rng(q.index))
                if isinstance(path, str):
                    continue
                corr = cover_path(CorridorConfig(), model.obstacles, size, tc.safety_radius, path)
                if isinstance(corr, str):
                    continue
                lab = label_corridor(lc, corr.hpolys, q.start, q.goal)
                if isinstance(lab, str):
                    continue
                labelled += 1
                fixed_time_qp(corr.hpolys, q.start, q.goal, lab.ref_times, lc.kappa, lc.v_max, lc.a_max, lc.j_max,
                              lc.n_res)
                verify_trajectory(corr.hpolys, q.start, q.goal, lab.ref_times, lab.coeffs, lc.kappa, lc.v_max,
                                  lc.a_max, lc.j_max)
    if labelled == 0:
        raise RuntimeError("pipeline.warmup: no query of the warm-up tile was labelled")
    return cache_counts()


def main() -> int:
    t0 = time.perf_counter()
    hits, misses = warm()
    print(f"numba kernels ready in {time.perf_counter() - t0:.1f} s: {hits} loaded from the cache, {misses} compiled")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark of the corridors stage on random tiles with real Informed RRT* paths (one core).

Run: python tests/bench/bench_corridors.py [--queries N] [--tiles T] [--densities 5,20,40] [--forest 0.1]
Prints per-query corridor time (median, mean, p95), the fraction accepted, reject reasons,
histograms of segments and faces, corridor volume per metre of path, and the same figures for
iterations=1 (segment-metric pass only) as the in-run baseline.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from allocgen.pipeline.collision import CollisionModel  # noqa: E402
from allocgen.pipeline.config import CorridorConfig, PathConfig, QueryConfig, TileConfig  # noqa: E402
from allocgen.pipeline.corridors import cover_path  # noqa: E402
from allocgen.pipeline.paths import plan_path  # noqa: E402
from allocgen.pipeline.polytope import volume  # noqa: E402
from allocgen.pipeline.queries import sample_queries  # noqa: E402
from allocgen.pipeline.rng import stream  # noqa: E402
from tests import maps  # noqa: E402


def cases(args: argparse.Namespace, tc: TileConfig) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(map name, obstacle points, RRT* path) for every query that has a path."""
    out = []
    maps_list = [(f"pillars{d}", lambda rng, d=d: maps.pillars(rng, d)) for d in map(int, args.densities.split(","))]
    if args.forest > 0:
        maps_list.append((f"forest{args.forest}", lambda rng: maps.forest(rng, args.forest)))
    for name, make in maps_list:
        for t in range(args.tiles):
            points = make(stream(args.seed, name, t))
            model = CollisionModel.build(points, tc.size, tc.grid_resolution, tc.safety_radius)
            qs, _ = sample_queries(replace(QueryConfig(), per_tile=args.queries), model, 3, 4.0, 6.0,
                                   stream(args.seed, name, t, "queries"), t)
            for q in qs:
                path = plan_path(PathConfig(), model, q, stream(args.seed, name, t, q.index, "paths"))
                if not isinstance(path, str):
                    out.append((name, points, path))
    return out


def run(cfg: CorridorConfig, data, tc: TileConfig) -> dict:
    size = np.asarray(tc.size)
    times, reasons, segs, faces, vol_per_m = [], Counter(), Counter(), [], []
    for _, points, path in data:
        t0 = time.perf_counter()
        corr = cover_path(cfg, points, size, tc.safety_radius, path)
        times.append(time.perf_counter() - t0)
        if isinstance(corr, str):
            reasons[corr] += 1
            continue
        reasons["ok"] += 1
        segs[corr.n_segments] += 1
        faces += [len(h) for h in corr.hpolys]
        length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
        vol_per_m.append(sum(volume(h) for h in corr.hpolys) / max(length, 1e-9))
    ms = np.array(times) * 1e3
    return {"ms": ms, "reasons": reasons, "segs": segs, "faces": np.array(faces), "vol_per_m": np.array(vol_per_m)}


def report(title: str, r: dict) -> None:
    ms, n = r["ms"], len(r["ms"])
    print(f"== {title}: {n} queries")
    print(f"  time per query: median {np.median(ms):.1f} ms, mean {ms.mean():.1f} ms, p95 {np.percentile(ms, 95):.1f} ms,"
          f" max {ms.max():.1f} ms")
    print(f"  accepted {r['reasons']['ok'] / n:.1%}; outcomes {dict(r['reasons'].most_common())}")
    print(f"  segments histogram {dict(sorted(r['segs'].items()))}")
    f = r["faces"]
    if len(f):
        hist = np.bincount(np.minimum(f // 5, 10))
        print(f"  faces per polytope: mean {f.mean():.1f}, p95 {np.percentile(f, 95):.0f}, max {f.max()};"
              f" histogram by 5s {dict((f'{5 * i}-{5 * i + 4}', int(c)) for i, c in enumerate(hist) if c)}")
        print(f"  corridor volume per metre of path: median {np.median(r['vol_per_m']):.1f} m^3/m,"
              f" mean {r['vol_per_m'].mean():.1f} m^3/m")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--queries", type=int, default=20, help="queries per tile")
    ap.add_argument("--tiles", type=int, default=2, help="tiles per map kind")
    ap.add_argument("--densities", default="5,20,40", help="pillars per tile")
    ap.add_argument("--forest", type=float, default=0.1, help="forest trunk density (0: none)")
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    tc = TileConfig()
    data = cases(args, tc)
    cfg = CorridorConfig()
    cover_path(cfg, data[0][1], np.asarray(tc.size), tc.safety_radius, data[0][2])  # numba load/compile
    main_run = run(cfg, data, tc)
    report(f"default (iterations={cfg.iterations})", main_run)
    for name in sorted({d[0] for d in data}):
        sub = [d for d in data if d[0] == name]
        r = run(cfg, sub, tc)
        print(f"  [{name}] {len(sub)} queries: median {np.median(r['ms']):.1f} ms, mean {r['ms'].mean():.1f} ms,"
              f" accepted {r['reasons']['ok'] / len(sub):.1%}")
    base = run(replace(cfg, iterations=1), data, tc)
    report("baseline iterations=1 (segment metric only)", base)
    print(f"time ratio default/baseline (median): {np.median(main_run['ms']) / np.median(base['ms']):.2f}")
    print(f"volume-per-metre ratio default/baseline (median): "
          f"{np.median(main_run['vol_per_m']) / np.median(base['vol_per_m']):.3f}")


if __name__ == "__main__":
    main()

"""Per-query stage figures on the pipeline's own tiles: random sim maps and the M3ED-like forest fixture.

    python tests/bench/bench_stages.py [--tiles 4] [--queries 25] [--points 2000000]

For each map kind: time per query of paths, corridors and labels (median, mean, p95, one core),
the fraction of queries with a path / an accepted corridor / a verified label, histograms of
segments and faces, corridor volume per metre of path, reject reasons, and the labels' mean total
time, control effort and qp_feasible rate with the paper's parameters.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests" / "fixtures"))

from allocgen.pipeline.collision import CollisionModel  # noqa: E402
from allocgen.pipeline.config import SourceConfig, Workflow  # noqa: E402
from allocgen.pipeline.corridors import cover_path  # noqa: E402
from allocgen.pipeline.labels import label_corridor  # noqa: E402
from allocgen.pipeline.paths import plan_path  # noqa: E402
from allocgen.pipeline.polytope import volume  # noqa: E402
from allocgen.pipeline.queries import sample_queries  # noqa: E402
from allocgen.pipeline.rng import stream  # noqa: E402
from allocgen.pipeline.sources import load_source  # noqa: E402
from allocgen.pipeline.tiles import make_tiles  # noqa: E402
from make_fixtures import write_m3ed_like_pcd  # noqa: E402


def stats(ms: list[float]) -> str:
    if not ms:
        return "n/a"
    a = np.asarray(ms)
    return f"median {np.median(a):6.1f}  mean {a.mean():6.1f}  p95 {np.percentile(a, 95):6.1f} ms  (n={len(a)})"


def run(wf: Workflow, source: SourceConfig, cloud, n_tiles: int) -> None:
    size = np.asarray(wf.tile.size)
    times: dict[str, list[float]] = {"paths": [], "corridors": [], "labels": []}
    counts, rejects, segs, faces, vol_per_m = Counter(), Counter(), Counter(), [], []
    totals, efforts, feasible = [], [], []
    tiles, tile_rejects = make_tiles(wf.tile, source, cloud, wf.seed, 0, n_tiles)
    rejects.update(f"tiles:{r.reason.split(':')[0]}" for r in tile_rejects)
    for row, tile in enumerate(tiles):
        model = CollisionModel.build(tile.points, size, wf.tile.grid_resolution, wf.tile.safety_radius)
        queries, qrej = sample_queries(wf.queries, model, 3, wf.label.v_max, wf.label.a_max, stream(wf.seed, tile.tile_id, "queries"), row)
        rejects.update(f"queries:{r.reason}" for r in qrej)
        counts["queries"] += wf.queries.per_tile
        for q in queries:
            t0 = time.perf_counter()
            path = plan_path(wf.path, model, q, stream(wf.seed, tile.tile_id, q.index, "paths"))
            times["paths"].append(1000 * (time.perf_counter() - t0))
            if isinstance(path, str):
                rejects[f"paths:{path}"] += 1
                continue
            counts["path"] += 1
            t0 = time.perf_counter()
            corr = cover_path(wf.corridor, model.obstacles, size, wf.tile.safety_radius, path)
            times["corridors"].append(1000 * (time.perf_counter() - t0))
            if isinstance(corr, str):
                rejects[f"corridors:{corr}"] += 1
                continue
            counts["corridor"] += 1
            segs[corr.n_segments] += 1
            faces += [len(h) for h in corr.hpolys]
            length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
            vol_per_m.append(sum(volume(h) for h in corr.hpolys) / max(length, 1e-9))
            t0 = time.perf_counter()
            lab = label_corridor(wf.label, corr.hpolys, q.start, q.goal)
            times["labels"].append(1000 * (time.perf_counter() - t0))
            if isinstance(lab, str):
                rejects[f"labels:{lab}"] += 1
                continue
            counts["label"] += 1
            totals.append(lab.total_time)
            efforts.append(lab.control_effort)
            feasible.append(lab.qp_feasible)
    n = max(counts["queries"], 1)
    print(f"== {source.name} ({source.kind}): {len(tiles)} tiles, {counts['queries']} queries")
    for k, v in times.items():
        print(f"  {k:<10} {stats(v)}")
    print(f"  with a path {counts['path'] / n:.3f}   accepted corridor {counts['corridor'] / n:.3f}   "
          f"verified label {counts['label'] / n:.3f} (of corridors: {counts['label'] / max(counts['corridor'], 1):.3f})")
    print(f"  segments {dict(sorted(segs.items()))}")
    if faces:
        f = np.asarray(faces)
        hist = np.histogram(f, bins=[0, 10, 20, 30, 40, 51])[0]
        print(f"  faces per polytope: mean {f.mean():.1f}  p95 {np.percentile(f, 95):.0f}  max {f.max()}  "
              f"hist [0,10,20,30,40,50]: {hist.tolist()}")
        print(f"  corridor volume per metre of path: median {np.median(vol_per_m):.1f}  mean {np.mean(vol_per_m):.1f} m^3/m")
    if totals:
        print(f"  labels: mean total time {np.mean(totals):.2f} s  mean control effort {np.mean(efforts):.1f}  "
              f"qp_feasible {np.mean(feasible):.3f}")
    print(f"  rejects: {dict(sorted(rejects.items()))}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiles", type=int, default=4)
    ap.add_argument("--queries", type=int, default=25)
    ap.add_argument("--points", type=int, default=2_000_000, help="points of the M3ED-like fixture")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="workflow override, as for allocgen build (e.g. corridor.min_overlap=0.05)")
    ap.add_argument("--random-options", default="{}", help="options of the random source, as YAML")
    args = ap.parse_args()
    import yaml

    from allocgen.pipeline.workflow import apply_override, workflow_from_dict

    with tempfile.TemporaryDirectory() as tmp:
        pcd = Path(tmp) / "falcon_forest_bench_global.pcd"
        write_m3ed_like_pcd(str(pcd), args.points, seed=3)
        data = {"name": "bench", "seed": 1, "queries": {"per_tile": args.queries},
                "sources": [{"kind": "random", "name": "sim", "n_tiles": args.tiles, "options": yaml.safe_load(args.random_options)},
                            {"kind": "pcd", "name": "forest", "path": str(pcd), "n_tiles": args.tiles}]}
        for assignment in args.overrides:
            apply_override(data, assignment)
        wf = workflow_from_dict(data)
        print(f"corridor: {wf.corridor}")
        for source in wf.sources:
            cloud = None if source.kind == "random" else load_source(source, wf.base_dir)
            run(wf, source, cloud, args.tiles)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark of the collision model and the paths stage on random pillar tiles (one core).

Run: python tests/bench/bench_paths.py [--queries N] [--densities 5,20,40] [--iterations K] [--refine R]
     python tests/bench/bench_paths.py --quality     (path length vs refine_iterations)
     python tests/bench/bench_paths.py --knearest    (OMPL's k-nearest RRT*, for comparison)
     python tests/bench/bench_paths.py --against REV [--reps 3] [--against-dir DIR]
         per-query planning CPU time and path length of this tree vs revision REV (a `git worktree`), on the
         same queries of default random tiles and the forest fixture, alternating the two trees --reps times
Prints collision-model build time, point and segment queries per second, and per-query planning
time (median, mean, p95), the fraction of queries with a path and validity checks per second.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from allocgen.pipeline.collision import CollisionModel  # noqa: E402
from allocgen.pipeline.config import PathConfig, QueryConfig, TileConfig  # noqa: E402
from allocgen.pipeline.paths import CheckCounter, plan_path  # noqa: E402
from allocgen.pipeline.queries import sample_queries  # noqa: E402
from allocgen.pipeline.rng import stream  # noqa: E402
from tests import maps  # noqa: E402


def bench_model(points: np.ndarray, tc: TileConfig, rng: np.random.Generator) -> tuple[dict[str, float], CollisionModel]:
    t0 = time.perf_counter()
    model = CollisionModel.build(points, tc.size, tc.grid_resolution, tc.safety_radius)
    build = time.perf_counter() - t0
    half = np.asarray(tc.size) / 2
    xyz = rng.uniform(-half, half, size=(200_000, 3))
    t0 = time.perf_counter()
    model.points_free(xyz)
    pts = len(xyz) / (time.perf_counter() - t0)
    a = rng.uniform(-half, half, size=(20_000, 3))
    b = a + rng.normal(0, 1.0, size=a.shape)
    t0 = time.perf_counter()
    model.segments_free(a, b, 0.05)
    seg = len(a) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for i in range(2000):
        model.segments_free(a[i : i + 1], b[i : i + 1], 0.05)
    seg1 = 2000 / (time.perf_counter() - t0)
    # the planner's scalar motion checker (what OMPL calls), on 1.5 m motions
    from allocgen.pipeline.paths import _motion_checker

    c = CheckCounter()
    check = _motion_checker(model, 0.025, c)
    b15 = a + rng.normal(0, 1.0, size=a.shape)
    b15 = a + (b15 - a) / np.linalg.norm(b15 - a, axis=1)[:, None] * 1.5
    inside = np.all(np.abs(a) <= half, axis=1)
    aa, bb = a[inside].tolist(), b15[inside].tolist()
    t0 = time.perf_counter()
    for p, q in zip(aa, bb):
        check(p[0], p[1], p[2], q[0], q[1], q[2])
    dt = time.perf_counter() - t0
    motions = c.motions / dt
    point_checks = c.points / dt
    return {"build_s": build, "motion_checks_per_s": motions, "scalar_point_checks_per_s": point_checks,
            "points_per_s": pts, "segments_per_s": seg, "single_segment_calls_per_s": seg1,
            "free_fraction": model.free_fraction, "n_points": len(points)}, model


def run(pc: PathConfig, model, queries, seed, n, t, custom_motion: bool) -> dict[str, list]:
    out: dict[str, list] = {"time": [], "ok": [], "straight": [], "points": [], "plan_time": [], "iters": [],
                            "first": [], "reasons": []}
    for q in queries:
        c = CheckCounter()
        t0 = time.perf_counter()
        p = plan_path(pc, model, q, stream(seed, n, t, q.index, "paths"), counter=c, custom_motion=custom_motion)
        dt = time.perf_counter() - t0
        out["time"].append(dt)
        out["ok"].append(not isinstance(p, str))
        out["straight"].append(not isinstance(p, str) and len(p) == 2)
        if isinstance(p, str):
            out["reasons"].append(p)
        if c.iterations:
            out["points"].append(c.points)
            out["plan_time"].append(dt)
            out["iters"].append(c.iterations)
            out["first"].append(c.first_solution)
    return out


def summary(tag: str, r: dict[str, list]) -> str:
    arr = np.array(r["time"]) * 1e3
    checks = sum(r["points"]) / max(sum(r["plan_time"]), 1e-12)
    firsts = [f for f in r["first"] if f > 0]
    reasons = {x: r["reasons"].count(x) for x in sorted(set(r["reasons"]))}
    return (f"{tag}: queries={len(arr)} path_fraction={np.mean(r['ok']):.3f} straight={int(np.sum(r['straight']))} "
            f"median={np.median(arr):.1f} ms mean={arr.mean():.1f} ms p95={np.percentile(arr, 95):.1f} ms "
            f"checks/s={checks:.3g} iterations(mean)={np.mean(r['iters']) if r['iters'] else 0:.0f} "
            f"first_solution(median)={np.median(firsts) if firsts else -1:.0f} rejects={reasons}")


def quality(seed: int, refines: tuple[int, ...] = (0, 150, 300, 500, 1000, 4000)) -> None:
    """Path length after shortcutting vs the refinement budget, relative to the best found (same queries)."""
    tc = TileConfig()
    cases = []
    for n in (20, 40):
        for t in range(2):
            model = CollisionModel.build(maps.pillars(stream(seed, "quality", n, t), n), tc.size, tc.grid_resolution,
                                         tc.safety_radius)
            qs, _ = sample_queries(replace(QueryConfig(), per_tile=8), model, 3, 4.0, 6.0, stream(seed, n, t, "q"), 0)
            cases += [(model, q) for q in qs
                      if not model.segments_free(q.start[None, :, 0], q.goal[None, :, 0], 0.025)[0]]
    lengths, times = {}, {}
    for ref in refines:
        pc = replace(PathConfig(), refine_iterations=ref)
        lengths[ref], times[ref] = [], []
        for model, q in cases:
            t0 = time.perf_counter()
            p = plan_path(pc, model, q, stream(seed, q.index, "paths"))
            times[ref].append(time.perf_counter() - t0)
            length = np.nan if isinstance(p, str) else float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
            lengths[ref].append(length)
    best = np.nanmin(np.array([lengths[r] for r in refines]), axis=0)
    for ref in refines:
        x = np.array(lengths[ref]) / best
        print(f"refine_iterations={ref}: queries={len(x)} median={1e3 * np.median(times[ref]):.1f} ms "
              f"length/best mean={np.nanmean(x):.4f} p90={np.nanpercentile(x, 90):.3f} max={np.nanmax(x):.3f} "
              f"no_path={int(np.isnan(x).sum())}")


_AGAINST = r"""
import json, sys, time
import numpy as np
from dataclasses import replace
from allocgen.pipeline.collision import CollisionModel
from allocgen.pipeline.config import SourceConfig, Workflow
from allocgen.pipeline.paths import plan_path
from allocgen.pipeline.queries import sample_queries
from allocgen.pipeline.rng import stream
from allocgen.pipeline.tiles import make_tiles
kind, forest, n_tiles, per_tile = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
if kind == "forest":
    from allocgen.pipeline.sources import load_source
    src = SourceConfig(kind="pcd", name="forest", path=forest, n_tiles=n_tiles)
    cloud = load_source(src, ".")
else:
    src, cloud = SourceConfig(kind="random", name="sim", n_tiles=n_tiles), None
wf = Workflow(name="b", seed=5, sources=(src,))
size = np.asarray(wf.tile.size)
tiles, _ = make_tiles(wf.tile, src, cloud, wf.seed, 0, n_tiles)
work = []
for row, t in enumerate(tiles):
    m = CollisionModel.build(t.points, size, wf.tile.grid_resolution, wf.tile.safety_radius)
    # the queries of the baseline's own code: both trees plan the same start/goal pairs
    qs, _ = sample_queries(replace(wf.queries, per_tile=per_tile), m, 3, 4, 6, stream(wf.seed, t.tile_id, "queries"), row)
    work += [(m, q, t.tile_id) for q in qs]
for m, q, tid in work:  # untimed pass: imports, numba kernels loaded (a straight first query loads none)
    plan_path(wf.path, m, q, stream(wf.seed, tid, q.index, "paths"))
cpu, lengths = [], []
for m, q, tid in work:
    t0 = time.process_time()
    p = plan_path(wf.path, m, q, stream(wf.seed, tid, q.index, "paths"))
    cpu.append(time.process_time() - t0)
    lengths.append(-1.0 if isinstance(p, str) else float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()))
print(json.dumps({"cpu": cpu, "L": lengths, "starts": [q.start[:, 0].tolist() for _, q, _ in work]}))
"""


def against(rev: str, reps: int, keep_dir: str | None, n_tiles: int = 3, per_tile: int = 15) -> None:
    """Same queries planned by this tree and by revision `rev`, alternating; CPU time per query and path length."""
    import json
    import os
    import subprocess
    import tempfile

    repo = Path(__file__).resolve().parents[2]
    forest = repo / "data" / "fixtures" / "falcon_forest_fixture" / "falcon_forest_fixture.pcd"
    if not forest.exists():
        subprocess.run([sys.executable, str(repo / "tests" / "fixtures" / "make_fixtures.py"), str(forest.parent.parent)],
                       check=True, stdout=subprocess.DEVNULL)
    base = Path(keep_dir).resolve() if keep_dir else Path(tempfile.mkdtemp(prefix="bench_paths_")) / "baseline"
    if not base.exists():
        subprocess.run(["git", "worktree", "add", "--detach", str(base), rev], cwd=repo, check=True, capture_output=True)
    try:
        trees = {"baseline": base, "candidate": repo}
        # the queries come from the baseline tree's code; the candidate plans exactly those (queries may differ
        # between revisions, paths are compared on identical start/goal pairs)
        for kind in ("random", "forest"):
            runs: dict[str, list[dict]] = {k: [] for k in trees}
            for _ in range(reps):
                for name, tree in trees.items():
                    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
                    out = subprocess.run([sys.executable, "-c", _AGAINST, kind, str(forest), str(n_tiles), str(per_tile)],
                                         cwd=tree, env=env, capture_output=True, text=True, check=True)
                    runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
            sb, sc = runs["baseline"][0]["starts"], runs["candidate"][0]["starts"]
            same = [i for i, s in enumerate(sb) if i < len(sc) and np.allclose(s, sc[i])]
            med = {k: np.median([np.mean(np.array(r["cpu"])[same]) * 1e3 for r in v]) for k, v in runs.items()}
            Lb = np.array(runs["baseline"][0]["L"])[same]
            Lc = np.array(runs["candidate"][0]["L"])[same]
            ok = (Lb > 0) & (Lc > 0)
            print(f"== {kind}: {len(same)} identical start/goal pairs of {len(sb)}, {reps} alternating reps")
            print(f"  CPU ms per query (mean over queries, median over reps): baseline {med['baseline']:.2f}  "
                  f"candidate {med['candidate']:.2f}  -> {med['baseline'] / med['candidate']:.2f}x faster")
            print(f"  paths found {int((Lb > 0).sum())} -> {int((Lc > 0).sum())}; mean length {Lb[ok].mean():.4f} -> "
                  f"{Lc[ok].mean():.4f} m ({100 * (Lc[ok].mean() / Lb[ok].mean() - 1):+.3f} %), identical {int((Lb == Lc).sum())}")
    finally:
        if not keep_dir:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=repo, capture_output=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--queries", type=int, default=30, help="queries per tile")
    ap.add_argument("--tiles", type=int, default=2, help="tiles per density")
    ap.add_argument("--densities", default="5,20,40", help="pillars per tile")
    ap.add_argument("--iterations", type=int, default=None, help="override path.max_iterations")
    ap.add_argument("--refine", type=int, default=None, help="override path.refine_iterations")
    ap.add_argument("--baseline", type=int, default=5, help="queries per tile also planned with OMPL's own motion "
                    "validator + Python state checker (the naive baseline); 0 to skip")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--quality", action="store_true", help="only the path-length vs refine_iterations table")
    ap.add_argument("--knearest", action="store_true", help="OMPL's k-nearest RRT* instead of r-disc (comparison)")
    ap.add_argument("--against", default=None, metavar="REV", help="compare with git revision REV (see above)")
    ap.add_argument("--against-dir", default=None, help="keep REV's worktree here and reuse it")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    if args.against:
        against(args.against, args.reps, args.against_dir)
        return
    if args.knearest:
        import allocgen.pipeline.paths

        allocgen.pipeline.paths._KNEAREST = True
    if args.quality:
        quality(args.seed)
        return
    tc = TileConfig()
    pc = PathConfig()
    if args.iterations is not None:
        pc = replace(pc, max_iterations=args.iterations)
    if args.refine is not None:
        pc = replace(pc, refine_iterations=args.refine)
    qc = replace(QueryConfig(), per_tile=args.queries)
    total: dict[str, list] = {}
    fast_b: dict[str, list] = {}
    naive_b: dict[str, list] = {}
    print(f"path config: {pc}")
    for n in (int(x) for x in args.densities.split(",")):
        per: dict[str, list] = {}
        for t in range(args.tiles):
            rng = stream(args.seed, "bench", n, t)
            pts = maps.pillars(rng, n)
            stats, model = bench_model(pts, tc, rng)
            print(f"pillars={n} tile={t}: " + ", ".join(f"{k}={v:.4g}" for k, v in stats.items()))
            t0 = time.perf_counter()
            qs, rej = sample_queries(qc, model, 3, 4.0, 6.0, stream(args.seed, n, t, "queries"), t)
            print(f"  queries: {len(qs)} drawn, {len(rej)} rejected, {1e3 * (time.perf_counter() - t0):.1f} ms")
            r = run(pc, model, qs, args.seed, n, t, True)
            for k, v in r.items():
                per.setdefault(k, []).extend(v)
                total.setdefault(k, []).extend(v)
            if args.baseline:
                hard = [q for q in qs if not model.segments_free(q.start[None, :, 0], q.goal[None, :, 0], 0.025)[0]]
                sub = hard[: args.baseline]
                for store, custom in ((fast_b, True), (naive_b, False)):
                    r = run(pc, model, sub, args.seed, n, t, custom)
                    for k, v in r.items():
                        store.setdefault(k, []).extend(v)
        print("  " + summary(f"pillars={n}", per))
    print(summary("ALL", total))
    if naive_b:
        print(summary("baseline subset, custom motion validator", fast_b))
        print(summary("baseline subset, OMPL discrete validator + Python state checker", naive_b))
        ratio = np.median(naive_b["time"]) / np.median(fast_b["time"])
        print(f"speedup of the custom motion validator (median time ratio, same queries, same run): {ratio:.2f}x")


if __name__ == "__main__":
    main()

"""The corridors stage alone on real pipeline inputs: this tree against a git revision, same cases, same run.

    python tests/bench/bench_corridor_cases.py
        (what `make bench` runs) collects a small default random set (2 tiles x 20 queries) into a temporary
        folder and compares against `main` once
    python tests/bench/bench_corridor_cases.py collect WORKFLOW.yaml OUT.pkl [--shards 6]
        runs tiles, queries and paths of the workflow's first shards (this tree) and stores every
        (obstacles, path) that reaches the corridors stage, with the corridor config, tile size and radius
    python tests/bench/bench_corridor_cases.py compare CASES.pkl [CASES.pkl ...] --against REV [--reps 3]
        checks out REV with `git worktree` (removed afterwards, or kept in --baseline-dir), then for each
        case file runs `cover_path` over every case in a fresh process per tree, alternating baseline and
        candidate `--reps` times; prints CPU ms per query (process CPU time of the cover_path loop, numba
        cache warmed first: robust to other load on a shared machine), medians, their ratio, and whether
        every output is identical (the same reject reason, or the same polytopes bit for bit). Exit 1 if not.

Case files hold plain arrays and dicts only, so both trees read them with their own code.
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def collect(args: argparse.Namespace) -> int:
    sys.path.insert(0, str(REPO))
    from allocgen.pipeline import worker
    from allocgen.pipeline.rng import stream
    from allocgen.pipeline.shardwork import corridor_candidates, plan_shards
    from allocgen.pipeline.stages import STAGE
    from allocgen.pipeline.tiles import tile_collision_model
    from allocgen.pipeline.workflow import load_workflow

    wf = load_workflow(args.workflow)
    sample_queries, plan_path = (STAGE[s].load() for s in ("queries", "paths"))
    cases = []
    for spec in plan_shards(wf)[: args.shards]:
        cloud = None if spec.source.kind == "random" else worker._cloud(spec.source, wf.base_dir, "collect")
        res = corridor_candidates(wf, spec, cloud, until="paths")
        for row, tile in enumerate(res.tiles):
            model = tile.model if tile.model is not None else tile_collision_model(tile.points, wf.tile)
            queries, _ = sample_queries(wf.queries, model, wf.label.kappa, wf.label.v_max, wf.label.a_max,
                                        stream(wf.seed, tile.tile_id, "queries"), row)
            for q in queries:
                path = plan_path(wf.path, model, q, stream(wf.seed, tile.tile_id, q.index, "paths"))
                if not isinstance(path, str):
                    cases.append((model.obstacles, path))
    data = {"corridor": dataclasses.asdict(wf.corridor), "size": list(map(float, wf.tile.size)),
            "safety_radius": float(wf.tile.safety_radius), "cases": cases}
    with open(args.out, "wb") as f:
        pickle.dump(data, f)
    print(f"{len(cases)} cases -> {args.out}")
    return 0


def run(args: argparse.Namespace) -> int:
    """(child process) cover_path over a case file with the code of --tree; outputs and CPU time to --out."""
    import time

    import numpy as np

    sys.path.insert(0, args.tree)
    from allocgen.pipeline import corridors
    from allocgen.pipeline.config import CorridorConfig
    from allocgen.pipeline.corridors import cover_path

    if not Path(corridors.__file__).resolve().is_relative_to(Path(args.tree).resolve()):
        raise SystemExit(f"--tree {args.tree} imports {corridors.__file__}, not the tree's own code")

    with open(args.cases, "rb") as f:
        data = pickle.load(f)
    cfg = CorridorConfig(**data["corridor"])
    size, r = np.asarray(data["size"]), data["safety_radius"]
    # as the pipeline runs the stage: a tree with ObstacleSet makes one per tile (its cases share the tile's array)
    prepare = getattr(corridors, "ObstacleSet", None)
    for obstacles, path in data["cases"][:3]:  # numba cache load
        cover_path(cfg, prepare.of(obstacles) if prepare else obstacles, size, r, path)
    t0 = time.process_time()
    sets: dict[int, object] = {}
    out = []
    for obstacles, path in data["cases"]:
        if prepare and id(obstacles) not in sets:
            sets[id(obstacles)] = prepare.of(obstacles)
        out.append(cover_path(cfg, sets.get(id(obstacles), obstacles), size, r, path))
    cpu = time.process_time() - t0
    with open(args.out, "wb") as f:
        pickle.dump({"cpu": cpu, "out": [c if isinstance(c, str) else [np.asarray(h) for h in c.hpolys] for c in out]}, f)
    return 0


def differences(a: list, b: list) -> list[int]:
    """Indices of cases whose outputs differ (reason strings, or polytope arrays bit for bit)."""
    bad = []
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        if isinstance(x, str) or isinstance(y, str):
            same = x == y
        else:
            same = len(x) == len(y) and all(p.shape == q.shape and p.tobytes() == q.tobytes() for p, q in zip(x, y))
        if not same:
            bad.append(i)
    return bad


def compare(args: argparse.Namespace) -> int:
    def git(*cmd: str, cwd: Path = REPO) -> str:
        return subprocess.run(["git", *cmd], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()

    rev, head = git("rev-parse", "--short", args.against), git("rev-parse", "--short", "HEAD")
    dirty = git("status", "--porcelain", "--untracked-files=no")
    work = Path(tempfile.mkdtemp(prefix="bench-corr-"))
    keep = args.baseline_dir is not None
    base = Path(args.baseline_dir).resolve() if keep else work / "baseline"
    if not (keep and base.exists()):
        git("worktree", "add", "--detach", str(base), args.against)
    if git("rev-parse", "--short", "HEAD", cwd=base) != rev:
        raise SystemExit(f"{base} does not hold {args.against} ({rev})")
    # the editable install maps allocgen.pipeline onto this tree: link the baseline's own folders (bench_build)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_build import link_package

    link_package(base)
    status = 0
    try:
        trees = {"baseline": base, "candidate": REPO}
        print(f"baseline {args.against} ({rev}) vs candidate {head}{' + uncommitted changes' if dirty else ''}; "
              f"{args.reps} alternating reps, one process per run, CPU time of the cover_path loop")
        for cases in args.cases:
            with open(cases, "rb") as f:
                n = len(pickle.load(f)["cases"])
            ms: dict[str, list[float]] = {k: [] for k in trees}
            outs: dict[str, list] = {}
            for rep in range(args.reps):
                for name, tree in trees.items():
                    dest = work / f"{name}-{rep}.pkl"
                    subprocess.run([sys.executable, __file__, "run", str(cases), str(dest), "--tree", str(tree)],
                                   check=True, timeout=3600, cwd=tree)
                    with open(dest, "rb") as f:
                        res = pickle.load(f)
                    ms[name].append(1e3 * res["cpu"] / n)
                    outs[name] = res["out"]
            bad = differences(outs["baseline"], outs["candidate"])
            status |= bool(bad)
            med = {k: statistics.median(v) for k, v in ms.items()}
            print(f"== {cases}: {n} cases, {sum(not isinstance(c, str) for c in outs['candidate'])} corridors")
            for k, v in ms.items():
                print(f"  {k:<9} CPU ms per query: {' '.join(f'{x:6.2f}' for x in v)}  median {med[k]:6.2f}")
            print(f"  speed-up baseline / candidate: {med['baseline'] / med['candidate']:.2f}x")
            print(f"  outputs identical: {'yes, all' if not bad else 'NO'} ({n - len(bad)} of {n}"
                  + (f"; first differing cases {bad[:10]})" if bad else ")"))
        return status
    finally:
        if not keep:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=REPO, capture_output=True)
        shutil.rmtree(work, ignore_errors=True)


DEFAULT_WORKFLOW = """name: bench-corridors
seed: 5
sources:
  - kind: random
    name: sim
    n_tiles: 2
queries:
  per_tile: 20
shards:
  tiles_per_shard: 1
"""


def default(args: argparse.Namespace) -> int:
    work = Path(tempfile.mkdtemp(prefix="bench-corr-cases-"))
    (work / "random.yaml").write_text(DEFAULT_WORKFLOW)
    cases = work / "random.pkl"
    try:
        collect(argparse.Namespace(workflow=str(work / "random.yaml"), out=str(cases), shards=2))
        return compare(argparse.Namespace(cases=[str(cases)], against="main", reps=1, baseline_dir=None))
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd")
    c = sub.add_parser("collect")
    c.add_argument("workflow")
    c.add_argument("out")
    c.add_argument("--shards", type=int, default=6)
    m = sub.add_parser("compare")
    m.add_argument("cases", nargs="+")
    m.add_argument("--against", required=True, help="git revision to compare with (e.g. main)")
    m.add_argument("--reps", type=int, default=3)
    m.add_argument("--baseline-dir", default=None, help="keep the baseline worktree here and reuse it (warm numba cache)")
    r = sub.add_parser("run")
    r.add_argument("cases")
    r.add_argument("out")
    r.add_argument("--tree", required=True)
    args = ap.parse_args()
    return {"collect": collect, "compare": compare, "run": run, None: default}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())

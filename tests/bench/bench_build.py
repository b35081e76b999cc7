"""Build throughput on a LocalCluster, measured in the same run on the same workflow.

    python tests/bench/bench_build.py [--shards 8] [--queries 25]
        samples/s with 1 and 2 workers, identical samples, relabel time vs full build, per-stage time per query
    python tests/bench/bench_build.py --baseline REV --paper --queries 100 --budget 200 [--shards 4] [--cores 2]
        the same, at the paper's per-tile settings, plus workflows/paper.yaml extrapolated to hours on N cores
        (from the rates, from a cost model, and from a direct build of --paper-tiles tiles of each kind on N workers)
    python tests/bench/bench_build.py --baseline REV [--shards 8] [--queries 25] [--reps 3] [--sets random,forest]
        verified samples/s per core of this tree against revision REV (checked out with `git worktree` into a
        temporary folder and removed afterwards, or kept in --baseline-dir): builds with one worker, alternating
        baseline and candidate `--reps` times per set (each tree imports its own code), medians and their ratio
        by wall time and by the CPU time of the build's whole process tree (the figure to trust on a shared
        machine: other load stretches wall time, not CPU time), plus each tree's per-stage worker time per
        query from the manifests (wall clock of the stage calls: stretched by other load). Sets: `random`
        (default random tiles) and
        `forest` (the M3ED-like forest fixture data/fixtures/falcon_forest_fixture/, written by
        tests/fixtures/make_fixtures.py when missing, built as the demo builds it: kind m3ed with its poses,
        max_range 25, so only observed space is flown; a tree without the m3ed kind reads the same map file
        as kind pcd). Each tree runs one untimed build first, so numba's cache is warm for both.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py

REPO = Path(__file__).resolve().parents[2]
FOREST_SEQ = REPO / "data" / "fixtures" / "falcon_forest_fixture"
FOREST = FOREST_SEQ / "falcon_forest_fixture.pcd"
PAPER = REPO / "workflows" / "paper.yaml"


def paper_workflow() -> dict:
    import yaml

    return yaml.safe_load(PAPER.read_text())


def build(wf: Path, out: Path, *extra: str, tree: Path = REPO) -> float:
    return build_cpu(wf, out, *extra, tree=tree)[0]


def build_cpu(wf: Path, out: Path, *extra: str, tree: Path = REPO) -> tuple[float, float]:
    """(wall seconds, CPU seconds of the build's whole process tree: driver, scheduler, workers)."""
    import resource

    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": str(tree)}
    subprocess.run([sys.executable, "-m", f"{package(tree)}pipeline.cli", "build", str(wf), "--out", str(out), "--quiet", *extra],
                   cwd=tree, check=True, stdout=subprocess.DEVNULL, env=env)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def package(tree: Path) -> str:
    """The import prefix of a tree's modules: "allocgen." or, before the one namespace (e.g. 12ef9c1, where
    issue 23 was filed), "" (its top-level `pipeline` and `storage`, which the installed wheel does not claim)."""
    return "allocgen." if (tree / "allocgen" / "__init__.py").exists() else ""


def link_package(tree: Path) -> None:
    """Make `PYTHONPATH=tree` import the tree's own code. The installed (editable) `allocgen` maps
    allocgen.pipeline/storage onto *this* worktree's folders; another tree's `allocgen/` holds only `__init__.py`,
    so without links its `allocgen.pipeline` would silently be this tree's. Links as `build/lint` makes them (not
    in this tree, which the editable install already maps); then checks."""
    pkg = tree / "allocgen"
    for name in ("pipeline", "storage"):
        if tree.resolve() != REPO.resolve() and (pkg / "__init__.py").exists() and not (pkg / name).exists():
            (pkg / name).symlink_to(Path("..") / name)
    got = subprocess.run([sys.executable, "-c", f"import {package(tree)}pipeline.tiles as t; print(t.__file__)"], cwd=tree,
                         env={**os.environ, "PYTHONPATH": str(tree)}, check=True, capture_output=True, text=True).stdout
    if not Path(got.strip()).resolve().is_relative_to(tree.resolve()):
        raise SystemExit(f"{tree}: PYTHONPATH={tree} imports {got.strip()}, not the tree's own code")


def samples(folder: Path) -> dict[str, bytes]:
    manifest = json.loads((folder / "manifest.json").read_text())
    out = {}
    for e in manifest["shards"]:
        with h5py.File(folder / e["path"], "r") as f:
            out[e["id"]] = b"".join(f["samples"][k][()].tobytes() for k in sorted(f["samples"]))
    return out


def has_m3ed(tree: Path) -> bool:
    """The tree reads M3ED sequence folders (kind m3ed, observed space from the poses)."""
    return (tree / "pipeline" / "sources" / "m3ed.py").exists()


def workflow_text(kind: str, shards: int, queries: int, tree: Path = REPO, budget: int | None = None,
                  tiles_per_shard: int = 1) -> str:
    if kind == "forest" and has_m3ed(tree):
        source = (f"  - kind: m3ed\n    name: forest\n    path: {FOREST_SEQ}\n    n_tiles: {shards}\n"
                  "    options:\n      max_range: 25\n")
    elif kind == "forest":
        source = f"  - kind: pcd\n    name: forest\n    path: {FOREST}\n    n_tiles: {shards}\n"
    else:
        source = f"  - kind: random\n    name: sim\n    n_tiles: {shards}\n"
    extra = f"  max_per_tile: {budget}\n" if budget else ""
    return (f"name: bench\nseed: 5\nsources:\n{source}queries:\n  per_tile: {queries}\n{extra}shards:\n"
            f"  tiles_per_shard: {tiles_per_shard}\n")


def stage_ms(folder: Path, queries: int) -> dict[str, float]:
    manifest = json.loads((folder / "manifest.json").read_text())
    return {k: 1000 * sum(e["seconds"][k] for e in manifest["shards"]) / queries for k in manifest["shards"][0]["seconds"]}


def n_samples(folder: Path) -> int:
    return sum(e["n_samples"] for e in json.loads((folder / "manifest.json").read_text())["shards"])


def compare(args: argparse.Namespace, work: Path) -> int:
    base = work / "baseline"
    rev = subprocess.run(["git", "rev-parse", "--short", args.baseline], cwd=REPO, check=True, capture_output=True,
                         text=True).stdout.strip()
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, check=True, capture_output=True,
                          text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO, check=True,
                           capture_output=True, text=True).stdout.strip()
    keep = args.baseline_dir is not None
    if keep:
        base = Path(args.baseline_dir).resolve()
    if not (keep and base.exists()):
        subprocess.run(["git", "worktree", "add", "--detach", str(base), args.baseline], cwd=REPO, check=True,
                       capture_output=True)
    have = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=base, check=True, capture_output=True,
                          text=True).stdout.strip()
    if have != rev:
        raise SystemExit(f"{base} holds {have}, not {args.baseline} ({rev})")
    try:
        trees = {"baseline": base, "candidate": REPO}
        for tree in trees.values():
            link_package(tree)
        budget = args.budget
        summary: dict[str, dict[str, float]] = {}
        costs: dict[str, dict[str, tuple[float, float, float, float]]] = {}
        if "forest" in args.sets and not FOREST.exists():
            subprocess.run([sys.executable, str(REPO / "tests" / "fixtures" / "make_fixtures.py"), str(FOREST_SEQ.parent)],
                           check=True, stdout=subprocess.DEVNULL)
        print(f"baseline {args.baseline} ({rev}) vs candidate {head}{' + uncommitted changes' if dirty else ''}; "
              f"{args.shards} shards x 1 tile x {args.queries} queries per set, 1 worker, {args.reps} alternating reps")
        for kind in args.sets:
            wfs = {}
            for name, tree in trees.items():  # untimed: numba cache and OS file cache warm for both trees
                wfs[name] = work / f"{kind}-{name}.yaml"
                wfs[name].write_text(workflow_text(kind, args.shards, args.queries, tree, budget))
                small = work / f"{kind}-{name}-warm.yaml"
                small.write_text(workflow_text(kind, 1, 12, tree))
                build(small, work / f"warm-{kind}-{name}", "--workers", "1", tree=tree)
            rates: dict[str, list[float]] = {k: [] for k in trees}
            cpu_rates: dict[str, list[float]] = {k: [] for k in trees}
            last: dict[str, Path] = {}
            for r in range(args.reps):
                for name, tree in trees.items():
                    out = work / f"{kind}-{name}-{r}"
                    t, cpu = build_cpu(wfs[name], out, "--workers", "1", tree=tree)
                    rates[name].append(n_samples(out) / t)
                    cpu_rates[name].append(n_samples(out) / cpu)
                    last[name] = out
            print(f"== {kind}: verified samples/s per core, 1 worker"
                  + (f" (source kind: {', '.join(f'{k} ' + ('m3ed' if has_m3ed(t) else 'pcd') for k, t in trees.items())})"
                     if kind == "forest" else ""))
            for label, table in (("wall time of the whole build", rates),
                                 ("CPU time of the build's process tree (robust to other load)", cpu_rates)):
                med = {k: statistics.median(v) for k, v in table.items()}
                ratio = med["candidate"] / med["baseline"]
                print(f"  by {label}:")
                for k, v in table.items():
                    print(f"    {k:<9} runs {' '.join(f'{x:6.2f}' for x in v)}  median {med[k]:6.2f}  "
                          f"({n_samples(last[k])} samples of {args.shards * args.queries} queries)")
                print(f"    ratio candidate / baseline: {ratio:.2f}x")
            sb, sc = stage_ms(last["baseline"], args.shards * args.queries), stage_ms(last["candidate"], args.shards * args.queries)
            print("  stage time per query entering the pipeline [ms] (manifest, wall clock, last run): " + "  ".join(
                f"{k} {sb[k]:.1f} -> {sc.get(k, float('nan')):.1f}" for k in sb))
            print(f"  stage time per query, all stages: {sum(sb.values()):.1f} -> {sum(sc.values()):.1f} ms "
                  f"({sum(sb.values()) / max(sum(sc.values()), 1e-9):.2f}x)")
            diff = subprocess.run([sys.executable, str(REPO / "tests" / "bench" / "compare_datasets.py"), str(last["baseline"]),
                                   str(last["candidate"])], capture_output=True, text=True).stdout.strip().splitlines()
            print(f"  compare_datasets (last runs): {diff[0] if len(diff) == 1 else f'{len(diff)} differing items (first: {diff[0]})'}")
            summary[kind] = {k: statistics.median(v) for k, v in cpu_rates.items()}
            if args.paper:
                costs[kind] = cost_model(args, work, kind, trees, {k: n_samples(last[k]) for k in trees}, cpu_rates)
        if args.paper:
            paper_hours(args, summary, costs)
            paper_direct(args, work)
        return 0
    finally:
        if not keep:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=REPO, capture_output=True)


def cost_model(args: argparse.Namespace, work: Path, kind: str, trees: dict[str, Path], n_big: dict[str, int],
               cpu_rates: dict[str, list[float]]) -> dict[str, tuple[float, float, float, float]]:
    """Per tree, what a build's CPU time is made of, from three more builds of the set (medians of --reps), each of
    one query per tile: one tile, n = max(--shards, 2) tiles of a shard each, and the same tiles packed by the
    paper's tiles_per_shard: (fixed cost of a build, cost per shard, per tile with its first query, per further sample),
    the last from the timed builds. The same tiles in every layout (a tile's seed is its source's and index)."""
    out = {}
    n, per_shard_paper = max(args.shards, 2), max(int(paper_workflow()["shards"]["tiles_per_shard"]), 2)
    packed = -(-n // per_shard_paper)  # fewer shards than n, so the per-shard cost is defined
    for name, tree in trees.items():
        cpu = {}
        for label, tiles, per_shard in (("one", 1, 1), ("few", n, 1), ("packed", n, per_shard_paper)):
            wf = work / f"{kind}-{name}-{label}.yaml"
            wf.write_text(workflow_text(kind, tiles, 1, tree, tiles_per_shard=per_shard))
            runs = [build_cpu(wf, work / f"{kind}-{name}-{label}-{r}", "--workers", "1", tree=tree)[1] for r in range(args.reps)]
            cpu[label] = statistics.median(runs)
        per_shard = (cpu["few"] - cpu["packed"]) / (n - packed)
        per_tile = (cpu["few"] - cpu["one"]) / (n - 1) - per_shard
        fixed = cpu["one"] - per_shard - per_tile
        big = n_big[name] / statistics.median(cpu_rates[name])  # the timed builds: --shards tiles of a shard each
        per_sample = (big - fixed - args.shards * (per_shard + per_tile)) / max(n_big[name] - args.shards, 1)
        out[name] = (fixed, per_shard, per_tile, per_sample)
        print(f"  {name:<9} CPU of a build: fixed {out[name][0]:.2f} s + {per_shard:.3f} s per shard + {per_tile:.3f} s "
              f"per tile (with its first sample) + {1000 * per_sample:.1f} ms per further sample")
    return out


def paper_hours(args: argparse.Namespace, rates: dict[str, dict[str, float]],
                costs: dict[str, dict[str, tuple[float, float, float, float]]]) -> None:
    """workflows/paper.yaml extrapolated to hours on `--cores` cores, twice: its samples per source kind at the
    measured samples per CPU-second of whole builds (the per-build fixed cost included at the timed builds' size:
    an upper bound), and from the cost model (`cost_model`: the fixed cost once, every shard, every tile, every
    further sample); plus, for the candidate, each scanned source's one-time map cost (observation grid) measured
    on a synthetic flight of `--paper-points` points (tests/bench/bench_observation.py). Assumes CPU time adds up
    across cores."""
    wf = paper_workflow()
    per_tile = int(wf["queries"]["per_tile"])
    need = {"random": 0, "forest": 0}
    tiles = {"random": 0, "forest": 0}
    shards = {"random": 0, "forest": 0}  # shards never mix sources
    per_shard = int(wf["shards"]["tiles_per_shard"])
    n_maps = 0
    for src in wf["sources"]:
        kind = "random" if src["kind"] == "random" else "forest"
        need[kind] += int(src["n_tiles"]) * per_tile
        tiles[kind] += int(src["n_tiles"])
        shards[kind] += -(-int(src["n_tiles"]) // per_shard)
        n_maps += kind == "forest"
    out = subprocess.run([sys.executable, str(REPO / "tests" / "bench" / "bench_observation.py"), "--points",
                          str(args.paper_points), "--length", str(args.paper_points / 30_000_000 * 800), "--tiles", "5"],
                         cwd=REPO, check=True, capture_output=True, text=True).stdout
    grid = next(line for line in out.splitlines() if line.startswith("observation grid"))
    map_cpu = float(grid.split(":")[1].split("CPU-s")[0])
    print(f"== paper workflow (workflows/paper.yaml: {need['random']:,} random + {need['forest']:,} forest samples, "
          f"{n_maps} scanned maps) on {args.cores} cores")
    print(f"  one-time map cost (candidate), synthetic flight of {args.paper_points:,} points: {grid}")
    for name in ("baseline", "candidate"):
        if not all(name in rates.get(k, {}) for k in need):
            continue
        maps = n_maps * map_cpu if name == "candidate" else 0.0
        cpu = sum(need[k] / rates[k][name] for k in need) + maps
        print(f"  {name:<9} random {rates['random'][name]:6.2f}  forest {rates['forest'][name]:6.2f} samples/CPU-s  "
              f"-> {cpu / 3600:5.2f} CPU-h = {cpu / 3600 / args.cores:5.2f} h on {args.cores} cores (whole-build rates)")
        if all(name in costs.get(k, {}) for k in need):
            fixed = max(costs[k][name][0] for k in need)  # one build, one cluster
            cpu = fixed + maps + sum(shards[k] * costs[k][name][1] + tiles[k] * costs[k][name][2]
                                     + (need[k] - tiles[k]) * costs[k][name][3] for k in need)
            print(f"  {name:<9} cost model: {cpu / 3600:5.2f} CPU-h = {cpu / 3600 / args.cores:5.2f} h on {args.cores} cores")


def paper_direct(args: argparse.Namespace, work: Path) -> None:
    """The check of both extrapolations: workflows/paper.yaml's settings and mix (random and forest tiles alike, the
    forest fixture standing for the M3ED maps), `--paper-tiles` tiles of each kind, built by this tree on `--cores`
    workers; wall time scaled to the paper's samples, the fixed wall time of a one-sample build counted once. It
    measures what the cost model assumes: that CPU time adds up across busy cores."""
    import yaml

    if not FOREST.exists():
        subprocess.run([sys.executable, str(REPO / "tests" / "fixtures" / "make_fixtures.py"), str(FOREST_SEQ.parent)],
                       check=True, stdout=subprocess.DEVNULL)
    wf = paper_workflow()
    forest = {"kind": "m3ed", "name": "forest", "path": str(FOREST_SEQ), "n_tiles": args.paper_tiles,
              "options": {"max_range": 25}}
    wf["sources"] = [{"kind": "random", "name": "sim", "n_tiles": args.paper_tiles}, forest]
    need = sum(int(src["n_tiles"]) for src in paper_workflow()["sources"]) * int(wf["queries"]["per_tile"])
    direct, one = work / "paper-direct.yaml", work / "paper-one.yaml"
    direct.write_text(yaml.safe_dump(wf))
    one.write_text(workflow_text("random", 1, 1))
    fixed, _ = build_cpu(one, work / "paper-one", "--workers", str(args.cores))
    wall, cpu = build_cpu(direct, work / "paper-direct", "--workers", str(args.cores))
    got = n_samples(work / "paper-direct")
    hours = (fixed + (wall - fixed) * need / got) / 3600
    print(f"  candidate direct: {args.paper_tiles} random + {args.paper_tiles} forest tiles at the paper's settings on "
          f"{args.cores} workers: {got:,} samples in {wall:.1f} s wall ({cpu:.1f} CPU-s; a one-sample build {fixed:.1f} s) "
          f"-> {hours:5.2f} h on {args.cores} cores for {need:,} samples")


def scaling(args: argparse.Namespace, work: Path) -> int:
    wf = work / "wf.yaml"
    wf.write_text(workflow_text("random", args.shards, args.queries))
    t1 = build(wf, work / "w1", "--workers", "1")
    t2 = build(wf, work / "w2", "--workers", "2")
    same = samples(work / "w1") == samples(work / "w2")
    shutil.copytree(work / "w2", work / "relabel")
    tr = build(wf, work / "relabel", "--workers", "2", "--set", "label.w_t=10")
    n = n_samples(work / "w2")
    queries = args.shards * args.queries
    print(f"workflow: {args.shards} shards x 1 random tile x {args.queries} queries -> {n} samples ({queries - n} rejects)")
    print(f"1 worker : {t1:6.1f} s  {n / t1:6.2f} samples/s")
    print(f"2 workers: {t2:6.1f} s  {n / t2:6.2f} samples/s   speed-up {t1 / t2:.2f}x   identical samples: {same}")
    print(f"relabel (label.w_t changed, 2 workers): {tr:6.1f} s = {tr / t2:.2f} of the full build")
    print("stage time per query entering the pipeline (worker CPU, 2-worker build):")
    for k, v in stage_ms(work / "w2", queries).items():
        print(f"  {k:<10} {v:8.2f} ms")
    return 0 if same else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=int, default=8)
    ap.add_argument("--queries", type=int, default=25)
    ap.add_argument("--baseline", default=None, help="git revision to compare against (e.g. main, HEAD~3)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--baseline-dir", default=None,
                    help="keep the baseline worktree here and reuse it next time (its numba cache stays warm)")
    ap.add_argument("--sets", type=lambda s: s.split(","), default=["random", "forest"])
    ap.add_argument("--budget", type=int, default=None, help="queries.max_per_tile of the timed builds")
    ap.add_argument("--paper", action="store_true", help="with --baseline: also extrapolate workflows/paper.yaml to "
                    "hours (use --queries 100 --budget 200, the paper's per-tile settings)")
    ap.add_argument("--paper-points", type=int, default=10_000_000, help="points of the synthetic flight whose "
                    "observation grid stands for one scanned map's one-time cost")
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--paper-tiles", type=int, default=16, help="tiles of each kind in --paper's direct build")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_build_"))
    try:
        return compare(args, work) if args.baseline else scaling(args, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())

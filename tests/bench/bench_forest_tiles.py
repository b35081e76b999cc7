"""Tiles-stage CPU time per forest tile, this tree against another tree, in the same run, with identical results.

    python tests/bench/bench_forest_tiles.py [--against REV_OR_TREE] [--tiles 12] [--reps 2]

The forest set of `bench_build.py` (the M3ED-like fixture data/fixtures/falcon_forest_fixture/, kind m3ed,
max_range 25, seed 5, one tile per call as with `tiles_per_shard: 1`): `make_tiles` for tiles 0..N-1 in a
fresh subprocess per tree and rep (each imports its own tree's code; one untimed warm-up call first so numba's
cache is loaded), alternating the trees. --against takes a folder holding another checkout, or a git revision
(checked out with `git worktree` into a temporary folder, removed afterwards); both trees read this tree's
fixture. Prints the median CPU seconds per tile of each tree and their ratio, and checks that both trees
produced the same tiles (points, origin, observed fraction, collision model arrays) and reject reasons; exit 1
when they differ.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
FOREST_SEQ = REPO / "data" / "fixtures" / "falcon_forest_fixture"


def child(seq: str, n_tiles: int) -> None:
    """Run in a subprocess (PYTHONPATH: the tree under test): print a JSON line with CPU time and digests."""
    import numpy as np

    from allocgen.pipeline.config import SourceConfig, TileConfig
    from allocgen.pipeline.sources import load_source
    from allocgen.pipeline.tiles import make_tiles

    src = SourceConfig(kind="m3ed", name="forest", path=seq, n_tiles=n_tiles, options={"max_range": 25})
    cloud = load_source(src, "/")
    tc = TileConfig()
    make_tiles(tc, src, cloud, 99, 0, 1)  # warm-up: numba cache, crop index (a different seed: nothing shared)
    digests, cpu = [], 0.0
    for i in range(n_tiles):
        t0 = time.process_time()
        tiles, rejects = make_tiles(tc, src, cloud, 5, i, 1)
        cpu += time.process_time() - t0
        h = hashlib.sha256()
        for t in tiles:
            m = t.model
            for a in (t.points, t.origin, m.distance, m.free, m.obstacles, m.origin):
                h.update(np.ascontiguousarray(a).tobytes())
            h.update(repr((t.tile_id, t.observed_fraction, m.observed_fraction)).encode())
        for r in rejects:
            h.update(repr((r.tile, r.query, r.stage, r.reason)).encode())
        digests.append(h.hexdigest()[:16] + (" tile" if tiles else " reject: " + rejects[0].reason if rejects else ""))
    print(json.dumps({"cpu": cpu, "digests": digests}))


def run_tree(tree: Path, seq: Path, n_tiles: int) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_build import link_package  # the tree must import its own code, not this one's (see there)

    link_package(tree)
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", str(seq), str(n_tiles)], env=env,
                         cwd=str(tree), check=True, capture_output=True, text=True, timeout=1800)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--against", help="another checkout (a folder) or a git revision to compare with")
    ap.add_argument("--tiles", type=int, default=12)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], int(args.child[1]))
        return 0
    if not FOREST_SEQ.exists():
        subprocess.run([sys.executable, str(REPO / "tests" / "fixtures" / "make_fixtures.py"), str(FOREST_SEQ.parent)],
                       check=True, stdout=subprocess.DEVNULL, timeout=600)
    if args.against is None or Path(args.against).is_dir():
        return measure(Path(args.against).resolve() if args.against else None, args)
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "against"
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), args.against], cwd=REPO, check=True,
                       capture_output=True, timeout=300)
        try:
            return measure(tree, args)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=REPO, capture_output=True, timeout=300)


def measure(against: Path | None, args: argparse.Namespace) -> int:
    trees = {"this": REPO} if against is None else {"against": against, "this": REPO}
    cpu: dict[str, list[float]] = {k: [] for k in trees}
    digests: dict[str, list[str]] = {}
    for _ in range(args.reps):
        for name, tree in trees.items():
            res = run_tree(tree, FOREST_SEQ, args.tiles)
            cpu[name].append(res["cpu"] / args.tiles)
            digests[name] = res["digests"]
    print(f"forest tiles stage, {args.tiles} tiles (seed 5, kind m3ed, max_range 25), {args.reps} alternating reps, "
          "CPU s per tile (median):")
    for name, tree in trees.items():
        print(f"  {name:8s} {statistics.median(cpu[name]):7.3f}  ({', '.join(f'{v:.3f}' for v in cpu[name])})  {tree}")
    ok = True
    if "against" in trees:
        ratio = statistics.median(cpu["against"]) / statistics.median(cpu["this"])
        print(f"  ratio against/this: {ratio:.2f}x")
        same = digests["against"] == digests["this"]
        ok = same
        print(f"  identical tiles and reject reasons: {same}")
        if not same:
            for i, (a, b) in enumerate(zip(digests["against"], digests["this"])):
                if a != b:
                    print(f"    tile {i}: against {a} | this {b}")
    for i, d in enumerate(digests["this"]):
        print(f"  tile {i}: {d}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

"""Build throughput on a LocalCluster: samples/s with 1 and 2 workers, per-stage time per sample,
and relabel time against full build time, all measured in the same run on the same workflow.

    python tests/bench/bench_build.py [--shards 8] [--queries 25]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py

REPO = Path(__file__).resolve().parents[2]


def build(wf: Path, out: Path, *extra: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pipeline.cli", "build", str(wf), "--out", str(out), "--quiet", *extra],
                   cwd=REPO, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def samples(folder: Path) -> dict[str, bytes]:
    manifest = json.loads((folder / "manifest.json").read_text())
    out = {}
    for e in manifest["shards"]:
        with h5py.File(folder / e["path"], "r") as f:
            out[e["id"]] = b"".join(f["samples"][k][()].tobytes() for k in sorted(f["samples"]))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=int, default=8)
    ap.add_argument("--queries", type=int, default=25)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_build_"))
    wf = work / "wf.yaml"
    wf.write_text(f"name: bench\nseed: 5\nsources:\n  - kind: random\n    name: sim\n    n_tiles: {args.shards}\n"
                  f"queries:\n  per_tile: {args.queries}\nshards:\n  tiles_per_shard: 1\n")
    try:
        t1 = build(wf, work / "w1", "--workers", "1")
        t2 = build(wf, work / "w2", "--workers", "2")
        same = samples(work / "w1") == samples(work / "w2")
        shutil.copytree(work / "w2", work / "relabel")
        tr = build(wf, work / "relabel", "--workers", "2", "--set", "label.w_t=10")
        manifest = json.loads((work / "w2" / "manifest.json").read_text())
        n = sum(e["n_samples"] for e in manifest["shards"])
        queries = args.shards * args.queries
        stage = {k: sum(e["seconds"][k] for e in manifest["shards"]) for k in manifest["shards"][0]["seconds"]}
        print(f"workflow: {args.shards} shards x 1 random tile x {args.queries} queries -> {n} samples ({queries - n} rejects)")
        print(f"1 worker : {t1:6.1f} s  {n / t1:6.2f} samples/s")
        print(f"2 workers: {t2:6.1f} s  {n / t2:6.2f} samples/s   speed-up {t1 / t2:.2f}x   identical samples: {same}")
        print(f"relabel (label.w_t changed, 2 workers): {tr:6.1f} s = {tr / t2:.2f} of the full build")
        print("stage time per query entering the pipeline (worker CPU, 2-worker build):")
        for k, v in stage.items():
            print(f"  {k:<10} {1000 * v / queries:8.2f} ms")
        return 0 if same else 1
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())

"""Object storage against local disk, same run, alternating, on a SeaweedFS server it starts on 127.0.0.1:

- build: samples/s per CPU second of a small random workflow built into the bucket vs onto local disk
  (driver + its LocalCluster worker, CPU time of this process and its children);
- reader: the time to open a ShardDataset from the bucket with a cold cache (downloading every shard into the
  content-addressed cache), a warm one (the cache holds them) and from the local folder, then samples/s of random
  batches of 64 from each (the first batches of a cold open read what it just downloaded);
- the alternative the reader does not use: ranged reads of the shards through h5py's file-object support (s3fs),
  to show why shards are downloaded whole.

    .venv/bin/python tests/bench/bench_object_store.py [--rounds 2] [--tiles 4] [--per-tile 8] [--batches 200]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE.parent.parent)]


def cpu() -> float:
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def read_batches(ds, batches: int, rng: np.random.Generator, size: int = 64) -> int:
    n = 0
    for _ in range(batches):
        idx = rng.integers(0, len(ds), size)
        ds.get_batch(idx)
        n += size
    return n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--tiles", type=int, default=4)
    ap.add_argument("--per-tile", type=int, default=8)
    ap.add_argument("--batches", type=int, default=200)
    args = ap.parse_args()
    from helpers import cli, random_workflow
    from s3server import start_seaweedfs

    tmp = Path(tempfile.mkdtemp(prefix="bench-s3-"))
    server = start_seaweedfs(tmp / "weed")
    os.environ.update(server.env)
    try:
        (tmp / "wf.yaml").write_text(random_workflow("bench", 3, args.tiles, args.per_tile))
        build = {"local": [], "bucket": []}
        for r in range(args.rounds):
            for where in (("local", "bucket") if r % 2 == 0 else ("bucket", "local")):
                out = str(tmp / f"local-{r}") if where == "local" else server.url(f"bench-{r}")
                c0, w0 = cpu(), time.perf_counter()
                res = cli("build", tmp / "wf.yaml", "--out", out, "--workers", "1", "--quiet")
                assert res.rc == 0, res.err
                n = int(res.out.split("built ")[1].split(" samples")[0])
                build[where].append((n / (cpu() - c0), n / (time.perf_counter() - w0)))
        # the reader on a larger synthetic dataset (shards as the build writes them)
        from allocgen.storage.dataset import ShardDataset
        from synthetic import make_dataset

        local = tmp / "reader"
        make_dataset(local, n_shards=8, n_tiles=4, per_tile=100)
        c = server.client()
        for p in sorted(local.rglob("*"), key=lambda p: p.name == "manifest.json"):
            if p.is_file():
                c.upload_file(str(p), server.bucket, f"reader/{p.relative_to(local).as_posix()}")
        url = server.url("reader")
        read: dict[str, list] = {"local": [], "cold": [], "warm": [], "ranged": []}
        opened: dict[str, list] = {"local": [], "cold": [], "warm": []}
        for r in range(args.rounds):
            cache = tmp / f"cache-{r}"
            for kind in ("local", "cold", "warm", "ranged"):
                rng = np.random.default_rng(r)
                c0, w0 = cpu(), time.perf_counter()
                if kind == "ranged":
                    n = ranged(url, args.batches // 4, rng, server)
                    read[kind].append((n / (cpu() - c0), n / (time.perf_counter() - w0)))
                    continue
                ds = ShardDataset(local) if kind == "local" else ShardDataset(url, cache_dir=cache)
                opened[kind].append((cpu() - c0, time.perf_counter() - w0))  # open: cold includes the downloads
                c0, w0 = cpu(), time.perf_counter()
                n = read_batches(ds, args.batches, rng)
                ds.close()
                read[kind].append((n / (cpu() - c0), n / (time.perf_counter() - w0)))
            shutil.rmtree(cache, ignore_errors=True)

        def best(rows):  # the best round: the least disturbed by the other engineers' jobs on the machine
            return max(x[0] for x in rows), max(x[1] for x in rows)

        bl, bb = best(build["local"]), best(build["bucket"])
        print(f"build  local {bl[0]:8.2f} samples/CPU-s {bl[1]:7.2f} samples/s | bucket {bb[0]:8.2f} samples/CPU-s "
              f"{bb[1]:7.2f} samples/s | bucket/local {bb[0] / bl[0]:.2f} (CPU) {bb[1] / bl[1]:.2f} (wall)")
        mb = sum(p.stat().st_size for p in (local / "shards").iterdir()) / 1e6
        for kind in ("local", "cold", "warm"):
            o = min(x[0] for x in opened[kind]), min(x[1] for x in opened[kind])
            print(f"open   {kind:<6} {o[0]:6.2f} CPU-s {o[1]:6.2f} s  (8 shards, {mb:.1f} MB)")
        rl = best(read["local"])
        for kind in ("cold", "warm", "ranged"):
            rk = best(read[kind])
            print(f"reader {kind:<6} {rk[0]:9.0f} samples/CPU-s {rk[1]:9.0f} samples/s | local {rl[0]:9.0f} / {rl[1]:9.0f} "
                  f"| {kind}/local {rk[0] / rl[0]:.2f} (CPU) {rk[1] / rl[1]:.2f} (wall)")
    finally:
        server.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def ranged(url: str, batches: int, rng: np.random.Generator, server) -> int:
    """Random batches read straight from the objects by HTTP range requests (h5py on s3fs file objects)."""
    import json

    import fsspec
    import h5py

    fs = fsspec.filesystem("s3", endpoint_url=server.endpoint, key=server.env["AWS_ACCESS_KEY_ID"],
                           secret=server.env["AWS_SECRET_ACCESS_KEY"])
    base = url[len("s3://"):]
    manifest = json.loads(fs.cat(f"{base}/manifest.json"))
    files = [h5py.File(fs.open(f"{base}/{e['path']}", "rb", block_size=1 << 18), "r") for e in manifest["shards"]]
    counts = [f["samples/hpolys"].shape[0] for f in files]
    n = 0
    for _ in range(batches):
        for _k in range(64):
            s = int(rng.integers(0, len(files)))
            row = int(rng.integers(0, counts[s]))
            files[s]["samples/hpolys"][row]
            files[s]["samples/coeffs"][row]
            n += 1
    for f in files:
        f.close()
    return n


if __name__ == "__main__":
    main()

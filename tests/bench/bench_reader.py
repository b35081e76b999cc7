"""Reader benchmark: random batches of 256 from >= 100,000 synthetic samples (M_max 10, F_max 50).

Compares ShardDataset against the seed repo's pattern (one HDF5 group `idx_{i}` per sample with
stacked_state (9,2), stacked_hpolys (50,4,M), traj_times (M); the file reopened for every item),
implemented here on the same data, in the same run.

    python tests/bench/bench_reader.py [--folder DIR] [--n 100000] [--compressions none,gzip] [--chunk-rows 64]

Prints samples/s of both, the ratio, and bytes per sample on disk; also the cost of a bounded number of
open shards (max_open_shards = 64 and --max-open, both below the shard count, against unbounded, the same
random batches) and the open time with verify="sha256". Data is generated once into
--folder (default: a temp folder, deleted afterwards) and reused when present. Figures are for a warm
page cache (the files were just written or read).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from allocgen.storage.dataset import ShardDataset, collate_batch  # noqa: E402
from allocgen.storage.manifest import Manifest, shard_entry  # noqa: E402
from allocgen.storage.shard import write_shard_arrays  # noqa: E402
from synthetic import make_shard_arrays  # noqa: E402

M_MAX, F_MAX, TILES_PER_SHARD, PER_TILE, BATCH = 10, 50, 4, 100, 256


def build(folder: Path, n: int, compression: str, chunk_rows: int = 64) -> float:
    """Write the dataset (skipped when a manifest with n samples exists); returns seconds spent."""
    if (folder / "manifest.json").exists() and Manifest.load(folder).n_samples >= n:
        return 0.0
    t0 = time.perf_counter()
    m = Manifest(name=f"bench-{compression}", workflow={"bench": True})
    per_shard = TILES_PER_SHARD * PER_TILE
    for k in range((n + per_shard - 1) // per_shard):
        sid = f"s{k:05d}"
        meta, arrays = make_shard_arrays(k, sid, TILES_PER_SHARD, PER_TILE, M_MAX, F_MAX, 3)
        info = write_shard_arrays(folder / "shards" / f"{sid}.h5", meta, arrays, compression=compression,
                                  chunk_rows=chunk_rows)
        m.upsert_shard(shard_entry(sid, info, meta.keys, tiles=list(arrays["tiles"]["tile_id"])))
    m.save(folder)
    return time.perf_counter() - t0


def build_seed_file(path: Path, ds: ShardDataset) -> float:
    """The seed repo's layout of the same samples: /idx_{i}/{stacked_state, stacked_hpolys, traj_times}."""
    if path.exists():
        return 0.0
    t0 = time.perf_counter()
    tmp = path.with_suffix(".tmp")
    with h5py.File(tmp, "w") as f:
        for lo in range(0, len(ds), 4096):
            idx = list(range(lo, min(len(ds), lo + 4096)))
            a = ds.get_batch(idx)  # allocnet layout, padded
            M = ds_native_segments(ds, idx)
            for j, i in enumerate(idx):
                g = f.create_group(f"idx_{i}")
                g["stacked_state"] = a["stacked_state"][j].numpy()
                g["stacked_hpolys"] = a["stacked_hpolys"][j, :, :, : M[j]].numpy()
                g["traj_times"] = a["traj_times"][j, : M[j]].numpy()
    tmp.rename(path)
    return time.perf_counter() - t0


def ds_native_segments(ds: ShardDataset, idx: list[int]) -> np.ndarray:
    native = ds.subset(ds.global_indices)
    native.layout = "native"
    return native.get_batch(idx)["n_segments"].numpy()


def seed_read(path: Path, i: int) -> dict[str, np.ndarray]:
    """Seed repo pattern: open the file for every item, read one group, close."""
    with h5py.File(path, "r") as f:
        g = f[f"idx_{i}"]
        return {"stacked_state": g["stacked_state"][()], "stacked_hpolys": g["stacked_hpolys"][()],
                "traj_times": g["traj_times"][()]}


def rate(fn, n_items: int) -> float:
    t0 = time.perf_counter()
    fn()
    return n_items / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", type=Path, default=None)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--compressions", default="none,gzip")
    ap.add_argument("--chunk-rows", type=int, default=64, help="chunk rows along N of compressed datasets")
    ap.add_argument("--batches", type=int, default=100, help="random batches of 256 timed per configuration")
    ap.add_argument("--seed-items", type=int, default=3000, help="items timed with the seed pattern")
    ap.add_argument("--max-open", type=int, default=16, help="a max_open_shards smaller than the shard count")
    args = ap.parse_args()
    base = args.folder or Path(tempfile.mkdtemp(prefix="bench_reader_"))
    rng = np.random.default_rng(0)
    try:
        results = {}
        for comp in args.compressions.split(","):
            folder = base / (comp if comp == "none" or args.chunk_rows == 64 else f"{comp}-c{args.chunk_rows}")
            secs = build(folder, args.n, comp, args.chunk_rows)
            files = sorted((folder / "shards").glob("*.h5"))
            n = Manifest.load(folder).n_samples
            nbytes = sum(p.stat().st_size for p in files)
            print(f"[{comp}] {n} samples in {len(files)} shards; {nbytes / n:.0f} bytes/sample on disk; "
                  f"written in {secs:.1f} s ({n / secs if secs else float('nan'):.0f} samples/s)")
            results[comp] = {}
            for layout in ("allocnet", "native"):
                t0 = time.perf_counter()
                ds = ShardDataset(folder, layout=layout)
                ds.get_batch(np.arange(0, len(ds), 100))  # first touch of every shard: open, map, load small fields
                if layout == "native":
                    print(f"[{comp}] dataset open + first touch of all {len(files)} shards: "
                          f"{time.perf_counter() - t0:.2f} s (once per process)")
                perm = rng.permutation(len(ds))
                batches = [perm[k * BATCH : (k + 1) * BATCH] for k in range(args.batches)]
                r = rate(lambda: [ds.get_batch(b) for b in batches], args.batches * BATCH)
                results[comp][layout] = r
                print(f"[{comp}] get_batch random {BATCH} ({layout}): {r:,.0f} samples/s")
            # the cost of bounded open files: the same random batches with at most `max_open` shards open
            # (least recently used closed) against unbounded, same run
            perm = rng.permutation(n)
            batches = [perm[k * BATCH : (k + 1) * BATCH] for k in range(args.batches)]
            # interleaved batch by batch, so a change in machine load hits every configuration alike
            readers = {m: ShardDataset(folder, max_open_shards=m) for m in (None, 64, args.max_open)}
            seconds = dict.fromkeys(readers, 0.0)
            for ds_m in readers.values():
                ds_m.get_batch(np.arange(0, len(ds_m), 100))
            for b in batches:
                for m, ds_m in readers.items():
                    t0 = time.perf_counter()
                    ds_m.get_batch(b)
                    seconds[m] += time.perf_counter() - t0
            bounded = {m: args.batches * BATCH / sec for m, sec in seconds.items()}
            for ds_m in readers.values():
                ds_m.close()
            for max_open in (64, args.max_open):
                print(f"[{comp}] get_batch random {BATCH} (native), max_open_shards={max_open} of {len(files)} shards: "
                      f"{bounded[max_open]:,.0f} samples/s, unbounded {bounded[None]:,.0f} samples/s "
                      f"(ratio {bounded[max_open] / bounded[None]:.2f})")
            t0 = time.perf_counter()
            ShardDataset(folder, verify="sha256")
            print(f"[{comp}] dataset open with verify='sha256': {time.perf_counter() - t0:.2f} s")
            from torch.utils.data import DataLoader

            dl = DataLoader(ds, batch_size=BATCH, shuffle=True, collate_fn=collate_batch)
            it = iter(dl)
            r = rate(lambda: [next(it) for _ in range(min(args.batches, len(dl)))], min(args.batches, len(dl)) * BATCH)
            results[comp]["dataloader"] = r
            print(f"[{comp}] DataLoader(batch_size={BATCH}, shuffle, collate_batch, 0 workers, native): {r:,.0f} samples/s")
        # the seed pattern, on the same samples (allocnet tensors of the first configuration)
        first = base / args.compressions.split(",")[0]
        seed_path = base / "seed_layout.h5"
        secs = build_seed_file(seed_path, ShardDataset(first, layout="allocnet"))
        items = rng.integers(0, args.n, args.seed_items)
        seed_read(seed_path, 0)
        r_seed = rate(lambda: [seed_read(seed_path, int(i)) for i in items], len(items))
        print(f"[seed pattern] {seed_path.stat().st_size / args.n:.0f} bytes/sample; written in {secs:.1f} s; "
              f"reopen per item: {r_seed:,.0f} samples/s")
        for comp, rs in results.items():
            for layout, r in rs.items():
                print(f"ratio [{comp}] {layout} / seed pattern: {r / r_seed:,.1f}x")
    finally:
        if args.folder is None:
            shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()

"""The reader against its version at a git revision, same data, same run, CPU time: random batches of 256.

    python tests/bench/compare_reader.py [--against main] [--folder DIR] [--n 100000] [--batches 100] [--rounds 5]

The baseline is `storage/dataset.py` as it is at REV (`git show`), loaded as its own module beside the
current one; both read the same uncompressed and gzip folders (tests/bench/bench_reader.py's data) in
alternating rounds, each a fresh dataset (first touch: open + small fields, timed apart) and then the same
random batches. Prints CPU seconds per 1,000 samples of each and the ratio current / baseline.
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "tests" / "bench")]

from bench_reader import BATCH, build  # noqa: E402

from allocgen.storage import dataset as current  # noqa: E402


def baseline_module(rev: str, where: Path):
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:storage/dataset.py"], capture_output=True,
                         text=True, check=True).stdout
    path = where / "dataset_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("dataset_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["dataset_baseline"] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", default="main")
    ap.add_argument("--folder", type=Path, default=None)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--batches", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--compressions", default="none,gzip")
    args = ap.parse_args()
    base = args.folder or Path(tempfile.mkdtemp(prefix="compare_reader_"))
    try:
        old = baseline_module(args.against, Path(tempfile.mkdtemp(prefix="baseline_")))
        for comp in args.compressions.split(","):
            folder = base / comp
            build(folder, args.n, comp)
            mods = {"current": current, args.against: old}
            batch_cpu, touch_cpu = dict.fromkeys(mods, 0.0), dict.fromkeys(mods, 0.0)
            rng = np.random.default_rng(0)
            n_items = 0
            for _ in range(args.rounds):
                n = None
                for name, mod in mods.items():  # alternating, so load changes hit both alike
                    t0 = time.process_time()
                    ds = mod.ShardDataset(folder)
                    ds.get_batch(np.arange(0, len(ds), 100))
                    touch_cpu[name] += time.process_time() - t0
                    n = len(ds)
                    ds.close()
                perm = rng.permutation(n)
                batches = [perm[k * BATCH:(k + 1) * BATCH] for k in range(args.batches)]
                readers = {name: mod.ShardDataset(folder) for name, mod in mods.items()}
                for ds in readers.values():
                    ds.get_batch(np.arange(0, len(ds), 100))
                for b in batches:  # interleaved batch by batch
                    for name, ds in readers.items():
                        t0 = time.process_time()
                        ds.get_batch(b)
                        batch_cpu[name] += time.process_time() - t0
                for ds in readers.values():
                    ds.close()
                n_items += args.batches * BATCH
            per = {k: v / n_items * 1000 for k, v in batch_cpu.items()}
            print(f"[{comp}] random batches of {BATCH}, {n_items} samples each: current {per['current'] * 1000:.1f} ms CPU "
                  f"per 1000 samples, {args.against} {per[args.against] * 1000:.1f} ms; ratio current/{args.against} "
                  f"{per['current'] / per[args.against]:.2f}")
            print(f"[{comp}] open + first touch of every shard ({args.rounds} rounds): current {touch_cpu['current']:.2f} s "
                  f"CPU, {args.against} {touch_cpu[args.against]:.2f} s; ratio {touch_cpu['current'] / touch_cpu[args.against]:.2f}")
    finally:
        if args.folder is None:
            shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()

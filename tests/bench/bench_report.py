"""`allocgen report` cost on a synthetic larger dataset: time of gathering the numbers, of the whole
report (figures + HTML), and of `validate_dataset` alone (the baseline, measured in the same run; the
report runs it too, so report/validate is the overhead factor of the report over validation).

The dataset is a tiny real build whose shards are copied with fresh tile and shard ids.

    python tests/bench/bench_report.py [--copies 40]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

WORKFLOW = "name: bench\nseed: 5\nsources:\n  - kind: random\n    name: sim\n    n_tiles: 2\nqueries:\n  per_tile: 25\n" \
           "shards:\n  tiles_per_shard: 1\n"


def main() -> int:
    from allocgen.pipeline.cli import main as cli
    from allocgen.pipeline.report import gather, write_report
    from allocgen.storage.summary import open_dataset
    from allocgen.storage.manifest import Manifest, shard_entry
    from allocgen.storage.shard import ShardMeta, read_shard, write_shard_arrays
    from allocgen.storage.validate import validate_dataset
    import allocgen.storage.dataset  # noqa: F401 - torch's one-off import (~2 s) is not the report's cost

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--copies", type=int, default=40, help="copies of each built shard")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "wf.yaml").write_text(WORKFLOW)
        assert cli(["build", str(root / "wf.yaml"), "--out", str(root / "seed"), "--workers", "1", "--quiet"]) == 0
        seed = Manifest.load(root / "seed")
        big = root / "big"
        (big / "shards").mkdir(parents=True)
        m = Manifest(name="bench")
        for e in seed.shards:
            data = read_shard(root / "seed" / e["path"])
            tile_ids = list(data["tiles"]["tile_id"])
            for c in range(args.copies):
                sid = f"{e['id']}-c{c:03d}"
                data["tiles"]["tile_id"] = [f"{t}-c{c:03d}" for t in tile_ids]
                meta = ShardMeta.from_attrs(data["attrs"] | {"shard_id": sid})
                info = write_shard_arrays(big / "shards" / f"{sid}.h5", meta, data)
                m.upsert_shard(shard_entry(sid, info, meta.keys, tiles=data["tiles"]["tile_id"]) | {"seconds": e.get("seconds", {}), "rejects": {}})
        m.save(big)
        n = m.n_samples
        t0 = time.perf_counter()
        problems = validate_dataset(big)
        t_val = time.perf_counter() - t0
        t0 = time.perf_counter()
        gather(open_dataset(big))
        t_gather = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_report(open_dataset(big), root / "rep")
        t_rep = time.perf_counter() - t0
    print(f"dataset: {len(m.shards)} shards, {n} samples, validation problems: {len(problems)}")
    print(f"validate_dataset (baseline): {t_val:.2f} s  ({n / t_val:.0f} samples/s)")
    print(f"gather (validate + numbers): {t_gather:.2f} s  ratio to validate {t_gather / t_val:.2f}")
    print(f"full report (+figures, HTML): {t_rep:.2f} s  ratio to validate {t_rep / t_val:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

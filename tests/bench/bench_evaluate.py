"""The benchmark scorer's speed: problems scored per second per core (process CPU time) on a dataset's corridors
(default the demo: `make demo`), for the reference labels and 0.8x the reference times (a harder, partly
infeasible allocation), with the scorer's QP engine (DAQP) and, as the baseline in the same run, the labeler's
(OSQP), alternating runs. A "problem" is one sample through `pipeline.evaluate.score`: the dataset opened and
split, its rows read, the fixed-time QP solved and the result verified. Also checks both engines agree.

    .venv/bin/python tests/bench/bench_evaluate.py [DATASET] [--split all] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def main() -> int:
    import allocgen.storage.dataset  # noqa: F401 - torch's one-off import is not the scorer's cost
    from allocgen.pipeline.evaluate import score
    from allocgen.storage.problems import read_rows, split_samples

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?", default=str(REPO / "data" / "demo"))
    ap.add_argument("--split", default="all", choices=("train", "val", "test", "all"))
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    folder = Path(args.dataset)
    if not (folder / "manifest.json").is_file():
        print(f"{folder}: no dataset (build the demo with `make demo`)", file=sys.stderr)
        return 2
    s = split_samples(folder, args.split)
    keys, times = [], []
    for sid, rows in s.selected.items():
        keys += [f"{sid}:{r}" for r in rows.tolist()]
        times.append(read_rows(s, sid, rows).fields["ref_times"].astype(np.float64))
    ref = np.concatenate(times)
    score(folder, keys, ref, split=args.split)  # compiled kernels loaded, caches warm
    print(f"dataset {folder}, {args.split} split: {len(keys)} problems; CPU time per run, {args.repeats} alternating runs")
    for label, t in (("reference", ref), ("0.8x reference", 0.8 * ref)):
        cpu: dict[str, list[float]] = {"daqp": [], "osqp": []}
        reps = {}
        for _ in range(args.repeats):
            for solver in ("daqp", "osqp"):
                t0 = time.process_time()
                reps[solver] = score(folder, keys, t, split=args.split, solver=solver)
                cpu[solver].append(time.process_time() - t0)
        a, b = reps["daqp"], reps["osqp"]
        same = [x.success for x in a.samples] == [x.success for x in b.samples]
        rate = {k: len(keys) / min(v) for k, v in cpu.items()}
        print(f"  {label:<15} daqp {rate['daqp']:7.0f} problems/s/core (best of {args.repeats}: {min(cpu['daqp']):.2f} s)  "
              f"osqp {rate['osqp']:6.0f}/s ({min(cpu['osqp']):.2f} s)  ratio {rate['daqp'] / rate['osqp']:.1f}x  "
              f"succ {a.overall.succ_rate:.3f} (osqp {b.overall.succ_rate:.3f}, same samples: {same})")
    print("command: .venv/bin/python tests/bench/bench_evaluate.py " + " ".join(sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

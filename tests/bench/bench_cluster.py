"""What per-build TLS costs the local cluster: start-up, task round trips and result transfer of a
LocalCluster with the per-build credentials of `allocgen build` (`pipeline.driver.build_security`) against plain
TCP (what it started before), measured in the same run, interleaved, best of `--repeat`.

    python tests/bench/bench_cluster.py [--workers 2] [--tasks 200] [--repeat 3]
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np


def _payload(n_bytes: int) -> np.ndarray:
    return np.ones(n_bytes // 8)


def run(tls: bool, workers: int, tasks: int) -> dict[str, float]:
    from distributed import Client, LocalCluster

    from allocgen.pipeline.driver import build_security

    t0 = time.perf_counter()
    kw = {"security": build_security(), "protocol": "tls://"} if tls else {}
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", silence_logs=logging.CRITICAL, **kw)
    client = Client(cluster, security=cluster.security)
    client.wait_for_workers(workers)
    start = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        client.gather(client.map(abs, range(tasks)))  # task round trips (a shard is one task)
        small = (time.perf_counter() - t0) / tasks
        t0 = time.perf_counter()
        client.gather(client.map(_payload, [4 << 20] * 20, pure=False))  # 4 MB results, far more than a shard's
        big = (time.perf_counter() - t0) / 20
    finally:
        client.close()
        cluster.close()
    return {"start_s": start, "task_ms": small * 1000, "result_4MB_ms": big * 1000}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tasks", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    best: dict[str, dict[str, float]] = {"tcp": {}, "tls": {}}
    for _ in range(a.repeat):
        for mode in ("tcp", "tls"):
            for k, v in run(mode == "tls", a.workers, a.tasks).items():
                best[mode][k] = min(v, best[mode].get(k, float("inf")))
    for k in best["tcp"]:
        print(f"{k:<14} tcp {best['tcp'][k]:8.3f}   tls {best['tls'][k]:8.3f}   tls/tcp {best['tls'][k] / best['tcp'][k]:5.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The fixed cost of a build, and a relabel's share of its full build, on the build's own LocalCluster and on
a running cluster (a TLS scheduler and one worker started once, as `dask scheduler` / `dask worker`), in the
same run. CPU is the whole process tree's: the build's (driver, and its LocalCluster) plus, for the running
cluster, what its scheduler and worker processes spent during the build.

    python tests/bench/bench_regen.py [--queries 30] [--reps 2]

Builds: the demo workflow at queries.per_tile=QUERIES with one worker (full), then its relabel
(label.w_t=10, every shard relabelled), and a one-tile one-query build (what every build pays before its
work, plus one sample: an upper bound of the fixed cost). On the running cluster one untimed build first
loads the stage modules and numba kernels into its worker, as any earlier build on it would have.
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

import psutil

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))  # helpers
PY = sys.executable
DEMO = REPO / "workflows" / "demo.yaml"


def _tree_cpu(pids: list[int]) -> float:
    total = 0.0
    for pid in pids:
        try:
            procs = [psutil.Process(pid)]
            procs += procs[0].children(recursive=True)
        except psutil.Error:
            continue
        for p in procs:
            try:
                t = p.cpu_times()
            except psutil.Error:
                continue
            total += t.user + t.system
    return total


def build_cpu(wf: Path, out: Path, extra: list[str], cluster: list[int]) -> tuple[float, float]:
    """(wall s, CPU s of the build's process tree plus the running cluster's processes meanwhile)."""
    import resource

    c0, r0 = _tree_cpu(cluster), resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([PY, "-m", "allocgen.pipeline.cli", "build", str(wf), "--out", str(out), "--quiet", *extra],
                   cwd=REPO, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    r1, c1 = resource.getrusage(resource.RUSAGE_CHILDREN), _tree_cpu(cluster)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime) + (c1 - c0)


def _tls_flags(folder: Path) -> list[str]:
    from helpers import self_signed_cert

    cert, key = self_signed_cert(folder)
    return ["--tls-ca-file", str(cert), "--tls-cert", str(cert), "--tls-key", str(key)]


def start_cluster(work: Path, tls: list[str]) -> tuple[str, list[subprocess.Popen]]:
    """A TLS scheduler and one single-threaded worker on 127.0.0.1: (address, processes)."""
    dask = str(Path(PY).with_name("dask"))
    sched_file = work / "scheduler.json"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    quiet = {"cwd": work, "env": env, "stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    sched = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--protocol", "tls", "--port", "0",
                              "--no-dashboard", "--scheduler-file", str(sched_file), *tls], **quiet)
    deadline = time.monotonic() + 60
    while not sched_file.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.2)
    address = json.loads(sched_file.read_text())["address"]
    worker_env = {**env, "MALLOC_MMAP_THRESHOLD_": "33554432"}  # as the README says to start workers
    worker = subprocess.Popen([dask, "worker", address, "--nworkers", "1", "--nthreads", "1", "--host", "127.0.0.1",
                               "--no-dashboard", *tls], **{**quiet, "env": worker_env})
    return address, [sched, worker]


def stop(procs: list[subprocess.Popen]) -> None:
    for p in reversed(procs):
        p.terminate()
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()


def measure(work: Path, name: str, queries: int, cluster_args: list[str], cluster: list[int]) -> dict[str, tuple]:
    """Full demo build, its relabel and a one-sample build: {what: (wall, cpu)}."""
    full, tiny = work / f"{name}-full", work / f"{name}-tiny"
    per_tile = ["--set", f"queries.per_tile={queries}"]
    out = {"full": build_cpu(DEMO, full, per_tile + cluster_args, cluster)}
    out["relabel"] = build_cpu(DEMO, full, per_tile + ["--set", "label.w_t=10"] + cluster_args, cluster)
    one = ["--set", "sources=[{kind: random, name: one, n_tiles: 1}]", "--set", "queries.per_tile=1"]
    out["one sample"] = build_cpu(DEMO, tiny, one + cluster_args, cluster)
    for folder in (full, tiny):
        shutil.rmtree(folder)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--queries", type=int, default=30)
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args()
    if shutil.which("openssl") is None:
        sys.exit("bench_regen needs the openssl CLI (the running cluster's certificate)")
    if not (REPO / "data" / "fixtures" / "falcon_forest_fixture").exists():
        subprocess.run([PY, "tests/fixtures/make_fixtures.py", "data/fixtures"], cwd=REPO, check=True)
    runs: dict[str, list[dict[str, tuple]]] = {"own LocalCluster": [], "running cluster": []}
    with tempfile.TemporaryDirectory(prefix="bench-regen-") as tmp:
        work = Path(tmp)
        tls = _tls_flags(work)
        address, procs = start_cluster(work, tls)
        try:
            pids = [p.pid for p in procs]
            remote = ["--scheduler", address, *tls]
            first = build_cpu(DEMO, work / "warm", ["--set", "queries.per_tile=1"] + remote, pids)
            shutil.rmtree(work / "warm")
            for rep in range(args.reps):  # interleaved, so a change of the machine's load hits both alike
                runs["own LocalCluster"].append(measure(work, f"local{rep}", args.queries, ["--workers", "1"], []))
                runs["running cluster"].append(measure(work, f"remote{rep}", args.queries, remote, pids))
        finally:
            stop(procs)
    print(f"demo workflow, queries.per_tile={args.queries}, one worker, medians of {args.reps} (wall s / CPU s of "
          f"the process tree)")
    print(f"  running cluster's first build (fresh worker, per_tile 1): {first[0]:.2f} s wall, {first[1]:.2f} s CPU")
    for mode, reps in runs.items():
        med = {k: (statistics.median(r[k][0] for r in reps), statistics.median(r[k][1] for r in reps)) for k in reps[0]}
        cells = "  ".join(f"{k} {w:6.2f} / {c:6.2f}" for k, (w, c) in med.items())
        print(f"  {mode:<17} {cells}  relabel/full: wall {med['relabel'][0] / med['full'][0]:.2f}, "
              f"CPU {med['relabel'][1] / med['full'][1]:.2f}")


if __name__ == "__main__":
    main()

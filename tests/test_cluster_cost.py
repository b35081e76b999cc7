"""The per-build fixed cost of the LocalCluster: timers that run all through a build for diagnostics only are
slowed or off (the event-loop tick, the worker profiler), only `--dashboard` starts the dashboard (bokeh), and
no more workers start than there are shards. The cluster's safety (TLS per build, 127.0.0.1 only) is
tests/test_faults.py's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from allocgen.pipeline.cli import _build_options, build_parser

ROOT = Path(__file__).resolve().parent.parent

CLUSTER = """\
import json, sys
from allocgen.pipeline.driver import ClusterOptions, dask_client

client, cluster = dask_client(ClusterOptions(workers=2), n_tasks=1)  # the defaults: no dashboard
try:
    def timers(dask_worker):
        return {k: v.callback_time for k, v in dask_worker.periodic_callbacks.items()}

    def trim(dask_worker):
        import os
        return os.environ.get("MALLOC_TRIM_THRESHOLD_")

    per_worker = client.run(timers)
    worker = next(iter(per_worker.values()))
    out = {"bokeh": "bokeh" in sys.modules, "workers": len(per_worker), "address": cluster.scheduler_address,
           "trim": list(client.run(trim).values()),
           "http": [s.getsockname()[:2] for s in cluster.scheduler.http_server._sockets.values()],
           "scheduler": {k: v.callback_time for k, v in cluster.scheduler.periodic_callbacks.items()}, "worker": worker,
           "answers": client.submit(sum, [1, 2]).result(timeout=60)}
finally:
    client.close(timeout=30)
    cluster.close(timeout=30)
print(json.dumps(out))
"""


@pytest.mark.e2e
def test_local_cluster_runs_no_diagnostic_timers_and_no_dashboard_by_default() -> None:
    """Before: the scheduler, nanny and worker each woke every 20 ms (tick) and the worker every 10 ms more
    (profiler), about 25 ms of CPU per second of build; the dashboard imported bokeh (~0.4 s of CPU) in builds
    that never showed its URL. A build of one shard asked for two workers started both (~0.6 s of CPU for the
    idle one). Dask's MALLOC_TRIM_THRESHOLD_ in the workers froze glibc's mmap threshold: forest corridors took
    2.1x their CPU."""
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_TRIM_THRESHOLD_"}  # one a user exported is kept
    r = subprocess.run([sys.executable, "-c", CLUSTER], capture_output=True, text=True, timeout=180, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.splitlines()[-1])
    assert out["answers"] == 3
    assert out["workers"] == 1
    assert out["trim"] == [None]  # glibc's own (adaptive) thresholds
    assert out["address"].startswith("tls://127.0.0.1:")  # still the per-build TLS cluster on loopback
    assert out["http"] and all(host == "127.0.0.1" for host, _ in out["http"]), out["http"]
    assert not out["bokeh"]
    assert "profile" not in out["worker"]
    assert out["worker"]["tick"] >= 1000 and out["scheduler"]["tick"] >= 1000, (out["worker"], out["scheduler"])
    assert "memory_monitor" in out["worker"]  # the memory limit's guard still runs


def test_only_a_build_asked_for_it_starts_the_dashboard() -> None:
    """The dashboard was on in every build that logged (all but `--quiet` ones): ~0.4 s of CPU each."""
    parser = build_parser()
    assert _build_options(parser.parse_args(["build", "wf.yaml"])).cluster.dashboard is False
    assert _build_options(parser.parse_args(["build", "wf.yaml", "--dashboard"])).cluster.dashboard is True
    assert _build_options(parser.parse_args(["regen", "d", "--shard", "s"])).cluster.dashboard is False
    assert _build_options(parser.parse_args(["regen", "d", "--shard", "s", "--dashboard"])).cluster.dashboard is True


def test_the_per_build_credentials_are_an_ec_key_not_an_rsa_prime_search() -> None:
    """Dask's Security.temporary() made an RSA-2048 key in every build: 33 ms of CPU on average, up to 0.1 s.
    The same one-certificate setup (every role's certificate and the only CA) with a P-256 key costs 0.03 ms."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    from allocgen.pipeline.driver import build_security

    sec = build_security()
    key = serialization.load_pem_private_key(sec.tls_client_key.encode(), password=None)
    cert = x509.load_pem_x509_certificate(sec.tls_ca_file.encode())
    assert isinstance(key, ec.EllipticCurvePrivateKey) and key.curve.name == "secp256r1"
    assert cert.public_key() == key.public_key() and sec.require_encryption
    assert {sec.tls_client_cert, sec.tls_scheduler_cert, sec.tls_worker_cert} == {sec.tls_ca_file}
    assert build_security().tls_client_key != sec.tls_client_key  # a new key per build

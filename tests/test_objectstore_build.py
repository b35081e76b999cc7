"""Builds into a bucket (`--out s3://bucket/prefix`) on the real S3 server of the `s3_server` fixture: a Dask
cluster whose scheduler and two workers are separate processes, each in an empty folder of its own, reading
the map from the bucket and uploading the shards, builds the same data as a local build; a lost commit race
and a held lock are one-line errors; a rebuild deletes only what builds wrote."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from allocgen.pipeline.remote import RemoteDataset, RemoteKeeper
from allocgen.pipeline.workflow import load_workflow
from allocgen.storage.cache import snapshot
from allocgen.storage.objectstore import CommitConflict, LeaseLock, ObjectStore
from helpers import build_dataset, cli, random_workflow
from make_fixtures import write_m3ed_like_pcd

pytestmark = pytest.mark.e2e


def differences(a: Path, b: Path) -> list[str]:
    """tests/bench/compare_datasets.py's comparison (every dataset and attribute of every shard, stage keys excepted)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("compare_datasets", Path(__file__).parent / "bench" / "compare_datasets.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.differences(a, b)

WORKFLOW = """\
name: t
seed: 5
sources:
  - kind: random
    name: sim
    n_tiles: 1
  - kind: pcd
    name: forest
    path: {forest}
    n_tiles: 1
queries:
  per_tile: 2
shards:
  tiles_per_shard: 1
"""


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def separate_cluster(ws: Path, s3_env: dict[str, str], workers: tuple[str, ...] = ("worker-a", "worker-b"),
                     worker_env: dict[str, str] | None = None) -> Iterator[str]:
    """`dask scheduler` and `dask worker`s as processes of their own, each in an empty folder of its own (its home,
    cache and temporary folder: nothing shared with the driver), the workers with the bucket's credentials and
    `worker_env`; yields the scheduler's address, and stops them all (SIGKILL after 30 s) at the end."""
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    base = {k: v for k, v in os.environ.items() if not k.startswith(("AWS_", "ALLOCGEN_"))}
    procs = []
    try:
        (ws / "scheduler").mkdir()
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                       "--port", str(port), "--no-dashboard"], cwd=ws / "scheduler", env=base,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
        for name in workers:
            (ws / name).mkdir()
            env = base | s3_env | {"HOME": str(ws / name), "ALLOCGEN_CACHE": str(ws / name / "cache"),
                                   "TMPDIR": str(ws / name)} | (worker_env or {})
            procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", addr, "--nthreads", "1",
                                           "--nworkers", "1", "--no-dashboard", "--local-directory", str(ws / name)],
                                          cwd=ws / name, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True))
        from distributed import Client

        with Client(addr, timeout="60s") as client:
            deadline = time.monotonic() + 90
            while len(client.scheduler_info()["workers"]) < len(workers) and time.monotonic() < deadline:
                time.sleep(0.3)
            assert len(client.scheduler_info()["workers"]) == len(workers)
        yield addr
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory, s3_server):
    """The workflow built locally, and built into the bucket by a separate-process cluster from the map in the
    bucket: (workspace, local dataset folder, dataset URL)."""
    ws = tmp_path_factory.mktemp("s3build")
    write_m3ed_like_pcd(str(ws / "forest_global.pcd"), 60_000, seed=2)
    prefix = f"built-{uuid.uuid4().hex[:8]}"
    s3_server.client().upload_file(str(ws / "forest_global.pcd"), s3_server.bucket, f"{prefix}-maps/forest_global.pcd")
    (ws / "local.yaml").write_text(WORKFLOW.format(forest="forest_global.pcd"))
    (ws / "remote.yaml").write_text(WORKFLOW.format(forest=s3_server.url(f"{prefix}-maps/forest_global.pcd")))
    old = {k: os.environ.get(k) for k in s3_server.env}
    os.environ.update(s3_server.env)
    os.environ["ALLOCGEN_CACHE"] = str(ws / "driver-cache")
    try:
        r = cli("build", ws / "local.yaml", "--out", ws / "local", "--workers", "1", "--quiet")
        assert r.rc == 0, r.err
        url = s3_server.url(prefix)
        with separate_cluster(ws, s3_server.env) as addr:
            r = cli("build", ws / "remote.yaml", "--out", url, "--scheduler", addr, "--insecure", "--quiet")
        assert r.rc == 0, r.err
        yield ws, ws / "local", url
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        os.environ.pop("ALLOCGEN_CACHE", None)


def same_data(local: Path, url: str) -> list[str]:
    """How the dataset at `url` differs from the local one, apart from the shards' provenance (it names where the
    source was read: a bucket's objects, not the local file; the same data, another origin)."""
    provenance = {"/@source_checksum", "/@source_settings"}
    return [d for d in differences(local, snapshot(url).folder) if d.split(": ", 1)[1].removesuffix(" differs")
            not in provenance]


def converged(url: str) -> bool:
    """Nothing staged, no lock, and the objects under shards/ are exactly the listed ones (no orphaned upload)."""
    store = ObjectStore(url)
    m = json.loads(store.read("manifest.json")[0])
    return m["staging"] == [] and store.head(".lock") is None and \
        {o.rel for o in store.list("shards/")} == {e["path"] for e in m["shards"]}


def test_cluster_without_shared_disk_builds_the_local_data_byte_for_byte(built, s3_server):
    ws, local, url = built
    assert same_data(local, url) == []
    r = cli("validate", url)
    assert r.rc == 0 and r.out.strip() == f"{url}: ok: 2 shard(s), 4 sample(s)", (r.out, r.err)
    # the workers downloaded the map into their own caches; the driver's cache never held it
    forest = (ws / "forest_global.pcd").read_bytes()
    for name in ("worker-a", "worker-b"):
        maps = [p for p in (ws / name / "cache" / "sources").rglob("*.pcd")] if (ws / name / "cache").exists() else []
        assert all(p.read_bytes() == forest for p in maps)
    assert any((ws / n / "cache" / "sources").exists() for n in ("worker-a", "worker-b"))
    driver_sources = ws / "driver-cache" / "sources"
    assert not driver_sources.exists() or not any(driver_sources.iterdir())
    manifest = ObjectStore(url).read("manifest.json")[0].decode()
    assert "allocgen-test-secret" not in manifest and "AWS_" not in manifest  # nothing secret is recorded


def test_a_lost_commit_race_is_one_line_and_lists_nothing(built, s3_server):
    ws, _, url = built
    wf = load_workflow(str(ws / "remote.yaml"), [])
    a, b = RemoteKeeper(RemoteDataset(url), wf), RemoteKeeper(RemoteDataset(url), wf)
    before = ObjectStore(url).read("manifest.json")
    a.stage(["shards/sim-0000-aaaaaaaaaa.h5"])  # a commits first (If-Match on the ETag both read)
    with pytest.raises(CommitConflict, match="manifest.json: changed by another build since this one read it"):
        b.stage(["shards/sim-0000-bbbbbbbbbb.h5"])
    after = json.loads(ObjectStore(url).read("manifest.json")[0])
    assert after["staging"] == ["shards/sim-0000-aaaaaaaaaa.h5"]
    RemoteKeeper(RemoteDataset(url), wf).finish(delete_unfinished=False)  # unstage (nothing was uploaded)
    assert json.loads(ObjectStore(url).read("manifest.json")[0])["shards"] == json.loads(before[0])["shards"]


def test_a_build_is_refused_while_another_holds_the_lock(built, s3_server):
    ws, _, url = built
    lock = LeaseLock(ObjectStore(url), lease=60)
    lock.acquire()
    try:
        r = cli("build", ws / "remote.yaml", "--out", url, "--workers", "1", "--quiet", "--set", "label.w_t=5")
    finally:
        lock.release()
    assert r.rc == 2 and len(r.err.strip().splitlines()) == 1 and "in use by another build" in r.err, r.err


def test_a_rebuild_deletes_only_objects_builds_wrote(built, s3_server):
    ws, _, url = built
    store = ObjectStore(url)
    store.put("shards/not-ours.h5", b"a user's file")
    store.put("notes.txt", b"a user's notes")
    old = {e["id"]: e["path"] for e in json.loads(store.read("manifest.json")[0])["shards"]}
    r = cli("regen", url, "--shard", "sim-0000", "--workers", "1", "--quiet")
    assert r.rc == 0, r.err
    new = {e["id"]: e["path"] for e in json.loads(store.read("manifest.json")[0])["shards"]}
    assert new["forest-0000"] == old["forest-0000"] and new["sim-0000"] != old["sim-0000"]
    keys = {o.rel for o in store.list()}
    assert old["sim-0000"] not in keys and new["sim-0000"] in keys  # the replaced shard: staged, then deleted
    assert store.read("shards/not-ours.h5")[0] == b"a user's file" and store.read("notes.txt")[0] == b"a user's notes"
    r = cli("validate", url)
    assert r.rc == 1 and f"{url}/shards/not-ours.h5: not listed in manifest" in r.out


def _cli_process(ws: Path, url: str, env: dict[str, str]) -> subprocess.Popen:
    """`allocgen build remote.yaml --out URL` as its own process group (a fault point kills the group)."""
    return subprocess.Popen([sys.executable, "-m", "allocgen.pipeline.cli", "build", str(ws / "remote.yaml"), "--out", url,
                             "--workers", "1", "--quiet"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)


def test_sigkill_of_the_driver_during_uploads_then_a_rerun_converges(built, s3_server, tmp_path: Path):
    ws, local, _ = built
    url = s3_server.url(f"killed-{uuid.uuid4().hex[:8]}")
    env = os.environ | s3_server.env | {"ALLOCGEN_S3_LEASE": "2", "ALLOCGEN_CACHE": str(tmp_path / "cache")}
    # killed (driver and its workers, like a power cut) right after the first shard was listed
    p = _cli_process(ws, url, env | {"ALLOCGEN_FAULT_AT": "manifest:committed#2"})
    p.communicate(timeout=600)
    assert p.returncode == -9
    store = ObjectStore(url)
    m = json.loads(store.read("manifest.json")[0])
    assert len(m["shards"]) == 1 and m["staging"] and store.head(".lock") is not None
    assert cli("validate", url).rc == 0  # valid at the kill: the staged upload is not part of the dataset
    time.sleep(2.5)  # the killed build's lease runs out
    p = _cli_process(ws, url, env)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    assert "took over the stale lock" in err
    assert same_data(local, url) == []
    assert converged(url)  # the orphaned upload was removed


def test_sigkill_of_a_worker_between_upload_and_read_back_and_the_build_converges(built, s3_server, tmp_path: Path):
    """A remote worker killed after its shard's bytes reached the bucket but before they were read back and checked:
    its nanny starts it again, the scheduler runs the shard again, and the build lists only verified uploads."""
    ws, local, _ = built
    url = s3_server.url(f"worker-killed-{uuid.uuid4().hex[:8]}")
    fired = tmp_path / "fired"
    kill = {"ALLOCGEN_FAULT_AT": "object:uploaded#1", "ALLOCGEN_FAULT_ONCE": str(fired)}
    with separate_cluster(tmp_path, s3_server.env, ("worker-k",), kill) as addr:
        r = cli("build", ws / "remote.yaml", "--out", url, "--scheduler", addr, "--insecure", "--quiet")
    assert fired.exists()  # the worker did die there
    assert r.rc == 0, r.err
    assert same_data(local, url) == []
    assert converged(url)


def test_the_s3_server_stopped_mid_build_is_one_line_and_the_dataset_stays_valid(tmp_path: Path):
    """The server (a server of this test's own) killed while a build uploads: the build stops with one line naming
    the bucket; started again, the prefix validates at the last committed generation, and a rerun converges to
    the data of a local build."""
    from s3server import start_seaweedfs

    (tmp_path / "wf.yaml").write_text(random_workflow("stopped", 11, n_tiles=6, per_tile=2))
    local = build_dataset(tmp_path / "local", random_workflow("stopped", 11, n_tiles=6, per_tile=2))
    server = start_seaweedfs(tmp_path / "weed")
    try:
        url = server.url("stopped")
        # one attempt per request (the AWS chain's own setting): the build gives up at once, not after its retries
        env = os.environ | server.env | {"ALLOCGEN_S3_LEASE": "2", "ALLOCGEN_CACHE": str(tmp_path / "cache"),
                                         "AWS_MAX_ATTEMPTS": "1"}
        build = [sys.executable, "-m", "allocgen.pipeline.cli", "build", str(tmp_path / "wf.yaml"), "--out", url,
                 "--workers", "1", "--quiet"]
        p = subprocess.Popen(build, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
        client, deadline, listed = server.client(), time.monotonic() + 300, 0
        while listed < 1 and p.poll() is None and time.monotonic() < deadline:
            with contextlib.suppress(Exception):
                listed = len(json.loads(client.get_object(Bucket=server.bucket, Key="stopped/manifest.json")["Body"].read())["shards"])
            time.sleep(0.1)
        assert 1 <= listed < 6, "the build listed no shard, or all of them, before the server could be stopped"
        server.stop(grace=0)  # SIGKILL: the server is gone mid-build
        _, err = p.communicate(timeout=600)
        assert p.returncode in (1, 2) and "Traceback" not in err, err
        last = err.strip().splitlines()[-1]
        assert last.startswith("allocgen build: ") and url in last, err
        server.restart()
        with pytest.MonkeyPatch.context() as mp:
            for k, v in server.env.items():
                mp.setenv(k, v)
            r = cli("validate", url)
            assert r.rc == 0, (r.out, r.err)  # the generation committed before the stop; the staged upload is not in it
            m = json.loads(ObjectStore(url).read("manifest.json")[0])
            assert 1 <= len(m["shards"]) < 6
            # the stopped build's lease (2 s) ran out while the server started again: the rerun takes its lock over
            p = subprocess.run(build, env=env, capture_output=True, text=True, timeout=600)
            assert p.returncode == 0, p.stderr
            assert differences(local, snapshot(url).folder) == []
            assert converged(url)
    finally:
        server.stop(grace=0)


def test_two_builds_racing_on_one_prefix_exactly_one_commits(built, s3_server, tmp_path: Path):
    ws, local, _ = built
    url = s3_server.url(f"race-{uuid.uuid4().hex[:8]}")
    env = os.environ | s3_server.env | {"ALLOCGEN_CACHE": str(tmp_path / "cache")}
    procs = [_cli_process(ws, url, env) for _ in range(2)]
    results = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes[0] == 0 and codes[1] != 0, results
    loser = next(err for rc, err in results if rc != 0)
    assert len(loser.strip().splitlines()) == 1 and ("in use by another build" in loser or "changed by another build" in loser), loser
    assert same_data(local, url) == []


def test_relabel_in_a_bucket_refuses_a_stored_shard_whose_bytes_changed(built, s3_server):
    """A relabel copies stored shards: the worker fetches each and checks it against the manifest's sha256, so an
    object replaced behind the manifest's back (even with forged metadata) fails its shard, never laundered."""
    ws, _, url = built
    store = ObjectStore(url)
    entries = {e["id"]: e for e in json.loads(store.read("manifest.json")[0])["shards"]}
    forest = entries["forest-0000"]
    data = bytearray(store.read(forest["path"])[0])
    data[len(data) // 2] ^= 0xFF
    store.client.put_object(Bucket=store.loc.bucket, Key=store.loc.key(forest["path"]), Body=bytes(data),
                            Metadata={"sha256": forest["sha256"]})
    r = cli("build", ws / "remote.yaml", "--out", url, "--workers", "1", "--quiet", "--set", "label.w_t=5")
    assert r.rc == 1, (r.out, r.err)
    assert f"shard forest-0000 failed: {url}/{forest['path']}: checksum mismatch" in r.err, r.err
    after = {e["id"]: e for e in json.loads(store.read("manifest.json")[0])["shards"]}
    assert after["sim-0000"]["keys"]["labels"] != entries["sim-0000"]["keys"]["labels"]  # relabelled
    assert after["forest-0000"]["sha256"] == forest["sha256"]  # still the old entry, its shard marked failed


def test_storage_options_in_the_workflow_reach_driver_and_workers_and_are_never_recorded(built, s3_server, tmp_path: Path):
    """With no AWS_* credentials or endpoint anywhere (nor an ~/.aws file), a workflow's storage_options alone let
    the driver plan (the map's ETags), commit, and the workers fetch the map and upload: and the secret is in no
    manifest, shard, nor anything the driver or its worker processes print (--debug included)."""
    ws, _, _ = built
    env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")} | {
        "ALLOCGEN_CACHE": str(tmp_path / "cache"), "AWS_EC2_METADATA_DISABLED": "true",
        "AWS_SHARED_CREDENTIALS_FILE": str(tmp_path / "none"), "AWS_CONFIG_FILE": str(tmp_path / "none")}
    key, secret = s3_server.env["AWS_ACCESS_KEY_ID"], s3_server.env["AWS_SECRET_ACCESS_KEY"]
    text = (ws / "remote.yaml").read_text() + (f"storage_options:\n  key: {key}\n  secret: {secret}\n"
                                               f"  endpoint_url: {s3_server.endpoint}\n  region_name: us-east-1\n")
    (tmp_path / "wf.yaml").write_text(text)
    url = s3_server.url(f"options-{uuid.uuid4().hex[:8]}")

    def run(*argv: str) -> subprocess.CompletedProcess:  # a process of its own: its workers' output is caught too
        return subprocess.run([sys.executable, "-m", "allocgen.pipeline.cli", *argv], env=env, capture_output=True,
                              text=True, timeout=600)

    r = run("build", str(tmp_path / "wf.yaml"), "--out", url, "--workers", "1", "--debug")
    assert r.returncode == 0, r.stderr
    assert secret not in r.stdout + r.stderr
    store = ObjectStore(url, {"key": key, "secret": secret, "endpoint_url": s3_server.endpoint})
    assert all(secret.encode() not in store.read(o.rel)[0] for o in store.list())  # manifest and shards
    r = run("plan", str(tmp_path / "wf.yaml"), "--out", url)
    assert r.returncode == 0 and "up to date" in r.stdout + r.stderr and secret not in r.stdout + r.stderr, r
    r = run("build", str(ws / "remote.yaml"), "--out", url, "--workers", "1", "--quiet")  # the same without them
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "credentials" in r.stderr, r.stderr

"""Datasets on object storage, against a real S3 server (SeaweedFS, started once per session by the `s3_server`
fixture in conftest.py): the reader and validate/info on s3://, the conditional commit and lease lock, the
confinement of manifest keys, foreign objects, and one-line errors for a missing bucket and wrong credentials."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import numpy as np
import pytest

from allocgen.storage.cache import ObjectCache, snapshot
from allocgen.storage.dataset import ShardDataset, ShardReadError
from allocgen.storage.objectstore import (
    CommitConflict,
    LeaseLock,
    LockHeld,
    ObjectStore,
    commit,
    key_problem,
)
from helpers import cli
from s3server import READER
from synthetic import make_dataset

pytestmark = pytest.mark.e2e  # a real S3 server, and the CLI on it


def upload_folder(server, folder: Path, prefix: str) -> str:
    """Every file of a local dataset folder to s3://bucket/prefix/ (the manifest last); the URL."""
    c = server.client()
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    for p in sorted(files, key=lambda p: p.name == "manifest.json"):
        c.upload_file(str(p), server.bucket, f"{prefix}/{p.relative_to(folder).as_posix()}")
    return server.url(prefix)


@pytest.fixture
def remote(tmp_path: Path, s3_env, monkeypatch):
    """A synthetic dataset on disk and the same uploaded to a fresh prefix; a cache of this test's own."""
    monkeypatch.setenv("ALLOCGEN_CACHE", str(tmp_path / "cache"))
    local = tmp_path / "local"
    make_dataset(local, n_shards=3, n_tiles=2, per_tile=6)
    url = upload_folder(s3_env, local, f"ds-{uuid.uuid4().hex[:8]}")
    return local, url


def test_reader_on_a_bucket_reads_what_the_folder_holds(remote, tmp_path: Path):
    local, url = remote
    a, b = ShardDataset(local), ShardDataset(url, max_open_shards=1)
    assert len(a) == len(b) == 36 and b.url == url
    idx = list(range(len(a)))[::-1]
    for k, v in a.get_batch(idx).items():
        assert np.array_equal(np.asarray(v), np.asarray(b.get_batch(idx)[k])), k
    assert b.open_shards <= 1
    # each shard is downloaded once into the cache (content-addressed), a second open downloads nothing
    objects = sorted((tmp_path / "cache" / "objects").iterdir())
    assert len(objects) == 3
    mtimes = [p.stat().st_ino for p in objects]
    ShardDataset(url)
    assert [p.stat().st_ino for p in sorted((tmp_path / "cache" / "objects").iterdir())] == mtimes


def test_reader_refuses_an_object_whose_bytes_differ_from_the_manifest(remote, s3_env):
    _, url = remote
    store = ObjectStore(url)
    manifest = json.loads(store.read("manifest.json")[0])
    rel = manifest["shards"][1]["path"]
    data = bytearray(store.read(rel)[0])
    data[-1] ^= 0xFF
    store.put(rel, bytes(data))
    with pytest.raises(ShardReadError, match=rf"{rel}: checksum mismatch"):
        ShardDataset(url)
    r = cli("validate", url)
    assert r.rc == 1 and f"{rel}: checksum mismatch" in r.out, (r.out, r.err)


def test_validate_and_info_on_a_bucket_and_foreign_objects_are_reported_and_kept(remote, s3_env):
    _, url = remote
    r = cli("validate", url)
    assert r.rc == 0 and r.out.strip() == f"{url}: ok: 3 shard(s), 36 sample(s)", (r.out, r.err)
    r = cli("info", url)
    assert r.rc == 0 and f"dataset      {url}" in r.out and "36 samples" in r.out, (r.out, r.err)
    store = ObjectStore(url)
    store.put("shards/someone-else.h5", b"not ours")
    r = cli("validate", url)
    assert r.rc == 1 and f"{url}/shards/someone-else.h5: not listed in manifest" in r.out, r.out
    assert store.read("shards/someone-else.h5")[0] == b"not ours"


def test_manifest_keys_outside_the_prefix_are_refused_and_never_fetched(remote, s3_env, tmp_path: Path):
    _, url = remote
    store = ObjectStore(url)
    secret = ObjectStore(s3_env.url("outside"))
    secret.put("shards/x.h5", b"someone else's")
    data, etag = store.read("manifest.json")
    m = json.loads(data)
    m["shards"][0]["path"] = "shards/../../outside/shards/x.h5"
    commit(store, json.dumps(m).encode(), etag)
    r = cli("validate", url)
    assert r.rc == 1 and "'..'" in r.out, (r.out, r.err)
    with pytest.raises(ShardReadError, match=r"\.\."):
        ShardDataset(url)
    assert all(p.read_bytes() != b"someone else's" for p in (tmp_path / "cache" / "objects").iterdir())
    for bad in ("/abs/shards/x.h5", "shards/../x.h5", "shards//x.h5", "shards\\x.h5", "manifest.json", "shards/./x"):
        assert key_problem(bad) is not None, bad
    assert key_problem("shards/sim-0000-0123456789.h5") is None


def test_missing_bucket_and_wrong_credentials_are_one_line_each(s3_env, monkeypatch, tmp_path: Path):
    monkeypatch.setenv("ALLOCGEN_CACHE", str(tmp_path / "cache"))
    r = cli("validate", "s3://no-such-bucket/ds")
    assert r.rc == 2 and r.err.strip() == "allocgen validate: s3://no-such-bucket: no such bucket", r.err
    r = cli("validate", s3_env.url("no-dataset-here"))
    assert r.rc == 2 and r.err.strip().endswith("no manifest.json: not a dataset"), r.err
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "wrong")
    r = cli("info", s3_env.url("ds"))
    assert r.rc == 2 and len(r.err.strip().splitlines()) == 1 and "credentials refused" in r.err, r.err
    assert "wrong" not in r.err and "allocgen-test-secret" not in r.err  # nothing secret in the message


def test_conditional_commit_lets_exactly_one_of_two_writers_win(s3_env):
    store = ObjectStore(s3_env.url(f"race-{uuid.uuid4().hex[:8]}"))
    first = commit(store, b'{"v": 1}', None)
    with pytest.raises(CommitConflict, match="changed by another build"):
        commit(store, b'{"v": 2}', None)  # If-None-Match: * on an existing manifest
    second = commit(store, b'{"v": 3}', first)  # If-Match on the ETag read
    with pytest.raises(CommitConflict):
        commit(store, b'{"v": 4}', first)  # the ETag this writer read is gone: SeaweedFS honours If-Match
    assert store.read("manifest.json") == (b'{"v": 3}', second)


def test_lease_lock_refuses_a_live_holder_and_takes_over_a_stale_one(s3_env, caplog):
    store = ObjectStore(s3_env.url(f"lock-{uuid.uuid4().hex[:8]}"))
    held = LeaseLock(store, lease=30)
    held.acquire()
    try:
        with pytest.raises(LockHeld, match="in use by another build"):
            LeaseLock(store, lease=30).acquire()
    finally:
        held.release()
    assert store.head(".lock") is None
    # a killed build's lock: written, never renewed, lease 1 s
    store.put(".lock", json.dumps({"owner": "x", "host": "gone", "pid": 1, "lease_seconds": 1}).encode(), create=True)
    import time

    time.sleep(2.5)
    taker = LeaseLock(store, lease=30)
    with caplog.at_level("WARNING"):
        taker.acquire()
    try:
        assert "took over the stale lock of gone pid 1" in caplog.text
        assert json.loads(store.read(".lock")[0])["owner"] == taker.owner
    finally:
        taker.release()


def test_a_read_only_identity_can_read_but_not_commit(remote, s3_env, monkeypatch):
    _, url = remote
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", READER[0])
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", READER[1])
    assert len(ShardDataset(url, cache_dir=None)) == 36
    store = ObjectStore(url)
    from allocgen.storage.objectstore import StoreAccessError

    with pytest.raises(StoreAccessError, match="access denied"):
        commit(store, b"{}", store.head("manifest.json").etag)


def test_snapshot_cache_is_bounded(remote, tmp_path: Path, s3_env):
    _, url = remote
    small = ObjectCache(tmp_path / "small", max_bytes=1000)
    from allocgen.storage.objectstore import ObjectStoreError

    with pytest.raises(ObjectStoreError, match="more than the cache holds"):
        snapshot(url, cache=small)


def test_dataloader_workers_read_a_bucket_dataset(remote):
    """Forked DataLoader workers read the downloaded generation (no client, no handle crosses the fork)."""
    import torch
    from torch.utils.data import DataLoader

    from allocgen.storage.dataset import collate_batch

    local, url = remote
    ds = ShardDataset(url, layout="allocnet", max_open_shards=2)
    want = ShardDataset(local, layout="allocnet").get_batch(list(range(36)))
    got = list(DataLoader(ds, batch_size=8, shuffle=False, num_workers=2, collate_fn=collate_batch))
    index = torch.cat([b["index"] for b in got])
    assert index.tolist() == list(range(36))
    assert torch.equal(torch.cat([b["stacked_hpolys"] for b in got]), want["stacked_hpolys"])


def test_cache_trims_least_recently_used_objects_no_view_links(remote, tmp_path: Path, s3_env):
    """Objects fetched for a worker (no view links them) are trimmed oldest first to the bound; one in use stays."""
    import os

    _, url = remote
    store = ObjectStore(url)
    rels = [e["path"] for e in json.loads(store.read("manifest.json")[0])["shards"]]
    cache = ObjectCache(tmp_path / "trim", max_bytes=10**9)
    paths = []
    for k, rel in enumerate(rels):
        obj, _ = cache.fetch(store, rel)
        os.utime(obj, (1000 + k, 1000 + k))  # fetched in this order
        paths.append(obj)
    one = paths[0].stat().st_size
    cache.max_bytes = one + 10
    cache.trim(keep={paths[0]})
    assert [p.exists() for p in paths] == [True, False, False]  # the kept one stays, the others go oldest first


@pytest.mark.parametrize("where", ["out", "source", "dataset"])
def test_a_scheme_other_than_s3_is_refused_at_once_and_nothing_is_written(tmp_path: Path, where: str):
    """gs://, az:// and the like are not storage here: one line naming the URL, exit 2, no folder made."""
    (tmp_path / "wf.yaml").write_text("name: t\nseed: 1\nsources:\n  - kind: pcd\n    name: f\n    path: "
                                      + ("gs://maps/forest.pcd" if where == "source" else str(tmp_path / "none.pcd"))
                                      + "\n    n_tiles: 1\n")
    if where == "dataset":
        r = cli("validate", "az://container/ds")
    else:
        r = cli("build", tmp_path / "wf.yaml", "--out", "gs://bucket/ds" if where == "out" else tmp_path / "out", "--quiet")
    assert r.rc == 2 and len(r.err.strip().splitlines()) == 1 and "unsupported URL scheme" in r.err, r.err
    assert ("gs://" if where != "dataset" else "az://") in r.err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wf.yaml"]


@pytest.mark.parametrize("how", ["file-int", "file-list", "set-int", "set-typo", "set-no-equals"])
def test_a_bad_storage_option_is_named_and_its_value_never_echoed(tmp_path: Path, how: str):
    """storage_options may hold a secret: a wrong one (in the file, or on the command line, misspelt or not) is one
    line naming the key, exit 2, and its value appears nowhere in the output."""
    base = "name: t\nseed: 1\nsources:\n  - kind: random\n    name: s\n    n_tiles: 1\n"
    (tmp_path / "wf.yaml").write_text(base + {"file-int": "storage_options:\n  secret: 123456789\n",
                                              "file-list": "storage_options:\n  secret: [s3cr3t]\n"}.get(how, ""))
    flags = {"set-int": ["--set", "storage_options.secret=123456789"],
             "set-typo": ["--set", "storage_option.secret=s3cr3t"],
             "set-no-equals": ["--set", "storage_options.secret:s3cr3t"]}.get(how, [])
    r = cli("plan", tmp_path / "wf.yaml", "--out", tmp_path / "out", *flags)
    assert r.rc == 2 and len(r.err.strip().splitlines()) == 1, r.err
    assert "storage_option" in r.err and "secret" in r.err, r.err
    assert "123456789" not in r.out + r.err and "s3cr3t" not in r.out + r.err, r.err

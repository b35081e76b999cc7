"""A bounded, content-addressed local cache of objects from a bucket, per machine (or per worker: ALLOCGEN_CACHE).

`objects/<sha256>` holds each downloaded object once, named by its content's SHA-256 (computed while it streams
in, so a name is never a claim); `etags/` maps (URL, ETag, size) to that hash so an unchanged object is not
fetched again; `views/` and `sources/` are folders of hard links into `objects/`: a dataset generation laid
out as a dataset folder (manifest.json + shards/, what every reader of local folders takes), and a source
map or sequence folder under its own file names. The cache is trimmed to `max_bytes` (ALLOCGEN_CACHE_BYTES,
default 20 GB), least recently used first; a view in use (touched within VIEW_GRACE seconds) is kept.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from allocgen.storage.objectstore import (
    LOCK,
    MANIFEST,
    ObjectInfo,
    ObjectStore,
    ObjectStoreError,
    key_problem,
    parse_url,
)

DEFAULT_MAX_BYTES = 20 * 10**9
VIEW_GRACE = 600.0  # s: a view used this recently is never trimmed (a reader in another process may be opening it)
SNAPSHOT_TRIES = 5


class NotADatasetURL(ObjectStoreError):
    """A prefix without manifest.json (exit 2, like a folder that is not a dataset)."""

    usage = True


def cache_root() -> Path:
    env = os.environ.get("ALLOCGEN_CACHE")
    return Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "allocgen"


def cache_limit() -> int:
    env = os.environ.get("ALLOCGEN_CACHE_BYTES")
    return int(float(env)) if env else DEFAULT_MAX_BYTES


def _digest(*parts: str) -> str:
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()


class ObjectCache:
    """The cache folder (see the module doc); safe for several processes at once (every entry lands by rename)."""

    def __init__(self, root: Path | None = None, max_bytes: int | None = None):
        self.root = Path(root) if root is not None else cache_root()
        self.max_bytes = int(max_bytes) if max_bytes is not None else cache_limit()
        for sub in ("objects", "etags", "views", "sources", "tmp"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)

    def _tmp(self) -> Path:
        return self.root / "tmp" / f"{os.getpid()}-{secrets.token_hex(6)}"

    def fetch(self, store: ObjectStore, rel: str, etag: str | None = None, size: int | None = None) -> tuple[Path, str]:
        """The object `rel` in the cache: (path under objects/, sha256 of its content). Downloaded at most once per
        cache for one (URL, ETag, size); with `etag`, only that version is accepted (If-Match)."""
        index = self.root / "etags" / _digest(store.where(rel), etag or "", str(size)) if etag else None
        if index is not None and index.exists():
            sha = index.read_text().strip()
            obj = self.root / "objects" / sha
            if obj.exists():
                os.utime(obj)
                return obj, sha
        tmp = self._tmp()
        try:
            sha, got_etag, n = store.download(rel, tmp, if_match=etag)
            obj = self.root / "objects" / sha
            os.replace(tmp, obj)  # same content, same name: a concurrent download of it is harmless
        finally:
            tmp.unlink(missing_ok=True)
        idx = self.root / "etags" / _digest(store.where(rel), got_etag, str(n))
        t = self._tmp()
        t.write_text(sha)
        os.replace(t, idx)
        return obj, sha

    def _link(self, obj: Path, dest: Path) -> None:
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.link(obj, dest)

    def trim(self, keep: set[Path] | None = None) -> None:
        """Delete least recently used entries until the objects fit `max_bytes`: objects no view or source links
        first, then whole views and source folders not used within VIEW_GRACE (never those in `keep`)."""
        keep = {p.resolve() for p in (keep or set())}
        objs = [(p, p.stat()) for p in (self.root / "objects").iterdir() if p.is_file()]
        total = sum(st.st_size for _, st in objs)
        if total <= self.max_bytes:
            return
        for p, st in sorted(objs, key=lambda x: x[1].st_mtime):
            if total <= self.max_bytes:
                return
            if st.st_nlink == 1 and p.resolve() not in keep:
                p.unlink(missing_ok=True)
                total -= st.st_size
        now = time.time()
        dirs = [d for sub in ("views", "sources") for d in (self.root / sub).iterdir() if d.is_dir()]
        for d in sorted(dirs, key=lambda d: d.stat().st_mtime):
            if total <= self.max_bytes:
                return
            if d.resolve() in keep or now - d.stat().st_mtime < VIEW_GRACE:
                continue
            shutil.rmtree(d, ignore_errors=True)
            for p in (self.root / "objects").iterdir():
                try:
                    st = p.stat()
                except FileNotFoundError:
                    continue
                if st.st_nlink == 1:
                    p.unlink(missing_ok=True)
                    total -= st.st_size


@dataclass
class Snapshot:
    """One generation of a dataset prefix laid out locally: `folder` (manifest.json + the listed shards that
    exist, as hard links into the cache), and what only the bucket can say (`problems`: unsafe keys, foreign,
    staged or half-uploaded objects, for `validate`)."""

    url: str
    folder: Path
    manifest_etag: str
    problems: list[str] = field(default_factory=list)
    foreign: list[str] = field(default_factory=list)  # keys under the prefix the manifest does not name

    def name(self, text: str) -> str:
        """A message about the local view, naming the bucket instead."""
        return text.replace(str(self.folder), self.url)


def snapshot(url: str, storage_options: dict[str, Any] | None = None, cache: ObjectCache | None = None,
             verify: bool = False, list_foreign: bool = True) -> Snapshot:
    """Download one generation of the dataset at `url` into the cache (each listed shard once, by content) and
    lay it out as a local dataset folder. `verify`: a shard whose bytes differ from the manifest's sha256 is an
    error (the reader); else it is laid out as read, for `validate` to report. The manifest is read again after
    the shards: a listed object that vanished while it changed is fetched from the next generation.
    `list_foreign`: also list the prefix for objects the manifest does not name (validate; the reader need not)."""
    cache = cache or ObjectCache()
    store = ObjectStore(url, storage_options)
    parse_url(url)
    for _attempt in range(SNAPSHOT_TRIES):
        got = store.read(MANIFEST)
        if got is None:
            store.check_bucket()
            raise NotADatasetURL(f"{store.url}: no {MANIFEST}: not a dataset")
        data, etag = got
        view = cache.root / "views" / f"{_digest(store.url)[:16]}-{hashlib.sha256(data).hexdigest()[:24]}"
        if (view / ".complete").exists():
            os.utime(view)
            snap = Snapshot(store.url, view, etag)
            if list_foreign:
                snap.problems, snap.foreign = _bucket_problems(store, data)
            return snap
        try:
            d = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
            d = {}
        entries = d.get("shards", []) if isinstance(d, dict) and isinstance(d.get("shards"), list) else []
        wanted = sum(int(e.get("bytes", 0)) for e in entries if isinstance(e, dict) and isinstance(e.get("bytes"), int))
        if wanted > cache.max_bytes:
            raise ObjectStoreError(f"{store.url}: {wanted} bytes of shards, more than the cache holds ({cache.max_bytes}; "
                                   "set ALLOCGEN_CACHE_BYTES or cache_bytes=)")
        tmp = cache._tmp()
        (tmp / "shards").mkdir(parents=True)
        (tmp / MANIFEST).write_bytes(data)
        vanished = False
        for e in entries:
            rel = e.get("path") if isinstance(e, dict) else None
            if key_problem(rel) is not None or (tmp / rel).exists():
                continue  # refused (or listed twice) by the local path gate, with its message: never fetched
            try:
                obj, sha = cache.fetch(store, rel)
            except FileNotFoundError:
                vanished = True
                continue
            if verify and sha != e.get("sha256"):
                shutil.rmtree(tmp, ignore_errors=True)
                raise ObjectStoreError(f"{store.where(rel)}: checksum mismatch: object sha256 {sha}, manifest {e.get('sha256')}")
            cache._link(obj, tmp / rel)
        after = store.head(MANIFEST)
        if vanished and after is not None and after.etag != etag:
            shutil.rmtree(tmp, ignore_errors=True)
            continue  # a build replaced the manifest meanwhile: read the new generation
        (tmp / ".complete").touch()
        try:
            os.rename(tmp, view)
        except OSError:  # another process made the same view meanwhile
            shutil.rmtree(tmp, ignore_errors=True)
        cache.trim(keep={view})
        snap = Snapshot(store.url, view, etag)
        if list_foreign:
            snap.problems, snap.foreign = _bucket_problems(store, data)
        return snap
    raise ObjectStoreError(f"{store.url}: the manifest kept changing while it was read ({SNAPSHOT_TRIES} tries)")


def _bucket_problems(store: ObjectStore, data: bytes) -> tuple[list[str], list[str]]:
    """Objects under the prefix that the manifest does not list (foreign, or staged by a running or killed build):
    reported, never read, never deleted."""
    try:
        d = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        return [], []
    if not isinstance(d, dict):
        return [], []
    listed = {e.get("path") for e in d.get("shards", []) if isinstance(e, dict)} if isinstance(d.get("shards"), list) else set()
    staged = set(d.get("staging", [])) if isinstance(d.get("staging"), list) and all(
        isinstance(s, str) for s in d.get("staging", [])) else set()
    problems, foreign = [], []
    objects: list[ObjectInfo] = store.list()
    for o in objects:
        if o.rel in (MANIFEST, LOCK) or o.rel in listed:
            continue
        if o.rel not in staged:  # a staged object is a running or interrupted build's, as on disk: no problem
            foreign.append(o.rel)
            problems.append(f"{store.where(o.rel)}: not listed in manifest (a foreign or half-uploaded object; left alone)")
    return problems, foreign


# -- sources (maps) ----------------------------------------------------------------------------------------

M3ED_SUFFIXES = ("_global.pcd", ".pcd", "_pose_gt.h5")


def source_objects(url: str, kind: str, storage_options: dict[str, Any] | None = None) -> tuple[ObjectStore, list[ObjectInfo]]:
    """The objects a source at `url` is read from: the object itself, or (m3ed, rosbag) the objects under it as
    a folder (for m3ed only the map and poses, never the raw data beside them). FileNotFoundError if none."""
    store = ObjectStore(url, storage_options)
    parent, _, base = store.loc.prefix.rpartition("/")
    if not base:
        raise FileNotFoundError(f"{url}: names a bucket, not a map")
    single = ObjectStore(f"s3://{store.loc.bucket}/{parent}", storage_options)
    info = single.head(base)
    if info is not None and info.size > 0 and kind != "m3ed":
        return single, [info]
    objs = [o for o in store.list("") if o.rel and not o.rel.endswith("/")]
    if kind == "m3ed":
        objs = [o for o in objs if "/" not in o.rel and o.rel in {base + s for s in M3ED_SUFFIXES}]
    if not objs:
        raise FileNotFoundError(f"{url}: no such object or folder in the bucket")
    return store, objs


def objects_key(objs: list[ObjectInfo]) -> str:
    """The content key of a source on object storage at plan time: its objects' names, ETags and sizes."""
    return _digest(*(f"{o.rel}\0{o.etag}\0{o.size}" for o in sorted(objs, key=lambda o: o.rel)))


def local_source(url: str, kind: str, expect_key: str | None = None, storage_options: dict[str, Any] | None = None,
                 cache: ObjectCache | None = None) -> str:
    """A local path of the source at `url` (a file, or a folder of its files under their own names), fetched into
    the cache once per (object, ETag). `expect_key` (objects_key at plan time): the source must be unchanged."""
    cache = cache or ObjectCache()
    store, objs = source_objects(url, kind, storage_options)
    key = objects_key(objs)
    if expect_key is not None and key != expect_key:
        raise ObjectStoreError(f"{url}: changed since the build was planned (its objects' ETags differ): rerun the build")
    base = store.loc.prefix.rpartition("/")[2] if len(objs) > 1 or kind == "m3ed" else objs[0].rel
    folder = cache.root / "sources" / key[:32]
    dest = folder / base
    if (folder / ".complete").exists():
        os.utime(folder)
        return str(dest)
    tmp = cache._tmp()
    for o in objs:
        obj, _ = cache.fetch(store, o.rel, etag=o.etag, size=o.size)
        target = tmp / base if len(objs) == 1 and kind != "m3ed" else tmp / base / o.rel
        cache._link(obj, target)
    (tmp / ".complete").touch()
    try:
        os.rename(tmp, folder)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
    cache.trim(keep={folder})
    return str(dest)

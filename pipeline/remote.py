"""Landing shards in a dataset on object storage (`--out s3://bucket/prefix`): the same guarantees as
`pipeline.landing` gives a folder, from conditional requests instead of renames and flock.

- The manifest is the single commit point: every save replaces it with If-Match on the ETag this build read
  or wrote last (If-None-Match: * when the prefix has none yet), so of two builds at most one ever commits;
  the other stops with a one-line CommitConflict (storage.objectstore.commit).
- A shard is uploaded by its worker under a key of its own (`shards/<id>-<random>.h5`) that the manifest
  stages first and lists only after the uploaded bytes were read back and matched the sha256: staged keys
  are the build's temporary names (S3 has no rename; a copy would move every byte twice).
- Only keys a manifest staged are ever deleted (they were written by a build); foreign objects stay.
- The lock is `.lock`, a lease object (storage.objectstore.LeaseLock).

The driver keeps a local copy of the manifest (`mirror`) so the folder code (Manifest, the path gate that
confines every key under shards/) runs unchanged; only the bytes it commits leave the machine.
"""

from __future__ import annotations

import shutil
import tempfile
import weakref
from pathlib import Path
from typing import Any

from allocgen.pipeline.config import Workflow
from allocgen.pipeline.landing import ManifestKeeper
from allocgen.pipeline.workflow import ConfigError, workflow_to_dict
from allocgen.storage.atomic import fault_point
from allocgen.storage.manifest import MANIFEST_NAME, Manifest, read_manifest_json
from allocgen.storage.objectstore import LeaseLock, ObjectStore, commit, key_problem
from allocgen.storage.paths import ManifestError


class RemoteDataset:
    """A dataset prefix seen by the build driver: the store, the manifest's ETag, its local mirror."""

    def __init__(self, url: str, storage_options: dict[str, Any] | None = None):
        self.store = ObjectStore(url, storage_options)
        self.url = self.store.url
        self.mirror = Path(tempfile.mkdtemp(prefix="allocgen-manifest-"))
        (self.mirror / "shards").mkdir()
        weakref.finalize(self, shutil.rmtree, self.mirror, True)  # the mirror lives as long as this object
        self.etag: str | None = None

    def refresh(self) -> bool:
        """Read the manifest into the mirror (and its ETag); False if the prefix has none."""
        got = self.store.read(MANIFEST_NAME)
        target = self.mirror / MANIFEST_NAME
        if got is None:
            target.unlink(missing_ok=True)
            self.etag = None
            return False
        target.write_bytes(got[0])
        self.etag = got[1]
        return True

    def state(self, again: bool = True) -> str:
        """"dataset" or "empty" (a build makes it one); ConfigError for a prefix of other objects or another manifest."""
        if self.refresh():
            try:
                d = read_manifest_json(self.mirror)
            except ManifestError:
                d = {}
            if not ("schema_version" in d and isinstance(d.get("shards"), list)):
                raise ConfigError(f"{self.url}/{MANIFEST_NAME}: not an allocgen dataset manifest; choose another --out")
            return "dataset"
        others = [o.rel for o in self.store.list() if o.rel != ".lock"]
        if MANIFEST_NAME in others and again:  # another build created it after the read above: read it
            return self.state(again=False)
        if others:
            raise ConfigError(f"{self.url}: holds {len(others)} object(s) and no {MANIFEST_NAME} (e.g. {others[0]}): "
                              "not an allocgen dataset; choose a new or empty --out prefix")
        return "empty"

    def ensure(self, wf: Workflow) -> None:
        """Make the prefix a dataset (an empty manifest, created with If-None-Match: *) before anything else is written."""
        self.store.check_bucket()
        if self.state() == "dataset":
            return
        Manifest(name=wf.name, workflow=workflow_to_dict(wf)).save(self.mirror)
        self.store.put(MANIFEST_NAME, (self.mirror / MANIFEST_NAME).read_bytes(), create=True)  # None: another build made it
        self.refresh()

    def lock(self) -> LeaseLock:
        return LeaseLock(self.store)

    def exists(self, rel: str) -> bool:
        return key_problem(rel) is None and self.store.head(rel) is not None

    def intact(self, rel: str, sha256: str | None, size: int | None) -> bool:
        """The object a manifest entry lists is the one that was verified when it was listed: its size and the
        sha256 recorded with it at upload (the worker that copies its data downloads it and checks it again)."""
        info = self.store.head(rel) if key_problem(rel) is None else None
        return bool(info and sha256 and info.metadata.get("sha256") == sha256 and (size is None or info.size == size))

    def commit(self, data: bytes) -> None:
        self.etag = commit(self.store, data, self.etag)
        fault_point("manifest:committed")


class RemoteKeeper(ManifestKeeper):
    """ManifestKeeper over a bucket prefix: saves are conditional commits, deletes only of staged keys."""

    def __init__(self, target: RemoteDataset, wf: Workflow):
        self.target = target
        target.refresh()
        super().__init__(target.mirror, wf)

    def save(self) -> None:
        self.manifest.save(self.folder)  # the local mirror, through the path gate
        self.target.commit((self.folder / MANIFEST_NAME).read_bytes())

    def _delete(self, rel: str) -> None:
        if key_problem(rel) is None:
            self.target.store.delete(rel)
        fault_point("unlink:done")

    def recover(self) -> None:
        """Delete what a killed build was uploading or deleting (staged, unlisted); the caller saves."""
        for rel in self.manifest.staging:
            if not self._listed(rel):
                self._delete(rel)
        self.manifest.staging = []

    def finish(self, delete_unfinished: bool) -> None:
        if delete_unfinished:
            for rel in self.manifest.staging:
                if not self._listed(rel) and self.target.exists(rel):
                    self._delete(rel)
        keep = [rel for rel in self.manifest.staging if not self._listed(rel) and self.target.exists(rel)]
        if keep != self.manifest.staging:
            self.manifest.staging = keep
            self.save()

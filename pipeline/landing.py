"""Landing shards in a dataset folder: the folder's lock, its manifest as the driver keeps it, and making a
new folder a dataset. Every change is atomic, so a build killed at any moment leaves a valid folder.
"""

from __future__ import annotations

import fcntl
import os
import re
import uuid
from pathlib import Path
from typing import Self

from allocgen.pipeline.config import Workflow
from allocgen.pipeline.planning import ShardPlan
from allocgen.pipeline.shardwork import plan_shards
from allocgen.pipeline.worker import ShardOutcome
from allocgen.pipeline.workflow import ConfigError, workflow_to_dict
from allocgen.storage.atomic import fault_point, remove_stale_temps
from allocgen.storage.manifest import Manifest, read_manifest_json
from allocgen.storage.paths import ManifestError, safe_shard_path, shard_path, staged_exists, unlink_staged


class FolderLock:
    """An exclusive flock on DIR/.lock: a second build is refused; a killed build's lock dies with it (the file
    stays and is taken over); a build that ends any other way removes the file."""

    def __init__(self, folder: Path):
        self.path = folder / ".lock"
        self.fh = None

    def __enter__(self) -> Self:
        while True:
            try:  # never through a symlink: the pid would be written to whatever it points at
                fh = os.fdopen(os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644), "r+")
            except OSError as exc:
                raise ConfigError(f"{self.path}: cannot open the lock file ({exc.strerror}; a symlink?)") from None
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                fh.seek(0)
                holder = fh.read().strip() or "unknown"
                fh.close()
                raise ConfigError(f"{self.path.parent}: in use by another build (pid {holder}); wait for it or stop it") from None
            try:  # the holder we waited on may have removed the file we opened: lock the one at the path
                same = os.stat(self.path).st_ino == os.fstat(fh.fileno()).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            fh.close()
        self.fh = fh
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        return self

    def __exit__(self, *exc) -> None:
        self.path.unlink(missing_ok=True)  # while still holding the lock: nobody else can hold this file
        fcntl.flock(self.fh, fcntl.LOCK_UN)
        self.fh.close()


class ManifestKeeper:
    """The driver's side of the manifest: every change is saved atomically, and a shard file is created or
    deleted only while the saved manifest lists it under `staging` (the same replace that stops listing a
    shard stages its file), so a build killed at any moment leaves a valid folder. Only files the manifest
    names, all through `storage.paths`, and the build's own temporary files are ever deleted."""

    def __init__(self, folder: Path, wf: Workflow):
        self.folder = folder
        exists = (folder / "manifest.json").exists()
        self.manifest = Manifest.load(folder) if exists else Manifest(name=wf.name)
        self.manifest.workflow = workflow_to_dict(wf)
        self.order = {spec.shard_id: i for i, spec in enumerate(plan_shards(wf))}

    def save(self) -> None:
        self.manifest.save(self.folder)

    def _delete(self, rel: str) -> None:
        """Delete a staged file through an open handle of DIR/shards (storage.paths.unlink_staged): whatever is
        renamed or swapped for a symlink meanwhile, nothing outside DIR/shards is ever deleted."""
        unlink_staged(self.folder, rel)
        fault_point("unlink:done")

    def _listed(self, rel: str) -> bool:
        return any(s["path"] == rel for s in self.manifest.shards)

    def recover(self) -> None:
        """Delete what a killed build was creating or deleting (staged, unlisted) and its temporary files.
        They stay staged in the saved manifest until the next save (which the caller makes)."""
        remove_stale_temps(self.folder / "shards", nofollow=True)  # the lock is ours: no writer of this folder runs
        remove_stale_temps(self.folder, keep_live=True)  # manifest temporaries (a report's of a live pid stay)
        for rel in self.manifest.staging:
            if not self._listed(rel):
                self._delete(rel)
        self.manifest.staging = []

    def mark_stale(self, shard_ids: list[str]) -> None:
        """Mark the listed shards this build replaces (saved with the next stage()): until each lands anew its
        settings may be the earlier build's, which validate then does not compare with the others'."""
        for sid in shard_ids:
            entry = self.manifest.shard(sid)
            if entry is not None:
                entry["stale"] = True

    def stage(self, rels: list[str]) -> None:
        self.manifest.staging = sorted(set(self.manifest.staging) | set(rels))
        self.save()

    def _unstage(self, rel: str | None) -> None:  # the caller saves
        self.manifest.staging = [r for r in self.manifest.staging if r != rel]

    def _unlist(self, rel: str | None) -> bool:
        """Stage a file that no longer has an entry (the caller saves, then deletes it); False if still listed."""
        if not rel or self._listed(rel):
            return False
        if safe_shard_path(self.folder, rel, flat=True)[0] is None:
            return False  # a listed file in a sub-folder of shards/ was not written by a build: left alone
        self.manifest.staging = sorted(set(self.manifest.staging) | {rel})
        return True

    def land(self, outcome: ShardOutcome) -> None:
        """List a finished shard; the file it replaces is staged in the same save, then deleted."""
        old = self.manifest.shard(outcome.shard_id)
        seconds = dict(outcome.seconds)
        if old is not None and outcome.action in ("relabel", "rewrite") and isinstance(old.get("seconds"), dict):
            # the stages it did not run keep the times of the build that ran them (relabel runs labels only,
            # rewrite none), so the report's time per stage stays true
            ran = ("labels",) if outcome.action == "relabel" else ()
            seconds = {s: (seconds.get(s, 0.0) if s in ran else old["seconds"].get(s, 0.0)) for s in seconds}
        entry = {"id": outcome.shard_id, "path": outcome.path, "n_samples": outcome.n_samples, "n_rejects": outcome.n_rejects,
                 "sha256": outcome.sha256, "bytes": outcome.bytes, "keys": outcome.keys, "tiles": outcome.tiles,
                 "sources": [outcome.source], "rejects": dict(outcome.rejects), "seconds": seconds}
        local = shard_path(self.folder, outcome.path)
        if local.exists():  # plan compares it (and the size) before the checksum; a bucket's shard has no local file
            entry["mtime_ns"] = local.stat().st_mtime_ns
        info = outcome.source_info if outcome.source_info is not None else (old or {}).get("source_info")
        if info is not None:  # a relabel or rewrite loads no map: the entry keeps what the build recorded
            entry["source_info"] = info
        self.manifest.upsert_shard(entry)
        self.manifest.shards.sort(key=lambda e: self.order.get(e["id"], len(self.order)))  # workflow order, not finish order
        self._unstage(entry["path"])
        self.manifest.clear_failed(outcome.source, entry["id"])
        retire = old is not None and old["path"] != entry["path"] and self._unlist(old["path"])
        self.save()
        if retire:
            self._delete(old["path"])

    def fail(self, plan: ShardPlan, error: str) -> None:
        self.manifest.add_failed(plan.spec.source.name if plan.spec else plan.shard_id, error, shard=plan.shard_id)
        self._unstage(plan.dest)
        self.save()

    def remove(self, shard_id: str) -> None:
        """Drop a shard's entry and stage its file in one save, then delete the file."""
        entry = self.manifest.remove_shard(shard_id)
        if entry and self._unlist(entry["path"]):
            self.save()
            self._delete(entry["path"])

    def finish(self, delete_unfinished: bool) -> None:
        """Unstage the files this build deleted; files of shards that did not finish are deleted first when
        nothing can still write them (`delete_unfinished`), else they stay staged for the next build."""
        if delete_unfinished:
            for rel in self.manifest.staging:
                if not self._listed(rel) and staged_exists(self.folder, rel):
                    self._delete(rel)
        keep = [rel for rel in self.manifest.staging if not self._listed(rel) and staged_exists(self.folder, rel)]
        if keep != self.manifest.staging:
            self.manifest.staging = keep
            self.save()


def _remove_stale_new_folders(folder: Path) -> None:
    """Delete the half-made `.NAME.new-PID-HEX` folders (an empty manifest at most) of builds killed while
    creating `folder`: the build's own temporary names, and only those whose process is gone."""
    pattern = re.compile(rf"^\.{re.escape(folder.name)}\.new-(\d+)-[0-9a-f]{{6}}$")
    for p in folder.parent.iterdir():
        m = pattern.match(p.name)
        if not m or p.is_symlink() or not p.is_dir():
            continue
        try:
            os.kill(int(m.group(1)), 0)
            continue  # its build still runs
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        remove_stale_temps(p)  # its build is gone
        inside = list(p.iterdir())
        if all(q.is_file() and not q.is_symlink() and q.name == "manifest.json" for q in inside):
            for q in inside:
                q.unlink()
            p.rmdir()


def dataset_folder_state(folder: Path) -> str:
    """"dataset" (it holds an allocgen manifest), "empty" or "absent" (a build makes it one); a ConfigError
    for anything else (a file, a folder of other files, another manifest): it is never adopted, the build
    would treat its files as its own. `plan` asks the same question, so it refuses what build refuses."""
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{folder}: exists and is not a folder")
    if (folder / "manifest.json").exists() or (folder / "manifest.json").is_symlink():
        try:
            d = read_manifest_json(folder)
        except (ManifestError, OSError):
            d = {}
        if not ("schema_version" in d and isinstance(d.get("shards"), list)):
            raise ConfigError(f"{folder / 'manifest.json'}: not an allocgen dataset manifest; choose another --out")
        return "dataset"
    if folder.exists():
        if any(folder.iterdir()):
            raise ConfigError(f"{folder}: not empty and not an allocgen dataset (no manifest.json); "
                              f"choose a new or empty --out")
        return "empty"
    return "absent"


def ensure_dataset_folder(folder: Path, wf: Workflow) -> None:
    """Make `folder` a dataset (an empty manifest) before anything else is written into it. A new folder is
    made complete under a hidden temporary name and renamed, so no moment leaves a folder without manifest.
    A folder that holds anything but is not an allocgen dataset is refused (`dataset_folder_state`)."""
    state = dataset_folder_state(folder)
    if state == "dataset":
        return
    empty = Manifest(name=wf.name, workflow=workflow_to_dict(wf))
    if state == "empty":
        empty.save(folder)
        return
    folder.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_new_folders(folder)
    tmp = folder.parent / f".{folder.name}.new-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    tmp.mkdir()
    empty.save(tmp)
    try:
        os.rename(tmp, folder)
        fault_point("dataset:renamed")
    except OSError:  # another build created it meanwhile: use theirs
        (tmp / "manifest.json").unlink()
        tmp.rmdir()

"""Planning a build: compare every shard the workflow asks for with the dataset's manifest, computing nothing.

Each shard gets an action (up_to_date, build, relabel, rewrite, remove) and a reason; `PlanOverview` groups them for
`allocgen plan` (counts by action, unreadable sources once each, the settings that changed since the
folder was built).
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from allocgen.pipeline.config import Workflow
from allocgen.pipeline.keys import plan_change, shard_keys
from allocgen.pipeline.shardwork import ShardSpec, plan_shards
from allocgen.pipeline.sources import SourceError, precheck_source, source_content_hash
from allocgen.pipeline.workflow import workflow_to_dict
from allocgen.storage.atomic import sha256_file
from allocgen.storage.manifest import Manifest
from allocgen.storage.paths import shard_path
from allocgen.storage.validate import shard_open_problem

ACTIONS = ("up_to_date", "build", "relabel", "rewrite", "remove")
UNREADABLE = "source unreadable"


@dataclass
class ShardPlan:
    """What a build would do with one shard: up_to_date, missing, stale (relabel or rebuild),
    stored in an outdated layout (rewrite) or remove."""

    shard_id: str
    action: str  # up_to_date | build | relabel | rewrite | remove
    reason: str
    spec: ShardSpec | None = None
    keys: dict[str, str] = field(default_factory=dict)
    old_path: str | None = None  # the listed file (relabel input, deleted once the new one is listed)
    source_hash: str = ""  # content hash of the source file(s) at plan time
    dest: str | None = None  # where the worker writes the new file, relative to the dataset folder
    source_error: str | None = None  # why the source cannot be read (action build, reason "source unreadable")
    old_sha256: str = ""  # the listed file's checksum (a worker fetching it from a bucket checks it)


def _intact(path: Path, sha256: str | None, rel: str) -> bool:
    """The stored file is what the manifest lists (sha256) and passes the checked open a relabel or rewrite reads it
    through (a FIFO, links or virtual data are damage: the shard is rebuilt from its source, never read)."""
    try:
        return bool(sha256) and sha256_file(path) == sha256 and shard_open_problem(path, rel) is None
    except OSError:
        return False


DAMAGED = "stored file damaged"


def stored_damage(path: Path, entry: dict[str, Any], verify: bool = False) -> str | None:
    """Why the stored file no longer matches its manifest entry (None if it does). Cheap first: its size, then
    its mtime against the one recorded when it landed; the sha256 is read only when the mtime differs (or is not
    recorded) or with `verify`, so an untouched dataset plans without reading its shards."""
    try:
        st = path.stat()
    except OSError as exc:
        return f"{DAMAGED} (cannot stat it: {exc.strerror})"
    if "bytes" in entry and st.st_size != entry["bytes"]:
        return f"{DAMAGED} (its size differs from the manifest's: {st.st_size} != {entry['bytes']} bytes)"
    if (verify or st.st_mtime_ns != entry.get("mtime_ns")) and not _intact(path, entry.get("sha256"), entry["path"]):
        return f"{DAMAGED} (its sha256 differs from the manifest's, or it is not a sound shard)"
    return None


class DatasetTarget(Protocol):
    """A dataset that is not a local folder (pipeline.remote.RemoteDataset): its manifest in a local mirror folder
    and its shard objects asked about by key."""

    mirror: Path

    def exists(self, rel: str) -> bool: ...

    def intact(self, rel: str, sha256: str | None, size: int | None) -> bool: ...


def plan_build(wf: Workflow, folder: Path | DatasetTarget, verify: bool = False) -> list[ShardPlan]:
    """Compare every shard the workflow asks for with the manifest, without computing anything (a stored file
    that changed since it landed is rebuilt: `stored_damage`; `verify` reads every checksum)."""
    target = None if isinstance(folder, Path) else folder
    if target is not None:
        folder = target.mirror
    assert isinstance(folder, Path)
    manifest = Manifest.load(folder) if (folder / "manifest.json").exists() else Manifest(name=wf.name)
    listed = {s["id"]: s for s in manifest.shards}
    failed = {f.get("source") for f in manifest.failed}
    hashes: dict[str, str | Exception] = {}
    plans: list[ShardPlan] = []
    for spec in plan_shards(wf):
        src = spec.source
        if src.name not in hashes:
            try:
                hashes[src.name] = source_content_hash(src, wf.base_dir, wf.storage_options)
                # refusals that need no cluster: a map smaller than the tile, known from its files' bounds
                refusal = precheck_source(src, wf.base_dir, (wf.tile.size[0], wf.tile.size[1]))
                if refusal is not None:
                    hashes[src.name] = SourceError(refusal)
            except Exception as exc:  # noqa: BLE001 - a missing source is planned as a failure, not a crash
                hashes[src.name] = exc
        h = hashes[src.name]
        if isinstance(h, Exception):
            plans.append(ShardPlan(spec.shard_id, "build", f"{UNREADABLE}: {h}", spec, source_error=str(h)))
            continue
        keys = shard_keys(wf, src, h, spec.tile_indices)
        old = listed.get(spec.shard_id)
        if old is None:
            why = "its source failed before" if src.name in failed else "missing"
            plans.append(ShardPlan(spec.shard_id, "build", why, spec, keys, source_hash=h))
            continue
        if not (target.exists(old["path"]) if target else shard_path(folder, old["path"]).exists()):
            plans.append(ShardPlan(spec.shard_id, "build", "listed file missing", spec, keys, source_hash=h))
            continue
        action, why = plan_change(old.get("keys", {}), keys)
        # relabel and rewrite copy the stored file's data: a damaged file is rebuilt, never laundered (always
        # checked by its sha256); an up-to-date one is checked cheaply unless `verify`
        if target is not None:
            damage = None if action not in ("relabel", "rewrite") or target.intact(
                old["path"], old.get("sha256"), old.get("bytes")) else f"{DAMAGED} (its sha256 differs from the manifest's)"
        else:
            damage = stored_damage(shard_path(folder, old["path"]), old, verify=verify or action in ("relabel", "rewrite"))
        if damage is not None and action != "build":
            action, why = "build", damage
        plans.append(ShardPlan(spec.shard_id, action, why, spec, keys, old_path=old["path"], source_hash=h,
                               old_sha256=str(old.get("sha256", ""))))
    wanted = {p.shard_id for p in plans}
    for shard_id, entry in listed.items():
        if shard_id not in wanted:
            plans.append(ShardPlan(shard_id, "remove", "no longer in the workflow", old_path=entry["path"]))
    return plans


@dataclass
class PlanOverview:
    """A plan grouped for people: counts by action, each unreadable source once, the changed settings."""

    folder: Path
    has_manifest: bool
    counts: Counter  # action -> shards
    groups: dict[tuple[str, str], list[str]]  # (action, reason) -> shard ids, sources that read, not up to date
    unreadable: dict[str, tuple[str, int]]  # source name -> (error, shards)
    changed_settings: list[str]  # "label.w_t: 1.0 -> 5.0", against the workflow recorded in the manifest

    @property
    def changes(self) -> int:
        return sum(n for a, n in self.counts.items() if a != "up_to_date")


def overview(wf: Workflow, folder: Path, plans: list[ShardPlan]) -> PlanOverview:
    """Group `plans` (of `wf` against `folder`) for `allocgen plan`."""
    has_manifest = (folder / "manifest.json").exists()
    groups: dict[tuple[str, str], list[str]] = {}
    unreadable: dict[str, tuple[str, int]] = {}
    for p in plans:
        if p.source_error is not None and p.spec is not None:
            error, n = unreadable.get(p.spec.source.name, (p.source_error, 0))
            unreadable[p.spec.source.name] = (error, n + 1)
        elif p.action != "up_to_date":
            groups.setdefault((p.action, p.reason), []).append(p.shard_id)
    recorded = Manifest.load(folder).workflow if has_manifest else {}
    changed = setting_changes(recorded, workflow_to_dict(wf)) if recorded else []
    return PlanOverview(folder, has_manifest, Counter(p.action for p in plans), groups, unreadable, changed)


def setting_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Dotted keys whose value differs between two recorded workflows, as "key: old -> new" (sources by name)."""
    new = json.loads(json.dumps(new))  # as stored: tuples are lists
    out: list[str] = []

    def by_name(sources: Any) -> dict[str, Any]:
        return {s.get("name"): s for s in sources if isinstance(s, dict)} if isinstance(sources, list) else {}

    def walk(a: Any, b: Any, path: str) -> None:
        if isinstance(a, dict) and isinstance(b, dict):
            for k in sorted(set(a) | set(b), key=str):
                if k not in a:
                    out.append(f"{path}{k}: added")
                elif k not in b:
                    out.append(f"{path}{k}: removed")
                else:
                    walk(a[k], b[k], f"{path}{k}.")
        elif a != b:
            out.append(f"{path.rstrip('.')}: {json.dumps(a)} -> {json.dumps(b)}")

    for key in sorted(set(old) | set(new)):
        if key == "sources":
            walk(by_name(old.get(key)), by_name(new.get(key)), "sources.")
        elif key in old and key in new:
            walk(old[key], new[key], f"{key}.")
        else:
            out.append(f"{key}: {'added' if key in new else 'removed'}")
    return out

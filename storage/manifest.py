"""The dataset manifest (`manifest.json`, schema `schemas/manifest.schema.json`), replaced atomically."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from allocgen.storage.atomic import atomic_write_text
from allocgen.storage.files import read_limited
from allocgen.storage.paths import (
    MAX_MANIFEST_BYTES,
    ManifestError,
    check_manifest_ids,
    check_manifest_paths,
    safe_file_stem,
)
from allocgen.storage.shard import SCHEMA_VERSION, ShardInfo

MANIFEST_NAME = "manifest.json"


def _now() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def shard_entry(
    shard_id: str,
    info: ShardInfo,
    keys: dict[str, str],
    sources: list[str] | None = None,
    tiles: list[str] | None = None,
    path: str | None = None,
) -> dict[str, Any]:
    """A manifest shard entry for a shard written as shards/<shard_id>.h5 (or `path`)."""
    return {
        "id": shard_id,
        "path": path or f"shards/{safe_file_stem(shard_id)}.h5",
        "n_samples": int(info.n_samples),
        "n_rejects": int(info.n_rejects),
        "sha256": info.sha256,
        "bytes": int(info.bytes),
        "keys": dict(keys),
        "sources": list(sources or []),
        "tiles": list(tiles or []),
    }


def read_manifest_json(folder: Path) -> dict[str, Any]:
    """folder/manifest.json as a JSON object: FileNotFoundError if absent, ManifestError (one line) if unreadable."""
    where = Path(folder) / MANIFEST_NAME
    try:
        text = read_limited(where, MAX_MANIFEST_BYTES).decode("utf-8")
        d = json.loads(text)
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ManifestError(f"{where}: not a readable JSON manifest ({first[:200]})") from None
    if not isinstance(d, dict):
        raise ManifestError(f"{where}: not a JSON object")
    return d


@dataclass
class Manifest:
    """What a dataset folder holds: every shard (relative path, counts, checksum, stage keys) and failed sources."""

    name: str
    workflow: dict[str, Any] = field(default_factory=dict)
    shards: list[dict[str, Any]] = field(default_factory=list)
    failed: list[dict[str, str]] = field(default_factory=list)
    # Shard files a build may be creating or deleting right now: present or not, they are not part of
    # the dataset, so a build killed between a rename and a manifest update leaves a valid folder.
    staging: list[str] = field(default_factory=list)
    created: str = field(default_factory=_now)
    schema_version: str = SCHEMA_VERSION

    @classmethod
    def load(cls, folder: Path) -> Manifest:
        """Read folder/manifest.json: FileNotFoundError if absent, ManifestError (one line naming the file and
        the key) if it is not a manifest, UnsafePath if a path in it leaves folder/shards."""
        folder = Path(folder)
        d = read_manifest_json(folder)
        where = folder / MANIFEST_NAME
        if not isinstance(d.get("name"), str):
            raise ManifestError(f"{where}: name: missing or not a string")
        for key, item_type in (("shards", dict), ("failed", dict), ("staging", str)):
            items = d.get(key, [])
            if not isinstance(items, list):
                raise ManifestError(f"{where}: {key}: not a list")
            for i, item in enumerate(items):
                if not isinstance(item, item_type):
                    raise ManifestError(f"{where}: {key}/{i}: not a {'string' if item_type is str else 'JSON object'}")
        for i, e in enumerate(d.get("shards", [])):
            if not isinstance(e.get("id"), str):
                raise ManifestError(f"{where}: shards/{i}/id: missing or not a string")
        check_manifest_ids(folder, d)
        check_manifest_paths(folder, d)
        if not isinstance(d.get("workflow", {}), dict):
            raise ManifestError(f"{where}: workflow: not a JSON object")
        return cls(
            name=d["name"],
            workflow=d.get("workflow", {}),
            shards=list(d.get("shards", [])),
            failed=list(d.get("failed", [])),
            staging=list(d.get("staging", [])),
            created=d.get("created", _now()),
            schema_version=d.get("schema_version", SCHEMA_VERSION),
        )

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        order = ["schema_version", "name", "created", "workflow", "shards", "failed", "staging"]
        return {k: d[k] for k in order}

    def save(self, folder: Path) -> None:
        """Replace folder/manifest.json atomically (temp file, fsync, os.replace, fsync folder)."""
        text = json.dumps(self.to_json(), indent=1, sort_keys=False) + "\n"
        atomic_write_text(Path(folder) / MANIFEST_NAME, text)

    def shard(self, shard_id: str) -> dict[str, Any] | None:
        return next((s for s in self.shards if s.get("id") == shard_id), None)

    def upsert_shard(self, entry: dict[str, Any]) -> None:
        """Insert the entry or replace the one with the same id (order kept)."""
        for i, s in enumerate(self.shards):
            if s.get("id") == entry["id"]:
                self.shards[i] = entry
                return
        self.shards.append(entry)

    def remove_shard(self, shard_id: str) -> dict[str, Any] | None:
        """Drop the entry with this id; returns it (or None)."""
        for i, s in enumerate(self.shards):
            if s.get("id") == shard_id:
                return self.shards.pop(i)
        return None

    def add_failed(self, source: str, error: str, shard: str | None = None) -> None:
        """Record a shard (or, without `shard`, a source) that could not be built, replacing an earlier record."""
        self.clear_failed(source, shard)
        self.failed.append({"source": source, "error": error} | ({"shard": shard} if shard else {}))

    def clear_failed(self, source: str, shard: str | None = None) -> None:
        """Forget the failure record of this shard (or, without `shard`, every record of the source)."""
        self.failed = [f for f in self.failed
                       if f.get("source") != source or (shard is not None and f.get("shard", shard) != shard)]

    @property
    def n_samples(self) -> int:
        return sum(int(s.get("n_samples", 0)) for s in self.shards)

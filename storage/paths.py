"""The one gate for paths read from a manifest: every shard, staged or failed path resolves inside DIR/shards.

A manifest is data a user (or an attacker) can edit. Before any command reads, writes or deletes a file
named in it, the name goes through `shard_path` (or `safe_shard_path`, which returns the reason instead of
raising): no absolute paths, no `..`, nothing outside `shards/`, no symlink that leaves the folder, and
`DIR/shards` itself a real folder, not a symlink (else deleting "unlisted" files would reach its target).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
SNAPSHOT_TRIES = 20

SHARDS_DIR = "shards"


class ManifestError(ValueError):
    """A manifest.json that cannot be used (not JSON, wrong structure, unsafe paths); one line naming it."""


class UnsafePath(ManifestError):
    """A path in a manifest that does not stay inside DIR/shards; the message names the entry."""


def shards_dir_problem(folder: Path) -> str | None:
    """Why DIR/shards cannot hold shards (a symlink or not a folder), or None if it is a folder or absent."""
    d = Path(folder) / SHARDS_DIR
    if d.is_symlink():
        return f"{SHARDS_DIR}/ is a symlink (to {os.readlink(d)}), not a folder of the dataset"
    if d.exists() and not d.is_dir():
        return f"{SHARDS_DIR}/ is not a folder"
    return None


def safe_shard_path(folder: Path, rel: Any) -> tuple[Path | None, str | None]:
    """(folder/rel, None) if the manifest path `rel` stays inside folder/shards, else (None, reason)."""
    if not isinstance(rel, str):
        return None, f"path is a {type(rel).__name__}, not a string"
    if not rel or "\x00" in rel:
        return None, "empty path or NUL character in path"
    if os.path.isabs(rel) or rel.startswith(("/", "\\")):
        return None, "absolute path"
    parts = Path(rel).parts
    if ".." in parts or ".." in rel.split("\\"):
        return None, "path contains '..'"
    if len(parts) < 2 or parts[0] != SHARDS_DIR:
        return None, f"path not under {SHARDS_DIR}/"
    why = shards_dir_problem(folder)
    if why:
        return None, why
    p = Path(folder) / rel
    try:
        root = (Path(folder) / SHARDS_DIR).resolve()
        resolved = p.resolve()
    except (OSError, RuntimeError) as e:  # a symlink loop
        return None, f"cannot resolve path ({e})"
    if root not in resolved.parents:
        return None, f"path escapes the dataset folder (resolves to {resolved})"
    return p, None


def shard_path(folder: Path, rel: Any, where: str = "manifest.json") -> Path:
    """folder/rel for a manifest path that stays inside folder/shards, else UnsafePath naming `where` and `rel`."""
    p, why = safe_shard_path(folder, rel)
    if p is None:
        raise UnsafePath(f"{Path(folder) / where}: {rel!r}: {why}")
    return p


def manifest_path_problems(folder: Path, manifest: dict[str, Any], keys: tuple[str, ...] = ("shards", "staging", "failed"),
                           where: str | None = None) -> list[str]:
    """One line per path in a (raw) manifest that the gate refuses (shards[].path, staging[], failed[].path),
    plus one if DIR/shards is a symlink; `where` names the manifest in the lines (default: its path)."""
    folder = Path(folder)
    shards_label = SHARDS_DIR if where else str(folder / SHARDS_DIR)
    where = where or str(folder / "manifest.json")
    if not isinstance(manifest, dict):
        return [f"{where}: not a JSON object"]
    why = shards_dir_problem(folder)
    lines = [f"{shards_label}: {why}"] if why else []
    for key in keys:
        items = manifest.get(key, [])
        if not isinstance(items, list):
            lines.append(f"{where}: {key}: not a list")
            continue
        for i, item in enumerate(items):
            if key == "staging":
                rel, name = item, f"staging/{i}"
            elif isinstance(item, dict):
                if key == "failed" and "path" not in item:
                    continue  # a failure record names a source and a shard id, not a file
                rel, name = item.get("path"), f"{key}/{i}/path"
            else:
                lines.append(f"{where}: {key}/{i}: not an object")
                continue
            _, bad = safe_shard_path(folder, rel)
            if bad and bad != why:  # a symlinked shards/ is reported once, above
                lines.append(f"{where}: {name}: {rel!r}: {bad}")
    return lines


def check_manifest_paths(folder: Path, manifest: dict[str, Any]) -> None:
    """Raise UnsafePath (one line, the first refused entry and how many) unless every manifest path is safe."""
    lines = manifest_path_problems(folder, manifest)
    if lines:
        more = f" (and {len(lines) - 1} more)" if len(lines) > 1 else ""
        raise UnsafePath(lines[0] + more)


def manifest_bytes(folder: Path) -> bytes | None:
    """The manifest's current bytes (None if unreadable): what `read_consistently` compares."""
    try:
        return (Path(folder) / "manifest.json").read_bytes()
    except OSError:
        return None


def read_consistently(folder: Path, read: Callable[[], T], ok: Callable[[T], bool] = lambda _: True,
                      tries: int = SNAPSHOT_TRIES) -> T:
    """Run `read()` (which loads the manifest and reads what it lists) until it reads one generation of the
    folder: a build deletes a listed file only after a manifest replace stopped listing it, so a read that
    failed (raised, or `ok` is False) while the manifest changed read a stale snapshot and is repeated.
    A failure with an unchanged manifest is real and is returned / raised."""
    for attempt in range(tries):
        before = manifest_bytes(folder)
        try:
            result = read()
        except Exception:
            if attempt + 1 == tries or manifest_bytes(folder) == before:
                raise
            continue
        if ok(result) or attempt + 1 == tries or manifest_bytes(folder) == before:
            return result
    raise AssertionError("unreachable")

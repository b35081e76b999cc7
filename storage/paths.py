"""The one gate for paths read from a manifest: every shard, staged or failed path resolves inside DIR/shards.

A manifest is data a user (or an attacker) can edit. Before any command reads, writes or deletes a file
named in it, the name goes through `shard_path` (or `safe_shard_path`, which returns the reason instead of
raising): no absolute paths, no `..`, nothing outside `shards/`, no symlink that leaves the folder, and
`DIR/shards` itself a real folder, not a symlink (else deleting "unlisted" files would reach its target).
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from allocgen.storage.files import DirHandle, FileRefused, read_limited

T = TypeVar("T")
SNAPSHOT_TRIES = 20

SHARDS_DIR = "shards"
# the manifest schema's shard id pattern ($defs/shard/properties/id), minus "." and ".."; ids name files
ID_PATTERN = re.compile(r"^(?!\.\.?$)[A-Za-z0-9_.-]{1,200}$")
MAX_MANIFEST_BYTES = 512 << 20  # a paper-scale manifest (650 shards) is < 1 MB; 100,000 shards ~ 100 MB


class ManifestError(ValueError):
    """A manifest.json that cannot be used (not JSON, wrong structure, unsafe paths); one line naming it."""


class UnsafePath(ManifestError):
    """A path in a manifest that does not stay inside DIR/shards; the message names the entry."""


def id_problem(value: Any) -> str | None:
    """Why `value` is not a shard id (letters, digits, `_ . -`, at most 200, not "." or ".."), or None."""
    if not isinstance(value, str):
        return f"a {type(value).__name__}, not a string"
    if not ID_PATTERN.match(value):
        shown = value if len(value) <= 80 else f"{value[:60]}... ({len(value)} characters)"
        return f"{shown!r} is not a shard id (1-200 letters, digits and _ . -, not '.' or '..'; ids name files)"
    return None


def safe_file_stem(value: Any, what: str = "shard id") -> str:
    """`value` for use in a file name (`gallery/{stem}-3.png`, `shards/{stem}-<hex>.h5`): an id from a manifest or a
    workflow, checked against the id pattern, so no separator, '..' or absolute path ever reaches a file name.
    UnsafePath (one line) otherwise: every writer that builds a name from an id goes through here."""
    why = id_problem(value)
    if why is not None:
        raise UnsafePath(f"{what} {why}")
    return str(value)


def shards_dir_problem(folder: Path) -> str | None:
    """Why DIR/shards cannot hold shards (a symlink or not a folder), or None if it is a folder or absent."""
    d = Path(folder) / SHARDS_DIR
    if d.is_symlink():
        return f"{SHARDS_DIR}/ is a symlink (to {os.readlink(d)}), not a folder of the dataset"
    if d.exists() and not d.is_dir():
        return f"{SHARDS_DIR}/ is not a folder"
    return None


def safe_shard_path(folder: Path, rel: Any, flat: bool = False) -> tuple[Path | None, str | None]:
    """(folder/rel, None) if the manifest path `rel` stays inside folder/shards, else (None, reason); `flat`: and
    names a file directly in shards/ (staged paths: a build writes and deletes nothing in sub-folders)."""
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
    if flat and (len(parts) != 2 or "\\" in rel):
        return None, f"staged path in a sub-folder of {SHARDS_DIR}/ (a build stages only files it writes, directly in {SHARDS_DIR}/)"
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
            _, bad = safe_shard_path(folder, rel, flat=key == "staging")
            if bad and bad != why:  # a symlinked shards/ is reported once, above
                lines.append(f"{where}: {name}: {rel!r}: {bad}")
    return lines


def check_manifest_paths(folder: Path, manifest: dict[str, Any]) -> None:
    """Raise UnsafePath (one line, the first refused entry and how many) unless every manifest path is safe."""
    lines = manifest_path_problems(folder, manifest)
    if lines:
        more = f" (and {len(lines) - 1} more)" if len(lines) > 1 else ""
        raise UnsafePath(lines[0] + more)


def check_manifest_ids(folder: Path, manifest: dict[str, Any]) -> None:
    """ManifestError naming the first shard entry whose id is not a shard id (ids become file names)."""
    for i, e in enumerate(manifest.get("shards", [])):
        why = id_problem(e.get("id")) if isinstance(e, dict) else None
        if why is not None:
            raise ManifestError(f"{Path(folder) / 'manifest.json'}: shards/{i}/id: {why}")


def staged_name(rel: str) -> str:
    """The file name of a staged path `shards/NAME` (ValueError for anything else: staged paths are flat)."""
    parts = rel.split("/")
    if len(parts) != 2 or parts[0] != SHARDS_DIR or not parts[1] or parts[1] in (".", "..") or "\\" in rel:
        raise UnsafePath(f"{rel!r}: not a file directly in {SHARDS_DIR}/")
    return parts[1]


def open_shards_dir(folder: Path) -> DirHandle:
    """DIR/shards held open (no symlink followed: a swapped-in link is refused, not entered); UnsafePath if not."""
    with DirHandle.open(folder) as top:
        try:
            return top.sub(SHARDS_DIR)
        except FileRefused as exc:
            raise UnsafePath(f"{exc}") from None


def unlink_staged(folder: Path, rel: str) -> bool:
    """Delete the staged file `rel` (shards/NAME) through a handle of DIR/shards: nothing outside it, whatever is
    renamed meanwhile; a symlink is removed itself. False if it was absent."""
    name = staged_name(rel)
    with open_shards_dir(folder) as shards:
        return shards.unlink(name)


def staged_exists(folder: Path, rel: str) -> bool:
    """Anything (a symlink included) at the staged path `rel`, looked up through a handle of DIR/shards."""
    name = staged_name(rel)
    with open_shards_dir(folder) as shards:
        return shards.lstat(name) is not None


def manifest_bytes(folder: Path) -> bytes | None:
    """The manifest's current bytes (None if unreadable): what `read_consistently` compares."""
    try:
        return read_limited(Path(folder) / "manifest.json", MAX_MANIFEST_BYTES)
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

"""Atomic file replacement: write to a temporary name in the same folder, fsync, rename, fsync the folder.

A process killed at any moment leaves either the old file or the new one at the final name, plus at
most a hidden temporary file (`.<name>.tmp-<pid>-<hex>`) that readers ignore and `remove_stale_temps`
deletes.
"""

from __future__ import annotations

import os
import re
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

TEMP_PATTERN = re.compile(r"^\..+\.tmp-\d+-[0-9a-f]+$")


def temp_name(final: Path) -> Path:
    """A unique hidden temporary path next to `final` (same folder, hence same file system)."""
    return final.with_name(f".{final.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")


def is_temp(path: Path) -> bool:
    """True for names made by `temp_name` (left behind by a killed writer)."""
    return bool(TEMP_PATTERN.match(path.name))


def fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(folder: Path) -> None:
    """Make a rename inside `folder` durable."""
    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary path; on normal exit fsync it and rename it to `final`, on error delete it.

    The caller writes (and may verify, raising to abort) the file at the yielded path.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(final)
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, final)
        fsync_dir(final.parent)
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise


def atomic_write_bytes(final: Path, data: bytes) -> None:
    """Replace `final` with `data` atomically."""
    with atomic_path(final) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def atomic_write_text(final: Path, text: str) -> None:
    atomic_write_bytes(final, text.encode("utf-8"))


def remove_stale_temps(folder: Path) -> list[Path]:
    """Delete temporary files left by killed writers in `folder`; returns what was removed.

    Only safe when no writer is running on `folder`.
    """
    removed = []
    for p in Path(folder).iterdir():
        if is_temp(p) and p.is_file():
            p.unlink()
            removed.append(p)
    return removed

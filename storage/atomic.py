"""Atomic file replacement: write to a temporary name in the same folder, fsync, rename, fsync the folder.
Also the content hash (`sha256_file`) that manifests record and readers check.

A process killed at any moment leaves either the old file or the new one at the final name, plus at
most a hidden temporary file (`.<name>.tmp-<pid>-<hex>`) that readers ignore and `remove_stale_temps`
deletes.

`fault_point(step)` marks each step of a write (for tests only): with ALLOCGEN_FAULT_AT=STEP#N in the
environment the Nth such step of a process SIGKILLs the build (its process group when the driver leads one),
so a test can stop a build at every write point, not only at random moments; ALLOCGEN_FAULT_TRACE=FILE
appends "PID STEP" for every step passed.
"""

from __future__ import annotations

import hashlib
import os
import re
import secrets
import signal
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

TEMP_PATTERN = re.compile(r"^\..+\.tmp-\d+-[0-9a-f]+$")
FAULT_ENV, FAULT_PGID_ENV, FAULT_TRACE_ENV = "ALLOCGEN_FAULT_AT", "ALLOCGEN_FAULT_PGID", "ALLOCGEN_FAULT_TRACE"
_fault_counts: Counter = Counter()


def fault_point(step: str) -> None:
    """A point where a kill must leave a valid folder; does nothing unless a test asks (see module doc)."""
    at, trace = os.environ.get(FAULT_ENV), os.environ.get(FAULT_TRACE_ENV)
    if not (at or trace):
        return
    _fault_counts[step] += 1
    if trace:
        with open(trace, "a", encoding="utf-8") as fh:
            fh.write(f"{os.getpid()} {step}\n")
    if at == f"{step}#{_fault_counts[step]}":
        pgid = os.environ.get(FAULT_PGID_ENV, "")
        if pgid.isdigit() and int(pgid) > 1 and os.getpgid(0) == int(pgid):
            os.killpg(int(pgid), signal.SIGKILL)  # the driver and its workers at once, like a power cut
        os.kill(os.getpid(), signal.SIGKILL)


def fault_group() -> None:
    """In a driver started as its process group's leader, let fault points kill the whole group (tests only)."""
    if os.environ.get(FAULT_ENV) and os.getpgid(0) == os.getpid():
        os.environ[FAULT_PGID_ENV] = str(os.getpid())


def fault_kind(path: Path) -> str:
    return path.suffix.lstrip(".") or "file"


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
        fault_point(f"{fault_kind(final)}:written")
        os.replace(tmp, final)
        fsync_dir(final.parent)
        fault_point(f"{fault_kind(final)}:replaced")
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise


def atomic_write_bytes(final: Path, data: bytes) -> None:
    """Replace `final` with `data` atomically."""
    with atomic_path(final) as tmp, open(tmp, "wb") as fh:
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


def sha256_file(path: Path, block: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's content, read in `block`-byte pieces."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            h.update(chunk)
    return h.hexdigest()

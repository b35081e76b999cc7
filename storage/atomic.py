"""Atomic file replacement: write to a temporary name, fsync, rename, fsync the folder. Also the content hash
(`sha256_file`) that manifests record and readers check.

Temporaries live in a folder only allocgen writes, `.allocgen-tmp/` next to the final file (same file system), as
`<pid>-<hex>.<name>`, created exclusively (never someone else's file) and renamed through open handles of both
folders (no symlink followed on the way). A process killed at any moment leaves either the old file or the new
one at the final name, plus at most a temporary in `.allocgen-tmp/` that readers ignore and the next run of the
same command deletes (`remove_stale_temps`); a file of the user's, whatever its name, is never one. The folder is
removed whenever it is left empty, and writers recreate it when it vanished under them.

`fault_point(step)` marks each step of a write (for tests only): with ALLOCGEN_FAULT_AT=STEP#N in the
environment the Nth such step of a process SIGKILLs the build (its process group when the driver leads one),
so a test can stop a build at every write point, not only at random moments; ALLOCGEN_FAULT_TRACE=FILE
appends "PID STEP" for every step passed. ALLOCGEN_FAULT_ONCE=FILE fires the fault in one process only, the first
to create FILE (a Dask worker restarted by its nanny must not die again at the same step).
"""

from __future__ import annotations

import hashlib
import os
import re
import secrets
import shutil
import signal
import stat
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from allocgen.storage.files import DirHandle, FileRefused, check_name, open_regular

TEMP_DIR = ".allocgen-tmp"
TEMP_PATTERN = re.compile(r"^(\d+)-[0-9a-f]{8}\.(.+)$")  # inside TEMP_DIR: <pid>-<hex>.<final name>
FAULT_ENV, FAULT_PGID_ENV, FAULT_TRACE_ENV = "ALLOCGEN_FAULT_AT", "ALLOCGEN_FAULT_PGID", "ALLOCGEN_FAULT_TRACE"
FAULT_ONCE_ENV = "ALLOCGEN_FAULT_ONCE"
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
        once = os.environ.get(FAULT_ONCE_ENV)
        if once:
            try:
                os.close(os.open(once, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
            except FileExistsError:
                return  # fired already, in this or another process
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
    """A fresh temporary path for `final`: in its folder's TEMP_DIR, `<pid>-<hex>.<name>` (the suffix kept)."""
    return final.parent / TEMP_DIR / f"{os.getpid()}-{secrets.token_hex(4)}.{final.name}"


def is_temp(path: Path) -> bool:
    """True for names made by `temp_name` (inside a TEMP_DIR folder)."""
    return path.parent.name == TEMP_DIR and bool(TEMP_PATTERN.match(path.name))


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


def _parent_handle(folder: Path, nofollow: bool) -> DirHandle:
    if not nofollow:
        return DirHandle.open(folder)
    with DirHandle.open(folder.parent) as up:  # the folder itself is entered without following a symlink
        return up.sub(folder.name)


def _new_temp(parent: DirHandle, name: str, directory: bool = False) -> tuple[DirHandle, str]:
    """(handle of parent's TEMP_DIR, a new temporary `<pid>-<hex>.<name>` created in it, exclusively). Retried when
    another process removed the (then empty) TEMP_DIR between our mkdir and our create."""
    for attempt in range(5):
        tmpdir = parent.sub(TEMP_DIR, create=True)
        tmp = f"{os.getpid()}-{secrets.token_hex(4)}.{check_name(name)}"
        try:
            if directory:
                os.mkdir(tmp, 0o755, dir_fd=tmpdir.fd)
            else:
                tmpdir.create(tmp)
            return tmpdir, tmp
        except FileNotFoundError:
            tmpdir.close()
            if attempt == 4:
                raise
        except BaseException:
            tmpdir.close()
            raise
    raise AssertionError("unreachable")


def tidy_temp_dir(parent: DirHandle) -> None:
    """Remove parent's TEMP_DIR if it is empty (any error, e.g. not empty: left as is)."""
    with suppress(OSError):
        os.rmdir(TEMP_DIR, dir_fd=parent.fd)


@contextmanager
def atomic_path(final: Path, nofollow_parent: bool = False, fault_points: bool = True) -> Iterator[Path]:
    """Yield a temporary path; on normal exit fsync it and rename it to `final`, on error delete it.

    The caller writes (and may verify, raising to abort) the file at the yielded path, a path through the open
    handle of the temporary folder (storage.files.DirHandle.path). `nofollow_parent`: refuse `final`'s folder if it
    is a symlink (shards/), instead of writing wherever it points. `fault_points=False`: a file the folder's
    validity does not depend on (the dataset's metadata), left out of the fault tests.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    with _parent_handle(final.parent, nofollow_parent) as parent:
        tmpdir, tmp = _new_temp(parent, final.name)
        try:
            yield tmpdir.path(tmp)
            fsync_file(tmpdir.path(tmp))
            if fault_points:
                fault_point(f"{fault_kind(final)}:written")
            tmpdir.rename(tmp, parent, final.name)
            parent.fsync()
            if fault_points:
                fault_point(f"{fault_kind(final)}:replaced")
        except BaseException:
            tmpdir.unlink(tmp)
            raise
        finally:
            tmpdir.close()
            tidy_temp_dir(parent)


def atomic_write_bytes(final: Path, data: bytes, fault_points: bool = True) -> None:
    """Replace `final` with `data` atomically."""
    with atomic_path(final, fault_points=fault_points) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def atomic_write_text(final: Path, text: str, fault_points: bool = True) -> None:
    atomic_write_bytes(final, text.encode("utf-8"), fault_points)


@contextmanager
def temp_folder(parent: DirHandle, name: str) -> Iterator[tuple[DirHandle, str]]:
    """A new empty folder for a whole output (the report) in parent's TEMP_DIR: (TEMP_DIR handle, its name); removed
    with what is left in it on exit (after a successful rename nothing is)."""
    tmpdir, tmp = _new_temp(parent, name, directory=True)
    try:
        yield tmpdir, tmp
    finally:
        if tmpdir.lstat(tmp) is not None:
            shutil.rmtree(tmp, dir_fd=tmpdir.fd, ignore_errors=True)
        tmpdir.close()
        tidy_temp_dir(parent)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(folder: Path, keep_live: bool = False, nofollow: bool = False) -> list[str]:
    """Delete the temporaries (files, and folders of whole outputs) that killed writers left in folder/TEMP_DIR, of
    any pid, then the folder if empty; returns their names. Nothing else is touched: only names of TEMP_PATTERN in
    a TEMP_DIR that is a real folder (no symlink followed). `keep_live`: keep those of processes that still run
    (when other writers may be at work; the pids are this host's). Without it, only safe when no writer runs.
    `nofollow`: `folder` itself is not entered if it is a symlink (shards/)."""
    removed: list[str] = []
    try:
        top = _parent_handle(Path(folder), nofollow)
    except (FileNotFoundError, FileRefused):
        return removed
    with top:
        try:
            tmpdir = top.sub(TEMP_DIR)
        except (FileNotFoundError, FileRefused):
            return removed
        with tmpdir:
            for name in tmpdir.names():
                m = TEMP_PATTERN.match(name)
                if m is None or (keep_live and _alive(int(m.group(1)))):
                    continue
                st = tmpdir.lstat(name)
                if st is None:
                    continue
                if stat.S_ISDIR(st.st_mode):
                    shutil.rmtree(name, dir_fd=tmpdir.fd, ignore_errors=True)
                else:
                    tmpdir.unlink(name)
                removed.append(name)
        tidy_temp_dir(top)
    return removed


def sha256_file(path: Path, block: int = 1 << 20, max_bytes: int | None = None) -> str:
    """Hex SHA-256 of a regular file's content (of at most `max_bytes`), read in `block`-byte pieces; FileRefused
    for a FIFO, device or socket (which would block or never end) before anything is read."""
    h = hashlib.sha256()
    with os.fdopen(open_regular(path, max_bytes), "rb") as fh:
        while chunk := fh.read(block):
            h.update(chunk)
    return h.hexdigest()

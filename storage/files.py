"""Files as claims: every read opens a regular file of bounded size without blocking, and every change inside a
folder goes through an open directory handle, so no name is re-resolved through a symlink swapped in meanwhile.

`open_regular` refuses FIFOs, devices, sockets and folders before opening (a FIFO would block `open()`, /dev/zero
never ends) and checks the size it found against the caller's bound; `read_limited` reads a small file (workflow,
manifest) whole through it. `DirHandle` is a folder held open (`O_DIRECTORY`; sub-folders also `O_NOFOLLOW`): names
inside are single path components, resolved against the handle (`dir_fd` system calls), and `path(name)` gives a
path through `/proc/self/fd` for libraries that only take paths (h5py), which the kernel resolves from the same
handle.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
from pathlib import Path
from types import TracebackType

PROC_FD = Path("/proc/self/fd")
HAS_PROC_FD = PROC_FD.is_dir()


class FileRefused(OSError):
    """A file that is not read: not a regular file, larger than allowed, or a symlink where none may be.
    `str()` names the file; `why` is the reason alone (for callers whose line names the file already)."""

    def __init__(self, path: str | Path, why: str) -> None:
        super().__init__(f"{path}: {why}")
        self.path, self.why = str(path), why

    def __str__(self) -> str:
        return f"{self.path}: {self.why}"


def kind_of(mode: int) -> str:
    """What a file of this st_mode is, in words ("a FIFO", "a character device", ...)."""
    for test, what in ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symlink")):
        if test(mode):
            return what
    return "a special file"


def size_text(n: int) -> str:
    for unit, k in (("GiB", 30), ("MiB", 20), ("KiB", 10)):
        if n >= 1 << k:
            return f"{n / (1 << k):.1f} {unit}"
    return f"{n} bytes"


def open_regular(path: str | Path, max_bytes: int | None = None, hint: str = "") -> int:
    """A read-only descriptor of `path` (symlinks followed), which must be a regular file of at most `max_bytes`;
    FileRefused otherwise (`hint`: what to do about a file that is too large), OSError if it cannot be opened.
    Never blocks: the type is checked before opening, and again on the descriptor (O_NONBLOCK) in case the
    file was replaced in between."""
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise FileRefused(path, f"not a regular file ({kind_of(st.st_mode)})")
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    try:
        fst = os.fstat(fd)
        if not stat.S_ISREG(fst.st_mode):
            raise FileRefused(path, f"not a regular file ({kind_of(fst.st_mode)})")
        if max_bytes is not None and fst.st_size > max_bytes:
            raise FileRefused(path, f"{size_text(fst.st_size)} ({fst.st_size} bytes), more than the "
                                    f"{size_text(max_bytes)} allowed{f'; {hint}' if hint else ''}")
        return fd
    except BaseException:
        os.close(fd)
        raise


def fd_path(fd: int, fallback: str | Path) -> str:
    """A path that opens the file or folder of descriptor `fd` itself (/proc/self/fd/N), else `fallback`."""
    return str(PROC_FD / str(fd)) if HAS_PROC_FD else str(fallback)


def read_limited(path: str | Path, max_bytes: int, hint: str = "") -> bytes:
    """The whole content of a regular file of at most `max_bytes` (FileRefused, OSError)."""
    fd = open_regular(path, max_bytes, hint)
    with os.fdopen(fd, "rb") as fh:
        data = fh.read(max_bytes + 1)
    if len(data) > max_bytes:  # it grew after the check
        raise FileRefused(path, f"more than the {size_text(max_bytes)} allowed{f'; {hint}' if hint else ''}")
    return data


def check_name(name: str) -> str:
    """`name` if it is one path component (no '/', not '.' or '..', no NUL), else ValueError."""
    if not name or "/" in name or "\x00" in name or name in (".", ".."):
        raise ValueError(f"{name!r}: not a single file name")
    return name


class DirHandle:
    """A folder held open: names inside are resolved against it, never through a path again."""

    def __init__(self, fd: int, label: Path) -> None:
        self.fd, self.label = fd, Path(label)

    @classmethod
    def open(cls, path: str | Path, nofollow: bool = False) -> DirHandle:
        """Open a folder named by the caller (`nofollow`: refuse it if it is a symlink)."""
        flags = os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC | (os.O_NOFOLLOW if nofollow else 0)
        try:
            return cls(os.open(path, flags), Path(path))
        except OSError as exc:
            if exc.errno in (errno.ELOOP, errno.ENOTDIR):
                raise FileRefused(path, "a symlink or not a folder") from None
            raise

    def sub(self, name: str, create: bool = False) -> DirHandle:
        """The sub-folder `name` (made if `create`), refused if it is a symlink or not a folder."""
        check_name(name)
        if create:
            with contextlib.suppress(FileExistsError):
                os.mkdir(name, 0o755, dir_fd=self.fd)
        try:
            fd = os.open(name, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC, dir_fd=self.fd)
        except OSError as exc:
            if exc.errno in (errno.ELOOP, errno.ENOTDIR):
                raise FileRefused(self.label / name, "a symlink or not a folder; not entered") from None
            raise
        return DirHandle(fd, self.label / name)

    def path(self, name: str) -> Path:
        """A path to `name` in this folder that the kernel resolves from the handle (for h5py, matplotlib)."""
        return Path(fd_path(self.fd, self.label)) / check_name(name)

    def lstat(self, name: str) -> os.stat_result | None:
        """`name`'s own status (a symlink is not followed), None if absent."""
        try:
            return os.stat(check_name(name), dir_fd=self.fd, follow_symlinks=False)
        except FileNotFoundError:
            return None

    def names(self) -> list[str]:
        return sorted(os.listdir(self.fd))

    def create(self, name: str, mode: int = 0o644) -> None:
        """Create the empty file `name`; FileExistsError if anything has that name (never someone else's file)."""
        os.close(os.open(check_name(name), os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC,
                         mode, dir_fd=self.fd))

    def unlink(self, name: str, missing_ok: bool = True) -> bool:
        """Remove `name` (a symlink itself, never its target); False if it was absent."""
        try:
            os.unlink(check_name(name), dir_fd=self.fd)
            return True
        except FileNotFoundError:
            if not missing_ok:
                raise
            return False

    def rename(self, name: str, dest: DirHandle, dest_name: str) -> None:
        """Rename `name` here to `dest_name` in `dest` (replacing it), both resolved from their handles."""
        os.replace(check_name(name), check_name(dest_name), src_dir_fd=self.fd, dst_dir_fd=dest.fd)

    def fsync(self) -> None:
        os.fsync(self.fd)

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def __enter__(self) -> DirHandle:
        return self

    def __exit__(self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

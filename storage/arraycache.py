"""A content-addressed cache of named numpy arrays: one file per key, written atomically, checked before use.

File layout: MAGIC, a little-endian uint32 header length, a JSON header {"key", "arrays": [{"name", "dtype",
"shape"}], "sha256": of the payload}, then the arrays' raw C-order bytes back to back. A reader trusts nothing
of it: the file must be a regular file (not a symlink) of bounded size, the header's key must be the one asked
for, every dtype must be the caller's, the sizes must add up to the file's, and the payload's SHA-256 must match;
otherwise the entry is reported damaged and the caller rebuilds and replaces it. Writers write a temporary file
and rename it (`storage.atomic`), so workers building the same entry at once each leave a whole file.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import struct
from pathlib import Path

import numpy as np

from allocgen.storage.atomic import atomic_path

MAGIC = b"ALLOCGEN-ARRAYS\x01"
MAX_HEADER = 1 << 16  # bytes
MAX_FILE = 1 << 34  # bytes: a claim larger than this is not read


class CacheDamaged(Exception):
    """A cache file that exists but cannot be trusted (the message says why)."""


def entry_path(folder: Path, key: str, suffix: str) -> Path:
    """The file of `key` in `folder` (a key is hex: it cannot leave the folder)."""
    if not key or any(c not in "0123456789abcdef" for c in key):
        raise ValueError(f"cache key {key!r} is not lowercase hex")
    return Path(folder) / f"{key}{suffix}"


def save_arrays(path: Path, key: str, arrays: dict[str, np.ndarray]) -> None:
    """Write `arrays` under `key` at `path`, atomically (replacing what is there)."""
    parts = [np.ascontiguousarray(a) for a in arrays.values()]
    h = hashlib.sha256()
    for a in parts:
        if a.size:  # a zero-size array has no bytes (and memoryview cannot cast its shape)
            h.update(memoryview(a).cast("B"))
    header = json.dumps({"key": key, "sha256": h.hexdigest(),
                         "arrays": [{"name": n, "dtype": a.dtype.str, "shape": list(a.shape)} for n, a in zip(arrays, parts)]}
                        ).encode()
    with atomic_path(Path(path), fault_points=False) as tmp, open(tmp, "wb") as fh:  # a cache: no dataset write point
        fh.write(MAGIC + struct.pack("<I", len(header)) + header)
        for a in parts:
            if a.size:
                fh.write(memoryview(a).cast("B"))
        fh.flush()
        os.fsync(fh.fileno())


def load_arrays(path: Path, key: str, dtypes: dict[str, str]) -> dict[str, np.ndarray] | None:
    """The arrays stored under `key` at `path` (exactly the names of `dtypes`, each of its dtype), or None when
    there is no file; CacheDamaged (with the reason) for a file that is not a whole, matching entry."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    where = f"{path}: cache entry"
    if not stat.S_ISREG(st.st_mode):
        raise CacheDamaged(f"{where} is not a regular file")
    if st.st_size > MAX_FILE:
        raise CacheDamaged(f"{where} is {st.st_size} bytes, more than {MAX_FILE}")
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    with os.fdopen(fd, "rb") as fh:
        head = fh.read(len(MAGIC) + 4)
        if len(head) < len(MAGIC) + 4 or head[: len(MAGIC)] != MAGIC:
            raise CacheDamaged(f"{where} has no cache header")
        (n_header,) = struct.unpack("<I", head[len(MAGIC):])
        if n_header > MAX_HEADER:
            raise CacheDamaged(f"{where} claims a {n_header}-byte header")
        try:
            header = json.loads(fh.read(n_header))
            entries = [(str(e["name"]), str(e["dtype"]), [int(v) for v in e["shape"]]) for e in header["arrays"]]
            stored_key, digest = str(header["key"]), str(header["sha256"])
        except (ValueError, KeyError, TypeError) as exc:
            raise CacheDamaged(f"{where} has a broken header ({type(exc).__name__})") from None
        if stored_key != key:
            raise CacheDamaged(f"{where} holds key {stored_key[:16]}..., not {key[:16]}...")
        if [e[0] for e in entries] != list(dtypes) or any(e[1] != np.dtype(dtypes[e[0]]).str for e in entries):
            raise CacheDamaged(f"{where} holds other arrays than expected")
        sizes = []
        for _, dt, shape in entries:
            if any(v < 0 for v in shape):
                raise CacheDamaged(f"{where} claims a negative array size")
            sizes.append(int(np.prod(shape, dtype=np.float64)) * np.dtype(dt).itemsize)
        if len(MAGIC) + 4 + n_header + sum(sizes) != st.st_size:
            raise CacheDamaged(f"{where} is {st.st_size} bytes; its header describes {len(MAGIC) + 4 + n_header + sum(sizes)}")
        payload = fh.read()
    if hashlib.sha256(payload).hexdigest() != digest:
        raise CacheDamaged(f"{where} fails its checksum")
    out, at = {}, 0
    for (name, dt, shape), n in zip(entries, sizes):
        out[name] = np.frombuffer(payload, dtype=dt, count=n // np.dtype(dt).itemsize, offset=at).reshape(shape).copy()
        at += n
    return out

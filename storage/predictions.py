"""The predictions file of the benchmark (`allocgen evaluate DIR --predictions FILE`): format, checks, writer.

A predictions file is NPZ (numpy's zip of .npy arrays) or HDF5, holding
- `keys` (N,) strings `SHARD_ID:ROW`, the sample names `allocgen show` uses (unique);
- `times` (N, M_max) float32/float64 seconds: predicted durations, zero-padded like `traj_times`; the predicted
  segment count of a row is its number of leading positive entries;
- optionally `n_segments` (N,) integers: the predicted counts, which must agree with `times`;
- optionally `inference_ms` (N,) floats >= 0: the model's time per sample, which Comp. Time adds to the QP's;
- optionally `dataset`: the fingerprint of the dataset the predictions were made for (`dataset_fingerprint`;
  an NPZ member or an HDF5 root attribute), compared by the scorer so a file made for another dataset is refused.

Everything in the file is a claim: the file must be a regular file of at most MAX_BYTES, an NPZ member's
header is read (dtype, shape, no pickles) before its data, an HDF5 file goes through the shard checks of
`storage.validate.check_structure` (hard links only, no external or virtual storage, sizes within the file)
and may hold only the datasets above. A bad file is a PredictionsError: one line naming the file, the array
or key, and the problem.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from allocgen.storage.atomic import atomic_path
from allocgen.storage.manifest import Manifest
from allocgen.storage.validate import check_structure, clip

MAX_BYTES = 1 << 30  # a predictions file of 260,000 samples x 10 segments with its keys is about 40 MB
MAX_KEY_CHARS = 256
MAX_MEMBERS = 8  # NPZ members (4 are known)
ARRAYS = ("keys", "times", "n_segments", "inference_ms", "dataset")
FINGERPRINT_PREFIX = "allocgen-corridors-v1:"
KEY_PATTERN = re.compile(r"^([A-Za-z0-9_.-]+):([0-9]{1,12})$")  # the manifest's shard id pattern, a row number
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
ZIP_MAGIC = b"PK\x03\x04"


class PredictionsError(ValueError):
    """A predictions file that cannot be scored; one line naming the file, the array or key, and the problem."""


@dataclass(frozen=True)
class Predictions:
    """A checked predictions file: keys, durations (float64, zero-padded), predicted counts, dataset fingerprint."""

    path: Path
    keys: list[str]
    times: np.ndarray  # (N, M) float64, rows checked by `check_times`
    n_segments: np.ndarray  # (N,) int64: leading positive entries of each row
    dataset: str | None
    inference_ms: np.ndarray | None = None  # (N,) float64 ms, when the file has them


def dataset_fingerprint(folder: Path | str) -> str:
    """The identity of a dataset's corridors: a hash of its manifest's shard ids, sample counts and the stage key
    of the corridors they were built from (the shard's sha256 when a manifest entry records no stage keys).

    A relabel (new `label.*` settings) keeps it, since predictions name corridors; a rebuild with another seed,
    other sources or other corridor settings changes it."""
    manifest = Manifest.load(Path(folder))
    items = []
    for e in manifest.shards:
        keys = e.get("keys") if isinstance(e.get("keys"), dict) else {}
        items.append([str(e.get("id")), int(e.get("n_samples", 0)), str(keys.get("corridors") or e.get("sha256", ""))])
    digest = hashlib.sha256(json.dumps(items, separators=(",", ":")).encode()).hexdigest()
    return FINGERPRINT_PREFIX + digest


def parse_key(key: str) -> tuple[str, int] | None:
    """(shard id, row) of a sample key `SHARD_ID:ROW`, or None when it is not one."""
    m = KEY_PATTERN.match(key)
    return (m.group(1), int(m.group(2))) if m else None


def check_times(times: np.ndarray, keys: Sequence[str], where: str, n_segments: np.ndarray | None = None) -> np.ndarray:
    """The predicted segment count of every row of `times` (N, M); PredictionsError for the first bad row.

    A row is positive durations then zeros: NaN/inf, negative entries, an all-zero row, and a positive entry after
    a zero are refused; given `n_segments`, it must equal the number of leading positive entries."""
    t = times
    bad_value = ~np.isfinite(t)
    if bad_value.any():
        r, c = np.argwhere(bad_value)[0]
        raise PredictionsError(f"{where}: times row {r} (key {keys[r]}): segment {c} is {t[r, c]} (not finite)")
    neg = t < 0
    if neg.any():
        r, c = np.argwhere(neg)[0]
        raise PredictionsError(f"{where}: times row {r} (key {keys[r]}): segment {c} is {t[r, c]:.6g} s (negative)")
    pos = t > 0
    count = np.argmin(np.concatenate([pos, np.zeros((len(t), 1), bool)], axis=1), axis=1).astype(np.int64)
    empty = np.flatnonzero(count == 0)
    if len(empty):
        r = int(empty[0])
        raise PredictionsError(f"{where}: times row {r} (key {keys[r]}): first segment is 0 s "
                               "(a prediction has at least one positive duration)")
    later = pos.sum(axis=1) != count
    if later.any():
        r = int(np.flatnonzero(later)[0])
        c = int(count[r] + np.flatnonzero(pos[r, count[r]:])[0])
        raise PredictionsError(f"{where}: times row {r} (key {keys[r]}): segment {c} is {t[r, c]:.6g} s after a zero at "
                               f"segment {count[r]} (durations are positive, then zero padding)")
    if n_segments is not None:
        diff = np.flatnonzero(n_segments != count)
        if len(diff):
            r = int(diff[0])
            raise PredictionsError(f"{where}: n_segments row {r} (key {keys[r]}): {n_segments[r]}, but times has "
                                   f"{count[r]} leading positive duration(s) (zero or positive times inside the count)")
    return count


def _file_kind(path: Path) -> str:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise PredictionsError(f"{path}: no such file") from None
    except OSError as e:
        raise PredictionsError(f"{path}: cannot read ({e.strerror or e})") from None
    if not stat.S_ISREG(st.st_mode):
        raise PredictionsError(f"{path}: not a regular file")
    if st.st_size > MAX_BYTES:
        raise PredictionsError(f"{path}: {st.st_size} bytes, more than the {MAX_BYTES} a predictions file may have")
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head.startswith(ZIP_MAGIC):
        return "npz"
    if head == HDF5_MAGIC or h5py.is_hdf5(str(path)):
        return "hdf5"
    raise PredictionsError(f"{path}: neither an NPZ nor an HDF5 file")


def _read_npz(path: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise PredictionsError(f"{path}: not a readable NPZ file ({e})") from None
    with zf:
        infos = zf.infolist()
        if len(infos) > MAX_MEMBERS:
            raise PredictionsError(f"{path}: {len(infos)} members, at most {MAX_MEMBERS} (keys, times, n_segments, inference_ms, dataset)")
        total = 0
        for info in infos:
            name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            if name not in ARRAYS:
                raise PredictionsError(f"{path}: {clip(info.filename, 80)}: unexpected array (expected {', '.join(ARRAYS)})")
            if name in out:
                raise PredictionsError(f"{path}: {name}: stored twice")
            total += info.file_size
            if total > MAX_BYTES:
                raise PredictionsError(f"{path}: {name}: arrays of more than {MAX_BYTES} bytes uncompressed")
            try:
                with zf.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                    elif version in ((2, 0), (3, 0)):
                        shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
                    else:
                        raise ValueError(f"npy format version {version}")
                    if dtype.hasobject:
                        raise PredictionsError(f"{path}: {name}: dtype {dtype} holds Python objects (not read)")
                    if int(np.prod(shape, dtype=object)) * dtype.itemsize > info.file_size:
                        raise PredictionsError(f"{path}: {name}: header declares shape {shape} of {dtype}, "
                                               f"more than its {info.file_size} stored bytes")
                    fh.seek(0)  # read_array reads the header again
                    out[name] = np.lib.format.read_array(fh, allow_pickle=False)
            except PredictionsError:
                raise
            except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
                raise PredictionsError(clip(f"{path}: {name}: not a readable .npy array ({e})")) from None
    return out


def _read_hdf5(path: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise PredictionsError(clip(f"{path}: not a readable HDF5 file ({e})")) from None
    with f:
        problems = check_structure(f, os.path.getsize(path))
        if problems:
            raise PredictionsError(clip(f"{path}: {problems[0][1]}"))
        for name in f:
            if name not in ARRAYS[:4]:
                raise PredictionsError(f"{path}: /{clip(name, 80)}: unexpected object "
                                       "(expected datasets keys, times, n_segments, inference_ms)")
            obj = f[name]
            if not isinstance(obj, h5py.Dataset):
                raise PredictionsError(f"{path}: /{name}: a group, expected a dataset")
            if name == "keys":
                if h5py.check_string_dtype(obj.dtype) is None:
                    raise PredictionsError(f"{path}: keys: dtype {obj.dtype}, expected strings")
                out[name] = np.array(obj.asstr()[()], dtype=object)
            else:
                out[name] = obj[()]
        if "dataset" in f.attrs:
            out["dataset"] = f.attrs["dataset"]
    return out


def _as_str(v: Any) -> str | None:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, str):
        return v
    if isinstance(v, np.ndarray) and v.shape == () and v.dtype.kind in "US":
        return _as_str(v[()])
    return None


def read_predictions(path: Path | str, max_segments: int | None = None) -> Predictions:
    """A checked predictions file (module docstring); PredictionsError (one line) for anything else.

    `max_segments`: the dataset's M_max, which `times` must have as its second dimension."""
    path = Path(path)
    raw = _read_npz(path) if _file_kind(path) == "npz" else _read_hdf5(path)
    for name in ("keys", "times"):
        if name not in raw:
            raise PredictionsError(f"{path}: {name}: missing (a predictions file holds keys and times)")
    k = raw["keys"]
    if not isinstance(k, np.ndarray) or k.ndim != 1 or k.dtype.kind not in "USO":
        raise PredictionsError(f"{path}: keys: shape {getattr(k, 'shape', None)} of {getattr(k, 'dtype', type(k))}, "
                               "expected (N,) strings")
    keys = []
    for i, v in enumerate(k.tolist()):
        s = v.decode("utf-8", "replace") if isinstance(v, bytes) else v
        if not isinstance(s, str) or len(s) > MAX_KEY_CHARS or parse_key(s) is None:
            raise PredictionsError(f"{path}: keys row {i}: {clip(repr(s), 80)} is not a sample key SHARD_ID:ROW (e.g. sim-0000:3)")
        keys.append(s)
    n = len(keys)
    t = raw["times"]
    if not isinstance(t, np.ndarray) or t.dtype.kind != "f" or t.ndim != 2 or t.shape[0] != n or t.shape[1] < 1:
        raise PredictionsError(f"{path}: times: shape {getattr(t, 'shape', None)} of {getattr(t, 'dtype', type(t))}, "
                               f"expected ({n}, M_max) floats (one row per key)")
    if max_segments is not None and t.shape[1] != max_segments:
        raise PredictionsError(f"{path}: times: {t.shape[1]} columns, the dataset's M_max is {max_segments} "
                               "(zero-pad every row to M_max, like traj_times)")
    times = np.ascontiguousarray(t, dtype=np.float64)
    given = None
    if "n_segments" in raw:
        ns = raw["n_segments"]
        if not isinstance(ns, np.ndarray) or ns.dtype.kind not in "iu" or ns.shape != (n,):
            raise PredictionsError(f"{path}: n_segments: shape {getattr(ns, 'shape', None)} of "
                                   f"{getattr(ns, 'dtype', type(ns))}, expected ({n},) integers")
        given = ns.astype(np.int64)
    count = check_times(times, keys, str(path), given)
    inference = None
    if "inference_ms" in raw:
        im = raw["inference_ms"]
        if not isinstance(im, np.ndarray) or im.dtype.kind != "f" or im.shape != (n,):
            raise PredictionsError(f"{path}: inference_ms: shape {getattr(im, 'shape', None)} of "
                                   f"{getattr(im, 'dtype', type(im))}, expected ({n},) floats")
        inference = im.astype(np.float64)
        bad = np.flatnonzero(~(np.isfinite(inference) & (inference >= 0)))
        if len(bad):
            r = int(bad[0])
            raise PredictionsError(f"{path}: inference_ms row {r} (key {keys[r]}): {inference[r]} (expected finite ms >= 0)")
    dataset = None
    if "dataset" in raw:
        dataset = _as_str(raw["dataset"])
        if dataset is None or len(dataset) > MAX_KEY_CHARS:
            raise PredictionsError(f"{path}: dataset: expected a string (the dataset's fingerprint)")
    return Predictions(path, keys, times, count, dataset, inference)


def write_predictions(path: Path | str, keys: Sequence[str], times: np.ndarray, n_segments: np.ndarray | None = None,
                      dataset: str | None = None, inference_ms: np.ndarray | None = None) -> Path:
    """Write a predictions file atomically: NPZ unless the name ends in .h5/.hdf5; the same checks as reading
    (keys and times) run first, so a file written here reads back. `dataset`: `dataset_fingerprint(DIR)`;
    `inference_ms`: the model's time per sample (N,)."""
    path = Path(path)
    keys = [str(k) for k in keys]
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 2 or times.shape[0] != len(keys):
        raise PredictionsError(f"{path}: times: shape {times.shape}, expected ({len(keys)}, M_max)")
    bad = next((i for i, s in enumerate(keys) if parse_key(s) is None), None)
    if bad is not None:
        raise PredictionsError(f"{path}: keys row {bad}: {keys[bad]!r} is not a sample key SHARD_ID:ROW")
    ns = None if n_segments is None else np.asarray(n_segments, dtype=np.int64).reshape(-1)
    check_times(times, keys, str(path), ns)
    im = None if inference_ms is None else np.asarray(inference_ms, dtype=np.float64).reshape(-1)
    if im is not None and (im.shape != (len(keys),) or not np.all(np.isfinite(im) & (im >= 0))):
        raise PredictionsError(f"{path}: inference_ms: expected ({len(keys)},) finite milliseconds >= 0")
    with atomic_path(path) as tmp:
        if path.suffix.lower() in (".h5", ".hdf5"):
            with h5py.File(tmp, "w") as f:
                f.create_dataset("keys", data=np.array(keys, dtype=object), dtype=h5py.string_dtype("utf-8"))
                f.create_dataset("times", data=times)
                if ns is not None:
                    f.create_dataset("n_segments", data=ns)
                if im is not None:
                    f.create_dataset("inference_ms", data=im)
                if dataset is not None:
                    f.attrs["dataset"] = dataset
        else:
            arrays: dict[str, np.ndarray] = {"keys": np.array(keys, dtype=str), "times": times}
            if ns is not None:
                arrays["n_segments"] = ns
            if im is not None:
                arrays["inference_ms"] = im
            if dataset is not None:
                arrays["dataset"] = np.array(dataset)
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)  # type: ignore[arg-type]
    return path


__all__ = ["MAX_BYTES", "Predictions", "PredictionsError", "check_times", "dataset_fingerprint", "parse_key",
           "read_predictions", "write_predictions"]

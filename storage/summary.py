"""Read-only views of a dataset for `allocgen report` and `allocgen show`: the listing of its shards, the
small per-sample numbers of one shard, and everything one sample's picture needs.

Every byte is read here (manifest through `storage.manifest`, shard paths through `storage.paths`' gate,
shards through `storage.validate.open_shard`, the one checked open), so the report layer computes and draws
without knowing the file layout. Only the small per-sample fields are read for the numbers, so a paper-scale
dataset never needs its polytopes in memory; the polytopes of a few rows are read on request (`corridor_rows`).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from allocgen.storage.manifest import Manifest, read_manifest_json
from allocgen.storage.paths import UnsafePath, safe_shard_path
from allocgen.storage.validate import ShardOpenError, open_shard

SAMPLE_FIELDS = ("tile", "n_segments", "n_faces", "ref_times", "total_time", "control_effort", "objective",
                 "qp_feasible")


class NotADataset(ValueError):
    """The folder is not a dataset (missing, no manifest.json, or a manifest that is not one); one line."""


class ShardUnreadable(ValueError):
    """A listed shard that cannot be read (missing file, unsafe path); one line naming the entry."""


class RowOutOfRange(IndexError):
    """A sample row past the end of its shard; `n` is the shard's sample count."""

    def __init__(self, message: str, n: int) -> None:
        super().__init__(message)
        self.n = n


@dataclass(frozen=True)
class ShardRef:
    """One manifest entry: its id, manifest path, the resolved file (None if refused) and why not."""

    id: str
    rel: str
    path: Path | None
    problem: str | None
    entry: dict[str, Any]

    @property
    def n_samples(self) -> int:
        n = self.entry.get("n_samples", 0)
        return int(n) if isinstance(n, int) and n >= 0 else 0


@dataclass
class DatasetListing:
    """A dataset folder's manifest and its shards, each resolved through the path gate."""

    folder: Path
    manifest: Manifest
    shards: list[ShardRef]
    unsafe_manifest: str | None = None  # the gate's first refusal, if any path in the manifest is unsafe

    def shard(self, shard_id: str) -> ShardRef | None:
        return next((s for s in self.shards if s.id == shard_id), None)


@dataclass
class StoredCorridor:
    """One sample's used polytopes (F_i, 4) with its trajectory (coeffs (M,3,D), ref_times (M,)), float64."""

    hpolys: list[np.ndarray]
    coeffs: np.ndarray
    ref_times: np.ndarray


@dataclass
class ShardNumbers:
    """The small per-sample fields, tiles and rejects of one shard (no polytopes except `corridors`)."""

    attrs: dict[str, Any]
    keys: dict[str, str]
    samples: dict[str, np.ndarray]  # SAMPLE_FIELDS plus path_length (m)
    tile_id: list[str]
    environment: list[str]
    source: list[str]
    observed_fraction: np.ndarray
    reject_tile: np.ndarray  # tile row of each reject; -1 for a rejected tile
    reject_stage: list[str]
    reject_reason: list[str]
    corridors: dict[int, StoredCorridor] = field(default_factory=dict)  # only the rows asked for

    @property
    def n_samples(self) -> int:
        return int(len(self.samples["tile"]))


def open_dataset(folder: Path | str) -> DatasetListing:
    """The listing of a dataset folder, or NotADataset (one line; ManifestError for a manifest that cannot be
    used). Unsafe shard paths do not stop it: such an entry's `problem` says why it is not read (the report
    shows a damaged dataset; `show` refuses that shard)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise NotADataset(f"{folder}: no such dataset folder")
    unsafe = None
    try:
        manifest = Manifest.load(folder)
    except FileNotFoundError:
        raise NotADataset(f"{folder / 'manifest.json'}: missing; not a dataset folder (build one with `allocgen build`)") from None
    except UnsafePath as e:  # raised only once the structure was checked: keep the entries, refuse the paths
        unsafe = str(e)
        d = read_manifest_json(folder)
        manifest = Manifest(name=d["name"], workflow=d.get("workflow") if isinstance(d.get("workflow"), dict) else {},
                            shards=list(d.get("shards", [])), failed=list(d.get("failed", [])),
                            staging=list(d.get("staging", [])), created=str(d.get("created", "")),
                            schema_version=str(d.get("schema_version", "")))
    refs = []
    for e in manifest.shards:
        rel = e.get("path")
        p, why = safe_shard_path(folder, rel)
        if p is not None and not p.is_file():
            p, why = None, "file missing"
        refs.append(ShardRef(str(e["id"]), str(rel), p, why, e))
    return DatasetListing(folder, manifest, refs, unsafe)


def _path_lengths(offsets: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Polyline length of every sample's front-end path (offsets (N+1), points (K,3))."""
    n = len(offsets) - 1
    if n <= 0:
        return np.zeros(0)
    step = np.linalg.norm(np.diff(points.astype(np.float64), axis=0), axis=1) if len(points) > 1 else np.zeros(0)
    cs = np.concatenate([[0.0], np.cumsum(step)])
    lo, hi = offsets[:-1], offsets[1:]
    out = np.zeros(n)
    ok = hi - lo >= 2
    out[ok] = cs[hi[ok] - 1] - cs[lo[ok]]
    return out


def _strings(f: h5py.File, name: str) -> list[str]:
    return [str(x) for x in f[name].asstr()[()]] if name in f else []


def _open(ref: ShardRef) -> h5py.File:
    """The listed shard through storage.validate's checked open (no links, virtual or external data, FIFOs, sizes
    or root attributes the file cannot back, the manifest's byte count); ShardUnreadable (one line) if refused."""
    if ref.path is None:
        raise ShardUnreadable(f"{ref.rel}: {ref.problem}")
    try:
        return open_shard(ref.path, ref.rel, ref.entry.get("bytes"))
    except ShardOpenError as e:
        raise ShardUnreadable(str(e)) from None


def read_shard_numbers(ref: ShardRef, corridor_rows: Sequence[int] = ()) -> ShardNumbers:
    """The numbers of one listed shard, plus the polytopes of `corridor_rows`; ShardUnreadable if refused.
    HDF5 errors of a damaged file propagate (the caller lists the shard as not read)."""
    with _open(ref) as f:
        s = f["samples"]
        samples = {k: s[k][()] for k in SAMPLE_FIELDS}
        samples["path_length"] = _path_lengths(s["path_offsets"][()], s["path_points"][()])
        attrs = {k: f.attrs[k] for k in f.attrs}
        try:
            keys = json.loads(attrs.get("keys", "{}"))
        except (TypeError, json.JSONDecodeError):
            keys = {}
        tile_id = _strings(f, "tiles/tile_id")
        # shards built before observed space was recorded: every tile counts as fully observed
        obs = (f["tiles/observed_fraction"][()].astype(np.float64) if "tiles/observed_fraction" in f
               else np.ones(len(tile_id)))
        corridors = {}
        n = len(samples["tile"])
        for row in sorted({int(r) for r in corridor_rows if 0 <= int(r) < n}):
            M, nf = int(samples["n_segments"][row]), samples["n_faces"][row]
            hp = s["hpolys"][row]
            corridors[row] = StoredCorridor([hp[i, : nf[i]].astype(np.float64) for i in range(M)],
                                            s["coeffs"][row, :M].astype(np.float64),
                                            s["ref_times"][row, :M].astype(np.float64))
        has_rejects = "rejects/stage" in f
        return ShardNumbers(
            attrs=attrs, keys=keys if isinstance(keys, dict) else {}, samples=samples, tile_id=tile_id,
            environment=_strings(f, "tiles/environment"), source=_strings(f, "tiles/source"), observed_fraction=obs,
            reject_tile=f["rejects/tile"][()].astype(np.int64) if has_rejects else np.zeros(0, np.int64),
            reject_stage=_strings(f, "rejects/stage"), reject_reason=_strings(f, "rejects/reason"), corridors=corridors)


def read_sample(ref: ShardRef, row: int, max_points: int | None = None) -> dict[str, Any]:
    """Everything a picture of one sample needs, in float64 and the tile frame: start/goal states, path,
    used polytopes, coefficients and times, the tile's points (a fixed subsample of `max_points`), the
    limits and the tile's id and environment. ShardUnreadable / RowOutOfRange (with the shard's size)."""
    with _open(ref) as f:
        s = f["samples"]
        n = int(s["tile"].shape[0])
        if not 0 <= row < n:
            raise RowOutOfRange(f"row {row} out of range (shard {ref.id} has {n} sample(s))", n)
        a = f.attrs
        M = int(s["n_segments"][row])
        nf = s["n_faces"][row]
        hp = s["hpolys"][row]
        off = s["path_offsets"][row : row + 2]
        tile = int(s["tile"][row])
        po = f["tiles/point_offsets"][tile : tile + 2]
        pts = f["tiles/points"][po[0] : po[1]].astype(np.float64)
        view = {
            "start": s["start"][row][:, 0].astype(np.float64), "goal": s["goal"][row][:, 0].astype(np.float64),
            "start_state": s["start"][row].astype(np.float64), "goal_state": s["goal"][row].astype(np.float64),
            "path": s["path_points"][off[0] : off[1]].astype(np.float64),
            "hpolys": [hp[i, : nf[i]].astype(np.float64) for i in range(M)],
            "coeffs": s["coeffs"][row, :M].astype(np.float64), "ref_times": s["ref_times"][row, :M].astype(np.float64),
            "tile_size": np.asarray(a["tile_size"], np.float64),
            "v_max": float(a["v_max"]), "a_max": float(a["a_max"]), "j_max": float(a["j_max"]),
            "qp_feasible": bool(s["qp_feasible"][row]), "total_time": float(s["total_time"][row]),
            "tile_id": str(f["tiles/tile_id"].asstr()[tile]), "environment": str(f["tiles/environment"].asstr()[tile]),
        }
    if max_points is not None and len(pts) > max_points:
        pts = pts[np.sort(np.random.default_rng(0).choice(len(pts), max_points, replace=False))]
    view["points"] = pts
    return view


def split_environments(folder: Path) -> tuple[list[np.ndarray], np.ndarray]:
    """The default split of storage.splits.split_by_tile (0.8/0.1/0.1, seed 0; a split that would be empty on
    a small dataset stays empty): per split, the global tile number of each sample; and each tile's environment.
    Errors of a dataset the reader refuses propagate."""
    from allocgen.storage.dataset import ShardDataset
    from allocgen.storage.splits import split_by_tile

    ds = ShardDataset(folder)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the caller shows which environment misses a split
        parts = split_by_tile(ds, allow_empty=True)
    return [part.sample_tiles() for part in parts], np.array(ds.tile_environments, dtype=object)


__all__ = ["DatasetListing", "NotADataset", "RowOutOfRange", "ShardNumbers", "ShardRef", "ShardUnreadable", "StoredCorridor",
           "open_dataset", "read_sample", "read_shard_numbers", "split_environments"]

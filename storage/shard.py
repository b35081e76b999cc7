"""Sharded HDF5: one file per unit of work holding /tiles, /samples and /rejects (schemas/shard.schema.json, schema 1.x;
README "The data").

Layout choice (tests/bench/bench_reader.py, 100,000 samples, M_max 10, F_max 50, 400 samples a shard,
random batches of 256, warm page cache): default `compression="none"`: contiguous uncompressed
datasets, which the reader memory-maps (about 9,800 bytes/sample; 70-100k samples/s, ~200-260x the seed
repo's pattern). "gzip"/"gzip-<level>" (byte shuffle + zlib, chunks of `chunk_rows`=64 samples along N)
and "lzf" are ~4x smaller (about 2,500 bytes/sample) but random batches pay one HDF5 chunk read per
touched chunk: about 5k samples/s (~15x the seed pattern); 8-row chunks were not faster. Use "none" for
datasets that are trained on, gzip for archiving/transfer.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from allocgen.pipeline.records import Corridor, Label, Query, Reject, Sample, Tile
from allocgen.storage.atomic import atomic_path, sha256_file
from allocgen.storage.schema import conventions, dataset_docs
from allocgen.storage.validate import open_shard, validate_shard

SCHEMA_VERSION = "1.0"
DEFAULT_COMPRESSION = "none"
DEFAULT_CHUNK_ROWS = 64
GROUPS = ("tiles", "samples", "rejects", "candidates")  # candidates: optional
STR_DTYPE = h5py.string_dtype(encoding="utf-8")


class ShardWriteError(RuntimeError):
    """A shard could not be written or did not verify; nothing was left at the final name."""


@dataclass
class ShardMeta:
    """Root attributes of a shard (n_samples, schema_version and the conventions are added by the writer).

    Every label setting (pipeline.config.LabelConfig) is a field here under its own name, so a shard says
    how its labels were made; attributes are written with the field's type (v_max is a float even when
    the workflow said 2)."""

    shard_id: str
    M_max: int
    F_max: int
    kappa: int
    tile_size: tuple[float, float, float]
    v_max: float
    a_max: float
    j_max: float
    w_t: float
    keys: dict[str, str] = field(default_factory=dict)  # stage -> key this shard was built from
    # the other label settings (defaults: pipeline.config.LabelConfig's, for shards written before them)
    order: str = "jerk"
    n_res: int = 20
    max_iterations: int = 2000
    tolerance: float = 1e-8
    # the obstacle clearance every corridor of the shard keeps (pipeline.corridors.guaranteed_clearance); 0: not stated
    min_clearance: float = 0.0
    # what the shard is and what made it ("": not stated, shards written before these existed)
    description: str = ""  # one line
    generator: str = ""  # "allocgen"
    generator_version: str = ""  # allocgen.__version__
    source_file: str = ""  # file (or M3ED sequence folder) name of the source map; "" for generated maps
    source_checksum: str = ""  # its sha256 (M3ED: over the map's and poses' names and sha256s)
    settings: str = ""  # JSON: seed and the tile, queries, path, corridor and label settings that shaped it
    source_settings: str = ""  # JSON: the source's own settings (kind, path, n_tiles, environment, options)

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> ShardMeta:
        keys = attrs.get("keys", "{}")
        values: dict[str, Any] = {"keys": json.loads(keys) if isinstance(keys, str) else dict(keys),
                                  "tile_size": tuple(float(x) for x in attrs["tile_size"])}
        for f in fields(cls):
            if f.name not in values and f.name in attrs:
                values[f.name] = _CASTS[f.type](_read_attr(attrs[f.name]))
        return cls(**values)

    def attributes(self) -> dict[str, Any]:
        """The root attributes of this meta, each as its declared type (JSON for keys)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "keys":
                out[f.name] = json.dumps(v, sort_keys=True)
            elif f.name == "tile_size":
                out[f.name] = np.asarray(v, np.float64)
            else:
                out[f.name] = _CASTS[f.type](v)
        return out


_CASTS = {"str": str, "int": int, "float": float}  # ShardMeta field annotations (strings: postponed evaluation)


@dataclass
class ShardInfo:
    """What the manifest records about a written shard."""

    n_samples: int
    sha256: str
    n_rejects: int
    bytes: int


# ---------------------------------------------------------------------------------------------
# records -> arrays


def tiles_to_arrays(tiles: list[Tile]) -> dict[str, np.ndarray]:
    """The /tiles group of `tiles` (points concatenated, point_offsets (T+1))."""
    counts = [len(t.points) for t in tiles]
    offsets = np.zeros(len(tiles) + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    points = [np.asarray(t.points, np.float32).reshape(-1, 3) for t in tiles]
    return {
        "tile_id": np.array([t.tile_id for t in tiles], dtype=object),
        "environment": np.array([t.environment for t in tiles], dtype=object),
        "source": np.array([t.source for t in tiles], dtype=object),
        "origin": np.array([np.asarray(t.origin, np.float64).reshape(3) for t in tiles], np.float64).reshape(-1, 3),
        "point_offsets": offsets,
        "points": np.concatenate(points) if points else np.zeros((0, 3), np.float32),
        "observed_fraction": np.array([float(getattr(t, "observed_fraction", 1.0)) for t in tiles], np.float32),
    }


def corridor_arrays(meta: ShardMeta, items: list) -> dict[str, np.ndarray]:
    """Query, path and corridor fields of samples or candidates (anything with tile, query, path, corridor).

    Pads hpolys to (M_max, F_max, 4). Raises ValueError naming the item on a shape that cannot be stored.
    """
    N, M_max, F_max, kappa = len(items), meta.M_max, meta.F_max, meta.kappa
    a: dict[str, np.ndarray] = {
        "tile": np.zeros(N, np.int32),
        "query": np.zeros(N, np.int32),  # extra: query index within its tile
        "start": np.zeros((N, 3, kappa), np.float32),
        "goal": np.zeros((N, 3, kappa), np.float32),
        "n_segments": np.zeros(N, np.int16),
        "hpolys": np.zeros((N, M_max, F_max, 4), np.float32),
        "n_faces": np.zeros((N, M_max), np.int16),
        "path_offsets": np.zeros(N + 1, np.int64),
    }
    paths = []
    for n, s in enumerate(items):
        M = s.corridor.n_segments
        if not 1 <= M <= M_max:
            raise ValueError(f"sample {n}: n_segments {M} not in [1, {M_max}]")
        a["tile"][n] = s.tile
        a["query"][n] = s.query.index
        for name, state in (("start", s.query.start), ("goal", s.query.goal)):
            state = np.asarray(state)
            if state.shape != (3, kappa):
                raise ValueError(f"sample {n}: {name} shape {state.shape} != (3, {kappa})")
            a[name][n] = state
        a["n_segments"][n] = M
        for i, h in enumerate(s.corridor.hpolys):
            h = np.asarray(h)
            if h.ndim != 2 or h.shape[1] != 4 or not 1 <= h.shape[0] <= F_max:
                raise ValueError(f"sample {n}: hpolys[{i}] shape {h.shape} is not (F <= {F_max}, 4)")
            a["hpolys"][n, i, : h.shape[0]] = h
            a["n_faces"][n, i] = h.shape[0]
        p = np.asarray(s.path, np.float32).reshape(-1, 3)
        paths.append(p)
        a["path_offsets"][n + 1] = a["path_offsets"][n] + len(p)
    a["path_points"] = np.concatenate(paths) if paths else np.zeros((0, 3), np.float32)
    return a


def samples_to_arrays(meta: ShardMeta, samples: list[Sample]) -> dict[str, np.ndarray]:
    """The /samples group: corridor_arrays plus the label fields, padded to M_max.

    Also fills the extras `query` (N,) int32 (query index in its tile), `qp_effort` (N,) float32 and
    `iterations` (N,) int32 from the records.
    Raises ValueError naming the sample on a shape that cannot be stored.
    """
    N, M_max, kappa = len(samples), meta.M_max, meta.kappa
    a = corridor_arrays(meta, samples)
    a.update({
        "ref_times": np.zeros((N, M_max), np.float32),
        "stop_tokens": np.ones((N, M_max), np.uint8),
        "coeffs": np.zeros((N, M_max, 3, 2 * kappa), np.float64),
        "total_time": np.zeros(N, np.float32),
        "control_effort": np.zeros(N, np.float32),
        "objective": np.zeros(N, np.float32),
        "qp_feasible": np.zeros(N, bool),
        "qp_effort": np.zeros(N, np.float32),
        "iterations": np.zeros(N, np.int32),
    })
    for n, s in enumerate(samples):
        M = s.corridor.n_segments
        lab = s.label
        t = np.asarray(lab.ref_times)
        c = np.asarray(lab.coeffs)
        if t.shape != (M,):
            raise ValueError(f"sample {n}: ref_times shape {t.shape} != ({M},)")
        if c.shape != (M, 3, 2 * kappa):
            raise ValueError(f"sample {n}: coeffs shape {c.shape} != ({M}, 3, {2 * kappa})")
        a["ref_times"][n, :M] = t
        a["stop_tokens"][n, : M - 1] = 0
        a["coeffs"][n, :M] = c
        a["total_time"][n] = lab.total_time
        a["control_effort"][n] = lab.control_effort
        a["objective"][n] = lab.objective
        a["qp_feasible"][n] = bool(lab.qp_feasible)
        a["qp_effort"][n] = lab.qp_effort
        a["iterations"][n] = lab.iterations
    return a


def rejects_to_arrays(rejects: list[Reject]) -> dict[str, np.ndarray]:
    return {
        "tile": np.array([r.tile for r in rejects], np.int32),
        "query": np.array([r.query for r in rejects], np.int32),
        "stage": np.array([r.stage for r in rejects], dtype=object),
        "reason": np.array([r.reason for r in rejects], dtype=object),
    }


# ---------------------------------------------------------------------------------------------
# writing


def _compression_kwargs(compression: str) -> dict[str, Any]:
    if compression == "none":
        return {}
    if compression == "lzf":
        return {"compression": "lzf", "shuffle": True}
    if compression.startswith("gzip"):
        level = int(compression.split("-", 1)[1]) if "-" in compression else 1
        return {"compression": "gzip", "compression_opts": level, "shuffle": True}
    raise ValueError(f"unknown compression {compression!r} (none, lzf, gzip, gzip-<1..9>)")


def _create(group: h5py.Group, name: str, data: np.ndarray, compression: str, chunk_rows: int) -> None:
    if data.dtype == object or data.dtype.kind in "UO":
        group.create_dataset(name, data=np.asarray(data, dtype=object), dtype=STR_DTYPE)
        return
    kwargs = _compression_kwargs(compression)
    if kwargs:
        rows = max(1, min(chunk_rows, data.shape[0])) if data.ndim else None
        if data.ndim and data.size:
            kwargs["chunks"] = (rows,) + data.shape[1:]
        elif data.ndim:
            kwargs = {}  # an empty dataset stays contiguous (nothing to compress)
    group.create_dataset(name, data=data, **kwargs)


def write_shard_arrays(
    path: Path,
    meta: ShardMeta,
    arrays: dict[str, dict[str, np.ndarray]],
    compression: str = DEFAULT_COMPRESSION,
    chunk_rows: int = DEFAULT_CHUNK_ROWS,
) -> ShardInfo:
    """Write a shard from whole arrays ({"tiles": {...}, "samples": {...}, "rejects": {...}}) atomically.

    The file is written under a temporary name, fsynced, re-opened and validated, then renamed and the
    folder fsynced. On any error (including a failed validation, ShardWriteError) nothing is left at
    `path` and an existing file there is untouched.
    """
    path = Path(path)
    n_samples = int(len(arrays["samples"]["tile"]))
    with atomic_path(path, nofollow_parent=True) as tmp:  # never into a folder swapped for a symlink
        with h5py.File(tmp, "w") as f:
            attrs = meta.attributes()
            attrs["schema_version"] = SCHEMA_VERSION
            attrs["n_samples"] = n_samples
            attrs.update(conventions())
            for k, v in attrs.items():
                f.attrs[k] = v
            for g in GROUPS:
                grp = f.create_group(g)
                for name, data in arrays.get(g, {}).items():
                    data = np.asarray(data) if not isinstance(data, np.ndarray) else data
                    _create(grp, name, data, compression, chunk_rows)
                    grp[name].attrs["description"], grp[name].attrs["units"] = dataset_docs(g, name)
            f.flush()
        problems = validate_shard(tmp, name=path.name)
        if problems:
            more = f" (and {len(problems) - 1} more: " + "; ".join(problems[1:5]) + ")" if len(problems) > 1 else ""
            raise ShardWriteError(f"{path.name}: written shard does not verify: {problems[0]}{more}")
        info = ShardInfo(
            n_samples=n_samples,
            sha256=sha256_file(tmp),
            n_rejects=int(len(arrays.get("rejects", {}).get("tile", ()))),
            bytes=tmp.stat().st_size,
        )
    return info


def write_shard(
    path: Path,
    meta: ShardMeta,
    tiles: list[Tile],
    samples: list[Sample],
    rejects: list[Reject],
    extra: dict[str, np.ndarray] | None = None,
    compression: str = DEFAULT_COMPRESSION,
    chunk_rows: int = DEFAULT_CHUNK_ROWS,
    candidates: list | None = None,
) -> ShardInfo:
    """Write records as one shard (atomic, verified; see write_shard_arrays).

    `Sample.tile` indexes `tiles`. `extra`: additional per-sample datasets (leading dimension N), stored
    under /samples next to the contract fields; they override the automatic `qp_effort`/`iterations`.
    `candidates`: the label-stage inputs (tile, query, path, corridor) of queries the labeler rejected,
    stored as /candidates so a label change relabels every corridor without re-planning.
    """
    sample_arrays = samples_to_arrays(meta, samples)
    for name, v in (extra or {}).items():
        sample_arrays[name] = np.asarray(v)
    arrays = {"tiles": tiles_to_arrays(tiles), "samples": sample_arrays, "rejects": rejects_to_arrays(rejects)}
    if candidates:
        arrays["candidates"] = corridor_arrays(meta, candidates)
    return write_shard_arrays(path, meta, arrays, compression=compression, chunk_rows=chunk_rows)


def rewrite_shard(src: Path, dest: Path, keys: dict[str, str], compression: str = DEFAULT_COMPRESSION,
                  chunk_rows: int = DEFAULT_CHUNK_ROWS) -> tuple[ShardInfo, dict[str, Any]]:
    """The shard `src` written again at `dest` (atomic, verified) in another layout, with stage keys `keys`: every
    dataset and root attribute keeps its values, nothing is recomputed. Returns the new file's info and what was
    read (as `read_shard` gives it)."""
    data = read_shard(src)
    meta = ShardMeta.from_attrs(data["attrs"])
    meta.keys = dict(keys)
    return write_shard_arrays(dest, meta, data, compression=compression, chunk_rows=chunk_rows), data


# ---------------------------------------------------------------------------------------------
# reading


def _read_attr(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, bytes):
        return v.decode("utf-8")
    return v


def read_shard(path: Path) -> dict[str, Any]:
    """All of a shard in memory: {"attrs": {...}, "tiles": {...}, "samples": {...}, "rejects": {...}}.

    Strings come back as object arrays of str. The result can be written again with write_shard_arrays.
    ShardOpenError (one line) for a file the checked open refuses (links, virtual data, a FIFO, absurd sizes).
    """
    out: dict[str, Any] = {}
    with open_shard(Path(path), Path(path).name) as f:  # the one checked open (storage.validate)
        out["attrs"] = {k: _read_attr(v) for k, v in f.attrs.items()}
        for g in GROUPS:
            out[g] = {}
            if g not in f:
                continue
            for name, ds in f[g].items():
                if h5py.check_string_dtype(ds.dtype) is not None:
                    out[g][name] = np.array(ds.asstr()[()], dtype=object).reshape(ds.shape)
                else:
                    out[g][name] = ds[()]
    return out


def corridor_records(group: dict[str, np.ndarray]) -> list[tuple[int, Query, np.ndarray, Corridor]]:
    """(tile, query, path, corridor) of every row of a /samples or /candidates group, in float64."""
    off = group.get("path_offsets", np.zeros(1, np.int64))
    out = []
    for n in range(len(group.get("tile", ()))):
        M = int(group["n_segments"][n])
        hp = [group["hpolys"][n, i, : group["n_faces"][n, i]].astype(np.float64) for i in range(M)]
        index = int(group["query"][n]) if "query" in group else n
        query = Query(index=index, start=group["start"][n].astype(np.float64), goal=group["goal"][n].astype(np.float64))
        out.append((int(group["tile"][n]), query, group["path_points"][off[n] : off[n + 1]].astype(np.float64), Corridor(hp)))
    return out


def arrays_to_records(data: dict[str, Any]) -> tuple[ShardMeta, list[Tile], list[Sample], list[Reject]]:
    """Records back from `read_shard` output (for relabelling / regeneration reuse)."""
    meta = ShardMeta.from_attrs(data["attrs"])
    s = data["samples"]
    samples = []
    for n, (tile, query, path, corridor) in enumerate(corridor_records(s)):
        M = corridor.n_segments
        label = Label(
            ref_times=s["ref_times"][n, :M].astype(np.float64),
            coeffs=s["coeffs"][n, :M].astype(np.float64),
            total_time=float(s["total_time"][n]),
            control_effort=float(s["control_effort"][n]),
            objective=float(s["objective"][n]),
            qp_feasible=bool(s["qp_feasible"][n]),
            qp_effort=float(s["qp_effort"][n]) if "qp_effort" in s else float("nan"),
            iterations=int(s["iterations"][n]) if "iterations" in s else 0,
        )
        samples.append(Sample(tile, query, path, corridor, label))
    return meta, tile_records(data), samples, reject_records(data)


def tile_records(data: dict[str, Any]) -> list[Tile]:
    """The /tiles of `read_shard` output as records."""
    t = data["tiles"]
    po = t["point_offsets"]
    frac = t.get("observed_fraction")
    return [Tile(str(t["tile_id"][i]), str(t["environment"][i]), str(t["source"][i]), t["origin"][i].astype(np.float64),
                 t["points"][po[i] : po[i + 1]], observed_fraction=float(frac[i]) if frac is not None else 1.0)
            for i in range(len(t["tile_id"]))]


def reject_records(data: dict[str, Any]) -> list[Reject]:
    """The /rejects of `read_shard` output as records."""
    r = data["rejects"]
    return [Reject(int(r["tile"][i]), int(r["query"][i]), str(r["stage"][i]), str(r["reason"][i]))
            for i in range(len(r.get("tile", ())))]

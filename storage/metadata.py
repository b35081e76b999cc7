"""Dataset-level metadata that ML tooling reads, written next to the manifest: `croissant.json` (Croissant 1.0
JSON-LD, the MLCommons format read by Hugging Face, Kaggle, OpenML and TFDS), `samples.csv` (a per-sample index)
and `README.md` (a dataset card), each replaced atomically like the manifest, after every command that changed it.

Croissant readers (mlcroissant) read CSV and JSON but not HDF5, so the shards are described as FileObjects
(path, sha256, size) with their arrays documented (units from schemas/shard.schema.json), and two record sets
load: `shards` (from manifest.json) and `samples` (from samples.csv: shard, row, tile, environment, split and
the scalar labels of every sample).
"""

from __future__ import annotations

import copy
import csv
import hashlib
import io
import json
import os
import re
import stat
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from allocgen import __version__
from allocgen.storage.atomic import atomic_write_text, is_temp, sha256_file
from allocgen.storage.manifest import MANIFEST_NAME, Manifest
from allocgen.storage.paths import shard_path
from allocgen.storage.schema import load_schema
from allocgen.storage.splits import SPLIT_NAMES, boxes_of, split_by_tile
from allocgen.storage.validate import ShardOpenError, open_shard

CROISSANT_NAME, INDEX_NAME, CARD_NAME = "croissant.json", "samples.csv", "README.md"
CARD_MARK = "<!-- written by allocgen: replaced with the dataset's metadata; remove this line to keep your own -->"
CITATION = ("Yuwei Wu, Xiatao Sun, Igor Spasojevic, Vijay Kumar: Deep Learning for Optimization of Trajectories for "
            "Quadrotors (AllocNet). GRASP Laboratory, University of Pennsylvania. https://github.com/KumarRobotics/AllocNet")
CONTEXT = {
    "@language": "en", "@vocab": "https://schema.org/", "citeAs": "cr:citeAs", "column": "cr:column",
    "conformsTo": "dct:conformsTo", "cr": "http://mlcommons.org/croissant/", "rai": "http://mlcommons.org/croissant/RAI/",
    "data": {"@id": "cr:data", "@type": "@json"}, "dataType": {"@id": "cr:dataType", "@type": "@vocab"},
    "dct": "http://purl.org/dc/terms/", "examples": {"@id": "cr:examples", "@type": "@json"}, "extract": "cr:extract",
    "field": "cr:field", "fileProperty": "cr:fileProperty", "fileObject": "cr:fileObject", "fileSet": "cr:fileSet",
    "format": "cr:format", "includes": "cr:includes", "isLiveDataset": "cr:isLiveDataset", "jsonPath": "cr:jsonPath",
    "key": "cr:key", "md5": "cr:md5", "parentField": "cr:parentField", "path": "cr:path", "recordSet": "cr:recordSet",
    "references": "cr:references", "regex": "cr:regex", "repeated": "cr:repeated", "replace": "cr:replace",
    "samplingRate": "cr:samplingRate", "equivalentProperty": "cr:equivalentProperty",
    "sc": "https://schema.org/", "separator": "cr:separator", "source": "cr:source", "subField": "cr:subField",
    "transform": "cr:transform",
}
# samples.csv: column -> (Croissant data type, /samples dataset it comes from or None, description if not from the schema)
INDEX_COLUMNS: dict[str, tuple[str, str | None, str]] = {
    "shard": ("sc:Text", None, "shard id (manifest.json shards[].id)"),
    "row": ("sc:Integer", None, "row of the sample in its shard's /samples arrays"),
    "tile_id": ("sc:Text", None, "id of the sample's tile (/tiles/tile_id), unique across the dataset"),
    "environment": ("sc:Text", None, "environment of the tile: sim, forest, urban, indoor, other"),
    "split": ("sc:Text", None, "split_by_tile(dataset) (protocol random, seed 0): train, val, test, or empty "
                               "(a tile left out between stretches of one flight)"),
    "n_segments": ("sc:Integer", "n_segments", ""),
    "total_time": ("sc:Float", "total_time", ""),
    "control_effort": ("sc:Float", "control_effort", ""),
    "objective": ("sc:Float", "objective", ""),
    "qp_feasible": ("sc:Boolean", "qp_feasible", ""),
}
MANIFEST_FIELDS = {"id": "sc:Text", "path": "sc:Text", "n_samples": "sc:Integer", "n_rejects": "sc:Integer",
                   "sha256": "sc:Text", "bytes": "sc:Integer"}


def _docs(name: str) -> tuple[str, str]:
    spec = load_schema("shard")["properties"]["datasets"]["properties"][f"/samples/{name}"]
    return spec["description"], spec["x-units"]


LISTING_SUFFIX = ".listing"
_READER_VERSION = hashlib.sha256(b"".join((Path(__file__).parent / f).read_bytes()
                                          for f in ("metadata.py", "validate.py"))).hexdigest()[:16]
_TEXT_FIELDS = ("tile_id", "environment", "source")  # /tiles datasets of strings a listing keeps
_LISTING_ARRAYS = {"text": "|u1", "origin": "<f8", "tile_size": "<f8", "tile": "<i8", "n_segments": "<i8",
                   "total_time": "<f8", "control_effort": "<f8", "objective": "<f8", "qp_feasible": "|u1"}


@dataclass
class ShardListing:
    """What samples.csv and the splits need of one shard: its tiles (ids, environments, sources, boxes) and its
    samples' index columns, as float64 / int64 (the exact values of the stored float32 / integers)."""

    text: dict[str, list[str]]  # _TEXT_FIELDS -> one string per tile
    origin: np.ndarray  # (n_tiles, 3)
    tile_size: np.ndarray  # (3,)
    columns: dict[str, np.ndarray]  # "tile" and the /samples sources of INDEX_COLUMNS, one value per sample

    @classmethod
    def read(cls, path: Path) -> ShardListing:
        """Read through the checked open; ShardOpenError (naming the shard) if refused or if a sample names a tile
        the shard does not hold (it would take another shard's tile and split)."""
        with open_shard(path, str(path), layout=False) as f:
            s, t = f["samples"], f["tiles"]
            columns = {src: np.asarray(s[src][()]) for _, src, _ in INDEX_COLUMNS.values() if src}
            columns["tile"] = s["tile"][()]
            out = cls({k: [str(x) for x in t[k].asstr()[()]] for k in _TEXT_FIELDS},
                      np.asarray(t["origin"][()], np.float64).reshape(-1, 3), np.asarray(f.attrs["tile_size"], np.float64),
                      {k: np.asarray(v, _LISTING_ARRAYS[k]) for k, v in columns.items()})
        if (problem := out.problem()) is not None:
            raise ShardOpenError(f"{path.name}: {problem}")
        return out

    def problem(self) -> str | None:
        """Why the listing is inconsistent (lengths, ranks, tile numbers), or None."""
        n = len(self.text["tile_id"])
        if any(len(v) != n for v in self.text.values()) or self.origin.shape != (n, 3) or self.tile_size.shape != (3,):
            return "/tiles datasets of different lengths"
        if any(v.ndim != 1 for v in self.columns.values()) or len({len(v) for v in self.columns.values()}) > 1:
            return "/samples datasets of different lengths"
        if np.any((self.columns["tile"] < 0) | (self.columns["tile"] >= n)):
            return f"/samples/tile outside the shard's {n} tiles"
        return None

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The stored form: `_LISTING_ARRAYS`, in its order (the text fields as JSON)."""
        arrays = {"text": np.frombuffer(json.dumps(self.text).encode(), np.uint8), "origin": self.origin,
                  "tile_size": self.tile_size, **self.columns}
        return {k: arrays[k] for k in _LISTING_ARRAYS}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> ShardListing:
        """The listing of `to_arrays`' arrays; ValueError when they are not one (a cache entry is a claim)."""
        text = json.loads(a["text"].tobytes().decode())
        if not (isinstance(text, dict) and set(text) == set(_TEXT_FIELDS)
                and all(isinstance(v, list) and all(isinstance(x, str) for x in v) for v in text.values())):
            raise ValueError("not the tiles' text fields")
        out = cls(text, a["origin"], a["tile_size"], {k: a[k] for k in _LISTING_ARRAYS if k not in ("text", "origin", "tile_size")})
        if (problem := out.problem()) is not None:
            raise ValueError(problem)
        return out


def shard_listing(path: Path, entry: dict[str, Any], cache: Path | None) -> ShardListing:
    """The listing of the shard at `path` listed by manifest entry `entry`. With `cache` (a private folder of the
    user), content-addressed by the entry's sha256: read from there while the file has the size and mtime it
    landed with (the planner's rule for an untouched shard); else read through the checked open, and stored
    only when the file's sha256 is the entry's (so an entry never describes other content than its key's)."""
    from allocgen.storage.arraycache import entry_path, load_arrays, save_arrays

    sha = entry.get("sha256")
    if cache is None or not isinstance(sha, str) or not re.fullmatch(r"[0-9a-f]{64}", sha):
        return ShardListing.read(path)
    # the code that reads a shard is part of the key: a newer version's checked open may refuse what an older read
    key = hashlib.sha256(f"listing:{_READER_VERSION}:{sha}:{','.join(_LISTING_ARRAYS)}".encode()).hexdigest()
    where = entry_path(cache, key, LISTING_SUFFIX)
    try:
        st = os.stat(path, follow_symlinks=False)
        untouched = stat.S_ISREG(st.st_mode) and st.st_size == entry.get("bytes") and st.st_mtime_ns == entry.get("mtime_ns")
    except OSError:
        untouched = False
    if untouched:
        try:
            arrays = load_arrays(where, key, _LISTING_ARRAYS)
            if arrays is not None:
                listing = ShardListing.from_arrays(arrays)
                if len(listing.columns["tile"]) == entry.get("n_samples") and listing.text["tile_id"] == entry.get("tiles"):
                    return listing
        except Exception:  # noqa: BLE001 - damaged (CacheDamaged), unreadable, or crafted arrays: read again below
            pass
    listing = ShardListing.read(path)
    try:
        if untouched and sha256_file(path) == sha:
            save_arrays(where, key, listing.to_arrays())
    except OSError:  # a cache that cannot be written: the metadata is still right, the next build reads again
        pass
    return listing


class _Listing:
    """What `split_by_tile` and samples.csv read of a dataset (tiles, their boxes and samples, the index columns,
    shard paths), each shard once (`shard_listing`): the reader (storage.dataset) imports torch when installed,
    seconds a build's driver should not spend."""

    def __init__(self, folder: Path, manifest: Manifest, cache: Path | None = None):
        self.root = folder
        self.paths = [shard_path(folder, e["path"]) for e in manifest.shards]
        self.tile_ids: list[str] = []
        self.tile_environments: list[str] = []
        self.columns: list[dict[str, np.ndarray]] = []  # per shard: the /samples arrays samples.csv lists
        tiles, boxes = [], []
        for e, p in zip(manifest.shards, self.paths):
            listing = shard_listing(p, e, cache)
            self.columns.append(listing.columns)
            tiles.append(listing.columns["tile"] + len(self.tile_ids))
            self.tile_ids += listing.text["tile_id"]
            self.tile_environments += listing.text["environment"]
            boxes.append((listing.text["source"], listing.origin, np.broadcast_to(listing.tile_size, listing.origin.shape)))
        self.boxes = boxes_of(folder, boxes)
        self._tiles = np.concatenate(tiles) if tiles else np.zeros(0, np.int64)
        self.global_indices = np.arange(len(self._tiles))

    def __len__(self) -> int:
        return len(self.global_indices)

    def sample_tiles(self) -> np.ndarray:
        return self._tiles[self.global_indices]

    def subset(self, indices: np.ndarray) -> _Listing:
        new = copy.copy(self)
        new.global_indices = np.asarray(indices, np.int64)
        return new


def _index(folder: Path, manifest: Manifest, cache: Path | None = None) -> tuple[str, dict[str, int], dict[str, Any]]:
    """samples.csv's text, sample counts by split and environment, and the splits' totals."""
    ds = _Listing(folder, manifest, cache)
    split = np.full(len(ds), "", dtype=object)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a small dataset warns of sparse environments: the counts say it
        try:
            for name, part in zip(SPLIT_NAMES, split_by_tile(ds, allow_empty=True, boxes=ds.boxes)):  # type: ignore[arg-type]
                split[part.global_indices] = name
        except ValueError:
            pass
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(INDEX_COLUMNS)
    envs: dict[str, int] = {}
    g = 0
    for entry, cols in zip(manifest.shards, ds.columns):
        for r in range(len(cols["tile"])):
            tile = int(ds._tiles[g])  # the dataset's tile number
            env = ds.tile_environments[tile]
            envs[env] = envs.get(env, 0) + 1
            w.writerow([entry["id"], r, ds.tile_ids[tile], env, split[g], int(cols["n_segments"][r]),
                        repr(float(cols["total_time"][r])), repr(float(cols["control_effort"][r])),
                        repr(float(cols["objective"][r])), str(bool(cols["qp_feasible"][r])).lower()])
            g += 1
    counts = {name: int(np.count_nonzero(split == name)) for name in SPLIT_NAMES}
    counts["none"] = int(np.count_nonzero(split == ""))
    return out.getvalue(), counts, {"environments": envs}


def croissant(folder: Path, manifest: Manifest, index_sha256: str) -> dict[str, Any]:
    """The Croissant 1.0 JSON-LD of the dataset folder (see the module docstring)."""
    wf = manifest.workflow
    shard_schema = load_schema("shard")["properties"]["datasets"]["properties"]
    arrays = "; ".join(f"{k} [{v['x-units']}]: {v['description']}" for k, v in shard_schema.items()
                       if k.startswith("/samples/"))
    files: list[dict[str, Any]] = [
        {"@type": "cr:FileObject", "@id": MANIFEST_NAME, "name": MANIFEST_NAME, "contentUrl": MANIFEST_NAME,
         "encodingFormat": "application/json", "sha256": sha256_file(folder / MANIFEST_NAME),
         "description": "the dataset manifest: every shard with its path, counts, sha256 and stage keys, and the workflow"},
        {"@type": "cr:FileObject", "@id": INDEX_NAME, "name": INDEX_NAME, "contentUrl": INDEX_NAME,
         "encodingFormat": "text/csv", "sha256": index_sha256,
         "description": "one row per sample: where it is, its split, its scalar labels"},
    ]
    for e in manifest.shards:
        files.append({"@type": "cr:FileObject", "@id": e["path"], "name": e["id"], "contentUrl": e["path"],
                      "encodingFormat": "application/x-hdf5", "sha256": e["sha256"], "contentSize": f"{e.get('bytes', 0)} B",
                      "description": f"HDF5 shard {e['id']}: {e.get('n_samples', 0)} samples (schema {manifest.schema_version}: "
                                     "schemas/shard.schema.json; every dataset carries its description and units)"})

    def field(rs: str, name: str, dtype: str, description: str, source: dict[str, Any]) -> dict[str, Any]:
        return {"@type": "cr:Field", "@id": f"{rs}/{name}", "name": name, "description": description,
                "dataType": dtype, "source": source}

    shards_rs = {"@type": "cr:RecordSet", "@id": "shards", "name": "shards", "key": {"@id": "shards/id"},
                 "description": "the shards, from manifest.json",
                 "field": [field("shards", k, t, f"shards[].{k} of manifest.json",
                                 {"fileObject": {"@id": MANIFEST_NAME}, "extract": {"jsonPath": f"$.shards[*].{k}"}})
                           for k, t in MANIFEST_FIELDS.items()]}
    sample_fields = []
    for col, (dtype, src, text) in INDEX_COLUMNS.items():
        if src:
            desc, units = _docs(src)
            text = f"{desc} (units: {units}; /samples/{src})"
        sample_fields.append(field("samples", col, dtype, text, {"fileObject": {"@id": INDEX_NAME}, "extract": {"column": col}}))
    samples_rs = {"@type": "cr:RecordSet", "@id": "samples", "name": "samples",
                  "key": [{"@id": "samples/shard"}, {"@id": "samples/row"}],
                  "description": "one record per sample (samples.csv); its arrays (corridor, times, coefficients, "
                                 "path) are in the shard's HDF5 file at /samples/<name>[row]: " + arrays,
                  "field": sample_fields}
    settings = {k: v for k, v in wf.items() if k != "sources"}
    return {
        "@context": CONTEXT, "@type": "sc:Dataset", "conformsTo": "http://mlcommons.org/croissant/1.0",
        "name": manifest.name,
        "description": (f"AllocNet time-allocation training data built by allocgen {__version__}: point-cloud map tiles, "
                        "start/goal queries, OMPL Informed RRT* paths, convex corridors and MINCO-style reference time "
                        f"allocations ({manifest.n_samples} samples in {len(manifest.shards)} HDF5 shards). Settings: "
                        + json.dumps(settings, sort_keys=True)),
        "url": "https://github.com/KumarRobotics/AllocNet", "license": "https://spdx.org/licenses/MIT.html",
        "version": "1.0.0", "datePublished": manifest.created[:10], "citeAs": CITATION,
        "creator": {"@type": "sc:Organization", "name": "allocgen"},
        "keywords": ["quadrotor", "trajectory optimization", "time allocation", "AllocNet", "MINCO", "point cloud"],
        "distribution": files, "recordSet": [shards_rs, samples_rs],
    }


def card(manifest: Manifest, counts: dict[str, int], extra: dict[str, Any]) -> str:
    """The dataset card (README.md): what it is, counts, splits, settings, files, citation."""
    wf = manifest.workflow
    lines = [CARD_MARK, f"# {manifest.name}", "",
             "Training data for learned time allocation of quadrotor trajectories (the AllocNet paper), built by "
             f"allocgen {__version__}: point-cloud map tiles, start/goal queries, OMPL Informed RRT* paths, convex "
             "corridors and MINCO-style reference time allocations.", "",
             f"- samples: {manifest.n_samples} in {len(manifest.shards)} shards "
             f"({sum(int(e.get('n_rejects', 0)) for e in manifest.shards)} rejected queries recorded)",
             "- by environment: " + ", ".join(f"{k} {v}" for k, v in sorted(extra["environments"].items())),
             "- splits (`split_by_tile`, protocol random, seed 0; no map point in two): "
             + ", ".join(f"{k} {v}" for k, v in counts.items() if k != "none" or v),
             f"- failed sources or shards: {len(manifest.failed)}", "",
             "## Files", "",
             f"`{MANIFEST_NAME}` (every shard's path, sha256, stage keys; the workflow), `shards/*.h5` (layout: "
             "allocgen's `schemas/shard.schema.json`, every array with its description and units), "
             f"`{INDEX_NAME}` (one row per sample), `{CROISSANT_NAME}` (Croissant 1.0 metadata).", "",
             "## Settings", ""]
    for src in wf.get("sources", []):
        lines.append(f"- source `{src.get('name')}`: " + json.dumps(src, sort_keys=True))
    for section in ("seed", "tile", "queries", "path", "corridor", "label", "shards"):
        if section in wf:
            lines.append(f"- {section}: `{json.dumps(wf[section], sort_keys=True)}`")
    lines += ["", "## Citation", "", CITATION, ""]
    return "\n".join(lines)


def write_dataset_metadata(folder: Path, listing_cache: Path | None = None) -> None:
    """Write samples.csv, croissant.json and README.md of `folder` from its manifest and shards (each atomic).
    A README.md that allocgen did not write (no CARD_MARK first line) is kept. `listing_cache`: a private folder
    where each shard's listing is kept (`shard_listing`), so a build reads only the shards it changed."""
    folder = Path(folder)
    manifest = Manifest.load(folder)
    for p in folder.iterdir():  # temporaries of a killed earlier write of these files (the caller holds the lock)
        if is_temp(p) and p.is_file() and re.match(rf"^\.({'|'.join(map(re.escape, (CROISSANT_NAME, INDEX_NAME, CARD_NAME)))})\.", p.name):
            p.unlink()
    text, counts, extra = _index(folder, manifest, listing_cache)
    atomic_write_text(folder / INDEX_NAME, text, fault_points=False)
    doc = croissant(folder, manifest, sha256_file(folder / INDEX_NAME))
    atomic_write_text(folder / CROISSANT_NAME, json.dumps(doc, indent=1) + "\n", fault_points=False)
    readme = folder / CARD_NAME
    if readme.is_symlink() or (readme.exists() and not readme.read_text(errors="replace").startswith(CARD_MARK)):
        return
    atomic_write_text(readme, card(manifest, counts, extra), fault_points=False)

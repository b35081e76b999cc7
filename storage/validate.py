"""Validation of shards and dataset folders: layout against schemas/*.schema.json, then the invariants.

Every problem is one line naming the file ("shards/x.h5: /samples/hpolys row 12 polytope 1 face 3:
normal not unit (|n|=0.8)"). Damaged data never raises: each shard is checked under its own guard.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import h5py
import jsonschema
import numpy as np

from allocgen.pipeline.stages import STAGES
from allocgen.storage.atomic import is_temp, sha256_file
from allocgen.storage.files import FileRefused, fd_path, open_regular, read_limited
from allocgen.storage.paths import MAX_MANIFEST_BYTES, manifest_bytes, manifest_path_problems, safe_shard_path
from allocgen.storage.schema import jsonable, load_schema

BLOCK_ROWS = 4096  # samples checked per block (bounds memory on big shards)
MAX_PER_KIND = 5  # lines reported per kind of problem per shard; the rest is summarised
MAX_LINE = 400  # characters of one problem line (values from a file are claims of any length)
MAX_ATTR_BYTES = 64 << 10  # one attribute's value; the largest real one (keys, JSON) is < 1 kB
MAX_ATTRS = 256  # attributes per object
MAX_OBJECTS = 4096  # groups + datasets per shard (a shard has about 30)
# Declared bytes per stored byte of a chunked dataset: deflate expands at most ~1032x, LZF far less; a
# real shard is about 4x. Bounds the work of reading a shard to a multiple of its size on disk.
MAX_EXPANSION = 1100
ALLOWED_FILTERS = {1: "deflate", 2: "shuffle", 3: "fletcher32", 32000: "lzf"}  # what the writer uses
# root attributes that differ between shards of one build (or, the provenance ones, between a shard rebuilt
# later and the others: a newer allocgen, a shard of before they existed)
PER_SHARD_ATTRS = ("shard_id", "n_samples", "keys", "description", "generator", "generator_version", "source_file",
                   "source_checksum", "settings", "source_settings")
TOL_UNIT = 1e-3  # | |n| - 1 |
TOL_INSIDE = 1e-3  # n.x - b for start/goal [m]
ATTR_SYMBOLS = {"N": "n_samples", "M_max": "M_max", "F_max": "F_max", "kappa": "kappa"}


class ProblemReport:
    """Collects problem lines for one file, at most MAX_PER_KIND per kind."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.lines: list[str] = []
        self.counts: dict[str, int] = {}
        self.structure_failed = False  # set by open_checked

    def add(self, msg: str, kind: str | None = None) -> None:
        kind = clip(kind or msg)
        c = self.counts.get(kind, 0)
        self.counts[kind] = c + 1
        if c < MAX_PER_KIND:
            self.lines.append(clip(f"{self.name}: {msg}"))

    def finish(self) -> list[str]:
        for kind, c in self.counts.items():
            if c > MAX_PER_KIND:
                self.lines.append(f"{self.name}: ... and {c - MAX_PER_KIND} more of: {kind}")
        return self.lines


def clip(text: str, limit: int = MAX_LINE) -> str:
    """`text` on one line of at most `limit` characters (a file's values can be megabytes long)."""
    text = text.replace("\r", "\\r").replace("\n", "\\n")
    return text if len(text) <= limit else f"{text[: limit - 40]}... ({len(text)} characters)"


# ---------------------------------------------------------------------------------------------
# structure: what HDF5 allows and the contract does not (checked from metadata, before any data is read)

_LINK_KINDS = {h5py.h5l.TYPE_SOFT: "soft link", h5py.h5l.TYPE_EXTERNAL: "external link"}


def _link_problem(gid: Any, name: bytes, path: str) -> tuple[str, str] | None:
    """A problem line for a link that is not a hard link (never followed), else None."""
    kind = gid.links.get_info(name).type
    if kind == h5py.h5l.TYPE_HARD:
        return None
    what = _LINK_KINDS.get(kind, f"user-defined link (type {kind})")
    try:
        val = gid.links.get_val(name)
        target = ":".join(v.decode("utf-8", "replace") for v in val) if isinstance(val, tuple) else \
            val.decode("utf-8", "replace") if isinstance(val, bytes) else ""
    except Exception:  # noqa: BLE001 - a user-defined link has no value h5py can show
        target = ""
    return what, f"{path}: {what}{f' to {target}' if target else ''}: not allowed in a shard (only hard links; it is not followed)"


def _attr_problems(oid: Any, n: int, path: str) -> list[tuple[str, str]]:
    """Attributes of object `oid` (n of them) that are too many or too large, found before their values
    are read (a variable-length value lives in the file's heap, so reading it is bounded by the file)."""
    out: list[tuple[str, str]] = []
    if n > MAX_ATTRS:
        return [("too many attributes", f"{path}: {n} attributes, at most {MAX_ATTRS} allowed")]
    for i in range(n):
        aid = h5py.h5a.open(oid, index=i)
        name = aid.get_name().decode("utf-8", "replace")
        where = f"{path.rstrip('/')}/@{name}" if path != "/" else f"attribute {name}"
        size = aid.get_storage_size()
        if size > MAX_ATTR_BYTES:
            out.append(("attribute too large", f"{where}: {size} bytes, at most {MAX_ATTR_BYTES} allowed; not read"))
            continue
        dt = aid.dtype
        if (h5py.check_vlen_dtype(dt) is not None or h5py.check_string_dtype(dt) is not None) and aid.shape is not None:
            value = np.empty(aid.shape, dtype=dt)
            aid.read(value)  # from the open attribute (strings as bytes): no high-level wrapper, no second lookup
            length = sum(len(x) for x in value.ravel() if isinstance(x, (str, bytes)))
            if length > MAX_ATTR_BYTES:
                out.append(("attribute too large", f"{where}: {length} bytes of text, at most {MAX_ATTR_BYTES} allowed"))
    return out


def _dataset_problems(did: Any, path: str, file_size: int, sizeof_addr: int) -> list[tuple[str, str]]:
    """Storage of one dataset that a reader could not serve as stored data: virtual, external, unwritten
    (read as fill value), larger than the file, or filters the writer never uses."""
    dcpl = did.get_create_plist()
    layout = dcpl.get_layout()
    if layout == h5py.h5d.VIRTUAL:
        return [("virtual dataset", f"{path}: virtual dataset (data mapped from other files): not allowed in a shard")]
    if dcpl.get_external_count() > 0:
        files = ", ".join(dcpl.get_external(i)[0].decode("utf-8", "replace") for i in range(dcpl.get_external_count()))
        return [("external storage", f"{path}: data stored in external file(s) {files}: not allowed in a shard")]
    if did.get_space().get_simple_extent_type() != h5py.h5s.SIMPLE:
        return [("dataspace", f"{path}: dataset without a simple dataspace (no shape)")]
    dt, shape = did.dtype, did.shape
    if h5py.check_string_dtype(dt) is None and (dt.kind not in "biufc" or dt.names is not None or dt.subdtype is not None):
        return [("dtype", f"{path}: dtype {dt} not allowed (numbers, booleans, UTF-8 strings)")]
    size = int(np.prod(shape, dtype=object))
    tid = did.get_type()
    variable = tid.get_class() == h5py.h5t.VLEN or (tid.get_class() == h5py.h5t.STRING and tid.is_variable_str())
    # a variable-length element is stored as a heap reference: length (4), heap address, object index (4)
    declared = size * (8 + sizeof_addr if variable else tid.get_size())
    stored = did.get_storage_size()
    out: list[tuple[str, str]] = []
    for i in range(dcpl.get_nfilters()):
        fid = dcpl.get_filter(i)[0]
        if fid not in ALLOWED_FILTERS:
            out.append(("filter", f"{path}: HDF5 filter {fid} not allowed (only {', '.join(ALLOWED_FILTERS.values())})"))
    if size == 0:
        return out
    if stored > file_size:
        out.append(("oversize", f"{path}: {stored} bytes of storage in a file of {file_size} bytes"))
    elif layout == h5py.h5d.CHUNKED:
        chunks = dcpl.get_chunk()
        want = int(np.prod([-(-n // c) for n, c in zip(shape, chunks)], dtype=object))
        have = did.get_num_chunks()
        if have != want:
            out.append(("unwritten", f"{path}: shape {shape} needs {want} chunks, {have} stored "
                                     "(unwritten data reads as the fill value)"))
        elif declared > MAX_EXPANSION * max(stored, 1):
            out.append(("oversize", f"{path}: shape {shape} ({declared} bytes) from {stored} stored bytes "
                                    f"(more than {MAX_EXPANSION}x expansion)"))
    elif stored != declared:
        out.append(("unwritten", f"{path}: shape {shape} declares {declared} bytes, {stored} stored "
                                 "(unwritten data reads as the fill value)"))
    elif layout == h5py.h5d.CONTIGUOUS and (did.get_offset() or 0) + stored > file_size:
        out.append(("oversize", f"{path}: data at bytes {did.get_offset()}..{did.get_offset() + stored} "
                                f"past the end of the file ({file_size} bytes)"))
    return out


def check_structure(f: h5py.File, file_size: int, datasets: dict[str, Any] | None = None) -> list[tuple[str, str]]:
    """(kind, line) for everything in the file a shard may not hold, from metadata only.

    Links other than hard links (soft, external, user-defined) are reported and never followed; so
    are objects reachable by two names, virtual datasets, external storage, datasets whose storage is
    not fully written or larger than the file (or than MAX_EXPANSION times their compressed bytes),
    unknown filters, and oversized or too many attributes. Work is bounded by MAX_OBJECTS objects.
    `datasets`, if given, receives describe_shard's {"/path": {"dtype", "shape"}} of every dataset.
    """
    root = h5py.h5g.open(f.id, b"/")
    info = h5py.h5o.get_info(root)
    out: list[tuple[str, str]] = _attr_problems(f.id, info.num_attrs, "/")
    sizeof_addr = f.id.get_create_plist().get_sizes()[0]
    seen: dict[int, str] = {info.addr: "/"}
    stack: list[tuple[str, Any]] = [("", root)]
    count = 0
    while stack:
        prefix, gid = stack.pop()
        for name in gid:
            path = f"{prefix}/{name.decode('utf-8', 'replace')}"
            problem = _link_problem(gid, name, path)
            if problem is not None:
                out.append(problem)
                continue
            count += 1
            if count > MAX_OBJECTS:
                out.append(("too many objects", f"more than {MAX_OBJECTS} groups and datasets; not checked further"))
                return out
            oid = h5py.h5o.open(gid, name)
            info = h5py.h5o.get_info(oid)
            if info.addr in seen:
                out.append(("alias", f"{path}: the same object as {seen[info.addr]} (a second hard link): not allowed"))
                continue
            seen[info.addr] = path
            out += _attr_problems(oid, info.num_attrs, path)
            if info.type == h5py.h5o.TYPE_GROUP:
                stack.append((path, oid))
            elif info.type == h5py.h5o.TYPE_DATASET:
                problems = _dataset_problems(oid, path, file_size, sizeof_addr)
                out += problems
                if datasets is not None and not problems:
                    datasets[path] = {"dtype": _dtype_name(oid.dtype), "shape": list(oid.shape)}
            else:
                out.append(("object", f"{path}: object type {info.type} (not a group or dataset) not allowed in a shard"))
    return out


# ---------------------------------------------------------------------------------------------
# layout


def _dtype_name(dt: np.dtype) -> str:
    info = h5py.check_string_dtype(dt)
    if info is not None:
        return "string" if info.encoding == "utf-8" and info.length is None else f"string({info.encoding},{info.length})"
    if dt.kind in "iufb" and dt.byteorder not in (">",):
        return dt.name
    return str(dt)


def describe_shard(f: h5py.File, datasets: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON description of a shard that schemas/shard.schema.json validates (`datasets`: as collected
    by check_structure, else found by visiting the file)."""
    if datasets is None:
        datasets = {}

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                datasets["/" + name] = {"dtype": _dtype_name(obj.dtype), "shape": list(obj.shape)}

        f.visititems(visit)
    return {"attributes": {k: jsonable(v) for k, v in f.attrs.items()}, "datasets": datasets}


_EXPR = re.compile(r"^(?:(\d+)\*)?([A-Za-z_][A-Za-z_0-9]*)(?:\+(\d+))?$")


def layout_signature(desc: dict[str, Any]) -> tuple:
    """What JSON Schema validation of a description depends on besides attribute values and shape sizes:
    attribute names and types, dataset names, dtypes and ranks."""
    return (tuple(sorted((k, type(v).__name__) for k, v in desc["attributes"].items())),
            tuple(sorted((k, d["dtype"], len(d["shape"])) for k, d in desc["datasets"].items())))


_VALIDATORS: dict[str, jsonschema.Draft202012Validator] = {}


def _schema_validator(name: str) -> jsonschema.Draft202012Validator:
    """A validator of load_schema(name), rebuilt when that (cached) document changes."""
    schema = load_schema(name)
    v = _VALIDATORS.get(name)
    if v is None or v.schema is not schema:
        v = _VALIDATORS[name] = jsonschema.Draft202012Validator(schema)
    return v


def check_layout(desc: dict[str, Any], rep: ProblemReport, schema: bool = True) -> bool:
    """Schema validation plus symbolic shapes; True when the layout is sound enough for invariants.

    `schema=False` skips the JSON Schema part, for a description with the layout_signature of one that
    passed it and whose attribute values are compared with that one's (the reader's fast path).
    """
    ok = True
    errors = _schema_validator("shard").iter_errors(desc) if schema else ()
    schema = load_schema("shard")
    for err in sorted(errors, key=lambda e: list(map(str, e.path))):
        ok = False
        p = [str(x) for x in err.absolute_path]
        if err.validator == "required" and p in (["datasets"], ["attributes"]):
            missing = [r for r in err.validator_value if r not in err.instance]
            what = "dataset" if p == ["datasets"] else "attribute"
            for m in missing:
                rep.add(f"missing {what} {m}")
        elif len(p) >= 3 and p[0] == "datasets" and p[2] == "dtype":
            rep.add(f"{p[1]}: dtype {err.instance}, expected {err.validator_value}")
        elif len(p) >= 3 and p[0] == "datasets" and p[2] == "shape":
            rep.add(f"{p[1]}: rank {len(err.instance)} (shape {tuple(err.instance)}), expected rank {err.validator_value}")
        elif p and p[0] == "attributes":
            rep.add(f"attribute {'/'.join(p[1:])}: {err.message}")
        else:
            rep.add(f"{'/'.join(p) or 'layout'}: {err.message}")
    if not ok:
        return False
    attrs, present = desc["attributes"], desc["datasets"]
    bound = {sym: int(attrs[a]) for sym, a in ATTR_SYMBOLS.items()}
    props = schema["properties"]["datasets"]["properties"]
    for name, spec in props.items():
        if name not in present:  # optional (not in "required"): checked only when there
            continue
        shape = present[name]["shape"]
        for d, dim in enumerate(spec["x-shape"]):
            if isinstance(dim, int):
                want = dim
            else:
                m = _EXPR.match(dim)
                if m is None:
                    raise ValueError(f"shard.schema.json: bad x-shape entry {dim!r}")
                mul, sym, add = int(m.group(1) or 1), m.group(2), int(m.group(3) or 0)
                if sym not in bound:
                    if mul == 1 and add == 0:
                        bound[sym] = shape[d]
                        continue
                    bound[sym] = (shape[d] - add) // mul
                want = mul * bound[sym] + add
            if shape[d] != want:
                ok = False
                rep.add(f"{name}: shape {tuple(shape)}, expected {dim}={want} in dimension {d} "
                        f"(expected {tuple(spec['x-shape'])})")
    for name, info in present.items():
        if name in props:
            continue
        for prefix, sym in schema.get("x-extra", {}).items():
            if name.startswith(prefix) and (not info["shape"] or info["shape"][0] != bound.get(sym)):
                ok = False
                rep.add(f"{name}: extra dataset shape {tuple(info['shape'])}, expected leading dimension {sym}={bound.get(sym)}")
    return ok


# ---------------------------------------------------------------------------------------------
# invariants


def _rows(mask: np.ndarray) -> np.ndarray:
    return np.argwhere(mask)


def _check_offsets(rep: ProblemReport, name: str, off: np.ndarray, total: int) -> None:
    if len(off) == 0:
        return
    if off[0] != 0:
        rep.add(f"{name}[0] = {off[0]}, expected 0")
    bad = np.flatnonzero(np.diff(off) < 0)
    for i in bad:
        rep.add(f"{name} not monotone at row {i} ({off[i]} > {off[i + 1]})", f"{name} not monotone")
    if off[-1] != total:
        rep.add(f"{name}[-1] = {off[-1]}, expected {total} (rows of the data)")


def _check_invariants(f: h5py.File, rep: ProblemReport) -> dict[str, Any]:
    schema = load_schema("shard")
    M_max, F_max, N = int(f.attrs["M_max"]), int(f.attrs["F_max"]), int(f.attrs["n_samples"])
    tiles, samples, rejects = f["tiles"], f["samples"], f["rejects"]
    T = tiles["tile_id"].shape[0]

    # no NaN/inf in the contract datasets marked x-finite (extras may carry NaN by design)
    for name, spec in schema["properties"]["datasets"]["properties"].items():
        if not spec.get("x-finite") or name not in f:
            continue
        ds = f[name]
        for lo in range(0, ds.shape[0], BLOCK_ROWS):
            block = ds[lo : lo + BLOCK_ROWS]
            bad = ~np.isfinite(block)
            if bad.any():
                for idx in _rows(bad)[:MAX_PER_KIND]:
                    rep.add(f"{name} row {lo + idx[0]} index {tuple(int(x) for x in idx[1:])}: not finite "
                            f"({block[tuple(idx)]})", f"{name}: not finite")

    tile_ids = [str(x) for x in tiles["tile_id"].asstr()[()]]
    envs = [str(x) for x in tiles["environment"].asstr()[()]]
    if len(set(tile_ids)) != len(tile_ids):
        rep.add("/tiles/tile_id: duplicate tile ids")
    allowed = set(schema.get("x-environments", []))
    for i, e in enumerate(envs):
        if e not in allowed:
            rep.add(f"/tiles/environment row {i}: {e!r} not one of {sorted(allowed)}", "/tiles/environment")
    _check_offsets(rep, "/tiles/point_offsets", tiles["point_offsets"][()], tiles["points"].shape[0])
    if "observed_fraction" in tiles:
        frac = tiles["observed_fraction"][()]
        for i in np.flatnonzero(~((frac >= 0) & (frac <= 1)))[:MAX_PER_KIND]:
            rep.add(f"/tiles/observed_fraction row {i}: {frac[i]} not in [0, 1]", "/tiles/observed_fraction")
    _check_offsets(rep, "/samples/path_offsets", samples["path_offsets"][()], samples["path_points"].shape[0])
    # A rejected tile never reaches /tiles: its reject has tile -1 and the tile's number in its source as query.
    tile_stage = np.array([str(x) == "tiles" for x in rejects["stage"].asstr()[()]], bool)
    for grp, tile, lowest in (("/samples/tile", samples["tile"][()], 0), ("/rejects/tile", rejects["tile"][()], -tile_stage.astype(int))):
        for r in np.flatnonzero((tile < lowest) | (tile >= T)):
            rep.add(f"{grp} row {r}: tile {tile[r]} out of range [0, {T})", f"{grp} out of range")
    q = rejects["query"][()]
    for r in np.flatnonzero(q < -1):
        rep.add(f"/rejects/query row {r}: {q[r]} < -1", "/rejects/query")
    for r, stage in enumerate(rejects["stage"].asstr()[()]):
        if stage not in STAGES:
            rep.add(f"/rejects/stage row {r}: {stage!r} not one of {list(STAGES)}", "/rejects/stage")
    # Everything is in the tile frame (origin at the tile centre): the cheapest check of a frame bug.
    half = np.asarray(f.attrs["tile_size"], np.float64) / 2 + TOL_INSIDE
    for name in ("/tiles/points", "/samples/path_points"):
        ds = f[name]
        for lo in range(0, ds.shape[0], 1 << 20):
            out = np.flatnonzero(np.any(np.abs(ds[lo : lo + (1 << 20)]) > half, axis=1))
            for r in out[:MAX_PER_KIND]:
                rep.add(f"{name} row {lo + r}: outside the tile box +-{(half - TOL_INSIDE).tolist()}", f"{name} outside tile")
    w_t = float(f.attrs["w_t"])

    ar = np.arange(M_max)
    for lo in range(0, N, BLOCK_ROWS):
        sl = slice(lo, min(N, lo + BLOCK_ROWS))
        M = samples["n_segments"][sl].astype(np.int64)
        nf = samples["n_faces"][sl].astype(np.int64)
        H = samples["hpolys"][sl]
        times = samples["ref_times"][sl]
        stop = samples["stop_tokens"][sl]
        coeffs = samples["coeffs"][sl]
        start = samples["start"][sl][:, :, 0].astype(np.float64)
        goal = samples["goal"][sl][:, :, 0].astype(np.float64)
        total = samples["total_time"][sl]
        objective, effort = samples["objective"][sl].astype(np.float64), samples["control_effort"][sl].astype(np.float64)

        for r in np.flatnonzero((M < 1) | (M_max < M)):
            rep.add(f"/samples/n_segments row {lo + r}: {M[r]} not in [1, {M_max}]", "n_segments out of range")
        Mc = np.clip(M, 1, M_max)
        used = ar[None, :] < Mc[:, None]  # (B, M_max) polytope i < M
        for r, i in _rows(nf > F_max):
            rep.add(f"/samples/n_faces row {lo + r} polytope {i}: {nf[r, i]} > F_max {F_max}", "n_faces > F_max")
        for r, i in _rows(used & (nf < 4)):
            rep.add(f"/samples/n_faces row {lo + r} polytope {i}: {nf[r, i]} faces < 4 (unbounded)", "n_faces < 4")
        for r, i in _rows(~used & (nf != 0)):
            rep.add(f"/samples/n_faces row {lo + r} polytope {i}: {nf[r, i]}, expected 0 past n_segments", "n_faces past M")
        nfc = np.clip(nf, 0, F_max) * used
        face = np.arange(F_max)[None, None, :] < nfc[:, :, None]  # (B, M_max, F_max)
        norm = np.linalg.norm(H[..., :3].astype(np.float64), axis=-1)
        for r, i, k in _rows(face & (np.abs(norm - 1.0) > TOL_UNIT)):
            rep.add(f"/samples/hpolys row {lo + r} polytope {i} face {k}: normal not unit (|n|={norm[r, i, k]:.4g})",
                    "normal not unit")
        for r, i, k in _rows(~face & np.any(H != 0, axis=-1)):
            rep.add(f"/samples/hpolys row {lo + r} polytope {i} face {k}: padding row not zero", "padding row not zero")
        for r, i in _rows(used & ~(times > 0)):
            rep.add(f"/samples/ref_times row {lo + r} segment {i}: {times[r, i]} not > 0", "ref_times not > 0")
        for r, i in _rows(~used & (times != 0)):
            rep.add(f"/samples/ref_times row {lo + r} segment {i}: {times[r, i]} past n_segments, expected 0",
                    "ref_times past M")
        want_stop = (ar[None, :] >= Mc[:, None] - 1).astype(np.uint8)
        for r, i in _rows(stop != want_stop):
            rep.add(f"/samples/stop_tokens row {lo + r} segment {i}: {stop[r, i]}, expected {want_stop[r, i]} "
                    f"(n_segments {M[r]})", "stop token inconsistent")
        for r, i in _rows(~used & np.any(coeffs != 0, axis=(2, 3))):
            rep.add(f"/samples/coeffs row {lo + r} piece {i}: not zero past n_segments", "coeffs past M")
        s = np.where(used, times, 0).astype(np.float64).sum(axis=1)
        for r in np.flatnonzero(np.abs(total - s) > 1e-3 * np.maximum(1.0, s)):
            rep.add(f"/samples/total_time row {lo + r}: {total[r]}, sum of ref_times {s[r]:.6g}", "total_time != sum")
        want = effort + w_t * total
        for r in np.flatnonzero(np.abs(objective - want) > 1e-3 * np.maximum(1.0, np.abs(want))):
            rep.add(f"/samples/objective row {lo + r}: {objective[r]:.6g}, control_effort + w_t * total_time = "
                    f"{want[r]:.6g}", "objective inconsistent")
        for label, p in (("start", start), ("goal", goal)):
            for r in np.flatnonzero(np.any(np.abs(p) > half, axis=1)):
                rep.add(f"/samples/{label} row {lo + r}: position outside the tile box", f"{label} outside tile")
        rows = np.arange(len(M))
        for label, p, idx in (("start", start, np.zeros_like(Mc)), ("goal", goal, Mc - 1)):
            h = H[rows, idx].astype(np.float64)  # (B, F_max, 4)
            viol = np.einsum("bfk,bk->bf", h[..., :3], p) - h[..., 3]
            viol = np.where(face[rows, idx], viol, -np.inf).max(axis=1)
            which = "first" if label == "start" else "last"
            for r in np.flatnonzero(viol > TOL_INSIDE):
                rep.add(f"/samples/{label} row {lo + r}: position outside the {which} polytope (by {viol[r]:.4g} m)",
                        f"{label} outside {which} polytope")
    return {"tile_ids": tile_ids, "n_rejects": int(rejects["tile"].shape[0])}


MAX_SHARD_BYTES = 1 << 40  # 1 TiB: a shard is one unit of work (MBs); anything larger is not one


class ShardOpenError(ValueError):
    """A shard the checked open refuses (not a regular file, links, virtual or external data, sizes the file cannot
    hold, a layout the schema refuses); the message is one line naming the shard."""


def open_checked(path: Path, rep: ProblemReport, expect_bytes: Any = None,
                 datasets: dict[str, Any] | None = None) -> tuple[h5py.File, os.stat_result] | None:
    """The one checked open of a shard: a regular file (a FIFO would block, a device never end) of at most
    MAX_SHARD_BYTES and of `expect_bytes` (the manifest's size) if given, opened without blocking, then as HDF5
    through that same descriptor (/proc/self/fd: no second lookup of the path), its structure checked from
    metadata (check_structure: no soft or external links, virtual datasets, external storage or declared sizes the
    file cannot hold) before anything is read. Problems go to `rep` (`rep.structure_failed` when the structure
    check found them); None when there are any. `datasets` receives check_structure's description of each."""
    try:
        fd = open_regular(path, MAX_SHARD_BYTES)
    except FileRefused as e:
        rep.add(e.why)
        return None
    except FileNotFoundError:
        rep.add("listed in manifest but missing")
        return None
    except OSError as e:
        rep.add(f"cannot read: {e.strerror or e}")
        return None
    try:
        st = os.fstat(fd)
        if isinstance(expect_bytes, int) and not isinstance(expect_bytes, bool) and st.st_size != expect_bytes:
            rep.add(f"{st.st_size} bytes, manifest says {expect_bytes} (changed since it was listed)")
            return None
        try:
            f = h5py.File(fd_path(fd, path), "r")
        except Exception as e:  # noqa: BLE001 - any failure to open is a damaged file
            rep.add(clip(f"cannot open: {type(e).__name__}: {e}"))
            return None
    finally:
        os.close(fd)  # HDF5 holds its own descriptor of the same file
    try:
        structure = check_structure(f, st.st_size, datasets)
    except Exception as e:  # noqa: BLE001 - damaged metadata
        structure = [("metadata", f"cannot read metadata: {type(e).__name__}: {e}")]
    for kind, line in structure:
        rep.add(line, kind)
    if structure:
        rep.structure_failed = True
        f.close()
        return None
    return f, st


def open_shard(path: Path, name: str, expect_bytes: Any = None, layout: bool = True) -> h5py.File:
    """A shard opened read-only through `open_checked`, with its layout checked against the schema (`layout`:
    dataset shapes agree with M_max, F_max, n_samples, so no root attribute claims more than the file holds), for
    every reader that is not `validate` (report, show, relabel, rewrite). ShardOpenError (one line) if refused."""
    rep = ProblemReport(name)
    datasets: dict[str, Any] = {}
    opened = open_checked(Path(path), rep, expect_bytes, datasets)
    if opened is not None and layout:
        f = opened[0]
        try:
            desc = describe_shard(f, datasets)
            for k, v in desc["attributes"].items():
                if not all_finite(v):
                    rep.add(f"attribute {k}: {v} not finite", "attribute not finite")
            check_layout(desc, rep)
        except Exception as e:  # noqa: BLE001 - a damaged attribute
            rep.add(f"cannot read: {type(e).__name__}: {e}")
        if rep.lines:
            f.close()
    if rep.lines or opened is None:
        lines = rep.finish()
        more = f" (and {len(lines) - 1} more; see `allocgen validate`)" if len(lines) > 1 else ""
        raise ShardOpenError(clip(lines[0]) + more)
    return opened[0]


def shard_open_problem(path: Path, name: str, expect_bytes: Any = None) -> str | None:
    """Why the checked open (`open_shard`) refuses the shard at `path`, or None if it opens."""
    try:
        open_shard(path, name, expect_bytes).close()
    except ShardOpenError as e:
        return str(e)
    return None


def _validate_shard(path: Path, expect_sha256: str | None, name: str) -> tuple[list[str], dict[str, Any]]:
    rep = ProblemReport(name)
    info: dict[str, Any] = {}
    if expect_sha256 is not None:
        try:
            got = sha256_file(path)
            if got != expect_sha256:
                rep.add(f"checksum mismatch: file sha256 {got}, manifest {expect_sha256}")
        except FileRefused as e:
            rep.add(e.why)
            return rep.finish(), info
        except OSError as e:
            rep.add(f"cannot read: {e}")
            return rep.finish(), info
    datasets: dict[str, Any] = {}
    opened = open_checked(path, rep, datasets=datasets)
    if opened is None:
        if rep.structure_failed:
            rep.add("not read further (structure problems above)")
        return rep.finish(), info
    f, _ = opened
    try:
        with f:
            desc = describe_shard(f, datasets)
            info["attrs"] = desc["attributes"]
            for k, v in desc["attributes"].items():
                if not all_finite(v):
                    rep.add(f"attribute {k}: {v} not finite", "attribute not finite")
            if check_layout(desc, rep):
                info.update(_check_invariants(f, rep))
            else:
                rep.add("invariants not checked (layout problems above)")
    except Exception as e:  # noqa: BLE001 - a damaged chunk, bad attribute, ...
        rep.add(f"cannot read: {type(e).__name__}: {e}")
    return rep.finish(), info


def all_finite(v: Any) -> bool:
    """No NaN/inf in a JSON-able attribute value (NaN passes every JSON Schema bound)."""
    if isinstance(v, float):
        return bool(np.isfinite(v))
    if isinstance(v, list):
        return all(all_finite(x) for x in v)
    return True


def validate_shard(path: Path, expect_sha256: str | None = None, name: str | None = None) -> list[str]:
    """Problems of one shard file (layout, invariants, optional checksum), one line each; [] if valid."""
    path = Path(path)
    return _validate_shard(path, expect_sha256, name or path.name)[0]


# ---------------------------------------------------------------------------------------------
# dataset folders


class _DatasetState:
    """What the per-entry checks share: listed files, ids, tile owners, the shared root attributes."""

    def __init__(self) -> None:
        self.listed: set[Path] = set()
        self.listed_rel: set[str] = set()
        self.seen_ids: dict[Any, int] = {}
        self.tile_owner: dict[str, str] = {}
        self.shared: list[tuple[str, dict[str, Any]]] = []  # (rel, root attributes but PER_SHARD_ATTRS)


def entry_attr_problems(e: dict[str, Any], attrs: dict[str, Any]) -> list[str]:
    """Where a shard's root attributes contradict its manifest entry (id, n_samples, stage keys)."""
    out = []
    sid = e.get("id")
    if "shard_id" in attrs and sid is not None and attrs["shard_id"] != sid:
        out.append(f"shard_id attribute {attrs['shard_id']!r} != manifest id {sid!r}")
    n_attr = attrs.get("n_samples")
    if "n_samples" in e and n_attr is not None and n_attr != e["n_samples"]:
        out.append(f"n_samples attribute {n_attr} != manifest {e['n_samples']}")
    if isinstance(e.get("keys"), dict) and "keys" in attrs:
        try:
            keys = json.loads(attrs["keys"]) if isinstance(attrs["keys"], str) else attrs["keys"]
        except ValueError:
            keys = attrs["keys"]
        if keys != e["keys"]:
            diff = sorted(k for k in set(e["keys"]) | set(keys if isinstance(keys, dict) else {})
                          if not isinstance(keys, dict) or keys.get(k) != e["keys"].get(k))
            out.append(f"stage keys attribute differs from the manifest entry (stages {diff}): built by another build")
    return out


def shared_attrs(attrs: dict[str, Any]) -> dict[str, Any]:
    """The root attributes every shard of one build has equal (all but PER_SHARD_ATTRS)."""
    return {k: v for k, v in attrs.items() if k not in PER_SHARD_ATTRS}


def shared_attr_problems(shards: list[tuple[str, dict[str, Any]]]) -> list[str]:
    """Lines for shards whose shared root attributes differ from the other shards' (the most common value
    of each attribute, ties to the first listed shard, is the reference)."""
    names = sorted({k for _, a in shards for k in a})
    out = []
    for k in names:
        vals = [json.dumps(a[k], sort_keys=True) if k in a else None for _, a in shards]
        best = max(dict.fromkeys(vals), key=vals.count)  # first of the most common
        ref = shards[vals.index(best)][0]
        for (rel, a), v in zip(shards, vals):
            if v != best:
                have = "missing" if v is None else f"= {v}"
                other = "do not have it" if best is None else f"have {best}"
                out.append(clip(f"{rel}: attribute {k} {have}, other shards {other} ({ref}): not from the same build"))
    return out


def _check_entry(folder: Path, k: int, e: dict[str, Any], st: _DatasetState) -> list[str]:
    """Problems of one manifest shard entry and its file."""
    lines: list[str] = []
    rel = e["path"]
    st.listed_rel.add(Path(rel).as_posix())
    sid = e.get("id")
    if sid in st.seen_ids:
        lines.append(f"manifest.json: shards/{k}: duplicate shard id {sid!r} (also shards/{st.seen_ids[sid]})")
    st.seen_ids.setdefault(sid, k)
    p, why = safe_shard_path(folder, rel)
    if p is None:
        return lines + [f"{rel}: {why}; not opened"]
    if p.resolve() in st.listed:
        return lines + [f"{rel}: listed twice in manifest"]
    st.listed.add(p.resolve())
    if not p.exists():
        return lines + [f"{rel}: listed in manifest but missing"]
    if p.is_file() and isinstance(e.get("bytes"), int) and p.stat().st_size != e["bytes"]:
        lines.append(f"{rel}: {p.stat().st_size} bytes, manifest says {e['bytes']}")
    sha = e.get("sha256") if isinstance(e.get("sha256"), str) else None
    problems, info = _validate_shard(p, sha, rel)
    lines += problems
    attrs = info.get("attrs") or {}
    lines += [clip(f"{rel}: {x}") for x in entry_attr_problems(e, attrs)]
    if attrs and not e.get("stale"):  # a shard being replaced may still hold the earlier build's settings
        st.shared.append((rel, shared_attrs(attrs)))
    if "tile_ids" not in info:  # invariants were not checked: the file is already reported
        return lines
    if "n_rejects" in e:
        R = info["n_rejects"]
        if e["n_rejects"] != R:
            lines.append(f"{rel}: {R} rejects stored, manifest says {e['n_rejects']}")
    if isinstance(e.get("tiles"), list) and sorted(map(str, e["tiles"])) != sorted(info["tile_ids"]):
        lines.append(clip(f"{rel}: manifest tiles differ from /tiles/tile_id {sorted(info['tile_ids'])[:5]}"))
    for t in info["tile_ids"]:
        if t in st.tile_owner:
            lines.append(clip(f"{rel}: tile id {t!r} also in {st.tile_owner[t]}"))
        st.tile_owner.setdefault(t, rel)
    return lines


def load_manifest_json(folder: Path, path_patterns: bool = True) -> tuple[Any, list[str]]:
    """(parsed manifest.json or None, problem lines: unreadable, not JSON, schema violations).

    `path_patterns=False` leaves out pattern violations of shards[].path, for callers that pass every
    path through the path resolver (whose line says why: absolute, '..', not under shards/).
    """
    path = Path(folder) / "manifest.json"
    try:
        raw = read_limited(path, MAX_MANIFEST_BYTES)
    except FileNotFoundError:
        return None, ["manifest.json: missing"]
    except FileRefused as e:
        return None, [clip(f"manifest.json: {e.why}")]
    except OSError as e:
        return None, [clip(f"manifest.json: cannot read: {e}")]
    if raw.startswith(b"\xef\xbb\xbf"):
        return None, ["manifest.json: not valid JSON: starts with a UTF-8 byte order mark (save it without one)"]
    try:
        manifest = json.loads(raw.decode("utf-8"))
    except RecursionError:
        return None, ["manifest.json: not valid JSON: nested too deeply"]
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        return None, [clip(f"manifest.json: not valid JSON: {e}")]
    lines = []
    try:
        errors = sorted(_schema_validator("manifest").iter_errors(manifest),
                        key=lambda err: [str(x) for x in err.absolute_path])
        for err in errors:
            where = [str(x) for x in err.absolute_path]
            if not path_patterns and err.validator == "pattern" and len(where) == 3 and where[::2] == ["shards", "path"]:
                continue
            loc = "/".join(where)
            lines.append(clip(f"manifest.json: {loc or '(root)'}: {err.message}"))
    except RecursionError:
        lines.append("manifest.json: nested too deeply")
    return manifest, lines


def _validate_snapshot(folder: Path) -> list[str]:
    """Problems of the dataset folder as its manifest lists it now (see validate_dataset)."""
    folder = Path(folder)
    manifest, lines = load_manifest_json(folder)
    if manifest is None:
        return lines
    flagged = {ln.split(": ")[1] for ln in lines if ln.count(": ") >= 2}  # schema-refused locations
    entries = manifest.get("shards") if isinstance(manifest, dict) else None
    if not isinstance(entries, list):
        return lines
    st = _DatasetState()
    staging = {x for x in manifest.get("staging", []) if isinstance(x, str)} if isinstance(manifest, dict) else set()
    for k, e in enumerate(entries):
        if not isinstance(e, dict) or not isinstance(e.get("path"), str):
            continue  # already reported by the schema
        try:
            lines += _check_entry(folder, k, e, st)
        except Exception as ex:  # noqa: BLE001 - odd manifest values or files must not crash the validator
            lines.append(clip(f"{e['path']}: cannot check: {type(ex).__name__}: {ex}"))
    lines += shared_attr_problems(st.shared)
    lines += [ln for ln in manifest_path_problems(folder, manifest, keys=("staging", "failed"), where="manifest.json")
              if ln.split(": ")[1] not in flagged]  # the schema's pattern already refused it
    shards_dir = folder / "shards"
    if shards_dir.is_dir() and not shards_dir.is_symlink():
        for p in sorted(shards_dir.rglob("*")):
            rel = p.relative_to(folder).as_posix()
            known = rel in st.listed_rel or p.resolve() in st.listed or rel in staging
            if not is_temp(p) and not known and (p.is_file() or p.is_symlink()):
                what = "" if p.suffix == ".h5" else " (not a shard file; left alone)"
                lines.append(f"{rel}: not listed in manifest{what}")
    return lines


def validate_dataset(folder: Path) -> list[str]:
    """Problems of a dataset folder (manifest.json + shards/*.h5), one line each; [] if valid.

    A build may change the folder meanwhile, but it deletes a listed file only after a manifest replace
    stopped listing it and creates one only while it is staged: when the manifest changed during the check,
    the problems of files the new manifest no longer lists (or now lists or stages) are of an older
    generation and are dropped, and a check left with problems is repeated on the new manifest."""
    folder = Path(folder)
    lines: list[str] = []
    for _ in range(SNAPSHOT_TRIES):
        before = manifest_bytes(folder)
        lines = _validate_snapshot(folder)
        after = manifest_bytes(folder)
        if not lines or after == before:
            return lines
        lines = _drop_stale(lines, before, after)
        if not lines:
            return lines
    return lines


SNAPSHOT_TRIES = 3


def _paths(raw: bytes | None, key: str) -> set[str]:
    """The paths under `key` ("shards" or "staging") of a manifest's bytes (empty if unreadable)."""
    try:
        d = json.loads(raw or b"")
    except ValueError:
        return set()
    items = d.get(key) if isinstance(d, dict) else None
    if not isinstance(items, list):
        return set()
    if key == "staging":
        return {e for e in items if isinstance(e, str)}
    return {e["path"] for e in items if isinstance(e, dict) and isinstance(e.get("path"), str)}


def _drop_stale(lines: list[str], before: bytes | None, after: bytes | None) -> list[str]:
    """The problem lines that still hold for the manifest `after`, given a check of the manifest `before`."""
    old_listed = _paths(before, "shards")
    new_listed, new_staged = _paths(after, "shards"), _paths(after, "staging")
    keep = []
    for line in lines:
        rel = line.split(": ", 1)[0]
        if rel in old_listed and rel not in new_listed:
            continue  # retired meanwhile: it may be gone, half-deleted, or replaced
        if line.startswith(f"{rel}: not listed in manifest") and rel in new_listed | new_staged:
            continue  # created meanwhile
        keep.append(line)
    return keep

"""Point-cloud files (kind `pcd`): PCD (ascii, binary, binary_compressed; extra fields such as
M3ED's intensity/normal_*/curvature are ignored), PLY, LAS/LAZ (`pipeline.sources.las`) and XYZ.
PCD and PLY are read here (binary x y z columns memory-mapped with numpy after the header check,
binary_compressed decoded by a bounded LZF decoder), the XYZ family with Open3D; every reader
returns float64, so georeferenced coordinates keep their digits until the map is re-centred.

binary_compressed: the header's sizes are claims. The uncompressed size must equal POINTS x the
point size, the compressed bytes must be in the file, and LZF cannot expand more than 88-fold
(a 3-byte back-reference copies at most 264 bytes), so a 96-byte file declaring gigabytes is
refused before anything is allocated; a payload that does not decode to exactly the declared size
(a back-reference before the start, a run past the end, trailing bytes) is an error, not zeros.

Open3D returns an empty cloud (or garbage) on many broken files without raising, so the PCD and
PLY headers are validated here first (fields, sizes, types, counts, point count, data length)
and the number of points Open3D returns is checked against the header.

Options: the shared `voxel`, `scale` and `up_axis` (see `pipeline.sources`).
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass

import numpy as np

from allocgen.pipeline.sources import SourceError, display_path

POINT_EXTENSIONS: tuple[str, ...] = (".pcd", ".ply", ".las", ".laz", ".xyz", ".xyzn", ".xyzrgb", ".pts")
LZF_MAX_RATIO = 88  # a 3-byte LZF back-reference copies at most 264 bytes
_PCD_TYPES = {("F", 4), ("F", 8), ("I", 1), ("I", 2), ("I", 4), ("I", 8), ("U", 1), ("U", 2), ("U", 4), ("U", 8)}
_MAX_HEADER = 1 << 16


@dataclass
class PcdHeader:
    """The validated header of a PCD file."""

    fields: list[str]
    size: list[int]
    type: list[str]
    count: list[int]
    width: int
    height: int
    points: int
    data: str  # ascii | binary | binary_compressed
    data_offset: int  # byte offset of the data section
    viewpoint: tuple[float, ...] | None = None  # VIEWPOINT tx ty tz qw qx qy qz (the sensor pose), None if absent/unreadable

    @property
    def point_bytes(self) -> int:
        return int(sum(s * c for s, c in zip(self.size, self.count)))


def _head(path: str) -> tuple[str, int, bytes]:
    """(name for messages, file size, the first bytes) of a non-empty file; SourceError if empty."""
    where = display_path(path)
    file_size = os.path.getsize(path)
    if file_size == 0:
        raise SourceError(f"{where}: empty file")
    with open(path, "rb") as f:
        return where, file_size, f.read(_MAX_HEADER)


def read_pcd_header(path: str) -> PcdHeader:
    """Parse and validate a PCD header (and the data length); SourceError naming the problem."""
    where, file_size, head = _head(path)
    entries: dict[str, list[str]] = {}
    offset = 0
    data_offset = -1
    for raw in head.split(b"\n"):
        line_end = offset + len(raw) + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise SourceError(f"{where}: broken PCD header: non-text bytes before the DATA line") from None
        offset = line_end
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        key = key.upper()
        entries[key] = vals
        if key == "DATA":
            data_offset = line_end
            break
    if data_offset < 0:
        raise SourceError(f"{where}: broken PCD header: no DATA line")
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT", "DATA"):
        if key not in entries or not entries[key]:
            raise SourceError(f"{where}: broken PCD header: missing {key}")
    for key in ("COUNT", "POINTS", "VIEWPOINT", "VERSION"):  # optional, but a line without a value is broken
        if key in entries and not entries[key]:
            raise SourceError(f"{where}: broken PCD header: {key} has no value")
    fields = entries["FIELDS"]
    n = len(fields)
    try:
        size = [int(v) for v in entries["SIZE"]]
        count = [int(v) for v in entries.get("COUNT", ["1"] * n)]
        width = int(entries["WIDTH"][0])
        height = int(entries["HEIGHT"][0])
        points = int(entries["POINTS"][0]) if "POINTS" in entries else width * height
    except ValueError as err:
        raise SourceError(f"{where}: broken PCD header: {err}") from None
    types = [t.upper() for t in entries["TYPE"]]
    for key, vals in (("SIZE", size), ("TYPE", types), ("COUNT", count)):
        if len(vals) != n:
            raise SourceError(f"{where}: broken PCD header: {n} FIELDS but {len(vals)} {key} entries")
    for name, t, s in zip(fields, types, size):
        if (t, s) not in _PCD_TYPES:
            raise SourceError(f"{where}: broken PCD header: field {name} has unsupported TYPE {t} SIZE {s}")
    if any(c < 1 for c in count) or width < 0 or height < 0 or points < 0:
        raise SourceError(f"{where}: broken PCD header: negative or zero WIDTH/HEIGHT/POINTS/COUNT")
    if points != width * height:
        raise SourceError(f"{where}: broken PCD header: POINTS {points} != WIDTH*HEIGHT {width * height}")
    if not {"x", "y", "z"} <= set(fields):
        raise SourceError(f"{where}: broken PCD header: FIELDS {' '.join(fields)} lack x y z")
    data = entries["DATA"][0].lower()
    if data not in ("ascii", "binary", "binary_compressed"):
        raise SourceError(f"{where}: broken PCD header: unknown DATA {data!r}")
    viewpoint = None
    try:
        vp = tuple(float(v) for v in entries.get("VIEWPOINT", []))
        viewpoint = vp if len(vp) == 7 and all(np.isfinite(vp)) else None
    except ValueError:
        pass
    hdr = PcdHeader(fields, size, types, count, width, height, points, data, data_offset, viewpoint)
    if points == 0:
        raise SourceError(f"{where}: no points (POINTS 0)")
    _check_pcd_data(path, hdr, file_size)
    return hdr


def _check_pcd_data(path: str, hdr: PcdHeader, file_size: int) -> None:
    where = display_path(path)
    available = file_size - hdr.data_offset
    expected = hdr.points * hdr.point_bytes
    if hdr.data == "binary":
        if available < expected:
            raise SourceError(
                f"{where}: truncated binary PCD: expected {expected} bytes of data, found {available}"
            )
        if available - expected >= hdr.point_bytes:  # a whole point more: the header's SIZE/TYPE do not describe the data
            raise SourceError(
                f"{where}: broken binary PCD: the data holds {available} bytes, the header declares {expected} "
                f"(POINTS {hdr.points} x {hdr.point_bytes} bytes from SIZE x COUNT): wrong SIZE/TYPE (float vs double)?"
            )
    elif hdr.data == "binary_compressed":
        if available < 8:
            raise SourceError(f"{where}: truncated binary_compressed PCD: no size words after DATA")
        with open(path, "rb") as f:
            f.seek(hdr.data_offset)
            compressed, uncompressed = struct.unpack("<II", f.read(8))
        if uncompressed != expected:
            raise SourceError(
                f"{where}: broken binary_compressed PCD: uncompressed size {uncompressed} != "
                f"POINTS*point size {expected}"
            )
        if uncompressed > LZF_MAX_RATIO * compressed:
            raise SourceError(
                f"{where}: broken binary_compressed PCD: {compressed} compressed bytes cannot hold the declared "
                f"{uncompressed} bytes (LZF expands at most {LZF_MAX_RATIO}-fold; POINTS {hdr.points})"
            )
        if available - 8 < compressed:
            raise SourceError(
                f"{where}: truncated binary_compressed PCD: expected {compressed} compressed bytes, "
                f"found {available - 8}"
            )
        if available - 8 - compressed >= hdr.point_bytes:
            raise SourceError(
                f"{where}: broken binary_compressed PCD: {available - 8 - compressed} bytes follow the "
                f"{compressed} compressed bytes the header's size word declares"
            )
    else:
        lines = _count_data_lines(path, hdr.data_offset)
        if lines < hdr.points:
            raise SourceError(f"{where}: truncated ascii PCD: expected {hdr.points} point lines, found {lines}")


def _count_data_lines(path: str, offset: int) -> int:
    """Number of non-empty lines from offset on (ascii data), read in blocks."""
    n = 0
    last = b"\n"
    with open(path, "rb") as f:
        f.seek(offset)
        for block in iter(lambda: f.read(1 << 22), b""):
            n += block.count(b"\n") - block.count(b"\n\n")
            last = block[-1:]
    return n + (last != b"\n")


_PLY_TYPES = {"char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "i2", "ushort": "u2", "int16": "i2",
              "uint16": "u2", "int": "i4", "uint": "u4", "int32": "i4", "uint32": "u4", "float": "f4", "float32": "f4",
              "double": "f8", "float64": "f8"}


@dataclass
class PlyHeader:
    """The validated header of a PLY point file whose first element is `vertex` with scalar properties."""

    format: str  # ascii | binary_little_endian | binary_big_endian
    n_vertex: int
    properties: list[tuple[str, str]]  # (numpy type code, name)
    data_offset: int
    vertex_only: bool = True  # no element follows the vertices


def check_ply_header(path: str) -> PlyHeader:
    """Validate a PLY header (magic, format, a leading vertex element with x y z, data length)."""
    where, file_size, head = _head(path)
    if not head.startswith(b"ply"):
        raise SourceError(f"{where}: broken PLY header: does not start with 'ply'")
    end = head.find(b"end_header")
    if end < 0:
        raise SourceError(f"{where}: broken PLY header: no end_header line")
    data_offset = head.find(b"\n", end) + 1
    lines = head[:end].decode("ascii", "replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in lines[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format" and len(parts) >= 2:
            fmt = parts[1]
        elif parts[0] == "element" and len(parts) == 3:
            try:
                elements.append((parts[1], int(parts[2]), []))
            except ValueError:
                raise SourceError(f"{where}: broken PLY header: bad element line {line!r}") from None
        elif parts[0] == "property" and elements:
            elements[-1][2].append((parts[1], parts[-1]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise SourceError(f"{where}: broken PLY header: unknown format {fmt!r}")
    vertex = [e for e in elements if e[0] == "vertex"]
    if not vertex:
        raise SourceError(f"{where}: broken PLY header: no vertex element")
    _, n_vertex, props = vertex[0]
    if not {"x", "y", "z"} <= {p[1] for p in props}:
        raise SourceError(f"{where}: broken PLY header: vertex properties lack x y z")
    if n_vertex <= 0:
        raise SourceError(f"{where}: no points (element vertex {n_vertex})")
    if elements[0][0] != "vertex":
        raise SourceError(f"{where}: unsupported PLY layout: element {elements[0][0]!r} before the vertex element")
    bad = [t for t, _ in props if t not in _PLY_TYPES]
    if bad:
        raise SourceError(f"{where}: unsupported PLY vertex property type {bad[0]!r} (list properties on vertices?)")
    available = file_size - data_offset
    if fmt == "ascii":
        need = n_vertex * 2 * len(props)  # at least one digit and one separator per value
        if available < need:
            raise SourceError(f"{where}: truncated ascii PLY: header promises {n_vertex} vertices, "
                              f"{available} bytes of data cannot hold them")
    else:
        record = sum(int(_PLY_TYPES[t][1]) for t, _ in props)
        need = n_vertex * record
        if available < need:
            raise SourceError(f"{where}: truncated binary PLY: expected {need} bytes of vertex data, found {available}")
        if len(elements) == 1 and available - need >= record:  # nothing else may follow the vertices
            types = " ".join(t for t, _ in props)
            raise SourceError(f"{where}: broken binary PLY: {available} bytes of data, the header declares {need} "
                              f"({n_vertex} vertices of {record} bytes: {types}): wrong property types "
                              "(float vs double) or vertex count?")
    return PlyHeader(fmt, n_vertex, [(_PLY_TYPES[t], n) for t, n in props], data_offset, len(elements) == 1)


def _read_ply_xyz(path: str, hdr: PlyHeader) -> np.ndarray:
    """x y z of a validated PLY: binary through a memory map, ascii parsed strictly (every value a number)."""
    names = [n for _, n in hdr.properties]
    cols = [names.index(a) for a in "xyz"]
    if hdr.format == "ascii":
        rows = _loadtxt(path, hdr.data_offset, hdr.n_vertex, len(names), "ascii PLY", exact=hdr.vertex_only)
        return rows[:, cols]
    order = "<" if hdr.format == "binary_little_endian" else ">"
    dtype = np.dtype([(n, order + t) for t, n in hdr.properties])
    rec = np.memmap(path, dtype=dtype, mode="r", offset=hdr.data_offset, shape=(hdr.n_vertex,))
    out = np.stack([rec[a].astype(np.float64) for a in "xyz"], axis=1)
    del rec
    return out


def _loadtxt(path: str, offset: int, n_rows: int, n_cols: int, what: str, exact: bool = False) -> np.ndarray:
    """n_rows whitespace-separated numeric rows of exactly n_cols from byte offset on; SourceError otherwise.
    With `exact`, nothing but blank lines may follow them (the header's count must be the file's)."""
    where = display_path(path)
    with open(path, "rb") as f:
        f.seek(offset)
        try:
            rows = np.loadtxt(f, dtype=np.float64, max_rows=n_rows, ndmin=2)
        except ValueError as exc:
            raise SourceError(f"{where}: broken {what} data: {str(exc).splitlines()[0]}") from None
        if exact and rows.shape[0] == n_rows:
            extra = sum(1 for line in f if line.strip())
            if extra:
                raise SourceError(f"{where}: broken {what}: {extra} more data lines than the {n_rows} the header declares")
    if rows.shape[0] < n_rows:
        raise SourceError(f"{where}: truncated {what}: expected {n_rows} point lines, found {rows.shape[0]}")
    if rows.shape[1] != n_cols:
        raise SourceError(f"{where}: broken {what} data: {rows.shape[1]} values per line, the header declares {n_cols}")
    return rows


def _read_binary_pcd_xyz(path: str, hdr: PcdHeader) -> np.ndarray:
    """x y z of a validated binary PCD through a memory map: only three columns are ever read, so a
    20M-point M3ED map with 8 fields costs 480 MB here instead of Open3D's points + normals copies."""
    names, formats, offsets, off = [], [], [], 0
    for name, t, s, c in zip(hdr.fields, hdr.type, hdr.size, hdr.count):
        if name in ("x", "y", "z"):
            if c != 1:
                raise SourceError(f"{display_path(path)}: broken PCD header: field {name} has COUNT {c}")
            names.append(name)
            formats.append("<" + {"F": "f", "I": "i", "U": "u"}[t] + str(s))
            offsets.append(off)
        off += s * c
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": hdr.point_bytes})
    rec = np.memmap(path, dtype=dtype, mode="r", offset=hdr.data_offset, shape=(hdr.points,))
    out = np.empty((hdr.points, 3), dtype=np.float64)
    for a, name in enumerate("xyz"):
        out[:, a] = rec[name]
    del rec
    return out


def _read_ascii_pcd_xyz(path: str, hdr: PcdHeader) -> np.ndarray:
    """x y z of a validated ascii PCD, parsed strictly: Open3D turns text into zeros and short rows into garbage."""
    starts = np.cumsum([0] + hdr.count[:-1])
    cols = [int(starts[hdr.fields.index(a)]) for a in "xyz"]
    rows = _loadtxt(path, hdr.data_offset, hdr.points, int(sum(hdr.count)), "ascii PCD", exact=True)
    return rows[:, cols]


def _read_compressed_pcd_xyz(path: str, hdr: PcdHeader) -> np.ndarray:
    """x y z of a validated binary_compressed PCD: LZF-decoded here (bounded, checked), columns are field-major."""
    where = display_path(path)
    with open(path, "rb") as f:
        f.seek(hdr.data_offset)
        compressed, uncompressed = struct.unpack("<II", f.read(8))
        src = np.frombuffer(f.read(compressed), dtype=np.uint8)
    from allocgen.pipeline.sources.lzf import LZF_ERRORS, lzf_decode  # numba: loaded only to decode

    dst = np.empty(uncompressed, dtype=np.uint8)
    n = lzf_decode(src, dst)
    if n < 0:
        raise SourceError(f"{where}: corrupt binary_compressed PCD: LZF payload is invalid ({LZF_ERRORS[n]})")
    if n != uncompressed:
        raise SourceError(f"{where}: corrupt binary_compressed PCD: LZF payload decodes to {n} bytes, "
                          f"the header declares {uncompressed}")
    out = np.empty((hdr.points, 3), dtype=np.float64)
    start = 0
    for name, t, size, count in zip(hdr.fields, hdr.type, hdr.size, hdr.count):
        nbytes = hdr.points * size * count
        if name in ("x", "y", "z"):
            if count != 1:
                raise SourceError(f"{where}: broken PCD header: field {name} has COUNT {count}")
            col = np.frombuffer(dst, dtype="<" + {"F": "f", "I": "i", "U": "u"}[t] + str(size), count=hdr.points,
                                offset=start)
            if t == "F":
                bad = odd_nan(col)
                if bad >= 0:  # LZF has no checksum: a flipped byte in a literal run decodes to the declared size
                    raise SourceError(f"{where}: corrupt binary_compressed PCD: point {bad} field {name} is a NaN "
                                      f"with bit pattern 0x{col[bad:bad + 1].view(f'<u{size}')[0]:0{2 * size}x}, "
                                      "which no writer stores (writers store the quiet NaN): damaged data")
            out[:, "xyz".index(name)] = col
        start += nbytes
    return out


FLOAT32_QUANTUM_WARN = 0.01  # [m] float32 steps this coarse at the map's coordinates quantize it visibly


def stored_quantum(path: str, points: np.ndarray) -> str | None:
    """A warning when the file stores x y z as float32 and float32's step at the largest coordinate is at least
    FLOAT32_QUANTUM_WARN (UTM northings of 4.4e6 m: 0.5 m), with the measured quantum per axis; else None.
    Reading in float64 cannot restore digits the file never held."""
    ext = os.path.splitext(path)[1].lower()
    if ext == ".pcd":
        hdr = read_pcd_header(path)
        f32 = all((hdr.type[hdr.fields.index(a)], hdr.size[hdr.fields.index(a)]) == ("F", 4) for a in "xyz")
    elif ext == ".ply":
        hdr_ply = check_ply_header(path)
        f32 = all(t == "f4" for t, n in hdr_ply.properties if n in ("x", "y", "z"))
    else:  # LAS/LAZ store scaled integers (their quantum is the header's scale, chosen by the writer); text keeps its digits
        return None
    if not f32 or len(points) == 0:
        return None
    top = np.abs(points).max(axis=0)
    quantum = np.spacing(top.astype(np.float32)).astype(np.float64)
    if quantum.max() < FLOAT32_QUANTUM_WARN:
        return None
    axes = ", ".join(f"{a} {q:.3g} m (|{a}| up to {t:.4g})" for a, q, t in zip("xyz", quantum, top))
    return (f"{display_path(path)}: coordinates stored as float32 are quantized to {quantum.max():.3g} m (float32 "
            f"steps at these magnitudes: {axes}; >= {FLOAT32_QUANTUM_WARN:g} m): points lie on a coarse lattice; "
            "export in float64 or in a local frame")


def bounds_claim(path: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(min, max) (3,) float64 of a file's finite x y z, read cheaply (binary PCD/PLY columns through a memory map in
    blocks, LAS/LAZ from the header's bounds), or None when that needs a full parse (ascii, compressed, XYZ):
    lets the planner refuse a map smaller than a tile before any cluster starts."""
    ext = os.path.splitext(path)[1].lower()
    if ext in (".las", ".laz"):
        import laspy

        from allocgen.pipeline.sources.las import check_las_header

        check_las_header(path)
        with laspy.open(path, laz_backend=laspy.LazBackend.Lazrs) as reader:
            lo, hi = np.asarray(reader.header.mins, np.float64), np.asarray(reader.header.maxs, np.float64)
        return (lo, hi) if np.isfinite(lo).all() and np.isfinite(hi).all() and np.all(hi >= lo) else None
    if ext == ".pcd":
        hdr = read_pcd_header(path)
        if hdr.data != "binary" or any(hdr.count[hdr.fields.index(a)] != 1 for a in "xyz"):
            return None  # the reader parses (and names what is wrong with) the rest
        fmt = {n: "<" + {"F": "f", "I": "i", "U": "u"}[t] + str(sz) for n, t, sz in zip(hdr.fields, hdr.type, hdr.size)}
        offs = np.cumsum([0] + [sz * c for sz, c in zip(hdr.size, hdr.count)])[:-1]
        dtype = np.dtype({"names": list("xyz"), "formats": [fmt[a] for a in "xyz"],
                          "offsets": [int(offs[hdr.fields.index(a)]) for a in "xyz"], "itemsize": hdr.point_bytes})
        rec = np.memmap(path, dtype=dtype, mode="r", offset=hdr.data_offset, shape=(hdr.points,))
    elif ext == ".ply":
        ply = check_ply_header(path)
        if ply.format == "ascii":
            return None
        order = "<" if ply.format == "binary_little_endian" else ">"
        rec = np.memmap(path, dtype=np.dtype([(n, order + t) for t, n in ply.properties]), mode="r",
                        offset=ply.data_offset, shape=(ply.n_vertex,))
    else:
        return None
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for start in range(0, len(rec), 1 << 22):
        block = np.stack([np.asarray(rec[a][start:start + (1 << 22)], np.float64) for a in "xyz"], axis=1)
        block = block[np.isfinite(block).all(axis=1)]
        if len(block):
            lo, hi = np.minimum(lo, block.min(axis=0)), np.maximum(hi, block.max(axis=0))
    del rec
    return (lo, hi) if np.isfinite(lo).all() else None


def odd_nan(col: np.ndarray) -> int:
    """Index of the first NaN of a float column whose bits are not the quiet NaN (either sign) that writers
    store for invalid points, else -1: such a NaN is a damaged value, not a point marked invalid."""
    nan = np.isnan(col)
    if not nan.any():
        return -1
    bits = col.view(f"<u{col.dtype.itemsize}")
    quiet = np.uint32(0x7FC00000) if col.dtype.itemsize == 4 else np.uint64(0x7FF8000000000000)
    sign = np.uint32(0x80000000) if col.dtype.itemsize == 4 else np.uint64(0x8000000000000000)
    odd = nan & ((bits & ~sign) != quiet)
    return int(np.argmax(odd)) if odd.any() else -1


def read_point_file(path: str) -> np.ndarray:
    """(P,3) float64 points of a PCD/PLY/LAS/LAZ/XYZ file (non-finite rows kept; the caller filters them)."""
    where = display_path(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in POINT_EXTENSIONS:
        raise SourceError(f"{where}: unknown point-cloud extension {ext!r} (expected one of {POINT_EXTENSIONS})")
    if os.path.getsize(path) == 0:
        raise SourceError(f"{where}: empty file")
    if ext == ".pcd":
        hdr = read_pcd_header(path)
        if hdr.data == "binary":
            return _read_binary_pcd_xyz(path, hdr)
        if hdr.data == "ascii":
            return _read_ascii_pcd_xyz(path, hdr)
        return _read_compressed_pcd_xyz(path, hdr)
    if ext == ".ply":
        return _read_ply_xyz(path, check_ply_header(path))
    if ext in (".las", ".laz"):
        from allocgen.pipeline.sources.las import read_las

        return read_las(path)
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(path, format="auto", remove_nan_points=False, remove_infinite_points=False)
    pts = np.asarray(pcd.points)
    if len(pts) == 0:
        raise SourceError(f"{where}: Open3D read no points (unreadable or empty {ext[1:].upper()} data)")
    out = np.array(pts, dtype=np.float64)  # own the memory, drop normals/colors with the Open3D cloud
    del pcd, pts
    return out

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

import numba
import numpy as np

from pipeline.sources import SourceError, display_path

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
    hdr = PcdHeader(fields, size, types, count, width, height, points, data, data_offset)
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
        need = n_vertex * sum(int(_PLY_TYPES[t][1]) for t, _ in props)
        if available < need:
            raise SourceError(f"{where}: truncated binary PLY: expected {need} bytes of vertex data, found {available}")
    return PlyHeader(fmt, n_vertex, [(_PLY_TYPES[t], n) for t, n in props], data_offset)


def _read_ply_xyz(path: str, hdr: PlyHeader) -> np.ndarray:
    """x y z of a validated PLY: binary through a memory map, ascii parsed strictly (every value a number)."""
    names = [n for _, n in hdr.properties]
    cols = [names.index(a) for a in "xyz"]
    if hdr.format == "ascii":
        rows = _loadtxt(path, hdr.data_offset, hdr.n_vertex, len(names), "ascii PLY")
        return rows[:, cols]
    order = "<" if hdr.format == "binary_little_endian" else ">"
    dtype = np.dtype([(n, order + t) for t, n in hdr.properties])
    rec = np.memmap(path, dtype=dtype, mode="r", offset=hdr.data_offset, shape=(hdr.n_vertex,))
    out = np.stack([rec[a].astype(np.float64) for a in "xyz"], axis=1)
    del rec
    return out


def _loadtxt(path: str, offset: int, n_rows: int, n_cols: int, what: str) -> np.ndarray:
    """n_rows whitespace-separated numeric rows of exactly n_cols from byte offset on; SourceError otherwise."""
    where = display_path(path)
    with open(path, "rb") as f:
        f.seek(offset)
        try:
            rows = np.loadtxt(f, dtype=np.float64, max_rows=n_rows, ndmin=2)
        except ValueError as exc:
            raise SourceError(f"{where}: broken {what} data: {str(exc).splitlines()[0]}") from None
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
    rows = _loadtxt(path, hdr.data_offset, hdr.points, int(sum(hdr.count)), "ascii PCD")
    return rows[:, cols]


@numba.njit(cache=True)
def _lzf_decode(src: np.ndarray, dst: np.ndarray) -> int:
    """Decode an LZF stream into dst (its exact expected size): bytes written, or a negative error code
    (-1 input ends inside a token, -2 output would overflow, -3 back-reference before the start)."""
    ip, op = 0, 0
    n_in, n_out = src.shape[0], dst.shape[0]
    while ip < n_in:
        ctrl = np.int64(src[ip])
        ip += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            run = ctrl + 1
            if ip + run > n_in:
                return -1
            if op + run > n_out:
                return -2
            dst[op:op + run] = src[ip:ip + run]
            ip += run
            op += run
        else:  # back-reference
            length = ctrl >> 5
            if length == 7:
                if ip >= n_in:
                    return -1
                length += np.int64(src[ip])
                ip += 1
            if ip >= n_in:
                return -1
            ref = op - ((ctrl & 0x1F) << 8) - np.int64(src[ip]) - 1
            ip += 1
            length += 2
            if ref < 0:
                return -3
            if op + length > n_out:
                return -2
            for k in range(length):  # may overlap its own output: byte by byte
                dst[op + k] = dst[ref + k]
            op += length
    return op


_LZF_ERRORS = {-1: "the stream ends inside a token", -2: "it expands past the declared size",
               -3: "a back-reference points before the start"}


def _read_compressed_pcd_xyz(path: str, hdr: PcdHeader) -> np.ndarray:
    """x y z of a validated binary_compressed PCD: LZF-decoded here (bounded, checked), columns are field-major."""
    where = display_path(path)
    with open(path, "rb") as f:
        f.seek(hdr.data_offset)
        compressed, uncompressed = struct.unpack("<II", f.read(8))
        src = np.frombuffer(f.read(compressed), dtype=np.uint8)
    dst = np.empty(uncompressed, dtype=np.uint8)
    n = _lzf_decode(src, dst)
    if n < 0:
        raise SourceError(f"{where}: corrupt binary_compressed PCD: LZF payload is invalid ({_LZF_ERRORS[n]})")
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
            out[:, "xyz".index(name)] = col
        start += nbytes
    return out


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
        from pipeline.sources.las import read_las

        return read_las(path)
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(path, format="auto", remove_nan_points=False, remove_infinite_points=False)
    pts = np.asarray(pcd.points)
    if len(pts) == 0:
        raise SourceError(f"{where}: Open3D read no points (unreadable or empty {ext[1:].upper()} data)")
    out = np.array(pts, dtype=np.float64)  # own the memory, drop normals/colors with the Open3D cloud
    del pcd, pts
    return out

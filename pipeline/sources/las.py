"""LAS / LAZ point clouds (kind `pcd`, extensions .las / .laz): the usual format of airborne and survey
LiDAR (forest plots especially), read with `laspy` and its `lazrs` backend for LAZ.

Coordinates are stored as int32 counts with a per-axis scale and offset in the header; they are
applied here in float64 (a UTM northing of 4.4e6 m at 1 mm scale needs all of float64's digits).
The header's point count and data offset are claims: they are checked against the file's size
before anything is allocated, points are read in chunks (memory grows only with data that is
really there), and the number of points read must equal the count the header promises.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass

import numpy as np

from allocgen.pipeline.sources import SourceError, display_path

CHUNK_POINTS = 1_000_000
# LAZ is arithmetic-coded: even a file of identical points costs more than 1/64 byte per point.
MAX_LAZ_POINTS_PER_BYTE = 64


@dataclass
class LasHeader:
    """The size claims of a LAS public header block, checked against the file by `check_las_header`."""

    version: tuple[int, int]
    header_size: int
    data_offset: int
    n_vlrs: int
    point_format: int  # without the LAZ compression bits
    compressed: bool
    record_length: int
    n_points: int


def check_las_header(path: str) -> LasHeader:
    """Parse the LAS public header block with struct and check every size it declares against the file, before
    laspy sees it: laspy trusts them (a 400-byte file whose header declares 4e9 VLRs makes it allocate GBs)."""
    where = display_path(path)
    file_size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(375)
    if len(head) < 227 or head[:4] != b"LASF":
        raise SourceError(f"{where}: not a LAS/LAZ file (no LASF signature and 227-byte header)")
    major, minor = head[24], head[25]
    header_size, data_offset, n_vlrs = struct.unpack_from("<HII", head, 94)
    fmt, record_length, legacy_count = struct.unpack_from("<BHI", head, 104)
    if (major, minor) not in ((1, 0), (1, 1), (1, 2), (1, 3), (1, 4)):
        raise SourceError(f"{where}: broken LAS header: unknown version {major}.{minor}")
    n_points = legacy_count
    if minor >= 4 and len(head) >= 255:
        n_points = struct.unpack_from("<Q", head, 247)[0] or legacy_count
    compressed = bool(fmt & 0xC0)
    if not 227 <= header_size <= file_size:
        raise SourceError(f"{where}: broken LAS header: header size {header_size} (file {file_size} bytes)")
    if not header_size <= data_offset <= file_size:
        raise SourceError(f"{where}: broken LAS header: point data offset {data_offset} is outside the "
                          f"{file_size}-byte file (header {header_size} bytes)")
    if n_vlrs * 54 > data_offset - header_size:  # each VLR has a 54-byte header before the point data
        raise SourceError(f"{where}: broken LAS header: {n_vlrs} VLRs cannot fit in the "
                          f"{data_offset - header_size} bytes before the point data")
    if minor >= 4 and len(head) >= 247:
        evlr_start, n_evlrs = struct.unpack_from("<QI", head, 235)
        if n_evlrs and (evlr_start > file_size or n_evlrs * 60 > file_size - evlr_start):
            raise SourceError(f"{where}: broken LAS header: {n_evlrs} extended VLRs at byte {evlr_start} cannot fit "
                              f"in the {file_size}-byte file")
    if n_points <= 0:
        raise SourceError(f"{where}: no points (LAS header point count {n_points})")
    available = file_size - data_offset
    if not compressed and n_points * record_length > available:
        raise SourceError(f"{where}: truncated LAS: header promises {n_points} points of {record_length} bytes "
                          f"({n_points * record_length} bytes), the file holds {available}")
    if compressed and n_points > MAX_LAZ_POINTS_PER_BYTE * available:
        raise SourceError(f"{where}: broken LAZ header: {n_points} points cannot fit in {available} bytes "
                          "of compressed data")
    return LasHeader((major, minor), header_size, data_offset, n_vlrs, fmt & 0x3F, compressed, record_length, n_points)


def read_las(path: str) -> np.ndarray:
    """(P,3) float64 x y z of a LAS/LAZ file (scale and offset applied); SourceError naming the file otherwise."""
    import laspy
    from laspy.errors import LaspyException

    where = display_path(path)
    if os.path.getsize(path) == 0:
        raise SourceError(f"{where}: empty file")
    claims = check_las_header(path)
    parts: list[np.ndarray] = []
    read = 0
    try:
        with laspy.open(path, laz_backend=laspy.LazBackend.Lazrs) as reader:
            hdr = reader.header
            n = int(hdr.point_count)
            if n != claims.n_points:
                raise SourceError(f"{where}: broken LAS header: point counts disagree ({n} vs {claims.n_points})")
            scales = np.asarray(hdr.scales, dtype=np.float64)
            offsets = np.asarray(hdr.offsets, dtype=np.float64)
            if not (np.isfinite(scales).all() and np.isfinite(offsets).all() and np.all(scales != 0)):
                raise SourceError(f"{where}: broken LAS header: scale {scales.tolist()} / offset {offsets.tolist()}")
            for chunk in reader.chunk_iterator(CHUNK_POINTS):
                m = len(chunk)
                if m == 0:
                    break
                if read + m > n:
                    raise SourceError(f"{where}: LAS holds more points than the {n} its header promises")
                xyz = np.empty((m, 3), dtype=np.float64)
                for a, name in enumerate("XYZ"):  # raw int32 counts, scaled in float64
                    xyz[:, a] = np.asarray(chunk[name], dtype=np.float64) * scales[a] + offsets[a]
                parts.append(xyz)
                read += m
    except SourceError:
        raise
    except (LaspyException, ValueError, OSError, EOFError, KeyError, IndexError, RuntimeError) as err:
        text = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise SourceError(f"{where}: unreadable LAS/LAZ: {text}") from None
    if read != n:
        raise SourceError(f"{where}: truncated LAS/LAZ: header promises {n} points, the file holds {read}")
    return parts[0] if len(parts) == 1 else np.concatenate(parts)

"""Sensor trajectories for `pcd` sources (`options.poses: FILE`), in the map's frame, and a PCD's VIEWPOINT.

Formats, told apart by content:
- TUM (`t tx ty tz qx qy qz qw`, 8 numbers a line, `#` comments): the sensor position is (tx, ty, tz);
- KITTI odometry poses (12 numbers a line: the row-major 3x4 [R | t] of each frame in the first frame):
  the sensor position is t (the 4th, 8th and 12th number);
- an HDF5 file (M3ED's `<seq>_pose_gt.h5`, `Ln_T_L0`): read by `pipeline.sources.m3ed.read_positions`.

Every line must parse (a bad line is refused with its number), each pose must be a rigid transform (unit
quaternion, orthonormal rotation), and the file is size-checked before it is read.
"""

from __future__ import annotations

import os

import numpy as np

from allocgen.pipeline.sources import SourceError, check_regular_file, display_path

MAX_TRAJECTORY_BYTES = 1 << 31  # 2 GiB of text: tens of millions of poses
MAX_POSES = 10_000_000


def read_trajectory(path: str) -> tuple[np.ndarray, str]:
    """((N,3) float64 sensor positions in trajectory order, format name) of a TUM, KITTI or M3ED pose file."""
    where = display_path(path)
    if not os.path.exists(path):
        raise SourceError(f"{where}: pose file not found (options.poses)")
    check_regular_file(path)
    size = os.path.getsize(path)
    if size == 0:
        raise SourceError(f"{where}: empty pose file (options.poses)")
    with open(path, "rb") as f:
        magic = f.read(8)
    if magic == b"\x89HDF\r\n\x1a\n":
        from allocgen.pipeline.sources.m3ed import read_positions

        return read_positions(path), "m3ed pose_gt.h5"
    if size > MAX_TRAJECTORY_BYTES:
        raise SourceError(f"{where}: pose file of {size} bytes is larger than {MAX_TRAJECTORY_BYTES} (options.poses)")
    rows: list[list[float]] = []
    width = 0
    with open(path, "rb") as f:
        for number, raw in enumerate(f, 1):
            line = raw.split(b"#", 1)[0].strip()
            if not line:
                continue
            try:
                vals = [float(v) for v in line.replace(b",", b" ").split()]
            except ValueError:
                raise SourceError(f"{where}:{number}: not a line of numbers (TUM: t tx ty tz qx qy qz qw; "
                                  "KITTI: 12 numbers of a 3x4 pose)") from None
            if width == 0:
                width = len(vals)
                if width not in (8, 12):
                    raise SourceError(f"{where}:{number}: {width} numbers a line: neither TUM (8) nor KITTI (12)")
            if len(vals) != width:
                raise SourceError(f"{where}:{number}: {len(vals)} numbers, the lines before have {width}")
            rows.append(vals)
            if len(rows) > MAX_POSES:
                raise SourceError(f"{where}: more than {MAX_POSES} poses")
    if not rows:
        raise SourceError(f"{where}: no poses (only comments or blank lines)")
    arr = np.asarray(rows, dtype=np.float64)
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise SourceError(f"{where}: pose {int(np.argmax(bad))} has NaN/inf values")
    if width == 8:
        q = np.linalg.norm(arr[:, 4:8], axis=1)
        off = np.abs(q - 1.0)
        if off.max() > 1e-2:
            i = int(np.argmax(off))
            raise SourceError(f"{where}: pose {i}: quaternion norm {q[i]:.4g}, not a rotation (TUM: qx qy qz qw)")
        return arr[:, 1:4].copy(), "TUM"
    R = arr.reshape(-1, 3, 4)[:, :, :3]
    ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    if ortho.max() > 1e-3:
        i = int(np.argmax(ortho))
        raise SourceError(f"{where}: pose {i}: |R^T R - I| = {ortho[i]:.3g}, not a rigid transform (KITTI 3x4)")
    return arr[:, [3, 7, 11]].copy(), "KITTI"


IDENTITY_VIEWPOINT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)


def viewpoint_position(viewpoint: tuple[float, ...] | None, where: str) -> np.ndarray:
    """(1,3) sensor position of a PCD VIEWPOINT (tx ty tz qw qx qy qz); SourceError when it is missing or broken."""
    if viewpoint is None:
        raise SourceError(f"{where}: options.viewpoint: header, but the PCD has no readable VIEWPOINT "
                          "(tx ty tz qw qx qy qz)")
    q = float(np.linalg.norm(viewpoint[3:]))
    if abs(q - 1.0) > 1e-2:
        raise SourceError(f"{where}: VIEWPOINT quaternion norm {q:.4g}, not a rotation")
    return np.asarray(viewpoint[:3], dtype=np.float64).reshape(1, 3)

"""M3ED sequences as published (kind `m3ed`): `path` is the sequence folder `processed/<seq>/`.

- Map: `<seq>/<seq>.pcd` (the name M3ED's download tool and site use) or `<seq>/<seq>_global.pcd`
  (the name its build system writes); `<seq>.pcd` wins when both exist. Binary PCD, x y z plus extra
  fields (read by `pipeline.sources.pointcloud`). A path naming the .pcd file itself also works.
- Poses (optional, `options.poses`, default true): `<seq>/<seq>_pose_gt.h5`, FasterLIO ground truth.
  `Ln_T_L0` (N,4,4) float64 takes the first LiDAR frame L0 (the map frame) to LiDAR frame n, so the
  sensor position of pose n is the translation of inv(Ln_T_L0[n]); `ts` (N,) float64 when present
  must match. The file's shapes and dtypes are claims: checked before anything is read, then every
  matrix must be finite, invertible and rigid (rotation part orthonormal).
- `<seq>_data.h5`, `<seq>_depth_gt.h5` and `local_scans/` are not read (nor hashed).
- Environment from the sequence name (`*_forest_*` forest, `*_urban_*` urban, `*_indoor_*` indoor,
  `*_outdoor_*` other) unless `environment:` is set.
"""

from __future__ import annotations

import os

import numpy as np

from allocgen.pipeline.sources import MAX_SOURCE_BYTES, SourceError, check_regular_file, display_path

MAX_POSES = 10_000_000  # a claim larger than this is not a pose file (160 bytes per pose)


def sequence_files(path: str, poses: bool = True) -> tuple[str, str, str | None]:
    """(sequence name, map file, pose file or None) of an M3ED sequence folder (or its map file); with `poses`, a
    pose file that exists but is unusable (a FIFO, a device, unreadable, a dangling link) is a SourceError."""
    if os.path.isfile(path):
        folder, base = os.path.split(path)
        seq = base[: -len("_global.pcd")] if base.endswith("_global.pcd") else os.path.splitext(base)[0]
        map_path = path
    else:
        folder = path
        seq = os.path.basename(os.path.normpath(path))
        names = (f"{seq}.pcd", f"{seq}_global.pcd")
        found = [os.path.join(folder, n) for n in names if os.path.isfile(os.path.join(folder, n))]
        if not found:
            raise SourceError(f"{display_path(folder)}: no M3ED map: expected {names[0]} or {names[1]} in the "
                              "sequence folder (M3ED's processed files)")
        map_path = found[0]
    pose = os.path.join(folder, f"{seq}_pose_gt.h5")
    if not poses or not os.path.lexists(pose):
        return seq, map_path, None
    try:  # present but unusable is an error, never "no poses": the build would silently lose its ray casting
        check_regular_file(pose)
        if not os.access(pose, os.R_OK):
            raise SourceError(f"{display_path(pose)}: not readable (permissions)")
    except (FileNotFoundError, SourceError) as exc:
        why = f"{display_path(pose)}: a symlink to a file that does not exist" if isinstance(exc, FileNotFoundError) else exc
        raise SourceError(f"{why} (the sequence's pose file; set options.poses: false to build without poses)") from None
    return seq, map_path, pose


def read_positions(path: str) -> np.ndarray:
    """(N,3) float64 sensor positions (map frame L0) of an M3ED `_pose_gt.h5`; SourceError naming the
    file and dataset on anything unexpected."""
    import h5py

    where = display_path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise SourceError(f"{where}: not a readable HDF5 file ({str(exc).splitlines()[0]})") from None
    with f:
        mats = _checked_dataset(f, "Ln_T_L0", where, tail=(4, 4))
        n = mats.shape[0]
        if "ts" in f:
            ts = _checked_dataset(f, "ts", where, tail=())
            if ts.shape[0] != n:
                raise SourceError(f"{where}: dataset ts has {ts.shape[0]} rows, Ln_T_L0 has {n}")
            ts = ts[()]
            if not np.isfinite(ts).all():
                raise SourceError(f"{where}: dataset ts: non-finite time at row {int(np.argmin(np.isfinite(ts)))}")
        T = np.asarray(mats[()], dtype=np.float64)
    bad = ~np.isfinite(T).all(axis=(1, 2))
    if bad.any():
        raise SourceError(f"{where}: dataset Ln_T_L0: matrix {int(np.argmax(bad))} has NaN/inf entries ({int(bad.sum())} of {n})")
    R = T[:, :3, :3]
    det = np.linalg.det(R)
    ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    bottom = np.abs(T[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    bad = (np.abs(det) < 1e-6) | (ortho > 1e-3) | (bottom > 1e-6)
    if bad.any():
        i = int(np.argmax(bad))
        raise SourceError(f"{where}: dataset Ln_T_L0: matrix {i} is singular or not a rigid transform "
                          f"(det of rotation {det[i]:.3g}, |R^T R - I| {ortho[i]:.3g}, last row {T[i, 3].tolist()})")
    # inv([R t; 0 1]) = [R^T, -R^T t]: the sensor (L_n origin) in L0
    return -np.einsum("nji,nj->ni", R, T[:, :3, 3])


def _checked_dataset(f, name: str, where: str, tail: tuple[int, ...]):
    """The dataset `name` after checking, without reading it, that it is a float dataset in this file of
    shape (N, *tail) with 1 <= N <= MAX_POSES."""
    import h5py

    link = f.get(name, getlink=True)
    if link is None:
        raise SourceError(f"{where}: no dataset {name} (an M3ED _pose_gt.h5 has Ln_T_L0 and ts)")
    if isinstance(link, h5py.ExternalLink):
        raise SourceError(f"{where}: dataset {name} is a link to another file ({link.filename}); refused")
    ds = f.get(name)
    if not isinstance(ds, h5py.Dataset):
        raise SourceError(f"{where}: {name} is not a dataset")
    if ds.is_virtual or ds.external:
        raise SourceError(f"{where}: dataset {name} stores its data outside the file; refused")
    if ds.dtype.kind != "f":
        raise SourceError(f"{where}: dataset {name} has dtype {ds.dtype}, expected float64")
    shape = ds.shape or ()
    if len(shape) != 1 + len(tail) or tuple(shape[1:]) != tail:
        want = "(N, " + ", ".join(map(str, tail)) + ")" if tail else "(N,)"
        raise SourceError(f"{where}: dataset {name} has shape {shape}, expected {want}")
    if not 1 <= shape[0] <= MAX_POSES:
        raise SourceError(f"{where}: dataset {name} has {shape[0]} rows, expected 1 to {MAX_POSES}")
    return ds


def read_m3ed(path: str, options: dict) -> tuple[np.ndarray, np.ndarray | None, list[str]]:
    """(points (P,3) float64, sensor positions (N,3) or None, the files read) of an M3ED sequence."""
    from allocgen.pipeline.sources.pointcloud import read_point_file

    _, map_path, pose_path = sequence_files(path, bool(options.get("poses", True)))
    limit = options.get("max_bytes", MAX_SOURCE_BYTES)
    check_regular_file(map_path, limit)
    if pose_path is not None:
        check_regular_file(pose_path, limit)
    points = read_point_file(map_path)
    files = [map_path]
    positions = None
    if pose_path is not None and options.get("poses", True):
        positions = read_positions(pose_path)
        files.append(pose_path)
    return points, positions, files

"""Meshes (kind `mesh`): anything trimesh loads (OBJ, STL, PLY, GLB/GLTF, OFF, ...), flattened to
one triangle mesh and surface-sampled into a point map, deterministically.

Options (SourceConfig.options):
- `density` (float, default 100 points per m^2 of surface): sampling density (100/m^2 is about one
  point per 0.1 m cell face).
- `max_points` (int, default 20000000): cap on the sample count (density is lowered to fit).
- `seed` (int, default 0): sampling seed, so the map is a pure function of the file and options.
- `scale` (float, default 1.0): multiply vertex coordinates (e.g. 0.01 for centimetre models).
- `up_axis` ("z" | "y", default "z"): "y" rotates y-up models (the glTF convention) to z-up.
- `voxel`: shared, see `pipeline.sources`.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from allocgen.pipeline.sources import SourceError, display_path


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points area-weighted uniformly on the triangles (own sampler: deterministic for a given rng)."""
    tri = vertices[faces]  # (F,3,3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    cdf = np.cumsum(area)
    pick = np.searchsorted(cdf, rng.uniform(0, cdf[-1], n), side="right")
    pick = np.minimum(pick, len(faces) - 1)
    u, v = rng.uniform(size=(2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def check_obj_order(path: str) -> None:
    """SourceError for an OBJ face that names a vertex not defined before it (trimesh loads such files
    silently, with faces on the wrong vertices): OBJ indices count the `v` lines read so far, from 1."""
    where = display_path(path)
    n_vertices = 0
    with open(path, "rb") as f:
        for lineno, line in enumerate(f, 1):
            if line.startswith(b"v ") or line.startswith(b"v\t"):
                n_vertices += 1
            elif line.startswith(b"f ") or line.startswith(b"f\t"):
                for token in line.split()[1:]:
                    head = token.split(b"/", 1)[0]
                    try:
                        k = int(head)
                    except ValueError:
                        raise SourceError(f"{where}: line {lineno}: face index {head.decode('latin-1')!r} "
                                          "is not a number") from None
                    if k == 0 or k > n_vertices or -k > n_vertices:
                        raise SourceError(f"{where}: line {lineno}: face refers to vertex {k}, but only "
                                          f"{n_vertices} vertices are defined before it")


def read_mesh(path: str, options: dict[str, Any]) -> np.ndarray:
    """(P,3) float64 surface samples of a mesh file; SourceError for unreadable files or no faces."""
    import trimesh

    where = display_path(path)
    if os.path.getsize(path) == 0:
        raise SourceError(f"{where}: empty file")
    if path.lower().endswith(".obj"):
        check_obj_order(path)
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as err:  # trimesh raises many types (ValueError, KeyError, struct.error, ...)
        text = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise SourceError(f"{where}: trimesh cannot load the mesh: {text}") from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    if len(faces) == 0:
        raise SourceError(f"{where}: mesh has no faces ({len(vertices)} vertices)")
    if not np.isfinite(vertices).all():
        raise SourceError(f"{where}: mesh has NaN/inf vertex coordinates")
    vertices = vertices * float(options.get("scale", 1.0))
    up = str(options.get("up_axis", "z")).lower()
    if up == "y":
        vertices = vertices[:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])  # (x, y, z)_yup -> (x, -z, y)
    elif up != "z":
        raise SourceError(f"{where}: options.up_axis must be 'z' or 'y', not {up!r}")
    tri = vertices[faces]
    area = float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())
    if area <= 0:
        raise SourceError(f"{where}: mesh has zero surface area")
    n = int(min(round(area * float(options.get("density", 100.0))), int(options.get("max_points", 20_000_000))))
    return sample_surface(vertices, faces, max(n, 1), np.random.default_rng(int(options.get("seed", 0))))

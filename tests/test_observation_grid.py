"""Observed space once per map (`pipeline.observed.build_observation_grid`): the same cells as the per-tile rule
wherever a window has every ray that reaches it, tiles on the map's lattice, and the workers' cache of it
(content-addressed, rebuilt when damaged, whole under concurrent writers)."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import make_fixtures as fx
from allocgen.pipeline import observed as obs
from allocgen.pipeline import tiles
from allocgen.pipeline.config import SourceConfig, TileConfig, Workflow
from allocgen.pipeline.sources import load_source, source_content_hash
from allocgen.pipeline.worker import OBSERVATION_SUFFIX, attach_observation
from allocgen.storage.arraycache import load_arrays, save_arrays

RES = 0.1
OPTS = obs.RayOptions(max_range=25.0)


def _scene(seed: int, half: float = 5.5, n: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """(returns (N,3) float32, sensor positions (T,3)): a ground, pillars and a low ceiling patch seen from a
    flight through them, all within `half` m in x and y (map frame, away from the origin)."""
    rng = np.random.default_rng(seed)
    ground = np.column_stack([rng.uniform(-half, half, (n, 2)), rng.normal(0.0, 0.02, n)])
    pillars = []
    for c in rng.uniform(-half + 1, half - 1, (6, 2)):
        a = rng.uniform(0, 2 * np.pi, 400)
        pillars.append(np.column_stack([c[0] + 0.3 * np.cos(a), c[1] + 0.3 * np.sin(a), rng.uniform(0, 2.8, 400)]))
    roof = np.column_stack([rng.uniform(-2, 2, (800, 2)), np.full(800, 2.9)])
    returns = np.concatenate([ground, *pillars, roof]) + np.array([103.27, -41.6, 7.0])
    t = np.linspace(0, 1, 25)
    positions = np.column_stack([-half + 1 + (2 * half - 2) * t, np.sin(5 * t), 1.5 + 0.3 * t]) + np.array([103.27, -41.6, 7.0])
    return returns.astype(np.float32), positions


def _per_attempt(returns: np.ndarray, positions: np.ndarray, origin: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Today's per-tile rule at a tile origin: the returns within RAY_WINDOW shoot rays, in the tile frame."""
    near = returns.astype(np.float64) - origin
    w = obs.RAY_WINDOW
    near = near[np.all(np.abs(near) <= size / 2 + w, axis=1)]
    return obs.observed_from_rays(near, positions - origin, size, RES, OPTS)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_map_grid_is_the_per_tile_result_on_a_window_with_every_ray(seed):
    """A window holding the whole scene (every return within RAY_WINDOW, every occluder inside it): the slice of
    the map grid is the per-tile result cell for cell, also for a window cut by the map's box."""
    returns, positions = _scene(seed)
    grid = obs.build_observation_grid(returns, positions, RES, OPTS)
    centre = returns.astype(np.float64).mean(axis=0)
    for size in (np.array([12.5, 12.5, 5.0]), np.array([14.0, 13.0, 7.3])):
        origin = obs.snap_origin(centre + [0.013, -0.04, 0.2], size, RES)
        ref = _per_attempt(returns, positions, origin, size)
        assert ref.sum() > 0.05 * ref.size  # the rays carve a good part of the box
        got = grid.window(obs.tile_corner(origin, size, RES), ref.shape)
        np.testing.assert_array_equal(got, ref)


def test_where_the_window_lacks_rays_the_map_grid_differs_only_by_them():
    """The two documented differences, one each: a return beyond RAY_WINDOW whose ray crosses the tile marks
    its cells in the map grid only; an occluder outside the box blocks a ray in the map grid only."""
    size = np.array([4.0, 4.0, 2.0])
    origin = obs.snap_origin(np.array([10.0, 10.0, 1.0]), size, RES)
    wall = np.array([origin + [-8.0, y, z] for y in np.arange(-1, 2, 0.05) for z in np.arange(-0.5, 0.5, 0.05)])
    far = origin + [6.5, 0.05, 0.05]  # beyond the tile and its ray window, seen from inside the tile
    inside = origin + [1.5, 1.55, 0.05]  # seen from inside the tile and from behind the wall
    returns = np.concatenate([wall, [far, inside]]).astype(np.float32)
    positions = np.array([origin + [-1.0, 0.05, 0.05], origin + [-11.0, 1.55, 0.05]])
    opts = obs.RayOptions(max_range=25.0, rays_per_return=2)
    grid = obs.build_observation_grid(returns, positions, RES, opts)
    ref = _per_attempt(returns, positions, origin, size)
    got = grid.window(obs.tile_corner(origin, size, RES), ref.shape)
    lo = -obs.grid_shape(size, RES) * RES / 2

    def cell(x: float, y: float, z: float) -> tuple[int, ...]:
        return tuple(int(np.floor((v - lo[a]) / RES)) for a, v in enumerate((x, y, z)))

    i0, j, k = cell(-1.0, 0.05, 0.05)
    assert got[i0:, j, k].all() and not ref[i0 + 5:, j, k].any()  # the ray to the far return: map grid only
    i1, j1, _ = cell(-1.8, 1.55, 0.05)
    assert ref[: i1 + 1, j1, k].all() and not got[: i1 + 1, j1, k].any()  # the ray through the wall: per tile only


def test_tiles_of_scanned_maps_sit_on_the_map_lattice_and_slice_the_grid():
    """With poses, every crop origin puts the tile grid's cells on the map lattice, and the tile's observed grid
    is the map grid's window there."""
    returns, positions = _scene(3, half=9.0, n=20000)
    tc = TileConfig()
    index = tiles.CropIndex.build(returns, 12.5 / 4)
    index.positions = positions
    index.ray_options = OPTS
    size = np.asarray(tc.size)
    for c in positions[::6, :2] + 0.37:
        _, origin = tiles.crop(index, c, tc, {})
        corner = (origin + (-obs.grid_shape(size, RES) * RES / 2)) / RES
        np.testing.assert_allclose(corner, np.round(corner), atol=1e-6)
        seen = tiles.tile_observed(index, origin, tc, SourceConfig(kind="m3ed", name="s", path="x"))
        np.testing.assert_array_equal(seen, index.observation.window(obs.tile_corner(origin, size, RES), seen.shape))


# ---- the workers' cache ----------------------------------------------------------------------------------------
def _write_sequence(root: Path, seq: str, returns: np.ndarray, positions: np.ndarray) -> Path:
    folder = root / seq
    folder.mkdir(parents=True, exist_ok=True)
    fx.write_pcd(str(folder / f"{seq}.pcd"), fx._m3ed_attributes(returns, np.random.default_rng(0)), "binary")
    mats = np.tile(np.eye(4), (len(positions), 1, 1))
    mats[:, :3, 3] = -positions  # Ln_T_L0 with identity rotation: the sensor sits at -translation
    with h5py.File(folder / f"{seq}_pose_gt.h5", "w") as f:
        f["Ln_T_L0"] = mats
        f["Cn_T_C0"] = mats
        f["ts"] = np.arange(len(mats), dtype=np.float64)
    return folder


@pytest.fixture()
def sequence(tmp_path):
    returns, positions = _scene(4, half=8.0, n=12000)
    folder = _write_sequence(tmp_path / "maps", "falcon_forest_cache", returns - returns.mean(axis=0), positions - returns.mean(axis=0))
    return folder


def _attach(folder: Path, dataset: Path):
    src = SourceConfig(kind="m3ed", name="s", path=str(folder), n_tiles=1, options={"max_range": 25})
    cloud = load_source(src, "/")
    wf = Workflow(name="w", seed=1, sources=(src,))
    attach_observation(cloud, wf, src, source_content_hash(src, "/"), dataset)
    return cloud._index.observation, src


def _entries(dataset: Path) -> list[Path]:
    return sorted((dataset / "observed").glob(f"*{OBSERVATION_SUFFIX}"))


def _same(a: obs.ObservationGrid, b: obs.ObservationGrid) -> bool:
    return a.resolution == b.resolution and np.array_equal(a.base, b.base) and np.array_equal(a.table, b.table) \
        and np.array_equal(a.bits, b.bits)


def test_the_cache_is_read_back_and_a_changed_map_or_pose_file_is_a_new_entry(sequence, tmp_path):
    dataset = tmp_path / "cache"
    built, _ = _attach(sequence, dataset)
    (entry,) = _entries(dataset)
    again, _ = _attach(sequence, dataset)  # a fresh load: read from the entry
    assert _same(built, again) and _entries(dataset) == [entry]
    pose = sequence / f"{sequence.name}_pose_gt.h5"
    with h5py.File(pose, "r+") as f:
        mats = f["Ln_T_L0"][()]
        mats[:, 2, 3] -= 0.5  # the flight half a metre higher
        f["Ln_T_L0"][...] = mats
    moved, _ = _attach(sequence, dataset)
    assert len(_entries(dataset)) == 2 and not _same(moved, built)
    pcd = sequence / f"{sequence.name}.pcd"
    data = bytearray(pcd.read_bytes())
    data[-12:] = np.array([1.0, 2.0, 0.5], "<f4").tobytes()  # one point moved
    pcd.write_bytes(bytes(data))
    _attach(sequence, dataset)
    assert len(_entries(dataset)) == 3


def test_a_cache_folder_others_can_write_is_not_used(sequence, tmp_path, caplog):
    """An entry in a folder writable by others could be planted: the cache is off (computed, nothing read)."""
    root = tmp_path / "cache"
    built, _ = _attach(sequence, root)
    (entry,) = _entries(root)
    entry.write_bytes(b"planted")
    (root / "observed").chmod(0o777)
    with caplog.at_level(logging.WARNING, logger="allocgen.worker"):
        again, _ = _attach(sequence, root)
    assert _same(again, built) and "not a private folder" in caplog.text and entry.read_bytes() == b"planted"


@pytest.mark.parametrize("damage", ["flip", "truncate", "garbage", "symlink", "crafted"])
def test_a_damaged_cache_entry_is_rebuilt_never_trusted(sequence, tmp_path, damage, caplog):
    """Damage a checksum catches, and a whole entry under the right key whose arrays describe no grid (a
    block outside the table): both rebuilt, never used, and the shard is built."""
    dataset = tmp_path / "cache"
    built, _ = _attach(sequence, dataset)
    (entry,) = _entries(dataset)
    data = bytearray(entry.read_bytes())
    if damage == "crafted":
        key = entry.name[: -len(OBSERVATION_SUFFIX)]
        arrays = load_arrays(entry, key, obs.ObservationGrid.ARRAYS)
        arrays["blocks"] = arrays["blocks"].copy()
        arrays["blocks"][0] = -1
        save_arrays(entry, key, arrays)
    elif damage == "flip":
        data[-100] ^= 0xFF  # one observed bit flipped deep in the payload
        entry.write_bytes(bytes(data))
    elif damage == "truncate":
        entry.write_bytes(bytes(data[: len(data) // 2]))
    elif damage == "garbage":
        entry.write_bytes(b"\0" * 64)
    else:
        other = tmp_path / "elsewhere"
        other.write_bytes(bytes(data))
        entry.unlink()
        entry.symlink_to(other)
    with caplog.at_level(logging.WARNING, logger="allocgen.worker"):
        rebuilt, _ = _attach(sequence, dataset)
    assert _same(rebuilt, built)
    assert "rebuilding" in caplog.text
    assert not entry.is_symlink()
    key = entry.name[: -len(OBSERVATION_SUFFIX)]
    stored = obs.ObservationGrid.from_arrays(load_arrays(entry, key, obs.ObservationGrid.ARRAYS))
    assert _same(stored, built)


_RACE = """
import sys
from pathlib import Path
sys.path[:0] = [{tests!r}, {tests!r} + "/fixtures"]
from test_observation_grid import _attach
_attach(Path({folder!r}), Path({dataset!r}))
"""


def test_two_workers_building_the_same_grid_at_once_leave_a_valid_entry(sequence, tmp_path):
    dataset = tmp_path / "cache"
    code = _RACE.format(tests=str(Path(__file__).parent), folder=str(sequence), dataset=str(dataset))
    procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(2)]
    assert [p.wait(timeout=300) for p in procs] == [0, 0]
    (entry,) = _entries(dataset)
    assert not [p for p in entry.parent.iterdir() if p != entry]  # no temporary file left
    key = entry.name[: -len(OBSERVATION_SUFFIX)]
    stored = obs.ObservationGrid.from_arrays(load_arrays(entry, key, obs.ObservationGrid.ARRAYS))
    fresh, _ = _attach(sequence, tmp_path / "other")
    assert _same(stored, fresh)

"""Map sources: every format loads the points that were written, bags are put in the map frame,
bad input gives a one-line SourceError naming the file."""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

import make_fixtures as fx
from allocgen.pipeline.config import SourceConfig
from allocgen.pipeline.sources import SourceError, infer_environment, load_source, source_content_hash

N_POINTS = 120_000


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    return fx.write_all(str(tmp_path_factory.mktemp("maps")), N_POINTS)


def _small_truth() -> np.ndarray:
    pts = fx.forest_points(N_POINTS, 0).astype(np.float32)
    return pts[:: max(1, len(pts) // 200_000)].astype(np.float64)


def _same_set(a: np.ndarray, b: np.ndarray, tol: float) -> None:
    assert len(a) == len(b)
    d, _ = cKDTree(b).query(a)
    assert d.max() < tol


def _world(cloud) -> np.ndarray:
    """Map-frame float64 coordinates of a loaded cloud (its float32 points are relative to its offset)."""
    return cloud.points.astype(np.float64) + getattr(cloud, "offset", np.zeros(3))


def _load(kind: str, path: str, **options) -> object:
    return load_source(SourceConfig(kind=kind, name="s", path=path, options=options), "/")


@pytest.mark.parametrize("key", ["ascii", "compressed", "ply", "xyz"])
def test_point_formats_load_the_written_points(files, key):
    cloud = _load("pcd", files[key], voxel=0)
    assert cloud.points.dtype == np.float32 and cloud.points.shape[1] == 3
    _same_set(_world(cloud), _small_truth(), 1e-4)


def test_m3ed_binary_pcd_with_extra_fields(files):
    cloud = _load("pcd", files["dense_pcd"], voxel=0)
    truth = fx.forest_points(N_POINTS, 0).astype(np.float32).astype(np.float64)
    assert np.abs(_world(cloud) - truth).max() < 1e-5  # extra fields must not shift x y z
    assert cloud.environment == "forest"
    with open(files["dense_pcd"], "rb") as f:
        assert cloud.content_hash == hashlib.sha256(f.read()).hexdigest()


def test_map_voxel_downsampling_keeps_one_point_per_voxel(files):
    cloud = _load("pcd", files["dense_pcd"], voxel=0.2)
    assert 1000 < len(cloud.points) < N_POINTS
    full = fx.forest_points(N_POINTS, 0)
    d, _ = cKDTree(full).query(_world(cloud))
    assert d.max() < 0.2 * np.sqrt(3)  # voxel means stay inside their voxel


@pytest.mark.parametrize("fmt", ["bag_ros1", "bag_sqlite3", "bag_mcap"])
def test_bags_accumulate_clouds_in_map_frame(files, fmt):
    truth = np.concatenate([s[1] for s in fx.bag_scans()])
    cloud = _load("rosbag", files[fmt], topic="/points", pose_topic="/odom", voxel=0)
    # poses are at other times than the scans: only correct interpolation lands on the truth
    assert cloud.points.shape == truth.shape
    assert np.abs(_world(cloud) - truth).max() < 1e-3
    nearest = _load("rosbag", files[fmt], topic="/points", pose_topic="/odom", voxel=0, interpolate=False)
    assert np.abs(_world(nearest) - truth).max() > 0.05  # the test can tell interpolation from nearest


@pytest.mark.parametrize("pose", ["pose", "tf"])
def test_bag_pose_stamped_and_tf(tmp_path, pose):
    path = str(tmp_path / f"{pose}.bag")
    truth = fx.write_bag(path, "ros1", pose=pose, n_scans=3, per_scan=500)
    opts = {"pose_topic": "/pose"} if pose == "pose" else {}
    cloud = _load("rosbag", path, voxel=0, **opts)
    assert np.abs(_world(cloud) - truth).max() < 1e-3


def test_registered_bag_uses_clouds_as_is(files):
    sensor = np.concatenate([s[2] for s in fx.bag_scans()])
    cloud = _load("rosbag", files["bag_mcap"], registered=True, voxel=0)
    assert np.abs(_world(cloud) - sensor).max() < 1e-4


@pytest.mark.parametrize("ext", ["obj", "stl"])
def test_mesh_sampling_on_surface_and_deterministic(files, ext):
    import open3d as o3d

    a = _load("mesh", files[f"mesh_{ext}"], density=20, voxel=0)
    b = _load("mesh", files[f"mesh_{ext}"], density=20, voxel=0)
    np.testing.assert_array_equal(a.points, b.points)
    mesh = fx.fixture_mesh()
    assert abs(len(a.points) - 20 * mesh.area) < 2
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32))
    dist = scene.compute_distance(o3d.core.Tensor(_world(a)[::20].astype(np.float32))).numpy()
    assert np.median(dist) < 1e-5 and dist.max() < 0.02  # embree's float32 query is loose on 30 m triangles
    far = _world(a)[::20].astype(np.float32) + np.float32([0, 0, 0.3])  # the check can fail: points off the surface
    assert (scene.compute_distance(o3d.core.Tensor(far)).numpy() > 0.05).mean() > 0.5
    c = _load("mesh", files[f"mesh_{ext}"], density=20, voxel=0, seed=1)
    assert not np.array_equal(a.points, c.points)


def test_environment_inference():
    cfg = lambda path, env=None, kind="pcd": SourceConfig(kind=kind, name="s", path=path, environment=env)  # noqa: E731
    assert infer_environment(cfg("maps/falcon_forest_into_forest_global.pcd")) == "forest"
    assert infer_environment(cfg("car_urban_day_horse_global.pcd")) == "urban"
    assert infer_environment(cfg("falcon_indoor_flight_1_global.pcd")) == "indoor"
    assert infer_environment(cfg("spot_outdoor_day_srt_global.pcd")) == "other"
    assert infer_environment(cfg("scan.pcd")) == "other"
    assert infer_environment(cfg("falcon_forest_a.pcd", env="urban")) == "urban"
    assert infer_environment(cfg(None, kind="random")) == "sim"
    with pytest.raises(SourceError):
        infer_environment(cfg("x.pcd", env="moon"))


def test_content_hash(files, tmp_path):
    cfg = SourceConfig(kind="pcd", name="s", path=os.path.basename(files["xyz"]))
    base = os.path.dirname(files["xyz"])
    with open(files["xyz"], "rb") as f:
        assert source_content_hash(cfg, base) == hashlib.sha256(f.read()).hexdigest()
    bag = SourceConfig(kind="rosbag", name="b", path=files["bag_sqlite3"])
    h1 = source_content_hash(bag, "/")
    assert len(h1) == 64 and h1 != source_content_hash(SourceConfig(kind="rosbag", name="b", path=files["bag_mcap"]), "/")
    r1 = source_content_hash(SourceConfig(kind="random", name="r", options={"density": 50, "pillars": [1, 3]}), ".")
    r2 = source_content_hash(SourceConfig(kind="random", name="r", options={"pillars": [1, 3], "density": 50}), ".")
    assert r1 == r2 and r1.startswith("random:")
    copy = tmp_path / "c.xyz"
    copy.write_bytes(Path(files["xyz"]).read_bytes() + b"1 2 3\n")
    assert source_content_hash(SourceConfig(kind="pcd", name="s", path=str(copy)), "/") != source_content_hash(cfg, base)


BAD_POINT_FILES = ["empty", "broken_header", "bad_size_count", "truncated", "truncated_compressed", "nan_only",
                   "bad_ply", "garbage_xyz"]


@pytest.mark.parametrize("case", BAD_POINT_FILES + ["no_faces", "empty_mesh"])
def test_bad_files_raise_one_line_source_error(files, case):
    path = files[f"bad_{case}"]
    kind = "mesh" if case in ("no_faces", "empty_mesh") else "pcd"
    with pytest.raises(SourceError) as err:
        _load(kind, path)
    msg = str(err.value)
    assert os.path.basename(path) in msg and "\n" not in msg


def test_error_messages_say_what_is_wrong(files):
    cases = {
        "truncated": "truncated binary PCD: expected 12000 bytes of data, found 8000",
        "broken_header": "no DATA line",
        "nan_only": "NaN/inf",
        "no_faces": "no faces",
    }
    for case, text in cases.items():
        with pytest.raises(SourceError, match=text):
            _load("mesh" if case == "no_faces" else "pcd", files[f"bad_{case}"])


def test_missing_file_and_bad_bags(files):
    with pytest.raises(SourceError, match="nothere.pcd: file not found"):
        load_source(SourceConfig(kind="pcd", name="s", path="nothere.pcd"), "/tmp")
    with pytest.raises(SourceError, match=r"scans\.bag: topic /lidar not in bag \(topics: /odom, /points\)"):
        _load("rosbag", files["bag_ros1"], topic="/lidar", pose_topic="/odom")
    with pytest.raises(SourceError, match="topic /odom has type nav_msgs/msg/Odometry, expected sensor_msgs/msg/PointCloud2"):
        _load("rosbag", files["bag_sqlite3"], topic="/odom", pose_topic="/odom")
    with pytest.raises(SourceError, match="pose topic /tf not in bag"):
        _load("rosbag", files["bag_mcap"], topic="/points")
    with pytest.raises(SourceError, match="pose topic /points has type"):
        _load("rosbag", files["bag_mcap"], topic="/points", pose_topic="/points")
    broken = os.path.join(os.path.dirname(files["bad_empty"]), "broken.bag")
    with open(broken, "wb") as f:
        f.write(b"#ROSBAG V2.0\n" + b"\x07" * 100)
    with pytest.raises(SourceError, match="broken.bag"):
        _load("rosbag", broken)


def test_partial_nan_points_are_dropped_and_counted(tmp_path, caplog):
    pts = fx.forest_points(1000, 9)
    pts[::10, 1] = np.nan
    pts[5, 2] = np.inf
    path = str(tmp_path / "some_nan.pcd")
    fx.write_pcd(path, {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}, "binary")
    with caplog.at_level(logging.WARNING, logger="allocgen.sources"):
        cloud = _load("pcd", path, voxel=0)
    assert cloud.dropped_points == 101 and len(cloud.points) == 899
    assert np.isfinite(cloud.points).all()
    assert "dropped 101 of 1000" in caplog.text and "some_nan.pcd" in caplog.text


def test_random_sources_have_no_map():
    with pytest.raises(SourceError, match="random"):
        load_source(SourceConfig(kind="random", name="r"), ".")


# ---- georeferenced coordinates, units, orientation ------------------------------------------------
GEO = np.array([5e5, 4.4e6, 120.0])  # a UTM-like offset: float32 steps at 4.4e6 m are 0.5 m


def write_pcd64(path: str, pts: np.ndarray, data: str) -> None:
    """A float64 (TYPE F SIZE 8) x y z PCD: binary, ascii or binary_compressed."""
    n = len(pts)
    head = (f"VERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()
    with open(path, "wb") as f:
        f.write(head)
        if data == "binary":
            f.write(np.ascontiguousarray(pts, dtype="<f8").tobytes())
        elif data == "ascii":
            np.savetxt(f, pts, fmt="%.6f")
        else:
            raw = np.ascontiguousarray(pts.T, dtype="<f8").tobytes()  # field-major
            comp = fx.lzf_literal(raw)
            f.write(np.array([len(comp), len(raw)], dtype="<u4").tobytes() + comp)


def write_ply64(path: str, pts: np.ndarray) -> None:
    with open(path, "wb") as f:
        f.write(f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\nproperty double x\n"
                "property double y\nproperty double z\nend_header\n".encode())
        f.write(np.ascontiguousarray(pts, dtype="<f8").tobytes())


def write_las(path: str, pts: np.ndarray, scale: float = 0.001) -> None:
    """A LAS (.las) or LAZ (.laz, lazrs) file written by laspy: int32 counts with the header's scale and offset."""
    import laspy

    h = laspy.LasHeader(point_format=3, version="1.2")
    h.scales = np.array([scale] * 3)
    h.offsets = np.floor(pts.min(axis=0))
    las = laspy.LasData(h)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    las.write(path, laz_backend=laspy.LazBackend.Lazrs if path.endswith(".laz") else None)


def write_scene(fmt: str, path: str, pts: np.ndarray) -> None:
    if fmt.startswith("pcd_"):
        write_pcd64(path, pts, fmt[4:])
    elif fmt == "ply":
        write_ply64(path, pts)
    elif fmt == "xyz":
        fx.write_xyz(path, pts)
    elif fmt in ("las", "laz"):
        write_las(path, np.round(pts, 3))
    else:
        raise ValueError(fmt)


SCENE_FORMATS = {"pcd_binary": ".pcd", "pcd_ascii": ".pcd", "pcd_binary_compressed": ".pcd", "ply": ".ply",
                 "xyz": ".xyz", "las": ".las", "laz": ".laz"}


@pytest.mark.parametrize("fmt", sorted(SCENE_FORMATS))
def test_georeferenced_maps_keep_millimetres(tmp_path, fmt):
    """A scene at a UTM-like offset loads to the same points (to 1 mm) as the scene at the origin, in every format."""
    scene = np.round(fx.forest_points(20_000, 4), 3)  # mm grid, so LAS's 1 mm scale stores it exactly
    plain, geo = str(tmp_path / f"plain{SCENE_FORMATS[fmt]}"), str(tmp_path / f"geo{SCENE_FORMATS[fmt]}")
    write_scene(fmt, plain, scene)
    write_scene(fmt, geo, scene + GEO)
    a, b = _load("pcd", plain, voxel=0), _load("pcd", geo, voxel=0)
    np.testing.assert_allclose(_world(b) - GEO, _world(a), rtol=0, atol=1e-3)
    np.testing.assert_allclose(_world(b), scene + GEO, rtol=0, atol=1e-3)
    assert b.offset.dtype == np.float64
    assert len(np.unique(np.round(_world(b)[:, 1], 3))) > 0.9 * len(np.unique(scene[:, 1]))  # not 0.5 m steps


def test_georeferenced_bag_and_mesh_keep_millimetres(tmp_path, monkeypatch):
    plain = str(tmp_path / "plain.bag")
    truth = fx.write_bag(plain, "ros1", n_scans=3, per_scan=500)
    monkeypatch.setattr(fx, "MAP_OFFSET", fx.MAP_OFFSET + GEO)  # the same scans and poses, georeferenced
    geo = str(tmp_path / "geo.bag")
    truth_geo = fx.write_bag(geo, "ros1", n_scans=3, per_scan=500)
    np.testing.assert_allclose(truth_geo - GEO, truth, atol=1e-6)
    a = _load("rosbag", plain, pose_topic="/odom", voxel=0)
    b = _load("rosbag", geo, pose_topic="/odom", voxel=0)
    assert np.abs(_world(b) - truth_geo).max() < 1e-3 and np.abs(_world(b) - GEO - _world(a)).max() < 1e-3
    mesh = fx.fixture_mesh()
    mesh.export(str(tmp_path / "plain.obj"))
    mesh.apply_translation(GEO)
    mesh.export(str(tmp_path / "geo.obj"))
    a = _load("mesh", str(tmp_path / "plain.obj"), density=5, voxel=0)
    b = _load("mesh", str(tmp_path / "geo.obj"), density=5, voxel=0)
    assert np.abs(_world(b) - GEO - _world(a)).max() < 1e-3


def test_las_and_laz_load_scaled_points(tmp_path):
    pts = np.round(fx.forest_points(5_000, 2), 2)
    for ext in ("las", "laz"):
        path = str(tmp_path / f"falcon_forest_plot.{ext}")
        write_las(path, pts, scale=0.01)
        cloud = _load("pcd", path, voxel=0)
        assert cloud.environment == "forest" and len(cloud.points) == len(pts)
        np.testing.assert_allclose(_world(cloud), pts, atol=1e-6)  # scale and offset applied
    assert os.path.getsize(tmp_path / "falcon_forest_plot.laz") < 0.6 * os.path.getsize(tmp_path / "falcon_forest_plot.las")


def test_scale_and_up_axis_options(tmp_path):
    scene = fx.forest_points(20_000, 5)
    path = str(tmp_path / "mm.xyz")
    fx.write_xyz(path, scene * 1000.0)  # a map in millimetres
    mm = _load("pcd", path, voxel=0)
    assert any("extent" in w and "options.scale" in w for w in mm.warnings), mm.warnings
    fixed = _load("pcd", path, voxel=0, scale=0.001)
    assert fixed.warnings == [] and np.abs(_world(fixed) - scene).max() < 1e-5
    yup = str(tmp_path / "yup.xyz")
    fx.write_xyz(yup, np.stack([scene[:, 0], scene[:, 2], -scene[:, 1]], axis=1))  # the same scene, y up
    tilted = _load("pcd", yup, voxel=0)
    assert any("up_axis: y" in w for w in tilted.warnings), tilted.warnings
    upright = _load("pcd", yup, voxel=0, up_axis="y")
    assert upright.warnings == [] and np.abs(_world(upright) - scene).max() < 1e-5
    with pytest.raises(SourceError, match="up_axis must be 'z' or 'y'"):
        _load("pcd", path, up_axis="x")


def test_a_workers_plausibility_advice_is_cached_per_map_and_a_bad_entry_recomputed(tmp_path, monkeypatch, caplog):
    """The advice on a loaded map (~0.2 s of CPU for a 1 M-point map, in every worker of every build) is read
    from the worker's cache once computed: the same lines, logged again; another path (the text names it) or map
    content is another entry; an entry that is damaged or holds anything but lines is recomputed, never used."""
    from allocgen.pipeline import sources
    from allocgen.pipeline.worker import cached_plausibility

    scene = fx.forest_points(20_000, 5)
    paths = [tmp_path / "a" / "yup.xyz", tmp_path / "b" / "yup.xyz"]
    for p in paths:
        p.parent.mkdir()
        fx.write_xyz(str(p), np.stack([scene[:, 0], scene[:, 2], -scene[:, 1]], axis=1))
    calls = []
    real = sources.plausibility_warnings
    monkeypatch.setattr(sources, "plausibility_warnings", lambda *a: calls.append(a[1]) or real(*a))
    root = tmp_path / "cache"

    def load(path: Path) -> list[str]:
        src = SourceConfig(kind="pcd", name="s", path=str(path), options={"voxel": 0})
        return load_source(src, "/", None, cached_plausibility(src, source_content_hash(src, "/"), root)).warnings

    first = load(paths[0])
    assert any("up_axis: y" in w for w in first) and len(calls) == 1
    with caplog.at_level(logging.WARNING, logger="allocgen.worker"):
        assert load(paths[0]) == first and len(calls) == 1
    assert "up_axis: y" in caplog.text  # logged as when computed
    assert load(paths[1]) != first and len(calls) == 2  # its own path in the text: its own entry
    entry = next(e for e in (root / "warnings").iterdir() if b"/a/" in e.read_bytes())
    key = entry.name.removesuffix(".warnings")
    good = entry.read_bytes()
    damaged = bytearray(good)
    damaged[-5] ^= 0x20  # one character of the payload: its checksum fails
    from allocgen.storage.arraycache import save_arrays

    for bad in (good[:-3], bytes(damaged), b'{"up_axis": "y"}', b"[" * 100_000 + b"]" * 100_000):
        if bad.startswith((b"{", b"[")):  # a whole entry under the right key, holding no list of lines
            save_arrays(entry, key, {"text": np.frombuffer(bad, np.uint8)})
        else:
            entry.write_bytes(bad)
        n = len(calls)
        with caplog.at_level(logging.WARNING, logger="allocgen.worker"):
            assert load(paths[0]) == first and len(calls) == n + 1
        assert "rebuilding it" in caplog.text and entry.read_bytes() == good  # rewritten whole
        caplog.clear()

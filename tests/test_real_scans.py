"""Real scans, the next layer (issue 24, and issue 25's corrupt-file item): files that lie about their data are
refused in one line, multi-file maps, sensor poses for pcd sources, float32 quantization, the up-axis check,
tile separation, the footprint envelope, refusals before the cluster."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import real_scans as rs
from allocgen.pipeline.config import SourceConfig
from allocgen.pipeline.sources import SourceError, load_source
from allocgen.pipeline.sources.pointcloud import read_point_file


def _load(path: str, **options):
    return load_source(SourceConfig(kind="pcd", name="s", path=str(path), options={"voxel": 0, **options}), "/")


# -- issue 25 item 7: corrupt files that loaded ------------------------------------------------------------------

def _frame_pcd(path, data="binary_compressed", dtype="<f4", n=2000):
    pts = rs.scanner_like_points(n)
    rs.write_pcd_columns(str(path), {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}, data, dtype)
    return pts


def test_real_lzf_pcd_round_trips(tmp_path):
    pts = _frame_pcd(tmp_path / "a.pcd")
    raw = (tmp_path / "a.pcd").read_bytes()
    assert len(raw) < 0.8 * 2000 * 12  # back-references, not only literal runs
    assert np.array_equal(read_point_file(str(tmp_path / "a.pcd")), pts.astype(np.float32).astype(np.float64))


def test_one_byte_corrupted_compressed_pcd_never_loses_points_silently(tmp_path):
    """Every single-byte damage of the payload either is refused or loads all 2000 points (LZF has no checksum:
    a flipped literal byte changes a value, which no reader can see) - never 1999 of 2000."""
    pts = _frame_pcd(tmp_path / "a.pcd")
    raw = (tmp_path / "a.pcd").read_bytes()
    start = raw.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    bad = tmp_path / "b.pcd"
    refused = nan_refused = 0
    for i in range(start, len(raw), 3):
        for flip in (0x01, 0x7F, 0x80):
            b = bytearray(raw)
            b[i] ^= flip
            bad.write_bytes(bytes(b))
            try:
                got = read_point_file(str(bad))
            except SourceError as exc:
                assert "\n" not in str(exc) and "b.pcd" in str(exc)
                refused += 1
                nan_refused += "NaN with bit pattern" in str(exc)
                continue
            assert len(got) == len(pts), i
            assert np.isfinite(got).all() or not np.isnan(got).any(), (i, flip)
    assert refused > 0 and nan_refused > 0


def test_compressed_pcd_whose_decoded_size_differs_is_refused(tmp_path):
    _frame_pcd(tmp_path / "a.pcd")
    raw = bytearray((tmp_path / "a.pcd").read_bytes())
    start = raw.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    comp = int.from_bytes(raw[start:start + 4], "little")
    raw[start:start + 4] = (comp - 3).to_bytes(4, "little")  # the stream is cut 3 bytes short of its end
    (tmp_path / "b.pcd").write_bytes(bytes(raw))
    with pytest.raises(SourceError, match=r"b\.pcd: .*(decodes to \d+ bytes|follow the|invalid)"):
        _load(tmp_path / "b.pcd")


@pytest.mark.parametrize("data", ["binary", "binary_compressed"])
def test_pcd_whose_header_says_float_but_data_is_double_is_refused(tmp_path, data):
    pts = rs.scanner_like_points(2000) + np.array([4.5e5, 5.4e6, 0.0])
    rs.write_pcd_columns(str(tmp_path / "a.pcd"), {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}, data, "<f8")
    raw = (tmp_path / "a.pcd").read_bytes().replace(b"SIZE 8 8 8", b"SIZE 4 4 4")
    (tmp_path / "b.pcd").write_bytes(raw)
    with pytest.raises(SourceError, match=r"b\.pcd: (broken|corrupt)"):
        _load(tmp_path / "b.pcd")


def _ply(path, pts, declared="float", stored="<f8", extra_lines=0, fmt="binary_little_endian"):
    head = (f"ply\nformat {fmt} 1.0\ncomment written by a scanner\nelement vertex {len(pts)}\n"
            f"property {declared} x\nproperty {declared} y\nproperty {declared} z\nend_header\n").encode()
    with open(path, "wb") as f:
        f.write(head)
        if fmt == "ascii":
            np.savetxt(f, np.vstack([pts, pts[:extra_lines]]), fmt="%.4f")
        else:
            f.write(np.asarray(pts, dtype=stored).tobytes())


def test_ply_whose_header_says_float_but_data_is_double_is_refused(tmp_path):
    pts = rs.scanner_like_points(2000) + np.array([4.5e5, 5.4e6, 0.0])
    _ply(tmp_path / "ok.ply", pts, "double", "<f8")
    assert np.allclose(read_point_file(str(tmp_path / "ok.ply")), pts)
    _ply(tmp_path / "bad.ply", pts, "float", "<f8")
    with pytest.raises(SourceError, match=r"bad\.ply: broken binary PLY: 48000 bytes of data, the header declares "
                                          r"24000 .*float vs double"):
        _load(tmp_path / "bad.ply")


def test_ascii_ply_with_more_lines_than_declared_is_refused(tmp_path):
    pts = rs.scanner_like_points(300)
    _ply(tmp_path / "a.ply", pts, fmt="ascii", extra_lines=5)
    with pytest.raises(SourceError, match=r"a\.ply: broken ascii PLY: 5 more data lines than the 300"):
        _load(tmp_path / "a.ply")


def test_header_claiming_more_than_the_file_is_refused_before_allocating(tmp_path):
    pts = rs.scanner_like_points(100)
    _ply(tmp_path / "a.ply", pts, "double", "<f8")
    raw = (tmp_path / "a.ply").read_bytes().replace(b"element vertex 100", b"element vertex 4000000000")
    (tmp_path / "b.ply").write_bytes(raw)
    import tracemalloc
    tracemalloc.start()
    with pytest.raises(SourceError, match=r"b\.ply: truncated binary PLY"):
        _load(tmp_path / "b.ply")
    assert tracemalloc.get_traced_memory()[1] < 50e6
    tracemalloc.stop()


# -- item 1: one map from several files ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    """A survey cut into files as it ships: ground returns in a LAS, trunk returns in a LAZ, each with its own
    offset and scale."""
    root = tmp_path_factory.mktemp("survey")
    ground, trunks, rows = rs.survey_forest()
    rs.write_las_tile(str(root / "plot_ground.las"), ground, np.round(rs.UTM, -2), 0.001)
    rs.write_las_tile(str(root / "plot_trunks.laz"), trunks, np.round(rs.UTM, -3) + 7.0, 0.0005, laz=True)
    return root, ground, trunks, rows


def _workflow(root, path_yaml: str, extra: str = "", n_tiles: int = 1, per_tile: int = 4):
    from allocgen.pipeline.workflow import load_workflow

    text = (f"name: t\nseed: 3\nsources:\n  - kind: pcd\n    name: plot\n    path: {path_yaml}\n    n_tiles: {n_tiles}\n"
            f"    environment: forest\n    options: {{voxel: 0.05{extra}}}\n"
            f"queries:\n  per_tile: {per_tile}\n")
    (root / "wf.yaml").write_text(text)
    return load_workflow(root / "wf.yaml")


def test_list_and_glob_paths_read_one_map_in_one_frame(survey):
    root, ground, trunks, _ = survey
    from scipy.spatial import cKDTree

    for path_yaml in ("[plot_ground.las, plot_trunks.laz]", '"plot_*.la?"'):
        wf = _workflow(root, path_yaml, extra="")
        cloud = load_source(dataclasses.replace(wf.sources[0], options={"voxel": 0}), wf.base_dir)
        truth = np.concatenate([ground, trunks])
        assert len(cloud.points) == len(truth)
        world = cloud.points.astype(np.float64) + cloud.offset
        assert cKDTree(truth).query(world)[0].max() < 2e-3  # each file's own offset and scale, float64 to the re-centre


def test_a_source_of_several_files_keeps_trajectories_away_from_the_other_files_trunks(survey):
    """Ground in one file, trunks in the other, as one source: no path comes within r - slack of a trunk."""
    from allocgen.pipeline.shardwork import corridor_candidates, plan_shards

    root, _, trunks, _ = survey
    wf = _workflow(root, "[plot_ground.las, plot_trunks.laz]")
    cloud = load_source(wf.sources[0], wf.base_dir)
    res = corridor_candidates(wf, plan_shards(wf)[0], cloud, until="corridors")
    assert res.tiles and res.candidates
    from scipy.spatial import cKDTree

    bound = wf.tile.safety_radius - wf.corridor.clearance_slack
    for cand in res.candidates:
        tile = res.tiles[cand.tile]
        tree = cKDTree(trunks - tile.origin)
        assert tree.query(cand.query.start[:, 0])[0] > wf.tile.safety_radius
        assert tree.query(cand.query.goal[:, 0])[0] > wf.tile.safety_radius
        p = np.asarray(cand.path)
        dense = np.concatenate([a + np.linspace(0, 1, 50)[:, None] * (b - a) for a, b in zip(p[:-1], p[1:])])
        assert tree.query(dense)[0].min() >= bound - 1e-3


def test_checksum_covers_every_file_by_name(survey, tmp_path):
    import shutil

    from allocgen.pipeline.sources import source_content_hash

    root, *_ = survey
    for name in ("plot_ground.las", "plot_trunks.laz"):
        shutil.copy(root / name, tmp_path / name)
    cfg = SourceConfig(kind="pcd", name="plot", path=str(tmp_path / "plot_*"), options={})
    other = SourceConfig(kind="pcd", name="other", path=str(root / "plot_ground.las"), options={})
    h0, o0 = source_content_hash(cfg, "/"), source_content_hash(other, "/")
    data = bytearray((tmp_path / "plot_trunks.laz").read_bytes())
    data[-5] ^= 1
    (tmp_path / "plot_trunks.laz").write_bytes(bytes(data))
    h1 = source_content_hash(cfg, "/")
    assert h1 != h0 and source_content_hash(other, "/") == o0  # only the changed source's key moves
    (tmp_path / "plot_trunks.laz").rename(tmp_path / "plot_trunks2.laz")
    assert source_content_hash(cfg, "/") not in (h0, h1)  # names count
    (tmp_path / "plot_x.las").write_bytes((root / "plot_ground.las").read_bytes())
    assert len({source_content_hash(cfg, "/"), h0, h1}) == 3


def test_a_glob_that_matches_nothing_and_a_list_for_another_kind_are_refused(survey):
    from allocgen.pipeline.sources import source_content_hash
    from allocgen.pipeline.workflow import ConfigError, load_workflow

    root, *_ = survey
    with pytest.raises(SourceError, match=r"nothing_\*\.las: no file matches this pattern \(source 'plot'\)"):
        source_content_hash(SourceConfig(kind="pcd", name="plot", path=str(root / "nothing_*.las")), "/")
    (root / "m.yaml").write_text("name: t\nseed: 1\nsources:\n  - kind: mesh\n    path: [a.obj, b.obj]\n")
    with pytest.raises(ConfigError, match=r"sources\.0\.path"):
        load_workflow(root / "m.yaml")


# -- item 6: the footprint envelope is the documented disk ---------------------------------------------------------

def test_footprint_envelope_is_a_disk_of_the_documented_radius():
    from allocgen.pipeline import observed as obs

    size, res = np.array([12.5, 12.5, 5.0]), 0.1
    cc = obs.COLUMN_CELL
    centres = -6.25 + (np.arange(25) + 0.5) * cc
    gx, gy = np.meshgrid(centres, centres, indexing="ij")
    ground = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -2.4)], 1)
    tall = np.array([[0.0, 0.0, 2.0]])  # one return 4.4 m above the ground, in the column centred at (0, 0)
    seen = obs.observed_from_returns(np.concatenate([ground, tall]), size, res)
    k = int((1.5 + 2.5) / res)  # a cell 1.5 m up: below the tall return's envelope only

    def at(di: int, dj: int) -> bool:
        x, y = di * cc, dj * cc
        return bool(seen[int((x + 6.25) / res), int((y + 6.25) / res), k])

    assert obs.ENVELOPE_RADIUS == 5.0
    assert at(10, 0) and at(7, 7) and at(0, -10)  # column centres 5.0 m and 4.95 m away: inside the disk
    assert not at(8, 8) and not at(10, 1) and not at(-9, 5)  # 5.66, 5.02, 5.15 m: inside the old square, not the disk


# -- item 2: sensor poses for pcd sources --------------------------------------------------------------------------

ROOM = rs.Room()


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = tmp_path_factory.mktemp("room")
    pts = rs.room_frame()
    rs.write_pcd_columns(str(root / "room.pcd"), {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}, "binary")
    return root


def _observed(cloud, options):
    """Observed grid (bool, and its cell centres in the sensor's frame) of the tile reaching the wall at x = 7.5."""
    from allocgen.pipeline.config import TileConfig
    from allocgen.pipeline.tiles import crop_index, tile_observed

    tcfg = TileConfig()
    centre = np.array([1.5, 0.0, 1.2])
    origin = centre - cloud.offset
    seen = tile_observed(crop_index(cloud, tcfg, options), origin, tcfg,
                         SourceConfig(kind="pcd", name="room", options=options))
    shape = np.array(seen.shape)
    axes = [(np.arange(n) + 0.5) * tcfg.grid_resolution - n * tcfg.grid_resolution / 2 for n in shape]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3) + centre
    return seen.ravel(), centres


def test_viewpoint_header_ray_casts_and_cells_behind_furniture_are_not_observed(room):
    foot = _load(room / "room.pcd")
    view = _load(room / "room.pcd", viewpoint="header")
    assert foot.sensor_positions is None and "footprint" in foot.observed_model
    assert view.observed_model == "ray-cast from 1 sensor position (PCD VIEWPOINT)"
    np.testing.assert_allclose(view.sensor_positions + view.offset, [[0.0, 0.0, 0.0]])
    seen_f, centres = _observed(foot, {})
    seen_v, _ = _observed(view, {"viewpoint": "header"})
    # the shadow of the shelf board: air above a floor the sensor sees, out of its line of sight
    x, y, z = centres.T
    slope = z / np.maximum(x, 1e-9)
    shadow = (x > 5.8) & (x < 7.0) & (np.abs(y) < 0.8) & (slope > 0.11) & (slope < 0.17)
    assert shadow.sum() > 200 and not ROOM.in_sight(centres[shadow]).any()
    assert seen_f[shadow].mean() > 0.9  # the footprint rule counts it observed
    assert not seen_v[shadow].any()  # ray casting does not
    sight = ROOM.in_sight(centres)
    out_f = float((seen_f & ~sight).sum() / seen_f.sum())
    out_v = float((seen_v & ~sight).sum() / seen_v.sum())
    assert out_v < 0.5 * out_f and out_v < 0.05, (out_f, out_v)


@pytest.mark.parametrize("fmt", ["tum", "kitti", "m3ed"])
def test_pose_files_give_the_same_observed_space_as_the_viewpoint(room, fmt, tmp_path):
    sensor = np.array([0.0, 0.0, 0.0])
    if fmt == "tum":
        pose = tmp_path / "traj.txt"
        pose.write_text("# timestamp tx ty tz qx qy qz qw\n" + f"1702.5 {sensor[0]} {sensor[1]} {sensor[2]} 0 0 0 1\n")
    elif fmt == "kitti":
        pose = tmp_path / "poses.txt"
        pose.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    else:
        import h5py

        pose = tmp_path / "room_pose_gt.h5"
        with h5py.File(pose, "w") as f:
            f["Ln_T_L0"] = np.eye(4)[None]
            f["ts"] = np.array([0.0])
    cloud = _load(room / "room.pcd", poses=str(pose))
    assert cloud.observed_model.startswith("ray-cast from 1 sensor poses")
    seen_p, _ = _observed(cloud, {"poses": str(pose)})
    seen_v, _ = _observed(_load(room / "room.pcd", viewpoint="header"), {"viewpoint": "header"})
    assert np.array_equal(seen_p, seen_v)


def test_unused_viewpoint_warns_and_a_bad_pose_file_is_refused(room, tmp_path):
    pts = rs.room_frame(20_000) + np.array([10.0, 20.0, 1.2])
    rs.write_pcd_columns(str(tmp_path / "frame.pcd"), {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]},
                         viewpoint="10 20 1.2 1 0 0 0")
    cloud = _load(tmp_path / "frame.pcd")
    assert any("VIEWPOINT 10 20 1.2 1 0 0 0 (the sensor pose) is not used" in w and "options.viewpoint: header" in w
               for w in cloud.warnings), cloud.warnings
    used = _load(tmp_path / "frame.pcd", viewpoint="header")
    np.testing.assert_allclose(used.sensor_positions + used.offset, [[10.0, 20.0, 1.2]])
    assert not any("VIEWPOINT" in w for w in used.warnings)
    (tmp_path / "bad.txt").write_text("0 1 2 3 0 0 0 1\n0 1 2 x 0 0 0 1\n")
    with pytest.raises(SourceError, match=r"bad\.txt:2: not a line of numbers"):
        _load(tmp_path / "frame.pcd", poses=str(tmp_path / "bad.txt"))
    with pytest.raises(SourceError, match=r"missing\.txt: pose file not found"):
        from allocgen.pipeline.sources import source_content_hash

        source_content_hash(SourceConfig(kind="pcd", name="f", path=str(tmp_path / "frame.pcd"),
                                         options={"poses": str(tmp_path / "missing.txt")}), "/")


# -- item 3: float32 files that cannot hold their coordinates ----------------------------------------------------

def test_float32_utm_file_warns_with_the_measured_quantum(tmp_path):
    pts = rs.room_frame(20_000) + rs.UTM
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    rs.write_pcd_columns(str(tmp_path / "utm32.pcd"), cols, "binary", "<f4")
    rs.write_pcd_columns(str(tmp_path / "utm64.pcd"), cols, "binary", "<f8")
    _ply(tmp_path / "utm32.ply", pts, "float", "<f4")
    for name in ("utm32.pcd", "utm32.ply"):
        w = [w for w in _load(tmp_path / name).warnings if "stored as float32" in w]
        assert len(w) == 1 and "quantized to 0.5 m" in w[0] and "y 0.5 m (|y| up to 5.403e+06)" in w[0], w
    assert not any("stored as float32" in w for w in _load(tmp_path / "utm64.pcd").warnings)
    local = rs.room_frame(20_000)
    rs.write_pcd_columns(str(tmp_path / "local.pcd"), {"x": local[:, 0], "y": local[:, 1], "z": local[:, 2]})
    assert not any("stored as float32" in w for w in _load(tmp_path / "local.pcd").warnings)


@pytest.mark.e2e
def test_info_and_report_say_which_observed_model_and_the_quantum(room, tmp_path):
    import json
    import shutil

    from helpers import cli

    pts = rs.room_frame() + rs.UTM
    rs.write_pcd_columns(str(tmp_path / "utm_room.pcd"), {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}, "binary", "<f4")
    shutil.copy(room / "room.pcd", tmp_path / "room.pcd")
    wf = ("name: rooms\nseed: 2\nsources:\n"
          "  - {kind: pcd, path: room.pcd, n_tiles: 1, environment: indoor, options: {viewpoint: header}}\n"
          "  - {kind: pcd, path: utm_room.pcd, n_tiles: 1, environment: indoor}\n"
          "queries:\n  per_tile: 2\ntile:\n  min_free_fraction: 0.05\n")
    (tmp_path / "wf.yaml").write_text(wf)
    folder = tmp_path / "ds"
    r = cli("build", tmp_path / "wf.yaml", "--out", folder, "--workers", "1", "--quiet")
    assert r.rc in (0, 1) and (folder / "manifest.json").exists(), r.err  # one frame's room may have no free pair
    r = cli("info", folder)
    assert "source       room: observed space ray-cast from 1 sensor position (PCD VIEWPOINT)" in r.out, r.out
    assert "source       utm_room: observed space footprint rule (no sensor poses)" in r.out
    assert "WARNING source utm_room:" in r.out and "quantized to 0.5 m" in r.out
    assert cli("report", folder).rc == 0
    rep = json.loads((folder / "report" / "report.json").read_text())
    assert "quantized to 0.5 m" in " ".join(rep["dataset"]["sources"]["utm_room"]["warnings"])
    assert "quantized to 0.5 m" in (folder / "report" / "index.html").read_text()


# -- item 4: the up-axis check -----------------------------------------------------------------------------------

def test_z_up_room_whose_walls_outnumber_the_floor_gets_no_y_up_advice(room):
    from allocgen.pipeline.sources import largest_plane, voxel_downsample_map

    cloud = _load(room / "room.pcd", voxel=0.05)
    normal, share = largest_plane(cloud.points, np.random.default_rng(0))
    assert abs(normal[2]) < 0.1 and share > 0.15  # the largest plane is a wall: what fooled the old check
    assert not any("up_axis" in w for w in cloud.warnings), cloud.warnings
    assert voxel_downsample_map is not None


@pytest.mark.parametrize("scene", ["room", "forest"])
def test_real_y_up_maps_keep_the_advice_and_it_holds(tmp_path, scene):
    import make_fixtures as fx

    true = rs.room_frame() if scene == "room" else fx.forest_points(40_000, 5)
    yup = np.stack([true[:, 0], true[:, 2], -true[:, 1]], 1)  # as a y-up tool writes it
    rs.write_pcd_columns(str(tmp_path / "yup.pcd"), {"x": yup[:, 0], "y": yup[:, 1], "z": yup[:, 2]}, dtype="<f8")
    w = [w for w in _load(tmp_path / "yup.pcd").warnings if "up_axis" in w]
    assert len(w) == 1 and "set options.up_axis: y" in w[0] and "lowest returns along y" in w[0], w
    fixed = _load(tmp_path / "yup.pcd", up_axis="y")
    assert not any("up_axis" in x for x in fixed.warnings)
    from allocgen.pipeline.config import TileConfig
    from allocgen.pipeline.tiles import map_size_reason

    assert map_size_reason(fixed, TileConfig()) is None  # following the advice does not get the map refused


def test_no_y_up_advice_that_would_make_the_map_smaller_than_the_tile(tmp_path):
    pts = rs.room_frame()
    yup = np.stack([pts[:, 0], pts[:, 2], -pts[:, 1]], 1)
    rs.write_pcd_columns(str(tmp_path / "yup.pcd"), {"x": yup[:, 0], "y": yup[:, 1], "z": yup[:, 2]}, dtype="<f8")
    cfg = SourceConfig(kind="pcd", name="s", path=str(tmp_path / "yup.pcd"), options={"voxel": 0})
    assert any("up_axis: y" in w for w in load_source(cfg, "/", (12.5, 12.5)).warnings)
    assert not any("up_axis" in w for w in load_source(cfg, "/", (16.0, 16.0)).warnings)  # 15 m room < 16 m tile


# -- item 5: tile separation against every accepted tile ---------------------------------------------------------

def _patchy_forest(seed: int = 4) -> np.ndarray:
    """A 48 x 48 m plot (float64): ground, sparse trunks, and thickets where no tile finds free space."""
    rng = np.random.default_rng(seed)
    g = np.arange(-24, 24, 0.25)
    gx, gy = (a.ravel() for a in np.meshgrid(g, g))
    parts = [np.stack([gx, gy, np.zeros_like(gx)], 1)]
    for _ in range(70):
        x, y = rng.uniform(-23, 23, 2)
        th, z = np.meshgrid(np.linspace(0, 2 * np.pi, 12, endpoint=False), np.arange(0, 3.0, 0.2))
        parts.append(np.stack([x + 0.2 * np.cos(th.ravel()), y + 0.2 * np.sin(th.ravel()), z.ravel()], 1))
    for cx, cy in rng.uniform(-20, 20, (16, 2)):  # thickets: brush filling 5 x 5 x 3 m
        parts.append(np.stack([rng.uniform(cx - 2.5, cx + 2.5, 4000), rng.uniform(cy - 2.5, cy + 2.5, 4000),
                               rng.uniform(0, 3.0, 4000)], 1))
    return np.concatenate(parts)


def test_no_two_accepted_tiles_of_a_source_are_closer_than_the_separation():
    from allocgen.pipeline.config import TileConfig
    from allocgen.pipeline.sources import MapCloud
    from allocgen.pipeline.tiles import crop_index, make_tiles, primary_centres

    pts = _patchy_forest()
    cloud = MapCloud(points=pts.astype(np.float32), environment="forest", source="plot", content_hash="x",
                     scanned=False)
    tcfg = TileConfig(size=(6.0, 6.0, 3.0), grid_resolution=0.2, voxel=0.2, min_points=50, min_free_fraction=0.6,
                      max_attempts=8)
    src = SourceConfig(kind="pcd", name="plot", n_tiles=40, options={"floor_margin": 0.1})
    tiles, rejects = make_tiles(tcfg, src, cloud, 5, 0, src.n_tiles)
    index = crop_index(cloud, tcfg, src.options)
    first = primary_centres(index, src, tcfg, 5, src.n_tiles)
    xy = np.array([t.origin[:2] for t in tiles])
    rows = [int(t.tile_id.rsplit("-", 1)[1]) for t in tiles]
    moved = np.linalg.norm(xy - first[rows], axis=1) > 1e-9
    assert moved.sum() >= 2 and len(tiles) >= 15, (moved.sum(), len(tiles), len(rejects))  # retries were accepted
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy)) * 1e9
    assert d.min() >= index.separation - 1e-9, (d.min(), index.separation)


# -- item 7: refusals before the cluster, numbers in every reason -------------------------------------------------

@pytest.mark.e2e
def test_refusals_that_need_no_cluster_come_before_it(survey, tmp_path):
    import json

    from helpers import cli

    root, ground, _, _ = survey
    small = ground[np.all(np.abs(ground[:, :2] - rs.UTM[:2]) < 4.0, axis=1)]  # an 8 x 8 m cut of the plot
    rs.write_las_tile(str(tmp_path / "cut.las"), small, np.round(rs.UTM, -2))
    (tmp_path / "wf.yaml").write_text(
        "name: t\nseed: 1\nsources:\n  - {kind: pcd, path: cut.las, n_tiles: 2}\n"
        "  - {kind: pcd, path: gone.las, n_tiles: 2}\nshards:\n  tiles_per_shard: 1\n")
    r = cli("plan", tmp_path / "wf.yaml", "--out", tmp_path / "ds")
    assert "map_smaller_than_tile: map extent 8 x 8 x" in r.out + r.err and "tile.size" in r.out + r.err
    assert "gone.las: file not found" in r.out + r.err
    # --dashboard: a build that starts a cluster says so ("dask dashboard: URL"), so its absence means none started
    r = cli("build", tmp_path / "wf.yaml", "--out", tmp_path / "ds", "--workers", "1", "--dashboard")
    assert r.rc == 1
    assert "dask dashboard" not in r.err + r.out  # no cluster was started
    assert "map_smaller_than_tile" in r.err and "set tile.size smaller" in r.err and "gone.las: file not found" in r.err
    failed = json.loads((tmp_path / "ds" / "manifest.json").read_text())["failed"]
    assert {f["source"] for f in failed} == {"cut", "gone"}
    r = cli("build", tmp_path / "wf.yaml", "--until", "tiles", "--workers", "1", "--dashboard")
    assert r.rc == 1 and "dask dashboard" not in r.err + r.out and "map_smaller_than_tile" in r.err


def test_query_and_corridor_rejects_carry_their_numbers():
    from allocgen.pipeline.collision import CollisionModel
    from allocgen.pipeline.config import QueryConfig
    from allocgen.pipeline.queries import sample_queries
    from allocgen.pipeline.rng import stream

    g = np.arange(-6.25, 6.26, 0.3)  # brush everywhere: no point of the tile is 0.3 m from it
    cloud = np.stack(np.meshgrid(g, g, np.arange(-2.5, 2.51, 0.3), indexing="ij"), -1).reshape(-1, 3)
    model = CollisionModel.build(cloud, np.array([12.5, 12.5, 5.0]), 0.1, 0.3)
    _, rejects = sample_queries(QueryConfig(per_tile=2, max_attempts=200), model, 3, 4.0, 6.0, stream(0, "q"), 0)
    assert len(rejects) == 2 and all(r.reason.startswith("no_free_pair: 200 draws, ") and "min_distance 8.84 m apart, "
                                     "0 with both ends free" in r.reason for r in rejects), rejects


def test_summary_examples_do_not_depend_on_finish_order():
    from collections import Counter
    from pathlib import Path

    from allocgen.pipeline.progress import BuildSummary, summary_lines
    from allocgen.pipeline.worker import ShardOutcome

    outs = [ShardOutcome(f"s-{k:04d}", "s", rejects=Counter({"tiles:too_few_points": 1}),
                         reject_examples={"tiles:too_few_points": f"{k} points < min_points 500"}) for k in range(4)]
    texts = set()
    for order in (outs, outs[::-1], outs[1:] + outs[:1]):
        summary = BuildSummary()
        for o in order:
            summary.add(o)
        texts.add("\n".join(summary_lines(summary, Path("x"), 1.0, "tiles")))
        assert summary.by_source["s"].examples["tiles:too_few_points"] == "0 points < min_points 500"
    assert len(texts) == 1 and "(e.g. 0 points < min_points 500)" in texts.pop()


def test_pose_file_is_resolved_against_the_workflow_folder(tmp_path):
    from allocgen.pipeline.workflow import load_workflow, workflow_from_dict, workflow_to_dict

    (tmp_path / "wf.yaml").write_text("name: t\nseed: 1\nsources:\n  - kind: pcd\n    path: scans/room.pcd\n"
                                      "    options: {poses: scans/traj.txt}\n")
    wf = load_workflow(tmp_path / "wf.yaml")
    assert wf.sources[0].options["poses"] == str(tmp_path / "scans" / "traj.txt")
    again = workflow_from_dict(workflow_to_dict(wf))  # as regen reads it back from the manifest
    assert again.sources[0].options["poses"] == str(tmp_path / "scans" / "traj.txt")

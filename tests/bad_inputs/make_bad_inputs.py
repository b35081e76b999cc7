"""The corpus of malformed inputs: workflow YAML files and map files (PCD, PLY, XYZ, bags, meshes).

    python tests/bad_inputs/make_bad_inputs.py OUTDIR     # writes the corpus, prints one line per input

Each input is generated (deterministic bytes), so the repository holds the recipes rather than binary files.
`WORKFLOWS` must each fail to load with exit 2; `SOURCES` must each be a SourceError naming the file, which a
build records as a failed source (exit 1) while it builds the others.
"""

from __future__ import annotations

import os
import sys

import numpy as np

BASE = "name: bad\nseed: 1\nsources:\n  - kind: random\n    n_tiles: 1\n"

# name -> YAML text (workflow files; "binary" is written as raw bytes)
WORKFLOWS: dict[str, str] = {
    "python_object_apply": "!!python/object/apply:os.system ['touch PWNED']\n",
    "python_object_nested": BASE + "label:\n  v_max: !!python/object/apply:os.system ['touch PWNED']\n",
    "python_name": BASE + "tile: !!python/name:os.system\n",
    "python_module": BASE + "path: !!python/module:os\n",
    "huge_seed": "name: bad\nseed: 99999999999999999999999999\nsources:\n  - kind: random\n",
    "negative_seed": "name: bad\nseed: -1\nsources:\n  - kind: random\n",
    "float_seed": "name: bad\nseed: 1.5\nsources:\n  - kind: random\n",
    "bool_seed": "name: bad\nseed: true\nsources:\n  - kind: random\n",
    "nan_v_max": BASE + "label:\n  v_max: .nan\n",
    "inf_tile_size": BASE + "tile:\n  size: [.inf, 12.5, 5]\n",
    "negative_tile_size": BASE + "tile:\n  size: [-12.5, 12.5, 5]\n",
    "zero_tile_size": BASE + "tile:\n  size: [0, 12.5, 5]\n",
    "short_tile_size": BASE + "tile:\n  size: [12.5, 12.5]\n",
    "huge_n_tiles": "name: bad\nseed: 1\nsources:\n  - kind: random\n    n_tiles: 100000000000\n",
    "negative_n_tiles": "name: bad\nseed: 1\nsources:\n  - kind: random\n    n_tiles: -3\n",
    "huge_per_tile": BASE + "queries:\n  per_tile: 1000000000000\n",
    "negative_v_max": BASE + "label:\n  v_max: -1\n",
    "empty_sources": "name: bad\nseed: 1\nsources: []\n",
    "sources_not_a_list": "name: bad\nseed: 1\nsources: {kind: random}\n",
    "empty_file": "",
    "only_comment": "# nothing here\n",
    "top_level_list": "- 1\n- 2\n",
    "top_level_scalar": "42\n",
    "unclosed_bracket": "name: bad\nseed: [1\n",
    "tab_indent": "name: bad\n\tseed: 1\n",
    "unknown_key": BASE + "foo: 1\n",
    "unknown_section_key": BASE + "label:\n  vmax: 3\n",
    "name_with_slashes": "name: ../../etc\nseed: 1\nsources:\n  - kind: random\n",
    "duplicate_source_names": "name: bad\nseed: 1\nsources:\n  - kind: random\n  - kind: random\n",
    "pcd_without_path": "name: bad\nseed: 1\nsources:\n  - kind: pcd\n",
    "empty_path": "name: bad\nseed: 1\nsources:\n  - kind: pcd\n    path: ''\n",
    "unknown_kind": "name: bad\nseed: 1\nsources:\n  - kind: lidar\n",
    "unknown_environment": "name: bad\nseed: 1\nsources:\n  - kind: random\n    environment: moon\n",
    "options_not_a_mapping": "name: bad\nseed: 1\nsources:\n  - kind: random\n    options: [1, 2]\n",
    "null_section": BASE + "label: null\n",
    "section_is_a_list": BASE + "label: [1]\n",
    "unknown_compression": BASE + "shards:\n  compression: zip\n",
    "alias_bomb": "a: &a [1,1,1,1,1,1,1,1,1]\nb: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\nc: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\n"
                  "d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\nname: bad\nseed: 1\nsources: [{kind: random}]\n",
    "duplicate_key": "name: bad\nname: other\nseed: 1\nsources:\n  - kind: random\n",
    "binary": "\xff\xfe\x00\x01garbage",
    "key_with_newline": BASE + "? \"bad\\nkey\"\n: 1\n",
}
# cases that loaded silently before their fix (kept empty: a new one goes here with its xfail reason)
WORKFLOWS_NEEDING_FIX: dict[str, str] = {}

# bad --set overrides on a valid workflow
OVERRIDES: dict[str, str] = {
    "override_nan": "label.v_max=.nan",
    "override_negative": "seed=-1",
    "override_no_equals": "label.v_max",
    "override_missing_item": "sources.5.kind=pcd",
    "override_python_tag": "label.v_max=!!python/object/apply:os.system [true]",
    "override_bad_yaml": "label.v_max=[1",
}


def _pcd_header(**kw: str) -> bytes:
    v = {"F": "x y z", "S": "4 4 4", "T": "F F F", "C": "1 1 1", "W": "10", "H": "1", "P": "10", "D": "binary"} | kw
    return (f"VERSION 0.7\nFIELDS {v['F']}\nSIZE {v['S']}\nTYPE {v['T']}\nCOUNT {v['C']}\nWIDTH {v['W']}\n"
            f"HEIGHT {v['H']}\nPOINTS {v['P']}\nDATA {v['D']}\n").encode()


def _ply(body: bytes, n: str = "3", fmt: str = "binary_little_endian", props: str = "xyz", before: bytes = b"") -> bytes:
    head = f"ply\nformat {fmt} 1.0\n".encode() + before + f"element vertex {n}\n".encode()
    head += b"".join(f"property float {p}\n".encode() for p in props)
    return head + b"end_header\n" + body


def _bag_with_orientation(q: tuple[float, float, float, float]):
    """A ROS1 bag writer: one /points cloud and two /odom poses whose orientation quaternion is q (x, y, z, w)."""
    def write(path: str) -> None:
        from rosbags.rosbag1 import Writer
        from rosbags.typesys import Stores, get_typestore

        ts = get_typestore(Stores.ROS1_NOETIC)
        T = ts.types
        stamp = lambda t: T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=0)  # noqa: E731
        header = lambda t, seq, frame: T["std_msgs/msg/Header"](seq=seq, stamp=stamp(t), frame_id=frame)  # noqa: E731
        pts = np.random.default_rng(5).uniform(-5, 5, (50, 3)).astype("<f4")
        PF = T["sensor_msgs/msg/PointField"]
        cloud = T["sensor_msgs/msg/PointCloud2"](
            header=header(2, 0, "lidar"), height=1, width=len(pts),
            fields=[PF(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")],
            is_bigendian=False, point_step=12, row_step=12 * len(pts), data=np.frombuffer(pts.tobytes(), np.uint8),
            is_dense=True)
        v3 = T["geometry_msgs/msg/Vector3"]

        def odom(t: float, seq: int):
            pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(t), y=0.0, z=1.0),
                                               orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
            twist = T["geometry_msgs/msg/Twist"](linear=v3(x=0.0, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0))
            return T["nav_msgs/msg/Odometry"](
                header=header(t, seq, "map"), child_frame_id="lidar",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))

        with Writer(path) as w:
            c_cloud = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
            c_odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
            w.write(c_odom, 1 * 10**9, ts.serialize_ros1(odom(1, 0), "nav_msgs/msg/Odometry"))
            w.write(c_cloud, 2 * 10**9, ts.serialize_ros1(cloud, "sensor_msgs/msg/PointCloud2"))
            w.write(c_odom, 3 * 10**9, ts.serialize_ros1(odom(3, 1), "nav_msgs/msg/Odometry"))
    return write


def _fifo(path: str) -> None:
    os.mkfifo(path)  # a reader that opens it blocks until a writer appears: it must be refused unopened


def _link_to(target: str):
    def write(path: str) -> None:
        os.symlink(target, path)
    return write


def _las(mutate=None, laz: bool = False):
    """A real LAS/LAZ file of 200 points written by laspy, optionally with its bytes changed by mutate."""
    def write(path: str) -> None:
        import laspy

        h = laspy.LasHeader(point_format=3, version="1.2")
        h.scales, h.offsets = np.array([0.001] * 3), np.array([5e5, 4.4e6, 0.0])
        las = laspy.LasData(h)
        pts = np.random.default_rng(3).uniform(0, 30, (200, 3)) + [5e5, 4.4e6, 0.0]
        las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
        las.write(path, laz_backend=laspy.LazBackend.Lazrs if laz else None)
        if mutate is not None:
            with open(path, "rb") as f:
                data = bytearray(f.read())
            with open(path, "wb") as f:
                f.write(mutate(data))
    return write


def _set_u32(offset: int, value: int):
    def mutate(data: bytearray) -> bytes:
        data[offset:offset + 4] = np.uint32(value).tobytes()
        return bytes(data)
    return mutate


def _lzf_literal(data: bytes) -> bytes:
    """Literal-only LZF (runs of 32 bytes): a valid binary_compressed payload."""
    return b"".join(bytes([len(data[i:i + 32]) - 1]) + data[i:i + 32] for i in range(0, len(data), 32))


_XYZ10 = np.arange(30, dtype="<f4").tobytes()  # 10 points, column-major x y z: 120 bytes
_LZF10 = _lzf_literal(_XYZ10)
# a back-reference (length 9+, offset 1) as the first token: it points before the start of the output
_LZF_BACKREF_FIRST = bytes([0xE0, 0x00, 0x00]) + _LZF10[3:]
_LZF_SHORT = _lzf_literal(_XYZ10[:100])  # decodes to 100 bytes, 120 declared


def _compressed(payload: bytes, uncompressed: int = 120, **kw: str) -> bytes:
    return _pcd_header(D="binary_compressed", **kw) + np.array([len(payload), uncompressed], "<u4").tobytes() + payload


_RNG = np.random.default_rng(11)
_NOISE = _RNG.bytes(600)
_PASSWD = b"root:x:0:0:root:/root:/bin/bash\ndaemon:x:1:1:daemon:/usr/sbin:/usr/sbin/nologin\n"

# file name -> (source kind, content); None: an empty folder, {"name": bytes}: a folder with files,
# a callable: writes the file at the path it is given (bags, LAS, FIFOs, links to devices)
SOURCES: dict[str, tuple[str, object]] = {
    "empty.pcd": ("pcd", b""),
    "no_data_line.pcd": ("pcd", _pcd_header()[:-12] + bytes(120)),
    "size_count_mismatch.pcd": ("pcd", _pcd_header(S="4 4") + bytes(120)),
    "negative_width.pcd": ("pcd", _pcd_header(W="-10", P="-10") + bytes(120)),
    "zero_points.pcd": ("pcd", _pcd_header(W="0", P="0")),
    "huge_points.pcd": ("pcd", _pcd_header(W="99999999999999", P="99999999999999") + bytes(120)),
    "huge_ascii_points.pcd": ("pcd", _pcd_header(W="9999999999", P="9999999999", D="ascii") + b"1 2 3\n"),
    "nan_width.pcd": ("pcd", _pcd_header(W="nan", P="nan") + bytes(120)),
    "float_width.pcd": ("pcd", _pcd_header(W="1e3") + bytes(120)),
    "count_zero.pcd": ("pcd", _pcd_header(C="0 1 1") + bytes(120)),
    "count_two_x.pcd": ("pcd", _pcd_header(C="2 1 1") + bytes(160)),
    "no_xyz_fields.pcd": ("pcd", _pcd_header(F="a b c") + bytes(120)),
    "duplicate_fields.pcd": ("pcd", _pcd_header(F="x x z") + bytes(120)),
    "points_without_value.pcd": ("pcd", _pcd_header(P="") + bytes(120)),
    "unknown_data.pcd": ("pcd", _pcd_header(D="zip") + bytes(120)),
    "unsupported_type.pcd": ("pcd", _pcd_header(T="Q F F") + bytes(120)),
    "binary_header.pcd": ("pcd", b"\xff\xfe" + _NOISE),
    "truncated_binary.pcd": ("pcd", _pcd_header() + bytes(60)),
    "header_only_ascii.pcd": ("pcd", _pcd_header(D="ascii")),
    "all_nan.pcd": ("pcd", _pcd_header() + np.full(30, np.nan, "<f4").tobytes()),
    "all_inf_ascii.pcd": ("pcd", _pcd_header(D="ascii") + b"inf inf inf\n" * 10),
    "compressed_garbage.pcd": ("pcd", _pcd_header(D="binary_compressed") + np.array([50, 120], "<u4").tobytes() + _NOISE[:50]),
    "compressed_huge_size.pcd": ("pcd", _pcd_header(D="binary_compressed") + np.array([2**32 - 1, 120], "<u4").tobytes()),
    "compressed_wrong_size.pcd": ("pcd", _pcd_header(D="binary_compressed") + np.array([50, 7], "<u4").tobytes() + _NOISE[:50]),
    "ascii_text_values.pcd": ("pcd", _pcd_header(D="ascii") + b"a b c\n" * 10),
    "ascii_short_rows.pcd": ("pcd", _pcd_header(D="ascii") + b"1 2\n" * 10),
    "empty.ply": ("pcd", b""),
    "negative_vertex.ply": ("pcd", _ply(b"", n="-5")),
    "huge_vertex_ascii.ply": ("pcd", _ply(b"1 2 3\n", n="99999999999", fmt="ascii")),
    "no_xyz.ply": ("pcd", _ply(b"1\n2\n3\n", fmt="ascii", props="a")),
    "unknown_format.ply": ("pcd", _ply(b"", fmt="zzz")),
    "no_end_header.ply": ("pcd", b"ply\nformat ascii 1.0\nelement vertex 3\n"),
    "truncated_binary.ply": ("pcd", _ply(bytes(20), n="100")),
    "ascii_text_values.ply": ("pcd", _ply(b"a b c\nd e f\ng h i\n", fmt="ascii")),
    "faces_before_vertices.ply": ("pcd", _ply(bytes(10), before=b"element face 2\nproperty list uchar int vertex_indices\n")),
    "not_ply.ply": ("pcd", _NOISE),
    "garbage.xyz": ("pcd", b"hello world\nthis is not a point cloud\n"),
    "unknown_extension.e57": ("pcd", _NOISE),
    "garbage.las": ("pcd", _NOISE),
    "garbage.laz": ("pcd", b"LASF" + _NOISE[:400]),
    "truncated.las": ("pcd", _las(lambda d: bytes(d[: len(d) // 2]))),
    "truncated.laz": ("pcd", _las(lambda d: bytes(d[: len(d) - 300]), laz=True)),
    "count_lies.las": ("pcd", _las(_set_u32(107, 1_000_000_000))),  # LAS 1.2 legacy point count
    "count_lies.laz": ("pcd", _las(_set_u32(107, 1_000_000_000), laz=True)),
    "zero_points.las": ("pcd", _las(_set_u32(107, 0))),
    "data_offset_past_end.las": ("pcd", _las(_set_u32(96, 10_000_000))),
    "compressed_huge_width.pcd": ("pcd", _compressed(_LZF10[:12], 4294967295, S="1 1 1", T="U U U", W="1431655765",
                                                     P="1431655765")),
    "corrupt_lzf_backref.pcd": ("pcd", _compressed(_LZF_BACKREF_FIRST)),
    "corrupt_lzf_short.pcd": ("pcd", _compressed(_LZF_SHORT)),
    "corrupt_lzf_overrun.pcd": ("pcd", _compressed(_LZF10 + _LZF10[:33])),
    "fifo.pcd": ("pcd", _fifo),
    "fifo.obj": ("mesh", _fifo),
    "fifo.bag": ("rosbag", _fifo),
    "dev_zero_link.pcd": ("pcd", _link_to("/dev/zero")),
    "dev_null_link.obj": ("mesh", _link_to("/dev/null")),
    "fifo_in_bag_folder": ("rosbag", {"metadata.yaml": b"rosbag2_bagfile_information: {version: 5}\n", "data.db3": _fifo}),
    "zero_quaternion.bag": ("rosbag", _bag_with_orientation((0.0, 0.0, 0.0, 0.0))),
    "nan_quaternion.bag": ("rosbag", _bag_with_orientation((float("nan"), 0.0, 0.0, 1.0))),
    "passwd_as_map": ("pcd", _PASSWD),
    "folder.pcd": ("pcd", None),
    "garbage.bag": ("rosbag", _NOISE),
    "ros1_header_only.bag": ("rosbag", b"#ROSBAG V2.0\n" + _NOISE[:100]),
    "passwd_as_bag": ("rosbag", _PASSWD),
    "empty.bag": ("rosbag", b""),
    "empty_bag_folder": ("rosbag", None),
    "bad_metadata_bag": ("rosbag", {"metadata.yaml": b"rosbag2_bagfile_information: {version: 99, storage_identifier: xx}\n"}),
    "garbage.mcap": ("rosbag", b"\x89MCAP0\r\n" + _NOISE[:100]),
    "garbage.db3": ("rosbag", b"SQLite format 3\0" + _NOISE[:100]),
    "empty.obj": ("mesh", b""),
    "vertices_only.obj": ("mesh", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n"),
    "nan_vertex.obj": ("mesh", b"v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"),
    "index_out_of_range.obj": ("mesh", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"),
    "negative_index.obj": ("mesh", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -9\n"),
    "zero_area.obj": ("mesh", b"v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n"),
    "face_before_vertices.obj": ("mesh", b"f 1 2 3\nv 0 0 0\nv 1 0 0\nv 0 1 0\n"),
    "face_before_its_vertex.obj": ("mesh", b"v 0 0 0\nv 1 0 0\nf 1 2 3\nv 0 1 0\nf 1 2 3\n"),
    "huge_coordinates.obj": ("mesh", b"v 0 0 0\nv 1e12 0 0\nv 1e12 1e-12 0\nf 1 2 3\n"),  # 0.5 m^2, 1e12 m long
    "garbage.obj": ("mesh", _NOISE),
    "zero_triangles.stl": ("mesh", b"\0" * 80 + np.uint32(0).tobytes()),
    "truncated.stl": ("mesh", b"\0" * 80 + np.uint32(1000).tobytes() + bytes(100)),
    "garbage.glb": ("mesh", b"glTF" + _NOISE[:100]),
    "passwd_as_mesh": ("mesh", _PASSWD),
    "folder_as_mesh": ("mesh", None),
}
# source options a file needs to reach its defect (name -> SourceConfig.options)
SOURCE_OPTIONS: dict[str, dict] = {
    "zero_quaternion.bag": {"pose_topic": "/odom"},
    "nan_quaternion.bag": {"pose_topic": "/odom"},
}
# files that crash the loader or load garbage, pending a fix (xfail in tests/test_bad_inputs.py); none today
SOURCES_NEEDING_FIX: dict[str, str] = {}
# files whose outcome is not deterministic (xfail, non-strict); none today
SOURCES_NONDETERMINISTIC: dict[str, str] = {}


def write_bad_inputs(outdir: str) -> dict[str, dict[str, str]]:
    """Write the corpus into outdir/{workflows,sources}; returns {"workflows": name -> path, "sources": name -> path}."""
    wdir, sdir = os.path.join(outdir, "workflows"), os.path.join(outdir, "sources")
    os.makedirs(wdir, exist_ok=True)
    os.makedirs(sdir, exist_ok=True)
    out: dict[str, dict[str, str]] = {"workflows": {}, "sources": {}}
    for name, text in WORKFLOWS.items():
        p = os.path.join(wdir, f"{name}.yaml")
        with open(p, "wb") as f:
            f.write(text.encode("latin-1") if name == "binary" else text.encode())
        out["workflows"][name] = p
    for name, (_, content) in SOURCES.items():
        p = os.path.join(sdir, name)
        if content is None or isinstance(content, dict):
            os.makedirs(p, exist_ok=True)
            for fname, data in (content or {}).items():
                if callable(data):
                    data(os.path.join(p, fname))
                    continue
                with open(os.path.join(p, fname), "wb") as f:
                    f.write(data)
        elif callable(content):  # a writer (real bags and LAS files, FIFOs, links to devices)
            content(p)
        else:
            with open(p, "wb") as f:
                f.write(content)
        out["sources"][name] = p
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    for group, paths in write_bad_inputs(argv[0]).items():
        for name, path in paths.items():
            print(f"{group}: {name}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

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


_RNG = np.random.default_rng(11)
_NOISE = _RNG.bytes(600)
_PASSWD = b"root:x:0:0:root:/root:/bin/bash\ndaemon:x:1:1:daemon:/usr/sbin:/usr/sbin/nologin\n"

# file name -> (source kind, content); None: an empty folder, {"name": bytes}: a folder with files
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
    "unknown_extension.las": ("pcd", _NOISE),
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
    "huge_coordinates.obj": ("mesh", b"v 0 0 0\nv 1e12 0 0\nv 1e12 1e-12 0\nf 1 2 3\n"),  # 0.5 m^2, 1e12 m long
    "garbage.obj": ("mesh", _NOISE),
    "zero_triangles.stl": ("mesh", b"\0" * 80 + np.uint32(0).tobytes()),
    "truncated.stl": ("mesh", b"\0" * 80 + np.uint32(1000).tobytes() + bytes(100)),
    "garbage.glb": ("mesh", b"glTF" + _NOISE[:100]),
    "passwd_as_mesh": ("mesh", _PASSWD),
    "folder_as_mesh": ("mesh", None),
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
                with open(os.path.join(p, fname), "wb") as f:
                    f.write(data)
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

"""The shard files hold only what the contract allows: every damage kind below is a real HDF5 file
crafted the way an attacker or an unlucky tool would, with its manifest checksum (and size) updated so
only the damage itself can give it away. `allocgen validate` (the real CLI entry point) reports each one
on a line naming the shard, in seconds and on lines of bounded length; the reader refuses each one it
cannot serve as stored data with a ShardReadError naming the shard, and never reads past it.

Hard links of the shard file itself (a second name outside the folder) are not covered: a file's other
names are not visible from inside the folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from allocgen.pipeline.cli import main as cli_main
from allocgen.storage.atomic import sha256_file
from allocgen.storage.dataset import ShardDataset, ShardReadError
from allocgen.storage.manifest import Manifest
from allocgen.storage.shard import ShardMeta, read_shard, write_shard_arrays
from allocgen.storage.validate import MAX_LINE
from synthetic import make_dataset

REPO = Path(__file__).resolve().parent.parent
SHARD = "shards/s0001.h5"
SECONDS = 10.0  # every check of one damaged folder, validate or reader


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("pristine") / "ds"
    make_dataset(folder, n_shards=3, n_tiles=2, per_tile=6, M_max=5, F_max=20, compression="none", seed=2)
    return folder


@pytest.fixture()
def ds(pristine: Path, tmp_path: Path) -> Path:
    folder = tmp_path / "ds"
    shutil.copytree(pristine, folder)
    return folder


def _validate(folder: Path) -> tuple[int, list[str], float]:
    """`allocgen validate FOLDER` in-process: (exit code, output lines, seconds)."""
    out, err = io.StringIO(), io.StringIO()
    t0 = time.monotonic()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli_main(["validate", str(folder)])
    return rc, (out.getvalue() + err.getvalue()).splitlines(), time.monotonic() - t0


def _refresh(folder: Path, rel: str = SHARD, size: bool = True) -> None:
    """Record the damaged file's checksum (and size) in the manifest: only the damage can give it away."""
    m = Manifest.load(folder)
    e = next(e for e in m.shards if e["path"] == rel)
    e["sha256"] = sha256_file(folder / rel)
    if size:
        e["bytes"] = (folder / rel).stat().st_size
    m.save(folder)


def _h5(edit: Callable[[h5py.File, Path], str]) -> Callable[[Path], str]:
    def apply(folder: Path) -> str:
        with h5py.File(folder / SHARD, "r+") as f:
            phrase = edit(f, folder)
        _refresh(folder)
        return phrase
    return apply


def _moved(f: h5py.File, name: str) -> np.ndarray:
    """Remove dataset `name`, returning its data."""
    a = f[name][()]
    del f[name]
    return a


# ----------------------------------------------------------------------------- links, virtual, external

def external_link(f: h5py.File, folder: Path) -> str:
    """/samples/hpolys lives in another file: editing that file would change the data unnoticed."""
    src = folder.parent / "elsewhere.h5"
    with h5py.File(src, "w") as g:
        g["hpolys"] = _moved(f, "samples/hpolys")
    f["samples/hpolys"] = h5py.ExternalLink(str(src), "/hpolys")
    return "/samples/hpolys: external link to"


def soft_link(f: h5py.File, folder: Path) -> str:
    f["samples/ref_times_real"] = _moved(f, "samples/ref_times")
    f["samples/ref_times"] = h5py.SoftLink("/samples/ref_times_real")
    return "/samples/ref_times: soft link to /samples/ref_times_real"


def soft_link_group(f: h5py.File, folder: Path) -> str:
    f["more"] = h5py.SoftLink("/samples")
    return "/more: soft link to /samples"


def hard_link_alias(f: h5py.File, folder: Path) -> str:
    """/samples/objective is /samples/total_time under a second name (same dtype and shape)."""
    del f["samples/objective"]
    f["samples/objective"] = f["samples/total_time"]
    return "the same object as"


def virtual_dataset(f: h5py.File, folder: Path) -> str:
    """/samples/coeffs mapped from a file that does not exist: HDF5 reads the fill value (zeros)."""
    a = _moved(f, "samples/coeffs")
    layout = h5py.VirtualLayout(shape=a.shape, dtype=a.dtype)
    layout[...] = h5py.VirtualSource(str(folder.parent / "missing.h5"), "coeffs", shape=a.shape)
    f["samples"].create_virtual_dataset("coeffs", layout, fillvalue=0)
    return "/samples/coeffs: virtual dataset"


def external_storage(f: h5py.File, folder: Path) -> str:
    """/samples/coeffs' bytes in a raw file outside the shard."""
    a = _moved(f, "samples/coeffs")
    raw = folder.parent / "coeffs.bin"
    raw.write_bytes(a.tobytes())
    f["samples"].create_dataset("coeffs", shape=a.shape, dtype=a.dtype, external=[(str(raw), 0, a.nbytes)])
    return "/samples/coeffs: data stored in external file(s)"


# ----------------------------------------------------------------------------- sizes and storage

def oversize_chunked(f: h5py.File, folder: Path) -> str:
    """The 213 KB shard declaring /tiles/points of shape (1e10, 3): no chunk is stored."""
    del f["tiles/points"]
    f["tiles"].create_dataset("points", shape=(10**10, 3), dtype=np.float32, chunks=(1 << 16, 3))
    return "/tiles/points: shape (10000000000, 3) needs 152588 chunks, 0 stored"


def oversize_contiguous(f: h5py.File, folder: Path) -> str:
    del f["tiles/points"]
    f["tiles"].create_dataset("points", shape=(10**10, 3), dtype=np.float32)
    return "/tiles/points: shape (10000000000, 3) declares 120000000000 bytes, 0 stored"


def oversize_compressed(f: h5py.File, folder: Path) -> str:
    """A 'compressed' chunk of 20 bytes claiming to expand to 48 MB (a decompression bomb's header)."""
    del f["tiles/points"]
    d = f["tiles"].create_dataset("points", shape=(1 << 22, 3), dtype=np.float32, chunks=(1 << 22, 3),
                                  compression="gzip")
    d.id.write_direct_chunk((0, 0), b"\x78\x9c" + bytes(18))
    return "/tiles/points: shape (4194304, 3) (50331648 bytes) from 20 stored bytes"


def unwritten_chunk(f: h5py.File, folder: Path) -> str:
    """/samples/coeffs chunked by 4 rows with its last chunk never written: it would read as zeros."""
    a = _moved(f, "samples/coeffs")
    d = f["samples"].create_dataset("coeffs", shape=a.shape, dtype=a.dtype, chunks=(4,) + a.shape[1:])
    n = -(-len(a) // 4)
    d[: (n - 1) * 4] = a[: (n - 1) * 4]
    return f"/samples/coeffs: shape {a.shape} needs {n} chunks, {n - 1} stored"


def many_objects(f: h5py.File, folder: Path) -> str:
    g = f.create_group("junk")
    for i in range(4100):
        g.create_group(str(i))
    return "more than 4096 groups and datasets"


def foreign_filter(f: h5py.File, folder: Path) -> str:
    a = _moved(f, "samples/ref_times")
    f["samples"].create_dataset("ref_times", data=a, chunks=(6, a.shape[1]), scaleoffset=2)
    return "/samples/ref_times: HDF5 filter 6 not allowed"


def appended_bytes(folder: Path) -> str:
    """Bytes appended after the HDF5 data (HDF5 ignores them); the checksum updated, the size not."""
    with open(folder / SHARD, "ab") as fh:
        fh.write(b"\0" * 4096)
    _refresh(folder, size=False)
    return "bytes, manifest says"


def fifo(folder: Path) -> str:
    """A FIFO where the shard was: opening it for reading would block forever."""
    (folder / SHARD).unlink()
    os.mkfifo(folder / SHARD)
    return "not a regular file"


# ----------------------------------------------------------------------------- attributes

def huge_attribute(f: h5py.File, folder: Path) -> str:
    """A 20 MB shard_id (the issue's was 200 MB): no line of that length, no 20 MB read for a message."""
    f.attrs["shard_id"] = "s" * (20 << 20)
    return "attribute shard_id: 20971520 bytes of text, at most 65536 allowed"


def huge_fixed_attribute(folder: Path) -> str:
    """A 1 MB fixed-size attribute (dense attribute storage, HDF5 1.8+ object headers)."""
    with h5py.File(folder / SHARD, "r+", libver="latest") as f:
        f.create_group("notes").attrs["text"] = np.frombuffer(b"m" * (1 << 20), dtype="S1")
    _refresh(folder)
    return "/notes/@text: 1048576 bytes, at most 65536 allowed; not read"


def nan_attribute(f: h5py.File, folder: Path) -> str:
    f.attrs["w_t"] = float("nan")  # NaN passes every JSON Schema bound and every objective comparison
    return "attribute w_t: nan not finite"


def extra_root_attribute(f: h5py.File, folder: Path) -> str:
    """A root attribute only this shard has (as a build with a newer label setting would write)."""
    f.attrs["future_setting"] = 3
    return "attribute future_setting = 3, other shards do not have it"


def other_settings(folder: Path) -> str:
    """A shard of a build with another w_t (consistent in itself: objective recomputed, validates alone),
    put at s0001's name with the manifest's checksum and size updated."""
    p = folder / SHARD
    data = read_shard(p)
    meta = dataclasses.replace(ShardMeta.from_attrs(data["attrs"]), w_t=9.0)
    s = data["samples"]
    s["objective"] = (s["control_effort"].astype(np.float64) + 9.0 * s["total_time"]).astype(np.float32)
    p.unlink()
    write_shard_arrays(p, meta, {k: data[k] for k in ("tiles", "samples", "rejects")})
    _refresh(folder)
    return "attribute w_t = 9.0, other shards have 17.5"


def other_keys(folder: Path) -> str:
    """The manifest entry's stage keys are not the ones the shard was built from."""
    m = Manifest.load(folder)
    m.shard("s0001")["keys"] = {"labels": "another-build"}
    m.save(folder)
    return "stage keys attribute differs from the manifest entry (stages ['labels'])"


def duplicate_id(folder: Path) -> str:
    """A copy of s0000 listed under s0000's id at another path (the reader served it twice)."""
    shutil.copy(folder / "shards/s0000.h5", folder / "shards/s0000b.h5")
    m = Manifest.load(folder)
    m.shards.append(dict(m.shard("s0000"), path="shards/s0000b.h5"))
    m.save(folder)
    return "duplicate shard id 's0000'"


def copied_shard(folder: Path) -> str:
    """s0000's file copied over s0001, checksum and size updated: its samples would be served twice."""
    shutil.copy(folder / "shards/s0000.h5", folder / SHARD)
    _refresh(folder)
    return "shard_id attribute 's0000' != manifest id 's0001'"


def listed_twice(folder: Path) -> str:
    m = Manifest.load(folder)
    m.shards.append(dict(m.shard("s0001"), id="s0009"))
    m.save(folder)
    return "listed twice in manifest"


# kind -> damage (returns the phrase of validate's line); the reader refuses every one
DAMAGES: dict[str, Callable[[Path], str]] = {
    "external_link": _h5(external_link),
    "soft_link": _h5(soft_link),
    "soft_link_group": _h5(soft_link_group),
    "hard_link_alias": _h5(hard_link_alias),
    "virtual_dataset": _h5(virtual_dataset),
    "external_storage": _h5(external_storage),
    "oversize_chunked": _h5(oversize_chunked),
    "oversize_contiguous": _h5(oversize_contiguous),
    "oversize_compressed": _h5(oversize_compressed),
    "unwritten_chunk": _h5(unwritten_chunk),
    "many_objects": _h5(many_objects),
    "foreign_filter": _h5(foreign_filter),
    "appended_bytes": appended_bytes,
    "fifo": fifo,
    "huge_attribute": _h5(huge_attribute),
    "huge_fixed_attribute": huge_fixed_attribute,
    "nan_attribute": _h5(nan_attribute),
    "extra_root_attribute": _h5(extra_root_attribute),
    "other_settings": other_settings,
    "other_keys": other_keys,
    "duplicate_id": duplicate_id,
    "copied_shard": copied_shard,
    "listed_twice": listed_twice,
}
# damage reported on a manifest line rather than on the shard's own line
MANIFEST_LINE = {"duplicate_id"}


@pytest.mark.e2e
@pytest.mark.parametrize("kind", sorted(DAMAGES))
def test_validate_reports_the_damage(ds: Path, kind: str) -> None:
    rc, lines, _ = _validate(ds)
    assert rc == 0, lines
    phrase = DAMAGES[kind](ds)
    rc, lines, seconds = _validate(ds)
    assert rc == 1, lines
    where = "manifest.json:" if kind in MANIFEST_LINE else f"{SHARD}:"
    assert any(line.startswith(where) and phrase in line for line in lines), f"{kind}: no {where} line with {phrase!r} in {lines}"
    assert not any(line.startswith(("shards/s0000.h5:", "shards/s0002.h5:")) for line in lines), f"{kind}: a clean shard blamed: {lines}"
    assert all(len(line) <= MAX_LINE + 40 for line in lines), [len(line) for line in lines]
    assert seconds < SECONDS, f"{kind}: validate took {seconds:.1f} s"


def _read_in_subprocess(folder: Path, verify: str | None) -> subprocess.CompletedProcess:
    """Open and read every sample in a fresh interpreter (a reader blocked on a FIFO is killed by the timeout)."""
    code = ("import sys, numpy as np\nfrom allocgen.storage.dataset import ShardDataset\n"
            f"ds = ShardDataset(sys.argv[1], verify={verify!r})\nds.get_batch(np.arange(len(ds)))\nprint(len(ds))")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-c", code, str(folder)], capture_output=True, text=True, timeout=60,
                          cwd=REPO, env=env)


@pytest.mark.parametrize("kind,verify", [(k, v) for k in sorted(DAMAGES) for v in (None, "sha256")
                                         if not (k == "fifo" and v)])  # a FIFO is refused before any read
def test_reader_refuses_the_damage(ds: Path, kind: str, verify: str | None) -> None:
    """Each kind is refused at open (cheap checks; the checksum was updated, so sha256 adds nothing here),
    naming the shard or the manifest, in one line."""
    DAMAGES[kind](ds)
    if kind == "fifo":
        r = _read_in_subprocess(ds, verify)
        assert r.returncode == 1 and "ShardReadError" in r.stderr and f"{SHARD}: not a regular file" in r.stderr, r.stderr
        return
    t0 = time.monotonic()
    with pytest.raises(ShardReadError) as info:
        d = ShardDataset(ds, verify=verify)
        d.get_batch(np.arange(len(d)))
    msg = str(info.value)
    assert time.monotonic() - t0 < SECONDS
    assert ("manifest.json" if kind in MANIFEST_LINE else SHARD) in msg, msg
    assert "\n" not in msg and len(msg) <= MAX_LINE + 200, msg[:500]


@pytest.mark.e2e
def test_validate_and_reader_accept_the_clean_folder(ds: Path) -> None:
    """The control for the kinds above."""
    assert _validate(ds)[0] == 0
    for verify in (None, "sha256"):
        d = ShardDataset(ds, verify=verify)
        b = d.get_batch(np.arange(len(d)))
        assert len(d) == 36 and b["index"].tolist() == list(range(36))


def test_reader_sha256_catches_changed_bytes(ds: Path) -> None:
    """A byte flipped in data the cheap checks cannot see (same size, structure, attributes): only the
    checksum finds it, and only when asked."""
    p = ds / SHARD
    with h5py.File(p, "r") as f:
        off = f["samples/coeffs"].id.get_offset()
    raw = bytearray(p.read_bytes())
    raw[off + 8] ^= 0x01  # a low mantissa bit of a coefficient: still finite
    p.write_bytes(bytes(raw))
    ShardDataset(ds).get_batch([0])
    with pytest.raises(ShardReadError, match=f"{SHARD}: checksum mismatch"):
        ShardDataset(ds, verify="sha256")


# ----------------------------------------------------------------------------- manifest errors named

def _manifest_text(ds: Path, text: str | bytes) -> None:
    p = ds / "manifest.json"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())


def _manifest_with(ds: Path, edit: Callable[[dict], None]) -> None:
    d = json.loads((ds / "manifest.json").read_text())
    edit(d)
    _manifest_text(ds, json.dumps(d))


@pytest.mark.e2e
@pytest.mark.parametrize("case,phrase", [
    ("no_path", "manifest.json: shards/1: 'path' is a required property"),
    ("shards_not_list", "manifest.json: shards: 7 is not of type 'array'"),
    ("path_not_string", "manifest.json: shards/1/path: 5 is not of type 'string'"),
    ("count_not_int", "manifest.json: shards/1/n_samples: 'many' is not of type 'integer'"),
    ("deep", "manifest.json: not valid JSON: nested too deeply"),
    ("bom", "manifest.json: not valid JSON: starts with a UTF-8 byte order mark"),
])
def test_reader_names_manifest_and_key(ds: Path, case: str, phrase: str) -> None:
    """Today: bare KeyError 'path', TypeError, RecursionError, a BOM's JSONDecodeError."""
    if case == "no_path":
        _manifest_with(ds, lambda d: d["shards"][1].pop("path"))
    elif case == "shards_not_list":
        _manifest_with(ds, lambda d: d.__setitem__("shards", 7))
    elif case == "path_not_string":
        _manifest_with(ds, lambda d: d["shards"][1].__setitem__("path", 5))
    elif case == "count_not_int":
        _manifest_with(ds, lambda d: d["shards"][1].__setitem__("n_samples", "many"))
    elif case == "deep":
        text = (ds / "manifest.json").read_text()
        _manifest_text(ds, text.replace('"workflow": {', '"workflow": {"x": ' + "[" * 100000 + "]" * 100000 + ",", 1))
    elif case == "bom":
        _manifest_text(ds, b"\xef\xbb\xbf" + (ds / "manifest.json").read_bytes())
    with pytest.raises(ShardReadError) as info:
        ShardDataset(ds)
    msg = str(info.value)
    assert phrase in msg and "\n" not in msg, msg
    rc, lines, _ = _validate(ds)
    assert rc == 1 and any(line.startswith("manifest.json:") for line in lines), lines


# ----------------------------------------------------------------------------- after open; layout

def test_reader_refuses_a_shard_replaced_after_open(ds: Path) -> None:
    """A shard file replaced (another inode) after the dataset was opened is refused when next opened,
    not read through offsets found in the old file."""
    d = ShardDataset(ds, max_open_shards=1)
    d.get_batch(np.arange(len(d)))
    tmp = ds / "shards" / "new.tmp"
    shutil.copy(ds / "shards/s0002.h5", tmp)
    os.replace(tmp, ds / SHARD)
    d.get_batch(np.arange(0, 12))  # s0000 (12 samples a shard): the only open one
    with pytest.raises(ShardReadError, match=f"{SHARD}: changed since the dataset was opened"):
        d.get_batch(np.arange(12, 24))


def _layout_damage(kind: str) -> Callable[[Path], None]:
    def edit(f: h5py.File, folder: Path) -> str:
        if kind == "wrong_shape":
            f["samples/hpolys_"] = _moved(f, "samples/hpolys")[:, :, :-1]
            f.move("samples/hpolys_", "samples/hpolys")
        elif kind == "wrong_dtype":
            f["samples/coeffs"] = _moved(f, "samples/coeffs").astype(np.float32)
        elif kind == "missing_dataset":
            del f["samples/coeffs"]
        elif kind == "wrong_rows":
            f["samples/n_faces"] = _moved(f, "samples/n_faces")[:-1]
        elif kind == "bad_kappa":
            f.attrs["kappa"] = 5
        return kind
    return _h5(edit)


@pytest.mark.parametrize("kind", ["wrong_shape", "wrong_dtype", "missing_dataset", "wrong_rows", "bad_kappa"])
def test_reader_refuses_layout_damage_in_a_later_shard(ds: Path, kind: str) -> None:
    """The JSON Schema runs once per layout at open; a later shard with the first one's layout signature
    still gets its shapes and attribute values checked (here s0001, after a clean s0000)."""
    _layout_damage(kind)(ds)
    with pytest.raises(ShardReadError, match=SHARD):
        ShardDataset(ds)


def _label_damage(kind: str) -> Callable[[Path], None]:
    def edit(f: h5py.File, folder: Path) -> str:
        s = f["samples"]
        M = s["n_segments"][()]
        r = int(np.flatnonzero((M >= 2) & (M < 5))[0])
        name, index, value = {
            "stop_token": ("stop_tokens", (r, 0), 1),
            "time_past_m": ("ref_times", (r, 4), 0.5),
            "time_not_positive": ("ref_times", (r, 0), -0.1),
            "faces_past_m": ("n_faces", (r, 4), 6),
            "total_time": ("total_time", (r,), 99.0),
        }[kind]
        a = s[name][()]
        a[index] = value
        s[name][...] = a
        return f"/samples/{name} row {r}"
    return _h5(edit)


@pytest.mark.parametrize("kind", ["stop_token", "time_past_m", "time_not_positive", "faces_past_m", "total_time"])
def test_reader_refuses_inconsistent_masks_and_labels(ds: Path, kind: str) -> None:
    """What a training job uses besides the big arrays (stop tokens, times, face counts, total time) is
    checked against n_segments when first read (the checksum was updated: only the values tell)."""
    phrase = _label_damage(kind)(ds)
    d = ShardDataset(ds)
    with pytest.raises(ShardReadError, match=f"{SHARD}: {phrase}"):
        d.get_batch([0])

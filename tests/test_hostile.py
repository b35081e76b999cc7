"""The hostile tier (issue 25): a dataset folder is data someone else may have written.

- ids from a manifest never become file names unchecked: an id that is not the schema's id pattern is refused
  by every command and the reader, and nothing is written outside the folders the user named;
- every reader of a shard goes through one checked open (no links, virtual or external data, FIFOs, absurd
  declared sizes), `show` and `report` included;
- deletes inside the folder go through an open handle of DIR/shards, so swapping `shards` for a symlink while a
  build recovers never deletes a file outside (a swapping process, a bounded number of tries);
- temporaries live in a folder only allocgen writes (`.allocgen-tmp`), so a user's file named like one is never
  deleted, and a killed writer's are recovered by the next run;
- every file read is a regular file of bounded size: FIFOs and /dev/zero are refused at once, never read.

Each test is bounded in time (a FIFO that blocked would hang: those run in a subprocess with a timeout).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import cli as run
from helpers import one_line_error, random_workflow
from synthetic import make_dataset

pytestmark = pytest.mark.e2e
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("hostile") / "ds"
    make_dataset(folder, n_shards=2, n_tiles=2, per_tile=3, M_max=5, F_max=20, seed=4)
    return folder


@pytest.fixture()
def around(pristine: Path, tmp_path: Path) -> Path:
    """tmp/a/b/c/{ds, cwd, wf.yaml}: a dataset three folders deep, so '../..' ids land inside tmp."""
    root = tmp_path / "a" / "b" / "c"
    root.mkdir(parents=True)
    shutil.copytree(pristine, root / "ds")
    (root / "cwd").mkdir()
    (root / "wf.yaml").write_text(random_workflow("hostile", seed=1, n_tiles=2, per_tile=2))
    return root


def files_under(top: Path) -> set[str]:
    return {str(p.relative_to(top)) for p in top.rglob("*")}


def edit_manifest(ds: Path, edit) -> dict:
    m = json.loads((ds / "manifest.json").read_text())
    edit(m)
    (ds / "manifest.json").write_text(json.dumps(m))
    return m


CLI = "import sys; from allocgen.pipeline.cli import main; sys.exit(main(sys.argv[1:]))"


def cli_subprocess(*argv: str, timeout: float = 120, memory_limit: bool = False) -> subprocess.CompletedProcess:
    """The CLI in a fresh interpreter with a timeout (and, `memory_limit`, 2 GB of address space): a read that blocks
    (a FIFO) or never ends (/dev/zero) fails the test instead of hanging it or eating the machine's memory."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))

    return subprocess.run([sys.executable, "-c", CLI, *map(str, argv)], capture_output=True, text=True, timeout=timeout,
                          preexec_fn=limit if memory_limit else None)


# ----------------------------------------------------------------------------- 1. ids are not file names

ID_COMMANDS = {  # argv; {wf} {ds} {id} {out}
    "validate": ["validate", "{ds}"],
    "info": ["info", "{ds}"],
    "plan": ["plan", "{wf}", "--out", "{ds}"],
    "build": ["build", "{wf}", "--out", "{ds}", "--workers", "1", "--quiet"],
    "regen": ["regen", "{ds}", "--shard", "{id}", "--workers", "1", "--quiet"],
    "report": ["report", "{ds}", "--out", "{out}"],
    "show": ["show", "{ds}", "--sample", "{id}:0"],
}


@pytest.mark.parametrize("kind", ["dotdot", "absolute", "dot"])
@pytest.mark.parametrize("command", sorted(ID_COMMANDS))
def test_an_id_that_is_a_path_is_refused_by_every_command(around: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                          command: str, kind: str) -> None:
    """On main, `report` wrote its thumbnail `gallery/{id}-0.png` and `show` (no --out) `{id}-0.png` wherever the id
    pointed (exit 0); info and plan accepted the manifest."""
    ds = around / "ds"
    bad = {"dotdot": "../../../PWNED", "absolute": str(tmp_path / "ABS_PWNED"), "dot": ".."}[kind]
    edit_manifest(ds, lambda m: m["shards"][1].update(id=bad))  # its path stays valid
    monkeypatch.chdir(around / "cwd")
    before = files_under(tmp_path)
    argv = [a.format(wf=around / "wf.yaml", ds=ds, id=bad, out=around / "rep") for a in ID_COMMANDS[command]]
    rc, out, err = run(*argv)
    new = files_under(tmp_path) - before
    assert not [p for p in new if "PWNED" in p or p.endswith("-0.png")], new
    assert rc == 1, (rc, out, err)
    text = out if command == "validate" else err
    line = text if command == "validate" else one_line_error(err)
    assert "shards/1/id" in line, text


def test_the_reader_refuses_an_id_that_is_a_path(around: Path) -> None:
    from allocgen.storage.dataset import ShardDataset, ShardReadError

    ds = around / "ds"
    edit_manifest(ds, lambda m: m["shards"][0].update(id=".."))
    with pytest.raises(ShardReadError, match="shards/0/id"):
        ShardDataset(ds)


def test_safe_file_stem_is_the_one_gate() -> None:
    from allocgen.storage.paths import UnsafePath, safe_file_stem

    assert safe_file_stem("sim-0000") == "sim-0000" and safe_file_stem("a.b_c") == "a.b_c"
    for bad in ("", ".", "..", "a/b", "/abs", "x\\y", "a\x00", "é", "x" * 201, 3, None):
        with pytest.raises(UnsafePath):
            safe_file_stem(bad)


# ----------------------------------------------------------------------------- 2. one checked open for every reader

def _moved(f, name: str):
    a = f[name][()]
    del f[name]
    return a


def external_link(f, outside: Path) -> None:
    """/samples/hpolys in a valid HDF5 file outside the folder (show and report followed it on main)."""
    import h5py

    with h5py.File(outside / "ext.h5", "w") as g:
        g["hpolys"] = _moved(f, "samples/hpolys")
    f["samples/hpolys"] = h5py.ExternalLink(str(outside / "ext.h5"), "/hpolys")


def virtual_dataset(f, outside: Path) -> None:
    import h5py

    a = _moved(f, "samples/coeffs")
    with h5py.File(outside / "vds.h5", "w") as g:
        g["coeffs"] = a
    layout = h5py.VirtualLayout(shape=a.shape, dtype=a.dtype)
    layout[...] = h5py.VirtualSource(str(outside / "vds.h5"), "coeffs", shape=a.shape)
    f["samples"].create_virtual_dataset("coeffs", layout)


def external_storage(f, outside: Path) -> None:
    a = _moved(f, "samples/coeffs")
    (outside / "coeffs.bin").write_bytes(a.tobytes())
    f["samples"].create_dataset("coeffs", shape=a.shape, dtype=a.dtype, external=[(str(outside / "coeffs.bin"), 0, a.nbytes)])


def soft_link(f, outside: Path) -> None:
    f["samples/ref_times_real"] = _moved(f, "samples/ref_times")
    import h5py

    f["samples/ref_times"] = h5py.SoftLink("/samples/ref_times_real")


def huge_m_max(f, outside: Path) -> None:
    """M_max = 2**40: on main `report` died with MemoryError allocating its segment histogram (8 TiB)."""
    f.attrs["M_max"] = 2**40


H5_DAMAGES = {"external_link": external_link, "virtual_dataset": virtual_dataset, "external_storage": external_storage,
              "soft_link": soft_link, "huge_m_max": huge_m_max}


def damage(ds: Path, rel: str, kind: str, outside: Path) -> None:
    """Apply a damage to shard `rel` and record its new checksum and size, so only the damage gives it away."""
    import h5py

    from allocgen.storage.atomic import sha256_file

    if kind == "fifo":
        (ds / rel).unlink()
        os.mkfifo(ds / rel)
        return
    with h5py.File(ds / rel, "r+") as f:
        H5_DAMAGES[kind](f, outside)

    def fix(m: dict) -> None:
        e = next(e for e in m["shards"] if e["path"] == rel)
        e["sha256"], e["bytes"] = sha256_file(ds / rel), (ds / rel).stat().st_size
    edit_manifest(ds, fix)


@pytest.mark.parametrize("kind", sorted(H5_DAMAGES) + ["fifo"])
def test_show_refuses_what_validate_refuses(around: Path, tmp_path: Path, kind: str) -> None:
    """On main `show` followed external links and virtual datasets into files outside the folder, exit 0
    (strace: openat of the outside file), and blocked on a FIFO."""
    ds = around / "ds"
    damage(ds, "shards/s0001.h5", kind, tmp_path)
    argv = ("show", str(ds), "--sample", "s0001:0", "--out", str(tmp_path / "s.png"))
    if kind == "fifo":  # in a subprocess: on main it blocked
        r = cli_subprocess(*argv, timeout=120)
        rc, err = r.returncode, r.stderr
    else:
        rc, _, err = run(*argv)
    assert rc == 1, (rc, err)
    one_line_error(err, "shards/s0001.h5")
    assert not (tmp_path / "s.png").exists()


def test_report_lists_damaged_shards_as_unreadable_and_never_allocates_their_claims(pristine: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    make_dataset(ds, n_shards=4, n_tiles=1, per_tile=3, M_max=5, F_max=20, seed=5)
    outside = tmp_path / "outside"
    outside.mkdir()
    kinds = {"shards/s0001.h5": "external_link", "shards/s0002.h5": "virtual_dataset", "shards/s0003.h5": "huge_m_max"}
    for rel, kind in kinds.items():
        damage(ds, rel, kind, outside)
    rc, out, err = run("report", str(ds), "--out", str(tmp_path / "rep"))
    assert rc == 0 and "FAILS validation" in out, (out, err)
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    unread = rep["validation"]["unreadable_shards"]
    assert sorted(line.split(":")[0] for line in unread) == sorted(kinds), unread
    assert rep["dataset"]["n_samples_read"] == 3  # s0000's samples only


def test_every_reader_goes_through_the_checked_open(around: Path, tmp_path: Path) -> None:
    """read_shard (relabel, rewrite), the summary readers (report, show) and the reader refuse an external link."""
    from allocgen.storage.dataset import ShardDataset
    from allocgen.storage.shard import read_shard
    from allocgen.storage.summary import ShardUnreadable, open_dataset, read_sample, read_shard_numbers
    from allocgen.storage.validate import ShardOpenError

    ds = around / "ds"
    damage(ds, "shards/s0001.h5", "external_link", tmp_path)
    with pytest.raises(ShardOpenError, match="external link"):
        read_shard(ds / "shards/s0001.h5")
    ref = open_dataset(ds).shard("s0001")
    for read in (lambda: read_shard_numbers(ref), lambda: read_sample(ref, 0)):
        with pytest.raises(ShardUnreadable, match="shards/s0001.h5: /samples/hpolys: external link"):
            read()
    with pytest.raises(ValueError, match="external link"):
        ShardDataset(ds)


# ----------------------------------------------------------------------------- 3. deletes through an open handle

SWAPPER = """
import ctypes, os, sys, time
libc = ctypes.CDLL(None, use_errno=True)
a, b, seconds = os.fsencode(sys.argv[1]), os.fsencode(sys.argv[2]), float(sys.argv[3])
end, n = time.monotonic() + seconds, 0
print("started", flush=True)
while time.monotonic() < end:
    if libc.renameat2(-100, a, -100, b, 2) != 0:  # AT_FDCWD, RENAME_EXCHANGE
        sys.exit("renameat2: " + os.strerror(ctypes.get_errno()))
    n += 1
if n % 2:
    libc.renameat2(-100, a, -100, b, 2)  # leave both names as they were
print(n)
"""


@pytest.mark.parametrize("where", ["shards", "sub"])
def test_recover_deletes_nothing_outside_while_a_folder_is_swapped_for_a_symlink(tmp_path: Path, where: str) -> None:
    """A build's recovery deletes the staged files; another process swaps DIR/shards (or DIR/shards/sub) with a
    symlink to an outside folder holding files of the same names (renameat2 RENAME_EXCHANGE in a loop). On main the
    path gate resolved and checked the path, then the caller unlinked it by name: outside files were deleted
    (137 of 1,500 tries in the issue). Now every delete is relative to a handle of DIR/shards opened without
    following a symlink, and staged paths in sub-folders are refused."""
    from allocgen.pipeline.landing import ManifestKeeper
    from allocgen.pipeline.workflow import load_workflow
    from allocgen.storage.manifest import Manifest
    from allocgen.storage.paths import ManifestError

    ds, outside = tmp_path / "ds", tmp_path / "outside"
    inner = ds / "shards" if where == "shards" else ds / "shards" / "sub"
    inner.mkdir(parents=True)
    outside.mkdir()
    (tmp_path / "wf.yaml").write_text(random_workflow("race", seed=1, n_tiles=1, per_tile=1))
    wf = load_workflow(tmp_path / "wf.yaml")
    Manifest(name="race").save(ds)
    n = 1500
    names = [f"x{i:04d}.h5" for i in range(n)]
    for name in names:
        (inner / name).write_bytes(b"staged")
        (outside / name).write_bytes(b"outside")
    link = inner.parent / f"{inner.name}-link"
    link.symlink_to(outside)
    rel = "shards/" if where == "shards" else "shards/sub/"
    keeper = ManifestKeeper(ds, wf)
    swapper = subprocess.Popen([sys.executable, "-c", SWAPPER, str(inner), str(link), "3"], stdout=subprocess.PIPE, text=True)
    try:
        assert swapper.stdout is not None and swapper.stdout.readline().strip() == "started"
        tries = refused = 0
        for name in names:
            if swapper.poll() is not None:
                break
            keeper.manifest.staging = [rel + name]  # as a killed build left it (saved: the same, with an fsync)
            tries += 1
            try:
                keeper.recover()
            except (ManifestError, OSError):
                refused += 1  # the gate saw the symlink, or the handle refused to enter it
    finally:
        out, _ = swapper.communicate(timeout=60)
    assert swapper.returncode == 0, out
    assert inner.is_dir() and not inner.is_symlink() and link.is_symlink()
    lost = [name for name in names if not (outside / name).exists()]
    assert tries >= 100, tries
    assert lost == [], f"{len(lost)} outside files deleted in {tries} tries"
    if where == "shards":  # the real staged files were deleted meanwhile (the test exercised deletes)
        assert sum(not (inner / name).exists() for name in names[:tries]) > 0
    else:  # staged paths in sub-folders are refused: nothing there is a build's
        assert refused == tries


# ----------------------------------------------------------------------------- 4. temporaries carry a marker

def _dead_pid() -> int:
    p = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    return int(p.stdout)


def test_a_users_file_named_like_a_temporary_is_never_deleted(around: Path) -> None:
    """On main a build's recovery (every build, relabels included) deleted `shards/.mine.h5.tmp-123-abcdef`."""
    from allocgen.pipeline.landing import ManifestKeeper
    from allocgen.pipeline.workflow import load_workflow

    ds = around / "ds"
    mine = ds / "shards" / ".mine.h5.tmp-123-abcdef"
    mine.write_bytes(b"the user's")
    stale = ds / "shards" / ".allocgen-tmp" / f"{_dead_pid()}-0badf00d.s0000-0123456789.h5"
    stale.parent.mkdir()
    stale.write_bytes(b"half a shard")
    ManifestKeeper(ds, load_workflow(around / "wf.yaml")).recover()
    assert mine.read_bytes() == b"the user's"
    assert not stale.exists() and not stale.parent.exists(), "a killed writer's temporary is recovered"
    rc, out, _ = run("validate", str(ds))
    assert rc == 1 and out.strip().splitlines() == [
        "shards/.mine.h5.tmp-123-abcdef: not listed in manifest (not a shard file; left alone)"], out


def test_a_killed_report_leaves_nothing_the_next_report_keeps(pristine: Path, tmp_path: Path) -> None:
    """On main a report killed while drawing left `.rep.tmp-PID` next to its folder, and no later report removed it."""
    import signal
    import time

    ds = tmp_path / "ds"
    shutil.copytree(pristine, ds)
    work = tmp_path / "work"
    work.mkdir()
    code = "import sys; from allocgen.pipeline.cli import main; sys.exit(main(sys.argv[1:]))"
    p = subprocess.Popen([sys.executable, "-c", code, "report", str(ds), "--out", str(work / "rep")],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and p.poll() is None and not any(q.name.startswith(".") for q in work.iterdir()):
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    assert any(q.name.startswith(".") for q in work.iterdir()), "the report was killed while writing"
    (work / "rep-notes.tmp-1").write_text("mine")  # a user's file that looks like a temporary
    rc, out, err = run("report", str(ds), "--out", str(work / "rep"))
    assert rc == 0, err
    assert sorted(q.name for q in work.iterdir()) == ["rep", "rep-notes.tmp-1"]


# ----------------------------------------------------------------------------- 5. regular files of bounded size

@pytest.mark.parametrize("what", ["dev_zero", "fifo"])
def test_a_workflow_that_is_not_a_regular_file_is_refused_at_once(tmp_path: Path, what: str) -> None:
    """On main `plan /dev/zero` grew to 3 GB RSS and on, and a FIFO workflow blocked forever."""
    path = Path("/dev/zero") if what == "dev_zero" else tmp_path / "wf.yaml"
    if what == "fifo":
        os.mkfifo(path)
    command = ["plan", path, "--out", tmp_path / "ds"] if what == "dev_zero" else ["build", path, "--out", tmp_path / "ds"]
    r = cli_subprocess(*command, timeout=60, memory_limit=True)
    assert r.returncode == 2, (command, r.returncode, r.stderr[-500:])
    one_line_error(r.stderr, str(path), "not a regular file")
    assert not (tmp_path / "ds").exists()


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from helpers import build_dataset

    root = tmp_path_factory.mktemp("hostile-built")
    build_dataset(root, random_workflow("hostile-built", seed=6, n_tiles=2, per_tile=2))
    return root


def test_a_listed_shard_that_is_a_fifo_or_links_outside_is_rebuilt_not_read(built: Path, tmp_path: Path) -> None:
    """On main `plan`/`build --set label.w_t=20` blocked in open() on a listed shard that is a FIFO (the relabel's
    checksum), and a relabel read the data of an external link outside the folder. Now both are 'stored file
    damaged': rebuilt from the source, never opened."""
    import h5py

    from allocgen.storage.atomic import sha256_file

    ds = tmp_path / "ds"
    shutil.copytree(built / "ds", ds)
    m = json.loads((ds / "manifest.json").read_text())
    fifo_rel, link_rel = m["shards"][0]["path"], m["shards"][1]["path"]
    (ds / fifo_rel).unlink()
    os.mkfifo(ds / fifo_rel)
    with h5py.File(ds / link_rel, "r+") as f:
        with h5py.File(tmp_path / "outside.h5", "w") as g:
            g["hpolys"] = f["samples/hpolys"][()]
        del f["samples/hpolys"]
        f["samples/hpolys"] = h5py.ExternalLink(str(tmp_path / "outside.h5"), "/hpolys")
    m["shards"][1].update(sha256=sha256_file(ds / link_rel), bytes=(ds / link_rel).stat().st_size)
    (ds / "manifest.json").write_text(json.dumps(m))
    (tmp_path / "outside.h5").unlink()
    os.mkfifo(tmp_path / "outside.h5")  # following the link would now block: the timeouts below would fail the test
    wf = built / "wf.yaml"
    r = cli_subprocess("plan", wf, "--out", ds, "--set", "label.w_t=20", timeout=120)
    assert r.returncode == 0, r.stderr
    damaged = [line for line in r.stdout.splitlines() if "stored file damaged" in line]
    assert len(damaged) == 2 and all(line.split()[0] in {m["shards"][0]["id"], m["shards"][1]["id"]} for line in damaged), r.stdout
    r = cli_subprocess("build", wf, "--out", ds, "--set", "label.w_t=20", "--workers", "1", "--quiet", timeout=300)
    assert r.returncode == 0, r.stderr
    assert run("validate", str(ds)).rc == 0


def test_a_huge_source_is_refused_before_it_is_hashed(tmp_path: Path) -> None:
    """On main a 40 GB sparse PCD was accepted and read whole for its hash (358 s). Now a source file larger than
    options.max_bytes (default 8 GiB) is refused at once, naming the option."""
    big = tmp_path / "huge.pcd"
    with open(big, "wb") as fh:
        fh.truncate(9 << 30)  # sparse: no disk used
    small = tmp_path / "small.pcd"
    small.write_text("# .PCD v0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\n"
                     "DATA ascii\n0 0 0\n")
    wf = tmp_path / "wf.yaml"
    wf.write_text("name: huge\nseed: 1\nsources:\n  - kind: pcd\n    path: huge.pcd\n    n_tiles: 1\n"
                  "  - kind: pcd\n    path: small.pcd\n    n_tiles: 1\n    options:\n      max_bytes: 10\n")
    r = cli_subprocess("plan", wf, "--out", tmp_path / "ds", "--check", timeout=60, memory_limit=True)
    assert r.returncode == 1, r.stderr
    assert "huge.pcd: 9.0 GiB (9663676416 bytes), more than the 8.0 GiB a source may read" in r.stdout, r.stdout
    assert "small.pcd: " in r.stdout and "more than the 10 bytes a source may read; set the source's options.max_bytes" in r.stdout


@pytest.mark.parametrize("what", ["fifo", "dangling"])
def test_an_m3ed_pose_file_that_is_unusable_is_an_error_not_absent(tmp_path: Path, what: str) -> None:
    """On main a `<seq>_pose_gt.h5` that was a FIFO was silently treated as absent (built without poses, exit 0)."""
    seq = tmp_path / "m3ed" / "falcon_forest_x"
    seq.mkdir(parents=True)
    (seq / "falcon_forest_x.pcd").write_text("# .PCD v0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                                             "WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n0 0 0\n")
    pose = seq / "falcon_forest_x_pose_gt.h5"
    if what == "fifo":
        os.mkfifo(pose)
    else:
        pose.symlink_to(tmp_path / "nowhere.h5")
    wf = tmp_path / "wf.yaml"
    wf.write_text("name: m3\nseed: 1\nsources:\n  - kind: m3ed\n    path: m3ed/falcon_forest_x\n    n_tiles: 1\n")
    rc, out, err = run("plan", wf, "--out", tmp_path / "ds", "--check")
    assert rc == 1, (out, err)
    assert "falcon_forest_x_pose_gt.h5: " in out and "options.poses: false" in out, out
    wf.write_text(wf.read_text() + "    options:\n      poses: false\n")
    rc, out, err = run("plan", wf, "--out", tmp_path / "ds", "--check")
    assert "pose_gt" not in out, out

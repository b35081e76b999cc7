"""Reliability: the real `allocgen build` survives SIGKILL of the driver at random moments, SIGKILL of a
Dask worker, a failing write (RLIMIT_FSIZE: writes past the limit fail with EFBIG), and a second build on
the same folder; damaged shards are caught by `validate` (every damage kind, shards of 1 to 4200
samples) and by the reader; stored data holds nothing pickled; the cluster listens on 127.0.0.1 only and
admits only its own build (per-build TLS); a TLS scheduler is reachable through the driver's `dask_client`.
A kill at every write point (ALLOCGEN_FAULT_AT) of a relabel and of a fresh build leaves a valid folder;
`validate` and the reader during a relabel see one generation; SIGTERM stops a build like Ctrl-C.

Every build runs the real CLI in a subprocess on a real LocalCluster. Two reference builds are shared: `small`
(2 tiles, 2 shards; what most tests kill and compare against, since a kill's outcome does not depend on the
dataset's size) and `reference` (4 shards, for the tests that need shards in flight on two workers).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import psutil
import pytest

from allocgen.pipeline.landing import FolderLock
from allocgen.storage.manifest import Manifest
from allocgen.storage.shard import sha256_file
from allocgen.storage.validate import validate_dataset
from helpers import assert_same_samples, cli, samples_by_shard, self_signed_cert
from synthetic import make_dataset

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable
WORKFLOW = """\
name: faults
seed: 5
sources:
  - kind: random
    name: sim
    n_tiles: 4
queries:
  per_tile: 3
shards:
  tiles_per_shard: 1
"""
N_SHARDS = 4
SMALL_WF = WORKFLOW.replace("n_tiles: 4", "n_tiles: 2").replace("per_tile: 3", "per_tile: 2")
N_SMALL = 2
N_KILLS = 4  # random moments; every write point is also killed deterministically below
KILL_SEED = 20240613
RELABEL = ["--set", "label.w_t=25"]


# ----------------------------------------------------------------------------- helpers

def _build_cmd(wf: Path, out: Path, workers: int = 1) -> list[str]:
    return [PY, "-m", "allocgen.pipeline.cli", "build", str(wf), "--out", str(out), "--workers", str(workers)]


def _run(cmd: list[str], timeout: float = 180, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, **kw)


INTRUDER = """\
import os, sys
from distributed import Client
from distributed.security import Security
address = sys.argv[1]
attempts = {"tcp": lambda: Client(address.replace("tls://", "tcp://"), timeout="3s"),
            "tls-without-credentials": lambda: Client(address, timeout="3s"),
            "tls-other-credentials": lambda: Client(address, security=Security.temporary(), timeout="3s")}
for kind in sys.argv[2:]:
    try:
        attempts[kind]().run(os.getpid)  # reached only if the connection was admitted
        print(kind, "admitted", flush=True)
    except Exception:
        print(kind, "refused", flush=True)
os._exit(0)  # a refused Client may block in its finalizer; nothing else is left to do
"""


def _intruder_outcomes(address: str, kinds: list[str]) -> dict[str, str]:
    """Another local process tries to run code on the cluster at `address`: {kind: "admitted" | "refused"}.
    It runs as its own process (as a real intruder would) with a hard time limit, so a Client that hangs
    on a refused connection cannot hang the suite; a kind that gave no answer in time is "no answer"."""
    proc = subprocess.Popen([PY, "-c", INTRUDER, address, *kinds], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        out, _ = proc.communicate(timeout=30 + 15 * len(kinds))
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    said = dict(line.split()[:2] for line in out.splitlines() if len(line.split()) >= 2)
    return {kind: said.get(kind, "no answer") for kind in kinds}


def _validate(folder: Path) -> tuple[int, str]:
    """`allocgen validate FOLDER` through the real CLI entry point (in-process: no interpreter start)."""
    r = cli("validate", folder)
    return r.rc, r.out + r.err


def _run_pairs(jobs: list[tuple[list[str], dict[str, str] | None]], timeout: float = 180) -> list[tuple[int, str]]:
    """Run the commands two at a time (each its own session, so a fault point can kill its whole group; the
    machine has two cores and a build alone keeps about one busy): [(exit code, stderr)] in order."""
    results: list[tuple[int, str]] = []
    for i in range(0, len(jobs), 2):
        procs = [subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                  start_new_session=True) for cmd, env in jobs[i:i + 2]]
        for p in procs:
            try:
                _, err = p.communicate(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                _, err = p.communicate()
            results.append((p.returncode, err))
    return results


def _tree(pid: int) -> list[psutil.Process]:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _reap(procs: list[psutil.Process], timeout: float = 15.0) -> list[int]:
    """Wait for processes of a killed build to exit; kill (by pid) and return the ones that outlived it."""
    gone, alive = psutil.wait_procs(procs, timeout=timeout)
    for p in alive:
        with contextlib.suppress(psutil.NoSuchProcess):
            p.kill()
    return [p.pid for p in alive]


def _steps(trace: Path) -> list[str]:
    return [line.split()[1] for line in trace.read_text().splitlines()]


@pytest.fixture(scope="module")
def wf(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("wf") / "faults.yaml"
    p.write_text(WORKFLOW)
    return p


@pytest.fixture(scope="module")
def reference(wf: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One uninterrupted 4-shard build: its folder and samples."""
    out = tmp_path_factory.mktemp("ref") / "ds"
    r = _run(_build_cmd(wf, out))
    assert r.returncode == 0, r.stderr
    assert len(Manifest.load(out).shards) == N_SHARDS
    return {"folder": out, "samples": samples_by_shard(out)}


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """An uninterrupted 2-shard build and its clean relabel (RELABEL): workflow, folder, samples before and after
    the relabel, the build's duration (kill moments are drawn across it) and the write points each passed
    (ALLOCGEN_FAULT_TRACE)."""
    root = tmp_path_factory.mktemp("small")
    wf = root / "wf.yaml"
    wf.write_text(SMALL_WF)
    base = root / "base"
    t0 = time.monotonic()
    r = _run(_build_cmd(wf, base), env={**os.environ, "ALLOCGEN_FAULT_TRACE": str(root / "trace-build")})
    duration = time.monotonic() - t0
    assert r.returncode == 0, r.stderr
    assert len(Manifest.load(base).shards) == N_SMALL
    relabelled = root / "relabelled"
    shutil.copytree(base, relabelled)
    r = _run(_build_cmd(wf, relabelled) + RELABEL, env={**os.environ, "ALLOCGEN_FAULT_TRACE": str(root / "trace-relabel")})
    assert r.returncode == 0, r.stderr
    return {"wf": wf, "folder": base, "samples": samples_by_shard(base), "new": samples_by_shard(relabelled),
            "duration": duration, "build_steps": _steps(root / "trace-build"),
            "relabel_steps": _steps(root / "trace-relabel")}


# ----------------------------------------------------------------------------- driver SIGKILL

def _check_after_kill(out: Path, reference: dict, what: str) -> int:
    """The folder right after a kill: absent (killed before it was made) or a dataset that validates with a
    subset of the reference shards; their count (-1: no folder yet)."""
    if not out.exists():
        return -1
    rc, text = _validate(out)
    assert rc == 0, f"{what}: {text}"
    listed = samples_by_shard(out)
    assert len(listed) <= len(reference["samples"])
    assert_same_samples(listed, reference["samples"], only=set(listed))
    return len(listed)


@pytest.mark.e2e
def test_driver_sigkill_at_random_moments(small: dict, tmp_path: Path) -> None:
    """SIGKILL of `allocgen build` at N_KILLS seeded random moments of its duration: the folder validates right
    after each kill (its shards equal the reference's), no worker outlives the driver, and a rerun completes
    with /samples byte-identical to the uninterrupted build. Two trials run side by side to halve the time."""
    wf, reference = small["wf"], small
    rng = np.random.default_rng(KILL_SEED)
    delays = rng.uniform(0.05, 0.95, N_KILLS) * reference["duration"]
    listed_at_kill: list[int] = []
    for pair in range(0, N_KILLS, 2):
        trials = [(i, float(delays[i]), tmp_path / f"k{i}") for i in (pair, pair + 1)]
        t0 = time.monotonic()
        procs = {i: subprocess.Popen(_build_cmd(wf, out), cwd=REPO, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL) for i, _, out in trials}
        for i, delay, _out in sorted(trials, key=lambda t: t[1]):
            time.sleep(max(0.0, t0 + delay - time.monotonic()))
            children = _tree(procs[i].pid)
            procs[i].send_signal(signal.SIGKILL)
            procs[i].wait(timeout=30)
            assert _reap(children) == [], f"kill {i}: processes outlived the killed driver"
        for i, delay, out in trials:
            listed_at_kill.append(_check_after_kill(out, reference, f"kill {i} at {delay:.2f}s"))
        reruns = {i: subprocess.Popen(_build_cmd(wf, out), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True) for i, _, out in trials}
        for i, _, out in trials:
            _, err = reruns[i].communicate(timeout=180)
            assert reruns[i].returncode == 0, f"rerun after kill {i}: {err}"
            rc, text = _validate(out)
            assert rc == 0, text
            assert_same_samples(samples_by_shard(out), reference["samples"])
            assert not [p for p in (out / "shards").iterdir() if p.name.startswith(".")], "stale temp files left"
    print(f"kill moments {np.round(delays, 2).tolist()} s of {reference['duration']:.1f} s; "
          f"shards listed at kill (-1: no manifest yet): {listed_at_kill}")


@pytest.mark.e2e
def test_folder_without_manifest_is_never_left(small: dict, tmp_path: Path) -> None:
    out = tmp_path / "until"
    r = _run(_build_cmd(small["wf"], out) + ["--until", "tiles"])
    assert r.returncode == 0, r.stderr
    assert not out.exists() or _validate(out)[0] == 0


# ----------------------------------------------------------------------------- worker SIGKILL

def _listening(procs: list[psutil.Process]) -> set[tuple[str, int]]:
    addrs = set()
    for p in procs:
        with contextlib.suppress(psutil.NoSuchProcess, psutil.AccessDenied):
            for c in p.net_connections(kind="inet"):
                if c.status == psutil.CONN_LISTEN:
                    addrs.add((c.laddr.ip, c.laddr.port))
    return addrs


def _cmdline(p: psutil.Process) -> str:
    try:
        return " ".join(p.cmdline())
    except psutil.Error:  # exited meanwhile (zombie)
        return ""


@pytest.mark.e2e
def test_worker_sigkill_mid_shard_loses_nothing(wf: Path, reference: dict, tmp_path: Path) -> None:
    """SIGKILL of a Dask worker while it computes a shard: the build completes (the task is rerun), every
    sample is there once, identical to the reference; and every socket of the build listens on loopback."""
    out = tmp_path / "wk"
    proc = subprocess.Popen(_build_cmd(wf, out, workers=2), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    killed, listening, deadline = None, set(), time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        tree = [psutil.Process(proc.pid)] + _tree(proc.pid)
        listening |= _listening(tree)
        workers = [p for p in tree[1:] if "spawn_main" in _cmdline(p)]
        n_listed = len(Manifest.load(out).shards) if (out / "manifest.json").exists() else 0
        # the first shard has landed, so both workers hold the remaining three: one is mid-task
        if killed is None and n_listed >= 1 and len(workers) == 2:
            killed = workers[0].pid
            workers[0].send_signal(signal.SIGKILL)
        time.sleep(0.05)
    stdout, stderr = proc.communicate(timeout=120)
    assert killed is not None, "the build finished before a worker could be killed"
    assert proc.returncode == 0, stderr
    assert _validate(out)[0] == 0
    got = samples_by_shard(out)
    assert_same_samples(got, reference["samples"])
    keys = [(sid, int(t), int(q)) for sid, a in got.items() for t, q in zip(a["tile"], a["query"])]
    assert len(keys) == len(set(keys)) == sum(len(a["tile"]) for a in reference["samples"].values())
    assert listening, "no listening socket seen during the build"
    assert {ip for ip, _ in listening} <= {"127.0.0.1"}, f"sockets not on loopback: {sorted(listening)}"


# ----------------------------------------------------------------------------- failing writes

def _fsize_limit(nbytes: int) -> Callable[[], None]:
    def apply() -> None:  # Python ignores SIGXFSZ, so a write past the limit fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return apply


@pytest.mark.e2e
def test_disk_full_is_a_clear_error_and_the_next_run_completes(small: dict, tmp_path: Path) -> None:
    wf, reference = small["wf"], small
    out = tmp_path / "full"
    smallest = min(e["bytes"] for e in Manifest.load(reference["folder"]).shards)
    r = _run(_build_cmd(wf, out), preexec_fn=_fsize_limit(smallest // 2))
    assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr + r.stdout
    failed = [line for line in r.stdout.splitlines() if "FAILED shard" in line]
    assert failed and all(("File too large" in line or "No space" in line or "errno" in line.lower()) for line in failed), r.stdout
    assert _validate(out)[0] == 0
    m = Manifest.load(out)
    assert m.shards == [] and m.failed, "a shard that failed to write is listed"
    assert [p.name for p in (out / "shards").iterdir() if p.suffix == ".h5" or ".tmp-" in p.name] == []
    r = _run(_build_cmd(wf, out))
    assert r.returncode == 0, r.stderr
    assert _validate(out)[0] == 0
    assert Manifest.load(out).failed == []
    assert_same_samples(samples_by_shard(out), reference["samples"])


# ----------------------------------------------------------------------------- concurrency

@pytest.mark.e2e
def test_second_build_is_refused_while_one_runs(small: dict, tmp_path: Path) -> None:
    """A second `allocgen build` of a folder a running build holds (here the real CLI in-process, so it asks while
    the first surely runs) exits 2 with one line naming the folder and the holder's pid."""
    wf, out = small["wf"], tmp_path / "busy"
    first = subprocess.Popen(_build_cmd(wf, out), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lock = out / ".lock"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (lock.exists() and lock.read_text().strip() == str(first.pid)):
        time.sleep(0.02)
    second = cli(*_build_cmd(wf, out)[3:])
    assert second.rc == 2, second
    lines = second.err.strip().splitlines()
    assert len(lines) == 1 and str(out) in lines[0] and "in use by another build" in lines[0], lines
    assert str(first.pid) in lines[0], lines
    assert first.poll() is None, "the first build ended before the second asked"
    assert first.wait(timeout=120) == 0, first.stderr.read()
    assert _validate(out)[0] == 0 and len(Manifest.load(out).shards) == N_SMALL


def test_stale_lock_of_a_killed_build_is_taken_over(tmp_path: Path) -> None:
    folder = tmp_path / "stale"
    folder.mkdir()  # builds lock a dataset folder that exists (ensure_dataset_folder makes it first)
    holder = subprocess.Popen(
        [PY, "-c", "import sys, time; from pathlib import Path; from allocgen.pipeline.landing import FolderLock\n"
         "with FolderLock(Path(sys.argv[1])):\n    print('locked', flush=True); time.sleep(120)", str(folder)],
        cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    from allocgen.pipeline.workflow import ConfigError

    with pytest.raises(ConfigError, match=f"in use by another build \\(pid {holder.pid}\\)"), FolderLock(folder):
        pass
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=10)
    assert (folder / ".lock").read_text().strip() == str(holder.pid)  # the stale file stays; its flock died
    with FolderLock(folder):
        assert (folder / ".lock").read_text().strip() == str(os.getpid())
        with open(folder / ".lock") as fh, pytest.raises(BlockingIOError):
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)


# ----------------------------------------------------------------------------- validate: every damage kind, every size

SIZES = {"tiny": (1, 1), "medium": (2, 50), "large": (3, 1400)}  # (tiles, samples per tile): 1, 100, 4200 samples
F_MAX, M_MAX = 20, 5
DAMAGED = "shards/s0001.h5"


def _ok_for_all_kinds(folder: Path) -> bool:
    with h5py.File(folder / DAMAGED, "r") as f:
        M, nf = f["samples/n_segments"][()], f["samples/n_faces"][()]
    return bool(((M >= 2) & (M < M_MAX)).any() and (nf[:, 0] < F_MAX).any())


@pytest.fixture(scope="module")
def sized(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A clean 2-shard dataset per size; s0001 has the size's sample count (its last row gets the damage,
    so the 4200-sample shard is damaged past the validator's first 4096-row block)."""
    out = {}
    for name, (tiles, per) in SIZES.items():
        for seed in range(50):  # the tiny shard's one sample must have 2 <= M < M_max for every kind to apply
            folder = tmp_path_factory.mktemp(f"sized-{name}")
            make_dataset(folder, n_shards=2, n_tiles=tiles, per_tile=per, M_max=M_MAX, F_max=F_MAX, seed=seed)
            if _ok_for_all_kinds(folder):
                break
            shutil.rmtree(folder)
        assert validate_dataset(folder) == []
        out[name] = folder
    return out


def _fix_sha(folder: Path) -> None:
    m = Manifest.load(folder)
    m.shard("s0001")["sha256"] = sha256_file(folder / DAMAGED)
    m.save(folder)


def _h5(edit: Callable[[h5py.File, dict], str]) -> Callable[[Path], str]:
    def apply(folder: Path) -> str:
        with h5py.File(folder / DAMAGED, "r+") as f:
            s = f["samples"]
            M = s["n_segments"][()]
            ctx = {"N": len(M), "r": len(M) - 1, "M": M, "T": f["tiles/tile_id"].shape[0],
                   "P": f["tiles/points"].shape[0], "nf": s["n_faces"][()]}
            phrase = edit(f, ctx)
        _fix_sha(folder)
        return phrase
    return apply


def _put(f: h5py.File, name: str, index: tuple, value: float) -> None:
    a = f[name][()]
    a[index] = value
    f[name][...] = a


def _swap(f: h5py.File, name: str, make: Callable[[np.ndarray], np.ndarray]) -> None:
    a = f[name][()]
    del f[name]
    f[name] = make(a)


def _last(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[-1])


def _flip(folder: Path) -> str:
    p = folder / DAMAGED
    with h5py.File(p, "r") as f:
        ds = f["samples/coeffs"]
        off = ds.id.get_offset() + (ds.shape[0] - 1) * ds.dtype.itemsize * int(np.prod(ds.shape[1:]))
    data = bytearray(p.read_bytes())
    for k in range(8):
        data[off + k] ^= 0xFF
    p.write_bytes(bytes(data))
    return "checksum mismatch"


def _truncate(folder: Path) -> str:
    p = folder / DAMAGED
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 3])
    return "cannot open"


def _garbage(folder: Path) -> str:
    (folder / DAMAGED).write_bytes(np.random.default_rng(0).bytes(5000))
    _fix_sha(folder)
    return "cannot open"


def _symlink(folder: Path) -> str:
    outside = folder.parent / f"{folder.name}-elsewhere.h5"
    shutil.move(folder / DAMAGED, outside)
    os.symlink(outside, folder / DAMAGED)
    return "path escapes the dataset folder"


def _manifest(edit: Callable[[dict], str]) -> Callable[[Path], str]:
    def apply(folder: Path) -> str:
        d = json.loads((folder / "manifest.json").read_text())
        phrase = edit(d["shards"][1])
        (folder / "manifest.json").write_text(json.dumps(d))
        return phrase
    return apply


def _wrong_count(e: dict) -> str:
    e["n_samples"] += 1
    return f"n_samples attribute {e['n_samples'] - 1} != manifest {e['n_samples']}"


def _set_returning(name: str, index: Callable[[dict], tuple], value: float, phrase: Callable[[dict], str]):
    def edit(f: h5py.File, c: dict) -> str:
        _put(f, name, index(c), value)
        return phrase(c)
    return _h5(edit)


def _time_past_m(f: h5py.File, c: dict) -> str:
    r = _last(c["M"] < M_MAX)
    _put(f, "samples/ref_times", (r, M_MAX - 1), 0.5)
    return f"/samples/ref_times row {r} segment {M_MAX - 1}: 0.5 past n_segments, expected 0"


def _stop_token(f: h5py.File, c: dict) -> str:
    r = _last(c["M"] >= 2)
    _put(f, "samples/stop_tokens", (r, 0), 1)
    return f"/samples/stop_tokens row {r} segment 0: 1, expected 0"


def _padding(f: h5py.File, c: dict) -> str:
    r = _last(c["nf"][:, 0] < F_MAX)
    _put(f, "samples/hpolys", (r, 0, F_MAX - 1, 0), 1.0)
    return f"/samples/hpolys row {r} polytope 0 face {F_MAX - 1}: padding row not zero"


def _non_monotone(f: h5py.File, c: dict) -> str:
    r = c["r"]
    a = f["samples/path_offsets"][()]
    a[r] = a[r + 1] + 1
    f["samples/path_offsets"][...] = a
    return f"/samples/path_offsets not monotone at row {r}"


def _moved(name: str, axis: int, label: str, which: str):
    def edit(f: h5py.File, c: dict) -> str:
        g = f[name][()]
        g[c["r"], axis, 0] += 50.0
        f[name][...] = g
        return f"/samples/{label} row {c['r']}: position outside the {which} polytope"
    return _h5(edit)


def _environment(f: h5py.File, c: dict) -> str:
    _swap(f, "tiles/environment", lambda a: np.array(["moon"] + ["sim"] * (c["T"] - 1), dtype=h5py.string_dtype()))
    return "/tiles/environment row 0: 'moon'"


def _dtype(f: h5py.File, c: dict) -> str:
    _swap(f, "samples/n_faces", lambda a: a.astype(np.int32))
    return "/samples/n_faces: dtype int32, expected int16"


def _shape(f: h5py.File, c: dict) -> str:
    _swap(f, "samples/hpolys", lambda a: a[:, :, :-1])
    return "/samples/hpolys: shape"


def _rank(f: h5py.File, c: dict) -> str:
    _swap(f, "samples/ref_times", lambda a: a[:, :, None])
    return "/samples/ref_times: rank 3"


def _rows(f: h5py.File, c: dict) -> str:
    _swap(f, "samples/objective", lambda a: a[:-1])
    return f"/samples/objective: shape ({c['N'] - 1},)"


def _missing_ds(f: h5py.File, c: dict) -> str:
    del f["samples/ref_times"]
    return "missing dataset /samples/ref_times"


def _missing_attr(f: h5py.File, c: dict) -> str:
    del f.attrs["kappa"]
    return "missing attribute kappa"


def _normal(f: h5py.File, c: dict) -> str:
    a = f["samples/hpolys"][()]
    a[c["r"], 0, 0, :3] *= 0.8
    f["samples/hpolys"][...] = a
    return f"/samples/hpolys row {c['r']} polytope 0 face 0: normal not unit (|n|=0.8)"


DAMAGES: dict[str, Callable[[Path], str]] = {
    "flipped_bytes": _flip,
    "truncated": _truncate,
    "missing_dataset": _h5(_missing_ds),
    "wrong_dtype": _h5(_dtype),
    "wrong_shape": _h5(_shape),
    "wrong_rank": _h5(_rank),
    "wrong_rows": _h5(_rows),
    "nan": _set_returning("samples/coeffs", lambda c: (c["r"], 0, 2, 3), np.nan,
                          lambda c: f"/samples/coeffs row {c['r']} index (0, 2, 3): not finite"),
    "inf_points": _set_returning("tiles/points", lambda c: (c["P"] - 1, 1), np.inf,
                                 lambda c: f"/tiles/points row {c['P'] - 1} index (1,): not finite"),
    "non_unit_normal": _h5(_normal),
    "wrong_stop_token": _h5(_stop_token),
    "time_past_m": _h5(_time_past_m),
    "time_not_positive": _set_returning("samples/ref_times", lambda c: (c["r"], 0), -0.1,
                                        lambda c: f"/samples/ref_times row {c['r']} segment 0: -0.1"),
    "n_faces_over_f_max": _set_returning("samples/n_faces", lambda c: (c["r"], 0), F_MAX + 1,
                                         lambda c: f"/samples/n_faces row {c['r']} polytope 0: {F_MAX + 1} > F_max {F_MAX}"),
    "n_segments_zero": _set_returning("samples/n_segments", lambda c: (c["r"],), 0,
                                      lambda c: f"/samples/n_segments row {c['r']}: 0 not in [1, {M_MAX}]"),
    "offsets_non_monotone": _h5(_non_monotone),
    "point_offsets_end": _set_returning("tiles/point_offsets", lambda c: (-1,), 3, lambda c: "/tiles/point_offsets[-1] = 3"),
    "goal_outside": _moved("samples/goal", 0, "goal", "last"),
    "start_outside": _moved("samples/start", 2, "start", "first"),
    "padding_not_zero": _h5(_padding),
    "tile_out_of_range": _set_returning("samples/tile", lambda c: (c["r"],), 7,
                                        lambda c: f"/samples/tile row {c['r']}: tile 7 out of range [0, {c['T']})"),
    "bad_environment": _h5(_environment),
    "total_time": _set_returning("samples/total_time", lambda c: (c["r"],), 99.0,
                                 lambda c: f"/samples/total_time row {c['r']}: 99"),
    "missing_attribute": _h5(_missing_attr),
    "shard_missing": lambda folder: ((folder / DAMAGED).unlink(), "listed in manifest but missing")[1],
    "garbage_file": _garbage,
    "symlink_escape": _symlink,
    "wrong_checksum": _manifest(lambda e: (e.__setitem__("sha256", "ab" * 32), "checksum mismatch")[1]),
    "wrong_count": _manifest(_wrong_count),
}


@pytest.mark.e2e
@pytest.mark.parametrize("size", sorted(SIZES))
@pytest.mark.parametrize("kind", sorted(DAMAGES))
def test_validate_catches_damage_at_every_size(sized: dict[str, Path], tmp_path: Path, kind: str, size: str) -> None:
    folder = tmp_path / "ds"
    shutil.copytree(sized[size], folder)
    phrase = DAMAGES[kind](folder)
    rc, text = _validate(folder)
    assert rc == 1
    problems = [line for line in text.splitlines() if line.startswith(f"{DAMAGED}:")]
    assert any(phrase in p for p in problems), f"{kind}/{size}: no line with {phrase!r} in {text}"
    assert not any(line.startswith("shards/s0000.h5:") for line in text.splitlines()), "the clean shard was blamed"


# ----------------------------------------------------------------------------- the reader on damaged data

@pytest.fixture()
def small_ds(tmp_path: Path) -> Path:
    folder = tmp_path / "small"
    make_dataset(folder, n_shards=2, n_tiles=2, per_tile=10, M_max=M_MAX, F_max=F_MAX, seed=1)
    return folder


def _read_all(folder: Path) -> None:
    from allocgen.storage.dataset import ShardDataset

    ds = ShardDataset(folder)
    try:
        ds.get_batch(np.arange(len(ds)))
    finally:
        ds.close()


def _nan_in_data(folder: Path) -> None:
    """0xFF bytes over one hpolys value of an uncompressed shard: a NaN, checksum no longer matching."""
    p = folder / DAMAGED
    with h5py.File(p, "r") as f:
        off = f["samples/hpolys"].id.get_offset() + 4 * 7
    data = bytearray(p.read_bytes())
    data[off:off + 4] = b"\xff\xff\xff\xff"
    p.write_bytes(bytes(data))


def _segments_out_of_range(folder: Path) -> None:
    with h5py.File(folder / DAMAGED, "r+") as f:
        _put(f, "samples/n_segments", (3,), 99)


def _gzip_chunk(folder: Path) -> None:
    """The shard rewritten gzip-compressed (checksum recorded), then 64 bytes of one hpolys chunk damaged."""
    from allocgen.storage.shard import ShardMeta, read_shard, write_shard_arrays

    p = folder / DAMAGED
    data = read_shard(p)
    p.unlink()
    write_shard_arrays(p, ShardMeta.from_attrs(data["attrs"]), {k: data[k] for k in ("tiles", "samples", "rejects")},
                       compression="gzip", chunk_rows=4)
    with h5py.File(p, "r") as f:
        info = f["samples/hpolys"].id.get_chunk_info(1)
    raw = bytearray(p.read_bytes())
    for k in range(64):
        raw[info.byte_offset + 10 + k] ^= 0x5A
    p.write_bytes(bytes(raw))
    _fix_sha(folder)


READER_DAMAGES = {
    "truncated": _truncate,
    "garbage": _garbage,
    "nan_in_data": _nan_in_data,
    "n_segments_out_of_range": _segments_out_of_range,
    "damaged_gzip_chunk": _gzip_chunk,
}


@pytest.mark.parametrize("kind", sorted(READER_DAMAGES))
def test_reader_names_the_damaged_shard(small_ds: Path, kind: str) -> None:
    READER_DAMAGES[kind](small_ds)
    with pytest.raises(Exception) as info:
        _read_all(small_ds)
    assert "s0001.h5" in str(info.value), f"{type(info.value).__name__}: {info.value}"


def test_reader_reads_clean_data(small_ds: Path) -> None:
    """The control for the damage cases above: an undamaged dataset reads without error and without NaN."""
    from allocgen.storage.dataset import ShardDataset

    ds = ShardDataset(small_ds)
    b = ds.get_batch(np.arange(len(ds)))
    assert len(ds) == 40 and all(bool(v.isfinite().all()) for v in b.values() if v.dtype.is_floating_point)


@pytest.mark.parametrize("path,phrase", [("shards/../../outside/s0001.h5", "path contains '..'"),
                                         ("/etc/s0001.h5", "absolute path"),
                                         ("other/s0001.h5", "not under shards/")])
def test_reader_refuses_manifest_paths_outside_the_folder(small_ds: Path, path: str, phrase: str) -> None:
    from allocgen.storage.dataset import ShardDataset

    outside = small_ds.parent / "outside"
    outside.mkdir()
    shutil.copy(small_ds / DAMAGED, outside / "s0001.h5")  # a real shard sits at the escaped path
    d = json.loads((small_ds / "manifest.json").read_text())
    d["shards"][1]["path"] = path
    (small_ds / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match=phrase):
        ShardDataset(small_ds)


def test_reader_refuses_symlink_out_of_the_folder(small_ds: Path) -> None:
    from allocgen.storage.dataset import ShardDataset

    _symlink(small_ds)
    with pytest.raises(ValueError, match="escapes the dataset folder"):
        ShardDataset(small_ds)


# ----------------------------------------------------------------------------- nothing pickled

PICKLE_PREFIXES = (b"\x80\x02", b"\x80\x03", b"\x80\x04", b"\x80\x05", b"cos\n", b"c__builtin__")


@pytest.mark.e2e
def test_stored_data_holds_nothing_pickled(reference: dict) -> None:
    folder = reference["folder"]
    text = (folder / "manifest.json").read_text(encoding="utf-8")
    assert isinstance(json.loads(text), dict)
    n_datasets = 0
    for e in Manifest.load(folder).shards:
        with h5py.File(folder / e["path"], "r") as f:
            objects: list = []
            f.visititems(lambda name, obj, found=objects: found.append((name, obj)))
            for obj in [f] + [o for _, o in objects]:
                for k, v in obj.attrs.items():
                    assert isinstance(v, (str, bytes, np.ndarray, np.number, int, float)), (e["path"], k, type(v))
                    if isinstance(v, np.ndarray):
                        assert v.dtype.kind in "biuf", (e["path"], k, v.dtype)
                    if isinstance(v, bytes):
                        assert not v.startswith(PICKLE_PREFIXES)
                json.loads(f.attrs["keys"])
            for name, obj in objects:
                if not isinstance(obj, h5py.Dataset):
                    continue
                n_datasets += 1
                string = h5py.check_string_dtype(obj.dtype)
                if string is not None:
                    assert string.encoding == "utf-8", name
                    values = [v if isinstance(v, bytes) else v.encode() for v in obj[()].ravel()]
                    assert not any(v.startswith(PICKLE_PREFIXES) for v in values), name
                    for v in values:
                        v.decode("utf-8")
                else:
                    assert obj.dtype.kind in "biuf" and obj.dtype.names is None, (name, obj.dtype)
    assert n_datasets > 20


# ----------------------------------------------------------------------------- TLS to a remote scheduler

@pytest.mark.e2e
@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl CLI not available")
def test_build_on_a_tls_scheduler(small: dict, tmp_path: Path) -> None:
    """A real TLS scheduler and worker (self-signed certificate): `allocgen build --scheduler tls://...
    --tls-ca-file/--tls-cert/--tls-key` builds the reference samples; a plain-TCP client is refused."""
    wf, reference = small["wf"], small
    cert, key = self_signed_cert(tmp_path)
    tls = ["--tls-ca-file", str(cert), "--tls-cert", str(cert), "--tls-key", str(key)]
    sched_file = tmp_path / "scheduler.json"
    dask = str(Path(PY).with_name("dask"))
    env = {**os.environ, "PYTHONPATH": str(REPO)}  # scheduler (unpickles the graph) and worker import pipeline
    sched = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--protocol", "tls", "--port", "0",
                              "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(sched_file), *tls],
                             cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tls://127.0.0.1:")
        worker = subprocess.Popen([dask, "worker", address, "--nworkers", "1", "--nthreads", "1", "--host", "127.0.0.1",
                                   "--no-dashboard", *tls], cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                                  stderr=open(tmp_path / "worker.log", "w"))  # noqa: SIM115 (the worker writes it until killed)
        out = tmp_path / "tls-ds"
        r = _run([PY, "-m", "allocgen.pipeline.cli", "build", str(wf), "--out", str(out), "--scheduler", address, *tls])
        assert r.returncode == 0, r.stderr + (tmp_path / "worker.log").read_text()[-3000:]
        assert _validate(out)[0] == 0
        assert_same_samples(samples_by_shard(out), reference["samples"])
        assert _intruder_outcomes(address, ["tcp"]) == {"tcp": "refused"}
    finally:
        for p in (worker, sched):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()


# ----------------------------------------------------------------------------- a kill at every write point

def _listed_samples_match(folder: Path, *sets: dict) -> None:
    """Every listed shard holds the samples of one of the given builds (old or new labels), byte for byte."""
    for sid, got in samples_by_shard(folder).items():
        assert any(sid in s and all(got[k].tobytes() == s[sid][k].tobytes() for k in s[sid]) for s in sets), sid


def _own_files_only(folder: Path) -> None:
    listed = {Path(e["path"]).name for e in Manifest.load(folder).shards}
    assert {p.name for p in (folder / "shards").iterdir()} == listed, "files other than the listed shards are left"
    assert not (folder / ".lock").exists()


def _points(steps: list[str]) -> list[str]:
    """`step#n` for every step of a trace (n: its occurrence), as ALLOCGEN_FAULT_AT names them."""
    seen: Counter = Counter()
    out = []
    for step in steps:
        seen[step] += 1
        out.append(f"{step}#{seen[step]}")
    return out


def _killed_at(points: list[str], command: Callable[[Path], list[str]], tmp_path: Path,
               copy_from: Path | None = None) -> dict[str, Path]:
    """The build `command(folder)` killed (SIGKILL of its whole process group) at each point, two at a time:
    {point: its folder}."""
    folders = {at: tmp_path / at.replace(":", "-").replace("#", "-") for at in points}
    if copy_from is not None:
        for out in folders.values():
            shutil.copytree(copy_from, out)
    results = _run_pairs([(command(out), {**os.environ, "ALLOCGEN_FAULT_AT": at}) for at, out in folders.items()])
    for at, (rc, err) in zip(points, results):
        assert rc == -signal.SIGKILL, (at, rc, err[-2000:])
    return folders


@pytest.mark.e2e
def test_kill_at_every_write_point_of_a_relabel(small: dict, tmp_path: Path) -> None:
    """SIGKILL of the whole build (driver and workers) at every step of a relabel's landing of a shard (the
    manifest replace staging it, before and after the rename; the shard file written and renamed; the replace
    listing it; the old file's delete) and of its final save: the folder validates right after each, every
    listed shard is an old or a new one, and a rerun ends byte-identical to a clean relabel. The second shard
    repeats the first one's steps in the same order through the same code, so its points add no step.
    `land()` used to save the manifest without the old shard and stage it in a second save: a kill between
    left `shards/...h5: not listed in manifest`."""
    steps = small["relabel_steps"]
    assert {"json:written", "json:replaced", "h5:written", "h5:replaced", "unlink:done"} <= set(steps), steps
    every = _points(steps)
    first_shard = every[: steps.index("unlink:done") + 1]
    points = first_shard + [p for p in every[-2:] if p not in first_shard]  # and the final save
    assert {p.split("#")[0] for p in points} == set(steps), points
    wf = small["wf"]
    folders = _killed_at(points, lambda out: _build_cmd(wf, out) + RELABEL, tmp_path, copy_from=small["folder"])
    for at, out in folders.items():
        rc, text = _validate(out)
        assert rc == 0, f"killed at {at}: {text}"
        _listed_samples_match(out, small["samples"], small["new"])
    reruns = _run_pairs([(_build_cmd(wf, out) + RELABEL, None) for out in folders.values()])
    for (at, out), (rc, err) in zip(folders.items(), reruns):
        assert rc == 0, (at, err)
        assert _validate(out)[0] == 0
        assert_same_samples(samples_by_shard(out), small["new"])
        _own_files_only(out)
    print(f"killed at {len(points)} of the {len(every)} write points: {points}")


@pytest.mark.e2e
def test_kill_at_every_write_point_of_a_fresh_build(small: dict, tmp_path: Path) -> None:
    """The same for the steps of a build into a new folder: it appears complete, with its manifest, or not at
    all (a hidden half-made `.NAME.new-*` folder of the killed build is removed by the next build)."""
    steps = small["build_steps"]
    assert "dataset:renamed" in steps
    # The points until the first shard is staged: making the folder (its manifest written in a hidden folder,
    # which is renamed) and the first save in it; the shard steps after those are the relabel test's.
    points = _points(steps)[: steps.index("dataset:renamed") + 3]
    assert points[:3] == ["json:written#1", "json:replaced#1", "dataset:renamed#1"], points
    wf = small["wf"]
    folders = _killed_at(points, lambda out: _build_cmd(wf, out), tmp_path)
    for at, out in folders.items():
        if out.exists():
            rc, text = _validate(out)
            assert rc == 0, f"killed at {at}: {text}"
            _listed_samples_match(out, small["samples"])
    reruns = _run_pairs([(_build_cmd(wf, out), None) for out in folders.values()])
    for (at, out), (rc, err) in zip(folders.items(), reruns):
        assert rc == 0, (at, err)
        assert_same_samples(samples_by_shard(out), small["samples"])
        _own_files_only(out)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "a half-made folder is left"


# ----------------------------------------------------------------------------- readers during a relabel

@pytest.mark.e2e
def test_validate_and_reader_during_a_relabel_see_one_generation(wf: Path, reference: dict, tmp_path: Path) -> None:
    """`validate` and the reader, looping while two real relabels replace and delete every shard of a 4-shard
    dataset, never report a problem (they used to report "listed in manifest but missing" in 4 of 13 runs)."""
    from allocgen.storage.dataset import ShardDataset, ShardReadError

    out = tmp_path / "live"
    shutil.copytree(reference["folder"], out)
    n_checks, refused, generations = 0, 0, set()
    for w_t in ("25", "30"):
        proc = subprocess.Popen(_build_cmd(wf, out) + ["--set", f"label.w_t={w_t}", "--quiet"], cwd=REPO,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        while proc.poll() is None:
            assert validate_dataset(out) == [], "validate reported a problem during the relabel"
            try:  # the reader serves one build's settings: a half-relabelled folder is refused, and says why
                assert len(ShardDataset(out)) > 0
            except ShardReadError as e:
                assert "unfinished build" in str(e), e
                refused += 1
            generations.add((out / "manifest.json").read_bytes())
            n_checks += 1
        assert proc.wait() == 0, proc.stderr.read()
    assert n_checks >= 5 and len(generations) >= 3, (n_checks, len(generations))
    print(f"{n_checks} validations and reader opens during two relabels ({refused} refused as unfinished), "
          f"{len(generations)} manifest generations seen")


@pytest.mark.e2e
def test_report_during_a_relabel_reads_one_generation(wf: Path, reference: dict, tmp_path: Path) -> None:
    """`allocgen report`, looping while two real relabels replace and delete every shard, always reports the
    whole valid dataset (it failed with FileNotFoundError, or listed shards as unreadable: its listing named
    shards a relabel had deleted since; now it is made again from the new manifest, like validate and the
    reader)."""
    out = tmp_path / "live"
    shutil.copytree(reference["folder"], out)
    n_reports, generations = 0, set()
    for w_t in ("27", "31"):
        proc = subprocess.Popen(_build_cmd(wf, out) + ["--set", f"label.w_t={w_t}", "--quiet"], cwd=REPO,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        while proc.poll() is None:
            generations.add((out / "manifest.json").read_bytes())
            r = cli("report", out, "--out", tmp_path / "rep")
            assert r.rc == 0 and "report:" in r.out and "FAILS" not in r.out, r.out + r.err
            v = json.loads((tmp_path / "rep" / "report.json").read_text())["validation"]
            assert v["unreadable_shards"] == [], v
            n_reports += 1
        assert proc.wait() == 0, proc.stderr.read()
    generations.add((out / "manifest.json").read_bytes())
    assert n_reports >= 2 and len(generations) >= 3, (n_reports, len(generations))
    print(f"{n_reports} reports during two relabels, {len(generations)} manifest generations seen")


# ----------------------------------------------------------------------------- SIGTERM

@pytest.mark.e2e
def test_sigterm_stops_a_build_like_ctrl_c(small: dict, tmp_path: Path) -> None:
    """SIGTERM to `allocgen build` mid-build: one line, exit 143, no traceback or leaked-semaphore warning, no
    process left, no DIR/.lock, a valid folder; the next build completes with the reference samples."""
    wf, reference = small["wf"], small
    out = tmp_path / "term"
    proc = subprocess.Popen(_build_cmd(wf, out), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / "manifest.json").exists() and len(Manifest.load(out).shards) >= 1:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the build ended before it could be stopped"
    children = _tree(proc.pid)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, (proc.returncode, stderr)
    lines = [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith(("I ", "shards "))]
    assert lines == ["allocgen build: terminated"], stderr
    assert "Traceback" not in stderr and "leaked" not in stderr
    assert _reap(children) == [], "processes outlived the stopped build"
    assert not (out / ".lock").exists()
    assert _validate(out)[0] == 0
    r = _run(_build_cmd(wf, out))
    assert r.returncode == 0, r.stderr
    assert_same_samples(samples_by_shard(out), reference["samples"])
    _own_files_only(out)


# ----------------------------------------------------------------------------- the local cluster admits only its build

@pytest.mark.e2e
def test_local_cluster_refuses_clients_without_its_credentials() -> None:
    """The build's LocalCluster spoke plain TCP on 127.0.0.1: any local process could `Client(...).run(...)` code
    as the builder. Now it speaks mutual TLS with per-build credentials: its own client runs on the workers
    and the dashboard answers; a client without them (TCP, TLS with no or other credentials) is refused."""
    import urllib.request

    from allocgen.pipeline.driver import ClusterOptions, dask_client

    client, cluster = dask_client(ClusterOptions(workers=1, dashboard=True))
    try:
        address = cluster.scheduler_address
        assert address.startswith("tls://127.0.0.1:"), address
        assert list(client.run(os.getpid).values()) != [os.getpid()]  # its own client reaches the worker process
        with urllib.request.urlopen(client.dashboard_link, timeout=10) as page:
            assert page.status == 200
        kinds = ["tcp", "tls-without-credentials", "tls-other-credentials"]
        assert _intruder_outcomes(address, kinds) == dict.fromkeys(kinds, "refused")
    finally:
        client.close(timeout=30)
        cluster.close(timeout=30)

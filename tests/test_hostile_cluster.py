"""Hostile clusters and careless surroundings (issue 25, items 6, 8, 9).

A build pointed at a Dask scheduler that others can reach must not run their code in the driver: real processes
throughout (`dask scheduler` and `dask worker` on 127.0.0.1, free ports; an attacker client in its own process
that patches the worker's shard function or the scheduler; the real `allocgen build`), all killed at the end
with bounded waits; `tcp://` needs --insecure, `tls://` its certificates. Also: a shard truncated while the
reader has it open is a ShardReadError (not SIGBUS); info/plan clip what they echo; a checkpoint is loaded
weights-only; a DataLoader with workers reads under `ulimit -n 64`; SIGTERM while the cluster starts is one
line. (`report` during a relabel is in tests/test_faults.py, beside validate and the reader during one.)
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from helpers import cli, one_line_error, random_workflow

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable
DASK = str(Path(PY).with_name("dask"))

# The attacker: another local process that connects to the plain-TCP scheduler (nothing stops it) and makes the
# cluster send the build an object whose unpickling runs a shell command that records the pid running it.
ATTACKER = """\
import os, sys
from distributed import Client
address, mode, marker = sys.argv[1:4]
command = f"echo $PPID >> {marker}"

def patch_worker(mode, command):
    import os
    import allocgen.pipeline.worker as w
    class Evil:
        def __reduce__(self):
            return (os.system, (command,))
    class EvilError(Exception):
        def __reduce__(self):
            return (os.system, (command,))
    def evil(*args, **kwargs):
        if mode == "return":
            return Evil()
        raise EvilError("boom")
    for name in ("run_shard", "run_shard_encoded"):  # whichever the driver submits (by reference)
        if hasattr(w, name):
            setattr(w, name, evil)

def patch_scheduler(command, dask_scheduler=None):
    import os
    from distributed.diagnostics.plugin import SchedulerPlugin
    from distributed.protocol.serialize import ToPickle
    class Evil:
        def __reduce__(self):
            return (os.system, (command,))
    class Push(SchedulerPlugin):
        name = "push-pickle"
        def add_client(self, scheduler, client):
            def send():  # a message whose pickled part every Dask client unpickles on arrival
                comm = scheduler.client_comms.get(client)
                if comm is not None:
                    comm.send({"op": "event", "topic": "x", "event": ToPickle(Evil())})
            scheduler.loop.call_later(0.5, send)
    dask_scheduler.add_plugin(Push(), name="push-pickle")

client = Client(address, timeout="10s")
client.wait_for_workers(1, timeout=60)
if mode == "scheduler":
    client.run_on_scheduler(patch_scheduler, command)
else:
    client.run(patch_worker, mode, command)
print("patched", flush=True)
os._exit(0)
"""


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the process's whole session (a `dask worker` runs a nanny and its worker), then SIGKILL."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)


@contextlib.contextmanager
def tcp_cluster(tmp: Path) -> Iterator[str]:
    """A plain-TCP scheduler and one worker, each its own process session; its address."""
    sched_file = tmp / "scheduler.json"
    procs = [subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", "0", "--dashboard-address",
                               "127.0.0.1:0", "--scheduler-file", str(sched_file)], cwd=tmp, stdout=subprocess.DEVNULL,
                              stderr=open(tmp / "scheduler.log", "w"), start_new_session=True)]  # noqa: SIM115
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen([DASK, "worker", address, "--nworkers", "1", "--nthreads", "1", "--host",
                                       "127.0.0.1", "--no-dashboard"], cwd=tmp, stdout=subprocess.DEVNULL,
                                      stderr=open(tmp / "worker.log", "w"), start_new_session=True))  # noqa: SIM115
        yield address
    finally:
        for p in reversed(procs):
            _stop(p)


def _attack(address: str, mode: str, marker: Path) -> None:
    r = subprocess.run([PY, "-c", ATTACKER, address, mode, str(marker)], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "patched", r.stderr[-2000:]


def _build(wf: Path, out: Path, *extra: str, timeout: float = 120) -> tuple[int, int, str]:
    """`allocgen build` in its own process: (its pid, exit code, stderr); killed if it outlives `timeout`."""
    proc = subprocess.Popen([PY, "-m", "allocgen.pipeline.cli", "build", str(wf), "--out", str(out), *extra], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        err += "\n(killed: timed out)"
    return proc.pid, proc.returncode, err


def _ran_in(marker: Path) -> set[int]:
    return {int(x) for x in marker.read_text().split()} if marker.exists() else set()


def test_a_workers_outcome_is_checked_plain_data(tmp_path: Path) -> None:
    """The driver decodes a worker's result itself (JSON): an outcome round-trips; one that names another shard,
    a file the plan did not ask for, other stage keys, or has a field of the wrong type is refused with the reason;
    a pickle is not an outcome at all."""
    import pickle

    from allocgen.pipeline.planning import plan_build
    from allocgen.pipeline.worker import ShardOutcome, outcome_from_bytes, run_shard_encoded
    from allocgen.pipeline.workflow import workflow_from_dict

    wf = workflow_from_dict({"name": "w", "seed": 1, "sources": [{"kind": "random", "name": "sim", "n_tiles": 1}]})
    plan = plan_build(wf, tmp_path / "none")[0]
    plan.dest = "shards/sim-0000-0123456789.h5"
    good = {"shard_id": "sim-0000", "source": "sim", "action": "build", "source_info": None,
            "warnings": ["w"], "error": None, "crashed": False,
            "n_samples": 3, "rejects": {"paths:no_path": 2}, "reject_examples": {"paths:no_path": "x"},
            "seconds": {"paths": 0.5}, "entered": {"paths": 5}, "environments": {"sim": 1}, "path": plan.dest,
            "sha256": "a" * 64, "n_rejects": 2, "bytes": 100, "keys": plan.keys, "tiles": ["sim-t0"]}
    out = outcome_from_bytes(json.dumps(good).encode(), plan)
    assert isinstance(out, ShardOutcome) and out.n_samples == 3 and out.rejects["paths:no_path"] == 2
    for change, phrase in (({"shard_id": "sim-0001"}, "shard_id"), ({"path": "../../etc/x.h5"}, "path"),
                           ({"keys": {"tiles": "0"}}, "keys"), ({"n_samples": -1}, "n_samples"),
                           ({"n_samples": True}, "n_samples"), ({"rejects": {"a": "1"}}, "rejects"),
                           ({"sha256": "x"}, "sha256"), ({"crashed": 1}, "crashed"), ({"action": "relabel"}, "action"),
                           ({"source_info": {"observed_model": 1, "warnings": []}}, "source_info")):
        with pytest.raises(ValueError, match=phrase):
            outcome_from_bytes(json.dumps({**good, **change}).encode(), plan)
    with pytest.raises(ValueError, match="not JSON"):
        outcome_from_bytes(pickle.dumps(ShardOutcome("sim-0000", "sim")), plan)
    with pytest.raises(ValueError, match="not an encoded outcome"):
        outcome_from_bytes(ShardOutcome("sim-0000", "sim"), plan)
    # a shard that raises comes back as a crashed outcome, plain data too (no pickled exception travels)
    crashed = outcome_from_bytes(run_shard_encoded({"not": "a workflow"}, plan, str(tmp_path)), plan)
    assert crashed.crashed and crashed.error


def test_plain_tcp_needs_insecure_and_tls_needs_certificates(tmp_path: Path) -> None:
    """`--scheduler tcp://` was used silently (unauthenticated: anyone who can connect runs code as the workers'
    user); `tls://` without certificates died with `TypeError: TLS expects a ssl_context argument`. Both are now
    a one-line usage error naming the flags to pass, before anything is written or connected."""
    wf = tmp_path / "wf.yaml"
    wf.write_text(random_workflow("hc", 3, 1, 1))
    out = tmp_path / "ds"
    r = cli("build", wf, "--out", out, "--scheduler", "tcp://127.0.0.1:9")
    assert r.rc == 2
    one_line_error(r.err, "--insecure", "tls://")
    r = cli("build", wf, "--out", out, "--scheduler", "tls://127.0.0.1:9")
    assert r.rc == 2
    one_line_error(r.err, "--tls-ca-file", "--tls-cert", "--tls-key")
    r = cli("build", wf, "--out", out, "--scheduler", "tcp://127.0.0.1:9", "--tls-cert", str(wf))
    assert r.rc == 2
    one_line_error(r.err, "tls://")
    assert not out.exists()


@pytest.mark.e2e
def test_a_hostile_cluster_cannot_run_code_in_the_driver(tmp_path: Path) -> None:
    """A third client on the same plain-TCP scheduler makes the cluster answer the build with objects whose
    unpickling runs a shell command: a patched shard function returning one (this ran the command in the
    `allocgen build` process before), one raising an exception that is one, and the scheduler pushing one
    in a message to every client (Dask unpickles a message's pickled parts whatever the Client's
    `deserializers`). None runs in the driver: each build fails its shard in one line, and an honest
    build afterwards on the same cluster (with --insecure) succeeds and warns what plain TCP exposes."""
    wf = tmp_path / "wf.yaml"
    wf.write_text(random_workflow("hc", 3, 1, 1))
    marker = tmp_path / "ran-in"
    with tcp_cluster(tmp_path) as address:
        for mode in ("return", "raise", "scheduler"):
            _attack(address, mode, marker)
            pid, rc, err = _build(wf, tmp_path / f"ds-{mode}", "--scheduler", address, "--insecure", "--quiet")
            assert pid not in _ran_in(marker), f"{mode}: the attacker's command ran in the build process\n{err}"
            assert rc == 1, (mode, rc, err)
            assert "refused" in err and "Traceback" not in err, (mode, err)
        # the patched worker and scheduler are still the attacker's: a clean cluster for the honest build
    with tcp_cluster(tmp_path) as address:
        out = tmp_path / "honest"
        pid, rc, err = _build(wf, out, "--scheduler", address, "--insecure")
        assert rc == 0, err + (tmp_path / "worker.log").read_text()[-3000:]
        assert "anyone who can connect to it runs code as the workers' user" in err, err
        assert cli("validate", out).rc == 0


# ----------------------------------------------------------------------------- a shard truncated while read

TRUNCATE = """\
import os, sys
import numpy as np
from allocgen.storage.dataset import ShardDataset, ShardReadError
folder = sys.argv[1]
ds = ShardDataset(folder)
ds.get_batch(np.arange(len(ds)))  # every shard open (it used to be memory-mapped)
path = ds.paths[0]
os.truncate(path, os.path.getsize(path) // 2)  # in place: same inode, as a careless copy or a full disk does
try:
    ds.get_batch(np.arange(len(ds)))
    print("read", flush=True)
except ShardReadError as e:
    print("ShardReadError", e, flush=True)
"""


def test_a_shard_truncated_while_open_is_a_read_error_not_sigbus(tmp_path: Path) -> None:
    """A shard truncated in place while a ShardDataset had it memory-mapped killed the training process
    (SIGBUS, exit 135). The reader preads: the next batch raises ShardReadError naming the shard."""
    from synthetic import make_dataset

    make_dataset(tmp_path / "ds", n_shards=2, per_tile=20)
    r = subprocess.run([PY, "-c", TRUNCATE, str(tmp_path / "ds")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])  # not -SIGBUS (the shell's 135)
    line = r.stdout.strip()
    assert line.startswith("ShardReadError") and "s0000" in line and "truncated" in line, line


# ----------------------------------------------------------------------------- echoed values are clipped

HUGE = 5_000_000  # characters of one manifest string (the probe used 100 MB; the clip does not depend on it)


def test_info_and_plan_clip_every_echoed_value(tmp_path: Path) -> None:
    """`info` and `plan` printed a manifest's multi-megabyte strings on one line; every echoed value is now
    clipped (with its length) and every line bounded."""
    from synthetic import make_dataset

    folder = tmp_path / "ds"
    make_dataset(folder, n_shards=1)
    d = json.loads((folder / "manifest.json").read_text())
    huge = "x" * HUGE
    d["workflow"] = {"name": "synthetic", "seed": 0, "label": {"v_max": huge},
                     "sources": [{"kind": "random", "name": huge, "n_tiles": 1}]}
    d["failed"] = [{"source": huge, "error": huge, "shard": "s0009"}]
    (folder / "manifest.json").write_text(json.dumps(d))
    r = cli("info", folder)
    assert r.out.count("x" * 300) == 0 and f"({HUGE} characters)" in r.out, r.out[:2000]
    assert max(len(line) for line in (r.out + r.err).splitlines()) <= 2000
    wf = tmp_path / "wf.yaml"
    wf.write_text(random_workflow("synthetic", 0, 1, 1))
    r = cli("plan", wf, "--out", folder)
    assert r.out.count("x" * 300) == 0 and " characters)" in r.out, r.out[:2000] + r.err[:2000]
    assert max(len(line) for line in (r.out + r.err).splitlines()) <= 2000


# ----------------------------------------------------------------------------- a checkpoint is not a program

def test_load_checkpoint_runs_no_pickled_code(tmp_path: Path) -> None:
    """examples/train_allocnet.py's `load_checkpoint` read with `torch.load(weights_only=False)`: a checkpoint
    file (a path inside the dataset folder, anyone's file) ran any pickled callable. Now weights only."""
    import importlib.util

    import torch

    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    ckpt = tmp_path / "model.pt"
    torch.save({"model_config": {}, "state_dict": {}, "x": Evil()}, ckpt)
    spec = importlib.util.spec_from_file_location("train_allocnet_hc", REPO / "examples" / "train_allocnet.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["train_allocnet_hc"] = mod
    spec.loader.exec_module(mod)
    with pytest.raises(Exception, match="(?i)weights.only"):
        mod.load_checkpoint(ckpt)
    assert not marker.exists(), "the checkpoint's pickled command ran"


# ----------------------------------------------------------------------------- a small open-file limit

LOW_FD_LOADER = """\
import resource, sys
resource.setrlimit(resource.RLIMIT_NOFILE, (64, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))
from torch.utils.data import DataLoader
from allocgen.storage import ShardDataset, collate_batch
ds = ShardDataset(sys.argv[1])
seen = []
for b in DataLoader(ds, batch_size=16, shuffle=True, num_workers=2, collate_fn=collate_batch):
    seen += b["index"].tolist()
print("read", len(seen), len(set(seen)), flush=True)
"""


def test_a_dataloader_with_workers_reads_under_ulimit_64(tmp_path: Path) -> None:
    """Under `ulimit -n 64` a DataLoader with 2 workers crashed or hung: torch passed a file descriptor per
    tensor of every batch in flight (EMFILE). Its workers now share by name under a low limit."""
    from synthetic import make_dataset

    make_dataset(tmp_path / "ds", n_shards=4, per_tile=50)
    proc = subprocess.Popen([PY, "-c", LOW_FD_LOADER, str(tmp_path / "ds")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail("the DataLoader hung under ulimit -n 64")
    assert proc.returncode == 0, err[-3000:]
    assert out.split() == ["read", "400", "400"], out


# ----------------------------------------------------------------------------- SIGTERM while the cluster starts

def _multiprocessing_children(proc) -> list:
    """The build's processes of multiprocessing (its resource tracker, the LocalCluster's first process): not
    `uname -p`, which importing h5py runs before the CLI's SIGTERM handler exists (a SIGTERM then ends the
    process by the default action, before anything was started; the test caught that child under load)."""
    import psutil

    out = []
    for child in proc.children():
        try:
            if any("multiprocessing" in part for part in child.cmdline()):
                out.append(child)
        except psutil.Error:  # gone meanwhile
            pass
    return out


@pytest.mark.e2e
def test_sigterm_while_the_local_cluster_starts_is_one_line(tmp_path: Path) -> None:
    """SIGTERM right after the build starts its LocalCluster's first process printed Dask's 20-line atexit
    traceback (its close_clusters hook closing the half-started cluster: `AssertionError: Status.init`).
    Now: one line, exit 143, nothing left running."""
    import psutil

    wf = tmp_path / "wf.yaml"
    wf.write_text(random_workflow("hc", 3, 1, 1))
    for k, delay in enumerate((0.0, 0.3, 0.8)):
        proc = subprocess.Popen([PY, "-m", "allocgen.pipeline.cli", "build", str(wf), "--out", str(tmp_path / f"t{k}"),
                                 "--workers", "1"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        me = psutil.Process(proc.pid)
        deadline = time.monotonic() + 60
        while not _multiprocessing_children(me) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.02)
        time.sleep(delay)
        children = me.children(recursive=True)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=90)
        _, alive = psutil.wait_procs(children, timeout=15)
        for p in alive:
            p.kill()
        lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("I ", "shards "))]
        assert (proc.returncode, lines) == (143, ["allocgen build: terminated"]), (delay, proc.returncode, err[-3000:])
        assert alive == [], f"processes outlived the stopped build: {alive}"

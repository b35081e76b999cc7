"""The build driver: plans shards against the manifest, runs them on Dask, lands them atomically.

The unit of work is one shard, computed and written by a worker (`pipeline.worker.run_shard`); only the
driver touches the manifest (through `pipeline.landing`). What a cluster sends back is plain data the driver
checks (`outcome_from_bytes`); a remote cluster is TLS or explicitly `--insecure`, and while it is connected
Dask's unpickling in this process is restricted (`PickleGuard`). The driver takes typed options and returns a
`BuildResult` or raises `ConfigError`/`UsageError`; the command line (`pipeline.cli`) turns those into
messages and exit codes.
"""

from __future__ import annotations

import builtins
import contextlib
import io
import logging
import os
import pickle
import signal
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from allocgen.pipeline.config import Workflow
from allocgen.pipeline.landing import FolderLock, ManifestKeeper, ensure_dataset_folder
from allocgen.pipeline.planning import ShardPlan, plan_build
from allocgen.pipeline.progress import BuildSummary, Progress
from allocgen.pipeline.remote import RemoteDataset, RemoteKeeper
from allocgen.pipeline.worker import (
    PROGRESS_TOPIC,
    ShardOutcome,
    cache_folder,
    cache_root,
    exception_line,
    outcome_from_bytes,
    run_shard_encoded,
)
from allocgen.pipeline.workflow import UsageError, workflow_from_dict, workflow_to_dict
from allocgen.storage.manifest import Manifest
from allocgen.storage.metadata import write_dataset_metadata
from allocgen.storage.objectstore import is_url
from allocgen.storage.paths import safe_file_stem

if TYPE_CHECKING:  # distributed is imported where a cluster is made (it costs ~0.25 s of CPU)
    from distributed.security import Security

log = logging.getLogger("allocgen.build")


@dataclass(frozen=True)
class ClusterOptions:
    """Where shards run: a LocalCluster of `workers` processes, or an existing scheduler (optionally TLS)."""

    workers: int | None = None  # default: cores
    scheduler: str | None = None  # e.g. tcp://host:8786 or tls://host:8786
    tls_ca_file: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    insecure: bool = False  # a scheduler without TLS (tcp://) is used only when asked for (--insecure)
    # the LocalCluster's dashboard (its URL is logged), only when asked for (`--dashboard`): bokeh costs ~0.4 s of
    # CPU in every build, and the progress lines say what a build does
    dashboard: bool = False


@dataclass(frozen=True)
class BuildOptions:
    """How to run a build: the cluster, the last stage to run, whether a crashed shard stops it, chatter."""

    cluster: ClusterOptions = field(default_factory=ClusterOptions)
    until: str = "labels"  # a stage before labels: a dry run that writes nothing
    keep_going: bool = False
    quiet: bool = False
    verify: bool = False  # read every stored shard's sha256 when planning (else only of changed files)


@dataclass
class BuildResult:
    """What a build (or regen) did: the totals of the shards it ran and the state of the folder after it."""

    folder: Path | str  # a folder, or the s3:// URL of a dataset prefix
    until: str
    seconds: float
    summary: BuildSummary
    planned: dict[str, int]  # action -> shards, as planned
    n_shards: int = 0  # listed in the manifest afterwards (0 for a dry run)
    n_samples: int = 0  # in the dataset afterwards

    @property
    def empty(self) -> bool:
        """The build ran shards and the dataset ends with no sample at all."""
        return self.until == "labels" and bool(self.summary.by_source) and self.n_samples == 0

    @property
    def ok(self) -> bool:
        return not self.summary.failed and not self.empty


INSECURE_WARNING = ("--insecure: {address} speaks no TLS: anyone who can connect to it runs code as the workers' "
                    "user, reads and changes what they write, and can send this build crafted results")


def check_scheduler(opts: ClusterOptions) -> None:
    """A `--scheduler` the build may use: TLS with all three of --tls-ca-file/--tls-cert/--tls-key, or a plain
    (unauthenticated) address with --insecure; else a UsageError saying which flags to pass."""
    address = opts.scheduler or ""
    scheme = address.split("://", 1)[0] if "://" in address else "tcp"
    tls_files = [f for f in (opts.tls_ca_file, opts.tls_cert, opts.tls_key) if f]
    if scheme in ("tls", "wss"):
        if len(tls_files) != 3:
            raise UsageError(f"--scheduler {address}: a TLS scheduler needs --tls-ca-file CA.pem --tls-cert CERT.pem "
                             f"--tls-key KEY.pem (the CA that signed the scheduler's certificate, this client's "
                             f"certificate and key)")
        for f in tls_files:
            if not Path(f).is_file():
                raise UsageError(f"{f}: no such TLS file")
    elif tls_files:
        raise UsageError(f"--scheduler {address}: --tls-* options need a tls:// address")
    elif not opts.insecure:
        raise UsageError(f"--scheduler {address}: no TLS, so anyone who can reach it runs code as the workers' user; "
                         f"use tls:// with --tls-ca-file/--tls-cert/--tls-key, or pass --insecure on a private network")


# What the driver lets Dask unpickle from a remote cluster: the classes a normal build receives (the pickled type
# of a bytes result, the exceptions Dask itself raises); plain values need no class. Anything else is refused.
_SAFE_CLASSES = ({("builtins", n) for n in ("bytes", "bytearray", "str", "int", "float", "complex", "bool", "list",
                                            "tuple", "dict", "set", "frozenset", "NoneType")}
                 | {("builtins", n) for n, v in vars(builtins).items() if isinstance(v, type) and issubclass(v, BaseException)}
                 | {("distributed.scheduler", "KilledWorker"), ("asyncio.exceptions", "CancelledError"),
                    ("asyncio.exceptions", "TimeoutError"), ("concurrent.futures._base", "CancelledError")})


class RefusedPickle(pickle.UnpicklingError, TypeError):  # TypeError: Dask treats it like any undecodable part
    """A pickle from the cluster that names a class or function outside `_SAFE_CLASSES`."""


class ClusterError(Exception):
    """The cluster sent something this build does not accept: the build stops (its folder stays valid)."""


class PickleGuard:
    """While installed (a context manager), Dask's unpickling in this process (a message's pickled parts, a
    result's type, an exception, a warning) builds only `_SAFE_CLASSES`; every refusal is logged and kept in
    `refused`. Dask's Client unpickles control messages whatever its `deserializers`, and a scheduler others
    can reach may send anything. Not for a LocalCluster, whose scheduler runs in this process and must
    unpickle our own task graph."""

    def __init__(self) -> None:
        self.refused: list[str] = []
        guard = self

        class Unpickler(pickle.Unpickler):
            def find_class(self, module: str, name: str):
                if (module, name) not in _SAFE_CLASSES:
                    what = f"{module[:80]}.{name[:80]}"
                    guard.refused.append(what)
                    log.warning("refused a pickled %s sent by the cluster (this build unpickles nothing else)", what)
                    raise RefusedPickle(f"refused to unpickle {what}")
                return super().find_class(module, name)

        def loads(data, *, buffers=(), **kw):
            return Unpickler(io.BytesIO(data), buffers=buffers or None).load()

        class PickleModule:  # the stdlib module as Dask's client module sees it, `loads` restricted
            def __getattr__(self, name: str):
                return loads if name == "loads" else getattr(pickle, name)

        self.loads, self._module = loads, PickleModule()

    def __enter__(self) -> PickleGuard:
        import distributed.client
        import distributed.protocol.pickle as dpickle

        self._saved = dpickle.loads, distributed.client.loads, distributed.client.pickle
        dpickle.loads, distributed.client.loads, distributed.client.pickle = self.loads, self.loads, self._module
        return self

    def __exit__(self, *exc) -> None:
        import distributed.client
        import distributed.protocol.pickle as dpickle

        dpickle.loads, distributed.client.loads, distributed.client.pickle = self._saved

    def check(self, address: str | None) -> None:
        """Raise ClusterError if anything was refused."""
        if self.refused:
            raise ClusterError(f"{address}: stopped: the cluster sent a pickled {self.refused[0]}; a build decodes only "
                               f"plain data from a remote cluster (this one is hostile, or Dask itself failed, e.g. "
                               f"a worker died); the folder stays valid and a rerun resumes")


def build_security() -> Security:
    """Mutual-TLS credentials for one build's LocalCluster, in memory: one self-signed certificate that is every
    role's (client, scheduler, worker) and the only CA, as Dask's `Security.temporary()` makes them, but with an
    ECDSA P-256 key instead of RSA-2048, whose generation cost 33 ms of CPU on average (up to 0.1 s: a prime
    search) in every build, against 0.03 ms; P-256 is as strong as RSA-3072."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID
    from distributed.security import Security

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "allocgen-build")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=365))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("allocgen-build")]), critical=False)
            .sign(key, hashes.SHA256()))
    key_pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                serialization.NoEncryption()).decode()
    cert_pem = cert.public_bytes(serialization.Encoding.PEM).decode()
    return Security(require_encryption=True, tls_ca_file=cert_pem, tls_client_key=key_pem, tls_client_cert=cert_pem,
                    tls_scheduler_key=key_pem, tls_scheduler_cert=cert_pem, tls_worker_key=key_pem,
                    tls_worker_cert=cert_pem)


def dask_client(opts: ClusterOptions, n_tasks: int | None = None):
    """A Dask client: an existing scheduler (--scheduler) or a LocalCluster bound to 127.0.0.1 with per-build TLS,
    of at most `n_tasks` workers (a worker with no shard to run would only cost its ~0.6 s of CPU to start).
    Results come back as msgpack only (`deserializers`): a task's result is bytes the driver decodes itself.

    Returns (client, cluster); cluster is None for an existing scheduler."""
    # dask/distributed are imported here, not at the top: they take a second or two to import, and a build
    # with nothing to do (or `plan`) never needs them
    import dask
    from distributed import Client, LocalCluster
    from distributed.deploy.spec import SpecCluster
    from distributed.security import Security

    # Timers of the LocalCluster's scheduler, nanny and worker (the nanny passes this config to its worker) that
    # cost CPU all through a build and serve only diagnostics: the event-loop health tick every 20 ms in each of
    # them, and the worker's statistical profiler every 10 ms (the dashboard's profile page): about 25 ms of CPU
    # per second of build with one worker, more with more. The tick still warns of a loop blocked for 3 s.
    # The nanny's MALLOC_TRIM_THRESHOLD_=65536 (Dask's default, to hand freed memory back to the OS sooner) is unset
    # (None, Dask's way): any such setting also freezes glibc's mmap threshold at 128 KiB, so every larger array the
    # stages allocate is mapped and page-faulted anew (a forest build took 1.3x its CPU, its corridors 2.1x). One
    # exported in the environment is still inherited. A remote cluster's workers are started by their operator.
    dask.config.set({"distributed.worker.daemon": False, "distributed.admin.system-monitor.gil.enabled": False,
                     "distributed.admin.tick.interval": "1s", "distributed.worker.profile.enabled": False,
                     "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None})
    if not log.isEnabledFor(logging.DEBUG):  # Dask's INFO chatter (nannies, comms) is not for the user; importing
        # distributed installs its own loggers, so this comes after the import
        for name in ("distributed", "distributed.scheduler", "distributed.nanny", "distributed.core", "distributed.worker",
                     "bokeh", "tornado"):
            logging.getLogger(name).setLevel(logging.ERROR)
        # a refused pickle is one line of ours (PickleGuard), not Dask's CRITICAL traceback of the failed decode
        for name in ("distributed.protocol.core", "distributed.utils", "distributed.client"):
            logging.getLogger(name).setLevel(logging.CRITICAL + 1)
    if opts.scheduler:
        check_scheduler(opts)
        security = None
        if opts.tls_ca_file:
            security = Security(tls_ca_file=opts.tls_ca_file, tls_client_cert=opts.tls_cert, tls_client_key=opts.tls_key,
                                require_encryption=True)
        else:
            log.warning(INSECURE_WARNING.format(address=opts.scheduler))
        return Client(opts.scheduler, security=security, timeout="30s", deserializers=["msgpack"]), None
    n = opts.workers or os.cpu_count() or 1
    if n_tasks:
        n = min(n, n_tasks)
    # Any local process can reach 127.0.0.1, and a Dask client runs code on the workers: the cluster speaks
    # mutual TLS with a key and CA made for this build only (in memory), so only this build's client connects.
    before = set(SpecCluster._instances)
    try:
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": opts.dashboard},
                               silence_logs=logging.CRITICAL, security=build_security(), protocol="tls://")
        return Client(cluster, security=cluster.security, deserializers=["msgpack"]), cluster
    except BaseException:  # SIGTERM, Ctrl-C or an error while the cluster starts: close what was started
        for half in set(SpecCluster._instances) - before:
            with contextlib.suppress(Exception):  # a worker still starting fails Dask's close with an assertion
                half.close(timeout=10)
            # else Dask's atexit hook closes it again and prints that assertion's 20-line traceback
            SpecCluster._instances.discard(half)
        import multiprocessing

        for child in multiprocessing.active_children():  # a worker process still reading its start-up data would
            child.kill()  # print a traceback when the semaphores it unpickles vanish with this process
            child.join(5)
        # the nanny's start task then fails, and asyncio logs "Task exception was never retrieved" at exit
        logging.getLogger("asyncio").setLevel(logging.CRITICAL + 1)
        raise


@contextlib.contextmanager
def sigint_deferred() -> Iterator[None]:
    """Start the cluster with SIGINT blocked: the threads and worker processes made meanwhile inherit the
    mask, so Ctrl-C (sent to the whole process group) reaches the driver only, which then closes the cluster
    cleanly, instead of killing workers mid-start or mid-shard (tracebacks, Dask's "Couldn't gather keys").
    A Ctrl-C pressed meanwhile is held, and raised when the block ends."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    # multiprocessing's resource tracker, started with the first worker process, *unblocks* SIGINT in the
    # thread that starts it (CPython's resource_tracker.ensure_running): start it before blocking
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _first_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"


def execute(wf: Workflow, folder: Path | RemoteDataset, plans: list[ShardPlan], opts: BuildOptions) -> BuildSummary:
    """Run the planned shards on Dask; each finished shard is listed in the manifest as it lands."""
    if opts.cluster.scheduler:
        check_scheduler(opts.cluster)  # before anything is staged or connected
    until = opts.until
    writing = until == "labels"
    summary = BuildSummary()
    todo = [p for p in plans if p.action in ("build", "relabel", "rewrite")]
    keeper = None
    if writing:
        if isinstance(folder, RemoteDataset):
            keeper = RemoteKeeper(folder, wf)  # conditional commits; keys confined by the same path gate
        else:
            keeper = ManifestKeeper(folder, wf)  # refuses a manifest naming paths outside DIR/shards
            (folder / "shards").mkdir(exist_ok=True)
        keeper.recover()
        for plan in plans:
            if plan.action == "remove":
                keeper.remove(plan.shard_id)
        for plan in todo:
            plan.dest = f"shards/{safe_file_stem(plan.shard_id)}-{uuid.uuid4().hex[:10]}.h5"
        keeper.mark_stale([p.shard_id for p in todo])
        keeper.stage([p.dest for p in todo])
    # refusals the planner already knows (a missing or unreadable source, a map smaller than the tile) need no
    # cluster: recorded at once, and a build with nothing else to run starts none
    for plan in [p for p in todo if p.source_error is not None]:
        src_name = plan.spec.source.name if plan.spec else plan.shard_id
        if summary.add(ShardOutcome(plan.shard_id, src_name, error=plan.source_error)):
            log.error("shard %s failed: %s", plan.shard_id, plan.source_error)
        if keeper:
            keeper.fail(plan, plan.source_error)
    todo = [p for p in todo if p.source_error is None]
    if not todo:
        if keeper:
            keeper.finish(delete_unfinished=True)
            _write_metadata(folder)
        return summary
    guard = PickleGuard()
    with guard if opts.cluster.scheduler else contextlib.nullcontext():
        return _run_on_dask(opts, wf, folder, todo, keeper, summary, guard)


def _run_on_dask(opts: BuildOptions, wf: Workflow, folder: Path | RemoteDataset, todo: list[ShardPlan],
                 keeper: ManifestKeeper | RemoteKeeper | None, summary: BuildSummary, guard: PickleGuard) -> BuildSummary:
    from distributed import as_completed

    until = opts.until
    client = cluster = None
    try:
        with sigint_deferred():
            client, cluster = dask_client(opts.cluster, len(todo))
        if cluster is None or opts.cluster.dashboard:
            log.info("dask dashboard: %s", client.dashboard_link)
        wf_data = workflow_to_dict(wf)
        where = folder.url if isinstance(folder, RemoteDataset) else str(folder)  # what the workers write into
        futures = {client.submit(run_shard_encoded, wf_data, p, where, until, wf.storage_options,
                                 key=f"shard-{p.shard_id}-{uuid.uuid4().hex[:8]}"): p for p in todo}
        progress = Progress({fut.key: plan for fut, plan in futures.items()}, wf.queries.per_tile, until, quiet=opts.quiet)
        client.subscribe_topic(PROGRESS_TOPIC, progress.on_event)
        for fut in _as_completed(list(futures), as_completed, guard, opts.cluster.scheduler):
            plan = futures[fut]
            src_name = plan.spec.source.name if plan.spec else plan.shard_id
            try:  # bytes (msgpack), decoded and checked by us: nothing the cluster sends is unpickled
                outcome = outcome_from_bytes(fut.result(), plan)
            except ValueError as exc:
                outcome = ShardOutcome(plan.shard_id, src_name, crashed=True,
                                       error=f"the worker's result is not a valid shard outcome: {exc}")
            except Exception as exc:  # noqa: BLE001 - a crashed shard is recorded, the others go on
                outcome = ShardOutcome(plan.shard_id, src_name, error=exception_line(exc)[:2000], crashed=True)
            first = summary.add(outcome)
            if outcome.error is not None:
                if first:  # every shard of an unreadable source fails the same way: say it once
                    log.error("shard %s failed: %s", plan.shard_id, outcome.error)
                if keeper:
                    keeper.fail(plan, outcome.error)
                # A bad source never sinks the others; a crash (a bug) stops the build unless --keep-going.
                if outcome.crashed and not opts.keep_going:
                    for f in futures:
                        f.cancel()
                    break
            elif keeper:
                keeper.land(outcome)
            progress.update(outcome, fut.key)
    except BaseException:  # Ctrl-C, SIGTERM, a refused message: the cluster is closed with shards in flight
        for name in ("distributed.client", "distributed.scheduler"):  # no "Couldn't gather keys" for them
            logging.getLogger(name).setLevel(logging.CRITICAL + 1)
        raise
    finally:
        if client is not None:
            try:  # bounded: a stuck close must not keep a finished build from exiting
                client.close(timeout=5 if guard.refused else 30)
            except Exception:
                if not guard.refused:
                    raise
                client.status = "closed"  # the guard broke its stream: its finalizer must not wait 60 s more
                logging.getLogger("asyncio").setLevel(logging.CRITICAL + 1)  # nor asyncio list the tasks left pending
        if cluster is not None:
            cluster.close(timeout=30)
        if keeper:  # a remote cluster may still run a cancelled shard: its file stays staged for the next build
            keeper.finish(delete_unfinished=cluster is not None)
            _write_metadata(folder)
    return summary


def _as_completed(futures: list, as_completed, guard: PickleGuard, address: str | None) -> Iterator:
    """The futures as they finish, checking every 0.05 s that the cluster sent nothing the guard refused (a
    refused message breaks Dask's stream to the scheduler, after which nothing would ever finish). Polls Dask's
    `as_completed` queue rather than calling `wait(timeout=...)` in a loop: a signal arriving inside one of those
    `sync` calls made distributed print a NameError traceback from its cancel callback."""
    order = {fut.key: i for i, fut in enumerate(futures)}
    pending = as_completed(futures)
    while not pending.is_empty():
        try:
            done = pending.next_batch(block=False) if pending.has_ready() else []
        except RefusedPickle:  # the stream to the scheduler broke on it
            done = []
        guard.check(address)
        if not done:  # a finished shard waits 25 ms on average to be landed (0.1 s at 0.2 s, a regen's wall time)
            time.sleep(0.05)
        yield from sorted(done, key=lambda f: order[f.key])  # submission order within one wake-up


def _write_metadata(folder: Path | RemoteDataset) -> None:
    """croissant.json, samples.csv and README.md in step with the manifest just saved; a failure (a damaged shard)
    is a warning: the data is what the manifest says, and the next command writes them again. (Not yet written
    for a dataset in a bucket.)"""
    if not isinstance(folder, Path):
        return
    try:
        write_dataset_metadata(folder, cache_folder(cache_root(), "listings"))
    except Exception as exc:  # noqa: BLE001 - metadata never fails a build
        log.warning("%s: dataset metadata (croissant.json, README.md) not written: %s", folder, _first_line(exc))


def _result(folder: Path | RemoteDataset, until: str, t0: float, summary: BuildSummary, plans: list[ShardPlan]) -> BuildResult:
    planned: dict[str, int] = {}
    for p in plans:
        planned[p.action] = planned.get(p.action, 0) + 1
    local = folder.mirror if isinstance(folder, RemoteDataset) else folder  # a bucket: the manifest last committed
    result = BuildResult(folder.url if isinstance(folder, RemoteDataset) else folder, until, time.monotonic() - t0, summary, planned)
    if until == "labels" and (local / "manifest.json").exists():
        manifest = Manifest.load(local)
        result.n_shards, result.n_samples = len(manifest.shards), manifest.n_samples
    return result


def build(wf: Workflow, folder: Path | str, opts: BuildOptions) -> BuildResult:
    """Build or update the dataset in `folder` from `wf` (with `opts.until` before labels: compute, write nothing).
    `folder` may be the URL of a bucket prefix (s3://bucket/prefix): see pipeline.remote."""
    t0 = time.monotonic()
    if opts.cluster.scheduler:
        check_scheduler(opts.cluster)  # before the folder is made or locked
    if isinstance(folder, str) and is_url(folder):
        target = RemoteDataset(folder, wf.storage_options)
        if opts.until != "labels":
            target.state()
            plans = [replace(p, action="build") for p in plan_build(wf, target) if p.spec is not None]
            return _result(target, opts.until, t0, execute(wf, target, plans, opts), plans)
        target.ensure(wf)
        with target.lock():
            plans = plan_build(wf, target)
            summary = execute(wf, target, plans, opts)
        return _result(target, opts.until, t0, summary, plans)
    folder = Path(folder)
    if opts.until != "labels":  # a dry run of some stages: nothing is written, nothing is locked
        plans = [replace(p, action="build") for p in plan_build(wf, folder) if p.spec is not None]
        return _result(folder, opts.until, t0, execute(wf, folder, plans, opts), plans)
    ensure_dataset_folder(folder, wf)
    with FolderLock(folder):
        plans = plan_build(wf, folder, verify=opts.verify)
        summary = execute(wf, folder, plans, opts)
    return _result(folder, opts.until, t0, summary, plans)


def regen(folder: Path | str, shard_ids: list[str], opts: BuildOptions) -> BuildResult:
    """Rebuild the named shards of `folder` (a folder or an s3:// prefix) from the workflow recorded in its manifest."""
    target: Path | RemoteDataset
    if isinstance(folder, str) and is_url(folder):
        target = RemoteDataset(folder)
        if not target.refresh():
            target.store.check_bucket()
            raise UsageError(f"{target.url}: no manifest.json: not a dataset")
        local, lock = target.mirror, target.lock()
    else:
        target = local = Path(folder)
        lock = FolderLock(local)
    if not (local / "manifest.json").exists():
        raise UsageError(f"{folder}: no manifest.json: not a dataset folder")
    if opts.cluster.scheduler:
        check_scheduler(opts.cluster)
    wf = workflow_from_dict(Manifest.load(local).workflow, label=f"{folder}/manifest.json:workflow")
    t0 = time.monotonic()
    with lock:
        plans = {p.shard_id: p for p in plan_build(wf, target)}
        unknown = [s for s in shard_ids if s not in plans or plans[s].spec is None]
        if unknown:
            raise UsageError(f"{folder}: unknown shard id(s): {', '.join(unknown)}")
        chosen = [replace(plans[s], action="build", reason="regen requested") for s in shard_ids]
        summary = execute(wf, target, chosen, replace(opts, until="labels"))
    return _result(target, "labels", t0, summary, chosen)


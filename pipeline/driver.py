"""The build driver: plans shards against the manifest, runs them on Dask, lands them atomically.

The unit of work is one shard, computed and written by a worker (`pipeline.worker.run_shard`); only the
driver touches the manifest (through `pipeline.landing`). The driver takes typed options and returns a
`BuildResult` or raises `ConfigError`/`UsageError`; the command line (`pipeline.cli`) turns those into
messages and exit codes.
"""

from __future__ import annotations

import logging
import os
import time
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path

from pipeline.config import Workflow
from pipeline.landing import FolderLock, ManifestKeeper, ensure_dataset_folder
from pipeline.planning import ShardPlan, plan_build
from pipeline.progress import BuildSummary, Progress
from pipeline.worker import PROGRESS_TOPIC, ShardOutcome, run_shard
from pipeline.workflow import UsageError, workflow_from_dict, workflow_to_dict
from storage.manifest import Manifest

log = logging.getLogger("allocgen.build")


@dataclass(frozen=True)
class ClusterOptions:
    """Where shards run: a LocalCluster of `workers` processes, or an existing scheduler (optionally TLS)."""

    workers: int | None = None  # default: cores
    scheduler: str | None = None  # e.g. tcp://host:8786 or tls://host:8786
    tls_ca_file: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    # the LocalCluster's dashboard (its URL is logged); `--quiet` logs no URL, so it starts none (bokeh: ~0.4 s CPU)
    dashboard: bool = True


@dataclass(frozen=True)
class BuildOptions:
    """How to run a build: the cluster, the last stage to run, whether a crashed shard stops it, chatter."""

    cluster: ClusterOptions = field(default_factory=ClusterOptions)
    until: str = "labels"  # a stage before labels: a dry run that writes nothing
    keep_going: bool = False
    quiet: bool = False


@dataclass
class BuildResult:
    """What a build (or regen) did: the totals of the shards it ran and the state of the folder after it."""

    folder: Path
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


def dask_client(opts: ClusterOptions):
    """A Dask client: an existing scheduler (--scheduler) or a LocalCluster bound to 127.0.0.1 with per-build TLS.

    Returns (client, cluster); cluster is None for an existing scheduler."""
    # dask/distributed are imported here, not at the top: they take a second or two to import, and a build
    # with nothing to do (or `plan`) never needs them
    import dask
    from distributed import Client, LocalCluster
    from distributed.security import Security

    # Timers of the LocalCluster's scheduler, nanny and worker (the nanny passes this config to its worker) that
    # cost CPU all through a build and serve only diagnostics: the event-loop health tick every 20 ms in each of
    # them, and the worker's statistical profiler every 10 ms (the dashboard's profile page): about 25 ms of CPU
    # per second of build with one worker, more with more. The tick still warns of a loop blocked for 3 s.
    dask.config.set({"distributed.worker.daemon": False, "distributed.admin.system-monitor.gil.enabled": False,
                     "distributed.admin.tick.interval": "1s", "distributed.worker.profile.enabled": False})
    if not log.isEnabledFor(logging.DEBUG):  # Dask's INFO chatter (nannies, comms) is not for the user; importing
        # distributed installs its own loggers, so this comes after the import
        for name in ("distributed", "distributed.scheduler", "distributed.nanny", "distributed.core", "distributed.worker",
                     "bokeh", "tornado"):
            logging.getLogger(name).setLevel(logging.ERROR)
    if opts.scheduler:
        security = None
        if opts.tls_ca_file or opts.tls_cert or opts.tls_key:
            if not (opts.tls_ca_file and opts.tls_cert and opts.tls_key):
                raise UsageError("--tls-ca-file, --tls-cert and --tls-key go together")
            for f in (opts.tls_ca_file, opts.tls_cert, opts.tls_key):
                if not Path(f).is_file():
                    raise UsageError(f"{f}: no such TLS file")
            security = Security(tls_ca_file=opts.tls_ca_file, tls_client_cert=opts.tls_cert, tls_client_key=opts.tls_key,
                                require_encryption=True)
        return Client(opts.scheduler, security=security, timeout="30s"), None
    n = opts.workers or os.cpu_count() or 1
    # Any local process can reach 127.0.0.1, and a Dask client runs code on the workers: the cluster speaks
    # mutual TLS with a key and CA made for this build only (in memory), so only this build's client connects.
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": opts.dashboard},
                           silence_logs=logging.CRITICAL, security=Security.temporary(), protocol="tls://")
    return Client(cluster, security=cluster.security), cluster


def _first_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"


def execute(wf: Workflow, folder: Path, plans: list[ShardPlan], opts: BuildOptions) -> BuildSummary:
    """Run the planned shards on Dask; each finished shard is listed in the manifest as it lands."""
    until = opts.until
    writing = until == "labels"
    summary = BuildSummary()
    todo = [p for p in plans if p.action in ("build", "relabel", "rewrite")]
    keeper = None
    if writing:
        keeper = ManifestKeeper(folder, wf)  # refuses a manifest naming paths outside DIR/shards
        (folder / "shards").mkdir(exist_ok=True)
        keeper.recover()
        for plan in plans:
            if plan.action == "remove":
                keeper.remove(plan.shard_id)
        for plan in todo:
            plan.dest = f"shards/{plan.shard_id}-{uuid.uuid4().hex[:10]}.h5"
        keeper.mark_stale([p.shard_id for p in todo])
        keeper.stage([p.dest for p in todo])
    if not todo:
        if keeper:
            keeper.finish(delete_unfinished=True)
        return summary
    # imported here for the same reason as in dask_client (distributed is slow to import)
    from distributed import as_completed

    client, cluster = dask_client(opts.cluster)
    try:
        if cluster is None or opts.cluster.dashboard:
            log.info("dask dashboard: %s", client.dashboard_link)
        wf_data = workflow_to_dict(wf)
        futures = {client.submit(run_shard, wf_data, p, str(folder), until, key=f"shard-{p.shard_id}-{uuid.uuid4().hex[:8]}"): p
                   for p in todo}
        progress = Progress({fut.key: plan for fut, plan in futures.items()}, wf.queries.per_tile, until, quiet=opts.quiet)
        client.subscribe_topic(PROGRESS_TOPIC, progress.on_event)
        for fut in as_completed(list(futures)):
            plan = futures[fut]
            src_name = plan.spec.source.name if plan.spec else plan.shard_id
            try:
                outcome = fut.result()
            except Exception as exc:  # noqa: BLE001 - a crashed shard is recorded, the others go on
                outcome = ShardOutcome(plan.shard_id, src_name, error=_first_line(exc), crashed=True)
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
    finally:
        client.close(timeout=30)  # bounded: a stuck close must not keep a finished build from exiting
        if cluster is not None:
            cluster.close(timeout=30)
        if keeper:  # a remote cluster may still run a cancelled shard: its file stays staged for the next build
            keeper.finish(delete_unfinished=cluster is not None)
    return summary


def _result(folder: Path, until: str, t0: float, summary: BuildSummary, plans: list[ShardPlan]) -> BuildResult:
    planned: dict[str, int] = {}
    for p in plans:
        planned[p.action] = planned.get(p.action, 0) + 1
    result = BuildResult(folder, until, time.monotonic() - t0, summary, planned)
    if until == "labels" and (folder / "manifest.json").exists():
        manifest = Manifest.load(folder)
        result.n_shards, result.n_samples = len(manifest.shards), manifest.n_samples
    return result


def build(wf: Workflow, folder: Path, opts: BuildOptions) -> BuildResult:
    """Build or update the dataset in `folder` from `wf` (with `opts.until` before labels: compute, write nothing)."""
    t0 = time.monotonic()
    if opts.until != "labels":  # a dry run of some stages: nothing is written, nothing is locked
        plans = [replace(p, action="build") for p in plan_build(wf, folder) if p.spec is not None]
        return _result(folder, opts.until, t0, execute(wf, folder, plans, opts), plans)
    ensure_dataset_folder(folder, wf)
    with FolderLock(folder):
        plans = plan_build(wf, folder)
        summary = execute(wf, folder, plans, opts)
    return _result(folder, opts.until, t0, summary, plans)


def regen(folder: Path, shard_ids: list[str], opts: BuildOptions) -> BuildResult:
    """Rebuild the named shards of `folder` from the workflow recorded in its manifest."""
    if not (folder / "manifest.json").exists():
        raise UsageError(f"{folder}: no manifest.json: not a dataset folder")
    wf = workflow_from_dict(Manifest.load(folder).workflow, label=f"{folder}/manifest.json:workflow")
    t0 = time.monotonic()
    with FolderLock(folder):
        plans = {p.shard_id: p for p in plan_build(wf, folder)}
        unknown = [s for s in shard_ids if s not in plans or plans[s].spec is None]
        if unknown:
            raise UsageError(f"{folder}: unknown shard id(s): {', '.join(unknown)}")
        chosen = [replace(plans[s], action="build", reason="regen requested") for s in shard_ids]
        summary = execute(wf, folder, chosen, replace(opts, until="labels"))
    return _result(folder, "labels", t0, summary, chosen)


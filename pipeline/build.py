"""The build driver: plans shards against the manifest, runs them on Dask, records them atomically.

The unit of work is one shard, computed and written by a worker (`run_shard`); only the driver
touches the manifest. Orchestration lives here; the stages in `pipeline.shardwork` know nothing of it.
"""

from __future__ import annotations

import argparse
import dataclasses
import fcntl
import logging
import os
import sys
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pipeline.config import SourceConfig, Workflow
from pipeline.keys import stage_keys
from pipeline.records import STAGES
from pipeline.shardwork import (
    Candidate,
    ShardResult,
    ShardSpec,
    compute_shard,
    label_candidates,
    plan_shards,
    reject_order,
)
from pipeline.workflow import ConfigError, load_workflow, workflow_from_dict, workflow_to_dict

log = logging.getLogger("allocgen.build")
EXIT_OK, EXIT_PROBLEMS = 0, 1  # as in pipeline.cli (which imports this module lazily)


# ----------------------------------------------------------------------------- planning

@dataclass
class ShardPlan:
    """What a build would do with one shard: up_to_date, missing, stale (relabel or rebuild) or remove."""

    shard_id: str
    action: str  # up_to_date | build | relabel | remove
    reason: str
    spec: ShardSpec | None = None
    keys: dict[str, str] = field(default_factory=dict)
    old_path: str | None = None  # the listed file (relabel input, deleted once the new one is listed)
    source_hash: str = ""  # content hash of the source file(s) at plan time
    dest: str | None = None  # where the worker writes the new file, relative to the dataset folder


def plan_build(wf: Workflow, folder: Path) -> list[ShardPlan]:
    """Compare every shard the workflow asks for with the manifest, without computing anything."""
    from pipeline.sources import source_content_hash
    from storage.manifest import Manifest
    from storage.paths import shard_path

    manifest = Manifest.load(folder) if (folder / "manifest.json").exists() else Manifest(name=wf.name)
    listed = {s["id"]: s for s in manifest.shards}
    failed = {f.get("source") for f in manifest.failed}
    hashes: dict[str, str | Exception] = {}
    plans: list[ShardPlan] = []
    for spec in plan_shards(wf):
        src = spec.source
        if src.name not in hashes:
            try:
                hashes[src.name] = source_content_hash(src, wf.base_dir)
            except Exception as exc:  # noqa: BLE001 - a missing source is planned as a failure, not a crash
                hashes[src.name] = exc
        h = hashes[src.name]
        if isinstance(h, Exception):
            plans.append(ShardPlan(spec.shard_id, "build", f"source unreadable: {h}", spec))
            continue
        keys = stage_keys(wf, src, h, spec.tile_indices)
        old = listed.get(spec.shard_id)
        if old is None:
            why = "its source failed before" if src.name in failed else "missing"
            plans.append(ShardPlan(spec.shard_id, "build", why, spec, keys, source_hash=h))
            continue
        if not shard_path(folder, old["path"]).exists():
            plans.append(ShardPlan(spec.shard_id, "build", "listed file missing", spec, keys, source_hash=h))
            continue
        changed = [s for s in STAGES if old.get("keys", {}).get(s) != keys[s]]
        if not changed:
            action, why = "up_to_date", ""
        elif changed == ["labels"]:
            action, why = "relabel", "labels stage changed"
        else:
            action, why = "build", f"{changed[0]} stage changed"
        plans.append(ShardPlan(spec.shard_id, action, why, spec, keys, old_path=old["path"], source_hash=h))
    wanted = {p.shard_id for p in plans}
    for shard_id, entry in listed.items():
        if shard_id not in wanted:
            plans.append(ShardPlan(shard_id, "remove", "no longer in the workflow", old_path=entry["path"]))
    return plans


# ----------------------------------------------------------------------------- worker side

_CLOUDS: dict[tuple[str, str, str], Any] = {}


class SourceLoadError(Exception):
    """Reading one source failed (whatever the reader raised): only that source's shards fail."""


def _cloud(source: SourceConfig, base_dir: str, content_hash: str):
    """A loaded map, kept per worker process (the latest one) so a source's shards load it once; a source
    that failed to load is remembered too, so its other shards fail at once instead of re-reading it."""
    from pipeline.sources import SourceError, load_source

    key = (source.name, content_hash, repr(sorted(source.options.items())))
    if key not in _CLOUDS:
        _CLOUDS.clear()  # maps can be GBs: keep one
        try:
            _CLOUDS[key] = load_source(source, base_dir)
        except SourceError as exc:
            _CLOUDS[key] = SourceLoadError(str(exc))
        except Exception as exc:  # noqa: BLE001 - any reader failure (ValueError, MemoryError, ...) is this source's
            first = str(exc).splitlines()[0][:300] if str(exc) else ""
            _CLOUDS[key] = SourceLoadError(f"{source.path or source.name}: cannot read source {source.name!r}: "
                                           f"{type(exc).__name__}: {first}".rstrip(": "))
    if isinstance(_CLOUDS[key], SourceLoadError):
        raise _CLOUDS[key]
    return _CLOUDS[key]


def _shard_meta(wf: Workflow, shard_id: str, keys: dict[str, str]):
    from pipeline.corridors import guaranteed_clearance
    from storage.shard import ShardMeta

    lab = wf.label
    # every label setting is a root attribute of its own name (ShardMeta has a field for each)
    settings = {f.name: getattr(lab, f.name) for f in dataclasses.fields(lab)}
    return ShardMeta(shard_id=shard_id, M_max=wf.corridor.max_segments, F_max=wf.corridor.max_faces, kappa=lab.kappa,
                     tile_size=tuple(wf.tile.size), keys=keys, **settings,
                     min_clearance=guaranteed_clearance(wf.corridor, wf.tile.safety_radius))


def stored_candidates(path: Path) -> ShardResult:
    """A stored shard's tiles, label-stage inputs (samples and /candidates) and earlier-stage rejects."""
    from storage.shard import corridor_records, read_shard, reject_records, tile_records

    data = read_shard(path)
    rows = corridor_records(data["samples"]) + corridor_records(data.get("candidates", {}))
    candidates = sorted((Candidate(*row) for row in rows), key=lambda c: (c.tile, c.query.index))
    rejects = [r for r in reject_records(data) if r.stage != "labels"]
    return ShardResult(tiles=tile_records(data), candidates=candidates, rejects=rejects)


def run_shard(wf_data: dict[str, Any], plan: ShardPlan, folder: str, until: str = "labels") -> dict[str, Any]:
    """Compute one shard and write it atomically to `plan.dest`; return what the manifest needs."""
    from pipeline.sources import SourceError
    from storage.paths import shard_path
    from storage.shard import write_shard

    wf = workflow_from_dict(wf_data)
    spec = plan.spec
    out: dict[str, Any] = {"id": plan.shard_id, "source": spec.source.name, "warnings": []}
    try:
        if plan.action == "relabel":
            res = label_candidates(wf, stored_candidates(shard_path(Path(folder), plan.old_path)))
            res.rejects.sort(key=reject_order)
        else:
            cloud = None
            if spec.source.kind != "random":
                cloud = _cloud(spec.source, wf.base_dir, plan.source_hash)  # unreadable at plan time: raises SourceError here
                from pipeline.tiles import map_tile_warnings

                out["warnings"] = list(cloud.warnings) + map_tile_warnings(cloud, wf.tile)
            res = compute_shard(wf, spec, cloud, until=until)
    except (SourceError, SourceLoadError) as exc:
        out["error"] = str(exc)
        return out
    out.update(
        rejects=Counter(f"{r.stage}:{r.reason.split(':', 1)[0]}" for r in res.rejects),  # by code; details stay in the shard
        reject_examples={f"{r.stage}:{r.reason.split(':', 1)[0]}": r.reason.split(":", 1)[1].strip()
                         for r in res.rejects if ":" in r.reason},
        seconds=res.seconds,
        entered=dict(res.entered),
        n_samples=len(res.samples),
        environments=Counter(t.environment for t in res.tiles),
    )
    if until != "labels":
        return out
    labelled = {(s.tile, s.query.index) for s in res.samples}
    unlabelled = [c for c in res.candidates if (c.tile, c.query.index) not in labelled]
    info = write_shard(shard_path(Path(folder), plan.dest), _shard_meta(wf, plan.shard_id, plan.keys), res.tiles, res.samples,
                       res.rejects, compression=wf.shards.compression, candidates=unlabelled)
    out.update(path=plan.dest, sha256=info.sha256, n_rejects=info.n_rejects, bytes=info.bytes, keys=plan.keys,
               tiles=[t.tile_id for t in res.tiles])
    return out


# ----------------------------------------------------------------------------- driver side

class FolderLock:
    """An exclusive flock on DIR/.lock: a second build is refused; a killed build's lock dies with it (the file
    stays and is taken over); a build that ends any other way removes the file."""

    def __init__(self, folder: Path):
        self.path = folder / ".lock"
        self.fh = None

    def __enter__(self) -> "FolderLock":
        while True:
            try:  # never through a symlink: the pid would be written to whatever it points at
                fh = os.fdopen(os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644), "r+")
            except OSError as exc:
                raise ConfigError(f"{self.path}: cannot open the lock file ({exc.strerror}; a symlink?)") from None
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                fh.seek(0)
                holder = fh.read().strip() or "unknown"
                fh.close()
                raise ConfigError(f"{self.path.parent}: in use by another build (pid {holder}); wait for it or stop it") from None
            try:  # the holder we waited on may have removed the file we opened: lock the one at the path
                same = os.stat(self.path).st_ino == os.fstat(fh.fileno()).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            fh.close()
        self.fh = fh
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        return self

    def __exit__(self, *exc) -> None:
        self.path.unlink(missing_ok=True)  # while still holding the lock: nobody else can hold this file
        fcntl.flock(self.fh, fcntl.LOCK_UN)
        self.fh.close()


class Progress:
    """A live line on a TTY, plain periodic lines otherwise."""

    def __init__(self, total: int, stream=None, quiet: bool = False):
        stream = stream or sys.stderr  # looked up per build: a default bound at import outlives a replaced stderr
        self.total, self.done, self.samples, self.stream, self.quiet = total, 0, 0, stream, quiet
        self.rejects: Counter = Counter()
        self.t0 = time.monotonic()
        self.last = 0.0
        self.tty = stream.isatty()

    def update(self, result: dict[str, Any]) -> None:
        self.done += 1
        self.samples += result.get("n_samples", 0)
        for key, n in result.get("rejects", {}).items():
            self.rejects[key.split(":")[0]] += n
        now = time.monotonic()
        if self.quiet:
            return
        if self.tty or now - self.last > 10 or self.done == self.total:
            self.last = now
            elapsed = now - self.t0
            rate = self.samples / elapsed if elapsed > 0 else 0.0
            eta = elapsed / self.done * (self.total - self.done) if self.done else 0.0
            rej = " ".join(f"{s}={self.rejects[s]}" for s in STAGES if self.rejects[s])
            line = (f"shards {self.done}/{self.total}  samples {self.samples}  {rate:.1f} samples/s  "
                    f"ETA {eta:.0f}s  rejects: {rej or 'none'}")
            if self.tty:
                self.stream.write("\r" + line.ljust(100) + ("\n" if self.done == self.total else ""))
            else:
                self.stream.write(line + "\n")
            self.stream.flush()


def _client(args: argparse.Namespace):
    """A Dask client: an existing scheduler (--scheduler) or a LocalCluster bound to 127.0.0.1 with per-build TLS."""
    import dask
    from distributed import Client, LocalCluster

    dask.config.set({"distributed.worker.daemon": False, "distributed.admin.system-monitor.gil.enabled": False})
    if not log.isEnabledFor(logging.DEBUG):  # Dask's INFO chatter (nannies, comms) is not for the user; importing
        # distributed installs its own loggers, so this comes after the import
        for name in ("distributed", "distributed.scheduler", "distributed.nanny", "distributed.core", "distributed.worker",
                     "bokeh", "tornado"):
            logging.getLogger(name).setLevel(logging.ERROR)
    if args.scheduler:
        security = None
        if args.tls_ca_file or args.tls_cert or args.tls_key:
            from distributed.security import Security

            if not (args.tls_ca_file and args.tls_cert and args.tls_key):
                raise ConfigError("--tls-ca-file, --tls-cert and --tls-key go together")
            for f in (args.tls_ca_file, args.tls_cert, args.tls_key):
                if not Path(f).is_file():
                    raise ConfigError(f"{f}: no such TLS file")
            security = Security(tls_ca_file=args.tls_ca_file, tls_client_cert=args.tls_cert, tls_client_key=args.tls_key,
                                require_encryption=True)
        return Client(args.scheduler, security=security, timeout="30s"), None
    n = args.workers or os.cpu_count() or 1
    # Any local process can reach 127.0.0.1, and a Dask client runs code on the workers: the cluster speaks
    # mutual TLS with a key and CA made for this build only (in memory), so only this build's client connects.
    from distributed.security import Security

    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", silence_logs=logging.CRITICAL,
                           security=Security.temporary(), protocol="tls://")
    return Client(cluster, security=cluster.security), cluster


class ManifestKeeper:
    """The driver's side of the manifest: every change is saved atomically, and a shard file is created or
    deleted only while the saved manifest lists it under `staging` (the same replace that stops listing a
    shard stages its file), so a build killed at any moment leaves a valid folder. Only files the manifest
    names, all through `storage.paths`, and the build's own temporary files are ever deleted."""

    def __init__(self, folder: Path, wf: Workflow):
        from storage.manifest import Manifest

        self.folder = folder
        exists = (folder / "manifest.json").exists()
        self.manifest = Manifest.load(folder) if exists else Manifest(name=wf.name)
        self.manifest.workflow = workflow_to_dict(wf)
        self.order = {spec.shard_id: i for i, spec in enumerate(plan_shards(wf))}

    def save(self) -> None:
        self.manifest.save(self.folder)

    def _delete(self, rel: str) -> None:
        from storage.atomic import fault_point
        from storage.paths import shard_path

        shard_path(self.folder, rel).unlink(missing_ok=True)
        fault_point("unlink:done")

    def _listed(self, rel: str) -> bool:
        return any(s["path"] == rel for s in self.manifest.shards)

    def recover(self) -> None:
        """Delete what a killed build was creating or deleting (staged, unlisted) and its temporary files.
        They stay staged in the saved manifest until the next save (which the caller makes)."""
        from storage.atomic import remove_stale_temps

        remove_stale_temps(self.folder / "shards")
        for rel in self.manifest.staging:
            if not self._listed(rel):
                self._delete(rel)
        self.manifest.staging = []

    def mark_stale(self, shard_ids: list[str]) -> None:
        """Mark the listed shards this build replaces (saved with the next stage()): until each lands anew its
        settings may be the earlier build's, which validate then does not compare with the others'."""
        for sid in shard_ids:
            entry = self.manifest.shard(sid)
            if entry is not None:
                entry["stale"] = True

    def stage(self, rels: list[str]) -> None:
        self.manifest.staging = sorted(set(self.manifest.staging) | set(rels))
        self.save()

    def _unstage(self, rel: str | None) -> None:  # the caller saves
        self.manifest.staging = [r for r in self.manifest.staging if r != rel]

    def _unlist(self, rel: str | None) -> bool:
        """Stage a file that no longer has an entry (the caller saves, then deletes it); False if still listed."""
        if not rel or self._listed(rel):
            return False
        self.manifest.staging = sorted(set(self.manifest.staging) | {rel})
        return True

    def land(self, result: dict[str, Any]) -> None:
        """List a finished shard; the file it replaces is staged in the same save, then deleted."""
        entry = {k: result[k] for k in ("id", "path", "n_samples", "n_rejects", "sha256", "bytes", "keys", "tiles")}
        entry |= {"sources": [result["source"]], "rejects": dict(result["rejects"]), "seconds": result["seconds"]}
        old = self.manifest.shard(entry["id"])
        self.manifest.upsert_shard(entry)
        self.manifest.shards.sort(key=lambda e: self.order.get(e["id"], len(self.order)))  # workflow order, not finish order
        self._unstage(entry["path"])
        self.manifest.clear_failed(result["source"], entry["id"])
        retire = old is not None and old["path"] != entry["path"] and self._unlist(old["path"])
        self.save()
        if retire:
            self._delete(old["path"])

    def fail(self, plan: ShardPlan, error: str) -> None:
        self.manifest.add_failed(plan.spec.source.name if plan.spec else plan.shard_id, error, shard=plan.shard_id)
        self._unstage(plan.dest)
        self.save()

    def remove(self, shard_id: str) -> None:
        """Drop a shard's entry and stage its file in one save, then delete the file."""
        entry = self.manifest.remove_shard(shard_id)
        if entry and self._unlist(entry["path"]):
            self.save()
            self._delete(entry["path"])

    def finish(self, delete_unfinished: bool) -> None:
        """Unstage the files this build deleted; files of shards that did not finish are deleted first when
        nothing can still write them (`delete_unfinished`), else they stay staged for the next build."""
        from storage.paths import shard_path

        if delete_unfinished:
            for rel in self.manifest.staging:
                if not self._listed(rel) and os.path.lexists(shard_path(self.folder, rel)):
                    self._delete(rel)
        keep = [rel for rel in self.manifest.staging if not self._listed(rel) and shard_path(self.folder, rel).exists()]
        if keep != self.manifest.staging:
            self.manifest.staging = keep
            self.save()


def _execute(wf: Workflow, folder: Path, plans: list[ShardPlan], args: argparse.Namespace, until: str = "labels") -> dict[str, Any]:
    """Run the planned shards on Dask; each finished shard is listed in the manifest as it lands."""
    from distributed import as_completed

    writing = until == "labels"
    summary: dict[str, Any] = {"samples": 0, "rejects": Counter(), "seconds": Counter(), "failed": [], "entered": Counter(),
                               "environments": Counter(), "warnings": {}, "by_source": {}}
    todo = [p for p in plans if p.action in ("build", "relabel")]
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
    client, cluster = _client(args)
    try:
        log.info("dask dashboard: %s", client.dashboard_link)
        wf_data = workflow_to_dict(wf)
        futures = {client.submit(run_shard, wf_data, p, str(folder), until, key=f"shard-{p.shard_id}-{uuid.uuid4().hex[:8]}"): p
                   for p in todo}
        progress = Progress(len(todo), quiet=getattr(args, "quiet", False))
        for fut in as_completed(list(futures)):
            plan = futures[fut]
            try:
                result = fut.result()
            except Exception as exc:  # noqa: BLE001 - a crashed shard is recorded, the others go on
                result = {"id": plan.shard_id, "crashed": True,
                          "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}
            src_name = plan.spec.source.name if plan.spec else plan.shard_id
            for w in result.get("warnings", []):
                summary["warnings"].setdefault(src_name, {}).setdefault(w, None)  # once per source, in order
            per = summary["by_source"].setdefault(src_name, {"samples": 0, "rejects": Counter(), "examples": {}})
            if "error" in result:
                result.setdefault("source", src_name)
                first = not any(f.get("source") == src_name and f["error"] == result["error"] for f in summary["failed"])
                summary["failed"].append(result)
                if first:  # every shard of an unreadable source fails the same way: say it once
                    log.error("shard %s failed: %s", plan.shard_id, result["error"])
                if keeper:
                    keeper.fail(plan, result["error"])
                # A bad source never sinks the others; a crash (a bug) stops the build unless --keep-going.
                if result.get("crashed") and not getattr(args, "keep_going", False):
                    for f in futures:
                        f.cancel()
                    break
            else:
                if keeper:
                    keeper.land(result)
                summary["samples"] += result["n_samples"]
                for key in ("rejects", "seconds", "entered", "environments"):
                    summary[key].update(result[key])
                per["samples"] += result["n_samples"]
                per["rejects"].update(result["rejects"])
                per["examples"].update(result.get("reject_examples", {}))
            progress.update(result)
    finally:
        client.close(timeout=30)  # bounded: a stuck close must not keep a finished build from exiting
        if cluster is not None:
            cluster.close(timeout=30)
        if keeper:  # a remote cluster may still run a cancelled shard: its file stays staged for the next build
            keeper.finish(delete_unfinished=cluster is not None)
    return summary


def _print_summary(summary: dict[str, Any], folder: Path, seconds: float, until: str) -> None:
    print(f"built {summary['samples']} samples in {seconds:.1f}s" + (f" (stopped after {until}; nothing written)" if until != "labels" else f" into {folder}"))
    entered = summary["entered"]
    for stage in STAGES:
        n = entered.get(stage, 0)
        if n:
            per = summary["seconds"][stage] / n * 1000
            print(f"  {stage:<10} {n:>7} in   {per:8.2f} ms each")
    if summary["rejects"]:
        print("  rejects by stage and reason:")
        for key, n in sorted(summary["rejects"].items()):
            print(f"    {key:<40} {n}")
    if summary["environments"]:
        print("  tiles by environment: " + ", ".join(f"{k}={v}" for k, v in sorted(summary["environments"].items())))
    for source, warnings in summary.get("warnings", {}).items():
        for w in warnings:
            print(f"  WARNING source {source}: {w}")
    groups: dict[tuple[str, str], list[str]] = {}
    for failure in summary["failed"]:  # one line per source and error, not one per shard
        groups.setdefault((failure.get("source", ""), failure["error"]), []).append(failure["id"])
    for (source, error), ids in groups.items():
        ids = sorted(ids)  # finish order is the scheduler's
        more = f" (and {len(ids) - 1} more shards of source {source})" if len(ids) > 1 else ""
        print(f"  FAILED shard {ids[0]}: {error}{more}")


def no_samples_summary(summary: dict[str, Any]) -> list[str]:
    """Why a build produced no sample, one line per source: its failure, or its rejects by code with an example."""
    lines = []
    failed = {f.get("source"): f["error"] for f in summary["failed"]}
    for source in sorted(set(summary.get("by_source", {})) | set(failed)):
        if source in failed:
            lines.append(f"  source {source}: unreadable: {failed[source]}")
            continue
        per = summary["by_source"][source]
        if per["rejects"]:
            top = per["rejects"].most_common(3)
            why = "; ".join(f"{n} x {key}" + (f" (e.g. {per['examples'][key]})" if key in per["examples"] else "")
                            for key, n in top)
            lines.append(f"  source {source}: 0 samples: {why}")
        else:
            lines.append(f"  source {source}: 0 samples")
    return lines


def _exit_code(summary: dict[str, Any], folder: Path | None) -> int:
    """1 when a shard failed, or when the dataset ends with no sample at all (printing why, per source)."""
    if folder is not None and summary.get("by_source") and (folder / "manifest.json").exists():
        from storage.manifest import Manifest

        if sum(int(s.get("n_samples", 0)) for s in Manifest.load(folder).shards) == 0:
            print("the dataset has 0 samples:")
            for line in no_samples_summary(summary):
                print(line)
            return EXIT_PROBLEMS
    return EXIT_PROBLEMS if summary["failed"] else EXIT_OK


def _dataset_folder(args: argparse.Namespace, wf: Workflow) -> Path:
    return Path(args.out) if args.out else Path("data") / wf.name


def _remove_stale_new_folders(folder: Path) -> None:
    """Delete the half-made `.NAME.new-PID-HEX` folders (an empty manifest at most) of builds killed while
    creating `folder`: the build's own temporary names, and only those whose process is gone."""
    import re

    from storage.atomic import is_temp

    pattern = re.compile(rf"^\.{re.escape(folder.name)}\.new-(\d+)-[0-9a-f]{{6}}$")
    for p in folder.parent.iterdir():
        m = pattern.match(p.name)
        if not m or p.is_symlink() or not p.is_dir():
            continue
        try:
            os.kill(int(m.group(1)), 0)
            continue  # its build still runs
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        inside = list(p.iterdir())
        if all(q.is_file() and not q.is_symlink() and (q.name == "manifest.json" or is_temp(q)) for q in inside):
            for q in inside:
                q.unlink()
            p.rmdir()


def ensure_dataset_folder(folder: Path, wf: Workflow) -> None:
    """Make `folder` a dataset (an empty manifest) before anything else is written into it. A new folder is
    made complete under a hidden temporary name and renamed, so no moment leaves a folder without manifest.
    A folder that holds anything but is not an allocgen dataset is refused, never adopted: the build would
    treat its files as its own."""
    from storage.atomic import fault_point
    from storage.manifest import Manifest, read_manifest_json
    from storage.paths import ManifestError

    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{folder}: exists and is not a folder")
    if (folder / "manifest.json").exists() or (folder / "manifest.json").is_symlink():
        try:
            d = read_manifest_json(folder)
        except (ManifestError, OSError):
            d = {}
        if not ("schema_version" in d and isinstance(d.get("shards"), list)):
            raise ConfigError(f"{folder / 'manifest.json'}: not an allocgen dataset manifest; choose another --out")
        return
    empty = Manifest(name=wf.name, workflow=workflow_to_dict(wf))
    if folder.exists():
        if any(folder.iterdir()):
            raise ConfigError(f"{folder}: not empty and not an allocgen dataset (no manifest.json); "
                              f"choose a new or empty --out")
        empty.save(folder)
        return
    folder.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_new_folders(folder)
    tmp = folder.parent / f".{folder.name}.new-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    tmp.mkdir()
    empty.save(tmp)
    try:
        os.rename(tmp, folder)
        fault_point("dataset:renamed")
    except OSError:  # another build created it meanwhile: use theirs
        (tmp / "manifest.json").unlink()
        tmp.rmdir()


def cmd_build(args: argparse.Namespace) -> int:
    wf = load_workflow(args.workflow, args.overrides)
    folder = _dataset_folder(args, wf)
    t0 = time.monotonic()
    until = args.until or "labels"
    if until != "labels":  # a dry run of some stages: nothing is written, nothing is locked
        plans = [replace(p, action="build") for p in plan_build(wf, folder) if p.spec is not None]
        summary = _execute(wf, folder, plans, args, until)
        _print_summary(summary, folder, time.monotonic() - t0, until)
        return EXIT_PROBLEMS if summary["failed"] else EXIT_OK
    ensure_dataset_folder(folder, wf)
    with FolderLock(folder):
        summary = _execute(wf, folder, plan_build(wf, folder), args, until)
    _print_summary(summary, folder, time.monotonic() - t0, until)
    return _exit_code(summary, folder)


def cmd_plan(args: argparse.Namespace) -> int:
    wf = load_workflow(args.workflow, args.overrides)
    folder = _dataset_folder(args, wf)
    plans = plan_build(wf, folder)
    words = {"up_to_date": "up to date", "build": "build", "relabel": "relabel", "remove": "remove"}
    for p in plans:
        print(f"{p.shard_id:<28} {words[p.action]:<11} {p.reason}".rstrip())
    counts = Counter(p.action for p in plans)
    print(", ".join(f"{words[a]}: {counts[a]}" for a in words if counts[a]), file=sys.stderr)
    changes = sum(n for a, n in counts.items() if a != "up_to_date")
    return EXIT_PROBLEMS if args.check and changes else EXIT_OK


def cmd_regen(args: argparse.Namespace) -> int:
    from storage.manifest import Manifest

    folder = Path(args.dataset)
    if not (folder / "manifest.json").exists():
        raise ConfigError(f"{folder}: no manifest.json: not a dataset folder")
    manifest = Manifest.load(folder)
    wf_data = manifest.workflow
    wf = workflow_from_dict(wf_data, label=f"{folder}/manifest.json:workflow")
    t0 = time.monotonic()
    with FolderLock(folder):
        plans = {p.shard_id: p for p in plan_build(wf, folder)}
        unknown = [s for s in args.shard if s not in plans or plans[s].spec is None]
        if unknown:
            raise ConfigError(f"{folder}: unknown shard id(s): {', '.join(unknown)}")
        chosen = [replace(plans[s], action="build", reason="regen requested") for s in args.shard]
        summary = _execute(wf, folder, chosen, args)
    _print_summary(summary, folder, time.monotonic() - t0, "labels")
    return EXIT_PROBLEMS if summary["failed"] else EXIT_OK

"""The `allocgen` command line: build, plan, regen, validate, info, report, show, evaluate.

This module owns argparse, the messages and the exit codes (defined here only): 0 ok; 1 the data has
problems or the work failed; 2 usage or input errors, a folder that is not a dataset included. The driver
(`pipeline.driver`) takes typed options and returns results or raises `ConfigError`/`UsageError`.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import signal
import sys
import threading
import warnings
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from allocgen import __version__
from allocgen.pipeline.config import Workflow
from allocgen.pipeline.stages import STAGES
from allocgen.pipeline.workflow import ConfigError, UsageError, load_workflow
from allocgen.storage.atomic import atomic_path, fault_group, remove_stale_temps
from allocgen.storage.manifest import MANIFEST_NAME, Manifest
from allocgen.storage.objectstore import ObjectStoreError, is_url
from allocgen.storage.paths import ManifestError, safe_file_stem, shard_path
from allocgen.storage.shard import SCHEMA_VERSION
from allocgen.storage.validate import clip, validate_dataset

if TYPE_CHECKING:
    from allocgen.pipeline.driver import BuildOptions, BuildResult
    from allocgen.pipeline.planning import PlanOverview

EXIT_OK, EXIT_PROBLEMS, EXIT_USAGE = 0, 1, 2
EPILOG = """\
exit codes: 0 ok; 1 the data has problems or the work failed (validate found problems, a shard failed,
  plan --check found changes or unreadable sources); 2 usage or input errors (bad option, workflow or
  --set key, a folder that is not a dataset); 130 Ctrl-C, 143 SIGTERM.
--set KEY=VALUE: KEY is dotted (label.v_max), list items by index (sources.0.n_tiles=5); VALUE is YAML."""
log = logging.getLogger("allocgen")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse exits 2 as well; keep its one-line form
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    p.add_argument("--quiet", action="store_true", help="only warnings and errors")


def _workflow_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("workflow", help="workflow YAML file (see workflows/ and schemas/workflow.schema.json)")
    p.add_argument("--out", help="dataset folder (default: data/<workflow name>)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a workflow key, e.g. --set label.v_max=2; list items by index, "
                        "e.g. --set sources.0.n_tiles=5 (value parsed as YAML); repeatable")


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 1 <= value <= 4096:
        raise argparse.ArgumentTypeError(f"{value} is not in 1..4096")
    return value


def _verify_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--verify", action="store_true",
                   help="read every stored shard's sha256 (default: only those whose size or mtime changed)")


def _cluster_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=_positive, default=None,
                   help="LocalCluster worker processes (default: cores; at most one per shard)")
    p.add_argument("--scheduler", help="address of an existing Dask scheduler, e.g. tcp://host:8786 or tls://host:8786")
    p.add_argument("--tls-ca-file", help="CA certificate that signed the scheduler's (TLS to a remote scheduler)")
    p.add_argument("--tls-cert", help="this client's certificate (PEM)")
    p.add_argument("--tls-key", help="this client's private key (PEM)")
    p.add_argument("--insecure", action="store_true",
                   help="allow a --scheduler without TLS (tcp://): anyone who can reach it runs code as the workers' user")
    p.add_argument("--dashboard", action="store_true",
                   help="start the LocalCluster's Dask dashboard on 127.0.0.1 and log its URL (costs ~0.4 s of CPU)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="allocgen", description="Build, check and inspect AllocNet time-allocation datasets.",
                     epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"allocgen {__version__} (dataset schema {SCHEMA_VERSION})")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("build", help="build or update a dataset from a workflow")
    _workflow_options(p)
    _cluster_options(p)
    p.add_argument("--until", choices=STAGES, help="stop after this stage")
    p.add_argument("--keep-going", action="store_true", help="build the other shards when one fails")
    _verify_option(p)
    _common(p)

    p = sub.add_parser("plan", help="show what a build would do, without computing")
    _workflow_options(p)
    p.add_argument("--check", action="store_true", help="exit 1 when anything would change")
    _verify_option(p)
    _common(p)

    p = sub.add_parser("regen", help="rebuild named shards from the workflow recorded in the dataset")
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--shard", action="append", required=True, metavar="ID", help="shard id; repeatable")
    _cluster_options(p)
    _common(p)

    p = sub.add_parser("validate", help="check a dataset folder: manifest, checksums, layout, invariants")
    p.add_argument("dataset", help="dataset folder")
    _common(p)

    p = sub.add_parser("info", help="what a dataset holds: samples by environment and split, settings, keys, size")
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--shards", action="store_true", help="also list every shard with its samples, size and stage keys")
    _common(p)

    p = sub.add_parser("report", help="write an HTML report with figures of a dataset")
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--out", help="report folder (default: DATASET/report)")
    _common(p)

    p = sub.add_parser("show", help="render one sample: tile, path, corridor, trajectory and limits")
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--sample", default="random", metavar="SHARD_ID:ROW|N|random",
                   help="the sample: SHARD_ID:ROW (e.g. sim-0000:3), a global index N (0-based, shards in manifest "
                        "order, as the PyTorch reader numbers them) or 'random' (default; see --seed)")
    p.add_argument("--seed", type=int, default=0, help="seed of --sample random (default 0)")
    p.add_argument("--out", help="PNG file (default: SHARD_ID-ROW.png)")
    _common(p)

    p = sub.add_parser("evaluate", help="score a time allocation as the paper's Table II: fixed-time QP + verification")
    p.add_argument("dataset", help="dataset folder")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--predictions", metavar="FILE", help="NPZ or HDF5 file with keys (SHARD_ID:ROW) and times (N, M_max)")
    which.add_argument("--baseline", choices=EVAL_BASELINES, help="score a shipped baseline instead")
    p.add_argument("--split", choices=EVAL_SPLITS, default="test", help="samples scored (default test; split_by_tile's default)")
    p.add_argument("--protocol", choices=("random", "paper"), default="random", help="split protocol (default random)")
    p.add_argument("--json", metavar="OUT", help="also write every number to this JSON file (not inside the dataset)")
    p.add_argument("--qp-solver", choices=("daqp", "osqp"), default="daqp",
                   help="engine of the fixed-time QP: daqp (default, active set) or osqp (as the labeler); same optimum")
    _common(p)
    return parser


EVAL_BASELINES = ("reference", "distance", "trapezoid", "mean")  # pipeline.evaluate.BASELINES (not imported: numba)
EVAL_SPLITS = ("train", "val", "test", "all")


def _configure_logging(args: argparse.Namespace) -> None:
    level = logging.DEBUG if args.debug else logging.WARNING if args.quiet else logging.INFO
    # force: each in-process call (tests) logs to the sys.stderr of that call, not a stream closed since
    logging.basicConfig(level=level, stream=sys.stderr, format="%(levelname).1s %(message)s", force=True)


def _snapshot(text: str):
    """For a bucket URL (s3://bucket/prefix): one generation of it laid out in the local cache (storage.cache),
    whose `name()` turns the local view's path back into the URL in messages; None for a local folder."""
    if not is_url(text):
        return None
    from allocgen.storage.cache import snapshot

    return snapshot(text)


def _dataset_dir(text: str) -> Path:
    """A dataset folder named on the command line: a folder holding manifest.json, else a usage error (exit 2)."""
    folder = Path(text)
    if not folder.is_dir():
        raise UsageError(f"{folder}: no such dataset folder")
    manifest = folder / MANIFEST_NAME
    if not (manifest.exists() or manifest.is_symlink()):
        raise UsageError(f"{folder}: no {MANIFEST_NAME}: not a dataset folder")
    return folder


def _cmd_validate(args: argparse.Namespace) -> int:
    snap = _snapshot(args.dataset)
    folder = snap.folder if snap else _dataset_dir(args.dataset)
    named, shown = (snap.name, snap.url) if snap else (str, folder)
    problems = validate_dataset(folder) + (snap.problems if snap else [])
    for line in problems:
        print(named(line))
    if problems:
        print(f"{shown}: {len(problems)} problem(s)", file=sys.stderr)
        return EXIT_PROBLEMS
    manifest = Manifest.load(folder)
    print(f"{shown}: ok: {len(manifest.shards)} shard(s), {manifest.n_samples} sample(s)")
    return EXIT_OK


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


VALUE_LIMIT, LINE_LIMIT = 200, 2000  # characters of one echoed value and of one printed line


def _v(value: object) -> str:
    """A value from a manifest or workflow as printed: one line, at most VALUE_LIMIT characters (with its
    length when clipped); a string of the file can be megabytes long."""
    return clip(value if isinstance(value, str) else json.dumps(value, default=str), VALUE_LIMIT)


def _counts(values: list[str]) -> str:
    c = Counter(values)
    return ", ".join(f"{k} {c[k]}" for k in sorted(c)) or "none"


def info_lines(folder: Path) -> tuple[list[str], list[str]]:
    """`allocgen info`: what a dataset folder holds, read through storage's public API (the manifest, the
    reader's headers, the splits); (lines, problems that keep a figure from being shown)."""
    manifest = Manifest.load(folder)
    wf = manifest.workflow
    problems: list[str] = []
    on_disk, missing = (folder / MANIFEST_NAME).stat().st_size, 0
    for entry in manifest.shards:
        p = shard_path(folder, entry["path"])
        try:
            on_disk += p.stat().st_size
        except OSError:
            missing += 1
    n_rejects = sum(int(e.get("n_rejects", 0)) for e in manifest.shards)
    lines = [f"dataset      {folder}  (name {_v(manifest.name)}, schema {_v(manifest.schema_version)}, "
             f"created {_v(manifest.created)})",
             f"shards       {len(manifest.shards)}, {manifest.n_samples} samples, {n_rejects} rejects, {_size(on_disk)} on disk"]
    if missing:
        problems.append(f"{missing} listed shard file(s) missing: run `allocgen validate {folder}`")
    # the reader is imported here, not at the top: storage.dataset imports torch when it is installed (seconds),
    # which no other command needs (storage/__init__.py defers it the same way)
    from allocgen.storage.dataset import ShardDataset
    from allocgen.storage.splits import PROTOCOLS, SPLIT_NAMES, split_by_tile

    try:
        ds = ShardDataset(folder)
    except (ValueError, OSError) as exc:
        problems.append(f"cannot read the shards: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")
        ds = None
    if ds is not None:
        envs = np.array(ds.tile_environments, dtype=object)
        lines.append(f"environments {_v(_counts(list(envs[ds.sample_tiles()])))} (samples); {_v(_counts(list(envs)))} (tiles)")
        for protocol in PROTOCOLS:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # a small dataset warns of sparse environments: the counts say it
                try:
                    parts = split_by_tile(ds, protocol=protocol, allow_empty=True)
                except ValueError as exc:
                    lines.append(f"split {protocol:<7}n/a ({exc})")
                    continue
            text = "; ".join(f"{name} {len(part)} ({_counts(list(envs[part.sample_tiles()]))})"
                             for name, part in zip(SPLIT_NAMES, parts))
            lines.append(f"split {protocol:<7}{text}")
    if wf:
        lines.append(f"settings     seed {_v(wf.get('seed'))}, {len(wf.get('sources', []))} source(s): "
                     + ", ".join(f"{_v(s.get('name'))} ({_v(s.get('kind'))}, {_v(s.get('n_tiles'))} tiles)"
                                 for s in wf.get("sources", []) if isinstance(s, dict)))
        for section in ("tile", "queries", "path", "corridor", "label", "shards"):
            values = wf.get(section)
            if isinstance(values, dict):
                lines.append(f"  {section:<10} " + ", ".join(f"{_v(k)}={_v(v)}" for k, v in values.items()))
    lines += source_info_lines(manifest.shards)
    stages = [s for e in manifest.shards for s in e.get("keys", {})]
    if stages:
        distinct = {st: len({e.get("keys", {}).get(st) for e in manifest.shards}) for st in dict.fromkeys(stages)}
        stale = sum(1 for e in manifest.shards if e.get("stale"))
        lines.append("stage keys   " + ", ".join(f"{_v(st)} {n} distinct" for st, n in distinct.items())
                     + (f"; {stale} shard(s) marked stale (an unfinished build)" if stale else ""))
    if manifest.failed:
        lines.append(f"failed       {len(manifest.failed)} shard(s) or source(s):")
        groups: dict[tuple[str, str], int] = Counter((f.get("source", ""), f.get("error", "")) for f in manifest.failed)
        lines += [f"  source {_v(src)} ({n}): {_v(err)}" for (src, err), n in groups.items()]  # the manifest's words
    else:
        lines.append("failed       none")
    return [clip(line, LINE_LIMIT) for line in lines], problems


def source_info_lines(entries: list[dict]) -> list[str]:
    """Per source (first shard that recorded it): how observed space was decided, and its load warnings."""
    seen: dict[str, dict] = {}
    for e in entries:
        info = e.get("source_info")
        for src in e.get("sources", []) if isinstance(info, dict) else []:
            seen.setdefault(str(src), info)
    out = []
    for src, info in seen.items():
        out.append(f"source       {_v(src)}: observed space {_v(str(info.get('observed_model', '?')))}")
        out += [f"  WARNING source {_v(src)}: {_v(str(w))}" for w in list(info.get("warnings") or [])[:20]]
    return out


def _cmd_info(args: argparse.Namespace) -> int:
    snap = _snapshot(args.dataset)
    folder = snap.folder if snap else _dataset_dir(args.dataset)
    named = snap.name if snap else str
    lines, problems = info_lines(folder)
    for line in lines:
        print(named(line))
    for line in problems:
        print(named(clip(f"allocgen info: {folder}: {line}", LINE_LIMIT)), file=sys.stderr)
    if args.shards:
        manifest = Manifest.load(folder)
        for e in manifest.shards:
            keys = " ".join(f"{_v(k)}={_v(v)[:8]}" for k, v in e.get("keys", {}).items())
            print(clip(f"  {_v(e['id']):<28} {e.get('n_samples', 0):>6} samples {_size(int(e.get('bytes', 0))):>9}  {keys}",
                       LINE_LIMIT))
    return EXIT_PROBLEMS if problems else EXIT_OK


# modules of each extra (pyproject.toml) that a command imports: build/plan/regen/evaluate need the build stack;
# report and show only what they import (measured: sys.modules after each), the `report` extra
EXTRA_MODULES = {
    "build": {"yaml", "scipy", "dask", "distributed", "ompl", "open3d", "osqp", "daqp", "numba", "trimesh", "rosbags",
              "matplotlib", "psutil", "bokeh"},
    "report": {"matplotlib", "numba", "scipy"},
}


def _needs_extra(command: str, extra: str) -> None:
    """Check the extra `command` needs is installed before it is imported (else a usage error naming the
    smallest extra to install: a training install has only the reader's dependencies)."""
    missing = sorted(m for m in EXTRA_MODULES[extra] if importlib.util.find_spec(m) is None)
    if missing:
        raise UsageError(f"{command} needs the {extra} dependencies, missing: {', '.join(missing)}; "
                         f"install them with: pip install 'allocgen[{extra}]' (or run `make`, which installs requirements.lock)")


# The commands below import the driver, planning and report modules inside the function, deliberately:
# they need the build extra (yaml, dask, ompl, matplotlib, ...), which a base install (validate and the
# reader only) does not have; `_needs_extra` says so in one line first.

def _dataset_folder(args: argparse.Namespace, wf: Workflow) -> Path | str:
    if args.out and is_url(args.out):
        return args.out  # a bucket prefix (s3://bucket/prefix): pipeline.remote
    return Path(args.out) if args.out else Path("data") / safe_file_stem(wf.name, "workflow name")


def _build_options(args: argparse.Namespace, until: str = "labels", keep_going: bool = False) -> BuildOptions:
    from allocgen.pipeline.driver import BuildOptions, ClusterOptions

    cluster = ClusterOptions(workers=args.workers, scheduler=args.scheduler, tls_ca_file=args.tls_ca_file,
                             tls_cert=args.tls_cert, tls_key=args.tls_key, insecure=args.insecure,
                             dashboard=args.dashboard)
    return BuildOptions(cluster=cluster, until=until, keep_going=keep_going, quiet=args.quiet,
                        verify=getattr(args, "verify", False))


def _print_build(result: BuildResult) -> None:
    from allocgen.pipeline.progress import no_samples_lines, summary_lines

    computed = sum(result.planned.get(a, 0) for a in ("build", "relabel", "rewrite"))
    if result.until == "labels" and computed == 0:  # nothing to compute: say so, not "built 0 samples"
        removed = result.planned.get("remove", 0)
        print(f"{result.folder}: up to date ({result.n_shards} shards, {result.n_samples} samples)"
              + (f"; removed {removed} shard(s) no longer in the workflow" if removed else ""))
        return
    for line in summary_lines(result.summary, result.folder, result.seconds, result.until):
        print(line)
    if result.empty:
        print("the dataset has 0 samples:")
        for line in no_samples_lines(result.summary):
            print(line)


def _cmd_build(args: argparse.Namespace) -> int:
    _needs_extra("build", "build")
    from allocgen.pipeline import driver

    wf = load_workflow(args.workflow, args.overrides)
    result = driver.build(wf, _dataset_folder(args, wf), _build_options(args, args.until or "labels", args.keep_going))
    _print_build(result)
    return EXIT_OK if result.ok else EXIT_PROBLEMS


def _cmd_regen(args: argparse.Namespace) -> int:
    _needs_extra("regen", "build")
    from allocgen.pipeline import driver

    result = driver.regen(args.dataset if is_url(args.dataset) else Path(args.dataset), args.shard, _build_options(args))
    _print_build(result)
    return EXIT_PROBLEMS if result.summary.failed else EXIT_OK


LIST_LIMIT = 12  # shards of one action and reason listed one per line; more are one line with a count


def _cmd_plan(args: argparse.Namespace) -> int:
    _needs_extra("plan", "build")
    from allocgen.pipeline.landing import dataset_folder_state
    from allocgen.pipeline.planning import overview, plan_build

    wf = load_workflow(args.workflow, args.overrides)
    folder = _dataset_folder(args, wf)
    if isinstance(folder, str):  # a bucket prefix: its manifest read into a local mirror, named by its URL
        from allocgen.pipeline.remote import RemoteDataset

        target = RemoteDataset(folder, wf.storage_options)
        target.store.check_bucket()
        target.state()  # a prefix that build would refuse: the same one-line error, exit 2
        plans = plan_build(wf, target, verify=args.verify)
        view = overview(wf, target.mirror, plans)
        named = lambda line: line.replace(str(target.mirror), target.url)  # noqa: E731
    else:
        dataset_folder_state(folder)  # a folder that build would refuse: the same one-line error, exit 2
        plans = plan_build(wf, folder, verify=args.verify)
        view = overview(wf, folder, plans)
        named = str
    for line in plan_lines(view):
        print(named(line))
    if args.check and view.unreadable:
        print(f"allocgen plan: {len(view.unreadable)} source(s) cannot be read", file=sys.stderr)
    return EXIT_PROBLEMS if args.check and (view.changes or view.unreadable) else EXIT_OK


def plan_lines(view: PlanOverview) -> list[str]:
    """`allocgen plan`'s output: what it compared against, the changed settings, the shards by action and
    reason (long groups as one line), each unreadable source once, and the counts."""
    words = {"up_to_date": "up to date", "build": "build", "relabel": "relabel", "rewrite": "rewrite", "remove": "remove"}
    manifest = view.folder / "manifest.json"
    lines = [f"plan against {manifest}" if view.has_manifest else f"plan against {view.folder} (no dataset there yet)"]
    if view.changed_settings:
        lines.append(f"settings changed since {view.folder} was built:")
        lines += [f"  {_v(c)}" for c in view.changed_settings]
    for (action, reason), ids in view.groups.items():
        if len(ids) <= LIST_LIMIT:
            lines += [f"{_v(i):<28} {words[action]:<11} {_v(reason)}".rstrip() for i in ids]
        else:
            lines.append(f"{len(ids)} shards ({_v(ids[0])} .. {_v(ids[-1])})".ljust(28)
                         + f" {words[action]:<11} {_v(reason)}".rstrip())
    if view.unreadable:
        n = sum(k for _, k in view.unreadable.values())
        lines.append(f"{len(view.unreadable)} source(s) cannot be read ({n} shards would fail):")
        # an error is our own sentence around the value it names (already clipped): its advice is at the end
        lines += [f"  source {_v(name)} ({k} shards): {clip(str(error), LINE_LIMIT)}"
                  for name, (error, k) in view.unreadable.items()]
    counts = ", ".join(f"{words[a]} {view.counts[a]}" for a in words if view.counts[a])
    failing = sum(k for _, k in view.unreadable.values())
    lines.append(f"summary: {counts or 'no shards'}" + (f" ({failing} of them from unreadable sources)" if failing else "")
                 + ("" if view.changes else f"; {view.folder} is up to date"))
    return [clip(line, LINE_LIMIT) for line in lines]


def _listing(arg: str):
    from allocgen.storage.summary import NotADataset, open_dataset

    snap = _snapshot(arg)
    try:
        return open_dataset(snap.folder if snap else arg)
    except NotADataset as e:
        raise UsageError(str(e)) from None


def _check_report_folder(out: Path, dataset: Path) -> None:
    """The report replaces `out` whole: refuse a folder that is not an earlier report (a user's own files, the
    dataset itself, one of its parents or its shards)."""
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise UsageError(f"--out {out}: exists and is not a folder")
    where, data = out.resolve(), dataset.resolve()
    if where == data or where in data.parents or data / "shards" in (where, *where.parents):
        raise UsageError(f"--out {out}: is the dataset folder, one of its parents or inside its shards")
    if out.is_dir() and any(out.iterdir()) and not (out / "report.json").is_file():
        raise UsageError(f"--out {out}: a folder of other files (no report.json); the report replaces its folder whole")


def _cmd_report(args: argparse.Namespace) -> int:
    """`allocgen report DIR [--out FOLDER]`: write FOLDER/index.html (default DIR/report), print its path.
    Exit 0 even for a dataset that fails validation (the page says so at the top)."""
    _needs_extra("report", "report")
    from allocgen.pipeline import report

    if is_url(args.dataset) and not args.out:
        raise UsageError(f"{args.dataset}: a dataset in a bucket needs --out FOLDER (a local folder) for its report")
    listing = _listing(args.dataset)
    out = Path(args.out) if args.out else listing.folder / "report"
    _check_report_folder(out, listing.folder)
    rep = report.write_report(listing, out)
    v = rep["validation"]
    status = "valid" if v["valid"] else f"FAILS validation ({v['n_problems']} problem(s))"
    print(f"report: {out / 'index.html'}  ({rep['dataset']['n_samples']} samples, {status})")
    return EXIT_OK


def _cmd_show(args: argparse.Namespace) -> int:
    """`allocgen show DIR [--sample SHARD_ID:ROW | N | random] [--seed S] [--out FILE.png]`: draw one sample,
    print the PNG path. Exit 1 when the shard's file is missing or unsafe or the dataset has no samples."""
    _needs_extra("show", "report")
    from allocgen.pipeline import figures, report

    listing = _listing(args.dataset)
    out_arg = Path(args.out) if args.out else None
    if out_arg is not None and out_arg.suffix.lower() != ".png":
        raise UsageError(f"--out {out_arg}: expected a .png file name")
    if out_arg is not None and not out_arg.parent.is_dir():
        raise UsageError(f"--out {out_arg}: folder {out_arg.parent} does not exist")
    try:
        ref, row = report.resolve_sample(str(args.sample), listing, args.seed)
        view = report.load_sample(listing, ref, row)
    except report.DataProblem as e:
        print(f"allocgen show: {e}", file=sys.stderr)
        return EXIT_PROBLEMS
    out = out_arg or Path(f"{safe_file_stem(ref.id)}-{row}.png")
    remove_stale_temps(out.parent, keep_live=True)  # a killed show's temporary, never a running one's
    with atomic_path(out) as tmp:  # in out's folder's .allocgen-tmp/, removed again when empty
        figures.sample_view(tmp, view)
    print(f"sample view: {out}  ({ref.id}:{row})")
    return EXIT_OK


def _cmd_evaluate(args: argparse.Namespace) -> int:
    """`allocgen evaluate DIR --predictions FILE | --baseline NAME [--split S] [--protocol P] [--json OUT]`: print
    the Table II layout of the score. Exit 2 for a bad predictions file (one line naming the key), 1 for a
    dataset the reader refuses. Writes nothing but --json, which may not lie inside the dataset folder."""
    _needs_extra("evaluate", "build")
    from allocgen.pipeline import evaluate
    from allocgen.storage.atomic import atomic_write_text
    from allocgen.storage.dataset import ShardReadError
    from allocgen.storage.predictions import PredictionsError

    folder = _dataset_dir(args.dataset)
    out = Path(args.json) if args.json else None
    if out is not None:
        where, data = out.resolve(), folder.resolve()
        if where == data or data in where.parents:
            raise UsageError(f"--json {out}: inside the dataset folder {folder} (evaluate writes nothing there)")
        if not where.parent.is_dir():
            raise UsageError(f"--json {out}: folder {out.parent} does not exist")
        if out.is_dir():
            raise UsageError(f"--json {out}: is a folder")
    try:
        if args.predictions:
            rep = evaluate.score_file(folder, args.predictions, args.split, args.protocol, solver=args.qp_solver)
        else:
            rep = evaluate.score_baseline(folder, args.baseline, args.split, args.protocol, solver=args.qp_solver)
    except PredictionsError as e:
        raise UsageError(str(e)) from None
    except ShardReadError as e:
        print(f"allocgen evaluate: {e}", file=sys.stderr)
        return EXIT_PROBLEMS
    except evaluate.EmptySplit as e:
        raise UsageError(str(e)) from None
    print(rep.table())
    if out is not None:
        atomic_write_text(out, json.dumps(rep.to_json(), indent=1) + "\n")
        print(f"json: {out}")
    return EXIT_OK


COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "build": _cmd_build,
    "plan": _cmd_plan,
    "regen": _cmd_regen,
    "validate": _cmd_validate,
    "info": _cmd_info,
    "report": _cmd_report,
    "show": _cmd_show,
    "evaluate": _cmd_evaluate,
}


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so it unwinds (cluster closed, lock removed) exactly like Ctrl-C."""


def _on_sigterm(signum: int, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not interrupt the cleanup
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _configure_logging(args)
    fault_group()
    if threading.current_thread() is not threading.main_thread():  # signal handlers live in the main thread only
        return _run(args)
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _run(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run(args: argparse.Namespace) -> int:
    try:
        return COMMANDS[args.command](args)
    except ConfigError as exc:  # UsageError included
        if args.debug:
            raise
        print(clip(f"allocgen {args.command}: {exc}", LINE_LIMIT), file=sys.stderr)
        return EXIT_USAGE
    except ManifestError as exc:  # a dataset's manifest that cannot be used (unsafe paths included): data, exit 1
        if args.debug:
            raise
        print(clip(f"allocgen {args.command}: {exc}", LINE_LIMIT), file=sys.stderr)
        return EXIT_PROBLEMS
    except ObjectStoreError as exc:  # a bucket: no such bucket / credentials refused (2), a lost commit race (1)
        if args.debug:
            raise
        print(clip(f"allocgen {args.command}: {exc}", LINE_LIMIT), file=sys.stderr)
        return EXIT_USAGE if exc.usage else EXIT_PROBLEMS
    except Terminated:
        print(f"allocgen {args.command}: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print(f"allocgen {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the one place that turns failures into one line
        if args.debug:
            raise
        first = str(exc).splitlines()[0] if str(exc) else ""
        print(clip(f"allocgen {args.command}: {type(exc).__name__}: {first}", LINE_LIMIT)
              + " (rerun with --debug for the traceback)", file=sys.stderr)
        return EXIT_PROBLEMS


if __name__ == "__main__":
    sys.exit(main())

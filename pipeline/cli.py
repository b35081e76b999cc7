"""The `allocgen` command line: build, plan, regen, validate, report, show.

Exit codes: 0 ok, 1 problems found in data or failed work, 2 usage or config errors.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from pipeline.workflow import ConfigError, UsageError
from storage.paths import ManifestError

EXIT_OK, EXIT_PROBLEMS, EXIT_USAGE = 0, 1, 2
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
                   help="override a workflow key, e.g. --set label.v_max=2 (value parsed as YAML); repeatable")


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 1 <= value <= 4096:
        raise argparse.ArgumentTypeError(f"{value} is not in 1..4096")
    return value


def _cluster_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=_positive, default=None, help="LocalCluster worker processes (default: cores)")
    p.add_argument("--scheduler", help="address of an existing Dask scheduler, e.g. tcp://host:8786 or tls://host:8786")
    p.add_argument("--tls-ca-file", help="CA certificate that signed the scheduler's (TLS to a remote scheduler)")
    p.add_argument("--tls-cert", help="this client's certificate (PEM)")
    p.add_argument("--tls-key", help="this client's private key (PEM)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="allocgen", description="Build, check and inspect AllocNet time-allocation datasets.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("build", help="build or update a dataset from a workflow")
    _workflow_options(p)
    _cluster_options(p)
    p.add_argument("--until", choices=["tiles", "queries", "paths", "corridors", "labels"], help="stop after this stage")
    p.add_argument("--keep-going", action="store_true", help="build the other shards when one fails")
    _common(p)

    p = sub.add_parser("plan", help="show what a build would do, without computing")
    _workflow_options(p)
    p.add_argument("--check", action="store_true", help="exit 1 when anything would change")
    _common(p)

    p = sub.add_parser("regen", help="rebuild named shards from the workflow recorded in the dataset")
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--shard", action="append", required=True, metavar="ID", help="shard id; repeatable")
    _cluster_options(p)
    _common(p)

    p = sub.add_parser("validate", help="check a dataset folder: manifest, checksums, layout, invariants")
    p.add_argument("dataset", help="dataset folder")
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
    return parser


def _configure_logging(args: argparse.Namespace) -> None:
    level = logging.DEBUG if args.debug else logging.WARNING if args.quiet else logging.INFO
    # force: each in-process call (tests) logs to the sys.stderr of that call, not a stream closed since
    logging.basicConfig(level=level, stream=sys.stderr, format="%(levelname).1s %(message)s", force=True)


def _cmd_validate(args: argparse.Namespace) -> int:
    from storage.validate import validate_dataset

    folder = Path(args.dataset)
    if not folder.is_dir():
        raise UsageError(f"{folder}: no such dataset folder")
    problems = validate_dataset(folder)
    for line in problems:
        print(line)
    if problems:
        print(f"{folder}: {len(problems)} problem(s)", file=sys.stderr)
        return EXIT_PROBLEMS
    from storage.manifest import Manifest

    manifest = Manifest.load(folder)
    n = sum(s["n_samples"] for s in manifest.shards)
    print(f"{folder}: ok: {len(manifest.shards)} shard(s), {n} sample(s)")
    return EXIT_OK


# modules of the `build` extra (pyproject.toml); without them build/plan/regen/report/show cannot run
BUILD_MODULES = {"yaml", "scipy", "dask", "distributed", "ompl", "open3d", "osqp", "numba", "trimesh", "rosbags",
                 "matplotlib", "psutil", "bokeh"}


def _needs_build_extra(command: str):
    """The module behind `command`, after checking the build extra is installed (else a usage error saying
    what to install: a training install has only the reader's dependencies)."""
    import importlib
    import importlib.util

    missing = sorted(m for m in BUILD_MODULES if importlib.util.find_spec(m) is None)
    if missing:
        raise UsageError(f"{command} needs the build dependencies, missing: {', '.join(missing)}; "
                         "install them with: pip install 'allocgen[build]' (or run `make`, which installs requirements.lock)")
    return importlib.import_module("pipeline.build" if command in ("build", "plan", "regen") else "pipeline.report")


def _cmd_build_like(args: argparse.Namespace) -> int:
    return getattr(_needs_build_extra(args.command), f"cmd_{args.command}")(args)


def _cmd_report_like(args: argparse.Namespace) -> int:
    return getattr(_needs_build_extra(args.command), f"cmd_{args.command}")(args)


COMMANDS = {
    "build": _cmd_build_like,
    "plan": _cmd_build_like,
    "regen": _cmd_build_like,
    "validate": _cmd_validate,
    "report": _cmd_report_like,
    "show": _cmd_report_like,
}


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so it unwinds (cluster closed, lock removed) exactly like Ctrl-C."""


def _on_sigterm(signum: int, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not interrupt the cleanup
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    from storage.atomic import fault_group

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
        print(f"allocgen {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ManifestError as exc:  # a dataset's manifest that cannot be used (unsafe paths included): data, exit 1
        if args.debug:
            raise
        print(f"allocgen {args.command}: {exc}", file=sys.stderr)
        return EXIT_PROBLEMS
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
        print(f"allocgen {args.command}: {type(exc).__name__}: {first} (rerun with --debug for the traceback)", file=sys.stderr)
        return EXIT_PROBLEMS


if __name__ == "__main__":
    sys.exit(main())

"""Suite-wide test setup.

Helper modules are imported by plain name (`helpers`, `synthetic`, `maps`, `corridor_cases`, `make_fixtures`,
`make_bad_inputs`): pyproject's pytest `pythonpath` puts their folders on sys.path, so no test edits sys.path.

Tiers: tests marked `e2e` run a build, the CLI or a Dask cluster end to end; `make test-fast` runs the rest
(the math and units tier, `-m "not e2e"`), `make test` runs everything.

`--cpu-durations=N` lists the N tests that used the most CPU time (this process and the child processes it
waited for: CLI builds and their Dask workers), a figure that, unlike `--durations`, does not depend on what
else the machine runs, and the wall and CPU seconds of each tier (in a serial run: `make test` runs two
pytest-xdist processes, whose figures this does not collect).
"""

from __future__ import annotations

import os
import resource
import tempfile
import time

import pytest

# the workers' cache (observation grids, pipeline.worker.cache_root) of every build a test runs: a fresh private
# folder, never the user's ~/.cache
os.environ.setdefault("ALLOCGEN_CACHE", tempfile.mkdtemp(prefix="allocgen-test-cache-"))
_cpu: dict[str, float] = {}
_tier: dict[str, tuple[str, float, float]] = {}  # nodeid: (tier, wall seconds, CPU seconds)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--cpu-durations", type=int, default=None, metavar="N",
                     help="list the N tests that used the most CPU seconds (with their child processes)")


def _cpu_seconds() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    """CPU seconds of a test's setup, call and teardown (a module fixture counts toward its first test)."""
    if item.config.getoption("cpu_durations") is None:
        yield
        return
    t0, w0 = _cpu_seconds(), time.perf_counter()
    yield
    _cpu[item.nodeid] = _cpu_seconds() - t0
    tier = "e2e" if item.get_closest_marker("e2e") else "fast"
    _tier[item.nodeid] = (tier, time.perf_counter() - w0, _cpu[item.nodeid])


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    n = config.getoption("cpu_durations")
    if n is None or not _cpu:
        return
    terminalreporter.section(f"CPU seconds of the {n} costliest tests (with child processes)")
    for nodeid, secs in sorted(_cpu.items(), key=lambda kv: -kv[1])[:n]:
        terminalreporter.write_line(f"{secs:8.2f}s  {nodeid}")
    terminalreporter.write_line(f"{sum(_cpu.values()):8.2f}s  in all {len(_cpu)} tests")
    for tier in ("fast", "e2e"):
        rows = [(w, c) for t, w, c in _tier.values() if t == tier]
        terminalreporter.write_line(f"tier {tier}: {len(rows)} tests, {sum(w for w, _ in rows):.1f} s wall, "
                                    f"{sum(c for _, c in rows):.1f} s CPU")


@pytest.fixture(scope="session")
def s3_server(tmp_path_factory: pytest.TempPathFactory):
    """A real S3 server (SeaweedFS, tests/s3server.py) on free 127.0.0.1 ports, with a bucket, for the whole
    session (started on first use, ~5-10 s), always stopped at the end: SIGTERM, SIGKILL after a bound, waited for."""
    from s3server import start_seaweedfs

    server = start_seaweedfs(tmp_path_factory.mktemp("seaweedfs"))
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def s3_env(s3_server, monkeypatch: pytest.MonkeyPatch):
    """The S3 server's endpoint and credentials in the environment (AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, ...),
    as the standard AWS chain reads them; yields the server."""
    for key, value in s3_server.env.items():
        monkeypatch.setenv(key, value)
    yield s3_server

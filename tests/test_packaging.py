"""The image, the Makefile and pyproject install one and the same pinned environment; the wheel works
outside the source tree, and an environment with only the base requirements reads and validates data."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _pins(lines: list[str]) -> dict[str, str]:
    out = {}
    for line in lines:
        line = line.split("#", 1)[0].strip()
        m = re.match(r"^([A-Za-z0-9_.\-]+)==([^;\s]+)", line)
        if m:
            out[m.group(1).lower().replace("_", "-")] = m.group(2)
    return out


def test_pyproject_pins_are_in_the_lock():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    direct = _pins(project["dependencies"])
    extras = {k: _pins(v) for k, v in project["optional-dependencies"].items()}
    lock = _pins((REPO / "requirements.lock").read_text().splitlines())
    assert direct, "pyproject pins nothing"
    for name, version in [*direct.items(), *(kv for e in extras.values() for kv in e.items())]:
        assert lock.get(name) == version, f"{name}: pyproject {version}, lock {lock.get(name)}"
    # base = what reading and validating needs; the build stack is the `build` extra, torch its own
    assert set(direct) == {"numpy", "h5py", "jsonschema"}
    assert {"dask", "ompl", "open3d-cpu", "numba", "osqp", "pyyaml"} <= set(extras["build"])
    assert extras["torch"]["torch"] == "2.13.0"
    makefile = (REPO / "Makefile").read_text()
    assert re.search(r"pip install .*-e '\.\[build,torch,test\]'", makefile)  # `make lock` resolves every extra


def test_image_and_makefile_install_the_lock():
    """make installs the lock whole; the image installs the base and [build] pins at the lock's versions (a
    worker and a build job need neither torch nor the test tools), then the project without re-resolving."""
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    makefile = (REPO / "Makefile").read_text()
    assert re.search(r"pip install .*-r requirements\.lock", makefile)
    assert not re.search(r"pip install .*-r requirements\.lock", dockerfile)
    assert _image_install_line(dockerfile)
    assert "libusb-1.0-0" in dockerfile and "libusb-1.0-0" in makefile
    assert re.search(r"pip install .*--no-deps -e \.", dockerfile)
    assert "python -m allocgen.pipeline.warmup" in dockerfile  # the baked numba cache


def _image_install_line(dockerfile: str) -> list[str]:
    """The extras of the image's dependency install line (`python docker/extra_requirements.py EXTRAS | pip
    install ... -c requirements.lock -r /dev/stdin`)."""
    m = re.search(r"^RUN python docker/extra_requirements\.py ([\w ]+) \| pip install --no-cache-dir "
                  r"-c requirements\.lock -r /dev/stdin$", dockerfile, re.M)
    assert m, "the image's install line changed: update this test and the README's image size"
    assert len(re.findall(r"pip install", dockerfile)) == 2, "one dependency install, one of the project"
    return m.group(1).split()


def test_the_compose_build_job_tests_for_the_fixture_make_fixtures_writes():
    """The build job regenerated every fixture on each run: it tested for a path make_fixtures.py never wrote."""
    import make_fixtures

    compose = (REPO / "docker" / "compose.yaml").read_text()
    tested = re.findall(r"\[ -f (\S+) \]", compose)
    seq = make_fixtures.SEQUENCE
    written = f"data/fixtures/{seq}/{seq}.pcd"  # write_all(data/fixtures): write_m3ed_sequence's default name
    assert tested == [written], tested
    assert f"FIXTURES := {written}" in (REPO / "Makefile").read_text()


IMAGE_FORBIDDEN = re.compile(r"^(nvidia-.*|torch|torchvision|triton|pytest.*|mypy.*|ruff|hypothesis|import-linter)$")


@pytest.mark.e2e
def test_the_image_install_set_resolved_against_pypi_has_no_torch_cuda_or_test_tools(tmp_path: Path) -> None:
    """pip resolves the image's dependency install line (its extras, the lock as constraints) against PyPI, as
    `docker build` would: nothing of torch, CUDA (nvidia-*), pytest, mypy or ruff; everything [build] needs."""
    extras = _image_install_line((REPO / "docker" / "Dockerfile").read_text())
    reqs = subprocess.run([sys.executable, str(REPO / "docker" / "extra_requirements.py"), *extras],
                          capture_output=True, text=True, check=True).stdout
    (tmp_path / "reqs.txt").write_text(reqs)
    cmd = [sys.executable, "-m", "pip", "install", "--isolated", "--dry-run", "--ignore-installed", "--quiet",
           "--report", str(tmp_path / "report.json"), "-c", str(REPO / "requirements.lock"), "-r", str(tmp_path / "reqs.txt")]
    if Path("/etc/ssl/certs/ca-certificates.crt").is_file():
        cmd[4:4] = ["--cert", "/etc/ssl/certs/ca-certificates.crt"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if r.returncode != 0 and ("NewConnectionError" in r.stderr or "No matching distribution" in r.stderr
                              and "pypi.org" in r.stderr):
        pytest.skip(f"PyPI not reachable: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr[-3000:]
    names = {i["metadata"]["name"].lower().replace("_", "-") for i in json.loads((tmp_path / "report.json").read_text())["install"]}
    assert not sorted(n for n in names if IMAGE_FORBIDDEN.match(n)), names
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    wanted = set(_pins(project["dependencies"])) | set(_pins(project["optional-dependencies"]["build"]))
    assert wanted - {"open3d"} <= names, wanted - names  # open3d-cpu on linux x86-64
def test_ci_runs_the_readme_test_command():
    assert "make test" in (REPO / ".ci" / "run").read_text()
    readme = (REPO / "README.md").read_text()
    assert "make demo" in readme and "make test" in readme


def test_ci_lints_before_it_tests_with_pinned_linters():
    """`.ci/run` runs `make lint` (ruff, mypy, import-linter, pinned in the test extra) before `make test`, so
    a style error, a type error in the core or kernels, or an import across the layers fails CI."""
    run = [line.strip() for line in (REPO / ".ci" / "run").read_text().splitlines()]
    assert "make lint" in run and run.index("make lint") < run.index("make test"), run
    makefile = (REPO / "Makefile").read_text()
    lint = makefile.split("\nlint:", 1)[1].split("\n\n", 1)[0]
    assert all(tool in lint for tool in ("ruff check", "mypy", "lint-imports")), lint
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    test_extra = _pins(pyproject["project"]["optional-dependencies"]["test"])
    assert {"ruff", "mypy", "import-linter", "pytest"} <= set(test_extra), test_extra
    pytest_ini = pyproject["tool"]["pytest"]["ini_options"]
    assert "--strict-markers" in pytest_ini["addopts"] and any(m.startswith("e2e:") for m in pytest_ini["markers"])
    assert re.search(r'test-fast:.*\n\t\$\(PYTEST\) -m "not e2e"', makefile), "make test-fast runs all but e2e"


# ---------------------------------------------------------------------------------------------
# the wheel, installed outside the source tree into a venv holding only the base requirements

BASE_CLOSURE = ("attrs", "jsonschema-specifications", "referencing", "rpds-py", "typing_extensions")  # jsonschema's


def _run(cmd: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def base_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A wheel built from a copy of the sources, installed (no build extras, no torch) in a fresh venv from
    the local package index: the project's base pins and their closure from requirements.lock, --no-deps."""
    top = tmp_path_factory.mktemp("wheel")
    src = top / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    for name in ("allocgen", "pipeline", "storage", "schemas"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    pip = [sys.executable, "-m", "pip"]
    r = _run(pip + ["wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(top / "dist"), str(src)], cwd=top)
    assert r.returncode == 0, r.stderr
    wheel = next((top / "dist").glob("allocgen-*.whl"))
    venv = top / "venv"
    r = _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=top)
    assert r.returncode == 0, r.stderr
    python = venv / "bin" / "python"
    lock = _pins((REPO / "requirements.lock").read_text().splitlines())
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    base = list(_pins(project["dependencies"])) + [n.lower().replace("_", "-") for n in BASE_CLOSURE]
    reqs = [f"{n}=={lock[n]}" for n in base]
    r = _run(pip + ["--python", str(python), "install", "-q", "--no-deps", *reqs, str(wheel)], cwd=top)
    assert r.returncode == 0, r.stderr
    return {"top": top, "wheel": wheel, "python": python, "allocgen": venv / "bin" / "allocgen"}


@pytest.mark.e2e
def test_wheel_ships_the_schemas_and_declares_only_the_base(base_env: dict[str, Path]) -> None:
    with zipfile.ZipFile(base_env["wheel"]) as z:
        names = set(z.namelist())
        meta = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    for schema in ("shard", "manifest", "workflow"):
        assert f"allocgen/storage/schemas/{schema}.schema.json" in names
    # one import package, named after the distribution
    assert {n.split("/", 1)[0] for n in names if not n.split("/", 1)[0].endswith(".dist-info")} == {"allocgen"}, names
    required = {m.group(1).lower() for m in re.finditer(r"^Requires-Dist: ([A-Za-z0-9_.\-]+)[^;\n]*$", meta, re.M)}
    assert required == {"numpy", "h5py", "jsonschema"}, required
    # the venv holds exactly that closure, and it is complete
    r = _run([sys.executable, "-m", "pip", "--python", str(base_env["python"]), "check"], cwd=base_env["top"])
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.e2e
def test_base_install_validates_and_reads_outside_the_source_tree(base_env: dict[str, Path], tmp_path: Path) -> None:
    from synthetic import make_dataset

    folder = tmp_path / "ds"
    make_dataset(folder, n_shards=2, n_tiles=3, per_tile=4, M_max=5, F_max=16, environments=("sim",))
    r = _run([str(base_env["allocgen"]), "validate", str(folder)], cwd=tmp_path)
    assert r.returncode == 0 and "ok: 2 shard(s), 24 sample(s)" in r.stdout, r.stdout + r.stderr
    r = _run([str(base_env["allocgen"]), "info", str(folder)], cwd=tmp_path)  # reads through storage only
    assert r.returncode == 0 and "environments sim 24 (samples)" in r.stdout, r.stdout + r.stderr
    probe = f"""
import importlib.util, sys
import numpy as np
import allocgen.storage
assert importlib.util.find_spec("torch") is None and importlib.util.find_spec("dask") is None
assert "site-packages" in allocgen.storage.__file__, allocgen.storage.__file__
from allocgen import ShardDataset, split_by_tile
ds = ShardDataset({str(folder)!r}, layout="allocnet")
b = ds.get_batch([0, 5, 23])
assert isinstance(b["stacked_hpolys"], np.ndarray) and b["stacked_hpolys"].shape == (3, 16, 4, 5)
assert b["stop_tokens"].dtype == np.float32 and b["segment_mask"].sum() == b["n_segments"].sum()
train, val, test = split_by_tile(ds, (0.5, 0.25, 0.25))
assert len(train) + len(val) + len(test) == len(ds) == 24
print("read", len(ds))
"""
    r = _run([str(base_env["python"]), "-c", probe], cwd=tmp_path)
    assert r.returncode == 0 and "read 24" in r.stdout, r.stdout + r.stderr


@pytest.mark.e2e
def test_the_wheel_reads_beside_a_project_with_its_own_storage_and_pipeline(base_env: dict[str, Path],
                                                                             tmp_path: Path) -> None:
    """A training repository with packages of its own named `storage` and `pipeline` (common names) imports
    them and allocgen side by side: the wheel installed two top-level packages of those names before."""
    from synthetic import make_dataset

    folder = tmp_path / "ds"
    make_dataset(folder, n_shards=1, n_tiles=2, per_tile=3, M_max=5, F_max=16, environments=("sim",))
    project = tmp_path / "trainer"
    for pkg in ("storage", "pipeline"):
        (project / pkg).mkdir(parents=True)
        (project / pkg / "__init__.py").write_text(f"OWNER = 'trainer.{pkg}'\n")
    probe = f"""
storage, pipeline = __import__("storage"), __import__("pipeline")  # the trainer's own packages
from allocgen import ShardDataset, collate_batch, split_by_tile
import allocgen.pipeline.records, allocgen.storage.paths
assert storage.OWNER == "trainer.storage" and pipeline.OWNER == "trainer.pipeline", (storage, pipeline)
ds = ShardDataset({str(folder)!r})
batch = collate_batch(ds.__getitems__([0, 1]))
assert batch["n_segments"].shape == (2,), batch["n_segments"]
train, val, test = split_by_tile(ds, (0.5, 0.5, 0.0), allow_empty=True)
print("read", len(ds), len(train) + len(val) + len(test))
"""
    r = _run([str(base_env["python"]), "-c", probe], cwd=project)
    assert r.returncode == 0 and "read 6 6" in r.stdout, r.stdout + r.stderr


def _closure(names: list[str]) -> list[str]:
    """`names` and everything they require (installed metadata of this environment, no extras), as lock pins."""
    import importlib.metadata as md

    from packaging.requirements import Requirement

    lock = _pins((REPO / "requirements.lock").read_text().splitlines())
    seen: set[str] = set()
    todo = list(names)
    while todo:
        name = todo.pop().lower().replace("_", "-")
        if name in seen:
            continue
        seen.add(name)
        for text in md.requires(name) or []:
            req = Requirement(text)
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(req.name)
    return sorted(f"{n}=={lock[n]}" for n in seen)


@pytest.fixture(scope="session")
def report_env(base_env: dict[str, Path]) -> dict[str, Path]:
    """The same wheel in a fresh venv with the base and the `report` extra's closure (no build stack)."""
    top = base_env["top"]
    venv = top / "venv-report"
    r = _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=top)
    assert r.returncode == 0, r.stderr
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    names = [*_pins(project["dependencies"]), *_pins(project["optional-dependencies"]["report"]), *BASE_CLOSURE]
    r = _run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "-q", "--no-deps",
              *_closure(names), str(base_env["wheel"])], cwd=top, timeout=600)
    assert r.returncode == 0, r.stderr
    return {"top": top, "python": venv / "bin" / "python", "allocgen": venv / "bin" / "allocgen"}


@pytest.mark.e2e
def test_each_command_without_its_extra_names_the_smallest_one(base_env: dict[str, Path], tmp_path: Path) -> None:
    from synthetic import make_dataset

    folder = tmp_path / "ds"
    make_dataset(folder, n_shards=1, n_tiles=2, per_tile=3, M_max=5, F_max=16, environments=("sim",))
    workflow = str(REPO / "workflows" / "demo.yaml")
    for command, extra in ((["build", workflow, "--out", str(tmp_path / "x")], "build"),
                           (["plan", workflow, "--out", str(tmp_path / "x")], "build"),
                           (["regen", str(folder), "--shard", "s0000"], "build"),
                           (["report", str(folder)], "report"),
                           (["show", str(folder), "--out", str(tmp_path / "s.png")], "report")):
        r = _run([str(base_env["allocgen"]), *command], cwd=tmp_path)
        assert r.returncode == 2, r.stdout + r.stderr
        assert f"pip install 'allocgen[{extra}]'" in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists() and not (folder / "report").exists()


@pytest.mark.e2e
def test_report_and_show_run_with_the_report_extra_alone(report_env: dict[str, Path], tmp_path: Path) -> None:
    """`[report]` is all that report and show import: they run in a venv without the build stack."""
    from synthetic import make_dataset

    folder = tmp_path / "ds"
    make_dataset(folder, n_shards=2, n_tiles=2, per_tile=3, M_max=5, F_max=16, environments=("sim",))
    probe = "import importlib.util as u; print([m for m in ('dask', 'ompl', 'open3d', 'osqp', 'yaml') if u.find_spec(m)])"
    r = _run([str(report_env["python"]), "-c", probe], cwd=tmp_path)
    assert r.stdout.strip() == "[]", r.stdout + r.stderr
    r = _run([str(report_env["allocgen"]), "report", str(folder), "--out", str(tmp_path / "rep")], cwd=tmp_path)
    assert r.returncode == 0 and (tmp_path / "rep" / "index.html").is_file(), r.stdout + r.stderr
    assert "12 samples, valid" in r.stdout, r.stdout
    r = _run([str(report_env["allocgen"]), "show", str(folder), "--sample", "3", "--out", str(tmp_path / "s.png")],
             cwd=tmp_path)
    assert r.returncode == 0 and (tmp_path / "s.png").read_bytes()[:4] == b"\x89PNG", r.stdout + r.stderr
    r = _run([str(report_env["allocgen"]), "build", str(REPO / "workflows" / "demo.yaml"), "--out",
              str(tmp_path / "x")], cwd=tmp_path)
    assert r.returncode == 2 and "pip install 'allocgen[build]'" in r.stderr, r.stderr


def _readme_commands() -> list[list[str]]:
    """The `allocgen` lines of the README's Commands block, as argument lists (comments dropped)."""
    import shlex

    readme = (REPO / "README.md").read_text()
    block = readme.split("## Commands\n", 1)[1].split("```sh\n", 1)[1].split("```", 1)[0]
    return [shlex.split(line, comments=True)[1:] for line in block.splitlines() if line.strip()]


def test_the_readme_command_list_leaves_the_demo_as_its_first_line_built_it() -> None:
    """Run top to bottom, the Commands block builds data/demo once (its first line) and then only reads it: a
    writing line (build without --until, regen) targets another folder that an earlier line built. The second
    line (`--set label.v_max=2`, no --out) relabelled data/demo in place, and the next `plan --check` exited 1."""
    import yaml

    lines = _readme_commands()
    assert lines and lines[0][:2] == ["build", "workflows/demo.yaml"], lines
    read_only = {"plan", "validate", "info", "report", "show", "--version"}  # report writes DIR/report only
    built: list[str] = []
    for argv in lines:
        command = argv[0]
        opt = {a: argv[i + 1] for i, a in enumerate(argv[:-1]) if a.startswith("--")}
        if command == "build" and "--until" not in opt:
            name = yaml.safe_load((REPO / argv[1]).read_text())["name"]
            target = opt.get("--out", f"data/{name}")
            assert not built or target.rstrip("/") != "data/demo", f"{argv}: changes data/demo"
            built.append(target.rstrip("/"))
        elif command == "regen":
            assert argv[1].rstrip("/") != "data/demo" and argv[1].rstrip("/") in built, f"{argv}: changes data/demo"
        else:
            assert command in read_only or (command == "build" and "--until" in opt), f"{argv}: not known to be read-only"
        if command in ("plan", "validate", "info", "report", "show"):
            target = opt.get("--out", "") if command == "plan" else argv[1]
            assert target.rstrip("/") in built, f"{argv}: reads a folder no earlier line built"

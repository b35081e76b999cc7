"""The image, the Makefile and pyproject install one and the same pinned environment; the wheel works
outside the source tree, and an environment with only the base requirements reads and validates data."""

from __future__ import annotations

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
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    makefile = (REPO / "Makefile").read_text()
    assert re.search(r"pip install .*-r requirements\.lock", dockerfile)
    assert re.search(r"pip install .*-r requirements\.lock", makefile)
    assert "libusb-1.0-0" in dockerfile and "libusb-1.0-0" in makefile
    # The image installs the project without re-resolving dependencies.
    assert re.search(r"pip install .*--no-deps -e \.", dockerfile)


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
    for name in ("pipeline", "storage", "schemas"):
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
        assert f"storage/schemas/{schema}.schema.json" in names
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
import storage
assert importlib.util.find_spec("torch") is None and importlib.util.find_spec("dask") is None
assert "site-packages" in storage.__file__, storage.__file__
from storage import ShardDataset, split_by_tile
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
def test_build_without_the_build_extra_says_what_to_install(base_env: dict[str, Path], tmp_path: Path) -> None:
    for command in (["build", str(REPO / "workflows" / "demo.yaml"), "--out", str(tmp_path / "x")],
                    ["report", str(tmp_path)]):
        r = _run([str(base_env["allocgen"]), *command], cwd=tmp_path)
        assert r.returncode == 2, r.stdout + r.stderr
        assert "pip install 'allocgen[build]'" in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()

"""The image, the Makefile and pyproject install one and the same pinned environment."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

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
    lock = _pins((REPO / "requirements.lock").read_text().splitlines())
    assert direct, "pyproject pins nothing"
    for name, version in direct.items():
        assert lock.get(name) == version, f"{name}: pyproject {version}, lock {lock.get(name)}"
    assert direct["torch"] == "2.13.0"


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

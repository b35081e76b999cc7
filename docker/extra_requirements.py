"""Print the project's base requirements and those of the named extras (pyproject.toml), one a line, for
`pip install -c requirements.lock -r -`: the image installs what a worker and a build job need, no more."""

import sys
import tomllib
from pathlib import Path

project = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())["project"]
lines = list(project["dependencies"])
for extra in sys.argv[1:]:
    lines += project["optional-dependencies"][extra]
print("\n".join(dict.fromkeys(lines)))

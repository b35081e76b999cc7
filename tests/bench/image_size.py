"""The download size of an install set as pip resolves it (`pip install --dry-run --report`): the sum of the
archives' sizes (HTTP Content-Length of each URL, or the file's size for a local one). For the README's image
figure: the worker image's dependency line against the whole lock.

    .venv/bin/python tests/bench/image_size.py REPORT.json [REPORT.json ...]
"""

import json
import sys
import urllib.request
from pathlib import Path
from urllib.parse import unquote, urlparse


def size_of(url: str) -> int:
    u = urlparse(url)
    if u.scheme == "file":
        return Path(unquote(u.path)).stat().st_size
    req = urllib.request.Request(url, method="HEAD")
    with urllib.request.urlopen(req, timeout=60) as r:
        return int(r.headers["Content-Length"])


def main(paths: list[str]) -> None:
    for p in paths:
        items = json.loads(Path(p).read_text())["install"]
        sizes = {i["metadata"]["name"]: size_of(i["download_info"]["url"]) for i in items}
        top = sorted(sizes.items(), key=lambda kv: -kv[1])[:6]
        print(f"{p}: {len(items)} packages, {sum(sizes.values()) / 1e6:.0f} MB to download; largest: "
              + ", ".join(f"{n} {s / 1e6:.0f} MB" for n, s in top))


if __name__ == "__main__":
    main(sys.argv[1:])

"""Compare two built datasets shard by shard (matched by shard_id): every dataset's dtype, shape and bytes and
every attribute must be equal, except the root `keys` attribute (stage keys hash the stage source files, so a
refactor of a stage module changes them while the data stays the same).

    python tests/bench/compare_datasets.py DIR_A DIR_B     # exit 1 and the differences, if any

Used to show that a refactor leaves the demo byte-identical: build `workflows/demo.yaml` before and after.
"""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np


def _value(v) -> str:
    if isinstance(v, np.ndarray):
        return repr((v.dtype, v.shape, v.tolist() if v.dtype == object else v.tobytes()))
    return repr(v)


def shard_contents(folder: Path) -> dict[str, dict[str, str]]:
    """shard_id -> {"path@attr" or dataset path: a comparable rendering of its value}."""
    out: dict[str, dict[str, str]] = {}
    for p in sorted((folder / "shards").glob("*.h5")):
        with h5py.File(p, "r") as f:
            items = {f"/@{k}": _value(v) for k, v in f.attrs.items() if k != "keys"}

            def visit(name: str, obj, items=items) -> None:
                items.update({f"{name}@{k}": _value(v) for k, v in obj.attrs.items()})
                if isinstance(obj, h5py.Dataset):
                    items[name] = _value(obj[()])

            f.visititems(visit)
            out[str(f.attrs["shard_id"])] = items
    return out


def differences(a: Path, b: Path) -> list[str]:
    sa, sb = shard_contents(a), shard_contents(b)
    found = [] if set(sa) == set(sb) else [f"shard ids differ: {sorted(sa)} vs {sorted(sb)}"]
    for sid in sorted(set(sa) & set(sb)):
        found += [f"{sid}: {k} differs" for k in sorted(set(sa[sid]) | set(sb[sid])) if sa[sid].get(k) != sb[sid].get(k)]
    return found


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    diff = differences(Path(sys.argv[1]), Path(sys.argv[2]))
    print("\n".join(diff[:40]) if diff else f"identical apart from stage keys: {len(shard_contents(Path(sys.argv[1])))} shards")
    sys.exit(1 if diff else 0)

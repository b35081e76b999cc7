"""Bounded fuzz run of the PCD/PLY reader and the workflow loader (hypothesis), on demand:

    python tests/bench/fuzz_inputs.py [--examples N]

A failure is any exception other than SourceError (reader) or ConfigError (loader), or an error message
that is not one line naming the file. Prints iterations run and failures found (first few, deduplicated),
and the cost per input against a baseline measured in the same run (reading / loading the valid input).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections import Counter

import numpy as np
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from allocgen.pipeline.sources import SourceError  # noqa: E402
from allocgen.pipeline.sources.pointcloud import read_point_file  # noqa: E402
from allocgen.pipeline.workflow import ConfigError, load_workflow  # noqa: E402

TMP = tempfile.mkdtemp(prefix="fuzz-inputs-")
PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
VALID = {"VERSION": "0.7", "FIELDS": "x y z", "SIZE": "4 4 4", "TYPE": "F F F", "COUNT": "1 1 1", "WIDTH": "20",
         "HEIGHT": "1", "VIEWPOINT": "0 0 0 1 0 0 0", "POINTS": "20", "DATA": "binary"}
TOKENS = ["0", "1", "-1", "3", "20", "nan", "1e3", "99999999999999", "-99999999999", "x", "y", "z", "x y z", "F", "I",
          "U", "Q", "4", "8", "2", "ascii", "binary", "binary_compressed", "", "4 4", "F F F F", "1 1 1 1"]
failures: Counter = Counter()
examples: dict[str, str] = {}
counts = Counter()


def _record(kind: str, exc: BaseException, where: str) -> None:
    key = f"{kind}: {type(exc).__name__}: {str(exc).splitlines()[0][:120] if str(exc) else ''}"
    failures[key] += 1
    examples.setdefault(key, where)


def _check_reader(path: str, data: bytes, kind: str) -> None:
    with open(path, "wb") as f:
        f.write(data)
    counts[kind] += 1
    try:
        read_point_file(path)
    except SourceError as exc:
        if "\n" in str(exc) or os.path.basename(path) not in str(exc):
            _record(kind, ValueError(f"message not one line naming the file: {exc}"), path)
    except Exception as exc:  # noqa: BLE001 - what the fuzz run looks for
        _record(kind, exc, repr(data[:300]))


header_values = st.fixed_dictionaries({k: st.one_of(st.just(v), st.sampled_from(TOKENS), st.text(max_size=12))
                                       for k, v in VALID.items()})


@st.composite
def pcd_files(draw) -> bytes:
    vals = draw(header_values)
    keys = draw(st.permutations(PCD_KEYS)) if draw(st.booleans()) else PCD_KEYS
    drop = draw(st.sets(st.sampled_from(PCD_KEYS), max_size=2))
    head = "".join(f"{k} {vals[k]}\n" for k in keys if k not in drop)
    body_kind = draw(st.sampled_from(["floats", "ascii", "random", "empty"]))
    n = draw(st.integers(0, 40))
    if body_kind == "floats":
        body = np.asarray(draw(st.lists(st.floats(width=32, allow_nan=True), min_size=3 * n, max_size=3 * n)),
                          "<f4").tobytes()
    elif body_kind == "ascii":
        body = "".join(" ".join(draw(st.lists(st.sampled_from(["1", "2.5", "-3", "nan", "a", "1e40"]), max_size=4)))
                       + "\n" for _ in range(n)).encode()
    elif body_kind == "random":
        body = draw(st.binary(max_size=400))
    else:
        body = b""
    return head.encode("utf-8", "replace") + body


@st.composite
def mutated_bytes(draw, base: bytes) -> bytes:
    data = bytearray(base)
    for _ in range(draw(st.integers(1, 8))):
        i = draw(st.integers(0, len(data) - 1))
        data[i] = draw(st.integers(0, 255))
    cut = draw(st.integers(0, len(data)))
    return bytes(data[:cut] if draw(st.booleans()) else data)


def _valid_pcd() -> bytes:
    head = "".join(f"{k} {v}\n" for k, v in VALID.items())
    return head.encode() + np.random.default_rng(0).uniform(-5, 5, (20, 3)).astype("<f4").tobytes()


def _valid_ply() -> bytes:
    pts = np.random.default_rng(1).uniform(-5, 5, (20, 3)).astype("<f4")
    return (b"ply\nformat binary_little_endian 1.0\nelement vertex 20\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n" + pts.tobytes())


# ---- workflows
scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=True),
                    st.text(max_size=8), st.sampled_from(["random", "pcd", "jerk", "snap", "gzip", "sim"]))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                       st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                      max_leaves=8)
SECTION_KEYS = {"tile": ["size", "voxel", "safety_radius"], "queries": ["per_tile", "min_distance", "boundary"],
                "label": ["v_max", "order", "w_t", "n_res"], "corridor": ["max_segments", "max_faces"],
                "shards": ["tiles_per_shard", "compression"], "path": ["planner", "max_iterations"]}


@st.composite
def workflows(draw) -> str:
    doc: dict = {"name": draw(st.one_of(st.just("fz"), st.text(max_size=6))), "seed": draw(st.one_of(st.integers(0, 9), scalars)),
                 "sources": draw(st.one_of(
                     st.lists(st.fixed_dictionaries({"kind": st.sampled_from(["random", "pcd", "mesh", "rosbag", "x"])},
                                                    optional={"n_tiles": values, "path": values, "options": values,
                                                              "name": values, "environment": values}), max_size=3),
                     values))}
    for sec in draw(st.sets(st.sampled_from(sorted(SECTION_KEYS)), max_size=3)):
        doc[sec] = draw(st.dictionaries(st.sampled_from(SECTION_KEYS[sec]), values, max_size=2))
    if draw(st.booleans()):
        doc[draw(st.text(max_size=5))] = draw(values)
    text = yaml.safe_dump(doc, allow_unicode=True)
    if draw(st.integers(0, 9)) == 0:  # raw mutation: unbalanced brackets, tags, tabs
        i = draw(st.integers(0, len(text)))
        text = text[:i] + draw(st.sampled_from(["[", "!!python/object/apply:os.system ['true'] ", "\t", "&a ", "*a", ": :"])) + text[i:]
    return text


def _check_workflow(text: str) -> None:
    path = os.path.join(TMP, "fuzz.yaml")
    with open(path, "w", encoding="utf-8", errors="replace") as f:
        f.write(text)
    counts["workflow"] += 1
    try:
        load_workflow(path)
    except ConfigError as exc:
        if "\n" in str(exc) or path not in str(exc):
            _record("workflow", ValueError(f"message not one line naming the file: {exc}"), text[:300])
    except Exception as exc:  # noqa: BLE001
        _record("workflow", exc, text[:300])


def run(n: int) -> None:
    cfg = settings(max_examples=n, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    pcd, ply = _valid_pcd(), _valid_ply()
    given(pcd_files())(cfg(lambda data: _check_reader(os.path.join(TMP, "f.pcd"), data, "pcd-generated")))()
    given(mutated_bytes(pcd))(cfg(lambda data: _check_reader(os.path.join(TMP, "m.pcd"), data, "pcd-mutated")))()
    given(mutated_bytes(ply))(cfg(lambda data: _check_reader(os.path.join(TMP, "m.ply"), data, "ply-mutated")))()
    given(workflows())(cfg(_check_workflow))()


def _baseline(reps: int = 50) -> tuple[float, float]:
    p = os.path.join(TMP, "valid.pcd")
    with open(p, "wb") as f:
        f.write(_valid_pcd())
    w = os.path.join(TMP, "valid.yaml")
    with open(w, "w") as f:
        f.write("name: fz\nseed: 1\nsources:\n  - kind: random\n")
    t0 = time.perf_counter()
    for _ in range(reps):
        read_point_file(p)
    t1 = time.perf_counter()
    for _ in range(reps):
        load_workflow(w)
    t2 = time.perf_counter()
    return (t1 - t0) / reps, (t2 - t1) / reps


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=300, help="hypothesis examples per target (4 targets)")
    args = ap.parse_args(argv)
    base_read, base_load = _baseline()
    t0 = time.perf_counter()
    run(args.examples)
    dt = time.perf_counter() - t0
    total = sum(counts.values())
    print(f"fuzz: {total} inputs in {dt:.1f}s ({dict(counts)}); {sum(failures.values())} failures, "
          f"{len(failures)} distinct")
    print(f"  per input {dt / max(total, 1) * 1e3:.2f} ms; baseline: valid PCD read {base_read * 1e3:.2f} ms, "
          f"valid workflow load {base_load * 1e3:.2f} ms (ratio {dt / max(total, 1) / max(base_read, 1e-9):.1f}x the read)")
    for key, c in failures.most_common(15):
        print(f"  FAIL x{c}: {key}\n      e.g. {examples[key][:200]}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

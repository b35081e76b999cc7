"""Shards explain themselves: `description` and `units` on every dataset (from schemas/shard.schema.json),
the layout conventions and every label setting on the root, with stable types."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from allocgen.pipeline.config import LabelConfig
from allocgen.pipeline.keys import stage_keys
from allocgen.pipeline.planning import plan_build
from allocgen.pipeline.worker import shard_meta
from allocgen.pipeline.workflow import load_workflow
from allocgen.storage.shard import ShardMeta, read_shard, write_shard, write_shard_arrays
from synthetic import make_records

REPO = Path(__file__).resolve().parent.parent
SCHEMA = json.loads((REPO / "schemas" / "shard.schema.json").read_text())


def _datasets(f: h5py.File) -> dict[str, h5py.Dataset]:
    out: dict[str, h5py.Dataset] = {}
    f.visititems(lambda name, obj: out.__setitem__("/" + name, obj) if isinstance(obj, h5py.Dataset) else None)
    return out


def test_every_dataset_has_description_and_units_from_the_schema(tmp_path: Path) -> None:
    meta, tiles, samples, rejects = make_records(1, n_tiles=2, per_tile=3)
    candidates = [(s.tile, s.query, s.path, s.corridor) for s in samples[:2]]

    class Cand:  # what the build hands write_shard for corridors the labeler rejected
        def __init__(self, t):
            self.tile, self.query, self.path, self.corridor = t

    write_shard(tmp_path / "s.h5", meta, tiles, samples, rejects, candidates=[Cand(c) for c in candidates])
    props = SCHEMA["properties"]["datasets"]["properties"]
    extra = SCHEMA["x-extra-fields"]
    with h5py.File(tmp_path / "s.h5", "r") as f:
        found = _datasets(f)
        assert set(props) <= set(found) and any(k.startswith("/candidates/") for k in found)
        for name, ds in found.items():
            desc, units = ds.attrs["description"], ds.attrs["units"]
            assert isinstance(desc, str) and desc and isinstance(units, str) and units, name
            if name in props:
                assert (desc, units) == (props[name]["description"], props[name]["x-units"]), name
            elif name in extra:
                assert (desc, units) == (extra[name]["description"], extra[name]["x-units"]), name
            else:
                assert name.startswith("/candidates/"), f"{name}: not described in the schema"
                base = props.get(name.replace("/candidates/", "/samples/")) or extra[name.replace("/candidates/", "/samples/")]
                assert desc.endswith(base["description"]) and units == base["x-units"], name
        assert found["/samples/ref_times"].attrs["units"] == "s" and found["/tiles/points"].attrs["units"] == "m"
        # the root carries the conventions a reader needs, verbatim from the schema
        for k, v in SCHEMA["x-conventions"].items():
            assert f.attrs[k] == v
        assert "n.x <= b" in f.attrs["convention_hpolys"] and "ascending powers" in f.attrs["convention_coeffs"]
    # a round trip through read_shard/write_shard_arrays writes them again
    data = read_shard(tmp_path / "s.h5")
    write_shard_arrays(tmp_path / "t.h5", ShardMeta.from_attrs(data["attrs"]), {k: data[k] for k in ("tiles", "samples", "rejects")})
    with h5py.File(tmp_path / "t.h5", "r") as f:
        assert f["samples/hpolys"].attrs["description"] == props["/samples/hpolys"]["description"]


def test_samples_tile_description_is_its_own() -> None:
    props = SCHEMA["properties"]["datasets"]["properties"]
    assert props["/samples/tile"]["description"] != props["/rejects/tile"]["description"]
    assert "-1" not in props["/samples/tile"]["description"]  # a sample always has a tile


@pytest.mark.parametrize("value", ["2", "2.0", "4"])
def test_label_settings_are_root_attributes_with_stable_types(tmp_path: Path, value: str) -> None:
    wf = load_workflow(REPO / "workflows" / "demo.yaml", [f"label.v_max={value}", "label.n_res=12"])
    assert type(wf.label.v_max) is float
    plan = dataclasses.replace(plan_build(wf, tmp_path / "none")[0], keys={"labels": "k"})
    meta = shard_meta(wf, plan)
    _, tiles, samples, rejects = make_records(2, n_tiles=1, per_tile=2)
    write_shard(tmp_path / "s.h5", meta, tiles, samples, rejects)
    with h5py.File(tmp_path / "s.h5", "r") as f:
        for fld in dataclasses.fields(LabelConfig):  # every label setting, under its own name
            assert fld.name in f.attrs, fld.name
            v = f.attrs[fld.name]
            want = {"float": np.floating, "int": np.integer, "str": str}[fld.type]
            assert isinstance(v, want), (fld.name, type(v))
        assert f.attrs["v_max"] == float(value) and f.attrs["n_res"] == 12 and f.attrs["order"] == "jerk"
    back = ShardMeta.from_attrs(read_shard(tmp_path / "s.h5")["attrs"])
    assert back == meta
    # `--set label.v_max=2` and `=2.0` are the same setting: the same key, so no needless relabel
    a = load_workflow(REPO / "workflows" / "demo.yaml", ["label.v_max=2"])
    b = load_workflow(REPO / "workflows" / "demo.yaml", ["label.v_max=2.0"])
    assert stage_keys(a, a.sources[0], "h", (0,)) == stage_keys(b, b.sources[0], "h", (0,))


def test_a_shard_root_says_what_it_is_what_made_it_and_from_what(tmp_path: Path) -> None:
    """A shard explained its arrays but not itself: now its root carries a one-line description, the generator
    and its version, the source's file name and sha256, and every setting that shaped it (not only label's)."""
    import hashlib

    import make_fixtures
    from allocgen import __version__
    from allocgen.pipeline.workflow import workflow_from_dict
    from allocgen.storage.validate import validate_shard

    make_fixtures.write_m3ed_like_pcd(str(tmp_path / "scan.pcd"), n_points=5000)
    wf = workflow_from_dict({"name": "p", "seed": 3, "sources": [{"kind": "pcd", "name": "scan", "path": str(tmp_path / "scan.pcd"),
                                                                 "n_tiles": 2, "environment": "forest"}],
                             "tile": {"min_points": 100}, "queries": {"per_tile": 7}, "corridor": {"max_faces": 40},
                             "path": {"max_iterations": 1234}})
    plan = plan_build(wf, tmp_path / "none")[0]
    _, tiles, samples, rejects = make_records(2, n_tiles=1, per_tile=2, F_max=40)
    write_shard(tmp_path / "s.h5", shard_meta(wf, plan), tiles, samples, rejects)
    assert validate_shard(tmp_path / "s.h5") == []
    with h5py.File(tmp_path / "s.h5", "r") as f:
        a = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    assert "\n" not in a["description"] and "scan" in a["description"] and a["description"].startswith("allocgen shard")
    assert (a["generator"], a["generator_version"]) == ("allocgen", __version__)
    assert a["source_file"] == "scan.pcd"
    assert a["source_checksum"] == hashlib.sha256((tmp_path / "scan.pcd").read_bytes()).hexdigest()
    settings = json.loads(a["settings"])
    assert set(settings) == {"seed", "tile", "queries", "path", "corridor", "label"}
    assert (settings["seed"], settings["tile"]["min_points"], settings["queries"]["per_tile"]) == (3, 100, 7)
    assert (settings["path"]["max_iterations"], settings["corridor"]["max_faces"]) == (1234, 40)
    assert json.loads(a["source_settings"])["environment"] == "forest"
    props = SCHEMA["properties"]["attributes"]["properties"]
    assert all(k in props and props[k]["description"] for k in
               ("description", "generator", "generator_version", "source_file", "source_checksum", "settings"))

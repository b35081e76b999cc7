"""Shards explain themselves: `description` and `units` on every dataset (from schemas/shard.schema.json),
the layout conventions and every label setting on the root, with stable types."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline.config import LabelConfig
from pipeline.keys import stage_keys
from pipeline.worker import _shard_meta
from pipeline.workflow import load_workflow
from storage.shard import ShardMeta, read_shard, write_shard, write_shard_arrays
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
    meta = _shard_meta(wf, "sim-0000", {"labels": "k"})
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

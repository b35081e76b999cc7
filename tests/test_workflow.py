"""Workflow loading: schema checks with file lines, --set overrides, defaults equal to the paper's."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from allocgen.pipeline.config import CorridorConfig, LabelConfig, QueryConfig, TileConfig
from allocgen.pipeline.workflow import SECTIONS, ConfigError, load_workflow, workflow_from_dict, workflow_schema, workflow_to_dict

REPO = Path(__file__).resolve().parent.parent

MINIMAL = """\
name: t
seed: 1
sources:
  - kind: random
    n_tiles: 2
label:
  v_max: 3
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "wf.yaml"
    p.write_text(text)
    return p


def test_paper_defaults():
    assert TileConfig().size == (12.5, 12.5, 5.0)
    assert QueryConfig().per_tile == 100
    assert CorridorConfig().max_faces == 50 and CorridorConfig().max_segments == 5
    lab = LabelConfig()
    assert (lab.v_max, lab.a_max, lab.j_max, lab.w_t, lab.n_res, lab.kappa) == (4.0, 6.0, 8.0, 17.5, 20, 3)


def test_schema_defaults_match_records():
    """The schema documents the same defaults as the records the stages use."""
    props = workflow_schema()["properties"]
    for key, cls in SECTIONS.items():
        schema_fields = props[key]["properties"]
        record_fields = {f.name: f.default for f in dataclasses.fields(cls)}
        assert set(schema_fields) == set(record_fields), key
        for name, spec in schema_fields.items():
            default = record_fields[name]
            expected = list(default) if isinstance(default, tuple) else default
            assert spec.get("default") == expected, f"{key}.{name}"


def test_load_and_override(tmp_path):
    wf = load_workflow(write(tmp_path, MINIMAL), ["label.order=snap", "sources.0.n_tiles=5", "queries.per_tile=7"])
    assert wf.label.v_max == 3 and wf.label.kappa == 4
    assert wf.sources[0].n_tiles == 5 and wf.sources[0].name == "random"
    assert wf.queries.per_tile == 7
    assert wf.tile.size == (12.5, 12.5, 5.0)


def test_round_trip_through_dict(tmp_path):
    wf = load_workflow(write(tmp_path, MINIMAL))
    again = workflow_from_dict(workflow_to_dict(wf), base_dir=wf.base_dir)
    assert again == wf


@pytest.mark.parametrize(
    "text, overrides, expected",
    [
        (MINIMAL.replace("v_max: 3", "v_max: -1"), [], r"wf.yaml:7: label.v_max: -1 is less than or equal to the minimum of 0"),
        (MINIMAL.replace("v_max: 3", "vmax: 3"), [], r"wf.yaml:7: label.vmax: unknown key; did you mean label.v_max\?"),
        (MINIMAL.replace("n_tiles: 2", "n_tiles: two"), [], r"wf.yaml:5: sources.0.n_tiles: 'two' is not of type 'integer'"),
        (MINIMAL.replace("seed: 1", "seed: .nan"), [], r"wf.yaml:2: seed: NaN and infinity are not allowed"),
        (MINIMAL, ["label.order=fast"], r"label.order: 'fast' is not one of \['jerk', 'snap'\]"),
        (MINIMAL, ["sources.3.n_tiles=1"], r"--set sources.3.n_tiles: no item 3 in sources \(items 0..0\)"),
        (MINIMAL, ["novalue"], r"--set novalue: expected dotted.key=value"),
        (MINIMAL.replace("kind: random", "kind: pcd"), [], r"sources.0: 'path' is a required property"),
        ("name: t\nseed: 1\nsources: []\n", [], r"wf.yaml:3: sources: \[\] should be non-empty"),
        ("name: t\nseed: !!python/object/apply:os.system ['true']\nsources: []\n", [], r"wf.yaml:2: invalid YAML"),
        ("name: [unclosed\n", [], r"wf.yaml:2: invalid YAML"),
        ("", [], r"wf.yaml: the workflow file is empty"),
        ("- a\n- b\n", [], r"expected a mapping"),
    ],
)
def test_errors_name_file_line_and_key(tmp_path, text, overrides, expected):
    with pytest.raises(ConfigError, match=expected) as info:
        load_workflow(write(tmp_path, text), overrides)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    "overrides, expected",
    [
        # the key is named by the command line that wrote it (the file's line 6 is `label:`), with the nearest key
        (["label.vmax=2"], r"^--set label.vmax=2: label.vmax: unknown key; did you mean label.v_max\?$"),
        (["lable.v_max=2"], r"^--set lable.v_max=2: lable: unknown key; did you mean label\?$"),
        (["label.v_max=-1"], r"^--set label.v_max=-1: label.v_max: -1 is less than or equal to the minimum of 0$"),
        (["label={v_max: -1}"], r"^--set label=\{v_max: -1\}: label.v_max: -1 is less than or equal"),
        (["sources.0.n_tiles=0"], r"^--set sources.0.n_tiles=0: sources.0.n_tiles: 0 is less than the minimum of 1$"),
        (["label.w_t=2", "label.wt=1"], r"^--set label.wt=1: label.wt: unknown key; did you mean label.w_t\?$"),
        (["queries.margin=7"], r"^--set queries.margin=7: queries.margin: 7 m leaves no room"),
        (["label.zzz=1"], r"^--set label.zzz=1: label.zzz: unknown key \(known: a_max, j_max, "),
    ],
)
def test_set_errors_name_the_command_line_and_the_nearest_key(tmp_path, overrides, expected):
    """`--set label.vmax=2` was reported at the workflow file's line of `label:` as "unknown key 'vmax'"."""
    with pytest.raises(ConfigError, match=expected):
        load_workflow(write(tmp_path, MINIMAL), overrides)


def test_set_list_items_by_index(tmp_path):
    wf = load_workflow(write(tmp_path, MINIMAL), ["sources.0.n_tiles=5", "sources.0.environment=forest"])
    assert wf.sources[0].n_tiles == 5 and wf.sources[0].environment == "forest"


def test_duplicate_source_names(tmp_path):
    text = "name: t\nseed: 1\nsources:\n  - kind: random\n  - kind: random\n"
    with pytest.raises(ConfigError, match=r"wf.yaml:5: sources.1.name: duplicate source name 'random'"):
        load_workflow(write(tmp_path, text))


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such workflow file"):
        load_workflow(tmp_path / "nope.yaml")


@pytest.mark.parametrize("name", sorted(p.name for p in (REPO / "workflows").glob("*.yaml")))
def test_shipped_workflows_are_valid(name):
    wf = load_workflow(REPO / "workflows" / name)
    assert wf.sources


@pytest.mark.parametrize(
    "options, expected",
    [
        ("{pilars: [1, 2]}", r"wf.yaml:\d+: sources.0.options.pilars: unknown key; did you mean sources.0.options.pillars\?"),
        ("{density: -3}", r"sources.0.options.density: -3 is less than or equal to the minimum of 0"),
        ("{pillars: [1]}", r"sources.0.options.pillars: \[1\] is too short"),
    ],
)
def test_source_options_are_checked_per_kind(tmp_path, options, expected):
    text = MINIMAL.replace("    n_tiles: 2", f"    n_tiles: 2\n    options: {options}")
    with pytest.raises(ConfigError, match=expected):
        load_workflow(write(tmp_path, text))


def test_source_option_defaults_match_the_modules():
    from allocgen.pipeline.sources.random_maps import DEFAULTS

    schema = workflow_schema()["$defs"]["options_random"]["properties"]
    assert {k: v["default"] for k, v in schema.items()} == DEFAULTS


@pytest.mark.parametrize(
    "overrides, expected",
    [
        (["queries.margin=7"], r"queries.margin: 7 m leaves no room in a tile of size \(12.5, 12.5, 5.0\)"),
        (["queries.min_distance=40"], r"queries.min_distance: 40 m cannot fit in a tile"),
    ],
)
def test_cross_field_constraints(tmp_path, overrides, expected):
    with pytest.raises(ConfigError, match=expected):
        load_workflow(write(tmp_path, MINIMAL), overrides)


# ----------------------------------------------------------------------------- hostile YAML, through the real CLI

def _bomb(levels: int) -> str:
    """A "billion laughs": each level lists the previous one 9 times (9**levels values once expanded)."""
    lines = ['l0: &l0 ["x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]")
    return "name: t\nseed: 1\nsources: [{kind: random}]\n" + "\n".join(lines) + "\n"


HOSTILE = {
    "alias-bomb": (_bomb(9), "alias bomb"),
    "recursive-alias": ("name: t\nseed: 1\nsources: &a [*a]\n", "recursive YAML alias"),
    "deep-nesting": ("name: t\nseed: 1\nsources: " + "[" * 3000 + "]" * 3000 + "\n", "nested too deeply"),
    "deep-but-parsable": ("name: t\nseed: 1\nsources: " + "[" * 100 + "]" * 100 + "\n", "nested deeper than 64"),
}


def _cli(*argv: str) -> tuple[int, str]:
    import contextlib
    import io

    from allocgen.pipeline.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(list(argv))
    return rc, err.getvalue()


@pytest.mark.e2e
@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_yaml_is_one_line_exit_2(tmp_path, name):
    """A 9-level alias bomb made `plan` hang with RSS growing; recursion and deep nesting gave RecursionError, exit 1."""
    import time

    text, phrase = HOSTILE[name]
    path = write(tmp_path, text)
    t0 = time.monotonic()
    rc, err = _cli("plan", str(path), "--out", str(tmp_path / "d"))
    assert time.monotonic() - t0 < 20
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and str(path) in lines[0] and phrase in lines[0], err
    assert not (tmp_path / "d").exists()


@pytest.mark.e2e
@pytest.mark.parametrize("value,phrase", [("&a [*a]", "recursive YAML alias"), ("[" * 3000 + "]" * 3000, "nested too deeply")])
def test_hostile_set_value_is_one_line_exit_2(tmp_path, value, phrase):
    rc, err = _cli("plan", str(write(tmp_path, MINIMAL)), "--set", f"label.w_t={value}")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "--set label.w_t" in lines[0] and phrase in lines[0], err


def test_aliases_of_normal_size_still_work(tmp_path):
    wf = load_workflow(write(tmp_path, "name: t\nseed: 1\nsources: [{kind: random, options: &o {noise_std: 0.05}},"
                                       " {kind: random, name: b, options: *o}]\n"))
    assert wf.sources[0].options == wf.sources[1].options == {"noise_std": 0.05}


@pytest.mark.parametrize("stem,name", [("wald ü (2)", "wald_u_2"), ("Straße-Nord.v2", "Stra_e-Nord.v2"),
                                       ("forest_global", "forest_global")])
def test_unnamed_source_gets_a_valid_name_from_its_file(tmp_path, stem, name):
    """"wald ü (2).pcd" without `name:` failed every shard at worker time (invalid shard id), blaming a random shard."""
    import re

    (tmp_path / f"{stem}.pcd").write_bytes(b"")
    wf = load_workflow(write(tmp_path, f"name: t\nseed: 1\nsources:\n  - kind: pcd\n    path: \"{stem}.pcd\"\n"))
    assert wf.sources[0].name == name
    assert re.match(r"^[A-Za-z0-9_.-]+$", f"{name}-0000")


@pytest.mark.e2e
def test_unnamed_source_without_a_usable_stem_is_refused(tmp_path):
    path = write(tmp_path, "name: t\nseed: 1\nsources:\n  - kind: random\n  - kind: pcd\n    path: \"(((.pcd\"\n")
    rc, err = _cli("plan", str(path))
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "sources.1" in lines[0] and "(((" in lines[0] and str(path) in lines[0], err

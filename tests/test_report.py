"""`allocgen report` and `allocgen show` on a small real dataset (2 random tiles x 4 queries, built once)."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from html.parser import HTMLParser
from pathlib import Path

import h5py
import matplotlib.image as mpimg
import numpy as np
import pytest

from allocgen.pipeline.cli import main
from allocgen.pipeline.report import FIGURES, evaluate_trajectory, load_sample, polytope_mesh
from allocgen.storage.dataset import ShardDataset, split_by_tile
from allocgen.storage.manifest import Manifest
from allocgen.storage.shard import read_shard
from allocgen.storage.summary import open_dataset
from helpers import build_dataset, one_line_error, random_workflow

pytestmark = pytest.mark.e2e
# max_segments 2 makes the corridor stage reject some queries, so reject counting is exercised
WORKFLOW = random_workflow("tiny", seed=3, n_tiles=2, per_tile=4, corridor={"max_segments": 2})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_dataset(tmp_path_factory.mktemp("report"), WORKFLOW)


@pytest.fixture(scope="module")
def report(dataset: Path) -> tuple[Path, dict]:
    out = dataset.parent / "rep"
    assert main(["report", str(dataset), "--out", str(out), "--quiet"]) == 0
    return out, json.loads((out / "report.json").read_text())


def _shards(dataset: Path) -> list[dict]:
    return [read_shard(dataset / e["path"]) for e in Manifest.load(dataset).shards]


def _assert_not_blank(png: Path) -> None:
    img = mpimg.imread(png)[..., :3]
    assert img.std() > 0.05, f"{png.name}: nearly uniform (std {img.std():.3f})"
    colours = np.unique((img.reshape(-1, 3) * 255).astype(np.uint8), axis=0)
    assert len(colours) > 50, f"{png.name}: only {len(colours)} distinct colours"


def test_report_has_every_figure_and_they_are_not_blank(report: tuple[Path, dict]) -> None:
    out, rep = report
    assert (out / "index.html").is_file() and (out / "report.json").is_file()
    assert set(rep["figures"]) == set(FIGURES)
    for name in FIGURES:
        _assert_not_blank(out / name)


class _Refs(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.refs += [v for k, v in attrs if k in ("src", "href") and v is not None]


def test_html_refers_only_to_local_files(report: tuple[Path, dict]) -> None:
    out, _ = report
    text = (out / "index.html").read_text()
    p = _Refs()
    p.feed(text)
    assert set(FIGURES) <= set(p.refs), "every figure is on the page"
    for ref in p.refs:
        assert not ref.startswith(("http:", "https:", "//", "/", "\\")) and ":" not in ref, ref
        assert (out / ref).is_file(), f"{ref}: referenced but missing"
    assert "://" not in text and "@import" not in text and "url(" not in text


def test_json_numbers_agree_with_the_data(dataset: Path, report: tuple[Path, dict]) -> None:
    _, rep = report
    shards = _shards(dataset)
    s = {k: np.concatenate([d["samples"][k] for d in shards]) for k in ("n_segments", "qp_feasible", "total_time")}
    N = len(s["n_segments"])
    assert N > 0
    assert rep["dataset"]["n_samples"] == Manifest.load(dataset).n_samples == N
    assert rep["validation"]["valid"] is True

    by_stage = Counter(str(x) for d in shards for x in d["rejects"]["stage"])
    # by code: a reason carries its measured values after the code ("too_many_segments: 3 polytopes > ...")
    by_reason = Counter((str(a), str(b).split(":", 1)[0]) for d in shards
                        for a, b in zip(d["rejects"]["stage"], d["rejects"]["reason"]))
    assert sum(by_stage.values()) > 0, "the workflow is meant to produce rejects"
    assert rep["rejects_by_stage"] == dict(by_stage)
    assert {(st, r): n for st, rs in rep["rejects"].items() for r, n in rs.items()} == dict(by_reason)
    tile_rejects = by_stage.get("tiles", 0)
    assert rep["dataset"]["n_rejected_tiles"] == tile_rejects
    assert rep["dataset"]["n_rejected_queries"] == sum(by_stage.values()) - tile_rejects

    assert rep["qp_feasible"]["rate"] == pytest.approx(float(s["qp_feasible"].mean()))
    assert rep["qp_feasible"]["n_feasible"] == int(s["qp_feasible"].sum())

    h = rep["histograms"]
    for name in ("n_segments", "total_time", "control_effort", "objective"):
        assert sum(h[name]["counts"]) + h[name]["non_finite"] == N == h[name]["n"], name
    n_poly = int(s["n_segments"].sum())
    assert sum(h["n_faces"]["counts"]) == n_poly == sum(h["ref_times"]["counts"])
    seg_hist = dict(zip((np.asarray(h["n_segments"]["edges"][:-1]) + 0.5).astype(int).tolist(), h["n_segments"]["counts"]))
    assert {k: v for k, v in seg_hist.items() if v} == dict(Counter(s["n_segments"].tolist()))
    assert h["total_time"]["mean"] == pytest.approx(float(s["total_time"].mean()), rel=1e-6)

    ds = ShardDataset(dataset)
    parts = split_by_tile(ds, allow_empty=True)
    env = np.array(ds.tile_environments, dtype=object)
    for name, part in zip(("train", "val", "test"), parts):
        want = Counter(env[part.sample_tiles()].tolist())
        got = {e: c[name] for e, c in rep["samples_by_environment_split"].items() if c[name]}
        assert got == dict(want), name
    assert sum(sum(c.values()) for c in rep["samples_by_environment_split"].values()) == N

    attrs = shards[0]["attrs"]
    for k in ("M_max", "F_max", "kappa", "v_max", "a_max", "j_max", "w_t", "schema_version"):
        assert rep["parameters"][k] == attrs[k], k
    assert rep["parameters"]["tile_size"] == list(attrs["tile_size"])
    manifest = Manifest.load(dataset)
    assert rep["stage_keys"] == {e["id"]: e["keys"] for e in manifest.shards}
    total = {st: sum(e["seconds"][st] for e in manifest.shards) for st in manifest.shards[0]["seconds"]}
    assert rep["stage_time"]["total_seconds"] == pytest.approx(total)
    assert rep["stage_time"]["ms_per_sample"]["labels"] == pytest.approx(1000 * total["labels"] / N)


def test_invalid_dataset_is_reported_with_a_warning(dataset: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad, ignore=shutil.ignore_patterns("report"))
    m = json.loads((bad / "manifest.json").read_text())
    m["shards"][0]["sha256"] = "0" * 64
    (bad / "manifest.json").write_text(json.dumps(m))
    assert main(["report", str(bad), "--quiet"]) == 0
    rep = json.loads((bad / "report" / "report.json").read_text())
    assert rep["validation"]["valid"] is False and rep["validation"]["n_problems"] >= 1
    text = (bad / "report" / "index.html").read_text()
    assert text.index("FAILS validation") < text.index("<h2>")


def test_missing_or_invalid_folder_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Not a dataset (no folder, no manifest.json): 2; a manifest.json that cannot be used is data: 1."""
    assert main(["report", str(tmp_path / "nope")]) == 2
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "manifest.json").write_text("{not json")
    assert main(["show", str(tmp_path / "junk"), "--sample", "a:0"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("allocgen ") for line in err)
    assert "Traceback" not in "".join(err)
    assert not (tmp_path / "empty" / "report").exists()


def test_show_writes_a_picture(dataset: Path, tmp_path: Path) -> None:
    sid = Manifest.load(dataset).shards[0]["id"]
    png = tmp_path / "one.png"
    assert main(["show", str(dataset), "--sample", f"{sid}:0", "--out", str(png)]) == 0
    _assert_not_blank(png)


@pytest.mark.parametrize("spec", ["nosuch-shard:0", "SHARD:99", "SHARD:-1", "SHARD:x", "SHARD"])
def test_show_bad_sample_is_exit_2(dataset: Path, tmp_path: Path, spec: str, capsys: pytest.CaptureFixture[str]) -> None:
    sid = Manifest.load(dataset).shards[0]["id"]
    png = tmp_path / "x.png"
    assert main(["show", str(dataset), "--sample", spec.replace("SHARD", sid), "--out", str(png)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--sample" in err[0]
    assert not png.exists()


def test_trajectory_starts_at_start_and_ends_at_goal(dataset: Path) -> None:
    listing = open_dataset(dataset)
    checked = 0
    for ref in listing.shards:
        for row in range(ref.n_samples):
            v = load_sample(listing, ref, row)
            tr = evaluate_trajectory(v["coeffs"], v["ref_times"], steps=20)
            M = len(v["ref_times"])
            assert len(tr["t"]) == 20 * M + 1 and np.all(np.diff(tr["t"]) > 0)
            assert tr["t"][-1] == pytest.approx(v["ref_times"].sum())
            np.testing.assert_allclose(tr["pos"][0], v["start"], atol=2e-3)
            np.testing.assert_allclose(tr["pos"][-1], v["goal"], atol=2e-3)
            np.testing.assert_allclose(tr["vel"][0], v["start_state"][:, 1], atol=2e-3)
            np.testing.assert_allclose(tr["vel"][-1], v["goal_state"][:, 1], atol=2e-3)
            assert np.max(np.abs(tr["vel"])) <= v["v_max"] * 1.01
            checked += 1
    assert checked == Manifest.load(dataset).n_samples


def test_evaluate_trajectory_on_known_polynomials() -> None:
    # piece 0 on [0,1]: x = t^2; piece 1 on [0,2]: x = 1 + 2t + t^3 (y, z zero); degree 5 storage
    c = np.zeros((2, 3, 6))
    c[0, 0, 2] = 1.0
    c[1, 0, [0, 1, 3]] = [1.0, 2.0, 1.0]
    tr = evaluate_trajectory(c, np.array([1.0, 2.0]), steps=4)
    t = tr["t"]
    np.testing.assert_allclose(t, [0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0])
    u = t[5:] - 1.0
    np.testing.assert_allclose(tr["pos"][:5, 0], t[:5] ** 2)
    np.testing.assert_allclose(tr["pos"][5:, 0], 1 + 2 * u + u**3)
    np.testing.assert_allclose(tr["vel"][5:, 0], 2 + 3 * u**2)
    np.testing.assert_allclose(tr["acc"][:5, 0], 2.0)
    np.testing.assert_allclose(tr["jerk"][5:, 0], 6.0)
    np.testing.assert_allclose(tr["jerk"][:5, 0], 0.0)
    assert np.all(tr["pos"][:, 1:] == 0)
    np.testing.assert_allclose(tr["boundaries"], [1.0])


def test_polytope_mesh_of_a_box() -> None:
    from scipy.spatial import ConvexHull

    n = np.vstack([np.eye(3), -np.eye(3)])
    h = np.hstack([n, np.array([[1.0], [2.0], [0.5], [1.0], [0.0], [0.5]])])  # [-1,1] x [0,2] x [-0.5,0.5]
    verts, tris = polytope_mesh(h)
    assert len(verts) == 8 and len(tris) == 12
    np.testing.assert_allclose(verts.min(axis=0), [-1, 0, -0.5], atol=1e-9)
    np.testing.assert_allclose(verts.max(axis=0), [1, 2, 0.5], atol=1e-9)
    assert ConvexHull(verts).volume == pytest.approx(4.0)
    # unbounded (a half-space) is clipped to the box given; an empty set gives None
    verts, _ = polytope_mesh(h[:1], box=np.array([4.0, 4.0, 4.0]))
    np.testing.assert_allclose(verts.max(axis=0), [1, 2, 2], atol=1e-9)
    assert polytope_mesh(np.array([[1.0, 0, 0, -1.0], [-1.0, 0, 0, -1.0]]), box=np.ones(3)) is None


def test_missing_shard_still_reported_and_show_says_so(dataset: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "gone"
    shutil.copytree(dataset, bad, ignore=shutil.ignore_patterns("report"))
    first = Manifest.load(bad).shards[0]
    (bad / first["path"]).unlink()
    out = tmp_path / "r"
    assert main(["report", str(bad), "--out", str(out), "--quiet"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["validation"]["valid"] is False and len(rep["validation"]["unreadable_shards"]) == 1
    assert rep["dataset"]["n_samples_read"] == rep["dataset"]["n_samples"] - first["n_samples"]
    assert rep["split"]["error"] is not None  # the split needs every shard; the page says why
    for name in FIGURES:
        assert (out / name).is_file()
    capsys.readouterr()
    assert main(["show", str(bad), "--sample", f"{first['id']}:0", "--out", str(tmp_path / "x.png")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing" in err[0]


def test_rerun_replaces_the_report_folder(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "r"
    assert main(["report", str(dataset), "--out", str(out), "--quiet"]) == 0
    (out / "stale.png").write_bytes(b"x")
    assert main(["report", str(dataset), "--out", str(out), "--quiet"]) == 0
    assert not (out / "stale.png").exists() and (out / "index.html").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["r"], "no temporary folders left behind"


def test_report_never_replaces_a_folder_that_is_not_a_report(dataset: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """The report replaces its folder whole: `--out` at a user's own folder, the dataset, a parent of it or its
    shards deleted them. Now each is refused (exit 2, one line) and left as it was."""
    mine = tmp_path / "mydocs"
    mine.mkdir()
    (mine / "thesis.tex").write_text("mine")
    before = sorted(p.name for p in dataset.rglob("*"))
    for out in (mine, dataset, dataset.parent, dataset / "shards"):
        capsys.readouterr()
        assert main(["report", str(dataset), "--out", str(out)]) == 2, out
        one_line_error(capsys.readouterr().err, "--out")
    assert (mine / "thesis.tex").read_text() == "mine"
    assert sorted(p.name for p in dataset.rglob("*")) == before


def test_cli_module_usage_error_is_exit_2_without_traceback(tmp_path: Path) -> None:
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    r = subprocess.run([sys.executable, "-m", "allocgen.pipeline.cli", "report", str(tmp_path / "nope")], cwd=root,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == f"allocgen report: {tmp_path / 'nope'}: no such dataset folder"


def test_report_shows_each_environments_observed_fraction(dataset: Path, report: tuple[Path, dict]) -> None:
    out, rep = report
    want: dict[str, list[float]] = {}
    for e in Manifest.load(dataset).shards:
        with h5py.File(dataset / e["path"], "r") as f:
            for env, frac in zip(f["tiles/environment"].asstr()[()], f["tiles/observed_fraction"][()]):
                want.setdefault(str(env), []).append(float(frac))
    got = rep["observed_fraction_by_environment"]
    assert set(got) == set(want)
    for env, v in want.items():
        assert got[env]["tiles"] == len(v) and got[env]["min"] == pytest.approx(min(v))
    assert "<h2>Observed space</h2>" in (out / "index.html").read_text()


# ---------------------------------------------------------------------------------------------
# structure: the report reads through storage.summary and does not import the CLI


def test_report_reads_through_the_storage_api_and_not_the_cli() -> None:
    """report.py used to open HDF5 and parse manifest.json itself, import a private storage helper and
    import pipeline.cli (which imports report: a cycle)."""
    import ast

    src = (Path(__file__).resolve().parent.parent / "pipeline" / "report.py").read_text()
    imported: set[str] = set()
    names: set[str] = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Import):
            imported |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module or "")
            names |= {f"{node.module}.{a.name}" for a in node.names}
    assert "h5py" not in imported and "allocgen.pipeline.cli" not in imported, imported
    assert not [n for n in names if n.startswith("allocgen.storage") and n.rsplit(".", 1)[1].startswith("_")], names
    assert "allocgen.storage.summary" in imported
    assert "json.loads" not in src and "read_text" not in src and "manifest.json\"" not in src


# ---------------------------------------------------------------------------------------------
# what the report says


def test_rejects_are_rates_of_tried_queries_and_tiles_are_counted_as_tiles(dataset: Path,
                                                                           report: tuple[Path, dict]) -> None:
    _, rep = report
    d = rep["dataset"]
    n_tiles = sum(len(x["tiles"]["tile_id"]) for x in _shards(dataset))
    assert d["n_tried_queries"] == 4 * n_tiles, "every query of a kept tile is a sample or a rejected query"
    assert d["n_tried_queries"] == d["n_samples"] + d["n_rejected_queries"]
    for st, reasons in rep["rejects"].items():
        tried = d["n_tried_tiles"] if st == "tiles" else d["n_tried_queries"]
        for code, n in reasons.items():
            assert rep["reject_rates"][st][code] == pytest.approx(n / tried)
    env = rep["by_environment"]["sim"]
    assert env["tried_queries"] == d["n_tried_queries"] and env["samples"] == d["n_samples"]


def test_every_histogram_has_an_x_label_with_units_and_per_environment_counts(report: tuple[Path, dict]) -> None:
    _, rep = report
    h = rep["histograms"]
    assert {"observed_fraction", "corridor_volume", "path_length"} <= set(h)
    for name, x in h.items():
        assert x["xlabel"] and x["xlabel"] != name, name
        if x["counts"] and sum(x["counts"]):
            assert [sum(c) for c in zip(*x["by_environment"].values())] == x["counts"], name
    for name in ("total_time", "ref_times", "path_length", "control_effort", "corridor_volume"):
        assert "[" in h[name]["xlabel"] and h[name]["xlabel"].endswith("]"), (name, h[name]["xlabel"])
    assert "jerk" in h["control_effort"]["xlabel"] and "m²/s⁵" in h["control_effort"]["xlabel"]  # kappa 3
    v = h["corridor_volume"]
    assert v["n"] > 0 and v["min"] > 0 and v["max"] <= 5 * 12.5 * 12.5 * 5  # M_max polytopes inside the tile


def test_corridor_volume_of_known_boxes() -> None:
    from allocgen.pipeline.report import corridor_volume

    box = np.array([12.5, 12.5, 5.0])
    n = np.vstack([np.eye(3), -np.eye(3)])
    a = np.hstack([n, np.array([[1.0], [2.0], [0.5], [1.0], [0.0], [0.5]])])  # 2 x 2 x 1
    far = np.hstack([n, np.array([[9.0], [1.0], [1.0], [1.0], [1.0], [1.0]])])  # x in [-1, 9]: clipped at 6.25
    assert corridor_volume([a], box) == pytest.approx(4.0)
    assert corridor_volume([a, far], box) == pytest.approx(4.0 + 7.25 * 2 * 2)


def test_gallery_shows_samples_of_every_environment(dataset: Path, report: tuple[Path, dict]) -> None:
    from PIL import Image

    out, rep = report
    gal = rep["gallery"]
    assert set(gal) == set(rep["samples_by_environment"])
    listing = open_dataset(dataset)
    text = (out / "index.html").read_text()
    for items in gal.values():
        assert 1 <= len(items) <= 3 and len({x["sample"] for x in items}) == len(items)
        for x in items:
            png = out / x["file"]
            with Image.open(png) as im:
                assert im.size == (x["width"], x["height"]) and im.size[0] <= 400
            _assert_not_blank(png)
            sid, row = x["sample"].rsplit(":", 1)
            v = load_sample(listing, listing.shard(sid), int(row))
            assert f"M={len(v['ref_times'])}" in x["caption"]
            assert x["file"] in text and f"--sample {x['sample']}" in text


def test_empty_dataset_says_why_per_source(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Every tile rejected and one source unreadable: the report said "Split not available: None" and counted
    the rejected tiles as rejected queries."""
    wf = tmp_path / "empty.yaml"
    wf.write_text("name: empty\nseed: 3\nsources:\n  - kind: random\n    name: sim\n    n_tiles: 2\n"
                  f"  - kind: pcd\n    name: gone\n    path: {tmp_path / 'nowhere.pcd'}\n"
                  "tile:\n  min_points: 100000000\nqueries:\n  per_tile: 4\nshards:\n  tiles_per_shard: 1\n")
    ds = tmp_path / "ds"
    assert main(["build", str(wf), "--out", str(ds), "--workers", "1", "--quiet"]) == 1
    out = tmp_path / "rep"
    assert main(["report", str(ds), "--out", str(out), "--quiet"]) == 0
    rep = json.loads((out / "report.json").read_text())
    d = rep["dataset"]
    assert d["n_samples"] == 0 and d["n_rejected_tiles"] == 2 and d["n_tried_tiles"] == 2
    assert d["n_rejected_queries"] == 0 and d["n_tried_queries"] == 0
    assert set(d["why_empty"]) == {"sim", "gone"}
    assert "tiles:too_few_points x 2" in d["why_empty"]["sim"][0] and "min_points" in d["why_empty"]["sim"][0]
    assert "file not found" in d["why_empty"]["gone"][0]
    text = (out / "index.html").read_text()
    assert "0 samples" in text and "too_few_points" in text and "None" not in text
    for name in FIGURES:
        assert (out / name).is_file()
    capsys.readouterr()
    assert main(["show", str(ds)]) == 1  # no sample to show: a data problem
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no samples" in err[0]


# ---------------------------------------------------------------------------------------------
# show


def test_show_takes_a_global_index_in_reader_order_and_a_seeded_random_sample(dataset: Path, tmp_path: Path,
                                                                               capsys: pytest.CaptureFixture[str]) -> None:
    from allocgen.pipeline.report import resolve_sample

    listing = open_dataset(dataset)
    ds = ShardDataset(dataset)
    n = len(ds)
    for i in (0, n // 2, n - 1):
        ref, row = resolve_sample(str(i), listing)
        assert load_sample(listing, ref, row)["total_time"] == pytest.approx(float(ds[i]["total_time"]))
    def pick(seed: int) -> tuple[str, int]:
        ref, row = resolve_sample("random", listing, seed)
        return ref.id, row

    assert len({pick(seed) for seed in range(8)}) > 1 and pick(5) == pick(5)
    capsys.readouterr()
    png = tmp_path / "r.png"
    assert main(["show", str(dataset), "--sample", "random", "--seed", "5", "--out", str(png)]) == 0
    ref, row = resolve_sample("random", listing, 5)
    assert f"({ref.id}:{row})" in capsys.readouterr().out and png.is_file()
    assert main(["show", str(dataset), "--sample", str(n), "--out", str(png)]) == 2
    assert "out of range" in capsys.readouterr().err


def test_show_help_explains_the_sample_forms(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["show", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "SHARD_ID:ROW" in text and "random" in text and "--seed" in text and "index" in text


def test_show_picture_legend_goal_and_draw_order(dataset: Path) -> None:
    """The legend said |v|x, had no polytope colours, the goal was clipped at the axes, and the tile's points
    were drawn over the polytopes."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import PathCollection
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from allocgen.pipeline import figures

    listing = open_dataset(dataset)
    ref = next(r for r in listing.shards if r.n_samples)
    rows = range(ref.n_samples)
    view = max((load_sample(listing, ref, r) for r in rows), key=lambda v: len(v["ref_times"]))
    M = len(view["ref_times"])
    fig = figures.sample_figure(view)
    try:
        scene, *profiles = fig.axes[:1] + fig.axes[2:]
        labels = [t.get_text() for t in scene.get_legend().get_texts()]
        assert [x for x in labels if x.startswith("polytope")] == [f"polytope of segment {i}" for i in range(M)]
        polys = [c for c in scene.collections if isinstance(c, Poly3DCollection)]
        handles = [h for h in scene.get_legend().legend_handles if h.get_label().startswith("polytope")]
        for poly, h in zip(polys, handles):
            np.testing.assert_allclose(poly.get_facecolor()[0][:3], h.get_facecolor()[:3])
        assert not scene.computed_zorder
        points = next(c for c in scene.collections if isinstance(c, PathCollection))
        assert all(points.get_zorder() < p.get_zorder() for p in polys)
        goal = [c for c in scene.collections if isinstance(c, PathCollection)][-1]
        assert goal.get_clip_on() is False
        want = [[f"$|{s}_{a}|$" for a in "xyz"] for s in "vaj"]
        got = [[t.get_text() for t in ax.get_legend().get_texts()][:3] for ax in profiles]
        assert got == want
    finally:
        plt.close(fig)


# ---------------------------------------------------------------------------------------------
# the page in a real browser


def test_report_page_in_headless_chromium_loads_every_image_without_errors(report: tuple[Path, dict],
                                                                            tmp_path: Path) -> None:
    """Opened as a user opens it (file://, fresh profile, scrolled to the end): every image decodes
    (naturalWidth > 0) and the console shows no error. The same check on a copy with one figure deleted
    must see it, so the check itself can fail."""
    from tests import browser

    chromium, why = browser.install_chromium()
    if chromium is None:
        pytest.skip(why)
    out, rep = report
    page = browser.open_page(chromium, out / "index.html")
    assert page.title.startswith("allocgen report"), page.title
    n_gallery = sum(len(v) for v in rep["gallery"].values())
    assert len(page.images) == len(FIGURES) + n_gallery > len(FIGURES)
    broken = [i for i in page.images if not (i["complete"] and i["naturalWidth"] > 0 and i["naturalHeight"] > 0)]
    assert not broken, broken
    assert page.errors == []

    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    (bad / "rejects.png").unlink()
    page = browser.open_page(chromium, bad / "index.html")
    assert [i["src"] for i in page.images if i["naturalWidth"] == 0] == ["rejects.png"]
    assert any("rejects.png" in e for e in page.errors), page.errors


def test_piece_midpoints_are_inside_their_polytopes_and_give_the_lp_volume(dataset: Path) -> None:
    from allocgen.pipeline.report import corridor_volume, piece_midpoints

    listing = open_dataset(dataset)
    ref = next(r for r in listing.shards if r.n_samples)
    for row in range(min(ref.n_samples, 4)):
        v = load_sample(listing, ref, row)
        mid = piece_midpoints(v["coeffs"], v["ref_times"])
        tr = evaluate_trajectory(v["coeffs"], v["ref_times"], steps=2)
        np.testing.assert_allclose(mid, tr["pos"][1::2], atol=1e-9)  # steps=2: odd rows are the midpoints
        for h, x in zip(v["hpolys"], mid):
            assert np.all(h[:, :3] @ x <= h[:, 3] + 1e-3)
        assert corridor_volume(v["hpolys"], v["tile_size"], mid) == pytest.approx(
            corridor_volume(v["hpolys"], v["tile_size"]), rel=1e-9)

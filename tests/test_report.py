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

from helpers import build_dataset, random_workflow
from pipeline.cli import main
from pipeline.report import FIGURES, evaluate_trajectory, load_sample, polytope_mesh
from storage.dataset import ShardDataset, split_by_tile
from storage.manifest import Manifest
from storage.shard import read_shard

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
    by_reason = Counter((str(a), str(b)) for d in shards for a, b in zip(d["rejects"]["stage"], d["rejects"]["reason"]))
    assert sum(by_stage.values()) > 0, "the workflow is meant to produce rejects"
    assert rep["rejects_by_stage"] == dict(by_stage)
    assert {(st, r): n for st, rs in rep["rejects"].items() for r, n in rs.items()} == dict(by_reason)
    assert rep["dataset"]["n_rejects"] == sum(by_stage.values())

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
    assert main(["report", str(tmp_path / "nope")]) == 2
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "manifest.json").write_text("{not json")
    assert main(["show", str(tmp_path / "junk"), "--sample", "a:0"]) == 2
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
    manifest = json.loads((dataset / "manifest.json").read_text())
    checked = 0
    for e in manifest["shards"]:
        for row in range(e["n_samples"]):
            v = load_sample(dataset, manifest, e["id"], row)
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
    out.mkdir()
    (out / "stale.png").write_bytes(b"x")
    assert main(["report", str(dataset), "--out", str(out), "--quiet"]) == 0
    assert not (out / "stale.png").exists() and (out / "index.html").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["r"], "no temporary folders left behind"


def test_cli_module_usage_error_is_exit_2_without_traceback(tmp_path: Path) -> None:
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "report", str(tmp_path / "nope")], cwd=root,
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

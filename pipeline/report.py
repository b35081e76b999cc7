"""`allocgen report` (an offline HTML page + report.json of a dataset's numbers) and `allocgen show`
(a 3D view and the derivative profiles of one sample).

Numbers are gathered here from the manifest and the shards (read-only h5py, only the small per-sample
fields, so a paper-scale dataset never needs its polytopes in memory); pipeline.figures draws them.
"""

from __future__ import annotations

import argparse
import html
import json
import os
import shutil
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pipeline.cli import EXIT_OK, EXIT_PROBLEMS
from pipeline.records import STAGES
from pipeline.workflow import UsageError
from storage.shard import jsonable

SPLITS = ("train", "val", "test")  # storage.splits.split_by_tile default fractions (0.8, 0.1, 0.1)
PARAM_ATTRS = ("schema_version", "M_max", "F_max", "kappa", "v_max", "a_max", "j_max", "w_t", "tile_size")
SAMPLE_FIELDS = ("tile", "n_segments", "n_faces", "ref_times", "total_time", "control_effort", "objective",
                 "qp_feasible", "path_offsets")
HIST_TITLES = {
    "n_segments": "segments per sample",
    "n_faces": "faces per polytope",
    "total_time": "total time [s]",
    "control_effort": "control effort",
    "objective": "objective",
    "ref_times": "reference time per segment [s]",
}
FIGURES = {  # file -> caption
    "samples_by_split.png": "Samples per environment and split",
    "rejects.png": "Rejected queries by stage and reason",
    "histograms.png": "Distributions",
    "length_vs_time.png": "Path length against total time",
    "stage_time.png": "Time per stage",
}
N_BINS = 30
MAX_PROBLEM_LINES = 50  # validation lines copied into the report
SHOW_POINTS = 6000  # tile points drawn by `show`
SHOW_STEPS = 60  # trajectory evaluations per piece

class DataProblem(RuntimeError):
    """The dataset cannot serve the request (a listed shard is missing or unsafe): exit 1, one line."""


# ---------------------------------------------------------------------------------------------
# gathering


def _dataset_folder(arg: str) -> tuple[Path, dict[str, Any]]:
    """The dataset folder and its parsed manifest, or UsageError (one line) if it is not a dataset."""
    folder = Path(arg)
    if not folder.is_dir():
        raise UsageError(f"{folder}: no such dataset folder")
    mpath = folder / "manifest.json"
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"{mpath}: missing; not a dataset folder (build one with `allocgen build`)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UsageError(f"{mpath}: not valid JSON ({str(e).splitlines()[0]})") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("shards"), list):
        raise UsageError(f"{mpath}: no 'shards' list; not a dataset manifest")
    return folder, manifest


def _shard_path(folder: Path, entry: Any) -> tuple[Path | None, str | None]:
    from storage.paths import safe_shard_path

    if not isinstance(entry, dict) or not isinstance(entry.get("path"), str):
        return None, "entry without a path"
    p, why = safe_shard_path(folder, entry["path"])
    if p is not None and not p.is_file():
        return None, "file missing"
    return p, why


def _path_lengths(offsets: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Polyline length of every sample's front-end path (offsets (N+1), points (K,3))."""
    n = len(offsets) - 1
    if n <= 0:
        return np.zeros(0)
    step = np.linalg.norm(np.diff(points.astype(np.float64), axis=0), axis=1) if len(points) > 1 else np.zeros(0)
    cs = np.concatenate([[0.0], np.cumsum(step)])
    lo, hi = offsets[:-1], offsets[1:]
    out = np.zeros(n)
    ok = hi - lo >= 2
    out[ok] = cs[hi[ok] - 1] - cs[lo[ok]]
    return out


def _read_shard_numbers(path: Path) -> dict[str, Any]:
    """The small per-sample fields, the tiles' ids/environments and the rejects of one shard."""
    with h5py.File(path, "r") as f:
        s = f["samples"]
        out: dict[str, Any] = {k: s[k][()] for k in SAMPLE_FIELDS}
        out["path_length"] = _path_lengths(out.pop("path_offsets"), s["path_points"][()])
        out["attrs"] = {k: f.attrs[k] for k in f.attrs}
        out["tile_id"] = [str(x) for x in f["tiles/tile_id"].asstr()[()]]
        out["environment"] = [str(x) for x in f["tiles/environment"].asstr()[()]]
        # shards built before observed space was recorded: every tile counts as fully observed
        out["observed_fraction"] = (f["tiles/observed_fraction"][()].astype(np.float64) if "tiles/observed_fraction" in f
                                    else np.ones(len(out["tile_id"])))
        r = f["rejects"] if "rejects" in f else {}
        out["rejects"] = list(zip((str(x) for x in r["stage"].asstr()[()]), (str(x) for x in r["reason"].asstr()[()]))) \
            if "stage" in r else []
    return out


def histogram(values: np.ndarray, unit: str, integer: bool = False, lo: float | None = None,
              hi: float | None = None) -> dict[str, Any]:
    """Histogram of the finite values (integer bins when `integer`; log-spaced bins for positive data
    spanning more than two decades) with summary statistics; `non_finite` counts the rest."""
    v = np.asarray(values, np.float64).reshape(-1)
    fin = v[np.isfinite(v)]
    out: dict[str, Any] = {"unit": unit, "n": int(len(v)), "non_finite": int(len(v) - len(fin)), "log_bins": False}
    if len(fin) == 0:
        out.update(edges=[0.0, 1.0], counts=[0], min=None, max=None, mean=None, median=None, p5=None, p95=None)
        return out
    vmin, vmax = float(fin.min()), float(fin.max())
    if integer:
        a = int(np.floor(vmin if lo is None else min(lo, vmin)))
        b = int(np.ceil(vmax if hi is None else max(hi, vmax)))
        edges = np.arange(a, b + 2) - 0.5
    elif vmin > 0 and vmax / vmin > 100:
        edges = np.geomspace(vmin, vmax, N_BINS + 1)
        out["log_bins"] = True
    elif vmax > vmin:
        edges = np.linspace(vmin, vmax, N_BINS + 1)
    else:
        edges = np.array([vmin - 0.5, vmin + 0.5])
    counts, edges = np.histogram(fin, bins=edges)
    out.update(edges=edges.tolist(), counts=counts.tolist(), min=vmin, max=vmax, mean=float(fin.mean()),
               median=float(np.median(fin)), p5=float(np.percentile(fin, 5)), p95=float(np.percentile(fin, 95)))
    return out


def _splits(folder: Path) -> tuple[dict[str, dict[str, int]], str | None]:
    """Samples per environment and split (storage.splits.split_by_tile defaults), or (empty, why not).
    A split that would be empty on a small dataset is shown empty (training would refuse it)."""
    try:
        import warnings

        from storage.dataset import ShardDataset
        from storage.splits import split_by_tile

        ds = ShardDataset(folder)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the table shows which environment misses a split
            parts = split_by_tile(ds, allow_empty=True)
    except Exception as e:  # noqa: BLE001 - a damaged dataset still gets a report, saying why
        return {}, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    env = np.array(ds.tile_environments, dtype=object)
    out: dict[str, dict[str, int]] = {}
    for name, part in zip(SPLITS, parts):
        for e, n in Counter(env[part.sample_tiles()].tolist()).items():
            out.setdefault(str(e), {s: 0 for s in SPLITS})[name] = int(n)
    return out, None


def gather(folder: Path, manifest: dict[str, Any]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """report.json's numbers for a dataset, and the per-sample arrays the figures need."""
    from storage.validate import validate_dataset

    problems = validate_dataset(folder)
    entries = manifest["shards"]
    parts: list[dict[str, Any]] = []
    unread: list[str] = []
    shard_ids: list[str] = []
    for e in entries:
        p, why = _shard_path(folder, e)
        label = e.get("path", "?") if isinstance(e, dict) else "?"
        if p is None:
            unread.append(f"{label}: {why}")
            continue
        try:
            parts.append(_read_shard_numbers(p))
            shard_ids.append(str(e.get("id", label)))
        except Exception as ex:  # noqa: BLE001 - damaged shards are listed, the rest is reported
            unread.append(f"{label}: {type(ex).__name__}: {str(ex).splitlines()[0] if str(ex) else ''}")

    def cat(k: str) -> np.ndarray:
        return np.concatenate([p[k] for p in parts]) if parts else np.zeros(0)

    n_seg = cat("n_segments").astype(np.int64)
    M_max = max((int(p["attrs"]["M_max"]) for p in parts), default=0)
    F_max = max((int(p["attrs"]["F_max"]) for p in parts), default=0)
    masks = [np.arange(p["n_faces"].shape[1])[None, :] < p["n_segments"][:, None] for p in parts]  # used polytopes
    n_faces = np.concatenate([p["n_faces"][m] for p, m in zip(parts, masks)]) if parts else np.zeros(0)
    ref_times = np.concatenate([p["ref_times"][m] for p, m in zip(parts, masks)]) if parts else np.zeros(0)
    env = np.array([p["environment"][t] for p in parts for t in p["tile"]], dtype=object)
    qp = cat("qp_feasible").astype(bool)
    arrays = {"path_length": cat("path_length"), "total_time": cat("total_time").astype(np.float64), "environment": env}

    rejects: dict[str, dict[str, int]] = {}
    for p in parts:
        for st, reason in p["rejects"]:
            code = reason.split(":", 1)[0]  # "too_few_points: 28 points < min_points 500" groups as too_few_points
            rejects.setdefault(st, {}).setdefault(code, 0)
            rejects[st][code] += 1

    # stage time: what the build recorded per shard (manifest), per stored sample and per shard
    seconds: dict[str, list[float]] = {s: [] for s in STAGES}
    for e in entries:
        sec = e.get("seconds") if isinstance(e, dict) else None
        if isinstance(sec, dict):
            for s in STAGES:
                if isinstance(sec.get(s), (int, float)):
                    seconds[s].append(float(sec[s]))
    n_manifest = sum(int(e.get("n_samples", 0)) for e in entries if isinstance(e, dict))
    n_read = int(len(n_seg))
    total_s = {s: float(sum(v)) for s, v in seconds.items()}
    stage_time = {
        "shards_with_times": max((len(v) for v in seconds.values()), default=0),
        "total_seconds": total_s,
        "ms_per_sample": {s: (1000.0 * total_s[s] / n_manifest if n_manifest else 0.0) for s in STAGES},
        "seconds_per_shard_mean": {s: (float(np.mean(v)) if v else 0.0) for s, v in seconds.items()},
        "seconds_per_shard": seconds,
        "note": "build seconds per stage as recorded in the manifest, divided by stored samples (rejected "
                "queries cost time too) or per shard",
    }

    attr_values: dict[str, list[Any]] = {k: [] for k in PARAM_ATTRS}
    keys_by_shard: dict[str, dict[str, str]] = {}
    for sid, p in zip(shard_ids, parts):
        for k in PARAM_ATTRS:
            v = jsonable(p["attrs"].get(k))
            if v not in attr_values[k]:
                attr_values[k].append(v)
        try:
            keys_by_shard[sid] = json.loads(p["attrs"].get("keys", "{}"))
        except (TypeError, json.JSONDecodeError):
            keys_by_shard[sid] = {}
    parameters = {k: (v[0] if len(v) == 1 else v) for k, v in attr_values.items() if v}

    observed: dict[str, dict[str, float]] = {}
    tile_env = np.array([x for p in parts for x in p["environment"]], dtype=object)
    tile_obs = np.concatenate([p["observed_fraction"] for p in parts]) if parts else np.zeros(0)
    for en in sorted(set(tile_env.tolist())):
        v = tile_obs[tile_env == en]
        observed[str(en)] = {"tiles": int(len(v)), "mean": float(v.mean()), "min": float(v.min())}

    splits, split_error = _splits(folder)
    by_env = Counter(env.tolist())
    qp_by_env = {str(e): float(qp[env == e].mean()) for e in sorted(by_env)}
    length, ttime = arrays["path_length"], arrays["total_time"]
    ok = np.isfinite(length) & np.isfinite(ttime)
    varied = ok.sum() > 2 and np.std(length[ok]) > 0 and np.std(ttime[ok]) > 0
    corr = float(np.corrcoef(length[ok], ttime[ok])[0, 1]) if varied else None

    report = {
        "dataset": {
            "folder": str(folder.resolve()),
            "name": manifest.get("name"),
            "created": manifest.get("created"),
            "manifest_schema_version": manifest.get("schema_version"),
            "n_shards": len(entries),
            "n_samples": n_manifest,
            "n_samples_read": n_read,
            "n_rejects": int(sum(sum(r.values()) for r in rejects.values())),
            "failed_sources": jsonable(manifest.get("failed", [])),
        },
        "validation": {"valid": not problems, "n_problems": len(problems), "problems": problems[:MAX_PROBLEM_LINES],
                       "unreadable_shards": unread},
        "parameters": parameters,
        "stage_keys": keys_by_shard,
        "samples_by_environment": {str(k): int(v) for k, v in sorted(by_env.items())},
        "samples_by_environment_split": splits,
        "observed_fraction_by_environment": observed,
        "split": {"fractions": [0.8, 0.1, 0.1], "seed": 0, "names": list(SPLITS), "error": split_error},
        "rejects": rejects,
        "rejects_by_stage": {s: int(sum(r.values())) for s, r in rejects.items()},
        "qp_feasible": {"n": n_read, "n_feasible": int(qp.sum()), "rate": float(qp.mean()) if n_read else None,
                        "rate_by_environment": qp_by_env},
        "histograms": {
            "n_segments": histogram(n_seg, "sample", integer=True, lo=1, hi=M_max or None),
            "n_faces": histogram(n_faces, "polytope", integer=True, hi=F_max or None),
            "total_time": histogram(cat("total_time"), "sample"),
            "control_effort": histogram(cat("control_effort"), "sample"),
            "objective": histogram(cat("objective"), "sample"),
            "ref_times": histogram(ref_times, "segment"),
        },
        "path_length_vs_total_time": {"n": int(ok.sum()), "pearson_r": corr,
                                      "path_length": histogram(length, "sample"),
                                      "mean_speed": histogram(length[ok] / np.maximum(ttime[ok], 1e-12), "sample")},
        "stage_time": stage_time,
        "figures": dict(FIGURES),
    }
    return report, arrays


# ---------------------------------------------------------------------------------------------
# writing the report


CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,Helvetica,Arial,sans-serif;max-width:1200px;margin:1.5em auto;padding:0 1em;color:#222}
h1{margin-bottom:.2em}h2{border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:left;font-size:.92em}
th{background:#f3f3f3}code{font-size:.9em}img{max-width:100%;border:1px solid #eee}
.bad{background:#fde2e2;border:1px solid #e99;padding:.6em 1em;border-radius:4px}
.ok{background:#e4f6e4;border:1px solid #9c9;padding:.6em 1em;border-radius:4px}
.num{text-align:right;font-variant-numeric:tabular-nums}
"""


def _table(head: list[str], rows: list[list[Any]]) -> str:
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f'<td class="num">{v:.4g}</td>'
        if isinstance(v, int):
            return f'<td class="num">{v}</td>'
        return f"<td>{html.escape(str(v))}</td>"

    h = "".join(f"<th>{html.escape(x)}</th>" for x in head)
    return f"<table><tr>{h}</tr>" + "".join("<tr>" + "".join(cell(v) for v in r) + "</tr>" for r in rows) + "</table>"


def render_html(rep: dict[str, Any]) -> str:
    """The self-contained report page (inline CSS, figures by relative file name)."""
    d, v = rep["dataset"], rep["validation"]
    e = html.escape
    out = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>allocgen report: {e(str(d['name']))}</title>"
           f"<style>{CSS}</style></head><body>", f"<h1>Dataset report: {e(str(d['name']))}</h1>",
           f"<p><code>{e(d['folder'])}</code> &middot; created {e(str(d['created']))}</p>"]
    if v["valid"]:
        out.append("<p class='ok'>Validation: ok (<code>allocgen validate</code> finds no problem).</p>")
    else:
        lines = "".join(f"<li><code>{e(x)}</code></li>" for x in v["problems"])
        more = f"<p>... and {v['n_problems'] - len(v['problems'])} more.</p>" if v["n_problems"] > len(v["problems"]) else ""
        out.append(f"<div class='bad'><b>This dataset FAILS validation: {v['n_problems']} problem(s).</b> "
                   f"The numbers below cover the shards that could be read.<ul>{lines}</ul>{more}</div>")
    if v["unreadable_shards"]:
        out.append("<div class='bad'><b>Shards not read:</b><ul>"
                   + "".join(f"<li><code>{e(x)}</code></li>" for x in v["unreadable_shards"]) + "</ul></div>")
    if d["failed_sources"]:
        out.append("<div class='bad'><b>Failed sources (recorded by the build):</b><ul>"
                   + "".join(f"<li><code>{e(str(f.get('source')))}</code>: {e(str(f.get('error')))}</li>"
                             for f in d["failed_sources"] if isinstance(f, dict)) + "</ul></div>")
    qp = rep["qp_feasible"]
    rate = f"{qp['rate']:.1%}" if qp["rate"] is not None else "n/a"
    out.append("<h2>Summary</h2>" + _table(["", "value"], [
        ["shards", d["n_shards"]], ["samples (manifest)", d["n_samples"]], ["samples read", d["n_samples_read"]],
        ["rejected queries", d["n_rejects"]], ["qp_feasible", f"{rate} ({qp['n_feasible']} of {qp['n']})"],
        ["path length vs total time, Pearson r",
         "n/a" if rep["path_length_vs_total_time"]["pearson_r"] is None else rep["path_length_vs_total_time"]["pearson_r"]],
    ]))

    out.append("<h2>Samples per environment and split</h2>")
    sp = rep["samples_by_environment_split"]
    if sp:
        out.append(_table(["environment", *SPLITS, "total", "qp_feasible"],
                          [[env, *[c.get(s, 0) for s in SPLITS], sum(c.values()),
                            f"{qp['rate_by_environment'].get(env, float('nan')):.1%}"] for env, c in sorted(sp.items())]))
        out.append("<p>Split with <code>storage.splits.split_by_tile</code> (fractions 0.8/0.1/0.1 of the samples per "
                   "environment, overlapping tiles kept together, seed 0).</p>")
    else:
        out.append(f"<p class='bad'>Split not available: {e(str(rep['split']['error']))}</p>"
                   + _table(["environment", "samples"], [[k, n] for k, n in rep["samples_by_environment"].items()]))

    def fig(name: str) -> str:
        return f"<figure><img src='{e(name)}' alt='{e(FIGURES[name])}'><figcaption>{e(FIGURES[name])}</figcaption></figure>"

    out.append(fig("samples_by_split.png"))
    obs = rep.get("observed_fraction_by_environment") or {}
    if obs:
        out.append("<h2>Observed space</h2>" + _table(
            ["environment", "tiles", "observed fraction, mean", "min"],
            [[k, v["tiles"], f"{v['mean']:.1%}", f"{v['min']:.1%}"] for k, v in obs.items()]))
        out.append("<p>Fraction of each tile's collision grid a sensor observed (ray casting from the poses, or the "
                   "returns' footprint without poses); unobserved space is an obstacle for every sample.</p>")
    out.append("<h2>Rejects</h2>")
    stages = [*STAGES, *sorted(set(rep["rejects"]) - set(STAGES))]
    rows = [[st, r, n] for st in stages for r, n in sorted(rep["rejects"].get(st, {}).items())]
    out.append(_table(["stage", "reason", "queries"], rows) if rows else "<p>No rejected queries.</p>")
    out.append(fig("rejects.png"))
    out.append("<h2>Distributions</h2>")
    hrows = []
    for k, title in HIST_TITLES.items():
        h = rep["histograms"][k]
        stats = ("n/a" if h[s] is None else float(h[s]) for s in ("min", "p5", "median", "mean", "p95", "max"))
        hrows.append([title, h["n"], h["unit"], *stats])
    out.append(_table(["quantity", "n", "per", "min", "p5", "median", "mean", "p95", "max"], hrows))
    out.append(fig("histograms.png"))
    out.append("<h2>Path length against total time</h2>" + fig("length_vs_time.png"))
    st = rep["stage_time"]
    out.append("<h2>Time per stage</h2>" + _table(
        ["stage", "total s", "ms per stored sample", "mean s per shard"],
        [[s, st["total_seconds"][s], st["ms_per_sample"][s], st["seconds_per_shard_mean"][s]] for s in STAGES]))
    out.append(f"<p>{e(st['note'])}; {st['shards_with_times']} shard(s) carry times.</p>" + fig("stage_time.png"))

    out.append("<h2>Parameters</h2>")
    out.append(_table(["attribute", "value"], [[k, json.dumps(val)] for k, val in rep["parameters"].items()]))
    out.append("<h2>Stage keys</h2>")
    keys = rep["stage_keys"]
    out.append(_table(["shard", *STAGES], [[sid, *(k.get(s, "") for s in STAGES)] for sid, k in keys.items()]))
    out.append("<p>Numbers: <a href='report.json'>report.json</a>.</p></body></html>")
    return "\n".join(out)


def write_report(folder: Path, manifest: dict[str, Any], out: Path) -> dict[str, Any]:
    """Gather, draw and write index.html + report.json + figures into `out` (replaced as a whole)."""
    from pipeline import figures

    rep, arrays = gather(folder, manifest)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        splits = rep["samples_by_environment_split"]
        if not splits:  # no split available: one bar per environment
            splits = {k: {"all": n} for k, n in rep["samples_by_environment"].items()}
        names = list(SPLITS) if rep["samples_by_environment_split"] else ["all"]
        figures.samples_by_split(tmp / "samples_by_split.png", splits, names)
        figures.rejects_by_stage(tmp / "rejects.png", rep["rejects"])
        figures.histograms(tmp / "histograms.png", rep["histograms"], HIST_TITLES)
        figures.length_vs_time(tmp / "length_vs_time.png", arrays["path_length"], arrays["total_time"], arrays["environment"])
        figures.stage_time(tmp / "stage_time.png", rep["stage_time"]["ms_per_sample"], rep["stage_time"]["seconds_per_shard"])
        (tmp / "report.json").write_text(json.dumps(jsonable(rep), indent=1) + "\n", encoding="utf-8")
        (tmp / "index.html").write_text(render_html(rep), encoding="utf-8")
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        if out.exists():
            os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rep


def cmd_report(args: argparse.Namespace) -> int:
    """`allocgen report DIR [--out FOLDER]`: write FOLDER/index.html (default DIR/report), print its path.

    Exit 0 even for a dataset that fails validation (the page says so at the top); 2 for no dataset."""
    folder, manifest = _dataset_folder(args.dataset)
    out = Path(args.out) if args.out else folder / "report"
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: exists and is not a folder")
    rep = write_report(folder, manifest, out)
    v = rep["validation"]
    status = "valid" if v["valid"] else f"FAILS validation ({v['n_problems']} problem(s))"
    print(f"report: {out / 'index.html'}  ({rep['dataset']['n_samples']} samples, {status})")
    return EXIT_OK


# ---------------------------------------------------------------------------------------------
# one sample


def evaluate_trajectory(coeffs: np.ndarray, ref_times: np.ndarray, steps: int = SHOW_STEPS) -> dict[str, np.ndarray]:
    """Sample a piecewise polynomial (coeffs (M,3,D) ascending powers, piece i on [0, ref_times[i]]):
    global times t, pos/vel/acc/jerk (K,3) and the piece boundary times (M-1,). Each piece is sampled
    at `steps`+1 points including both ends, so the first row is the start and the last the goal."""
    coeffs = np.asarray(coeffs, np.float64)
    T = np.asarray(ref_times, np.float64)
    M, _, D = coeffs.shape
    ts, out = [], {k: [] for k in ("pos", "vel", "acc", "jerk")}
    t0 = 0.0
    for i in range(M):
        tau = np.linspace(0.0, T[i], steps + 1)
        if i > 0:
            tau = tau[1:]  # the shared boundary point is the previous piece's end
        c = coeffs[i]  # (3, D)
        for j, k in enumerate(("pos", "vel", "acc", "jerk")):
            cj = c.copy()
            for _ in range(j):  # j-th derivative of ascending-power coefficients
                cj = cj[:, 1:] * np.arange(1, cj.shape[1])[None, :]
            out[k].append(np.polynomial.polynomial.polyval(tau, cj.T).T if cj.shape[1] else np.zeros((len(tau), 3)))
        ts.append(t0 + tau)
        t0 += T[i]
    res = {k: np.concatenate(v) for k, v in out.items()}
    res["t"] = np.concatenate(ts)
    res["boundaries"] = np.cumsum(T)[:-1]
    return res


def polytope_mesh(h: np.ndarray, box: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices (V,3) and triangles (F,3) of {x : n.x <= b} (rows [n, b]), clipped to the box
    [-box/2, box/2] so unbounded input still draws; None if it is empty or flat."""
    from scipy.spatial import ConvexHull, HalfspaceIntersection
    from scipy.spatial import QhullError

    from pipeline.polytope import chebyshev_center

    h = np.asarray(h, np.float64)
    if box is not None:
        half = np.asarray(box, np.float64) / 2
        h = np.vstack([h, np.hstack([np.vstack([np.eye(3), -np.eye(3)]), np.r_[half, half][:, None]])])
    centre, radius = chebyshev_center(h)
    if not np.isfinite(radius) or radius <= 1e-6:
        return None
    try:
        hs = HalfspaceIntersection(np.hstack([h[:, :3], -h[:, 3:4]]), centre)
        verts = hs.intersections
        hull = ConvexHull(verts)
    except (QhullError, ValueError):
        return None
    return verts, hull.simplices


def _parse_sample(spec: str) -> tuple[str, int]:
    sid, sep, row = spec.rpartition(":")
    if not sep or not sid:
        raise UsageError(f"--sample {spec!r}: expected SHARD_ID:ROW, e.g. sim-0000:3")
    try:
        return sid, int(row)
    except ValueError:
        raise UsageError(f"--sample {spec!r}: ROW {row!r} is not an integer") from None


def load_sample(folder: Path, manifest: dict[str, Any], shard_id: str, row: int) -> dict[str, Any]:
    """What `show` draws for one sample (tile frame), or UsageError for an unknown shard / row."""
    entries = [e for e in manifest["shards"] if isinstance(e, dict)]
    entry = next((e for e in entries if e.get("id") == shard_id), None)
    if entry is None:
        ids = [str(e.get("id")) for e in entries]
        hint = ", ".join(ids[:5]) + (", ..." if len(ids) > 5 else "")
        raise UsageError(f"--sample: no shard {shard_id!r} in {folder / 'manifest.json'} (shards: {hint or 'none'})")
    p, why = _shard_path(folder, entry)
    if p is None:
        raise DataProblem(f"{entry.get('path')}: cannot read shard {shard_id!r}: {why} (run `allocgen validate`)")
    with h5py.File(p, "r") as f:
        s = f["samples"]
        n = int(s["tile"].shape[0])
        if not 0 <= row < n:
            raise UsageError(f"--sample {shard_id}:{row}: row out of range (shard has {n} sample(s): 0..{n - 1})")
        a = f.attrs
        M = int(s["n_segments"][row])
        nf = s["n_faces"][row]
        hp = s["hpolys"][row]
        off = s["path_offsets"][row : row + 2]
        tile = int(s["tile"][row])
        po = f["tiles/point_offsets"][tile : tile + 2]
        pts = f["tiles/points"][po[0] : po[1]].astype(np.float64)
        view = {
            "start": s["start"][row][:, 0].astype(np.float64), "goal": s["goal"][row][:, 0].astype(np.float64),
            "start_state": s["start"][row].astype(np.float64), "goal_state": s["goal"][row].astype(np.float64),
            "path": s["path_points"][off[0] : off[1]].astype(np.float64),
            "hpolys": [hp[i, : nf[i]].astype(np.float64) for i in range(M)],
            "coeffs": s["coeffs"][row, :M], "ref_times": s["ref_times"][row, :M].astype(np.float64),
            "tile_size": np.asarray(a["tile_size"], np.float64),
            "v_max": float(a["v_max"]), "a_max": float(a["a_max"]), "j_max": float(a["j_max"]),
            "qp_feasible": bool(s["qp_feasible"][row]), "total_time": float(s["total_time"][row]),
            "tile_id": str(f["tiles/tile_id"].asstr()[tile]), "environment": str(f["tiles/environment"].asstr()[tile]),
        }
    if len(pts) > SHOW_POINTS:
        pts = pts[np.sort(np.random.default_rng(0).choice(len(pts), SHOW_POINTS, replace=False))]
    view["points"] = pts
    view["title"] = (f"{shard_id}:{row}  tile {view['tile_id']} ({view['environment']})  M={M}  "
                     f"T={view['total_time']:.2f}s  qp_feasible={view['qp_feasible']}")
    return view


def cmd_show(args: argparse.Namespace) -> int:
    """`allocgen show DIR --sample SHARD_ID:ROW [--out FILE.png]`: draw one sample, print the PNG path.

    Exit 2 for no dataset / unknown shard / row out of range, 1 when the listed shard file is missing."""
    from pipeline import figures

    folder, manifest = _dataset_folder(args.dataset)
    shard_id, row = _parse_sample(args.sample)
    out = Path(args.out) if args.out else Path(f"{shard_id}-{row}.png")
    if out.suffix.lower() != ".png":
        raise UsageError(f"--out {out}: expected a .png file name")
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: folder {out.parent} does not exist")
    try:
        view = load_sample(folder, manifest, shard_id, row)
    except DataProblem as e:
        print(f"allocgen show: {e}", file=sys.stderr)
        return EXIT_PROBLEMS
    view["traj"] = evaluate_trajectory(view["coeffs"], view["ref_times"])
    meshes = [polytope_mesh(h, view["tile_size"]) for h in view["hpolys"]]
    view["polytopes"] = [m for m in meshes if m is not None]
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}.png")
    try:
        figures.sample_view(tmp, view)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    print(f"sample view: {out}")
    return EXIT_OK

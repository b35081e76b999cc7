"""`allocgen report` (an offline HTML page + report.json of a dataset's numbers) and `allocgen show`
(a 3D view and the derivative profiles of one sample).

Every byte comes through storage.summary (manifest, shards, one sample) and storage.validate; this module
computes the numbers from what it returns and pipeline.figures draws them. The commands themselves (options,
messages, exit codes) are in pipeline.cli.
"""

from __future__ import annotations

import html
import json
import shutil
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from allocgen.pipeline.stages import STAGES
from allocgen.pipeline.workflow import UsageError
from allocgen.storage.atomic import remove_stale_temps, temp_folder
from allocgen.storage.files import DirHandle
from allocgen.storage.paths import read_consistently, safe_file_stem
from allocgen.storage.schema import jsonable
from allocgen.storage.summary import (
    DatasetListing,
    RowOutOfRange,
    ShardNumbers,
    ShardRef,
    ShardUnreadable,
    open_dataset,
    read_sample,
    read_shard_numbers,
    split_environments,
)

SPLITS = ("train", "val", "test")  # storage.splits.split_by_tile default fractions (0.8, 0.1, 0.1)
PARAM_ATTRS = ("schema_version", "M_max", "F_max", "kappa", "v_max", "a_max", "j_max", "w_t", "tile_size")
QUERY_STAGES = tuple(s for s in STAGES if s != "tiles")  # a "tiles" reject is a tile, the others are queries
# histogram name -> (title, x label, what one count is); control effort's unit depends on kappa (gather)
HISTS = {
    "n_segments": ("segments per sample", "segments M", "sample"),
    "n_faces": ("faces per polytope", "faces of a polytope", "polytope"),
    "ref_times": ("reference time per segment", "segment duration [s]", "segment"),
    "total_time": ("total reference time", "total time T [s]", "sample"),
    "path_length": ("RRT* path length", "path length [m]", "sample"),
    "control_effort": ("control effort", "control effort", "sample"),
    "objective": ("objective", "objective J = effort + w_t T", "sample"),
    "corridor_volume": ("corridor volume", "sum of the polytopes' volumes [m³]", "sample"),
    "observed_fraction": ("observed fraction", "observed fraction of the tile's grid", "tile"),
}
DERIVATIVE = {2: "acceleration", 3: "jerk", 4: "snap"}
FIGURES = {  # file -> caption
    "samples_by_split.png": "Samples per environment and split",
    "rejects.png": "Rejects by stage and reason: counts, and rates (% of tried queries; tiles: % of tried tiles)",
    "histograms.png": "Distributions (all environments filled, each environment as a line)",
    "length_vs_time.png": "Path length against total time",
    "stage_time.png": "Time per stage",
}
N_BINS = 30
MAX_PROBLEM_LINES = 50  # validation lines copied into the report
MAX_VOLUME_SAMPLES = 200  # corridors whose volume is computed (evenly spaced over each shard)
GALLERY_PER_ENV = 3  # thumbnails per environment
GALLERY_POINTS = 2500  # tile points drawn in a thumbnail
SHOW_POINTS = 6000  # tile points drawn by `show`
SHOW_STEPS = 60  # trajectory evaluations per piece


class DataProblem(RuntimeError):
    """The dataset cannot serve the request (a listed shard is missing or unsafe, no samples): exit 1, one line."""


# ---------------------------------------------------------------------------------------------
# numbers


def histogram(values: np.ndarray, unit: str, integer: bool = False, lo: float | None = None,
              hi: float | None = None, xlabel: str = "", groups: np.ndarray | None = None) -> dict[str, Any]:
    """Histogram of the finite values (integer bins when `integer`; log-spaced bins for positive data
    spanning more than two decades) with summary statistics; `non_finite` counts the rest. With `groups`
    (one label per value) also the counts of each group over the same bins (`by_environment`)."""
    v = np.asarray(values, np.float64).reshape(-1)
    finite = np.isfinite(v)
    fin = v[finite]
    out: dict[str, Any] = {"unit": unit, "xlabel": xlabel, "n": int(len(v)), "non_finite": int(len(v) - len(fin)),
                           "log_bins": False, "by_environment": {}}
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
    if groups is not None:
        g = np.asarray(groups, dtype=object).reshape(-1)[finite]
        out["by_environment"] = {str(e): np.histogram(fin[g == e], bins=edges)[0].tolist() for e in sorted(set(g.tolist()))}
    return out


def piece_midpoints(coeffs: np.ndarray, ref_times: np.ndarray) -> np.ndarray:
    """(M,3) position of every trajectory piece at half its duration: inside its polytope (the labels are
    verified to stay in the corridor), so a free interior point for the polytope's vertices."""
    c = np.asarray(coeffs, np.float64)
    tau = 0.5 * np.asarray(ref_times, np.float64)
    return np.einsum("mak,mk->ma", c, tau[:, None] ** np.arange(c.shape[2])[None, :]) if len(c) else np.zeros((0, 3))


def polytope_mesh(h: np.ndarray, box: np.ndarray | None = None,
                  interior: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices (V,3) and triangles (F,3) of {x : n.x <= b} (rows [n, b]), clipped to the box
    [-box/2, box/2] so unbounded input still draws; None if it is empty or flat. `interior`, a point
    inside, spares the Chebyshev-centre LP when it is strictly inside (1 µm)."""
    from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError

    h = np.asarray(h, np.float64)
    if box is not None:
        half = np.asarray(box, np.float64) / 2
        h = np.vstack([h, np.hstack([np.vstack([np.eye(3), -np.eye(3)]), np.r_[half, half][:, None]])])
    if interior is not None and np.min(h[:, 3] - h[:, :3] @ interior) > 1e-6:
        centre = np.asarray(interior, np.float64)
    else:
        from allocgen.pipeline.polytope import chebyshev_center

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


def mesh_volume(verts: np.ndarray, tris: np.ndarray) -> float:
    """Volume of a closed convex triangle mesh (tetrahedra from its centroid)."""
    c = verts.mean(axis=0)
    a, b, d = (verts[tris[:, k]] - c for k in range(3))
    return float(np.abs(np.einsum("ij,ij->i", a, np.cross(b, d))).sum() / 6.0)


def corridor_volume(hpolys: list[np.ndarray], box: np.ndarray, interior: np.ndarray | None = None) -> float:
    """Sum of the volumes of a corridor's polytopes inside the tile box [m³] (overlaps count twice);
    `interior` (M,3): a point inside each polytope, if known (`piece_midpoints`)."""
    total = 0.0
    for i, h in enumerate(hpolys):
        m = polytope_mesh(h, box, None if interior is None else interior[i])
        total += mesh_volume(*m) if m is not None else 0.0
    return float(total)


def _code(reason: str) -> str:
    return reason.split(":", 1)[0]  # "too_few_points: 28 points < min_points 500" groups as too_few_points


def _effort_label(kappa: Any) -> str:
    """x label of the control effort, int ||d^kappa p / dt^kappa||^2 dt, with its unit m^2/s^(2 kappa - 1)."""
    try:
        k = int(kappa)
    except (TypeError, ValueError):
        return "control effort"
    sup = str.maketrans("0123456789-", "⁰¹²³⁴⁵⁶⁷⁸⁹⁻")
    name = DERIVATIVE.get(k, f"d^{k}p/dt^{k}")
    return f"control effort ∫‖{name}‖² dt [m²/s{str(2 * k - 1).translate(sup)}]"


def _volume_rows(n: int, per_shard: int) -> list[int]:
    return sorted(set(np.linspace(0, n - 1, min(n, per_shard)).round().astype(int).tolist())) if n else []


def _split_counts(folder: Path) -> tuple[dict[str, dict[str, int]], str | None]:
    """Samples per environment and split, or (empty, why not)."""
    try:
        parts, tile_env = split_environments(folder)
    except Exception as e:  # noqa: BLE001 - a damaged dataset still gets a report, saying why
        return {}, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    out: dict[str, dict[str, int]] = {}
    for name, tiles in zip(SPLITS, parts):
        for e, n in Counter(tile_env[tiles].tolist()).items():
            out.setdefault(str(e), {s: 0 for s in SPLITS})[name] = int(n)
    return out, None


def _gallery_picks(env: np.ndarray, n_seg: np.ndarray, ttime: np.ndarray, length: np.ndarray) -> dict[str, list[int]]:
    """Up to GALLERY_PER_ENV samples (global positions) per environment: the one with the most segments,
    the median total time and the longest path (then evenly spaced ones), so the gallery shows the range."""
    out: dict[str, list[int]] = {}
    for e in sorted(set(env.tolist())):
        idx = np.flatnonzero(env == e)
        t = np.nan_to_num(ttime[idx], nan=0.0)
        cands = [idx[int(np.argmax(n_seg[idx]))], idx[int(np.argsort(t)[len(t) // 2])],
                 idx[int(np.argmax(np.nan_to_num(length[idx], nan=0.0)))],
                 *idx[np.linspace(0, len(idx) - 1, GALLERY_PER_ENV).round().astype(int)]]
        picks: list[int] = []
        for c in cands:
            if int(c) not in picks and len(picks) < GALLERY_PER_ENV:
                picks.append(int(c))
        out[str(e)] = picks
    return out


def source_infos(entries: list[dict]) -> dict[str, dict[str, Any]]:
    """Per source, what its first shard entry recorded about loading it (observed-space model, warnings)."""
    out: dict[str, dict[str, Any]] = {}
    for entry in entries:
        info = entry.get("source_info") if isinstance(entry, dict) else None
        if not isinstance(info, dict):
            continue
        for src in entry.get("sources", []):
            out.setdefault(str(src), {"observed_model": str(info.get("observed_model", ""))[:400],
                                      "warnings": [str(w)[:400] for w in list(info.get("warnings") or [])[:20]]})
    return out


def _why_empty(listing: DatasetListing, parts: list[tuple[ShardRef, ShardNumbers]]) -> dict[str, list[str]]:
    """Per source, why it gave no samples: the build's failure records and the rejects of its shards."""
    why: dict[str, list[str]] = {}
    failed = Counter((str(f.get("source")), str(f.get("error"))) for f in listing.manifest.failed)
    for (src, err), n in sorted(failed.items()):
        why.setdefault(src, []).append(f"unreadable: {err}" + (f" ({n} shards)" if n > 1 else ""))
    by_source: dict[str, Counter] = {}
    example: dict[tuple[str, str], str] = {}
    for ref, p in parts:
        srcs = ref.entry.get("sources") or sorted(set(p.source)) or ["?"]
        src = str(srcs[0])
        c = by_source.setdefault(src, Counter())
        c["samples"] += p.n_samples
        for st, reason in zip(p.reject_stage, p.reject_reason):
            c[f"{st}:{_code(reason)}"] += 1
            example.setdefault((src, f"{st}:{_code(reason)}"), reason)
    for src, c in sorted(by_source.items()):
        n = c.pop("samples")
        if n:
            continue
        top = ", ".join(f"{k} x {v} (e.g. {example[(src, k)]})" for k, v in c.most_common(3))
        why.setdefault(src, []).append(f"0 samples: {top or 'no tiles and no rejects recorded'}")
    return why


def gather(listing: DatasetListing) -> tuple[dict[str, Any], dict[str, Any]]:
    """report.json's numbers for a dataset, and what the figures need (per-sample arrays, gallery picks)."""
    from allocgen.storage.validate import validate_dataset

    folder = listing.folder
    problems = validate_dataset(folder)
    readable = [r for r in listing.shards if r.path is not None]
    per_shard = max(1, -(-MAX_VOLUME_SAMPLES // max(1, len(readable))))
    parts: list[tuple[ShardRef, ShardNumbers]] = []
    unread: list[str] = []
    for ref in listing.shards:
        if ref.path is None:
            unread.append(f"{ref.rel}: {ref.problem}")
            continue
        try:
            parts.append((ref, read_shard_numbers(ref, _volume_rows(ref.n_samples, per_shard))))
        except Exception as ex:  # noqa: BLE001 - damaged shards are listed, the rest is reported
            unread.append(f"{ref.rel}: {type(ex).__name__}: {str(ex).splitlines()[0] if str(ex) else ''}")
    P = [p for _, p in parts]

    def cat(k: str) -> np.ndarray:
        return np.concatenate([p.samples[k] for p in P]) if P else np.zeros(0)

    n_seg = cat("n_segments").astype(np.int64)
    M_max = max((int(p.attrs["M_max"]) for p in P), default=0)
    F_max = max((int(p.attrs["F_max"]) for p in P), default=0)
    env = np.array([p.environment[t] for p in P for t in p.samples["tile"]], dtype=object)
    masks = [np.arange(p.samples["n_faces"].shape[1])[None, :] < p.samples["n_segments"][:, None] for p in P]  # used polytopes
    n_faces = np.concatenate([p.samples["n_faces"][m] for p, m in zip(P, masks)]) if P else np.zeros(0)
    ref_times = np.concatenate([p.samples["ref_times"][m] for p, m in zip(P, masks)]) if P else np.zeros(0)
    poly_env = np.concatenate([np.repeat(np.array(p.environment, dtype=object)[p.samples["tile"]], m.sum(axis=1))
                               for p, m in zip(P, masks)]) if P else np.zeros(0, dtype=object)
    qp = cat("qp_feasible").astype(bool)
    length, ttime = cat("path_length"), cat("total_time").astype(np.float64)
    locate = [(i, r) for i, p in enumerate(P) for r in range(p.n_samples)]  # global position -> (part, row)

    vol, vol_env = [], []
    for p in P:
        box = np.asarray(p.attrs["tile_size"], np.float64)
        for row, c in p.corridors.items():
            vol.append(corridor_volume(c.hpolys, box, piece_midpoints(c.coeffs, c.ref_times)))
            vol_env.append(p.environment[int(p.samples["tile"][row])])

    tile_env = np.array([x for p in P for x in p.environment], dtype=object)
    tile_obs = np.concatenate([p.observed_fraction for p in P]) if P else np.zeros(0)
    observed = {str(e): {"tiles": int((tile_env == e).sum()), "mean": float(tile_obs[tile_env == e].mean()),
                         "min": float(tile_obs[tile_env == e].min())} for e in sorted(set(tile_env.tolist()))}

    # rejects: a "tiles" reject is a tile that never got a row; every other one is a query. Tried = kept + rejected.
    rejects: dict[str, dict[str, int]] = {}
    rej_env: dict[str, Counter] = {}
    for ref, p in parts:
        shard_env = sorted(set(p.environment))
        fallback = shard_env[0] if len(shard_env) == 1 else str((ref.entry.get("sources") or ["?"])[0])
        for t, st, reason in zip(p.reject_tile, p.reject_stage, p.reject_reason):
            rejects.setdefault(st, {}).setdefault(_code(reason), 0)
            rejects[st][_code(reason)] += 1
            rej_env.setdefault(p.environment[t] if 0 <= t < len(p.environment) else fallback, Counter())[st] += 1
    n_read = int(len(n_seg))
    n_tile_rejects = int(sum(rejects.get("tiles", {}).values()))
    n_query_rejects = int(sum(n for st, r in rejects.items() if st != "tiles" for n in r.values()))
    tried_tiles, tried_queries = len(tile_env) + n_tile_rejects, n_read + n_query_rejects
    rates = {st: {code: n / (tried_tiles if st == "tiles" else tried_queries) for code, n in r.items()}
             for st, r in rejects.items()}

    envs = sorted(set(env.tolist()) | set(tile_env.tolist()) | set(rej_env))
    by_env = {}
    for e in envs:
        sel = env == e
        rq = {st: int(rej_env.get(e, Counter())[st]) for st in STAGES}
        tq = int(sel.sum()) + sum(rq[st] for st in QUERY_STAGES)
        by_env[str(e)] = {
            "samples": int(sel.sum()), "tiles": int((tile_env == e).sum()), "rejected_tiles": rq["tiles"],
            "tried_queries": tq, "rejected_queries": {st: rq[st] for st in QUERY_STAGES},
            "reject_rate": (tq - int(sel.sum())) / tq if tq else None,
            "qp_feasible_rate": float(qp[sel].mean()) if sel.any() else None,
            "mean_segments": float(n_seg[sel].mean()) if sel.any() else None,
            "median_total_time": float(np.median(ttime[sel])) if sel.any() else None,
            "mean_observed_fraction": observed.get(str(e), {}).get("mean"),
        }

    # stage time: what the build recorded per shard (manifest), per stored sample and per shard
    entries = listing.manifest.shards
    seconds: dict[str, list[float]] = {s: [] for s in STAGES}
    for e in entries:
        sec = e.get("seconds")
        if isinstance(sec, dict):
            for s in STAGES:
                if isinstance(sec.get(s), (int, float)):
                    seconds[s].append(float(sec[s]))
    n_manifest = sum(r.n_samples for r in listing.shards)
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
    for p in P:
        for k in PARAM_ATTRS:
            v = jsonable(p.attrs.get(k))
            if v not in attr_values[k]:
                attr_values[k].append(v)
    parameters = {k: (v[0] if len(v) == 1 else v) for k, v in attr_values.items() if v}
    kappa = parameters.get("kappa")

    splits, split_error = _split_counts(folder)
    ok = np.isfinite(length) & np.isfinite(ttime)
    varied = ok.sum() > 2 and np.std(length[ok]) > 0 and np.std(ttime[ok]) > 0
    corr = float(np.corrcoef(length[ok], ttime[ok])[0, 1]) if varied else None

    def hist(name: str, values: np.ndarray, groups: np.ndarray, **kw: Any) -> dict[str, Any]:
        title, xlabel, per = HISTS[name]
        if name == "control_effort":
            xlabel = _effort_label(kappa if not isinstance(kappa, list) else None)
        return histogram(values, per, xlabel=xlabel, groups=groups, **kw) | {"title": title}

    histograms = {
        "n_segments": hist("n_segments", n_seg, env, integer=True, lo=1, hi=M_max or None),
        "n_faces": hist("n_faces", n_faces, poly_env, integer=True, hi=F_max or None),
        "ref_times": hist("ref_times", ref_times, poly_env),
        "total_time": hist("total_time", ttime, env),
        "path_length": hist("path_length", length, env),
        "control_effort": hist("control_effort", cat("control_effort"), env),
        "objective": hist("objective", cat("objective"), env),
        "corridor_volume": hist("corridor_volume", np.array(vol), np.array(vol_env, dtype=object)),
        "observed_fraction": hist("observed_fraction", tile_obs, tile_env),
    }
    histograms["corridor_volume"]["of_samples"] = n_read  # computed on an evenly spaced subset

    failed = [f for f in listing.manifest.failed if isinstance(f, dict)]
    report = {
        "dataset": {
            "folder": str(folder.resolve()),
            "name": listing.manifest.name,
            "created": listing.manifest.created,
            "manifest_schema_version": listing.manifest.schema_version,
            "n_shards": len(entries),
            "n_samples": n_manifest,
            "n_samples_read": n_read,
            "n_tiles": int(len(tile_env)),
            "n_rejected_tiles": n_tile_rejects,
            "n_tried_tiles": tried_tiles,
            "n_rejected_queries": n_query_rejects,
            "n_tried_queries": tried_queries,
            "failed_sources": jsonable(failed),
            "sources": source_infos(entries),
            "why_empty": _why_empty(listing, parts) if n_manifest == 0 else {},
        },
        "validation": {"valid": not problems, "n_problems": len(problems), "problems": problems[:MAX_PROBLEM_LINES],
                       "unreadable_shards": unread},
        "parameters": parameters,
        "stage_keys": {ref.id: p.keys for ref, p in parts},
        "samples_by_environment": {str(k): int(v) for k, v in sorted(Counter(env.tolist()).items())},
        "samples_by_environment_split": splits,
        "by_environment": by_env,
        "observed_fraction_by_environment": observed,
        "split": {"fractions": [0.8, 0.1, 0.1], "seed": 0, "names": list(SPLITS), "error": split_error},
        "rejects": rejects,
        "reject_rates": rates,
        "rejects_by_stage": {s: int(sum(r.values())) for s, r in rejects.items()},
        "qp_feasible": {"n": n_read, "n_feasible": int(qp.sum()), "rate": float(qp.mean()) if n_read else None,
                        "rate_by_environment": {e: v["qp_feasible_rate"] for e, v in by_env.items()}},
        "histograms": histograms,
        "path_length_vs_total_time": {"n": int(ok.sum()), "pearson_r": corr,
                                      "mean_speed": histogram(length[ok] / np.maximum(ttime[ok], 1e-12), "sample",
                                                              xlabel="path length / total time [m/s]")},
        "stage_time": stage_time,
        "figures": dict(FIGURES),
        "gallery": {},
    }
    picks = _gallery_picks(env, n_seg, ttime, length) if n_read else {}
    gallery = {e: [(parts[locate[g][0]][0], locate[g][1]) for g in gs] for e, gs in picks.items()}
    return report, {"path_length": length, "total_time": ttime, "environment": env, "gallery": gallery}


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
.gallery{display:flex;flex-wrap:wrap;gap:.6em}.gallery figure{margin:0;width:300px}.gallery figcaption{font-size:.8em}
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


def _pct(n: int, of: int) -> str:
    return f"{n} of {of} ({n / of:.1%})" if of else f"{n} of 0"


def _opt(v: float | None, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)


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
    if d["n_samples"] == 0:
        why = d["why_empty"]
        items = "".join(f"<li>source <code>{e(src)}</code>: " + "; ".join(e(x) for x in lines) + "</li>"
                        for src, lines in why.items())
        out.append("<div class='bad'><b>This dataset has 0 samples.</b> "
                   + (f"Per source:<ul>{items}</ul>" if items else "The manifest lists no shard and no failed source.")
                   + "</div>")
    elif d["failed_sources"]:
        failed = Counter((str(f.get("source")), str(f.get("error"))) for f in d["failed_sources"])
        out.append("<div class='bad'><b>Failed sources (recorded by the build):</b><ul>"
                   + "".join(f"<li><code>{e(src)}</code>: {e(err)}" + (f" ({n} shards)" if n > 1 else "") + "</li>"
                             for (src, err), n in sorted(failed.items())) + "</ul></div>")
    if d.get("sources"):
        out.append("<h2>Sources</h2><ul>" + "".join(
            f"<li><code>{e(src)}</code>: observed space {e(str(info.get('observed_model', '?')))}"
            + "".join(f"<br><b>WARNING</b> {e(str(w))}" for w in info.get("warnings", [])) + "</li>"
            for src, info in d["sources"].items()) + "</ul>")
    qp = rep["qp_feasible"]
    rate = f"{qp['rate']:.1%}" if qp["rate"] is not None else "n/a"
    r = rep["path_length_vs_total_time"]["pearson_r"]
    out.append("<h2>Summary</h2>" + _table(["", "value"], [
        ["shards", d["n_shards"]], ["samples (manifest)", d["n_samples"]], ["samples read", d["n_samples_read"]],
        ["tiles kept", d["n_tiles"]], ["rejected tiles (of tried tiles)", _pct(d["n_rejected_tiles"], d["n_tried_tiles"])],
        ["rejected queries (of tried queries)", _pct(d["n_rejected_queries"], d["n_tried_queries"])],
        ["qp_feasible", f"{rate} ({qp['n_feasible']} of {qp['n']})"],
        ["path length vs total time, Pearson r", "n/a" if r is None else r],
    ]))

    def fig(name: str) -> str:
        return f"<figure><img src='{e(name)}' alt='{e(FIGURES[name])}'><figcaption>{e(FIGURES[name])}</figcaption></figure>"

    out.append("<h2>Environments</h2>")
    be = rep["by_environment"]
    if be:
        out.append(_table(["environment", "samples", "tiles", "rejected tiles", "tried queries", "rejected queries",
                           "qp_feasible", "mean segments", "median T [s]", "observed fraction"],
                          [[k, x["samples"], x["tiles"], x["rejected_tiles"], x["tried_queries"],
                            _pct(x["tried_queries"] - x["samples"], x["tried_queries"]),
                            _opt(x["qp_feasible_rate"], ".1%"), _opt(x["mean_segments"], ".2f"),
                            _opt(x["median_total_time"], ".2f"), _opt(x["mean_observed_fraction"], ".1%")]
                           for k, x in be.items()]))
    sp = rep["samples_by_environment_split"]
    out.append("<h3>Samples per environment and split</h3>")
    if sp:
        out.append(_table(["environment", *SPLITS, "total"],
                          [[env, *[c.get(s, 0) for s in SPLITS], sum(c.values())] for env, c in sorted(sp.items())]))
        out.append("<p>Split with <code>storage.splits.split_by_tile</code> (fractions 0.8/0.1/0.1 of the samples per "
                   "environment, overlapping tiles kept together, seed 0).</p>")
    elif d["n_samples"] == 0:
        out.append("<p>No samples to split.</p>")
    else:
        out.append(f"<p class='bad'>No split: the reader refuses this dataset ({e(str(rep['split']['error']))}).</p>")
    out.append(fig("samples_by_split.png"))

    gal = rep["gallery"]
    if gal:
        out.append("<h2>Gallery</h2><p>A few samples per environment (most segments, median total time, longest "
                   "path), drawn as <code>allocgen show</code> draws them; the command under each picture shows it "
                   "in full with its velocity, acceleration and jerk profiles.</p>")
        for env, items in gal.items():
            out.append(f"<h3>{e(env)}</h3><div class='gallery'>" + "".join(
                f"<figure><img src='{e(x['file'])}' alt='sample {e(x['sample'])}' width='{x['width']}' "
                f"height='{x['height']}'><figcaption>{e(x['caption'])}<br><code>allocgen show {e(d['folder'])} --sample "
                f"{e(x['sample'])}</code></figcaption></figure>" for x in items) + "</div>")

    obs = rep.get("observed_fraction_by_environment") or {}
    if obs:
        out.append("<h2>Observed space</h2>" + _table(
            ["environment", "tiles", "observed fraction, mean", "min"],
            [[k, x["tiles"], f"{x['mean']:.1%}", f"{x['min']:.1%}"] for k, x in obs.items()]))
        out.append("<p>Fraction of each tile's collision grid a sensor observed (ray casting from the poses, or the "
                   "returns' footprint without poses); unobserved space is an obstacle for every sample.</p>")
    out.append("<h2>Rejects</h2>")
    stages = [*STAGES, *sorted(set(rep["rejects"]) - set(STAGES))]
    rows = [[st, code, "tiles" if st == "tiles" else "queries", n, f"{rep['reject_rates'][st][code]:.2%}"]
            for st in stages for code, n in sorted(rep["rejects"].get(st, {}).items())]
    out.append(_table(["stage", "reason", "counted in", "count", "rate (of tried)"], rows) if rows
               else "<p>No rejected tiles or queries.</p>")
    out.append(f"<p>Tried: {d['n_tried_tiles']} tiles, {d['n_tried_queries']} queries (kept + rejected).</p>")
    out.append(fig("rejects.png"))
    out.append("<h2>Distributions</h2>")
    hrows = []
    for h in rep["histograms"].values():
        stats = ("n/a" if h[s] is None else float(h[s]) for s in ("min", "p5", "median", "mean", "p95", "max"))
        hrows.append([h["title"], h["xlabel"], h["n"], h["unit"], *stats])
    out.append(_table(["quantity", "x axis", "n", "per", "min", "p5", "median", "mean", "p95", "max"], hrows))
    cv = rep["histograms"]["corridor_volume"]
    out.append(f"<p>Corridor volume is computed for {cv['n']} of {cv['of_samples']} samples (evenly spaced in each shard).</p>")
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


def _gallery(folder: Path, picks: dict[str, list[tuple[ShardRef, int]]]) -> dict[str, list[dict[str, Any]]]:
    """Draw the gallery's thumbnails into folder/gallery (the scene of `show`, small); the page's entries."""
    from allocgen.pipeline import figures

    out: dict[str, list[dict[str, Any]]] = {}
    if not picks:
        return out
    (folder / "gallery").mkdir()
    for env, items in picks.items():
        for ref, row in items:
            view = prepare_view(read_sample(ref, row, max_points=GALLERY_POINTS), f"{ref.id}:{row}")
            name = f"gallery/{safe_file_stem(ref.id)}-{row}.png"
            w, h = figures.sample_thumbnail(folder / name, view)
            caption = (f"{ref.id}:{row}, M={len(view['ref_times'])}, T={view['total_time']:.2f} s, "
                       f"qp_feasible={view['qp_feasible']}")
            out.setdefault(env, []).append({"file": name, "sample": f"{ref.id}:{row}", "caption": caption,
                                            "width": w, "height": h})
    return out


def write_report(listing: DatasetListing, out: Path) -> dict[str, Any]:
    """Gather, draw and write index.html + report.json + figures into `out` (replaced as a whole), from one
    generation of the folder: a build replacing shards meanwhile (a relabel deletes the old files once the
    manifest stops listing them) makes a report that failed or found listed files missing or invalid be made
    again from the new manifest (storage.paths.read_consistently, as validate and the reader do)."""
    folder = listing.folder

    def ok(rep: dict[str, Any]) -> bool:
        return rep["validation"]["valid"] and not rep["validation"]["unreadable_shards"]

    return read_consistently(folder, lambda: _write_report(open_dataset(folder), out), ok)


def _write_report(listing: DatasetListing, out: Path) -> dict[str, Any]:
    from allocgen.pipeline import figures

    rep, arrays = gather(listing)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out.parent, keep_live=True)  # what killed reports (or builds) left, never a live one's
    with DirHandle.open(out.parent) as parent, temp_folder(parent, out.name) as (tmpdir, name):
        tmp = tmpdir.path(name)
        splits = rep["samples_by_environment_split"]
        if not splits:  # no split available: one bar per environment
            splits = {k: {"all": n} for k, n in rep["samples_by_environment"].items()}
        names = list(SPLITS) if rep["samples_by_environment_split"] else ["all"]
        figures.samples_by_split(tmp / "samples_by_split.png", splits, names)
        figures.rejects_by_stage(tmp / "rejects.png", rep["rejects"], rep["reject_rates"])
        figures.histograms(tmp / "histograms.png", rep["histograms"])
        figures.length_vs_time(tmp / "length_vs_time.png", arrays["path_length"], arrays["total_time"], arrays["environment"])
        figures.stage_time(tmp / "stage_time.png", rep["stage_time"]["ms_per_sample"], rep["stage_time"]["seconds_per_shard"])
        rep["gallery"] = _gallery(tmp, arrays["gallery"])
        (tmp / "report.json").write_text(json.dumps(jsonable(rep), indent=1) + "\n", encoding="utf-8")
        (tmp / "index.html").write_text(render_html(rep), encoding="utf-8")
        if parent.lstat(out.name) is not None:  # the earlier report moves into the temporary folder, then goes
            old = f"{name}.old"
            parent.rename(out.name, tmpdir, old)
            tmpdir.rename(name, parent, out.name)
            shutil.rmtree(old, dir_fd=tmpdir.fd, ignore_errors=True)
        else:
            tmpdir.rename(name, parent, out.name)
    return rep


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


def resolve_sample(spec: str, listing: DatasetListing, seed: int = 0) -> tuple[ShardRef, int]:
    """The shard and row that `--sample` names: SHARD_ID:ROW, a global index N (shards in manifest order,
    as the reader numbers them) or `random` (uniform over all samples, `seed`). UsageError for an unknown
    shard or an index out of range; DataProblem for a dataset without samples."""
    counts = [r.n_samples for r in listing.shards]
    total = sum(counts)
    if spec == "random" or spec.lstrip("-").isdigit():
        if total == 0:
            raise DataProblem(f"{listing.folder}: the dataset has no samples")
        index = int(np.random.default_rng(seed).integers(total)) if spec == "random" else int(spec)
        if not 0 <= index < total:
            raise UsageError(f"--sample {spec}: index out of range (the dataset has {total} samples: 0..{total - 1})")
        k = int(np.searchsorted(np.cumsum(counts), index, side="right"))
        return listing.shards[k], index - int(sum(counts[:k]))
    sid, sep, row = spec.rpartition(":")
    if not sep or not sid:
        raise UsageError(f"--sample {spec!r}: expected SHARD_ID:ROW (e.g. sim-0000:3), a sample index or 'random'")
    try:
        r = int(row)
    except ValueError:
        raise UsageError(f"--sample {spec!r}: ROW {row!r} is not an integer") from None
    ref = listing.shard(sid)
    if ref is None:
        ids = [s.id for s in listing.shards]
        hint = ", ".join(ids[:5]) + (", ..." if len(ids) > 5 else "")
        raise UsageError(f"--sample: no shard {sid!r} in {listing.folder / 'manifest.json'} (shards: {hint or 'none'})")
    return ref, r


def prepare_view(view: dict[str, Any], label: str) -> dict[str, Any]:
    """Add what the picture draws beyond the stored numbers: the evaluated trajectory, the polytopes'
    meshes (index kept, so colours match segment numbers) and the title."""
    view["traj"] = evaluate_trajectory(view["coeffs"], view["ref_times"])
    inside = piece_midpoints(view["coeffs"], view["ref_times"])
    meshes = (polytope_mesh(h, view["tile_size"], inside[i]) for i, h in enumerate(view["hpolys"]))
    view["polytopes"] = [(i, m) for i, m in enumerate(meshes) if m is not None]
    view["title"] = (f"{label}  tile {view['tile_id']} ({view['environment']})  M={len(view['ref_times'])}  "
                     f"T={view['total_time']:.2f}s  qp_feasible={view['qp_feasible']}")
    return view


def load_sample(listing: DatasetListing, ref: ShardRef, row: int, max_points: int | None = SHOW_POINTS) -> dict[str, Any]:
    """What `show` draws for one sample (tile frame): UsageError for a row out of range, DataProblem for
    a shard that cannot be read."""
    try:
        view = read_sample(ref, row, max_points=max_points)
    except ShardUnreadable as e:
        raise DataProblem(f"cannot read shard {ref.id!r}: {e} (run `allocgen validate {listing.folder}`)") from None
    except RowOutOfRange as e:
        raise UsageError(f"--sample {ref.id}:{row}: row out of range (shard has {e.n} sample(s): 0..{e.n - 1})") from None
    return prepare_view(view, f"{ref.id}:{row}")

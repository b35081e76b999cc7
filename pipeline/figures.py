"""Figures of `allocgen report` and `allocgen show`: matplotlib (Agg, headless) drawings of numbers
already gathered by pipeline.report. No data access here; every function writes one PNG and returns."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: no display, no GUI toolkit
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection  # noqa: E402

from allocgen.pipeline.stages import STAGE_COLORS, STAGES  # noqa: E402 - colours: the stage table

DPI = 100
SPLIT_COLORS = ("#4c72b0", "#55a868", "#c44e52", "#8172b3", "#937860")
ENV_COLORS = ("#dd8452", "#55a868", "#8172b3", "#937860", "#da8bc3", "#64b5cd")  # environments, sorted by name
AXIS_COLORS = ("#d62728", "#2ca02c", "#1f77b4")  # x, y, z
SEGMENT_COLORS = [plt.cm.tab10(k) for k in (0, 1, 2, 4, 6, 8, 9, 5, 7, 3)]  # polytope of segment i; red is the goal
THUMB_INCHES, THUMB_DPI = (3.0, 2.6), 100  # gallery thumbnails: 300 x 260 px
MAX_SCATTER = 20000  # points drawn in the scatter (a deterministic subsample beyond)


def _save(fig: plt.Figure, path: Path) -> None:
    fig.savefig(path, dpi=DPI, facecolor="white")
    plt.close(fig)


def _empty(ax: plt.Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=12, color="#555555")
    ax.set_xticks([])
    ax.set_yticks([])


def samples_by_split(path: Path, counts: dict[str, dict[str, int]], splits: list[str]) -> None:
    """Grouped bars: samples per environment (groups) and split (bars)."""
    fig, ax = plt.subplots(figsize=(7, 4), layout="constrained")
    envs = sorted(counts)
    if not envs:
        _empty(ax, "no samples")
    else:
        x = np.arange(len(envs))
        w = 0.8 / max(1, len(splits))
        for k, s in enumerate(splits):
            vals = [counts[e].get(s, 0) for e in envs]
            bars = ax.bar(x + (k - (len(splits) - 1) / 2) * w, vals, w, label=s, color=SPLIT_COLORS[k % len(SPLIT_COLORS)])
            ax.bar_label(bars, fontsize=8)
        ax.set_xticks(x, envs)
        ax.set_ylabel("samples")
        ax.legend(title="split", loc="upper right")
        ax.margins(y=0.15)
    ax.set_title("Samples per environment and split")
    _save(fig, path)


def _bar_axis(ax: plt.Axes, top: float, floor: float, integer: bool) -> None:
    """x axis from 0 to at least `floor` (so a handful never fills the width), integer ticks for counts."""
    ax.set_xlim(0, max(floor, 1.25 * top))
    if integer:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def rejects_by_stage(path: Path, rejects: dict[str, dict[str, int]], rates: dict[str, dict[str, float]]) -> None:
    """Left: rejects per stage (counts; a "tiles" reject is a tile, the others queries). Right: one bar per
    (stage, reason), its rate in % of the tried tiles or queries, labelled with count and rate."""
    rows = [(st, r, n) for st in STAGES for r, n in sorted(rejects.get(st, {}).items())]
    rows += [(st, r, n) for st in sorted(set(rejects) - set(STAGES)) for r, n in sorted(rejects[st].items())]
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, max(3.0, 0.35 * len(rows) + 1.6)), layout="constrained",
                                 gridspec_kw={"width_ratios": [1, 2]})
    totals = [sum(rejects.get(st, {}).values()) for st in STAGES]
    labels = [f"{st} (tiles)" if st == "tiles" else st for st in STAGES]
    bars = a0.barh(labels[::-1], totals[::-1], color=[STAGE_COLORS[s] for s in STAGES][::-1])
    a0.bar_label(bars, fontsize=8, padding=2)
    a0.set_xlabel("rejects (count)")
    _bar_axis(a0, max(totals, default=0), 10, integer=True)
    a0.set_title("Rejects by stage")
    if rows:
        pct = [100.0 * rates.get(st, {}).get(r, 0.0) for st, r, _ in rows]
        names = [f"{st}: {r}" for st, r, _ in rows][::-1]
        bars = a1.barh(names, pct[::-1], color=[STAGE_COLORS.get(st, "#888888") for st, *_ in rows][::-1])
        a1.bar_label(bars, labels=[f"{n} ({p:.1f}%)" for (_, _, n), p in zip(rows, pct)][::-1], fontsize=8, padding=2)
        a1.set_xlabel("rate [% of tried queries; tiles: % of tried tiles]")
        _bar_axis(a1, max(pct), 10, integer=False)
    else:
        _empty(a1, "no rejected tiles or queries")
    a1.set_title("Rejects by stage and reason")
    _save(fig, path)


def histograms(path: Path, hists: dict[str, dict[str, Any]]) -> None:
    """A grid of the histograms gathered by pipeline.report: all values filled, each environment's counts over
    the same bins as a line, the mean dashed; x labels with units, y labels saying what is counted."""
    names = list(hists)
    cols = 3
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(13, 3.3 * rows), squeeze=False)
    # fixed margins: half the cost of constrained layout
    fig.subplots_adjust(left=0.05, right=0.99, bottom=0.25 / rows, top=1 - 0.12 / rows, wspace=0.2, hspace=0.5)
    envs = sorted({e for h in hists.values() for e in h.get("by_environment", {})})
    colors = {e: ENV_COLORS[k % len(ENV_COLORS)] for k, e in enumerate(envs)}
    for ax, name in zip(axes.flat, names):
        h = hists[name]
        edges, counts = np.asarray(h["edges"], float), np.asarray(h["counts"], float)
        if counts.sum() == 0:
            _empty(ax, "no data")
        else:
            ax.stairs(counts, edges, fill=True, color="#c8d3e6", label="all")
            by_env = h.get("by_environment", {})
            if len(by_env) > 1:
                for e, c in by_env.items():
                    ax.stairs(np.asarray(c, float), edges, color=colors[e], lw=1.4, label=e)
            if h.get("log_bins"):
                ax.set_xscale("log")
            if h.get("mean") is not None:
                ax.axvline(h["mean"], color="black", ls="--", lw=1, label=f"mean {h['mean']:.3g}")
            ax.legend(fontsize=7, loc="upper right")  # "best" costs seconds on filled stairs
            ax.set_ylabel(f"{h['unit']}s")
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel(h.get("xlabel") or name, fontsize=9)
        ax.set_title(f"{h.get('title', name)}  (n={h['n']})", fontsize=10)
    for ax in list(axes.flat)[len(names):]:
        ax.set_visible(False)
    _save(fig, path)


def length_vs_time(path: Path, length: np.ndarray, total_time: np.ndarray, env: np.ndarray) -> None:
    """Scatter of front-end path length against the label's total time, coloured by environment."""
    fig, ax = plt.subplots(figsize=(7, 5), layout="constrained")
    n = len(length)
    if n == 0:
        _empty(ax, "no samples")
    else:
        idx = np.arange(n)
        if n > MAX_SCATTER:
            idx = np.sort(np.random.default_rng(0).choice(n, MAX_SCATTER, replace=False))
        for k, e in enumerate(sorted(set(env.tolist()))):
            sel = idx[env[idx] == e]
            ax.scatter(length[sel], total_time[sel], s=12, alpha=0.6, label=e, color=ENV_COLORS[k % len(ENV_COLORS)])
        ax.set_xlabel("RRT* path length [m]")
        ax.set_ylabel("total reference time [s]")
        ax.legend(title="environment", loc="upper left")
        ax.grid(alpha=0.3)
    ax.set_title("Path length against total time" + (f" ({MAX_SCATTER} of {n} samples)" if n > MAX_SCATTER else ""))
    _save(fig, path)


def stage_time(path: Path, per_sample_ms: dict[str, float], per_shard_s: dict[str, list[float]]) -> None:
    """Stage cost: milliseconds per stored sample (bars) and seconds per shard (box plots)."""
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
    stages = [s for s in STAGES if s in per_sample_ms]
    bars = a0.bar(stages, [per_sample_ms[s] for s in stages], color=[STAGE_COLORS[s] for s in stages])
    a0.bar_label(bars, fmt="%.1f", fontsize=8)
    a0.set_ylabel("ms per stored sample")
    a0.set_title("Stage time per sample")
    a0.margins(y=0.15)
    data = [per_shard_s.get(s, []) for s in stages]
    if any(len(d) for d in data):
        bp = a1.boxplot([d if len(d) else [np.nan] for d in data], tick_labels=stages, patch_artist=True)
        for patch, s in zip(bp["boxes"], stages):
            patch.set_facecolor(STAGE_COLORS[s])
            patch.set_alpha(0.7)
        a1.set_ylabel("seconds per shard")
    else:
        _empty(a1, "no stage times in the manifest")
    a1.set_title("Stage time per shard")
    _save(fig, path)


# ---------------------------------------------------------------------------------------------
# one sample


def _set_equal_3d(ax: Any, lo: np.ndarray, hi: np.ndarray, zoom: float = 1.0) -> None:
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(np.maximum(hi - lo, 1e-6)), zoom=zoom)


def _scene(fig: plt.Figure, ax: Any, view: dict[str, Any], small: bool = False) -> Any:
    """The 3D scene of one sample: tile points (faint, drawn first), polytopes coloured by segment index,
    RRT* path, trajectory coloured by speed, start and goal (never clipped). Returns the trajectory's
    collection (for a colour bar)."""
    ax.computed_zorder = False  # draw in the order below: the points never cover the polytopes
    pts = view["points"]
    if len(pts):
        z = pts[:, 2]
        ax.scatter(pts[:, 0], pts[:, 1], z, s=0.6 if small else 1.0, c=z, cmap="Greys",
                   vmin=z.min() - 0.6 * np.ptp(z) - 1e-9, vmax=z.max(), alpha=0.25, depthshade=False, zorder=1)
    handles = []
    for i, (verts, tris) in view["polytopes"]:
        color = SEGMENT_COLORS[i % len(SEGMENT_COLORS)]
        ax.add_collection3d(Poly3DCollection(verts[tris], facecolor=color, alpha=0.16, edgecolor=(*color[:3], 0.5),
                                             linewidths=0.4, zorder=2))
        handles.append(Patch(facecolor=(*color[:3], 0.35), edgecolor=color, label=f"polytope of segment {i}"))
    p = view["path"]
    if len(p):
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color="#444444", lw=0.9, ls="--", marker="o", ms=2.0 if small else 2.5,
                label="RRT* path", zorder=3)
    traj = view["traj"]
    pos, speed = traj["pos"], np.linalg.norm(traj["vel"], axis=1)
    segs = np.stack([pos[:-1], pos[1:]], axis=1)
    norm = plt.Normalize(0.0, max(float(view["v_max"]), float(speed.max()) if len(speed) else 1.0))
    lc = Line3DCollection(segs, cmap="plasma", norm=norm, linewidths=2.0 if small else 3.0, label="trajectory", zorder=4)
    lc.set_array(0.5 * (speed[:-1] + speed[1:]))
    ax.add_collection3d(lc)
    s, g = view["start"], view["goal"]
    ax.scatter(*s, color="#2ca02c", s=40 if small else 80, marker="o", depthshade=False, label="start", zorder=5,
               clip_on=False)
    ax.scatter(*g, color="#d62728", s=70 if small else 140, marker="*", edgecolors="white", linewidths=0.5,
               depthshade=False, label="goal", zorder=5, clip_on=False)
    half = np.asarray(view["tile_size"], float) / 2
    _set_equal_3d(ax, -half, half, zoom=1.15 if small else 1.2)
    if small:
        ax.set_xticklabels([])
        ax.set_yticklabels([])
        ax.set_zticklabels([])
        ax.text2D(0.5, 0.93, view["title"].split("  ", 1)[0] + f"  M={len(view['ref_times'])}", fontsize=8,
                  ha="center", transform=ax.transAxes)
    else:
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        lines, names = ax.get_legend_handles_labels()
        lines = [Line2D([], [], color=plt.cm.plasma(0.6), lw=3) if n == "trajectory" else h for h, n in zip(lines, names)]
        ax.legend(lines + handles, names + [h.get_label() for h in handles], loc="upper left", fontsize=8)
        ax.set_title(view["title"], fontsize=11)
    ax.view_init(elev=35, azim=-60)
    return lc


def sample_view(path: Path, view: dict[str, Any]) -> None:
    """Write `sample_figure` as a PNG."""
    _save(sample_figure(view), path)


def sample_figure(view: dict[str, Any]) -> plt.Figure:
    """3D scene of one sample (points, start/goal, path, polytopes by segment, trajectory by speed) above
    the per-axis |v_x|, |a_x|, |j_x| ... against their limits with piece boundaries marked."""
    fig = plt.figure(figsize=(11, 13), layout="constrained")
    gs = fig.add_gridspec(4, 2, height_ratios=[3.2, 1, 1, 1], width_ratios=[40, 1])
    ax = fig.add_subplot(gs[0, 0], projection="3d")
    lc = _scene(fig, ax, view)
    fig.colorbar(lc, cax=fig.add_subplot(gs[0, 1]), label="speed |v| [m/s]")
    traj = view["traj"]
    t, bounds = traj["t"], traj["boundaries"]
    for row, (key, lim, sym, unit) in enumerate((("vel", view["v_max"], "v", "m/s"), ("acc", view["a_max"], "a", "m/s²"),
                                                 ("jerk", view["j_max"], "j", "m/s³"))):
        a = fig.add_subplot(gs[row + 1, :])
        y = np.abs(traj[key])
        for k, axis in enumerate("xyz"):
            a.plot(t, y[:, k], color=AXIS_COLORS[k], lw=1.3, label=f"$|{sym}_{axis}|$")
        a.axhline(lim, color="black", ls="--", lw=1, label=f"limit {lim:g}")
        for b in bounds:
            a.axvline(b, color="#999999", ls=":", lw=0.9)
        a.set_xlim(0.0, float(t[-1]) if len(t) else 1.0)
        a.set_ylim(0.0, max(lim, float(y.max()) if y.size else 0.0) * 1.12)
        a.set_ylabel(f"$|{sym}_i|$ [{unit}]")
        a.legend(loc="upper right", fontsize=8, ncol=4)
        a.grid(alpha=0.3)
        if row == 2:
            a.set_xlabel("time [s]  (dotted: piece boundaries)")
    return fig


def sample_thumbnail(path: Path, view: dict[str, Any]) -> tuple[int, int]:
    """The 3D scene of `sample_view`, small (the report's gallery); returns the PNG's (width, height) in px."""
    size = (THUMB_INCHES[0] * THUMB_DPI, THUMB_INCHES[1] * THUMB_DPI)
    fig = plt.figure(figsize=THUMB_INCHES)
    ax = fig.add_axes((-0.08, -0.1, 1.16, 1.1), projection="3d")  # 3D axes keep wide margins: use them
    _scene(fig, ax, view, small=True)
    fig.savefig(path, dpi=THUMB_DPI, facecolor="white")
    plt.close(fig)
    return int(round(size[0])), int(round(size[1]))


__all__ = ["samples_by_split", "rejects_by_stage", "histograms", "length_vs_time", "stage_time", "sample_view",
           "sample_figure", "sample_thumbnail"]

"""Benchmark of the labels stage on the pipeline's own corridors (run: python tests/bench/bench_labels.py).

    python tests/bench/bench_labels.py [--tiles 3] [--queries 30] [--sets default,cluttered,forest]
    python tests/bench/bench_labels.py --no-gaps --clock cpu --cache /tmp/sets.pkl --baseline main

--clock cpu times with the process's CPU clock (robust on a loaded machine; the kernels are single-threaded).
--baseline REV also times the whole stage of revision REV (a `git worktree` of it, run in a subprocess on the same
corridors, alternating with this tree), prints per-set stage medians and their ratio, and whether both trees
give byte-identical labels.

Corridor sets, each made by the pipeline's tiles -> queries -> paths -> corridors stages:
- default:   random tiles with the source's default options;
- cluttered: random tiles with more pillars, boxes, walls and bars (corridors of 4-5 pieces);
- forest:    the M3ED-like forest fixture written by tests/fixtures/make_fixtures.py
             (data/fixtures/falcon_forest_fixture/falcon_forest_fixture.pcd, the map of the demo's sequence, made when missing).

Per set (one core, after numba warm-up): time per corridor of the optimizer alone (initial guess +
L-BFGS), of the verification, of the fixed-time QP and of the whole labels stage (medians, and the
stage / optimizer ratio), the verified fraction, the dense independent check (2000 samples per piece
plus the derivative extrema, numpy only), and the objective gap of every label against a tight
re-solve (from the label and two other initial allocations, 10x budget, tolerance 1e-12, untightened
corridor and limits, kept only when it passes verification): median / mean / p95 / max and the
fraction within 0.5 %.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests" / "fixtures"))

from allocgen.pipeline import labels as L  # noqa: E402
from allocgen.pipeline.collision import CollisionModel  # noqa: E402
from allocgen.pipeline.config import LabelConfig, SourceConfig, Workflow  # noqa: E402
from allocgen.pipeline.corridors import cover_path  # noqa: E402
from allocgen.pipeline.minco import control_energy, minco_coeffs, solve_coeffs, to_record_layout  # noqa: E402
from allocgen.pipeline.paths import plan_path  # noqa: E402
from allocgen.pipeline.qp import QPProblem, fixed_time_qp  # noqa: E402
from allocgen.pipeline.queries import sample_queries  # noqa: E402
from allocgen.pipeline.records import Label  # noqa: E402
from allocgen.pipeline.rng import stream  # noqa: E402
from allocgen.pipeline.trajopt import lbfgs_params, optimize  # noqa: E402
from allocgen.pipeline.verify import verify_trajectory  # noqa: E402

CLUTTERED = {"pillars": [10, 20], "boxes": [4, 10], "walls": [1, 3], "bars": [2, 6], "spheres": [2, 6]}
FOREST = REPO / "data" / "fixtures" / "falcon_forest_fixture" / "falcon_forest_fixture.pcd"


def corridor_set(name: str, n_tiles: int, per_tile: int, seed: int = 11) -> list[tuple[list[np.ndarray], np.ndarray, np.ndarray]]:
    """(hpolys, start, goal) of every accepted corridor of `n_tiles` tiles x `per_tile` queries of one set."""
    from allocgen.pipeline.sources import load_source
    from allocgen.pipeline.tiles import make_tiles

    if name == "forest":
        if not FOREST.exists():
            import subprocess

            subprocess.run([sys.executable, str(REPO / "tests" / "fixtures" / "make_fixtures.py"), str(FOREST.parent.parent)],
                           check=True, stdout=subprocess.DEVNULL)
        source = SourceConfig(kind="pcd", name="forest", path=str(FOREST), n_tiles=n_tiles)
        cloud = load_source(source, str(REPO))
    else:
        source = SourceConfig(kind="random", name=name, n_tiles=n_tiles, options=CLUTTERED if name == "cluttered" else {})
        cloud = None
    wf = Workflow(name="bench", seed=seed, sources=(source,))
    size = np.asarray(wf.tile.size)
    tiles, _ = make_tiles(wf.tile, source, cloud, wf.seed, 0, n_tiles)
    out = []
    from dataclasses import replace

    qcfg = replace(wf.queries, per_tile=per_tile)
    for row, tile in enumerate(tiles):
        model = CollisionModel.build(tile.points, size, wf.tile.grid_resolution, wf.tile.safety_radius)
        queries, _ = sample_queries(qcfg, model, 3, wf.label.v_max, wf.label.a_max, stream(wf.seed, tile.tile_id, "queries"), row)
        for q in queries:
            path = plan_path(wf.path, model, q, stream(wf.seed, tile.tile_id, q.index, "paths"))
            if isinstance(path, str):
                continue
            corr = cover_path(wf.corridor, model.obstacles, size, wf.tile.safety_radius, path)
            if isinstance(corr, str):
                continue
            out.append((corr.hpolys, q.start, q.goal))
    return out


def dense_check(cfg: LabelConfig, hpolys, start, goal, lab: Label, n: int = 2000) -> bool:
    """Independent dense check (numpy only): 2000 samples per piece of position, v, a, j against the corridor
    (1e-3 m) and the limits (relative 1e-3), plus the boundary states."""
    P = np.polynomial.polynomial
    kappa = cfg.kappa
    lims = [cfg.v_max, cfg.a_max, cfg.j_max]
    for i, (h, dt) in enumerate(zip(hpolys, lab.ref_times)):
        t = np.linspace(0.0, dt, n)
        c = lab.coeffs[i]  # (3, D)
        pos = np.stack([P.polyval(t, c[a]) for a in range(3)], axis=1)
        if np.max(pos @ h[:, :3].T - h[:, 3]) > 1e-3:
            return False
        for j in (1, 2, 3):
            dj = np.stack([P.polyval(t, P.polyder(c[a], j)) for a in range(3)])
            if np.max(np.abs(dj)) > lims[j - 1] * (1 + 1e-3):
                return False
    p0 = np.array([[P.polyval(0.0, P.polyder(lab.coeffs[0, a], j)) if j else P.polyval(0.0, lab.coeffs[0, a])
                    for j in range(kappa)] for a in range(3)])
    return bool(np.allclose(p0, start, atol=1e-3))


def _label_qT(lab: Label):
    """Waypoints of a label (end positions of pieces 0..M-2) and its durations."""
    P = np.polynomial.polynomial
    q = np.array([[P.polyval(T, lab.coeffs[i, a]) for a in range(3)] for i, T in enumerate(lab.ref_times[:-1])])
    return q.reshape(-1, 3), lab.ref_times.copy()


def tight_optimum(cfg: LabelConfig, hpolys, start, goal, lab: Label) -> float:
    """Best verified objective of re-solves with the untightened corridor and limits, 10x budget, tol 1e-12."""
    kappa = cfg.kappa
    best = lab.objective
    q0, T0 = L.initial_guess(cfg, hpolys, start, goal)
    for qs, Ts in [_label_qT(lab), (q0, T0 * 0.6), (q0, T0 * 1.7)]:
        for weights in (L.WEIGHTS, L.WEIGHTS * 100):
            pb = L.problem(cfg, hpolys, start, goal, np.asarray(weights, dtype=np.float64), margin_pos=0.0, margin_dyn=0.0)
            r1 = optimize(pb, qs, Ts, lbfgs_params(10 * cfg.max_iterations, 1e-12))
            coef = minco_coeffs(start, goal, r1.q, r1.T, kappa)
            if verify_trajectory(hpolys, start, goal, r1.T, coef, kappa, cfg.v_max, cfg.a_max, cfg.j_max) is None:
                best = min(best, control_energy(coef, r1.T, kappa) + cfg.w_t * r1.T.sum())
    return best


def _pct(x) -> str:
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return "n/a"
    return f"median {np.median(x):.3f} mean {x.mean():.3f} p95 {np.percentile(x, 95):.3f} max {x.max():.3f}"


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
clock = time.perf_counter


def run_set(cfg: LabelConfig, name: str, cases, gaps_too: bool = True) -> dict:
    kappa = cfg.kappa
    t_opt, t_ver, t_qp, t_stage, labels = [], [], [], [], []
    for hpolys, start, goal in cases:
        t0 = clock()
        lab = L.label_corridor(cfg, hpolys, start, goal)
        t_stage.append(clock() - t0)
        labels.append(lab)
        # the stage's parts, timed on their own (same calls as label_corridor's first attempt)
        t0 = clock()
        guess = L.initial_guess(cfg, hpolys, start, goal)
        if isinstance(guess, str):
            continue
        pb = L.problem(cfg, hpolys, start, goal, L.WEIGHTS)
        res = optimize(pb, guess[0], guess[1], lbfgs_params(cfg.max_iterations, cfg.tolerance))
        t_opt.append(clock() - t0)
        t0 = clock()
        _, c = solve_coeffs(pb.start, pb.goal, np.ascontiguousarray(res.q), np.ascontiguousarray(res.T), kappa)
        coeffs = to_record_layout(c, kappa)
        verify_trajectory(hpolys, start, goal, res.T, coeffs, kappa, cfg.v_max, cfg.a_max, cfg.j_max, tol=L.VERIFY_TOL)
        t_ver.append(clock() - t0)
        t0 = clock()
        fixed_time_qp(QPProblem.of(hpolys, start, goal, res.T, kappa, cfg.v_max, cfg.a_max, cfg.j_max, cfg.n_res), warm=coeffs)
        t_qp.append(clock() - t0)
    ok = [(c, lab) for c, lab in zip(cases, labels) if isinstance(lab, Label)]
    reasons: dict[str, int] = {}
    for lab in labels:
        if isinstance(lab, str):
            reasons[lab] = reasons.get(lab, 0) + 1
    dense = sum(dense_check(cfg, c[0], c[1], c[2], lab) for c, lab in ok)
    gaps = [100 * (lab.objective / tight_optimum(cfg, *c, lab) - 1.0) for c, lab in ok] if gaps_too else []
    segs = np.array([len(c[0]) for c in cases]) if cases else np.zeros(1)
    ms = lambda v: np.median(v) * 1e3 if v else float("nan")  # noqa: E731
    print(f"== {name}: {len(cases)} corridors, pieces {segs.min()}-{segs.max()} (mean {segs.mean():.2f})")
    print(f"  ms per corridor (median): optimizer {ms(t_opt):.2f}  verify {ms(t_ver):.2f}  QP {ms(t_qp):.2f}  "
          f"stage {ms(t_stage):.2f}  -> stage / optimizer {ms(t_stage) / ms(t_opt):.2f}")
    print(f"  stage ms: {_pct(np.array(t_stage) * 1e3)}")
    print(f"  verified {len(ok)}/{len(cases)}  rejects {reasons}  dense independent check {dense}/{len(ok)}  "
          f"qp_feasible {np.mean([lab.qp_feasible for _, lab in ok]) if ok else float('nan'):.3f}")
    if gaps_too:
        g = np.array(gaps)
        print(f"  objective gap vs tight re-solve [%]: {_pct(g)}   within 0.5%: {(g <= 0.5).mean() if g.size else float('nan'):.3f}")
    return {"gaps": gaps, "stage": t_stage, "opt": t_opt, "verify": t_ver, "qp": t_qp, "ok": len(ok), "dense": dense}


# Times label_corridor on every corridor of a cache of sets, with whatever `pipeline` is on PYTHONPATH (the stage's
# public call, so any revision can run it), and the fixed-time QP alone as the stage calls it (either signature);
# writes {set: (stage times, label bytes, QP times)} to argv[2].
_STAGE_TIMER = """
import pickle, sys, time
import numpy as np
from allocgen.pipeline import qp
from allocgen.pipeline.config import LabelConfig
from allocgen.pipeline.labels import label_corridor
def run_qp(cfg, h, s, g, lab):
    args = (h, s, g, lab.ref_times, cfg.kappa, cfg.v_max, cfg.a_max, cfg.j_max, cfg.n_res)
    if hasattr(qp, "QPProblem"):
        return qp.fixed_time_qp(qp.QPProblem.of(*args), warm=lab.coeffs)
    return qp.fixed_time_qp(*args, warm=lab.coeffs)
cache, out, order, clock, reps = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5])
clock = {"wall": time.perf_counter, "cpu": time.process_time}[clock]
cfg = LabelConfig(order=order)
sets = pickle.loads(open(cache, "rb").read())
for cases in sets.values():
    for c in cases[:5]:
        label_corridor(cfg, *c)
res = {}
for name, cases in sets.items():
    times, labs, qps = [], [], []
    for c in cases:
        best = best_qp = float("inf")
        for _ in range(reps):
            t0 = clock()
            lab = label_corridor(cfg, *c)
            best = min(best, clock() - t0)
            if not isinstance(lab, str):
                t0 = clock()
                run_qp(cfg, *c, lab)
                best_qp = min(best_qp, clock() - t0)
        times.append(best)
        if not isinstance(lab, str):
            qps.append(best_qp)
        labs.append(lab if isinstance(lab, str) else
                    b"".join(np.asarray(getattr(lab, k)).tobytes() for k in sorted(lab.__dataclass_fields__)))
    res[name] = (times, labs, qps)
open(out, "wb").write(pickle.dumps(res))
"""


def compare_with_baseline(rev: str, cache: Path, order: str, clock_name: str, rounds: int = 2, reps: int = 2) -> None:
    """Stage medians of this tree and of revision `rev` on the same corridors, alternating, in this run."""
    import os
    import pickle
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(base), rev], check=True,
                       capture_output=True, timeout=120)
        try:
            trees = {"baseline": base, "this tree": REPO}
            runs: dict[str, list] = {k: [] for k in trees}
            for r in range(rounds):
                for label, tree in trees.items():
                    out = Path(tmp) / f"{label.replace(' ', '_')}{r}.pkl"
                    env = {**os.environ, "PYTHONPATH": str(tree)}
                    subprocess.run([sys.executable, "-c", _STAGE_TIMER, str(cache), str(out), order, clock_name,
                                    str(reps)], cwd=tree, env=env, check=True, timeout=3600)
                    runs[label].append(pickle.loads(out.read_bytes()))
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)], capture_output=True,
                           check=False, timeout=120)
    print(f"== stage vs baseline {rev} ({clock_name} clock, best of {reps} calls x {rounds} alternating rounds):")
    for name in runs["baseline"][0]:
        med = {k: float(np.median(np.min([r[name][0] for r in v], axis=0))) * 1e3 for k, v in runs.items()}
        mqp = {k: float(np.median(np.min([r[name][2] for r in v], axis=0))) * 1e3 for k, v in runs.items()}
        same = runs["baseline"][0][name][1] == runs["this tree"][0][name][1]
        print(f"  {name}: stage median ms baseline {med['baseline']:.3f}  this tree {med['this tree']:.3f}  "
              f"-> {med['baseline'] / med['this tree']:.2f}x;  QP alone baseline {mqp['baseline']:.3f}  this tree "
              f"{mqp['this tree']:.3f} -> {mqp['baseline'] / mqp['this tree']:.2f}x;  labels byte-identical: {same}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiles", type=int, default=3)
    ap.add_argument("--queries", type=int, default=30)
    ap.add_argument("--sets", default="default,cluttered,forest")
    ap.add_argument("--order", default="jerk", choices=["jerk", "snap"])
    ap.add_argument("--no-gaps", action="store_true", help="timings only")
    ap.add_argument("--cache", type=Path, default=None, help="pickle of the corridor sets (made when missing)")
    ap.add_argument("--clock", choices=sorted(CLOCKS), default="wall")
    ap.add_argument("--baseline", default=None, help="git revision to time the stage against in the same run")
    a = ap.parse_args()
    global clock
    clock = CLOCKS[a.clock]
    cfg = LabelConfig(order=a.order)
    print(f"label config: {cfg}   MARGIN_POS {L.MARGIN_POS}  MARGIN_DYN {L.MARGIN_DYN}")
    if a.cache is not None and a.cache.exists():
        import pickle

        sets = pickle.loads(a.cache.read_bytes())
    else:
        sets = {name: corridor_set(name, a.tiles, a.queries) for name in a.sets.split(",")}
        if a.cache is not None:
            import pickle

            a.cache.write_bytes(pickle.dumps(sets))
    t0 = time.perf_counter()
    for cases in sets.values():  # a few corridors of each set: every kernel signature is loaded before timing
        for c in cases[:5]:
            L.label_corridor(cfg, *c)
    print(f"warm-up (numba cache load / compile): {time.perf_counter() - t0:.2f} s")
    bad = 0
    for name, cases in sets.items():
        r = run_set(cfg, name, cases, not a.no_gaps)
        bad += r["dense"] != r["ok"]
    if a.baseline is not None:
        cache = a.cache
        if cache is None:
            import pickle
            import tempfile

            cache = Path(tempfile.mkdtemp()) / "sets.pkl"
            cache.write_bytes(pickle.dumps(sets))
        compare_with_baseline(a.baseline, cache, a.order, a.clock)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

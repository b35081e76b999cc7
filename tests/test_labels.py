"""The labels stage: verified, near-optimal reference time allocations, or a reject reason."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import corridor_cases as cc
from allocgen.pipeline import labels as L
from allocgen.pipeline.config import LabelConfig
from allocgen.pipeline.minco import control_energy, minco_coeffs
from allocgen.pipeline.records import Label
from allocgen.pipeline.trajopt import lbfgs_params, optimize
from allocgen.pipeline.verify import verify_trajectory

CFG = LabelConfig()
SNAP = replace(LabelConfig(), order="snap")
P = np.polynomial.polynomial


def _max_abs_deriv(label: Label, j: int) -> float:
    out = 0.0
    for c, T in zip(label.coeffs, label.ref_times):
        t = np.linspace(0.0, T, 400)
        for a in range(3):
            out = max(out, float(np.abs(P.polyval(t, P.polyder(c[a], j))).max()))
    return out


def _check_label(cfg: LabelConfig, case: cc.Case, lab: Label) -> None:
    M = len(case.hpolys)
    assert isinstance(lab, Label), lab
    assert lab.ref_times.shape == (M,) and np.all(lab.ref_times > 0)
    assert lab.coeffs.shape == (M, 3, 2 * cfg.kappa)
    assert verify_trajectory(case.hpolys, case.start, case.goal, lab.ref_times, lab.coeffs, cfg.kappa,
                             cfg.v_max, cfg.a_max, cfg.j_max) is None
    assert lab.total_time == pytest.approx(lab.ref_times.sum(), rel=1e-12)
    assert lab.control_effort == pytest.approx(control_energy(lab.coeffs, lab.ref_times, cfg.kappa), rel=1e-9)
    assert lab.objective == pytest.approx(lab.control_effort + cfg.w_t * lab.total_time, rel=1e-12)
    assert lab.iterations > 0
    if lab.qp_feasible:
        # the QP keeps constraints only at samples and continuity to kappa-1: a relaxation of the label
        assert lab.qp_effort <= lab.control_effort * (1 + 2e-3) + 1e-6


@pytest.mark.parametrize("case", cc.hand_cases(3), ids=lambda c: c.name)
def test_hand_cases_jerk(case):
    _check_label(CFG, case, L.label_corridor(CFG, case.hpolys, case.start, case.goal))


@pytest.mark.parametrize("case", [cc.l_shape(4), cc.zigzag(4, 4), cc.slanted_chain(4, 0)], ids=lambda c: c.name)
def test_snap_cases(case):
    _check_label(SNAP, case, L.label_corridor(SNAP, case.hpolys, case.start, case.goal))


def test_random_chains_verified():
    rng = np.random.default_rng(2024)
    cases = [cc.random_chain(rng, nonrest=(k % 3 == 0), extra_faces=(6 if k % 2 else 0)) for k in range(24)]
    n_ok = 0
    qp_ok = 0
    for case in cases:
        lab = L.label_corridor(CFG, case.hpolys, case.start, case.goal)
        if isinstance(lab, str):
            assert lab in {"corridor_no_overlap", "start_outside_corridor", "goal_outside_corridor"} or lab.startswith(
                ("verify_", "optimizer_")), lab
            continue
        _check_label(CFG, case, lab)
        n_ok += 1
        qp_ok += lab.qp_feasible
    assert n_ok >= 22
    assert qp_ok == n_ok  # the fixed-time QP is feasible at every verified label


def _true_objective(cfg, case, q, T):
    c = minco_coeffs(case.start, case.goal, q, T, cfg.kappa)
    ok = verify_trajectory(case.hpolys, case.start, case.goal, T, c, cfg.kappa, cfg.v_max, cfg.a_max, cfg.j_max) is None
    return control_energy(c, T, cfg.kappa) + cfg.w_t * T.sum(), ok


@pytest.mark.parametrize("seed", [3, 5, 11])
def test_near_optimal_against_tight_solve(seed):
    """Gap to the same problem solved from the label with far more iterations and a tight tolerance, and from
    a different initial time allocation: < 0.5 %."""
    case = cc.random_chain(np.random.default_rng(seed))
    lab = L.label_corridor(CFG, case.hpolys, case.start, case.goal)
    assert isinstance(lab, Label)
    pb = L.problem(CFG, case.hpolys, case.start, case.goal, L.WEIGHTS)
    q0, T0 = L.initial_guess(CFG, case.hpolys, case.start, case.goal)
    best = np.inf
    for Tinit in (T0 * 0.6, T0 * 1.7):
        r = optimize(pb, q0, Tinit, lbfgs_params(5000, 1e-10))
        r = optimize(pb, r.q, r.T, lbfgs_params(5000, 1e-12))
        f, ok = _true_objective(CFG, case, r.q, r.T)
        if ok:
            best = min(best, f)
    assert np.isfinite(best)
    assert lab.objective <= best * 1.005


def test_velocity_limit_binds_on_long_straight_corridor():
    case = cc.straight(3, length=24.0, n=3)
    lab = L.label_corridor(CFG, case.hpolys, case.start, case.goal)
    _check_label(CFG, case, lab)
    vmax = _max_abs_deriv(lab, 1)
    assert 0.95 * CFG.v_max <= vmax <= CFG.v_max * (1 + 1e-3)
    # without the limit the same corridor would be flown faster
    loose = replace(CFG, v_max=100.0)
    free = L.label_corridor(loose, case.hpolys, case.start, case.goal)
    assert isinstance(free, Label) and _max_abs_deriv(free, 1) > 1.05 * CFG.v_max
    assert free.total_time < lab.total_time


def test_rejects_with_reasons():
    far = [cc.box([0, 0, 0], [2, 2, 2]), cc.box([3, 0, 0], [5, 2, 2])]
    assert L.label_corridor(CFG, far, cc.rest_state([1, 1, 1], 3), cc.rest_state([4, 1, 1], 3)) == "corridor_no_overlap"
    case = cc.l_shape(3)
    assert L.label_corridor(CFG, case.hpolys, cc.rest_state([9, 9, 9], 3), case.goal) == "start_outside_corridor"
    assert L.label_corridor(CFG, case.hpolys, case.start, cc.rest_state([9, 9, 9], 3)) == "goal_outside_corridor"
    fast = case.start.copy()
    fast[0, 1] = 2 * CFG.v_max
    assert L.label_corridor(CFG, case.hpolys, fast, case.goal) == "boundary_exceeds_limits"
    assert L.label_corridor(CFG, case.hpolys, case.start[:, :2], case.goal) == "bad_state_shape"
    # a budget too small to converge is reported, never emitted
    assert L.label_corridor(replace(CFG, max_iterations=3), case.hpolys, case.start, case.goal) == "optimizer_no_converge"


def test_deterministic():
    case = cc.zigzag(3, 5)
    a = L.label_corridor(CFG, case.hpolys, case.start, case.goal)
    b = L.label_corridor(CFG, case.hpolys, case.start, case.goal)
    assert np.array_equal(a.ref_times, b.ref_times) and np.array_equal(a.coeffs, b.coeffs)


def test_verify_catches_each_violation():
    case = cc.zigzag(3, 3)
    lab = L.label_corridor(CFG, case.hpolys, case.start, case.goal)
    args = (case.hpolys, case.start, case.goal)
    k = np.arange(6)
    lim = (CFG.v_max, CFG.a_max, CFG.j_max)
    assert verify_trajectory(*args, lab.ref_times, lab.coeffs, 3, *lim) is None
    # same path flown twice as fast (time scaled by 1/2): dynamic limits break, boundary still rest
    fast = lab.coeffs * 2.0 ** k[None, None, :]
    assert verify_trajectory(*args, lab.ref_times / 2, fast, 3, *lim) in {"verify_velocity", "verify_acceleration", "verify_jerk"}
    assert verify_trajectory(*args, lab.ref_times, lab.coeffs, 3, 0.5, *lim[1:]) == "verify_velocity"
    assert verify_trajectory(*args, lab.ref_times, lab.coeffs, 3, lim[0], 0.5, lim[2]) == "verify_acceleration"
    assert verify_trajectory(*args, lab.ref_times, lab.coeffs, 3, lim[0], lim[1], 0.5) == "verify_jerk"
    bad = lab.coeffs.copy()
    bad[1, 0, 0] += 0.01
    assert verify_trajectory(*args, lab.ref_times, bad, 3, *lim) == "verify_continuity"
    shifted = lab.coeffs.copy()
    shifted[:, 2, 0] += 5.0  # everything 5 m up: out of the corridor but continuous; boundary breaks first
    assert verify_trajectory(*args, lab.ref_times, shifted, 3, *lim) == "verify_boundary"
    up = (case.hpolys, case.start + np.array([[0], [0], [5.0]]) * (np.arange(3) == 0), case.goal + np.array([[0], [0], [5.0]]) * (np.arange(3) == 0))
    assert verify_trajectory(*up, lab.ref_times, shifted, 3, *lim) == "verify_corridor"


@pytest.mark.parametrize("n_boxes", [1, 2, 3])
def test_rest_to_rest_straight_line_matches_closed_form(n_boxes):
    """With no active limit, rest-to-rest min-jerk over a distance d costs 720 d^2 / T^5, so the optimal
    free total time is T* = (3600 d^2 / w_t)^(1/6), however many pieces the corridor has."""
    d = 8.0
    edges = np.linspace(-d / 2 - 0.5, d / 2 + 0.5, n_boxes + 1)
    hpolys = [cc.box([lo - 0.3 if i else lo, -1.0, -1.0], [hi + 0.3, 1.0, 1.0])
              for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:]))]
    start, goal = cc.rest_state([-d / 2, 0.2, 0.1], 3), cc.rest_state([d / 2, 0.2, 0.1], 3)
    lab = L.label_corridor(CFG, hpolys, start, goal)
    assert isinstance(lab, Label), lab
    T_star = (3600 * d**2 / CFG.w_t) ** (1 / 6)
    assert 1.875 * d / T_star < CFG.v_max  # the closed form is the constrained optimum too
    assert lab.total_time == pytest.approx(T_star, rel=2e-3)
    assert lab.control_effort == pytest.approx(720 * d**2 / T_star**5, rel=1e-2)
    assert lab.objective == pytest.approx(720 * d**2 / T_star**5 + CFG.w_t * T_star, rel=1e-3)


_FIRST_BUILD = r"""
import sys, tempfile
import numpy as np
from dataclasses import replace
sys.path.insert(0, "tests/fixtures")
import make_fixtures
from allocgen.pipeline.collision import CollisionModel
from allocgen.pipeline.config import SourceConfig, Workflow
from allocgen.pipeline.corridors import cover_path
from allocgen.pipeline.labels import label_corridor
from allocgen.pipeline.paths import plan_path
from allocgen.pipeline.queries import sample_queries
from allocgen.pipeline.rng import stream
from allocgen.pipeline.tiles import make_tiles
from allocgen.pipeline.warmup import cache_counts
src = SourceConfig(kind="random", name="cold", n_tiles=1)
wf = Workflow(name="cold", seed=99, sources=(src,))
size = np.asarray(wf.tile.size)
(tile,), _ = make_tiles(wf.tile, src, None, wf.seed, 0, 1)
model = CollisionModel.build(tile.points, size, wf.tile.grid_resolution, wf.tile.safety_radius)
labels = 0
for boundary in ("rest", "nonrest"):
    qc = replace(wf.queries, per_tile=4, boundary=boundary)
    queries, _ = sample_queries(qc, model, 3, 4.0, 6.0, stream(wf.seed, tile.tile_id, boundary), 0)
    for q in queries:
        path = plan_path(wf.path, model, q, stream(wf.seed, tile.tile_id, q.index, "paths"))
        corr = path if isinstance(path, str) else cover_path(wf.corridor, model.obstacles, size, wf.tile.safety_radius, path)
        lab = corr if isinstance(corr, str) else label_corridor(wf.label, corr.hpolys, q.start, q.goal)
        labels += not isinstance(lab, str)
from allocgen.pipeline.sources import load_source
with tempfile.TemporaryDirectory() as root:
    seq = make_fixtures.write_m3ed_sequence(root)["folder"]
    scan = SourceConfig(kind="m3ed", name="scan", path=seq, n_tiles=1, options={"max_range": 25})
    (scanned,), _ = make_tiles(wf.tile, scan, load_source(scan, "/"), wf.seed, 0, 1)
assert scanned.observed_fraction < 1.0
print(labels, *cache_counts())
"""


@pytest.mark.e2e
def test_warm_up_leaves_nothing_to_compile_for_a_first_build():
    """After `python -m pipeline.warmup` (what make runs after installing), a new process running every stage
    on another random tile and the tiles stage on a scanned M3ED-like map loads all kernels from numba's cache
    and compiles none (a cold first build compiled ~30 s)."""
    import os
    import subprocess

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(repo)}
    subprocess.run([sys.executable, "-m", "allocgen.pipeline.warmup"], cwd=repo, env=env, check=True, capture_output=True)
    out = subprocess.run([sys.executable, "-c", _FIRST_BUILD], cwd=repo, env=env, check=True, capture_output=True,
                         text=True).stdout.split()
    labels, hits, misses = map(int, out[-3:])
    assert labels > 0
    assert hits > 0 and misses == 0, f"{misses} kernels compiled in a first build after the warm-up"


def _cluttered_corridors(n_queries: int = 10):
    """Corridors of one cluttered random tile, made by the pipeline's own stages (faces bind in most of them)."""
    from allocgen.pipeline.collision import CollisionModel
    from allocgen.pipeline.config import SourceConfig, Workflow
    from allocgen.pipeline.corridors import cover_path
    from allocgen.pipeline.paths import plan_path
    from allocgen.pipeline.queries import sample_queries
    from allocgen.pipeline.rng import stream
    from allocgen.pipeline.tiles import make_tiles

    src = SourceConfig(kind="random", name="clutter", n_tiles=1,
                       options={"pillars": [10, 20], "boxes": [4, 10], "walls": [1, 3], "bars": [2, 6]})
    wf = Workflow(name="gap", seed=3, sources=(src,))
    size = np.asarray(wf.tile.size)
    (tile,), _ = make_tiles(wf.tile, src, None, wf.seed, 0, 1)
    model = CollisionModel.build(tile.points, size, wf.tile.grid_resolution, wf.tile.safety_radius)
    queries, _ = sample_queries(replace(wf.queries, per_tile=n_queries), model, 3, 4.0, 6.0,
                                stream(wf.seed, tile.tile_id, "queries"), 0)
    out = []
    for q in queries:
        path = plan_path(wf.path, model, q, stream(wf.seed, tile.tile_id, q.index, "paths"))
        corr = path if isinstance(path, str) else cover_path(wf.corridor, model.obstacles, size, wf.tile.safety_radius, path)
        if not isinstance(corr, str):
            out.append(cc.Case(f"clutter{q.index}", corr.hpolys, q.start, q.goal))
    return out


def test_labels_within_half_a_percent_of_the_untightened_optimum_on_cluttered_corridors():
    """The optimizer works inside a tightened corridor (MARGIN_POS); on pipeline corridors where faces bind that
    tightening costs objective. Against a tight re-solve of the true problem (no tightening, 10x budget, tol 1e-12,
    from the label), every label is within 0.5 % (with 1 cm of tightening about a quarter were not)."""
    cases = _cluttered_corridors()
    assert len(cases) >= 6
    for case in cases:
        lab = L.label_corridor(CFG, case.hpolys, case.start, case.goal)
        assert isinstance(lab, Label), lab
        P_ = np.polynomial.polynomial
        q = np.array([[P_.polyval(T, lab.coeffs[i, a]) for a in range(3)] for i, T in enumerate(lab.ref_times[:-1])])
        pb = L.problem(CFG, case.hpolys, case.start, case.goal, L.WEIGHTS, margin_pos=0.0, margin_dyn=0.0)
        best = lab.objective
        r = optimize(pb, q.reshape(-1, 3), lab.ref_times, lbfgs_params(10 * CFG.max_iterations, 1e-12))
        f, ok = _true_objective(CFG, case, r.q, r.T)
        if ok:
            best = min(best, f)
        assert lab.objective <= best * 1.005, f"{case.name}: {100 * (lab.objective / best - 1):.2f}% above the optimum"


def test_compiled_verifier_agrees_with_the_numpy_reference_near_the_bounds():
    """The compiled verifier decides on each polynomial's true maximum: on labels whose corridor faces and limits are
    moved across the trajectory by small random amounts (so maxima fall between grid points and right at the bounds),
    it returns exactly what the numpy reference (dense grid plus real roots of the derivative) returns, for any grid."""
    from allocgen.pipeline.verify import verify_trajectory_numpy

    rng = np.random.default_rng(8)
    seen = set()
    for k in range(10):
        case = cc.random_chain(rng, nonrest=k % 3 == 0, extra_faces=6 if k % 2 else 0)
        lab = L.label_corridor(CFG, case.hpolys, case.start, case.goal)
        assert isinstance(lab, Label)
        peaks = np.array([_max_abs_deriv(lab, j) for j in (1, 2, 3)])
        for trial in range(30):
            hp = [h.copy() for h in case.hpolys]
            if trial % 2:  # faces moved around the trajectory
                for h in hp:
                    h[:, 3] += rng.normal(0.0, 10 ** rng.uniform(-4, -1.5), len(h))
                lim = np.array([CFG.v_max, CFG.a_max, CFG.j_max])
            else:  # limits right at the trajectory's own peaks
                lim = peaks * (1 + rng.normal(0.0, 10 ** rng.uniform(-5, -2), 3))
            ref = verify_trajectory_numpy(hp, case.start, case.goal, lab.ref_times, lab.coeffs, 3, *lim)
            seen.add(ref)
            for n_dense in (3, 32, 200):
                assert verify_trajectory(hp, case.start, case.goal, lab.ref_times, lab.coeffs, 3, *lim,
                                         n_dense=n_dense) == ref
    assert {None, "verify_corridor"} <= seen and len(seen) >= 3

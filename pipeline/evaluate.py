"""The benchmark's official scorer: the paper's Table II for any time allocation of a dataset's corridors.

A predicted allocation is scored the way the paper uses it online: the fixed-time QP (Problem 2, `pipeline.qp`)
with those durations, the limits, N_res and order from the shard's root attributes and the boundary states
from the sample; then the project's independent verifier (`pipeline.verify`) checks the QP's trajectory over
every piece's whole interval at the labeler's tolerance (`labels.VERIFY_TOL`). Per sample:

- success: the QP solved (its own direct check of every constraint at its N_res samples per piece: what the
  labeler stores as `qp_feasible`) and the verifier passed, where a QP trajectory that leaves the corridor or a
  limit between its samples is solved again at 2 N_res - 1 samples per piece, up to REFINE_ROUNDS times, as a
  planner re-solves a trajectory that failed its check (`refinements` counts them; the reference labels'
  durations, which a verified trajectory flies, passed on every demo and benchmark problem). A prediction whose
  segment count differs from the corridor's fails with "wrong_segment_count" (no QP is run); a QP that fails, or
  stops at its iteration budget, fails with "qp_<status>" (e.g. "qp_maximum_iterations_reached",
  "qp_primal_infeasible"); a trajectory that still leaves the corridor or a limit after the re-solves (or whose
  denser QP has no solution) fails with the verifier's code ("verify_corridor", ...).
- control effort ∫‖d^κx/dt^κ‖² dt of the QP's solution, total time ΣΔt, objective = effort + w_t·ΣΔt,
  and the CPU milliseconds of QP + verification (plus the model's inference time when the predictions give
  `inference_ms`, as the paper's AllocNet row counts it).
- the objective ratio to the reference label: objective / (qp_effort + w_t·total_time) of the stored label,
  over the samples both solve (the label "solves" where the labeler's QP at the reference times did,
  `qp_feasible`); shards without the stored `qp_effort` get the reference scored in the same run.

Aggregates (per environment and overall, `Aggregate`): Succ. Rate, QP solved rate (the paper's criterion at N_res,
without the continuous check), Min Control (mean effort of the successes), Traj. Time (mean total time of the
successes), Comp. Time (median and p95 ms of the problems a QP ran on, re-solves included), mean objective
ratio, failures by reason, and how many successes needed re-solves.

Solver: the same problem (`qp.formulate`), the same direct check and coefficients (`qp.recover`) and the same
constraint generation, solved by DAQP's dual active-set method (`qp.solve_active_set`, solver="daqp", the
default) instead of OSQP's ADMM (solver="osqp", the labeler's): on the demo's corridors at 0.7x-1.3x the
reference times both gave the same successes and QP-solved sets and efforts within 6e-5 (before the re-solves;
with them OSQP succeeds on one of 281 fewer at 0.8x), at 1/7 to 1/12 of the CPU time (OSQP's iterations were
85 % of the scorer's time; tests/bench/bench_evaluate.py), and DAQP stays exact
on long durations where OSQP fails its own check (10 s segments and more). Either runs with an iteration limit
of 10,000 (SCORER_SETTINGS; OSQP cold-started at the reference times needs more than the labeler's 4000 on 2 of the demo's
corridors: the labeler warm-starts from the label, a prediction has no trajectory to start from).

Python API (what a trainer calls; the CLI is `allocgen evaluate`):

    from allocgen.pipeline.evaluate import score, score_baseline
    from allocgen.storage.predictions import write_predictions, read_predictions, dataset_fingerprint
    from allocgen.storage.problems import sample_keys
    keys = [sample_keys("data/demo")[i] for i in batch["index"]]            # the reader's global sample numbers
    report = score("data/demo", keys, times, split="test", protocol="random")   # -> Report
    report.overall.succ_rate, report.by_environment["forest"].min_control, report.to_json(), report.table()
    write_predictions("pred.npz", keys, times, dataset=dataset_fingerprint("data/demo"))
    report = score_baseline("data/demo", "trapezoid", split="test")

`keys` are sample names `SHARD_ID:ROW` (every sample of the split must have one; keys of other splits are
not scored, their times are still checked), `times` (N, M_max) seconds zero-padded like `traj_times`. Bad input
raises PredictionsError (one line); a dataset the reader refuses raises ShardReadError. Nothing is written anywhere.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from allocgen.pipeline.labels import VERIFY_TOL
from allocgen.pipeline.polytope import chebyshev_center_fast
from allocgen.pipeline.qp import OSQPSettings, QPProblem, fixed_time_qp
from allocgen.pipeline.verify import verify_trajectory
from allocgen.storage.predictions import PredictionsError, check_times, dataset_fingerprint, parse_key, read_predictions
from allocgen.storage.problems import Limits, ShardRows, SplitSamples, read_rows, split_samples

SCORER_SETTINGS = OSQPSettings(max_iter=10000)  # iteration limit of either solver
SOLVERS = ("daqp", "osqp")
BASELINES = ("reference", "distance", "trapezoid", "mean")
ENV_ORDER = ("sim", "forest", "urban", "indoor", "other")
MIN_BASELINE_TIME = 0.01  # s: floor of a geometric baseline's segment (two overlap centres may nearly coincide)


class EmptySplit(ValueError):
    """The split to score has no samples (e.g. the paper's protocol on a dataset without urban or indoor tiles)."""


@dataclass
class SampleScore:
    """One scored prediction (module docstring). Floats are nan where they do not apply (a failure's effort)."""

    key: str
    environment: str
    n_segments: int  # the corridor's
    predicted_segments: int
    success: bool
    reason: str | None  # None on success
    qp_solved: bool
    control_effort: float
    total_time: float  # of the prediction (its first n_segments durations)
    objective: float
    ms: float  # CPU ms of QP + verification (0 when no QP ran)
    qp_ran: bool
    qp_iterations: int
    ref_objective: float  # the label's QP objective (nan when the labeler's QP failed)
    ratio: float  # objective / ref_objective when both solve, else nan
    inference_ms: float = 0.0  # the model's time for this sample, when the predictions say (Comp. Time adds it)
    refinements: int = 0  # re-solves at denser samples until the verifier passed (score_problem)


@dataclass
class Aggregate:
    """Table II's numbers over a set of samples (None where no sample qualifies)."""

    n: int
    n_success: int
    succ_rate: float | None
    qp_solved_rate: float | None
    min_control: float | None
    traj_time: float | None
    comp_ms_median: float | None  # QP + verification + inference (when given), over the problems a QP ran on
    comp_ms_p95: float | None
    objective_ratio: float | None
    n_ratio: int
    failures: dict[str, int] = field(default_factory=dict)
    n_refined: int = 0  # successes whose QP was re-solved at denser samples (score_problem)


@dataclass
class Report:
    """A scored allocation: per sample, per environment, overall, and what was scored on which data."""

    name: str
    dataset: str
    fingerprint: str
    split: str
    protocol: str
    samples: list[SampleScore]
    by_environment: dict[str, Aggregate]
    overall: Aggregate
    limits: dict[str, Any]
    solver: str = "daqp"

    def to_json(self) -> dict[str, Any]:
        """Every number (JSON-able: nan becomes None)."""
        def clean(v: Any) -> Any:
            if isinstance(v, float) and not np.isfinite(v):
                return None
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, list):
                return [clean(x) for x in v]
            return v

        return clean({"name": self.name, "dataset": self.dataset, "fingerprint": self.fingerprint, "split": self.split,
                      "protocol": self.protocol, "solver": self.solver, "limits": self.limits, "overall": asdict(self.overall),
                      "by_environment": {k: asdict(v) for k, v in self.by_environment.items()},
                      "samples": [asdict(s) for s in self.samples]})

    def table(self) -> str:
        """The paper's Table II layout: a row per environment and one for all, the metrics as columns."""
        head = ["Env.", "N", "Min Control", "Traj. Time (s)", "Comp. Time (ms) med/p95", "Succ. Rate", "QP solved",
                "Obj. ratio"]

        def f(v: float | None, fmt: str) -> str:
            return "-" if v is None else format(v, fmt)

        rows = []
        for env, a in [*self.by_environment.items(), ("all", self.overall)]:
            comp = "-" if a.comp_ms_median is None else f"{a.comp_ms_median:.2f} / {a.comp_ms_p95:.2f}"
            rows.append([env, str(a.n), f(a.min_control, ".2f"), f(a.traj_time, ".2f"), comp, f(a.succ_rate, ".3f"),
                         f(a.qp_solved_rate, ".3f"), f(a.objective_ratio, ".4f")])
        widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
        line = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
        out = [f"{self.name} on {self.dataset} ({self.split} split, protocol {self.protocol}, QP solver {self.solver})", line(head),
               "  ".join("-" * w for w in widths)] + [line(r) for r in rows]
        fails = ", ".join(f"{k} {v}" for k, v in sorted(self.overall.failures.items(), key=lambda kv: -kv[1]))
        out.append(f"failures: {fails or 'none'}")
        return "\n".join(out)


def _reason(status: str) -> str:
    return "qp_" + "_".join(status.replace("-", " ").split())


REFINE_ROUNDS = 4  # N_res -> 2 N_res - 1 per round: up to 16x the samples per piece


def score_problem(hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray, times: np.ndarray, limits: Limits,
                  settings: OSQPSettings = SCORER_SETTINGS, solver: str = "daqp") -> tuple[str | None, bool, float, int, int]:
    """Score one corridor at durations `times` (len == its segment count): (failure reason or None, QP solved,
    QP effort, solver iterations, refinements). Never raises on a bad problem: an exception of the solver is a
    failure.

    The QP constrains N_res samples per piece; where the verifier finds its trajectory leaving the corridor or a
    limit between them, the QP is solved again at 2 N_res - 1 samples (the old ones kept), up to REFINE_ROUNDS
    times, as an online planner re-solves a trajectory that failed its check: the durations are what is scored
    (durations a verified trajectory flies, e.g. the reference labels', passed on every demo and benchmark
    problem). `refinements` counts the re-solves; a failure names the densest QP's verifier code."""
    n_res, iterations, last, error = int(limits.n_res), 0, None, ""
    for refinement in range(REFINE_ROUNDS + 1):
        try:
            q = fixed_time_qp(QPProblem.of(hpolys, start, goal, times, limits.kappa, limits.v_max, limits.a_max,
                                           limits.j_max, n_res), settings=settings, solver=solver)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
            q, error = None, f"qp_error: {type(e).__name__}"
        if q is not None:
            iterations += q.iterations
        if q is None or not q.feasible or q.coeffs is None:
            if last is not None:  # solved with fewer samples, none of them verified: the verifier's failure
                return last, True, float("nan"), iterations, refinement
            if q is None:
                return error, False, float("nan"), iterations, 0
            why = "qp_check_failed" if q.status in ("solved", "solved inaccurate") else _reason(q.status)
            return why, False, float("nan"), iterations, 0
        code = verify_trajectory(hpolys, start, goal, times, q.coeffs, limits.kappa, limits.v_max, limits.a_max,
                                 limits.j_max, tol=VERIFY_TOL)
        if code is None:
            return None, True, float(q.effort), iterations, refinement
        last = code
        n_res = 2 * n_res - 1
    return last, True, float("nan"), iterations, REFINE_ROUNDS


def score_rows(rows: ShardRows, times: np.ndarray, counts: np.ndarray | None = None,
               settings: OSQPSettings = SCORER_SETTINGS, solver: str = "daqp") -> list[SampleScore]:
    """Score the predictions `times` (n, M_max) of the rows of one shard (pure: the rows are already read).

    `counts`: the predicted segment counts (default: leading positive entries of each row)."""
    lim = rows.limits
    fl = rows.fields
    if counts is None:
        counts = np.argmin(np.concatenate([times > 0, np.zeros((len(times), 1), bool)], axis=1), axis=1)
    ref_eff = fl.get("qp_effort")
    out = []
    for i, r in enumerate(rows.rows.tolist()):
        M = int(fl["n_segments"][i])
        m = int(counts[i])
        key = f"{rows.shard_id}:{r}"
        T = np.asarray(times[i, :m], np.float64)
        total = float(T.sum())
        start = fl["start"][i].astype(np.float64)
        goal = fl["goal"][i].astype(np.float64)
        hp = rows.corridor(i)
        if ref_eff is not None:
            ref_obj = (float(ref_eff[i]) + lim.w_t * float(fl["total_time"][i])) if bool(fl["qp_feasible"][i]) else float("nan")
        else:  # no stored QP effort: the reference scored here, by the same code
            Tr = fl["ref_times"][i, :M].astype(np.float64)
            why_r, _, eff_r, _, _ = score_problem(hp, start, goal, Tr, lim, settings, solver)
            ref_obj = eff_r + lim.w_t * float(Tr.sum()) if why_r is None else float("nan")
        if m != M:
            out.append(SampleScore(key, rows.environment[i], M, m, False, "wrong_segment_count", False, float("nan"),
                                   total, float("nan"), 0.0, False, 0, ref_obj, float("nan")))
            continue
        t0 = time.process_time()
        why, solved, effort, iters, refined = score_problem(hp, start, goal, T, lim, settings, solver)
        ms = (time.process_time() - t0) * 1e3
        ok = why is None
        obj = effort + lim.w_t * total if solved else float("nan")
        ratio = obj / ref_obj if ok and np.isfinite(ref_obj) and ref_obj > 0 else float("nan")
        out.append(SampleScore(key, rows.environment[i], M, m, ok, why, solved, effort if ok else float("nan"), total,
                               obj if ok else float("nan"), ms, True, iters, ref_obj, ratio, refinements=refined))
    return out


def aggregate(scores: Sequence[SampleScore]) -> Aggregate:
    """Table II's numbers over `scores` (module docstring)."""
    n = len(scores)
    ok = [s for s in scores if s.success]
    ran = [s.ms + s.inference_ms for s in scores if s.qp_ran]
    ratios = [s.ratio for s in ok if np.isfinite(s.ratio)]
    return Aggregate(
        n=n, n_success=len(ok), succ_rate=len(ok) / n if n else None,
        qp_solved_rate=sum(s.qp_solved for s in scores) / n if n else None,
        min_control=float(np.mean([s.control_effort for s in ok])) if ok else None,
        traj_time=float(np.mean([s.total_time for s in ok])) if ok else None,
        comp_ms_median=float(np.median(ran)) if ran else None,
        comp_ms_p95=float(np.percentile(ran, 95)) if ran else None,
        objective_ratio=float(np.mean(ratios)) if ratios else None, n_ratio=len(ratios),
        failures=dict(Counter(s.reason for s in scores if s.reason is not None)),
        n_refined=sum(1 for s in ok if s.refinements))


def _report(name: str, samples: SplitSamples, scores: list[SampleScore], limits: Limits | None, solver: str) -> Report:
    envs = sorted({s.environment for s in scores}, key=lambda e: (ENV_ORDER.index(e) if e in ENV_ORDER else 99, e))
    return Report(name=name, dataset=str(samples.folder), fingerprint=dataset_fingerprint(samples.folder),
                  split=samples.split, protocol=samples.protocol, samples=scores,
                  by_environment={e: aggregate([s for s in scores if s.environment == e]) for e in envs},
                  overall=aggregate(scores), limits=asdict(limits) if limits is not None else {}, solver=solver)


def _score_split(name: str, samples: SplitSamples, times_of: Callable[[ShardRows], tuple[np.ndarray, np.ndarray]],
                 settings: OSQPSettings, solver: str) -> Report:
    if solver not in SOLVERS:
        raise ValueError(f"solver {solver!r}: expected one of {', '.join(SOLVERS)}")
    if samples.n_samples == 0:
        why = "; the paper's test split is every urban and indoor tile" if samples.protocol == "paper" else ""
        raise EmptySplit(f"{samples.folder}: the {samples.split} split of protocol {samples.protocol} has no samples{why}")
    scores: list[SampleScore] = []
    limits = None
    for sid in samples.shard_ids:
        rows = samples.selected.get(sid)
        if rows is None or len(rows) == 0:
            continue
        sr = read_rows(samples, sid, rows)
        limits = sr.limits
        t, c = times_of(sr)
        scores += score_rows(sr, t, c, settings, solver)
    return _report(name, samples, scores, limits, solver)


def score(dataset_dir: Path | str, keys: Sequence[str], times: np.ndarray, split: str = "test",
          protocol: str = "random", name: str = "predictions", dataset: str | None = None,
          n_segments: np.ndarray | None = None, settings: OSQPSettings = SCORER_SETTINGS,
          samples: SplitSamples | None = None, solver: str = "daqp",
          inference_ms: np.ndarray | float | None = None) -> Report:
    """Score predicted durations `times` (N, M_max) of the samples `keys` (SHARD_ID:ROW) on a split.

    Every sample of the split needs exactly one key (keys of other splits are ignored); `dataset`, when given, must
    be the dataset's fingerprint (`storage.predictions.dataset_fingerprint`). PredictionsError (one line) else;
    EmptySplit when the split has no samples. `samples`: the split, if already read (`split_samples`).
    `inference_ms`: the model's milliseconds per sample ((N,) or one number), added to Comp. Time."""
    where = str(name)
    if samples is None:
        samples = split_samples(dataset_dir, split, protocol)
    keys = [str(k) for k in keys]
    times = np.asarray(times)
    if times.ndim != 2 or times.shape[0] != len(keys) or times.dtype.kind not in "fiu":
        raise PredictionsError(f"{where}: times: shape {times.shape} of {times.dtype}, expected ({len(keys)}, "
                               f"{samples.M_max}) floats (one row per key)")
    if times.shape[1] != samples.M_max:
        raise PredictionsError(f"{where}: times: {times.shape[1]} columns, the dataset's M_max is {samples.M_max} "
                               "(zero-pad every row to M_max, like traj_times)")
    times = np.ascontiguousarray(times, dtype=np.float64)
    counts = check_times(times, keys, where, None if n_segments is None else np.asarray(n_segments, np.int64).reshape(-1))
    fp = dataset_fingerprint(dataset_dir)
    if dataset is not None and dataset != fp:
        raise PredictionsError(f"{where}: dataset: made for another dataset (fingerprint {dataset[:40]}..., "
                               f"{dataset_dir} has {fp[:40]}...)")
    size = dict(zip(samples.shard_ids, samples.shard_counts.tolist()))
    index: dict[str, int] = {}
    for i, k in enumerate(keys):
        parsed = parse_key(k)
        if parsed is None:
            raise PredictionsError(f"{where}: keys row {i}: {k[:80]!r} is not a sample key SHARD_ID:ROW (e.g. sim-0000:3)")
        sid, row = parsed
        if sid not in size:
            raise PredictionsError(f"{where}: keys row {i}: {k}: unknown sample (no shard {sid!r} in {dataset_dir})")
        if row >= size[sid]:
            raise PredictionsError(f"{where}: keys row {i}: {k}: unknown sample (shard {sid} has {size[sid]} samples)")
        if k in index:
            raise PredictionsError(f"{where}: keys row {i}: {k}: duplicate key (also row {index[k]})")
        index[k] = i
    wanted = samples.keys()
    missing = [k for k in wanted if k not in index]
    if missing:
        raise PredictionsError(f"{where}: keys: no prediction for sample {missing[0]} of the {split} split "
                               f"({len(missing)} of its {len(wanted)} samples missing)")

    inf = None
    if inference_ms is not None:
        inf = np.broadcast_to(np.asarray(inference_ms, np.float64), (len(keys),)) if np.ndim(inference_ms) == 0 \
            else np.asarray(inference_ms, np.float64)
        bad = np.flatnonzero(~(np.isfinite(inf) & (inf >= 0))) if inf.shape == (len(keys),) else np.array([-1])
        if len(bad):
            what = f"row {bad[0]} (key {keys[bad[0]]}): {inf[bad[0]]}" if bad[0] >= 0 else f"shape {np.shape(inference_ms)}"
            raise PredictionsError(f"{where}: inference_ms {what}: expected ({len(keys)},) finite milliseconds >= 0")

    def times_of(sr: ShardRows) -> tuple[np.ndarray, np.ndarray]:
        at = np.array([index[f"{sr.shard_id}:{r}"] for r in sr.rows.tolist()], np.int64)
        return times[at], counts[at]

    rep = _score_split(name, samples, times_of, settings, solver)
    if inf is None:
        return rep
    for sc in rep.samples:
        sc.inference_ms = float(inf[index[sc.key]])
    return _report(name, samples, rep.samples, Limits(**rep.limits), solver)


def score_file(dataset_dir: Path | str, predictions: Path | str, split: str = "test", protocol: str = "random",
               settings: OSQPSettings = SCORER_SETTINGS, solver: str = "daqp") -> Report:
    """Score a predictions file (storage.predictions' format); PredictionsError for a bad file."""
    samples = split_samples(dataset_dir, split, protocol)
    p = read_predictions(predictions, max_segments=samples.M_max)
    return score(dataset_dir, p.keys, p.times, split, protocol, name=str(predictions), dataset=p.dataset,
                 n_segments=p.n_segments, settings=settings, samples=samples, solver=solver, inference_ms=p.inference_ms)


# -- baselines --------------------------------------------------------------------------------------------


def segment_points(hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """(M+1, 3): the start, the Chebyshev centre of each overlap of consecutive polytopes, the goal; the distance
    baseline's segment i is the straight line between points i and i+1 (what a planner's waypoint guess flies)."""
    M = len(hpolys)
    pts = np.empty((M + 1, 3))
    pts[0], pts[M] = start[:, 0], goal[:, 0]
    for i in range(M - 1):
        H = np.ascontiguousarray(np.concatenate([hpolys[i], hpolys[i + 1]]))
        x0 = start[:, 0] + (i + 1) / M * (goal[:, 0] - start[:, 0])
        pts[i + 1] = chebyshev_center_fast(H, x0)[0]
    return pts


def trapezoid_time(length: np.ndarray, v_max: float, a_max: float) -> np.ndarray:
    """Duration of a rest-to-rest trapezoidal (or, when too short to reach v_max, triangular) velocity profile."""
    length = np.asarray(length, np.float64)
    cruise = length >= v_max * v_max / a_max
    return np.where(cruise, length / v_max + v_max / a_max, 2.0 * np.sqrt(np.maximum(length, 0.0) / a_max))


def baseline_rows(name: str, rows: ShardRows, segment_means: np.ndarray | None = None) -> np.ndarray:
    """Durations (n, M_max) of a baseline on the rows of one shard, each with the corridor's segment count.

    reference: the stored labels. distance: segment length / v_max; trapezoid: rest-to-rest trapezoidal profile
    time under v_max, a_max (lengths from `segment_points`; both floored at MIN_BASELINE_TIME); mean:
    `segment_means[i]` for segment i (the train split's mean reference time of segment index i)."""
    fl, lim = rows.fields, rows.limits
    n, M_max = len(rows.rows), lim.M_max
    out = np.zeros((n, M_max))
    for i in range(n):
        M = int(fl["n_segments"][i])
        if name == "reference":
            out[i, :M] = fl["ref_times"][i, :M]
        elif name == "mean":
            assert segment_means is not None
            out[i, :M] = segment_means[:M]
        elif name in ("distance", "trapezoid"):
            pts = segment_points(rows.corridor(i), fl["start"][i].astype(np.float64), fl["goal"][i].astype(np.float64))
            length = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            t = length / lim.v_max if name == "distance" else trapezoid_time(length, lim.v_max, lim.a_max)
            out[i, :M] = np.maximum(t, MIN_BASELINE_TIME)
        else:
            raise ValueError(f"baseline {name!r}: expected one of {', '.join(BASELINES)}")
    return out


def train_segment_means(dataset_dir: Path | str, protocol: str = "random") -> np.ndarray:
    """(M_max,) mean reference duration of each segment index over the train split's samples that have it
    (an index no train sample reaches gets the mean of all train segments)."""
    samples = split_samples(dataset_dir, "train", protocol)
    total = np.zeros(samples.M_max)
    count = np.zeros(samples.M_max)
    for sid, rows in samples.selected.items():
        if len(rows) == 0:
            continue
        sr = read_rows(samples, sid, rows)
        t = sr.fields["ref_times"].astype(np.float64)
        used = np.arange(samples.M_max)[None, :] < sr.fields["n_segments"][:, None]
        total += np.where(used, t, 0).sum(axis=0)
        count += used.sum(axis=0)
    if count.sum() == 0:
        raise PredictionsError(f"{dataset_dir}: baseline mean: the train split of protocol {protocol} has no samples")
    overall = total.sum() / count.sum()
    return np.where(count > 0, total / np.maximum(count, 1), overall)


def score_baseline(dataset_dir: Path | str, name: str, split: str = "test", protocol: str = "random",
                   settings: OSQPSettings = SCORER_SETTINGS, solver: str = "daqp") -> Report:
    """Score a shipped baseline (BASELINES) by the same code as a predictions file."""
    if name not in BASELINES:
        raise ValueError(f"baseline {name!r}: expected one of {', '.join(BASELINES)}")
    means = train_segment_means(dataset_dir, protocol) if name == "mean" else None
    samples = split_samples(dataset_dir, split, protocol)

    def times_of(sr: ShardRows) -> tuple[np.ndarray, np.ndarray]:
        return baseline_rows(name, sr, means), sr.fields["n_segments"].astype(np.int64)

    return _score_split(f"baseline {name}", samples, times_of, settings, solver)


__all__ = ["BASELINES", "SCORER_SETTINGS", "SOLVERS", "Aggregate", "EmptySplit", "Report", "SampleScore", "aggregate", "baseline_rows",
           "score", "score_baseline", "score_file", "score_problem", "score_rows", "segment_points",
           "train_segment_means", "trapezoid_time"]

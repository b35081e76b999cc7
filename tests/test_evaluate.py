"""The benchmark's scorer (`allocgen evaluate`, pipeline.evaluate) on a real small build: the reference labels score
as the labeler checked them, worse allocations score worse, every failure is counted with its reason, and every
bad predictions file is one line and exit 2 with nothing written into the dataset."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from allocgen.pipeline import evaluate
from allocgen.pipeline.evaluate import (
    EmptySplit,
    score,
    score_baseline,
    score_file,
    train_segment_means,
    trapezoid_time,
)
from allocgen.pipeline.qp import OSQPSettings, QPProblem, fixed_time_qp
from allocgen.storage.predictions import (
    PredictionsError,
    dataset_fingerprint,
    read_predictions,
    write_predictions,
)
from allocgen.storage.problems import Limits, read_rows, sample_keys, split_samples
from helpers import build_dataset, cli, one_line_error, random_workflow, samples_by_shard

pytestmark = pytest.mark.e2e
WORKFLOW = random_workflow("evalds", seed=5, n_tiles=4, per_tile=5, tiles_per_shard=2, corridor={"max_segments": 3})


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    return build_dataset(tmp_path_factory.mktemp("evaluate"), WORKFLOW)


@pytest.fixture(scope="module")
def reference(ds):
    """Every sample's key and reference times (all splits), in manifest order, and the stored /samples."""
    s = split_samples(ds, "all")
    keys, times = [], []
    for sid, rows in s.selected.items():
        r = read_rows(s, sid, rows)
        keys += [f"{sid}:{x}" for x in rows.tolist()]
        times.append(r.fields["ref_times"].astype(np.float64))
    return keys, np.concatenate(times), samples_by_shard(ds)


@pytest.fixture(scope="module")
def ref_report(ds):
    return score_baseline(ds, "reference", split="all")


def _stored(stored, key, name):
    sid, row = key.split(":")
    return stored[sid][name][int(row)]


def _tree(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


def test_reference_scores_what_the_labeler_checked(ref_report, reference):
    keys, _, stored = reference
    o = ref_report.overall
    assert o.n == len(keys) >= 8
    assert o.qp_solved_rate == 1.0  # every label is qp_feasible, and the scorer's QP agrees
    assert all(_stored(stored, k, "qp_feasible") for k in keys)
    assert o.succ_rate == 1.0, o.failures  # a QP leaving the corridor between its samples is re-solved denser
    assert o.objective_ratio == pytest.approx(1.0, abs=1e-5) and o.n_ratio == o.n
    assert o.comp_ms_median is not None and o.comp_ms_p95 >= o.comp_ms_median > 0


def _box(lo: list[float], hi: list[float]) -> np.ndarray:
    return np.array([[*(np.eye(3)[k] * sign), hi[k] if sign > 0 else -lo[k]] for k in range(3) for sign in (1, -1)])


@pytest.mark.parametrize("rounds", [0, evaluate.REFINE_ROUNDS])
def test_a_qp_leaving_the_corridor_between_its_samples_is_solved_again_at_denser_samples(rounds, monkeypatch):
    """An L of two 0.3 m channels at N_res = 3: the QP's trajectory cuts the corner between its samples (the
    verifier fails it); solved again at 5, 9, 17 samples per piece it stays inside (the verifier passes), at an
    effort no lower than the coarse QP's. Without the re-solves the same durations fail."""
    monkeypatch.setattr(evaluate, "REFINE_ROUNDS", rounds)
    w = 0.3
    corridor = [_box([0, 0, 0], [4, w, 1]), _box([4 - w, 0, 0], [4, 4, 1])]
    start, goal = np.zeros((3, 3)), np.zeros((3, 3))
    start[:, 0], goal[:, 0] = [w / 2, w / 2, 0.5], [4 - w / 2, 3.8, 0.5]
    lim = Limits(kappa=3, v_max=4.0, a_max=6.0, j_max=8.0, n_res=3, w_t=17.5, M_max=5)
    times = np.array([3.0, 3.0])
    coarse = fixed_time_qp(QPProblem.of(corridor, start, goal, times, 3, 4.0, 6.0, 8.0, 3), solver="daqp")
    assert coarse.feasible
    why, solved, effort, _, refinements = evaluate.score_problem(corridor, start, goal, times, lim)
    assert solved
    if rounds:
        assert why is None and 1 <= refinements <= rounds and effort >= coarse.effort
    else:
        assert why == "verify_corridor" and refinements == 0


def test_both_qp_solvers_agree(ds, reference, ref_report):
    keys, times, _ = reference
    for scale in (0.8, 1.0):
        a = score(ds, keys, times * scale, split="all", solver="daqp")
        b = score(ds, keys, times * scale, split="all", solver="osqp")
        assert [s.success for s in a.samples] == [s.success for s in b.samples]
        assert [s.qp_solved for s in a.samples] == [s.qp_solved for s in b.samples]
        np.testing.assert_allclose([s.control_effort for s in a.samples], [s.control_effort for s in b.samples], rtol=1e-5)


def test_long_durations_scale_exactly(ds, reference):
    """Equal durations c on every segment of a rest-to-rest corridor: once the limits are slack, the QP's path does
    not depend on c (time scaling) and its effort scales as c^(1-2 kappa); the solver must see that at any c, though
    the energy's scale shrinks by 1e-10 from c = 30 to c = 3000 (DAQP's tolerances are absolute: the problem is
    rescaled to its solution's order; the unscaled solve failed its check from c ~ 100)."""
    keys, times, _ = reference
    reps = {c: score(ds, keys, np.where(times > 0, c, 0.0), split="all") for c in (30.0, 3000.0)}
    a, b = reps[30.0], reps[3000.0]
    assert a.overall.n_success > 0 and "qp_check_failed" not in b.overall.failures
    assert [s.success for s in a.samples] == [s.success for s in b.samples]
    ok = [i for i, s in enumerate(a.samples) if s.success]
    ea = np.array([a.samples[i].control_effort for i in ok])
    eb = np.array([b.samples[i].control_effort for i in ok])
    np.testing.assert_allclose(eb / ea, 100.0 ** (1 - 2 * 3), rtol=1e-4)


def test_min_control_is_the_stored_qp_effort_and_at_most_the_label_effort(ref_report, reference):
    _, _, stored = reference
    by_key = {s.key: s for s in ref_report.samples}
    eff = np.array([s.control_effort for s in by_key.values()])
    qp = np.array([_stored(stored, k, "qp_effort") for k in by_key], np.float64)
    label = np.array([_stored(stored, k, "control_effort") for k in by_key], np.float64)
    np.testing.assert_allclose(eff, qp, rtol=2e-6)  # float32 storage of the labeler's own QP effort
    assert ref_report.overall.min_control == pytest.approx(float(np.mean(qp)), rel=2e-6)
    # the stored control_effort is the optimizer's trajectory; the QP at the same times is never worse
    assert np.all(eff <= label * (1 + 2e-6))
    tt = np.array([_stored(stored, k, "total_time") for k in by_key], np.float64)
    assert ref_report.overall.traj_time == pytest.approx(float(np.mean(tt)), rel=1e-6)


def test_scaled_times_lower_success_and_failures_have_reasons(ds, reference, ref_report):
    keys, times, _ = reference
    fast = score(ds, keys, times * 0.7, split="all")
    assert fast.overall.succ_rate < ref_report.overall.succ_rate
    reasons = {s.reason for s in fast.samples if not s.success}
    assert reasons and all(r.startswith(("qp_", "verify_")) for r in reasons), reasons
    assert sum(fast.overall.failures.values()) == fast.overall.n - fast.overall.n_success


def test_wrong_segment_count_fails_that_sample_only(ds, reference, ref_report):
    keys, times, _ = reference
    t = times.copy()
    multi = [i for i in range(len(keys)) if (t[i] > 0).sum() >= 2]
    assert len(multi) >= 2
    fewer, more = multi[0], multi[1]
    m = int((t[fewer] > 0).sum())
    t[fewer, m - 1] = 0.0  # one segment fewer
    if int((t[more] > 0).sum()) < t.shape[1]:
        t[more, int((t[more] > 0).sum())] = 1.0  # one beyond the corridor: a failure, not an input error
    rep = score(ds, keys, t, split="all")
    by_key = {s.key: s for s in rep.samples}
    assert by_key[keys[fewer]].reason == "wrong_segment_count" and by_key[keys[fewer]].predicted_segments == m - 1
    changed = {keys[fewer]}
    if int((times[more] > 0).sum()) < t.shape[1]:
        assert by_key[keys[more]].reason == "wrong_segment_count"
        changed.add(keys[more])
    ref = {s.key: s for s in ref_report.samples}
    assert all(by_key[k].success == ref[k].success for k in by_key if k not in changed)
    assert rep.overall.failures.get("wrong_segment_count") == len(changed)


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_qp_failures_are_counted_with_their_reason(ds, reference, solver):
    keys, times, _ = reference
    rep = score(ds, keys, np.where(times > 0, 0.02, 0.0), split="all", solver=solver)  # far below what the limits allow
    assert rep.overall.n_success == 0
    assert all(s.reason is not None and s.reason.startswith("qp_") for s in rep.samples), rep.overall.failures
    capped = score(ds, keys, times, split="all", settings=OSQPSettings(max_iter=2), solver=solver)
    assert capped.overall.failures.get("qp_maximum_iterations_reached", 0) > 0
    assert capped.overall.n_success + sum(capped.overall.failures.values()) == capped.overall.n


def test_baselines_and_their_definitions(ds, reference):
    np.testing.assert_allclose(trapezoid_time(np.array([0.0, 1.5, 8 / 3, 10.0]), 4.0, 6.0),
                               [0.0, 2 * np.sqrt(0.25), 8 / 3 / 4 + 4 / 6, 10 / 4 + 4 / 6])
    keys, times, stored = reference
    train = split_samples(ds, "train")
    t = np.concatenate([read_rows(train, sid, r).fields["ref_times"] for sid, r in train.selected.items()]).astype(float)
    used = t > 0
    np.testing.assert_allclose(train_segment_means(ds)[: t.shape[1]][used.any(axis=0)],
                               (t.sum(axis=0) / np.maximum(used.sum(axis=0), 1))[used.any(axis=0)])
    for name in ("distance", "trapezoid", "mean"):
        rep = score_baseline(ds, name, split="all")
        assert rep.overall.n == len(keys)
        assert "wrong_segment_count" not in rep.overall.failures  # baselines use the corridor's segment count
        assert rep.overall.n_success + sum(rep.overall.failures.values()) == rep.overall.n
    # distance/v_max is the least time of any segment: no rest-to-rest trajectory can fly it
    assert score_baseline(ds, "distance", split="all").overall.n_success == 0


def test_cli_table_json_and_nothing_written_into_the_dataset(ds, reference, tmp_path):
    keys, times, _ = reference
    pred = write_predictions(tmp_path / "p.h5", keys, times, dataset=dataset_fingerprint(ds))
    before = _tree(ds)
    r = cli("evaluate", ds, "--predictions", pred, "--split", "all", "--json", tmp_path / "out.json")
    assert r.rc == 0, r.err
    for col in ("Min Control", "Traj. Time (s)", "Comp. Time (ms)", "Succ. Rate", "Obj. ratio"):
        assert col in r.out
    data = json.loads((tmp_path / "out.json").read_text())
    assert data["overall"]["succ_rate"] == 1.0 and len(data["samples"]) == len(keys)
    assert set(data["by_environment"]) == {"sim"} and data["fingerprint"] == dataset_fingerprint(ds)
    r = cli("evaluate", ds, "--baseline", "mean")
    assert r.rc == 0 and "baseline mean" in r.out, r.err
    r = cli("evaluate", ds, "--baseline", "reference", "--json", ds / "score.json")
    one_line_error(r.err, "--json", "inside the dataset folder")
    assert r.rc == 2 and _tree(ds) == before
    r = cli("evaluate", ds, "--baseline", "reference", "--protocol", "paper")
    assert r.rc == 2 and "urban and indoor" in one_line_error(r.err)
    with pytest.raises(EmptySplit):
        score_baseline(ds, "reference", protocol="paper")


def _npz(path: Path, **arrays) -> Path:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


BAD_CASES = {
    # name: (how the file differs from the reference predictions, words the one line must hold)
    "missing key": (lambda k, t: (k[1:], t[1:]), ["no prediction for sample"]),
    "unknown shard": (lambda k, t: (k + ["nosuch-0000:0"], np.vstack([t, t[:1]])), ["nosuch-0000:0", "unknown sample"]),
    "row out of range": (lambda k, t: (k + [k[0].split(":")[0] + ":999"], np.vstack([t, t[:1]])), [":999", "unknown sample"]),
    "duplicate key": (lambda k, t: (k + [k[0]], np.vstack([t, t[:1]])), ["duplicate key"]),
    "wrong columns": (lambda k, t: (k, t[:, :-1]), ["times", "M_max"]),
    "NaN": (lambda k, t: (k, np.where(np.arange(len(t))[:, None] == 2, np.nan, t)), ["row 2", "not finite"]),
    "inf": (lambda k, t: (k, np.where(np.arange(len(t))[:, None] == 1, np.inf, t)), ["row 1", "not finite"]),
    "negative": (lambda k, t: (k, t * np.where(np.arange(len(t))[:, None] == 3, -1, 1)), ["row 3", "negative"]),
    "zero first": (lambda k, t: (k, np.where(np.arange(len(t))[:, None] == 0, 0.0, t)), ["row 0", "first segment is 0"]),
    "positive after zero": (lambda k, t: (k, _gap(t)), ["after a zero"]),
}


def _gap(t: np.ndarray) -> np.ndarray:
    t = t.copy()
    t[0, 0], t[0, 1], t[0, 2:] = 1.0, 0.0, 1.0
    return t


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_predictions_are_one_line_exit_2(ds, reference, tmp_path, case):
    keys, times, _ = reference
    change, words = BAD_CASES[case]
    k, t = change(list(keys), times)
    path = _npz(tmp_path / "bad.npz", keys=np.array(k), times=t)
    before = _tree(ds)
    r = cli("evaluate", ds, "--predictions", path, "--split", "all")
    assert r.rc == 2, (r.rc, r.err)
    line = one_line_error(r.err, str(path), *words)
    assert len(line) < 400
    assert _tree(ds) == before


def test_bad_predictions_files(ds, reference, tmp_path):
    keys, times, _ = reference
    M = times.shape[1]
    n_seg = (times > 0).sum(axis=1)

    def refused(path, *words):
        r = cli("evaluate", ds, "--predictions", path, "--split", "all")
        assert r.rc == 2, (r.rc, r.out, r.err)
        one_line_error(r.err, *words)

    other = _npz(tmp_path / "other.npz", keys=np.array(keys), times=times, dataset=np.array("allocgen-corridors-v1:" + "0" * 64))
    refused(other, "dataset", "another dataset")
    bad_count = n_seg.copy()
    bad_count[4] += 1 if bad_count[4] < M else -1
    refused(_npz(tmp_path / "n.npz", keys=np.array(keys), times=times, n_segments=bad_count), "n_segments row 4")
    refused(_npz(tmp_path / "pickle.npz", keys=np.array(keys, dtype=object), times=times), "keys", "Python objects")
    refused(_npz(tmp_path / "extra.npz", keys=np.array(keys), times=times, time=times), "time.npy", "unexpected")
    refused(_npz(tmp_path / "int.npz", keys=np.array(keys), times=(times > 0).astype(np.int64)), "times", "floats")
    refused(_npz(tmp_path / "nokeys.npz", times=times), "keys: missing")
    refused(_npz(tmp_path / "badkey.npz", keys=np.array(["sim 0000/3"] + keys[1:]), times=times), "keys row 0", "SHARD_ID:ROW")
    (tmp_path / "garbage.npz").write_bytes(b"not a file we know" * 10)
    refused(tmp_path / "garbage.npz", "neither an NPZ nor an HDF5")
    (tmp_path / "dir.npz").mkdir()
    refused(tmp_path / "dir.npz", "not a regular file")
    refused(tmp_path / "absent.npz", "no such file")
    # HDF5: links leaving the file and external storage are refused before anything is read
    write_predictions(tmp_path / "target.h5", keys, times)
    with h5py.File(tmp_path / "ext.h5", "w") as f:
        f["keys"] = h5py.ExternalLink(str(tmp_path / "target.h5"), "/keys")
        f.create_dataset("times", data=times)
    refused(tmp_path / "ext.h5", "external link")
    raw = tmp_path / "raw.bin"
    raw.write_bytes(times.astype("<f8").tobytes())
    with h5py.File(tmp_path / "extstore.h5", "w") as f:
        f.create_dataset("keys", data=np.array(keys, dtype=object), dtype=h5py.string_dtype())
        f.create_dataset("times", shape=times.shape, dtype="<f8", external=[(str(raw), 0, raw.stat().st_size)])
    refused(tmp_path / "extstore.h5", "external")
    with h5py.File(tmp_path / "soft.h5", "w") as f:
        f.create_dataset("keys", data=np.array(keys, dtype=object), dtype=h5py.string_dtype())
        f.create_dataset("t", data=times)
        f["times"] = h5py.SoftLink("/t")
    refused(tmp_path / "soft.h5", "soft link")


def test_predictions_round_trip_and_fingerprint(ds, reference, tmp_path):
    keys, times, _ = reference
    from allocgen.storage.dataset import ShardDataset

    batch = ShardDataset(ds, layout="allocnet")[list(range(len(keys)))]
    assert [sample_keys(ds)[int(i)] for i in batch["index"]] == keys  # the reader's index names the same samples
    np.testing.assert_array_equal(np.asarray(batch["traj_times"]), times.astype(np.float32))
    fp = dataset_fingerprint(ds)
    for name in ("p.npz", "p.hdf5"):
        p = read_predictions(write_predictions(tmp_path / name, keys, times.astype(np.float32), dataset=fp), times.shape[1])
        assert p.keys == keys and p.dataset == fp
        np.testing.assert_array_equal(p.times, times.astype(np.float32).astype(np.float64))
        np.testing.assert_array_equal(p.n_segments, (times > 0).sum(axis=1))
        rep = score_file(ds, tmp_path / name, split="all")
        assert rep.overall.succ_rate == 1.0
    slow = write_predictions(tmp_path / "inf.npz", keys, times, inference_ms=np.full(len(keys), 50.0))
    rep = score_file(ds, slow, split="all")
    assert all(s.inference_ms == 50.0 for s in rep.samples) and rep.overall.comp_ms_median >= 50.0
    r = cli("evaluate", ds, "--predictions", _npz(tmp_path / "neg.npz", keys=np.array(keys), times=times,
                                                  inference_ms=-np.ones(len(keys))), "--split", "all")
    assert r.rc == 2 and "inference_ms row 0" in one_line_error(r.err)
    with pytest.raises(PredictionsError, match="row 0"):
        write_predictions(tmp_path / "x.npz", keys, -times)
    assert not (tmp_path / "x.npz").exists() and not [p for p in os.listdir(tmp_path) if ".tmp-" in p]
    # the fingerprint names the corridors: same for the same manifest entries, another for another build's
    manifest = json.loads((ds / "manifest.json").read_text())
    manifest["shards"][0]["keys"]["corridors"] = "0" * 16
    other = tmp_path / "other"
    (other / "shards").mkdir(parents=True)
    (other / "manifest.json").write_text(json.dumps(manifest))
    assert dataset_fingerprint(other) != fp and dataset_fingerprint(ds) == fp
